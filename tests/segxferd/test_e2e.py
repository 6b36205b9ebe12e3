"""End to end, with real processes: the HTTP server (uvicorn) and separate worker
processes (``segxfer worker``) on one database, a SQLite file or a fresh Postgres
database (created for the test, dropped afterwards; skipped with the reason when the
server is unreachable).

- ``test_end_to_end``: a category of three mugs over HTTP, segmented by the worker
  process; a human grasp propagated to the other mugs, its provenance up and down, a
  task label that reaches the transferred grasps and goes away with its origin.
- ``test_worker_killed_mid_job_is_redelivered``: a worker SIGKILLed in the middle of a
  ``segment_category`` job; another worker claims it once the lease lapses and finishes
  it, leaving exactly one set of results; running the job again changes no row count.
- ``test_concurrent_first_upgrades``: processes migrating a new database at the same
  time (an API and workers started together) all succeed: ``segxferd.store.db.upgrade``
  serialises them (advisory lock on Postgres, ``BEGIN IMMEDIATE`` on SQLite).

The server is ``tests/segxferd/_e2e_app.py``'s factory: ``create_service`` would run an
in-process worker on SQLite and reads no setting to turn it off. Each process's output
goes to a file in ``tmp_path``; its tail is printed at teardown (shown on failure).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
import pytest
import trimesh
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.grasp import Grasp as LibraryGrasp
from segxfer.grasp import GraspError, GripperSpec
from segxfer.io import load_mesh
from segxfer.sampling import sample_antipodal_grasps
from segxferd.service import make_worker
from segxferd.settings import Settings
from segxferd.store.db import (
    alembic_config,
    make_engine,
    make_sessionmaker,
    session_scope,
    upgrade,
)
from segxferd.store.jobs import SegmentCategory, enqueue
from segxferd.store.models import (
    Cluster,
    ClusterModel,
    Job,
    JobStatus,
    Segment,
    Segmentation,
)
from segxferd.store.repo import add_mesh, create_category
from tests.segxferd._apihelpers import mug_off
from tests.segxferd._db import fresh_pg_databases

T = TypeVar("T")

TESTS = Path(__file__).resolve().parent
WORKER_ARGV = [sys.executable, "-m", "segxferd.cli", "worker"]
#: Category params of the HTTP test: few robustness samples keep the propagation quick.
PARAMS = {"seed": 0, "robustness": {"n_samples": 10}}
#: D2 point pairs per histogram for the kill test: ~1 s per 1200-face mug (default
#: 10 000, ~0.2 s), so the job is still running when its worker is killed.
SLOW_D2 = 50_000
FINISHED = {"succeeded", "failed", "cancelled"}


# --------------------------------------------------------------------------- processes


class Proc:
    """A child process whose stdout and stderr go to one log file."""

    def __init__(self, name: str, argv: list[str], env: dict[str, str], log: Path, service: bool):
        self.name = name
        self.log = log
        self.service = service  # meant to run until stopped (not killed, not a one-off)
        self._out = log.open("wb")
        self.popen = subprocess.Popen(
            argv, env=env, stdout=self._out, stderr=subprocess.STDOUT, cwd=TESTS.parents[1]
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, lines: int = 40) -> str:
        text = self.log.read_text(errors="replace") if self.log.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def check_alive(self) -> None:
        if not self.alive():
            pytest.fail(
                f"{self.name} exited with {self.popen.returncode}:\n{self.tail()}", pytrace=False
            )

    def kill(self) -> None:
        self.service = False
        self.popen.send_signal(signal.SIGKILL)
        self.popen.wait(timeout=10)

    def stop(self, timeout: float = 10) -> None:
        """SIGTERM, then SIGKILL after ``timeout`` seconds."""
        if self.alive():
            self.popen.terminate()
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=10)
        self._out.close()


class Procs:
    def __init__(self, tmp_path: Path):
        self.tmp_path = tmp_path
        self.started: list[Proc] = []

    def start(
        self, name: str, argv: list[str], env: dict[str, str], *, service: bool = True
    ) -> Proc:
        proc = Proc(name, argv, env, self.tmp_path / f"{name}.log", service)
        self.started.append(proc)
        return proc

    def check(self) -> None:
        """Fail, with its output, if a service process exited."""
        for p in self.started:
            if p.service:
                p.check_alive()

    def close(self) -> None:
        for p in self.started:
            p.stop()
        for p in self.started:
            print(f"----- {p.name} (pid {p.pid}, exit {p.popen.returncode}), last lines:")
            print(p.tail())


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    """Start processes; all are stopped at teardown, their output tails printed."""
    group = Procs(tmp_path)
    try:
        yield group
    finally:
        group.close()


def _env(db_url: str, tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEGXFER_")}
    env.update(
        SEGXFER_DATABASE_URL=db_url,
        SEGXFER_DATA_DIR=str(tmp_path / "data"),
        SEGXFER_POLL_SECONDS="0.1",
        PYTHONUNBUFFERED="1",
    )
    env.update(extra)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pid_of(worker_id: str | None) -> int | None:
    """The process id in a worker id ``host:pid:hex``."""
    if not worker_id:
        return None
    return int(worker_id.rsplit(":", 2)[-2])


def _poll(what: str, fn: Callable[[], T | None], procs: Procs, timeout: float) -> T:
    """``fn()`` once it is not ``None``; fail after ``timeout`` s or if a process died."""
    deadline = time.monotonic() + timeout
    while True:
        value = fn()
        if value is not None:
            return value
        procs.check()
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}", pytrace=False)
        time.sleep(0.05)


# --------------------------------------------------------------------------- databases


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of an empty database: a SQLite file, or a new Postgres database."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'e2e.db'}"
        return
    with fresh_pg_databases("segxfer_e2e") as (admin, [name]):
        yield admin.url.set(database=name).render_as_string(hide_password=False)


@pytest.fixture
def db_engine(db_url: str) -> Iterator[Engine]:
    engine = make_engine(db_url)
    try:
        yield engine
    finally:
        engine.dispose()


# --------------------------------------------------------------------------- HTTP test


def _files(items: list[tuple[str, bytes]]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", (name, data, "application/octet-stream")) for name, data in items]


def _ok(resp: httpx.Response, status: int) -> Any:
    assert resp.status_code == status, f"{resp.request.method} {resp.request.url}: {resp.text}"
    return resp.json() if resp.content else None


def _wait_job(http: httpx.Client, job_id: int, procs: Procs, timeout: float = 120) -> dict:
    def finished() -> dict | None:
        job = _ok(http.get(f"/v1/jobs/{job_id}"), 200)
        return job if job["status"] in FINISHED else None

    job = _poll(f"job {job_id}", finished, procs, timeout)
    assert job["status"] == "succeeded", job
    return job


def _closing_grasp(
    data: bytes, scale: float, labels: list[int], wanted: list[int]
) -> tuple[dict, int]:
    """A center+axis grasp whose jaws close on one segment of mesh 0, and its index.

    Antipodal grasps are sampled (seed 0) on each segment of ``wanted`` in turn; the
    first whose center and axis close the default gripper's jaws on that segment is
    returned, as the service will close them (its geometry: file coordinates x scale).
    """
    m = load_mesh(data, "off")
    labels_arr = np.asarray(labels)
    assert len(labels_arr) == len(m.faces)
    surface = trimesh.Trimesh(np.asarray(m.vertices) * scale, m.faces, process=False)
    gripper = GripperSpec()
    for j in wanted:
        faces = np.flatnonzero(labels_arr == j)
        for g in sample_antipodal_grasps(surface, 10, gripper, seed=0, faces=faces).grasps:
            try:
                closed = LibraryGrasp.from_center_axis(surface, g.center, g.axis, gripper)
            except GraspError:
                continue
            if labels_arr[closed.c1.face] == labels_arr[closed.c2.face] == j:
                return {"center": g.center.tolist(), "axis": g.axis.tolist()}, j
    pytest.fail(f"no center+axis grasp closes on one of the segments {wanted} of mesh 0")


def test_end_to_end(db_url: str, tmp_path: Path, procs: Procs) -> None:
    port = _free_port()
    env = _env(db_url, tmp_path)
    server = procs.start(
        "server",
        [
            *(sys.executable, "-m", "uvicorn", "_e2e_app:app", "--factory"),
            *("--app-dir", str(TESTS), "--host", "127.0.0.1", "--port", str(port)),
            *("--log-level", "warning"),
        ],
        env,
    )
    with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as http:

        def ready() -> bool | None:
            try:
                return http.get("/readyz").status_code == 200 or None
            except httpx.TransportError:
                return None

        _poll("the server's /readyz", ready, procs, timeout=60)
        # The worker starts once the server migrated the database, the order of
        # docker-compose.yml; started together, the two migrations race (see
        # test_concurrent_first_upgrades).
        worker = procs.start("worker", WORKER_ARGV, env)

        # A category of three mugs, segmented by the worker process (not the server).
        cat = _ok(http.post("/v1/categories", json={"name": "mugs", "params": PARAMS}), 201)
        upload = _ok(
            http.post(f"/v1/categories/{cat['id']}/meshes", files=_files(mug_off(3, 1200))), 202
        )
        mesh_ids = [m["id"] for m in upload["meshes"]]
        assert len(mesh_ids) == 3
        (seg_job,) = upload["jobs"]
        seg_job = _wait_job(http, seg_job["id"], procs)
        assert seg_job["kind"] == "segment_category"
        assert _pid_of(seg_job["lease_owner"]) == worker.pid != server.pid
        assert _ok(http.get(f"/v1/categories/{cat['id']}"), 200)["status"] == "ready"

        segments = {m: _ok(http.get(f"/v1/meshes/{m}/segments"), 200) for m in mesh_ids}
        assert all(segments.values())
        cluster_of = {s["id"]: s["cluster_id"] for ss in segments.values() for s in ss}
        meshes_of_cluster: dict[int, set[int]] = {}
        for m, ss in segments.items():
            for s in ss:
                meshes_of_cluster.setdefault(s["cluster_id"], set()).add(m)

        # A human grasp on mesh 0, on a segment whose cluster reaches the other meshes.
        m0, others = mesh_ids[0], set(mesh_ids[1:])
        mesh0 = _ok(http.get(f"/v1/meshes/{m0}"), 200)
        labels0 = _ok(http.get(f"/v1/meshes/{m0}/segmentation"), 200)["labels"]
        file0 = http.get(f"/v1/meshes/{m0}/file")
        assert file0.status_code == 200
        by_size = sorted(segments[m0], key=lambda s: s["n_faces"])
        wanted = [s["index"] for s in by_size if meshes_of_cluster[s["cluster_id"]] >= others]
        spec, index = _closing_grasp(file0.content, mesh0["scale"], labels0, wanted)
        source_segment = next(s for s in segments[m0] if s["index"] == index)
        cluster = source_segment["cluster_id"]

        added = _ok(http.post(f"/v1/meshes/{m0}/grasps", json={"grasps": [spec]}), 202)
        (grasp,) = added["grasps"]
        gid = grasp["id"]
        assert grasp["kind"] == "human" and grasp["segment_id"] == source_segment["id"]
        assert grasp["cluster_id"] == cluster
        prop = _wait_job(http, added["job"]["id"], procs)
        assert prop["kind"] == "propagate_grasps" and prop["result"]["succeeded"] >= 2, prop

        # Provenance down: a transferred grasp on each other mesh, on the same cluster.
        detail = _ok(http.get(f"/v1/grasps/{gid}"), 200)
        down = detail["provenance"]["down"]
        assert detail["provenance"]["up"] == []
        assert len(down) == prop["result"]["succeeded"]
        assert {step["grasp"]["mesh_id"] for step in down} == others
        children: dict[int, set[int]] = {m: set() for m in others}
        for step in down:
            child, transfer = step["grasp"], step["transfer"]
            assert child["kind"] == "transferred"
            assert child["parent_id"] == gid and child["root_id"] == gid
            assert transfer["status"] == "succeeded" and transfer["reason"] is None
            assert transfer["source_grasp_id"] == gid
            assert transfer["result_grasp_id"] == child["id"]
            assert transfer["source_segment_id"] == source_segment["id"]
            assert transfer["target_mesh_id"] == child["mesh_id"]
            assert np.asarray(transfer["transform"]).shape == (4, 4)
            assert cluster_of[transfer["target_segment_id"]] == cluster
            assert child["segment_id"] == transfer["target_segment_id"]
            children[child["mesh_id"]].add(child["id"])

        # Provenance up from a transferred grasp: its parent is the original.
        some_child = down[0]["grasp"]["id"]
        up = _ok(http.get(f"/v1/grasps/{some_child}"), 200)["provenance"]["up"]
        assert up[0]["grasp"]["id"] == gid
        assert up[0]["transfer"]["result_grasp_id"] == some_child

        # A task label on the original reaches the transferred grasps ...
        label = _ok(http.post(f"/v1/grasps/{gid}/labels", json={"name": "pour"}), 201)
        assert label["direct"] is True and label["propagated"] == len(down)

        def pour(mesh_id: int) -> set[int]:
            page = _ok(http.get(f"/v1/meshes/{mesh_id}/grasps", params={"label": "pour"}), 200)
            return {g["id"] for g in page["items"]}

        assert pour(m0) == {gid}
        for m in others:
            assert pour(m) == children[m]
        # ... and removing it removes what it propagated.
        assert http.delete(f"/v1/labels/{label['id']}").status_code == 204
        assert all(pour(m) == set() for m in mesh_ids)
        procs.check()


# --------------------------------------------------------------------------- kill test


def _job(factory: sessionmaker[Session], job_id: int) -> Job:
    with factory() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _result_counts(factory: sessionmaker[Session]) -> dict[str, int]:
    """Row counts of the (only) category's results, checked for duplicates."""
    with factory() as s:
        segmentations = s.scalars(select(Segmentation)).all()
        mesh_ids = [seg.mesh_id for seg in segmentations]
        (model,) = s.scalars(select(ClusterModel)).all()
        counts = {
            "segmentations": len(segmentations),
            "segments": s.scalar(select(func.count(Segment.id))),
            "clusters": s.scalar(select(func.count(Cluster.id))),
            "cluster_models": 1,
        }
        labels = sum(len(np.unique(seg.labels)) for seg in segmentations)
        assert len(set(mesh_ids)) == len(mesh_ids)  # one segmentation per mesh
        assert counts["segments"] == labels
        assert counts["clusters"] == model.n_components
    return counts


def test_worker_killed_mid_job_is_redelivered(
    db_url: str, db_engine: Engine, tmp_path: Path, procs: Procs
) -> None:
    upgrade(db_engine)
    factory = make_sessionmaker(db_engine)
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", {"seed": 0, "segmentation": {"d2_samples": SLOW_D2}})
        for name, data in mug_off(3, 1200):
            add_mesh(s, cat, name, data, "off")
        payload = SegmentCategory(category_id=cat.id)
        job_id = enqueue(s, payload).id
    env = _env(db_url, tmp_path, SEGXFER_LEASE_SECONDS="2")

    # Worker A claims the job; killed once it reported progress, before the end.
    a = procs.start("worker-a", WORKER_ARGV, env)

    def a_mid_job() -> Job | None:
        job = _job(factory, job_id)
        mine = job.status == JobStatus.RUNNING and _pid_of(job.lease_owner) == a.pid
        return job if mine and job.progress > 0 else None

    _poll("worker A to report progress", a_mid_job, procs, timeout=60)
    a.kill()
    killed = _job(factory, job_id)
    assert killed.status == JobStatus.RUNNING and killed.attempts == 1
    assert _pid_of(killed.lease_owner) == a.pid and 0 < killed.progress < 0.95, killed.progress
    with factory() as s:
        assert s.scalar(select(func.count(Segmentation.id))) == 0  # nothing written yet

    # Worker B claims it again once A's lease lapses, and completes it.
    b = procs.start("worker-b", WORKER_ARGV, env)

    def finished() -> Job | None:
        job = _job(factory, job_id)
        return job if job.status.value in FINISHED else None

    done = _poll("worker B to finish the job", finished, procs, timeout=60)
    assert done.status == JobStatus.SUCCEEDED, done.error
    assert done.attempts == 2 and _pid_of(done.lease_owner) == b.pid
    counts = _result_counts(factory)
    assert counts["segmentations"] == 3 and counts["clusters"] >= 1
    assert counts["segments"] == done.result["segments"]
    assert counts["clusters"] == done.result["clusters"]
    b.stop()

    # The same payload again, as a new job run in this process: the same row counts.
    with session_scope(factory) as s:
        again_id = enqueue(s, payload).id
    worker = make_worker(factory, Settings(database_url=db_url), poll_interval=0.1)
    assert worker.run_once()
    again = _job(factory, again_id)
    assert again.status == JobStatus.SUCCEEDED and again.attempts == 1, again.error
    assert _result_counts(factory) == counts


# --------------------------------------------------------------------------- first start

#: Import, say so (a file), wait for the go file, then migrate: the upgrades start together.
UPGRADE_ON_GO = """
import sys, time
from pathlib import Path
from segxferd.store.db import upgrade
url, ready, go = sys.argv[1:]
Path(ready).touch()
deadline = time.monotonic() + 30
while not Path(go).exists() and time.monotonic() < deadline:
    time.sleep(0.002)
upgrade(url)
"""


def test_concurrent_first_upgrades(
    db_url: str, db_engine: Engine, tmp_path: Path, procs: Procs
) -> None:
    """An API and its workers started together on a new database (``segxfer serve`` and
    ``segxfer worker`` both migrate on start): every upgrade succeeds, once."""
    n = 3
    go = tmp_path / "go"
    ups = [
        procs.start(
            f"upgrade-{i}",
            [sys.executable, "-c", UPGRADE_ON_GO, db_url, str(tmp_path / f"ready-{i}"), str(go)],
            _env(db_url, tmp_path),
            service=False,
        )
        for i in range(n)
    ]

    def all_ready() -> bool | None:
        return all((tmp_path / f"ready-{i}").exists() for i in range(n)) or None

    _poll("the upgrade processes to start", all_ready, procs, timeout=60)
    go.touch()
    codes = [p.popen.wait(timeout=60) for p in ups]
    failed = "; ".join(
        f"{p.name}: {[ln for ln in p.tail(60).splitlines() if 'Error' in ln][-1:]}"
        for p in ups
        if p.popen.returncode
    )
    assert codes == [0] * n, failed
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    with db_engine.connect() as conn:
        assert MigrationContext.configure(conn).get_current_revision() == head
