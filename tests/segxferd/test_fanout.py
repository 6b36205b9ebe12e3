"""Fan-out inside a job: local joblib processes by default, a Dask cluster when configured.

The Dask case starts a real two-process ``distributed.LocalCluster`` (a few seconds) and
is skipped, with the reason shown, when ``dask[distributed]`` is not installed.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Iterator

import numpy as np
import pytest
from joblib import Parallel, delayed, parallel

from segxfer.datasets.synthetic import make_category
from segxfer.segmentation import segment_category
from segxferd.settings import Settings
from segxferd.workers.fanout import (
    LOCAL_FANOUT_MIN_TASKS,
    FanoutError,
    fanout,
    warm_fanout,
    workers_for,
)

try:
    import distributed
except ImportError:  # pragma: no cover - the dev extra installs it
    distributed = None

needs_distributed = pytest.mark.skipif(
    distributed is None, reason='dask.distributed not installed (pip install "dask[distributed]")'
)


def _pid(_: int) -> int:
    return os.getpid()


def _backend_name() -> str:
    backend, _ = parallel.get_active_backend()
    return type(backend).__name__


def test_default_runs_locally(monkeypatch: pytest.MonkeyPatch, caplog) -> None:
    monkeypatch.delenv("SEGXFER_DASK_SCHEDULER", raising=False)
    monkeypatch.setenv("SEGXFER_N_JOBS", "2")
    caplog.set_level(logging.INFO, logger="segxferd.workers.fanout")
    with fanout() as n_jobs:  # settings from the environment
        assert n_jobs == 2
        assert _backend_name() == "LokyBackend"
        pids = Parallel(n_jobs=n_jobs)(delayed(_pid)(i) for i in range(4))
    assert len(pids) == 4
    assert "local processes" in caplog.text
    with fanout(Settings(n_jobs=1, dask_scheduler="")) as n_jobs:
        assert n_jobs == 1
        assert Parallel(n_jobs=n_jobs)(delayed(_pid)(i) for i in range(2)) == [os.getpid()] * 2
    with pytest.raises(FanoutError, match=r"SEGXFER_N_JOBS .* got 0"), fanout(Settings(n_jobs=0)):
        pass


def test_missing_distributed_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import fails
    settings = Settings(dask_scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(RuntimeError, match=r'pip install "dask\[distributed\]"'):
        with fanout(settings):
            pass


@pytest.fixture(scope="module")
def cluster() -> Iterator[object]:
    if distributed is None:
        pytest.skip('dask.distributed not installed (pip install "dask[distributed]")')
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as c:
        yield c


@needs_distributed
def test_dask_cluster_runs_the_work(cluster, caplog) -> None:
    caplog.set_level(logging.INFO, logger="segxferd.workers.fanout")
    with distributed.Client(cluster.scheduler_address) as probe:
        worker_pids = set(probe.run(os.getpid).values())
    assert len(worker_pids) == 2 and os.getpid() not in worker_pids

    settings = Settings(dask_scheduler=cluster.scheduler_address, n_jobs=1)
    with fanout(settings) as n_jobs:
        assert n_jobs == -1
        assert _backend_name() == "DaskDistributedBackend"
        pids = Parallel(n_jobs=n_jobs)(delayed(_pid)(i) for i in range(8))
    assert set(pids) <= worker_pids
    assert "Dask scheduler" in caplog.text and "2 workers, 2 threads" in caplog.text
    assert _backend_name() != "DaskDistributedBackend"  # restored on exit

    meshes = [(m.vertices, m.faces) for m in make_category("mug", 2, seed=0, target_faces=600)]
    serial = segment_category(meshes, seed=0, n_jobs=1)
    with fanout(settings) as n_jobs:
        spread = segment_category(meshes, seed=0, n_jobs=n_jobs)
    # the per-mesh candidate step ran as tasks of the cluster
    assert any("mesh_candidates" in prefix for prefix in cluster.scheduler.task_prefixes)
    assert len(spread.meshes) == len(serial.meshes) == 2
    for a, b in zip(spread.meshes, serial.meshes, strict=True):
        np.testing.assert_array_equal(a.labels, b.labels)


@needs_distributed
def test_unreachable_scheduler_is_a_clear_error() -> None:
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(FanoutError, match="cannot connect to the Dask scheduler"):
            with fanout(Settings(dask_scheduler="tcp://127.0.0.1:1")):
                pass


def test_few_tasks_run_serially_on_local_processes_not_on_a_cluster() -> None:
    local = Settings(n_jobs=2)
    few, many = LOCAL_FANOUT_MIN_TASKS - 1, LOCAL_FANOUT_MIN_TASKS
    assert workers_for(local, 2, few) == 1
    assert workers_for(local, 2, 0) == 1
    assert workers_for(local, 2, many) == 2
    assert workers_for(local, -1, many) == -1
    cluster = Settings(dask_scheduler="tcp://127.0.0.1:8786")
    assert workers_for(cluster, -1, 1) == -1  # its workers run already: nothing to start


def test_warm_fanout_starts_the_local_processes_the_next_parallel_call_reuses() -> None:
    """Nothing to start (serial, or a cluster's workers): ready at once. Local
    processes: ready once joblib's executor has its workers, which the job's next
    ``Parallel`` then runs on (the same process ids, none started again)."""
    assert warm_fanout(Settings(n_jobs=1), 1).is_set()
    assert warm_fanout(Settings(dask_scheduler="tcp://127.0.0.1:8786"), -1).is_set()
    from joblib.externals.loky import reusable_executor

    if reusable_executor._executor is not None:  # a cold start
        reusable_executor._executor.shutdown(wait=True, kill_workers=True)
    with fanout(Settings(n_jobs=2)) as n_jobs:
        ready = warm_fanout(Settings(n_jobs=2), n_jobs)
        assert ready.wait(120), "the fan-out processes did not start"
        warmed = {p.pid for p in reusable_executor._executor._processes.values()}
        assert len(warmed) == 2
        pids = set(Parallel(n_jobs=n_jobs)(delayed(_pid)(i) for i in range(8)))
        assert pids <= warmed and os.getpid() not in pids
