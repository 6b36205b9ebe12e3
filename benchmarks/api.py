"""The service's targets over real HTTP: grasp queries under load, a category upload
until clustered, and the propagation of one new grasp.

1. **Query** (``--part query``): a store with ``--grasps`` grasps (default 100,000) on
   20 meshes, a third labelled ``pour``, is served by a real uvicorn process (one
   worker process, no access log). Requests are ``GET /v1/meshes/{random}/grasps?
   label=pour&limit=50`` over ``--clients`` keep-alive connections (default 50) from
   an asyncio load generator in this process:

   - *closed loop*: every connection sends its next request as soon as the last one
     answered, for ``--seconds``: the throughput, and the latencies at saturation;
   - *open loop* at ``--rate`` requests/s (default 300, the target): requests are
     scheduled at fixed intervals and handed to a free connection; latency is from
     the *scheduled* time to the last byte, so queueing counts (no coordinated
     omission). This is the target's p50/p99.

   On SQLite (a file, WAL) and on Postgres (a fresh database on
   ``--pg-url``; skipped with the reason when unreachable). Each phase also reports
   the CPU per request of the server (every uvicorn process), of the Postgres
   backends serving its database and of this generator: they share the cores.
   ``--reuse-store DIR`` keeps the populated stores for the next run;
   ``--processes`` uvicorn worker processes; ``--auth-key`` sends a read key
   (keys required) instead of serving open; ``--env NAME=VALUE`` sets the API's
   settings.
2. **Upload** (``--part upload``): ``segxfer``'s API with its in-process worker
   (SQLite, ``SEGXFER_N_JOBS=2``) in a uvicorn process; the 20 PSB cups (``--psb``,
   ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``; skipped when absent) uploaded in
   one multipart request to a new category (``physical_size`` 0.15 m); timed until
   its ``segment_category`` job has succeeded (segmented and clustered).
   Then until the ``align_category`` job it queues (every same-cluster segment pair
   registered once and stored) has succeeded.
3. **Propagation** (same server, after 2): one grasp sampled offline on the first
   cup is added with ``propagate=true``; timed from the POST until its
   ``propagate_grasps`` job has succeeded, with the job's own run time.
4. **Start** (``--part start``, only when asked): spawn to the first ``/readyz`` 200
   on a migrated SQLite store, and the import of ``segxferd.service``.

    python benchmarks/api.py
    python benchmarks/api.py --part query --grasps 20000 --seconds 5
    python benchmarks/api.py --part query --grasps 1000000 --reuse-store /tmp/stores
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

N_MESHES = 20


# --------------------------------------------------------------------------- server


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def server(env: dict[str, str], worker: bool, processes: int = 1):
    """uvicorn serving segxferd.service:create_service on ``env`` (``processes`` workers):
    its base URL."""
    with server_process(env, worker, processes) as (url, _pid):
        yield url


@contextmanager
def server_process(env: dict[str, str], worker: bool, processes: int = 1):
    """As :func:`server`: ``(base URL, pid of the uvicorn process)``."""
    port = _free_port()
    full = {**os.environ, **env}
    full.setdefault("SEGXFER_POLL_SECONDS", "0.2")
    cmd = [
        sys.executable,
        "-m",
        "uvicorn",
        "benchmarks.api:_app" if not worker else "segxferd.service:create_service",
        "--factory",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--log-level",
        "warning",
        "--no-access-log",
        "--workers",
        str(processes),
    ]
    proc = subprocess.Popen(cmd, env=full, cwd=Path(__file__).resolve().parents[1])
    url = f"http://127.0.0.1:{port}"
    try:
        import httpx

        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start (exit {proc.poll()})")
            time.sleep(0.2)
        yield url, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()


def sqlite_service_env(folder: Path, n_jobs: int) -> dict[str, str]:
    """The environment of a service with its own SQLite file and data under ``folder``,
    ``n_jobs`` worker processes and uploads up to 1 GiB (a whole PSB category)."""
    return {
        "SEGXFER_DATABASE_URL": f"sqlite:///{folder / 'service.db'}",
        "SEGXFER_DATA_DIR": str(folder),
        "SEGXFER_N_JOBS": str(n_jobs),
        "SEGXFER_MAX_UPLOAD_BYTES": str(1 << 30),
    }


def _app():
    """The API without a worker (what the query benchmark serves)."""
    from segxferd.service import create_service

    return create_service(worker=False)


# --------------------------------------------------------------------------- store


def populate(url: str, n_grasps: int, seed: int = 0) -> list[int]:
    """Migrate ``url`` and fill it with 20 meshes and ``n_grasps`` grasps; mesh ids."""
    from sqlalchemy import insert

    from segxferd.store.db import make_engine, session_scope, upgrade
    from segxferd.store.models import Category, Grasp, Label, Mesh

    rng = np.random.default_rng(seed)
    engine = make_engine(url)
    upgrade(engine)
    box_v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    box_f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    with session_scope(engine) as s:
        cat = Category(name="bench", params={})
        s.add(cat)
        s.flush()
        meshes = []
        for i in range(N_MESHES):
            m = Mesh(
                category_id=cat.id,
                name=f"mesh_{i:02d}.off",
                sha256=f"{i:064x}",
                format="off",
                n_vertices=4,
                n_faces=4,
                bbox_min=box_v.min(0),
                bbox_max=box_v.max(0),
                data=b"",
                vertices=box_v,
                faces=box_f,
            )
            s.add(m)
            meshes.append(m)
        s.flush()
        mesh_ids = [m.id for m in meshes]
    batch = 5000
    next_id = 1
    for start in range(0, n_grasps, batch):
        n = min(batch, n_grasps - start)
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        rows = [
            {
                "id": next_id + k,
                "mesh_id": mesh_ids[(start + k) % N_MESHES],
                "kind": "sampled",
                "c1_face": 0,
                "c2_face": 1,
                "barycentrics": np.full((2, 3), 1 / 3),
                "center": rng.random(3),
                "axis": axes[k],
                "width": 0.05,
                "robustness": float(rng.random()),
            }
            for k in range(n)
        ]
        labels = [
            {
                "target": "grasp",
                "grasp_id": r["id"],
                "name": "pour" if r["id"] % 3 == 0 else "handover",
                "kind": "task",
            }
            for r in rows
        ]
        with engine.begin() as conn:
            conn.execute(insert(Grasp), rows)
            conn.execute(insert(Label), labels)
        next_id += n
    if engine.dialect.name == "postgresql":
        with engine.connect() as conn:
            conn.exec_driver_sql("ANALYZE")
            conn.commit()
    engine.dispose()
    return mesh_ids


# --------------------------------------------------------------------------- load


class Conn:
    """One keep-alive HTTP/1.1 connection (a minimal client: the generator must cost
    far less CPU than the server it measures)."""

    def __init__(self, host: str, port: int, token: str | None = None):
        self.host, self.port = host, port
        self.extra = f"Authorization: Bearer {token}\r\n" if token else ""
        self.reader = self.writer = None

    async def open(self) -> None:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)

    async def get(self, path: str) -> int:
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n{self.extra}\r\n".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = 0
        for line in head.split(b"\r\n"):
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        await self.reader.readexactly(length)
        return status


async def _connect(conns: list[Conn]) -> None:
    """Open the connections one by one, a few ms apart, as independent clients would
    (a burst of 50 connects lands on whichever server process wakes first)."""
    for c in conns:
        await c.open()
        await asyncio.sleep(0.005)


def _paths(mesh_ids: list[int], n: int, seed: int) -> list[str]:
    r = random.Random(seed)
    return [f"/v1/meshes/{r.choice(mesh_ids)}/grasps?label=pour&limit=50" for _ in range(n)]


async def closed_loop(
    url: str, mesh_ids, clients: int, seconds: float, token: str | None = None
) -> dict:
    host, port = url.split("//")[1].split(":")
    conns = [Conn(host, int(port), token) for _ in range(clients)]
    await _connect(conns)
    latencies: list[float] = []
    errors = 0
    all_paths = [_paths(mesh_ids, 1000, k) for k in range(clients)]
    stop = time.perf_counter() + seconds

    async def run(c: Conn, k: int) -> None:
        nonlocal errors
        paths = all_paths[k]
        i = 0
        while time.perf_counter() < stop:
            t0 = time.perf_counter()
            if await c.get(paths[i % len(paths)]) != 200:
                errors += 1
            latencies.append(time.perf_counter() - t0)
            i += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(run(c, k) for k, c in enumerate(conns)))
    wall = time.perf_counter() - t0
    for c in conns:
        c.writer.close()
    return _summary(latencies, wall, errors)


async def open_loop(
    url: str, mesh_ids, clients: int, rate: float, seconds: float, token: str | None = None
) -> dict:
    host, port = url.split("//")[1].split(":")
    conns = [Conn(host, int(port), token) for _ in range(clients)]
    await _connect(conns)
    free: asyncio.Queue[Conn] = asyncio.Queue()
    for c in conns:
        free.put_nowait(c)
    n = int(rate * seconds)
    paths = _paths(mesh_ids, n, 1)
    latencies: list[float] = []
    errors = 0
    start = time.perf_counter() + 0.1

    async def one(i: int) -> None:
        nonlocal errors
        scheduled = start + i / rate
        c = await free.get()
        try:
            if await c.get(paths[i]) != 200:
                errors += 1
        finally:
            free.put_nowait(c)
        latencies.append(time.perf_counter() - scheduled)

    tasks = []
    for i in range(n):
        delay = start + i / rate - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(i)))
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - start
    for c in conns:
        c.writer.close()
    return _summary(latencies, wall, errors)


def _summary(latencies: list[float], wall: float, errors: int) -> dict:
    a = np.asarray(latencies) * 1000.0
    return {
        "requests": len(a),
        "errors": errors,
        "rps": len(a) / wall,
        "p50_ms": float(np.percentile(a, 50)),
        "p90_ms": float(np.percentile(a, 90)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


class CpuMeter:
    """CPU seconds spent by the server (uvicorn and its worker processes), by the
    Postgres backends serving the benchmark's database, and by this load generator,
    over one phase: each side's cost per request, since all share the 2 cores."""

    def __init__(self, server_pid: int, database: str | None):
        import psutil

        self._psutil = psutil
        self.server = psutil.Process(server_pid)
        self.database = database

    def _server_cpu(self) -> float:
        total = 0.0
        for p in [self.server, *self.server.children(recursive=True)]:
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except self._psutil.NoSuchProcess:
                pass
        return total

    def _postgres_cpu(self) -> float:
        if self.database is None:
            return 0.0
        total = 0.0
        for p in self._psutil.process_iter(["cmdline"]):
            cmd = " ".join(p.info["cmdline"] or ())
            # A backend's title: "postgres: <user> <database> <client> <state>".
            if cmd.startswith("postgres: ") and f" {self.database} " in cmd:
                try:
                    t = p.cpu_times()
                    total += t.user + t.system
                except self._psutil.NoSuchProcess:
                    pass
        return total

    def measure(self, phase) -> dict:
        """Run ``phase()`` (returns a summary dict) and add the CPU ms per request."""
        s0, p0, g0 = self._server_cpu(), self._postgres_cpu(), time.process_time()
        out = phase()
        s1, p1, g1 = self._server_cpu(), self._postgres_cpu(), time.process_time()
        n = max(out["requests"], 1)
        out["server_cpu_ms"] = (s1 - s0) * 1000 / n
        out["postgres_cpu_ms"] = (p1 - p0) * 1000 / n if self.database else None
        out["generator_cpu_ms"] = (g1 - g0) * 1000 / n
        return out


def _stored(url: str) -> tuple[int, list[int]] | None:
    """``(grasps, mesh ids)`` of the store at ``url``, or None when it has no schema yet."""
    from sqlalchemy import text
    from sqlalchemy.exc import SQLAlchemyError

    from segxferd.store.db import make_engine

    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            n = int(conn.execute(text("SELECT count(*) FROM grasps")).scalar_one())
            ids = list(conn.execute(text("SELECT id FROM meshes ORDER BY id")).scalars())
            return n, ids
    except SQLAlchemyError:
        return None
    finally:
        engine.dispose()


def _bench_key(url: str) -> str:
    """A new read-scope API key in the store at ``url`` (so the service requires keys)."""
    from segxferd.store.db import make_engine, session_scope
    from segxferd.store.keys import create_key

    engine = make_engine(url)
    with session_scope(engine) as s:
        _, token = create_key(s, "benchmark", "read")
    engine.dispose()
    return token


def _drop_bench_keys(url: str) -> None:
    """Delete the keys :func:`_bench_key` made, so a reused store serves open again."""
    from sqlalchemy import delete

    from segxferd.store.db import make_engine, session_scope
    from segxferd.store.models import ApiKey

    engine = make_engine(url)
    with session_scope(engine) as s:
        s.execute(delete(ApiKey).where(ApiKey.name == "benchmark"))
    engine.dispose()


def bench_query(args, backend: str) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        keep = args.reuse_store is not None
        database = None
        if backend == "sqlite":
            folder = Path(args.reuse_store) if keep else Path(tmp)
            folder.mkdir(parents=True, exist_ok=True)
            url = f"sqlite:///{folder / f'bench_{args.grasps}.db'}"
            cleanup = None
        else:
            from sqlalchemy.exc import OperationalError, ProgrammingError

            from segxferd.store.db import make_engine

            admin = make_engine(
                args.pg_url, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3}
            )
            name = (
                f"segxfer_bench_{args.grasps}" if keep else f"segxfer_bench_{secrets.token_hex(4)}"
            )
            try:
                with admin.connect() as conn:
                    conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
            except ProgrammingError:
                if not keep:
                    raise
            except OperationalError as exc:
                print(f"postgres: skipped, not reachable at {args.pg_url}: {exc.orig}")
                return None
            url = args.pg_url.rsplit("/", 1)[0] + f"/{name}"
            database = name

            def cleanup() -> None:
                if not keep:
                    with admin.connect() as conn:
                        conn.exec_driver_sql(f'DROP DATABASE "{name}" WITH (FORCE)')
                admin.dispose()

        try:
            stored = _stored(url) if keep else None
            if stored is not None and stored[0] == args.grasps:
                mesh_ids = stored[1]
                print(f"{backend}: reusing the store of {args.grasps} grasps at {url}")
            else:
                if stored is not None:
                    raise SystemExit(f"{url} holds {stored[0]} grasps, not {args.grasps}")
                t0 = time.perf_counter()
                mesh_ids = populate(url, args.grasps)
                print(f"{backend}: {args.grasps} grasps stored in {time.perf_counter() - t0:.1f} s")
            token = _bench_key(url) if args.auth_key else None
            env = {"SEGXFER_DATABASE_URL": url, "SEGXFER_DATA_DIR": tmp, **_server_env(args)}
            with server_process(env, worker=False, processes=args.processes) as (base, pid):
                meter = CpuMeter(pid, database)
                # Warm up (connections, caches), then measure.
                asyncio.run(closed_loop(base, mesh_ids, args.clients, 1.0, token))
                closed = meter.measure(
                    lambda: asyncio.run(
                        closed_loop(base, mesh_ids, args.clients, args.seconds, token)
                    )
                )
                opened = meter.measure(
                    lambda: asyncio.run(
                        open_loop(base, mesh_ids, args.clients, args.rate, args.seconds, token)
                    )
                )
        finally:
            if keep and args.auth_key:
                _drop_bench_keys(url)
            if cleanup is not None:
                cleanup()
    return {"backend": backend, "closed": closed, "open": opened}


def _server_env(args) -> dict[str, str]:
    """``--env NAME=VALUE`` settings for the served API."""
    out = {}
    for item in args.env:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--env {item!r}: expected NAME=VALUE")
        out[name] = value
    return out


# --------------------------------------------------------------------------- start


def _import_seconds() -> float:
    """Seconds a fresh interpreter takes to import the API's composition root."""
    code = (
        "import time; t = time.perf_counter(); import segxferd.service; "
        "print(time.perf_counter() - t)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    return float(out.stdout.strip().splitlines()[-1])


def bench_start(args) -> dict:
    """The API's start: from spawning uvicorn to the first ``/readyz`` 200, on a SQLite
    store that is migrated already (the first run migrates it and is not counted), and
    the import of ``segxferd.service`` alone; ``--start-runs`` times each."""
    import httpx

    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, **sqlite_service_env(Path(tmp), 1)}
        starts = []
        for i in range(args.start_runs + 1):
            port = _free_port()
            t0 = time.perf_counter()
            proc = subprocess.Popen(
                [
                    *(sys.executable, "-m", "uvicorn", "benchmarks.api:_app", "--factory"),
                    *("--port", str(port), "--log-level", "warning"),
                ],
                env=env,
                cwd=Path(__file__).resolve().parents[1],
            )
            try:
                while True:
                    try:
                        if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).is_success:
                            break
                    except httpx.HTTPError:
                        pass
                    if proc.poll() is not None:
                        raise RuntimeError(f"server did not start (exit {proc.poll()})")
                    time.sleep(0.02)
                if i > 0:
                    starts.append(time.perf_counter() - t0)
            finally:
                proc.terminate()
                proc.wait(timeout=20)
    imports = [_import_seconds() for _ in range(args.start_runs)]
    return {"start_s": starts, "import_s": imports}


# --------------------------------------------------------------------------- upload


def _wait_job(client, job_id: int, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['status']} after {timeout} s")
        time.sleep(0.05)


def bench_upload(args) -> dict | None:
    import httpx

    from segxfer.datasets.psb import find_psb_root, list_models

    root = find_psb_root(args.psb)
    if root is None:
        print("upload: skipped, PSB not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb)")
        return None
    models = list_models(root, "cup")
    files = [
        ("files", (Path(m.mesh_path).name, Path(m.mesh_path).read_bytes(), "text/plain"))
        for m in models
    ]
    with tempfile.TemporaryDirectory() as tmp:
        env = sqlite_service_env(Path(tmp), args.n_jobs)
        with server(env, worker=True) as base, httpx.Client(base_url=base, timeout=600) as client:
            cat = client.post(
                "/v1/categories",
                json={"name": "cups", "params": {"seed": 0, "physical_size": 0.15}},
            ).json()
            t0 = time.perf_counter()
            resp = client.post(f"/v1/categories/{cat['id']}/meshes", files=files)
            resp.raise_for_status()
            t_upload = time.perf_counter() - t0
            job = _wait_job(client, resp.json()["jobs"][0]["id"], 900)
            t_total = time.perf_counter() - t0
            if job["status"] != "succeeded":
                raise RuntimeError(f"segment_category {job['status']}: {job['error']}")
            aligns = client.get(
                "/v1/jobs", params={"category": cat["id"], "kind": "align_category"}
            ).json()["items"]
            align = _wait_job(client, aligns[0]["id"], 900)
            t_aligned = time.perf_counter() - t0
            counts = client.get(f"/v1/categories/{cat['id']}").json()["counts"]
            out = {
                "meshes": len(files),
                "upload_s": t_upload,
                "until_clustered_s": t_total,
                "job_run_s": _run_seconds(job),
                "until_aligned_s": t_aligned,
                "align_run_s": _run_seconds(align),
                "align_result": align["result"],
                "counts": counts,
            }
            out["propagation"] = bench_propagation(client, resp.json()["meshes"][0]["id"])
    return out


def _run_seconds(job: dict) -> float | None:
    from datetime import datetime

    if not job.get("started_at") or not job.get("finished_at"):
        return None
    return (
        datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(job["started_at"])
    ).total_seconds()


def bench_propagation(client, mesh_id: int) -> dict:
    """Sample one grasp offline on the mesh (metres, as stored), add it, time its job."""
    from segxfer.grasp import GripperSpec
    from segxfer.io import load_mesh
    from segxfer.sampling import SamplerParams, sample_antipodal_grasps

    mesh = client.get(f"/v1/meshes/{mesh_id}").json()
    data = client.get(f"/v1/meshes/{mesh_id}/file").content
    m = load_mesh(data, file_type=mesh["format"])
    vertices = np.asarray(m.vertices) * mesh["scale"]
    import trimesh

    tm = trimesh.Trimesh(vertices, np.asarray(m.faces), process=False)
    found = sample_antipodal_grasps(tm, 1, GripperSpec(), SamplerParams(), seed=0)
    grasp = found.grasps[0]
    center, axis = grasp.center, grasp.axis
    body = {"grasps": [{"center": center.tolist(), "axis": axis.tolist()}], "propagate": True}
    t0 = time.perf_counter()
    resp = client.post(f"/v1/meshes/{mesh_id}/grasps", json=body)
    resp.raise_for_status()
    job = _wait_job(client, resp.json()["job"]["id"], 300)
    total = time.perf_counter() - t0
    if job["status"] != "succeeded":
        raise RuntimeError(f"propagate_grasps {job['status']}: {job['error']}")
    return {"until_propagated_s": total, "job_run_s": _run_seconds(job), "result": job["result"]}


# --------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=["all", "query", "upload", "start"], default="all")
    p.add_argument("--start-runs", type=int, default=3, help="API starts timed (--part start)")
    p.add_argument("--grasps", type=int, default=100_000)
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--rate", type=float, default=300.0)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--backends", default="sqlite,postgresql")
    p.add_argument(
        "--pg-url",
        default=os.environ.get(
            "SEGXFER_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
        ),
    )
    p.add_argument("--processes", type=int, default=1, help="uvicorn worker processes")
    p.add_argument(
        "--auth-key",
        action="store_true",
        help="create a read key and send it (keys required), instead of an open service",
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a setting of the served API (repeatable), e.g. SEGXFER_THREADS=4",
    )
    p.add_argument(
        "--reuse-store",
        default=None,
        metavar="DIR",
        help="keep the query stores (SQLite in DIR, Postgres database segxfer_bench_N) "
        "and reuse one that holds --grasps grasps already",
    )
    p.add_argument("--psb", default=None)
    p.add_argument("--n-jobs", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = p.parse_args(argv)

    print(
        f"# segxfer API benchmark — {time.strftime('%Y-%m-%d')}, {platform.platform()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    )
    results: dict = {}
    if args.part in ("all", "query"):
        results["query"] = []
        for backend in args.backends.split(","):
            r = bench_query(args, backend)
            if r is None:
                continue
            results["query"].append(r)
        print(
            f"\n## Grasp query: {args.grasps} grasps, {args.clients} connections, label filter, limit 50\n"
        )
        print(
            f"(uvicorn processes {args.processes}, {'API key sent' if args.auth_key else 'open service'}"
            f"{', ' + ' '.join(args.env) if args.env else ''}; CPU ms per request of the "
            "server, of Postgres's backends and of this generator)\n"
        )
        print(
            "| backend | load | requests | rps | p50 ms | p90 ms | p99 ms | max ms | errors "
            "| server CPU ms | Postgres CPU ms | generator CPU ms |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in results["query"]:
            for mode, label in (("closed", "closed loop"), ("open", f"open loop {args.rate:g}/s")):
                s = r[mode]
                pg = "–" if s["postgres_cpu_ms"] is None else f"{s['postgres_cpu_ms']:.2f}"
                print(
                    f"| {r['backend']} | {label} | {s['requests']} | {s['rps']:.0f} | {s['p50_ms']:.2f} | {s['p90_ms']:.2f} | {s['p99_ms']:.2f} | {s['max_ms']:.1f} | {s['errors']} "
                    f"| {s['server_cpu_ms']:.2f} | {pg} | {s['generator_cpu_ms']:.2f} |"
                )
    if args.part == "start":
        r = results["start"] = bench_start(args)
        print("\n## API start (SQLite, migrated store, no worker)\n")
        print("| measure | runs (s) | median s |")
        print("|---|---|---|")
        for key, label in (
            ("start_s", "spawn to first /readyz 200"),
            ("import_s", "import segxferd.service"),
        ):
            runs = ", ".join(f"{v:.2f}" for v in r[key])
            print(f"| {label} | {runs} | {float(np.median(r[key])):.2f} |")
    if args.part in ("all", "upload"):
        r = bench_upload(args)
        if r is not None:
            results["upload"] = r
            print("\n## PSB cup category over HTTP (SQLite, in-process worker)\n")
            print("| step | seconds |")
            print("|---|---|")
            print(f"| upload of {r['meshes']} meshes (one request) | {r['upload_s']:.1f} |")
            print(
                f"| until segmented and clustered (from the upload) | {r['until_clustered_s']:.1f} |"
            )
            print(f"| of which the segment_category job ran | {r['job_run_s']:.1f} |")
            print(
                f"| until every same-cluster segment pair is aligned (align_category) | {r['until_aligned_s']:.1f} |"
            )
            print(f"| of which the align_category job ran | {r['align_run_s']:.1f} |")
            pr = r["propagation"]
            print(
                f"| one new grasp until propagated (POST to job done) | {pr['until_propagated_s']:.2f} |"
            )
            print(f"| of which the propagate_grasps job ran | {pr['job_run_s']:.2f} |")
            print(
                f"\ncounts: {json.dumps(r['counts'])}; alignment: {json.dumps(r['align_result'])}; propagation: {json.dumps(pr['result'])}"
            )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
