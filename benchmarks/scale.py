"""A category of 20 to 1,000 meshes through the real service on Postgres, stage by stage.

For each size (``--sizes``, default 20 100 500 1000 synthetic mugs, plus ``--psb-cups``
for the 20 PSB cups) the script creates a scratch Postgres database (``--db``, default
``scale_bench``, dropped after the run unless ``--keep``), starts the service as a lab
deploys it — a ``segxfer serve --no-worker`` API process and one ``segxfer worker``
process, each job in the worker's child process with ``SEGXFER_N_JOBS`` (default 2)
fan-out processes — and times, through the HTTP API:

1. **upload**: every mesh in one multipart request (``SEGXFER_MAX_FILES`` raised to the
   size; OFF files, metres);
2. **segment**: the ``segment_category`` job it queues (joint segmentation and
   clustering), from the end of the upload to the job's success, and the job's own
   run time;
3. **align**: the ``align_category`` job that one queues (``--align-timeout`` caps it:
   past it the job is cancelled and the stage reported as capped, with how far it got);
4. **propagate**: one antipodal grasp sampled offline on the first mesh, added with
   ``propagate=true``; from the POST to its ``propagate_grasps`` job's success, and how
   many meshes it reached (a stored transferred grasp, read from the database).

Throughout, a sampler reads every process's RSS (psutil, every 0.2 s): the API (with its
parse processes), the worker, its job children and their fan-out processes, and with
``--backend dask`` the cluster's worker processes; reported per stage are each role's
largest single process and the whole service's largest instantaneous sum. Spikes
shorter than the sampling interval can be missed. The database size
(``pg_database_size``) and the data directory's size are read after each stage.

``--backend dask`` starts a ``distributed.LocalCluster`` (2 worker processes, 1 thread
each) in this process and points the worker at it (``SEGXFER_DASK_SCHEDULER``); a
scheduler plugin counts the tasks the scheduler finished, by key prefix, per stage, to
show the fan-out really ran there.

``--lock PATH`` holds ``flock(PATH)`` for each size's run (not for the whole ladder),
so other benchmarks can take the machine between sizes.

    python benchmarks/scale.py --sizes 20 100
    python benchmarks/scale.py --sizes 1000 --lock /tmp/bench.lock --json scale.json
    python benchmarks/scale.py --sizes 100 --backend dask
    python benchmarks/scale.py --sizes --psb-cups        # only the PSB cups

Prints a Markdown table per run (paste into BENCHMARKS.md); ``--json`` appends every
figure. Needs a Postgres server (``--pg-url``; the benchmark exits with the reason when
it cannot connect).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager, suppress
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402
from sqlalchemy import make_url, text  # noqa: E402

from benchmarks.load import PG_URL, Service, _free_port  # noqa: E402
from benchmarks.segmentation_memory import maybe_locked  # noqa: E402
from segxferd.store.db import make_engine  # noqa: E402

log = logging.getLogger("benchmarks.scale")

FINAL = {"succeeded", "failed", "cancelled"}
STAGES = ("upload", "segment", "align", "propagate")
#: Targets on the 2-core machine (issue 15): 1,000 meshes ready for grasps (segmented,
#: clustered, aligned), peak memory, one grasp propagated to all.
TARGET_READY_S = 30 * 60
TARGET_PEAK_MB = 4 * 1024
TARGET_PROPAGATE_S = 30.0


# --------------------------------------------------------------------------- meshes


def _mug_off(args: tuple[int, int, Path]) -> Path:
    """Mug ``i`` of ``make_category("mug", n, seed)`` as an OFF file (cached)."""
    import trimesh

    from segxfer.datasets.synthetic import make_mesh

    i, seed, folder = args
    path = folder / f"mug-s{seed}-{i:04d}.off"
    if not path.exists():
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,)))
        m = make_mesh("mug", rng)
        data = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        tmp = path.with_suffix(".tmp")
        tmp.write_text(data)
        tmp.replace(path)
    return path


def synthetic_files(n: int, seed: int, cache: Path, workers: int = 2) -> list[Path]:
    """OFF files of the first ``n`` mugs of seed ``seed`` (mug ``i`` is the same mesh
    whatever ``n``, as :func:`segxfer.datasets.synthetic.make_category` seeds them)."""
    cache.mkdir(parents=True, exist_ok=True)
    todo = [(i, seed, cache) for i in range(n)]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(_mug_off, todo, chunksize=8))


def psb_cup_files(psb: str | None) -> tuple[list[Path], str | None]:
    """The PSB cups' files, or ``([], why not)``."""
    from segxfer.datasets.psb import find_psb_root, list_models

    root = find_psb_root(psb)
    if root is None:
        where = psb or os.environ.get("SEGXFER_PSB_DIR") or "../shared/data/psb"
        return [], f"PSB data not found at {where} (--psb or SEGXFER_PSB_DIR)"
    models = list_models(root, "cup")
    if not models:
        return [], f"no cups under {root}"
    return [Path(m.mesh_path) for m in models], None


# --------------------------------------------------------------------------- memory


class RssSampler:
    """Peak memory per process role and of the whole service, per stage (a daemon thread).

    Roles: ``api`` (the API process), ``api_children`` (its parse processes and their
    forkserver), ``worker`` (the worker process), ``forkserver`` (the worker's
    forkserver, which forks the job processes), ``job`` (a job's own process),
    ``fanout`` (a job's descendants: joblib's processes), ``dask`` (the cluster's
    processes, with ``--backend dask``). Each role's figure is the largest RSS of one
    of its processes (``<role>_sum``: of all of them at one instant); ``total`` is the
    largest RSS sum over every process at one instant, ``total_pss`` the same with each
    process's proportional set size (pages shared between forked processes counted
    once, split between them), the better measure of what the service holds.
    """

    def __init__(self, interval: float = 0.2) -> None:
        self.interval = interval
        self.roots: dict[str, int] = {}
        self.dask_pids: set[int] = set()
        self.stage = "setup"
        self.peaks: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    @staticmethod
    def _memory(proc: psutil.Process) -> tuple[float, float]:
        """(RSS, PSS) in MB; zeros for a process that is gone."""
        with suppress(psutil.Error):
            info = proc.memory_full_info()
            return info.rss / 2**20, info.pss / 2**20
        return 0.0, 0.0

    def _roles(self) -> dict[str, list[psutil.Process]]:
        out: dict[str, list[psutil.Process]] = defaultdict(list)
        for name, pid in self.roots.items():
            with suppress(psutil.Error):
                root = psutil.Process(pid)
                out[name].append(root)
                for kid in root.children(recursive=False):
                    if name == "api":
                        out["api_children"] += [kid, *kid.children(recursive=True)]
                        continue
                    forkserver = "forkserver" in " ".join(kid.cmdline())
                    out["forkserver" if forkserver else "job"].append(kid)
                    for job in kid.children(recursive=False) if forkserver else [kid]:
                        if forkserver:
                            out["job"].append(job)
                        out["fanout"] += job.children(recursive=True)
        for pid in list(self.dask_pids):
            with suppress(psutil.Error):
                out["dask"].append(psutil.Process(pid))
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            peaks = self.peaks[self.stage]
            rss_all = pss_all = 0.0
            for role, procs in self._roles().items():
                mem = [self._memory(p) for p in procs]
                rss = [m[0] for m in mem]
                rss_all += sum(rss)
                pss_all += sum(m[1] for m in mem)
                if rss:
                    peaks[role] = max(peaks[role], max(rss))
                    peaks[f"{role}_sum"] = max(peaks[f"{role}_sum"], sum(rss))
            peaks["total"] = max(peaks["total"], rss_all)
            peaks["total_pss"] = max(peaks["total_pss"], pss_all)


# --------------------------------------------------------------------------- dask


class TaskCounter:
    """Scheduler plugin: tasks that finished (reached ``memory``) or erred, by key prefix."""

    name = "segxfer-bench-task-counter"

    def __init__(self) -> None:
        self.done: Counter[str] = Counter()
        self.erred: Counter[str] = Counter()

    def transition(self, key, start, finish, *args, **kwargs) -> None:
        from dask.utils import key_split

        if finish == "memory":
            self.done[key_split(key)] += 1
        elif finish == "erred":
            self.erred[key_split(key)] += 1

    def snapshot(self) -> dict[str, int]:
        return dict(self.done)


@contextmanager
def dask_cluster(n_workers: int = 2):
    """A LocalCluster (``n_workers`` processes, one thread each) with a TaskCounter."""
    from distributed import LocalCluster
    from distributed.diagnostics.plugin import SchedulerPlugin

    class _Plugin(TaskCounter, SchedulerPlugin):
        pass

    cluster = LocalCluster(
        n_workers=n_workers,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.WARNING,
    )
    plugin = _Plugin()
    cluster.scheduler.add_plugin(plugin, name=plugin.name)
    try:
        yield cluster, plugin
    finally:
        cluster.close()


def _cluster_pids(cluster) -> set[int]:
    """PIDs of the cluster's nanny and worker processes."""
    from distributed import Client

    with Client(cluster) as client:
        workers = set(client.run(os.getpid).values())
    nannies = set()
    for pid in workers:
        with suppress(psutil.Error):
            nannies.add(psutil.Process(pid).ppid())
    return workers | (nannies - {os.getpid()})


# --------------------------------------------------------------------------- service


def _run_seconds(job: dict) -> float | None:
    if not job.get("started_at") or not job.get("finished_at"):
        return None
    return (
        datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(job["started_at"])
    ).total_seconds()


def wait_job(client: httpx.Client, job_id: int, timeout: float) -> tuple[dict, bool]:
    """Poll a job until it ends or ``timeout`` passes: (job, ended)."""
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").raise_for_status().json()
        if job["status"] in FINAL:
            return job, True
        if time.monotonic() > deadline:
            return job, False
        time.sleep(0.2)


def cancel_job(client: httpx.Client, job_id: int) -> dict:
    client.post(f"/v1/jobs/{job_id}/cancel")
    job, _ = wait_job(client, job_id, 60)
    return job


def find_job(client: httpx.Client, category_id: int, kind: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        items = (
            client.get("/v1/jobs", params={"category": category_id, "kind": kind})
            .raise_for_status()
            .json()["items"]
        )
        if items:
            return items[0]
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {kind} job for category {category_id} after {timeout} s")
        time.sleep(0.2)


def one_grasp(client: httpx.Client, mesh_id: int, seed: int) -> dict:
    """One antipodal grasp sampled offline on the stored mesh (metres, as the API holds it)."""
    import trimesh

    from segxfer.grasp import GripperSpec
    from segxfer.io import load_mesh
    from segxfer.sampling import SamplerParams, sample_antipodal_grasps

    mesh = client.get(f"/v1/meshes/{mesh_id}").raise_for_status().json()
    data = client.get(f"/v1/meshes/{mesh_id}/file").raise_for_status().content
    m = load_mesh(data, file_type=mesh["format"])
    tm = trimesh.Trimesh(np.asarray(m.vertices) * mesh["scale"], np.asarray(m.faces), process=False)
    found = sample_antipodal_grasps(tm, 1, GripperSpec(), SamplerParams(), seed=seed)
    grasp = found.grasps[0]
    return {"center": grasp.center.tolist(), "axis": grasp.axis.tolist()}


def db_sizes(db_url: str, data_dir: Path) -> dict[str, float]:
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            size = conn.execute(text("SELECT pg_database_size(current_database())")).scalar_one()
    finally:
        engine.dispose()
    disk = sum(p.stat().st_size for p in data_dir.rglob("*") if p.is_file())
    return {"db_mb": size / 2**20, "data_dir_mb": disk / 2**20}


def reached_meshes(db_url: str, grasp_id: int) -> dict[str, int]:
    """Meshes holding a transferred grasp of ``grasp_id``, and transfer rows by method."""
    engine = make_engine(db_url)
    try:
        with engine.connect() as conn:
            reached = conn.execute(
                text(
                    "SELECT count(DISTINCT target_mesh_id) FROM transfers "
                    "WHERE source_grasp_id = :g AND result_grasp_id IS NOT NULL"
                ),
                {"g": grasp_id},
            ).scalar_one()
            rows = conn.execute(
                text(
                    "SELECT method, count(*) FROM transfers WHERE source_grasp_id = :g "
                    "GROUP BY method"
                ),
                {"g": grasp_id},
            ).all()
    finally:
        engine.dispose()
    return {"meshes_reached": int(reached), **{f"transfers_{m}": int(c) for m, c in rows}}


# --------------------------------------------------------------------------- one run


def run_size(args, label: str, files: list[Path], params: dict, backend: str) -> dict:
    """Upload ``files`` to a new category of a fresh service and time every stage."""
    admin = make_engine(args.pg_url, isolation_level="AUTOCOMMIT")
    db_url = make_url(args.pg_url).set(database=args.db).render_as_string(hide_password=False)
    folder = Path(tempfile.mkdtemp(prefix=f"segxfer-scale-{label}-"))
    data_dir = folder / "data"
    env = {
        "SEGXFER_DATABASE_URL": db_url,
        "SEGXFER_DATA_DIR": str(data_dir),
        "SEGXFER_N_JOBS": str(args.n_jobs),
        "SEGXFER_MAX_FILES": str(max(len(files), 200)),
        "SEGXFER_MAX_UPLOAD_BYTES": str(4 << 30),
        "SEGXFER_MAX_UNZIPPED_BYTES": str(4 << 30),
        "SEGXFER_PARSE_PROCESSES": str(args.parse_processes),
        "SEGXFER_JOB_TIME_LIMIT": str(args.job_time_limit),
        "SEGXFER_POLL_SECONDS": "0.2",
        "SEGXFER_AUTH": "open",
    }
    sampler = RssSampler()
    out: dict = {
        "label": label,
        "backend": backend,
        "meshes": len(files),
        "n_jobs": args.n_jobs,
        "load_before": os.getloadavg()[0],
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "seconds": {},
        "jobs": {},
        "sizes": {},
        "notes": [],
    }
    with maybe_locked(args.lock), _backend(backend, env, sampler) as counter:
        with admin.connect() as conn:  # under the lock: a queued run must not drop ours
            conn.execute(text(f'DROP DATABASE IF EXISTS "{args.db}" WITH (FORCE)'))
            conn.execute(text(f'CREATE DATABASE "{args.db}"'))
        service = Service(env, folder, _free_port())
        try:
            service.start("worker")
            service.start("api")
            service.wait_ready(180)
            sampler.roots = {"api": service.procs["api"].pid, "worker": service.procs["worker"].pid}
            sampler.start()
            _stages(args, service.url, db_url, data_dir, files, params, sampler, counter, out)
        finally:
            sampler.stop()
            service.stop()
            out["load_after"] = os.getloadavg()[0]
            out["rss_mb"] = {s: dict(p) for s, p in sampler.peaks.items()}
            if not args.keep:
                with suppress(Exception), admin.connect() as conn:
                    conn.execute(text(f'DROP DATABASE IF EXISTS "{args.db}" WITH (FORCE)'))
                shutil.rmtree(folder, ignore_errors=True)
            else:
                out["notes"].append(f"kept database {args.db} and {folder}")
            admin.dispose()
    return out


@contextmanager
def _backend(backend: str, env: dict[str, str], sampler: RssSampler):
    """Local processes (nothing to start) or a LocalCluster the worker's jobs use."""
    if backend == "local":
        yield None
        return
    with dask_cluster(2) as (cluster, plugin):
        env["SEGXFER_DASK_SCHEDULER"] = cluster.scheduler_address
        sampler.dask_pids = _cluster_pids(cluster)
        yield plugin


def _stages(args, url, db_url, data_dir, files, params, sampler, counter, out) -> None:
    seconds, jobs = out["seconds"], out["jobs"]
    tasks_before: dict[str, int] = {}

    def stage_done(name: str) -> None:
        out["sizes"][name] = db_sizes(db_url, data_dir)
        if counter is not None:
            now = counter.snapshot()
            out.setdefault("dask_tasks", {})[name] = {
                k: v - tasks_before.get(k, 0) for k, v in now.items() if v - tasks_before.get(k, 0)
            }
            tasks_before.clear()
            tasks_before.update(now)

    with httpx.Client(base_url=url, timeout=args.http_timeout) as client:
        cat = (
            client.post("/v1/categories", json={"name": out["label"], "params": params})
            .raise_for_status()
            .json()
        )
        multipart = [("files", (p.name, p.read_bytes(), "text/plain")) for p in files]
        out["upload_mb"] = sum(len(f[1][1]) for f in multipart) / 2**20
        sampler.stage = "upload"
        t0 = time.monotonic()
        resp = client.post(f"/v1/categories/{cat['id']}/meshes", files=multipart)
        resp.raise_for_status()
        seconds["upload"] = time.monotonic() - t0
        del multipart
        body = resp.json()
        mesh_ids = [m["id"] for m in body["meshes"]]
        stage_done("upload")
        log.info("%s: uploaded %d meshes in %.1f s", out["label"], len(mesh_ids), seconds["upload"])

        sampler.stage = "segment"
        t1 = time.monotonic()
        seg, _ = wait_job(client, body["jobs"][0]["id"], args.job_time_limit)
        seconds["segment"] = time.monotonic() - t1
        jobs["segment_category"] = _job_summary(seg)
        stage_done("segment")
        log.info(
            "%s: segment_category %s in %.1f s", out["label"], seg["status"], seconds["segment"]
        )
        if seg["status"] != "succeeded":
            out["notes"].append(f"segment_category {seg['status']}: {seg.get('error')}")
            return

        sampler.stage = "align"
        t2 = time.monotonic()
        align = find_job(client, cat["id"], "align_category")
        align, ended = wait_job(client, align["id"], args.align_timeout)
        if not ended:
            progress = (align.get("progress"), align.get("progress_message"))
            align = cancel_job(client, align["id"])
            out["notes"].append(
                f"align_category capped: cancelled after {args.align_timeout:.0f} s at "
                f"progress {progress[0]} ({progress[1]})"
            )
        seconds["align"] = time.monotonic() - t2
        jobs["align_category"] = _job_summary(align)
        seconds["ready"] = time.monotonic() - t0
        stage_done("align")
        log.info("%s: align_category %s in %.1f s", out["label"], align["status"], seconds["align"])
        counts = client.get(f"/v1/categories/{cat['id']}").raise_for_status().json()["counts"]
        out["counts"] = counts

        sampler.stage = "propagate"
        spec = one_grasp(client, mesh_ids[0], args.seed)
        t3 = time.monotonic()
        added = client.post(
            f"/v1/meshes/{mesh_ids[0]}/grasps", json={"grasps": [spec], "propagate": True}
        )
        added.raise_for_status()
        prop, ended = wait_job(client, added.json()["job"]["id"], args.propagate_timeout)
        if not ended:
            prop = cancel_job(client, prop["id"])
            out["notes"].append(f"propagate_grasps cancelled after {args.propagate_timeout:.0f} s")
        seconds["propagate"] = time.monotonic() - t3
        jobs["propagate_grasps"] = _job_summary(prop)
        out["propagation"] = reached_meshes(db_url, added.json()["grasps"][0]["id"])
        stage_done("propagate")
        log.info(
            "%s: propagate_grasps %s in %.1f s: %s",
            out["label"],
            prop["status"],
            seconds["propagate"],
            out["propagation"],
        )


def _job_summary(job: dict) -> dict:
    return {
        "status": job["status"],
        "run_s": _run_seconds(job),
        "attempts": job.get("attempts"),
        "result": job.get("result"),
        "error": job.get("error"),
    }


# --------------------------------------------------------------------------- report


def _f(x, digits: int = 1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown(rows: list[dict]) -> str:
    head = (
        "| run | backend | meshes | upload s | segment s (job) | align s (job) | ready s "
        "| propagate s (job) | meshes reached | peak RSS MB: API / worker / job / fan-out max "
        "(sum) / dask max (sum) | peak total MB, RSS (PSS) | DB MB (data dir MB) | load |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        s = r["seconds"]

        def peak(role: str, r: dict = r) -> float | None:
            vals = [p.get(role) for p in r.get("rss_mb", {}).values() if p.get(role)]
            return max(vals) if vals else None

        def job_s(kind: str, r: dict = r) -> str:
            return _f(r["jobs"].get(kind, {}).get("run_s"))

        size = r["sizes"].get("propagate") or r["sizes"].get("align") or r["sizes"].get("upload")
        prop = r.get("propagation", {})
        lines.append(
            f"| {r['label']} | {r['backend']} | {r['meshes']} | {_f(s.get('upload'))} | "
            f"{_f(s.get('segment'))} ({job_s('segment_category')}) | "
            f"{_f(s.get('align'))} ({job_s('align_category')}) | {_f(s.get('ready'))} | "
            f"{_f(s.get('propagate'))} ({job_s('propagate_grasps')}) | "
            f"{prop.get('meshes_reached', '—')} of {r['meshes'] - 1} | "
            f"{_f(peak('api'), 0)} / {_f(peak('worker'), 0)} / {_f(peak('job'), 0)} / "
            f"{_f(peak('fanout'), 0)} ({_f(peak('fanout_sum'), 0)}) / "
            f"{_f(peak('dask'), 0)} ({_f(peak('dask_sum'), 0)}) | {_f(peak('total'), 0)} "
            f"({_f(peak('total_pss'), 0)}) | "
            f"{_f(size and size['db_mb'], 0)} ({_f(size and size['data_dir_mb'], 0)}) | "
            f"{r['load_before']:.2f}–{r.get('load_after', float('nan')):.2f} |"
        )
    notes = []
    for r in rows:
        for n in r["notes"]:
            notes.append(f"- {r['label']} ({r['backend']}): {n}")
        if r.get("dask_tasks"):
            per = "; ".join(
                f"{stage}: {', '.join(f'{k} {v}' for k, v in sorted(t.items())) or 'none'}"
                for stage, t in r["dask_tasks"].items()
            )
            notes.append(f"- {r['label']} (dask): tasks the scheduler finished — {per}")
    return head + "\n".join(lines) + "\n" + ("\n" + "\n".join(notes) + "\n" if notes else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="*", default=[20, 100, 500, 1000])
    parser.add_argument("--psb-cups", action="store_true", help="also the 20 PSB cups")
    parser.add_argument("--psb", default=None, help="PSB root (default: $SEGXFER_PSB_DIR, ...)")
    parser.add_argument("--backend", choices=("local", "dask"), default="local")
    parser.add_argument("--pg-url", default=PG_URL, help="a database on the server to use")
    parser.add_argument("--db", default="scale_bench", help="scratch database (dropped)")
    parser.add_argument("--n-jobs", type=int, default=2, help="SEGXFER_N_JOBS")
    parser.add_argument("--parse-processes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--align-timeout", type=float, default=1800.0)
    parser.add_argument("--propagate-timeout", type=float, default=600.0)
    parser.add_argument("--job-time-limit", type=float, default=4 * 3600.0)
    parser.add_argument("--http-timeout", type=float, default=1800.0)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "scale-mugs")
    parser.add_argument("--lock", default=None, help="flock this file around each size's run")
    parser.add_argument("--keep", action="store_true", help="keep the database and data dir")
    parser.add_argument("--json", type=Path, default=None, help="append every figure here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    logging.getLogger("distributed").setLevel(logging.WARNING)  # the in-process scheduler
    commit = subprocess.run(  # at the start: the checkout may move while the ladder runs
        ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
    ).stdout.strip()
    os.environ["PYTHONPATH"] = str(REPO)  # the Dask workers import this checkout's segxfer

    try:
        make_engine(args.pg_url).connect().close()
    except Exception as exc:  # any failure to connect is the reason
        print(f"skipped: cannot connect to Postgres at {args.pg_url}: {exc}")
        return 0

    runs: list[tuple[str, list[Path], dict]] = []
    if args.psb_cups:
        cups, why = psb_cup_files(args.psb)
        if why:
            print(f"PSB cups skipped: {why}")
        else:
            runs.append(("psb-cups", cups, {"seed": args.seed, "physical_size": 0.12}))
    for n in args.sizes:
        runs.append((f"mugs-{n}", synthetic_files(n, args.seed, args.cache), {"seed": args.seed}))

    rows = []
    for label, files, params in runs:
        row = run_size(args, label, files, params, args.backend)
        rows.append(row)
        if args.json:
            with args.json.open("a") as fh:
                fh.write(json.dumps(row) + "\n")
        print(markdown([row]), flush=True)
    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; machine: {platform.machine()}, "
        f"{os.cpu_count()} cores; commit {commit}; backend {args.backend}; "
        f"SEGXFER_N_JOBS={args.n_jobs}\n"
    )
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
