"""Fan-out inside a job (per-mesh segmentation, per-pair alignment) through joblib.

The library's heavy steps take an ``n_jobs`` and run on joblib. :func:`fanout` picks
where that work goes for the duration of a job:

- by default, local processes (joblib's default ``loky`` backend) with
  ``Settings.n_jobs`` (``SEGXFER_N_JOBS``) of them;
- with ``SEGXFER_DASK_SCHEDULER`` set, the workers of that ``dask.distributed``
  cluster (joblib's ``dask`` backend, ``n_jobs=-1`` = all their threads). The cluster's
  workers need ``segxfer`` installed; they never touch the database.

::

    with fanout(settings) as n_jobs:
        result = segment_category(meshes, params, seed=seed, n_jobs=n_jobs)
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager

import joblib

from segxferd.settings import Settings

__all__ = ["LOCAL_FANOUT_MIN_TASKS", "FanoutError", "fanout", "workers_for"]

log = logging.getLogger(__name__)


#: Fewer tasks than this run serially in the job's own process rather than on local
#: fan-out processes: each job's child starts its own joblib (loky) processes, which
#: import the library before their first task — 2-3 s of a one-grasp propagation on
#: this 2-core machine under load (5.4 and 4.9 s serial against 8.0 and 7.7 s on 2
#: processes), more than 2 workers save on a few dozen ~0.1 s registrations.
LOCAL_FANOUT_MIN_TASKS = 32


def workers_for(settings: Settings | None, n_jobs: int, n_tasks: int) -> int:
    """The ``n_jobs`` to run ``n_tasks`` tasks with inside :func:`fanout`'s block: 1
    (serial) for fewer than :data:`LOCAL_FANOUT_MIN_TASKS` on local processes, else
    ``n_jobs`` (a Dask cluster's workers are running already: always ``n_jobs``)."""
    settings = settings if settings is not None else Settings()
    if settings.dask_scheduler.strip() or n_tasks >= LOCAL_FANOUT_MIN_TASKS:
        return n_jobs
    return 1


class FanoutError(RuntimeError):
    """Fan-out is misconfigured: Dask missing, scheduler unreachable, bad ``n_jobs``."""


@contextmanager
def fanout(settings: Settings | None = None) -> Iterator[int]:
    """Route joblib work to local processes or a Dask cluster; yields the ``n_jobs``.

    Pass the yielded value as ``n_jobs`` to joblib-using library functions inside the
    block. With ``settings.dask_scheduler`` set, a :class:`distributed.Client` is
    connected for the block (closed on exit) and ``joblib.parallel_config(backend=
    "dask")`` is active; yields -1 (every worker thread of the cluster). Otherwise
    yields ``settings.n_jobs`` and leaves joblib's backend alone (``loky``).

    Raises :class:`FanoutError` (a :class:`RuntimeError`) when dask/distributed is not
    installed, the scheduler cannot be reached, or ``n_jobs`` is 0.
    """
    settings = settings if settings is not None else Settings()
    address = settings.dask_scheduler.strip()
    if not address:
        n_jobs = int(settings.n_jobs)
        if n_jobs == 0:
            raise FanoutError(
                "SEGXFER_N_JOBS must be a number of processes (>= 1) or negative "
                "(-1 = all cores), got 0"
            )
        log.info("fan-out on local processes (joblib default backend, n_jobs=%d)", n_jobs)
        yield n_jobs
        return

    try:
        from distributed import Client
    except ImportError as exc:
        raise FanoutError(
            f"SEGXFER_DASK_SCHEDULER is set ({address!r}) but dask.distributed is not "
            f'installed: pip install "dask[distributed]" (or segxfer[dask]) ({exc})'
        ) from exc
    try:
        client = Client(address, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise FanoutError(
            f"cannot connect to the Dask scheduler at {address!r} (SEGXFER_DASK_SCHEDULER): {exc}"
        ) from exc
    try:
        threads = client.nthreads()
        log.info(
            "fan-out on Dask scheduler %s: %d workers, %d threads",
            address,
            len(threads),
            sum(threads.values()),
        )
        with joblib.parallel_config(backend="dask", client=client):
            yield -1
    finally:
        client.close()
        log.debug("closed the Dask client of %s", address)
