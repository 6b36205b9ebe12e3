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
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import joblib

from segxferd.settings import Settings

__all__ = ["LOCAL_FANOUT_MIN_TASKS", "FanoutError", "fanout", "warm_fanout", "workers_for"]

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


def _ready() -> None:
    return None


def warm_fanout(settings: Settings | None, n_jobs: int) -> threading.Event:
    """Start the local fan-out processes in the background; the event is set once
    they can take work (at once when there are none to start: ``n_jobs`` 1 or a Dask
    cluster, whose workers run already).

    A job that yields to interactive work (``align_category``) starts its fan-out
    processes again on every resume, and they import the library before their first
    task (1–3 s on this 2-core machine under load): a job that waited for them could
    not ask for interactive work meanwhile. Run serially (``n_jobs=1``) until the
    event is set, then with ``n_jobs``: the same results either way
    (:meth:`segxfer.transfer.GraspTransferer.prefetch`). Call inside :func:`fanout`'s
    block; a start that fails leaves the event unset (the work stays serial).
    """
    ready = threading.Event()
    settings = settings if settings is not None else Settings()
    if n_jobs == 1 or settings.dask_scheduler.strip():
        ready.set()
        return ready

    def start() -> None:
        try:
            # joblib's own loky executor, the one the job's Parallel calls reuse.
            joblib.Parallel(n_jobs=n_jobs)(joblib.delayed(_ready)() for _ in range(abs(n_jobs)))
        except Exception:  # stopped with the job's process, or could not start
            log.debug("warming the fan-out processes failed", exc_info=True)
            return
        ready.set()

    threading.Thread(target=start, name="segxfer-warm-fanout", daemon=True).start()
    return ready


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
