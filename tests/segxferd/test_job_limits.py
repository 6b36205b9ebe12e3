"""Jobs in a child process: time and memory limits, cancel and shutdown kill the child,
a crash is named; a stopped segmentation leaves its category actionable and
``POST /v1/categories/{id}/process`` queues it again (segxferd.workers.isolation).

The test handlers are in ``_jobhandlers`` (a small module the child imports to find
them), registered for these tests only. Waits are bounded polls, never speed assertions.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store.db import session_scope
from segxferd.store.jobs import cancel, insert_job
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Cluster,
    Job,
    JobStatus,
    Mesh,
    Segment,
    Segmentation,
)
from segxferd.store.workflows import settle_segmentation
from segxferd.workers.isolation import ChildProcessWorker, JobLimits
from tests.segxferd._apihelpers import mug_off, run_jobs
from tests.segxferd._jobhandlers import test_handlers

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

#: Generous bounds for a poll to see what it waits for (a shared 2-core machine).
WAIT = 60.0


def _worker(
    factory: sessionmaker[Session],
    *,
    time_limit: float = 600.0,
    memory_limit: int = 4 * 1024**3,
    shutdown_grace: float = 0.0,
    after_job: Callable[[Session, int], None] | None = None,
) -> ChildProcessWorker:
    return ChildProcessWorker(
        factory,
        JobLimits(time_limit=time_limit, memory_limit=memory_limit, shutdown_grace=shutdown_grace),
        make_handlers=test_handlers,
        after_job=after_job,
        poll_interval=0.1,
        lease_seconds=30,
        backoff_base=0.0,
    )


def _queue(factory: sessionmaker[Session], kind: str, max_attempts: int = 3, **payload: Any) -> int:
    with session_scope(factory) as session:
        return insert_job(session, kind, payload, max_attempts=max_attempts).id


def _job(factory: sessionmaker[Session], job_id: int) -> Job:
    with factory() as session:
        return session.get(Job, job_id)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, counts as dead)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _poll(what: Callable[[], Any], timeout: float = WAIT) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = what()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"not seen within {timeout} s: {what}")


def _pid(pid_file: Path) -> int:
    return int(_poll(lambda: pid_file.exists() and pid_file.read_text()))


def _in_thread(target: Callable[[], Any]) -> threading.Thread:
    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread


# --------------------------------------------------------------------------- the child


def test_a_job_runs_in_a_child_and_its_result_and_progress_arrive(factory, tmp_path) -> None:
    job_id = _queue(factory, "echo", n=7)
    assert _worker(factory).run_once()
    job = _job(factory, job_id)
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["n"] == 7 and job.result["pid"] != os.getpid()
    assert job.progress == 1.0


def test_time_limit_kills_the_job_and_fails_it_for_good_naming_the_limit(factory, tmp_path) -> None:
    pid_file = tmp_path / "pid"
    job_id = _queue(factory, "sleep", pid_file=str(pid_file))
    worker = _worker(factory, time_limit=5.0)
    thread = _in_thread(worker.run_once)
    pid = _pid(pid_file)  # the child started and sleeps
    thread.join(WAIT)
    assert not thread.is_alive()
    job = _job(factory, job_id)
    assert job.status == JobStatus.FAILED and job.attempts == 1  # not retried
    assert job.error == "killed: exceeded the time limit of 5 s (SEGXFER_JOB_TIME_LIMIT)"
    assert not _alive(pid)


def test_memory_limit_fails_the_job_for_good_naming_the_limit(factory, tmp_path) -> None:
    limit = 1024**3
    job_id = _queue(factory, "hog", pid_file=str(tmp_path / "pid"), mib=3 * 1024)
    assert _worker(factory, memory_limit=limit).run_once()
    job = _job(factory, job_id)
    assert job.status == JobStatus.FAILED and job.attempts == 1, job.error
    assert job.error.startswith("failed: exceeded the memory limit of 1 GiB (1073741824 bytes")
    assert "SEGXFER_JOB_MEMORY_LIMIT" in job.error and "MemoryError" in job.error


def test_the_same_allocation_under_the_limit_succeeds(factory, tmp_path) -> None:
    job_id = _queue(factory, "hog", pid_file=str(tmp_path / "pid"), mib=64)
    assert _worker(factory, memory_limit=1024**3).run_once()
    job = _job(factory, job_id)
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result == {"sum": 64 * 1024 * 1024 / 8}


def test_a_crashed_child_is_failed_naming_the_signal_and_retried(factory, tmp_path) -> None:
    job_id = _queue(factory, "segv", max_attempts=2, pid_file=str(tmp_path / "pid"))
    worker = _worker(factory)
    assert worker.run_once()
    job = _job(factory, job_id)
    assert job.status == JobStatus.QUEUED and job.attempts == 1  # retried, as any failure
    assert job.error.startswith("the job's process died of SIGSEGV")
    assert worker.run_once()
    assert _job(factory, job_id).status == JobStatus.FAILED  # its last attempt


def test_cancel_kills_the_running_child(factory, tmp_path) -> None:
    pid_file = tmp_path / "pid"
    job_id = _queue(factory, "sleep", pid_file=str(pid_file))
    worker = _worker(factory)
    thread = _in_thread(worker.run_once)
    pid = _pid(pid_file)
    assert _alive(pid)
    with session_scope(factory) as session:
        assert cancel(session, job_id)
    thread.join(WAIT)
    assert not thread.is_alive()
    assert not _alive(pid)
    assert _job(factory, job_id).status == JobStatus.CANCELLED


def test_worker_shutdown_kills_the_child_and_gives_the_job_back(factory, tmp_path) -> None:
    pid_file = tmp_path / "pid"
    job_id = _queue(factory, "sleep", pid_file=str(pid_file))
    worker = _worker(factory, shutdown_grace=0.0)
    stop = threading.Event()
    thread = _in_thread(lambda: worker.run(stop_event=stop))
    pid = _pid(pid_file)
    stop.set()
    thread.join(WAIT)
    assert not thread.is_alive()
    assert not _alive(pid)
    job = _job(factory, job_id)
    assert job.status == JobStatus.QUEUED and job.lease_owner is None
    assert job.attempts == 0  # a shutdown is not the job's failure


def test_a_child_whose_worker_died_kills_itself(factory, tmp_path) -> None:
    """The child holds a pipe from the worker: its end of file (the worker gone) makes
    the child kill its own group, so it stops writing under a dead worker's lease."""
    pid_file = tmp_path / "pid"
    _queue(factory, "sleep", pid_file=str(pid_file))
    worker = _worker(factory)
    closed: list[Any] = []
    real_pipe = worker._mp.Pipe

    def pipe(duplex: bool = True) -> Any:
        ends = real_pipe(duplex)
        closed.append(ends)
        return ends

    worker._mp.Pipe = pipe  # type: ignore[method-assign]
    thread = _in_thread(worker.run_once)
    pid = _pid(pid_file)
    _alive_r, alive_w = closed[1]
    alive_w.close()  # what the worker's death does to its end
    _poll(lambda: not _alive(pid))
    thread.join(WAIT)
    assert not thread.is_alive()


# --------------------------------------------------------------------------- categories


def _category(api: TestClient, name: str) -> int:
    resp = api.post("/v1/categories", json={"name": name, "params": {"seed": 3}})
    assert resp.status_code == 201, resp.text
    return resp.json()["id"]


def _upload(api: TestClient, category_id: int, files: list[tuple[str, bytes]]) -> dict:
    resp = api.post(
        f"/v1/categories/{category_id}/meshes",
        files=[("files", (n, d, "application/octet-stream")) for n, d in files],
    )
    assert resp.status_code == 202, resp.text
    return resp.json()


def _counts(api: TestClient, category_id: int) -> tuple[int, int]:
    factory = api.app.state.factory
    with factory() as session:
        segments = session.scalar(
            select(func.count())
            .select_from(Segment)
            .join(Segmentation, Segment.segmentation_id == Segmentation.id)
            .join(Mesh, Segmentation.mesh_id == Mesh.id)
            .where(Mesh.category_id == category_id)
        )
        clusters = session.scalar(
            select(func.count()).select_from(Cluster).where(Cluster.category_id == category_id)
        )
    return segments, clusters


def test_a_cancelled_queued_segmentation_leaves_the_category_failed_and_process_requeues_it(
    api: TestClient,
) -> None:
    files = mug_off(3)
    reference = _category(api, "reference")
    _upload(api, reference, files)
    assert run_jobs(api) >= 1
    assert api.get(f"/v1/categories/{reference}").json()["status"] == "ready"

    cat = _category(api, "mugs")
    job = _upload(api, cat, files)["jobs"][0]
    assert api.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
    body = api.get(f"/v1/categories/{cat}").json()
    assert body["status"] == "failed"
    assert f"segmentation job {job['id']} was cancelled" in body["error"]
    assert f"/v1/categories/{cat}/process" in body["error"]
    # still refused as not ready, now saying why and what to do
    mesh = api.get(f"/v1/categories/{cat}/meshes").json()["items"][0]["id"]
    refused = api.post(f"/v1/meshes/{mesh}/grasps/sample", json={"n": 2})
    assert refused.status_code == 409 and "process" in refused.json()["detail"]

    again = api.post(f"/v1/categories/{cat}/process")
    assert again.status_code == 202, again.text
    assert again.json()["kind"] == "segment_category" and again.json()["status"] == "queued"
    assert api.get(f"/v1/categories/{cat}").json()["status"] == "pending"
    queued = api.post(f"/v1/categories/{cat}/process")
    assert queued.status_code == 409 and queued.json()["job_id"] == again.json()["id"]

    assert run_jobs(api) >= 1
    assert api.get(f"/v1/categories/{cat}").json()["status"] == "ready"
    assert _counts(api, cat) == _counts(api, reference)  # as an uninterrupted run
    assert _counts(api, cat)[0] > 0


def test_process_refuses_what_it_cannot_do(api: TestClient) -> None:
    assert api.post("/v1/categories/999999/process").status_code == 404
    assert api.post("/v1/categories/0/process").status_code == 422  # not an id
    for out_of_range in (str(2**31), str(2**63), "119511148577270941701690621952"):
        too_big = api.post(f"/v1/categories/{out_of_range}/process")  # no row can have it
        assert too_big.status_code == 404, (out_of_range, too_big.text)
    empty = _category(api, "empty")
    resp = api.post(f"/v1/categories/{empty}/process")
    assert resp.status_code == 409 and "no meshes" in resp.json()["detail"]
    assert resp.headers["content-type"] == "application/problem+json"
    cat = _category(api, "mugs")
    _upload(api, cat, mug_off(2))
    run_jobs(api)
    ready = api.post(f"/v1/categories/{cat}/process")
    assert ready.status_code == 409 and "force=true" in ready.json()["detail"]
    forced = api.post(f"/v1/categories/{cat}/process", params={"force": "true"})
    assert forced.status_code == 202
    assert _job_payload(api, forced.json()["id"])["force"] is True


def _job_payload(api: TestClient, job_id: int) -> dict:
    with api.app.state.factory() as session:
        return session.get(Job, job_id).payload


def test_a_running_segmentation_cancelled_is_killed_and_the_category_is_actionable(
    api: TestClient, tmp_path
) -> None:
    """Cancel while the segmentation's child runs: the child is killed, the worker
    settles the category (``failed``, saying so), ``process`` re-queues, and the
    rerun's rows equal an uninterrupted run's."""
    factory = api.app.state.factory
    files = mug_off(3)
    reference = _category(api, "reference")
    _upload(api, reference, files)
    assert run_jobs(api) >= 1

    cat = _category(api, "mugs")
    _upload(api, cat, files)
    pid_file = tmp_path / "pid"
    with session_scope(factory) as session:  # make this run of the job stall
        job = session.scalars(
            select(Job).where(Job.status == JobStatus.QUEUED, Job.kind == "segment_category")
        ).one()
        job.payload = {**job.payload, "stall": True, "pid_file": str(pid_file)}
        session.get(Category, cat).status = CategoryStatus.PROCESSING
        job_id = job.id
    worker = _worker(factory, after_job=settle_segmentation)
    thread = _in_thread(worker.run_once)
    pid = _pid(pid_file)
    assert api.post(f"/v1/jobs/{job_id}/cancel").status_code == 200
    thread.join(WAIT)
    assert not thread.is_alive() and not _alive(pid)
    body = api.get(f"/v1/categories/{cat}").json()
    assert body["status"] == "failed" and "was cancelled" in body["error"]

    assert api.post(f"/v1/categories/{cat}/process").status_code == 202
    assert run_jobs(api) >= 1
    assert api.get(f"/v1/categories/{cat}").json()["status"] == "ready"
    assert _counts(api, cat) == _counts(api, reference)


def test_a_segmentation_killed_by_the_time_limit_leaves_the_category_failed(
    factory, tmp_path
) -> None:
    with session_scope(factory) as session:
        category = Category(name="c", params={}, status=CategoryStatus.PROCESSING)
        session.add(category)
        session.flush()
        cid = category.id
    job_id = _queue(
        factory, "segment_category", category_id=cid, stall=True, pid_file=str(tmp_path / "p")
    )
    assert _worker(factory, time_limit=1.0, after_job=settle_segmentation).run_once()
    with factory() as session:
        category = session.get(Category, cid)
        assert category.status == CategoryStatus.FAILED
        assert (
            f"segmentation job {job_id} failed: killed: exceeded the time limit" in category.error
        )


# --------------------------------------------------------------------------- client and CLI


def test_client_and_cli_process_a_cancelled_category(tmp_path, monkeypatch) -> None:
    from typer.testing import CliRunner

    import segxferd.cli as cli
    from segxferd.client import Client, Conflict
    from segxferd.service import create_service, make_worker
    from segxferd.settings import Settings

    settings = Settings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path}/db.sqlite")
    with TestClient(create_service(settings, worker=False)) as http:
        api = Client(http=http)
        cat = api.create_category("mugs")
        job = api.upload(cat.id, mug_off(2)).jobs[0]
        api.cancel_job(job)
        state = api.category(cat.id)
        assert state.status == "failed" and "was cancelled" in state.error
        again = api.process_category(cat.id)
        assert again.kind == "segment_category" and again.status == "queued"
        with pytest.raises(Conflict) as queued:
            api.process_category(cat.id)
        assert queued.value.slug == "segmentation-queued"
        api.cancel_job(again)

        monkeypatch.setattr(cli, "make_client", lambda *args, **kwargs: api)
        runner = CliRunner()
        result = runner.invoke(cli.app, ["process", str(cat.id)])
        assert result.exit_code == 0, result.output
        assert "(segment_category) queued" in result.output
        worker = make_worker(http.app.state.factory, settings, poll_interval=0.01)
        while worker.run_once():
            pass
        assert api.category(cat.id).status == "ready"
        refused = runner.invoke(cli.app, ["process", str(cat.id)])
        assert refused.exit_code == 1 and "force=true" in refused.output


# --------------------------------------------------------------------------- Dask fan-out


def test_a_job_child_fans_out_to_a_dask_cluster(tmp_path) -> None:
    """With ``SEGXFER_DASK_SCHEDULER`` the job's child is the Dask client: the per-mesh
    candidates run as the cluster's tasks and the results equal a local run's."""
    distributed = pytest.importorskip("distributed", reason="dask.distributed not installed")
    from segxferd.api.app import create_app
    from segxferd.service import make_worker
    from segxferd.settings import Settings

    files = mug_off(2)
    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=2, processes=True, dashboard_address=None
    ) as cluster:  # two threads: with one, joblib runs the work in the client
        counts = {}
        for name, scheduler in (("local", ""), ("dask", cluster.scheduler_address)):
            settings = Settings(
                data_dir=tmp_path / name,
                database_url=f"sqlite:///{tmp_path / name}/db.sqlite",
                dask_scheduler=scheduler,
            )
            app = create_app(settings)
            with TestClient(app) as api:
                cat = _category(api, name)
                _upload(api, cat, files)
                worker = make_worker(app.state.factory, settings, poll_interval=0.01)
                while worker.run_once():
                    pass
                assert api.get(f"/v1/categories/{cat}").json()["status"] == "ready"
                counts[name] = _counts(api, cat)
        assert any("mesh_candidates" in p for p in cluster.scheduler.task_prefixes)
    assert counts["dask"] == counts["local"] and counts["local"][0] > 0


_WORKER_SCRIPT = """
import sys
from segxferd.store.db import make_engine, make_sessionmaker
from tests.segxferd.test_job_limits import _worker

def main():
    factory = make_sessionmaker(make_engine(sys.argv[1]))
    worker = _worker(factory)
    worker.lease_seconds = 2.0
    worker.run_once()

if __name__ == "__main__":
    main()
"""


def test_a_sigkilled_worker_takes_its_child_along_and_the_job_is_redelivered(tmp_path) -> None:
    """A worker process SIGKILLed mid-job: its child notices (the worker's pipe closes)
    and kills itself, so nothing extends the lease, and the job is claimed again."""
    import subprocess
    import sys

    from segxferd.store.db import make_engine, make_sessionmaker, upgrade
    from segxferd.workers.queue import claim

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    engine = make_engine(url)
    upgrade(engine)
    factory = make_sessionmaker(engine)
    pid_file = tmp_path / "pid"
    job_id = _queue(factory, "sleep", pid_file=str(pid_file))
    script = tmp_path / "worker.py"
    script.write_text(_WORKER_SCRIPT)
    root = Path(__file__).resolve().parents[2]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    worker = subprocess.Popen([sys.executable, str(script), url], env=env, cwd=root)
    try:
        child = _pid(pid_file)
        worker.kill()
        worker.wait(WAIT)
        _poll(lambda: not _alive(child))
        job = _poll(lambda: claim(factory, "another", lease_seconds=30), timeout=WAIT)
        assert job.id == job_id and job.attempts == 2
    finally:
        if worker.poll() is None:
            worker.kill()
        engine.dispose()


def test_a_child_that_fanned_out_exits_without_being_killed(factory, caplog) -> None:
    """Its loky worker processes are stopped, so the child exits at once instead of
    waiting in multiprocessing's exit for them to time out (then killed)."""
    job_id = _queue(factory, "fanout", n=6)
    with caplog.at_level("WARNING", logger="segxferd.workers.isolation"):
        assert _worker(factory).run_once()
    job = _job(factory, job_id)
    assert (job.status, job.result) == (JobStatus.SUCCEEDED, {"sum": 55})
    assert not [r for r in caplog.records if "had not exited" in r.getMessage()]


# --------------------------------------------------------------------------- yielding


def test_a_bulk_job_in_a_child_yields_to_an_interactive_job_and_resumes(factory, tmp_path) -> None:
    log = tmp_path / "chunks.log"
    bulk = _queue(factory, "chunked", log=str(log), n=40, seconds=0.05)
    worker = _worker(factory)
    stop = threading.Event()
    thread = _in_thread(lambda: worker.run(stop_event=stop))
    _poll(lambda: log.exists() and len(log.read_text().splitlines()) >= 3)
    with session_scope(factory) as session:
        interactive = insert_job(session, "echo", {"n": 5}, priority=0).id
    _poll(lambda: _job(factory, bulk).status == JobStatus.SUCCEEDED)
    stop.set()
    thread.join(WAIT)
    first, second = _job(factory, interactive), _job(factory, bulk)
    assert first.status == JobStatus.SUCCEEDED and first.result["n"] == 5
    # the interactive job ran before the bulk one finished, in a child of its own
    assert first.finished_at < second.finished_at
    lines = [line.split() for line in log.read_text().splitlines()]
    assert [int(i) for i, _ in lines] == list(range(40))  # every chunk once, in order
    pids = list(dict.fromkeys(pid for _, pid in lines))
    assert len(pids) == 2  # the bulk job's child before the yield, and after it
    assert first.result["pid"] not in {int(p) for p in pids}
    assert second.attempts == 1  # the yield did not count as an attempt
    assert second.result == {"chunks": 40}
