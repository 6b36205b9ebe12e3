"""Readers, writers and uploads at once on Postgres, with a worker, the API and the
database killed or restarted during the run: throughput, latency, errors, row audit.

The service is what a lab deploys: a ``segxfer serve --no-worker`` API process and two
``segxfer worker`` processes on a fresh Postgres database (``--pg-url``'s server, a
database created for the run and dropped after it). Setup (untimed): a category of
three synthetic mugs is uploaded and processed, and grasps are sampled on each mug to
give the writers valid grasp specs.

Load, for ``--seconds`` (default 75), from threads of this process, each with its own
keep-alive httpx client and no retries:

* ``--readers`` threads (default 3): ``GET /v1/meshes/{id}/grasps?limit=50`` and, one
  in five, ``GET /v1/categories/{id}``;
* ``--writers`` threads (default 2): ``POST /v1/meshes/{id}/grasps`` of one grasp with
  a unique task label (one in four with ``propagate``: a ``propagate_grasps`` job),
  then ``POST /v1/grasps/{id}/labels`` with another unique label;
* one uploader: a new category of three mugs at the start (``segment_category`` and
  ``align_category`` run through the faults), then a new mug into the processed
  category every ``--upload-every`` seconds (``add_mesh`` jobs).

Faults (fractions of ``--seconds``): at 0.2 one worker is ``kill -9``-ed and started
again; at 0.45 the API is ``kill -9``-ed and started again; at 0.7 Postgres is
restarted (``pg_ctlcluster --skip-systemctl-redirect <version> main restart``; the
script makes sure the cluster is up at the end whatever happens). Jobs' leases are
``--lease`` seconds (default 10), so a killed worker's job is redelivered soon.

Then, once every job has ended (at most ``--drain`` seconds), the audit reads the
database directly: every acknowledged write (a 2xx answer) present exactly once
(grasps and labels by their unique label, meshes by their sha256), unacknowledged
ones (the connection failed, the answer was an error) at most once, no duplicate rows
from redelivered jobs (segmentations per mesh, transfers per source and target,
transferred grasps without their transfer), every job terminal. Connection errors
(refused or reset while the API is down) are counted apart from error answers.

    python benchmarks/load.py                 # ~3 minutes with setup and drain
    python benchmarks/load.py --seconds 30 --json load.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import platform
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import trimesh
from sqlalchemy import make_url, text

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from segxfer.datasets.synthetic import make_category  # noqa: E402
from segxferd.store.db import make_engine  # noqa: E402

log = logging.getLogger("benchmarks.load")

PG_URL = os.environ.get("SEGXFER_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
PARAMS = {"seed": 0, "robustness": {"n_samples": 10}}
FINAL = {"succeeded", "failed", "cancelled"}
#: Seconds a client waits after a connection error before its next request.
BACKOFF = 0.2


# --------------------------------------------------------------------------- processes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Service:
    """The API process and the worker processes, started, killed and restarted by name."""

    def __init__(self, env: dict[str, str], logs: Path, port: int) -> None:
        self.env = {**os.environ, **env, "PYTHONPATH": str(REPO)}
        self.logs = logs
        self.port = port
        self.procs: dict[str, subprocess.Popen] = {}
        self.starts: Counter[str] = Counter()

    def _cmd(self, name: str) -> list[str]:
        base = [sys.executable, "-m", "segxferd.cli"]
        if name == "api":
            return [
                *base,
                "serve",
                "--no-worker",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--log-level",
                "warning",
            ]
        return [*base, "worker", "--log-level", "warning"]

    def start(self, name: str) -> None:
        self.starts[name] += 1
        out = (self.logs / f"{name}-{self.starts[name]}.log").open("wb")
        self.procs[name] = subprocess.Popen(
            self._cmd(name), env=self.env, cwd=REPO, stdout=out, stderr=subprocess.STDOUT
        )

    def kill(self, name: str) -> None:
        """``kill -9``: no chance to finish a request or a job."""
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait()

    def wait_ready(self, timeout: float = 60) -> float:
        """Seconds until ``/readyz`` answers 200."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.procs["api"].poll() is not None:
                raise RuntimeError(
                    f"the API exited {self.procs['api'].returncode} (see {self.logs})"
                )
            with suppress(httpx.HTTPError):
                if httpx.get(f"{self.url}/readyz", timeout=2).status_code == 200:
                    return time.monotonic() - t0
            time.sleep(0.1)
        raise TimeoutError(f"the API was not ready after {timeout} s (see {self.logs})")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _pg_cluster() -> list[str]:
    versions = sorted(os.listdir("/etc/postgresql"))
    return ["pg_ctlcluster", "--skip-systemctl-redirect", versions[-1], "main"]


def restart_postgres() -> float:
    """Restart the local cluster; seconds the command took."""
    t0 = time.monotonic()
    subprocess.run([*_pg_cluster(), "restart"], check=True, capture_output=True)
    return time.monotonic() - t0


def ensure_postgres_up() -> None:
    """Start the cluster if it is not running (the run must never leave it down)."""
    status = subprocess.run([*_pg_cluster(), "status"], capture_output=True, check=False)
    if status.returncode != 0:
        subprocess.run([*_pg_cluster(), "start"], check=False, capture_output=True)


# --------------------------------------------------------------------------- load


@dataclass
class Stats:
    """Latencies and outcomes per request type (shared by the threads, under a lock)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    latency: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    outcomes: dict[str, Counter] = field(default_factory=lambda: defaultdict(Counter))

    def record(self, kind: str, seconds: float, outcome: str) -> None:
        with self.lock:
            self.outcomes[kind][outcome] += 1
            if outcome.startswith("2"):
                self.latency[kind].append(seconds)


@dataclass
class Ledger:
    """What the writers sent: acknowledged (2xx) and unknown outcomes, by marker."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    acked: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))
    unknown: dict[str, set[str]] = field(default_factory=lambda: defaultdict(set))

    def note(self, kind: str, marker: str, resp: httpx.Response | Exception) -> bool:
        """File ``marker`` by its answer; True when acknowledged (2xx). A refused
        connection never reached the server (not filed); any other failure (a reset,
        a timeout, an error answer) may still have written the row."""
        ok = isinstance(resp, httpx.Response) and resp.is_success
        if not isinstance(resp, httpx.ConnectError):
            with self.lock:
                (self.acked if ok else self.unknown)[kind].add(marker)
        return ok


def _call(
    stats: Stats, kind: str, client: httpx.Client, method: str, path: str, **kw
) -> httpx.Response | Exception:
    """One request; records its latency and outcome (the status, or the exception's
    type); returns the answer or the exception."""
    t0 = time.perf_counter()
    try:
        resp = client.request(method, path, **kw)
    except httpx.HTTPError as exc:
        stats.record(kind, time.perf_counter() - t0, f"conn:{type(exc).__name__}")
        time.sleep(BACKOFF)  # the API is down: do not spin (it needs the CPU to start)
        return exc
    stats.record(kind, time.perf_counter() - t0, str(resp.status_code))
    return resp


def reader(url: str, stop: threading.Event, stats: Stats, meshes: list[int], cat: int, seed: int):
    rng = np.random.default_rng(seed)
    with httpx.Client(base_url=url, timeout=10) as client:
        while not stop.is_set():
            if rng.random() < 0.2:
                _call(stats, "GET category", client, "GET", f"/v1/categories/{cat}")
            else:
                mesh = int(rng.choice(meshes))
                _call(stats, "GET grasps", client, "GET", f"/v1/meshes/{mesh}/grasps?limit=50")


def writer(url: str, stop, stats: Stats, ledger: Ledger, specs, run: str, index: int):
    rng = np.random.default_rng(1000 + index)
    n = 0
    with httpx.Client(base_url=url, timeout=15) as client:
        while not stop.is_set():
            n += 1
            mesh, spec = specs[int(rng.integers(len(specs)))]
            marker = f"ld-{run}-w{index}-{n}"
            body = {"grasps": [spec], "labels": [marker], "propagate": n % 4 == 0}
            resp = _call(
                stats, "POST grasps", client, "POST", f"/v1/meshes/{mesh}/grasps", json=body
            )
            if not ledger.note("grasp", marker, resp):
                continue
            grasp_id = resp.json()["grasps"][0]["id"]
            label = f"lb-{run}-w{index}-{n}"
            path = f"/v1/grasps/{grasp_id}/labels"
            resp = _call(stats, "POST label", client, "POST", path, json={"name": label})
            ledger.note("label", label, resp)


def _off(m) -> tuple[str, bytes]:
    data = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
    return f"{m.name}.off", data.encode() if isinstance(data, str) else data


def uploader(url: str, stop, stats: Stats, ledger: Ledger, cat: int, run: str, every: float):
    with httpx.Client(base_url=url, timeout=60) as client:
        body = {"name": f"load-{run}-new", "params": PARAMS}
        resp = _call(stats, "POST category", client, "POST", "/v1/categories", json=body)
        if isinstance(resp, httpx.Response) and resp.status_code == 201:
            files = [_off(m) for m in make_category("mug", 3, seed=7, target_faces=600)]
            _upload(client, stats, ledger, resp.json()["id"], files)
        k = 0
        while not stop.wait(every):
            k += 1
            (mug,) = make_category("mug", 1, seed=100 + k, target_faces=600)
            name, data = _off(mug)
            _upload(client, stats, ledger, cat, [(f"extra-{k}-{name}", data)])


def _upload(client, stats, ledger, cat: int, files: list[tuple[str, bytes]]) -> None:
    multipart = [("files", (name, data, "application/octet-stream")) for name, data in files]
    path = f"/v1/categories/{cat}/meshes"
    resp = _call(stats, "POST upload", client, "POST", path, files=multipart)
    for _name, data in files:
        ledger.note("mesh", f"{cat}:{hashlib.sha256(data).hexdigest()}", resp)


# --------------------------------------------------------------------------- setup


def _wait_jobs(url: str, timeout: float) -> dict[str, int]:
    """Poll ``/v1/jobs`` until no job is queued or running; the statuses then."""
    deadline = time.monotonic() + timeout
    while True:
        with suppress(httpx.HTTPError):
            jobs = _all_jobs(url)
            statuses = Counter(j["status"] for j in jobs)
            if all(s in FINAL for s in statuses) or time.monotonic() > deadline:
                return dict(statuses)
        if time.monotonic() > deadline:
            return {"unreachable": 1}
        time.sleep(1)


def _all_jobs(url: str) -> list[dict]:
    out, cursor = [], None
    with httpx.Client(base_url=url, timeout=10) as client:
        while True:
            params = {"limit": 500} | ({"cursor": cursor} if cursor else {})
            page = client.get("/v1/jobs", params=params).raise_for_status().json()
            out += page["items"]
            cursor = page.get("next_cursor")
            if not cursor:
                return out


def setup(url: str) -> tuple[int, list[int], list[tuple[int, dict]]]:
    """A processed category of three mugs with sampled grasps: (category, meshes, specs)."""
    with httpx.Client(base_url=url, timeout=60) as client:
        cat = (
            client.post("/v1/categories", json={"name": "load", "params": PARAMS})
            .raise_for_status()
            .json()["id"]
        )
        files = [
            ("files", (n, d, "application/octet-stream"))
            for n, d in map(_off, make_category("mug", 3, seed=0, target_faces=600))
        ]
        client.post(f"/v1/categories/{cat}/meshes", files=files).raise_for_status()
        statuses = _wait_jobs(url, 300)
        if set(statuses) != {"succeeded"}:
            raise RuntimeError(f"setup jobs did not all succeed: {statuses}")
        meshes = [
            m["id"]
            for m in client.get(f"/v1/categories/{cat}/meshes").raise_for_status().json()["items"]
        ]
        for mesh in meshes:
            body = {"n": 8, "seed": 0, "propagate": False}
            client.post(f"/v1/meshes/{mesh}/grasps/sample", json=body).raise_for_status()
        statuses = _wait_jobs(url, 300)
        if set(statuses) != {"succeeded"}:
            raise RuntimeError(f"sampling jobs did not all succeed: {statuses}")
        specs = []
        for mesh in meshes:
            items = (
                client.get(f"/v1/meshes/{mesh}/grasps", params={"limit": 50})
                .raise_for_status()
                .json()["items"]
            )
            specs += [(mesh, {"center": g["center"], "axis": g["axis"]}) for g in items]
    if not specs:
        raise RuntimeError("sampling gave no grasps to write")
    return cat, meshes, specs


# --------------------------------------------------------------------------- audit


def audit(db_url: str, ledger: Ledger, run: str) -> dict:
    """Acknowledged writes present exactly once, unknown ones at most once, no duplicates."""
    engine = make_engine(db_url)
    out: dict = {}
    try:
        with engine.connect() as conn:

            def counts(sql: str, **params) -> dict[str, int]:
                return {r[0]: r[1] for r in conn.execute(text(sql), params)}

            grasps = counts(
                "SELECT l.name, count(*) FROM labels l JOIN grasps g ON g.id = l.grasp_id "
                "WHERE l.origin_label_id IS NULL AND g.parent_id IS NULL "
                "AND (l.name LIKE :a OR l.name LIKE :b) GROUP BY l.name",
                a=f"ld-{run}-%",
                b=f"lb-{run}-%",
            )
            meshes = counts(
                "SELECT category_id || ':' || sha256, count(*) FROM meshes GROUP BY category_id, sha256"
            )
            found = {"grasp": grasps, "label": grasps, "mesh": meshes}
            for kind in ("grasp", "label", "mesh"):
                acked, unknown = ledger.acked[kind], ledger.unknown[kind] - ledger.acked[kind]
                have = found[kind]
                out[kind] = {
                    "acknowledged": len(acked),
                    "acknowledged_missing": sum(1 for m in acked if have.get(m, 0) == 0),
                    "acknowledged_duplicated": sum(1 for m in acked if have.get(m, 0) > 1),
                    "unacknowledged": len(unknown),
                    "unacknowledged_present": sum(1 for m in unknown if have.get(m, 0) == 1),
                    "unacknowledged_duplicated": sum(1 for m in unknown if have.get(m, 0) > 1),
                }

            def one(sql: str) -> int:
                return int(conn.execute(text(sql)).scalar_one())

            out["duplicates"] = {
                "segmentations_per_mesh": one(
                    "SELECT count(*) FROM (SELECT mesh_id FROM segmentations GROUP BY mesh_id "
                    "HAVING count(*) > 1) d"
                ),
                "meshes_per_sha256": one(
                    "SELECT count(*) FROM (SELECT 1 FROM meshes GROUP BY category_id, sha256 "
                    "HAVING count(*) > 1) d"
                ),
                "transfers_per_source_target": one(
                    "SELECT count(*) FROM (SELECT 1 FROM transfers GROUP BY source_grasp_id, "
                    "target_mesh_id, coalesce(target_segment_id, -1), method "
                    "HAVING count(*) > 1) d"
                ),
                "transferred_grasps_without_transfer": one(
                    "SELECT count(*) FROM grasps g WHERE g.kind = 'transferred' AND NOT EXISTS "
                    "(SELECT 1 FROM transfers t WHERE t.result_grasp_id = g.id)"
                ),
                "label_copies_per_grasp": one(
                    "SELECT count(*) FROM (SELECT 1 FROM labels GROUP BY grasp_id, name, "
                    "coalesce(origin_label_id, -1) HAVING count(*) > 1) d"
                ),
            }
            out["jobs"] = counts("SELECT status, count(*) FROM jobs GROUP BY status")
            out["job_kinds"] = counts(
                "SELECT kind || ':' || status, count(*) FROM jobs GROUP BY kind, status"
            )
            out["jobs_redelivered"] = one("SELECT count(*) FROM jobs WHERE attempts > 1")
            out["failed_jobs"] = [
                {"id": r[0], "kind": r[1], "error": (r[2] or "")[:200]}
                for r in conn.execute(
                    text("SELECT id, kind, error FROM jobs WHERE status = 'failed' ORDER BY id")
                )
            ]
            out["rows"] = {
                t: one(f"SELECT count(*) FROM {t}")
                for t in ("meshes", "segmentations", "grasps", "transfers", "labels", "jobs")
            }
    finally:
        engine.dispose()
    return out


def _ok(report: dict) -> bool:
    a = report["audit"]
    writes = all(
        a[k]["acknowledged_missing"] == 0
        and a[k]["acknowledged_duplicated"] == 0
        and a[k]["unacknowledged_duplicated"] == 0
        for k in ("grasp", "label", "mesh")
    )
    terminal = set(a["jobs"]) <= FINAL
    return writes and terminal and not any(a["duplicates"].values())


# --------------------------------------------------------------------------- run


def _summary(stats: Stats, seconds: float) -> dict:
    out = {}
    for kind in sorted(stats.outcomes):
        lat = np.array(stats.latency[kind]) * 1000
        outcomes = stats.outcomes[kind]
        ok = sum(v for k, v in outcomes.items() if k.startswith("2"))
        out[kind] = {
            "ok": ok,
            "per_s": round(ok / seconds, 1),
            "p50_ms": round(float(np.percentile(lat, 50)), 1) if len(lat) else None,
            "p99_ms": round(float(np.percentile(lat, 99)), 1) if len(lat) else None,
            "error_answers": {
                k: v for k, v in outcomes.items() if not k.startswith(("2", "conn:"))
            },
            "connection_errors": {k[5:]: v for k, v in outcomes.items() if k.startswith("conn:")},
        }
    return out


def run(args) -> dict:
    admin = make_engine(args.pg_url, isolation_level="AUTOCOMMIT")
    db = f"segxfer_load_{secrets.token_hex(4)}"
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{db}"'))
    db_url = make_url(args.pg_url).set(database=db).render_as_string(hide_password=False)
    folder = Path(tempfile.mkdtemp(prefix="segxfer-load-"))
    env = {
        "SEGXFER_DATABASE_URL": db_url,
        "SEGXFER_DATA_DIR": str(folder / "data"),
        "SEGXFER_LEASE_SECONDS": str(args.lease),
        "SEGXFER_POLL_SECONDS": "0.2",
    }
    service = Service(env, folder, _free_port())
    stats, ledger, stop = Stats(), Ledger(), threading.Event()
    run_id = secrets.token_hex(3)
    events: list[dict] = []
    try:
        # The workers migrate the database; the API waits for it to be ready.
        service.start("worker-a")
        service.start("worker-b")
        service.start("api")
        started = service.wait_ready(120)
        t_setup = time.monotonic()
        cat, meshes, specs = setup(service.url)
        log.info(
            "setup: category %d, %d meshes, %d specs in %.0f s",
            cat,
            len(meshes),
            len(specs),
            time.monotonic() - t_setup,
        )

        threads = [
            threading.Thread(
                target=reader, args=(service.url, stop, stats, meshes, cat, i), daemon=True
            )
            for i in range(args.readers)
        ]
        threads += [
            threading.Thread(
                target=writer,
                args=(service.url, stop, stats, ledger, specs, run_id, i),
                daemon=True,
            )
            for i in range(args.writers)
        ]
        threads.append(
            threading.Thread(
                target=uploader,
                args=(service.url, stop, stats, ledger, cat, run_id, args.upload_every),
                daemon=True,
            )
        )
        t0 = time.monotonic()
        for t in threads:
            t.start()

        def at(fraction: float) -> None:
            time.sleep(max(0.0, t0 + fraction * args.seconds - time.monotonic()))

        at(0.2)
        service.kill("worker-a")
        service.start("worker-a")
        events.append(
            {"t": round(time.monotonic() - t0, 1), "event": "kill -9 worker-a, restarted"}
        )
        at(0.45)
        service.kill("api")
        killed = time.monotonic()
        service.start("api")
        back = service.wait_ready(60)
        events.append(
            {
                "t": round(killed - t0, 1),
                "event": f"kill -9 api, restarted, ready after {back:.1f} s",
            }
        )
        at(0.7)
        if args.restart_postgres:
            t_pg = time.monotonic()
            took = restart_postgres()
            events.append({"t": round(t_pg - t0, 1), "event": f"postgres restarted ({took:.1f} s)"})
        at(1.0)
        stop.set()
        for t in threads:
            t.join(timeout=60)
        seconds = time.monotonic() - t0
        drain0 = time.monotonic()
        statuses = _wait_jobs(service.url, args.drain)
        drained = time.monotonic() - drain0
        report = {
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
            "api_start_seconds": round(started, 1),
            "setup_seconds": round(t0 - t_setup, 1),
            "seconds": round(seconds, 1),
            "clients": {"readers": args.readers, "writers": args.writers, "uploader": 1},
            "events": events,
            "requests": _summary(stats, seconds),
            "drain_seconds": round(drained, 1),
            "jobs_at_end": statuses,
            "audit": audit(db_url, ledger, run_id),
        }
        report["ok"] = _ok(report)
        return report
    finally:
        stop.set()
        if args.restart_postgres:
            ensure_postgres_up()
        service.stop()
        if not args.keep:
            with suppress(Exception), admin.connect() as conn:
                conn.execute(text(f'DROP DATABASE IF EXISTS "{db}" WITH (FORCE)'))
        admin.dispose()
        log.info("logs in %s", folder)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pg-url", default=PG_URL, help="a database on the server to use")
    parser.add_argument("--seconds", type=float, default=75)
    parser.add_argument("--readers", type=int, default=3)
    parser.add_argument("--writers", type=int, default=2)
    parser.add_argument("--upload-every", type=float, default=15.0)
    parser.add_argument("--lease", type=float, default=10.0, help="SEGXFER_LEASE_SECONDS")
    parser.add_argument("--drain", type=float, default=180.0, help="most seconds to wait for jobs")
    parser.add_argument(
        "--no-restart-postgres",
        dest="restart_postgres",
        action="store_false",
        help="skip the Postgres restart (no root, or a shared server)",
    )
    parser.add_argument("--keep", action="store_true", help="keep the run's database")
    parser.add_argument("--json", type=Path, help="also write the report here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not a line per request
    report = run(args)
    text_ = json.dumps(report, indent=2)
    sys.stdout.write(text_ + "\n")
    if args.json:
        args.json.write_text(text_ + "\n")
    if not report["ok"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
