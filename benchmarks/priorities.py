"""Interactive before bulk: grasp jobs while the category's alignment job runs.

Issue 15's targets, on one single worker: while the 20 PSB cups' ``align_category``
job runs, sampling 2 grasps without propagation in ≤ 5 s, and one grasp propagated
across the 20 cups in ≤ 2 s p95. The 20 cups are uploaded in one request to a new
category (``physical_size`` 0.12 m) of a real uvicorn process, SQLite with the
service's in-process worker, or Postgres with one ``segxfer worker`` process. Once
``segment_category`` has finished and ``align_category`` is running, the benchmark
alternates, ``--repeat`` times each:

- ``POST /v1/meshes/{id}/grasps/sample`` ``{"n": 2, "propagate": false}`` on the next cup;
- ``POST /v1/meshes/{id}/grasps`` of one handle grasp of cup ``--source`` (sampled
  offline, both contacts on its human-labelled handle, the most robust first;
  ``benchmarks/service_cups.py``) with ``propagate: true``;

each timed from the request to the job seen finished (polled every 20 ms), with the
job's own queue wait (``started_at - created_at``) and run time, a pause drawn from
``--pause`` seconds (seeded) between them so that the alignment job is back at work
when the next one arrives. Every figure says whether the alignment job was still
running when the request finished; only those count for the targets.

    python benchmarks/priorities.py --backend sqlite
    python benchmarks/priorities.py --backend postgresql --repeat 10

Run on main (without priorities) it measures the "before": each job waits for the
whole alignment. The data is read from ``--psb``, ``$SEGXFER_PSB_DIR`` or
``../shared/data/psb``; without it the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from datetime import datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.api import _wait_job, server, sqlite_service_env
from benchmarks.correct_part import psb_cups
from benchmarks.service_cups import handle_grasps

FINAL = ("succeeded", "failed", "cancelled")


def _when(text: str | None) -> float | None:
    return None if text is None else datetime.fromisoformat(text).timestamp()


def _follow(client, job_id: int, sent: float, timeout: float = 900.0) -> dict:
    """Poll the job every 20 ms until it ends; its times and the client's wall time."""
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in FINAL:
            wall = time.perf_counter() - sent
            break
        if time.monotonic() > deadline:
            raise TimeoutError(f"job {job_id} still {job['status']} after {timeout} s")
        time.sleep(0.02)
    created, started, finished = (
        _when(job[k]) for k in ("created_at", "started_at", "finished_at")
    )
    return {
        "job": job_id,
        "status": job["status"],
        "error": job["error"],
        "wall": wall,
        "queued": None if started is None else started - created,
        "run": None if started is None or finished is None else finished - started,
    }


def _align_job(client, cat_id: int) -> int:
    """The category's align_category job (the stages when the service has them)."""
    body = client.get(f"/v1/categories/{cat_id}").json()
    stage = (body.get("stages") or {}).get("aligned") or {}
    if stage.get("job_id"):
        return stage["job_id"]
    page = client.get("/v1/jobs", params={"category": cat_id, "kind": "align_category"}).json()
    return page["items"][0]["id"]


@contextmanager
def _service(backend: str, tmp: Path, n_jobs: int, pg_url: str):
    """A service with one single worker: yields its base URL."""
    if backend == "sqlite":
        with server(sqlite_service_env(tmp, n_jobs), worker=True) as base:
            yield base
        return
    from sqlalchemy import create_engine

    name = f"queue_bench_{os.getpid()}"
    admin = create_engine(pg_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    url = pg_url.rsplit("/", 1)[0] + f"/{name}"
    env = {
        "SEGXFER_DATABASE_URL": url,
        "SEGXFER_DATA_DIR": str(tmp),
        "SEGXFER_N_JOBS": str(n_jobs),
        "SEGXFER_MAX_UPLOAD_BYTES": str(1 << 30),
        "SEGXFER_POLL_SECONDS": "0.2",
    }
    worker = None
    try:
        with ExitStack() as stack:
            base = stack.enter_context(server(env, worker=False))
            worker = subprocess.Popen(
                [sys.executable, "-m", "segxferd.cli", "worker"],
                env={**os.environ, **env},
                cwd=Path(__file__).resolve().parents[1],
            )
            yield base
    finally:
        if worker is not None:
            worker.terminate()
            worker.wait(60)
        with admin.connect() as conn:
            conn.exec_driver_sql(f'DROP DATABASE "{name}" WITH (FORCE)')
        admin.dispose()


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run(args) -> dict:
    import httpx

    from segxfer.datasets.psb import find_psb_root, list_models
    from segxfer.io import load_mesh

    root = find_psb_root(args.psb)
    if root is None:
        print("skipped: PSB not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb)")
        raise SystemExit(0)
    _, truth, _ = psb_cups(root)
    models = {str(m.model_id): m for m in list_models(root, "cup")}
    params = {"seed": args.seed, "physical_size": args.physical_size}
    files = [
        ("files", (Path(m.mesh_path).name, Path(m.mesh_path).read_bytes(), "text/plain"))
        for m in models.values()
    ]
    rng = np.random.default_rng(args.seed)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        with (
            _service(args.backend, Path(tmp), args.n_jobs, args.pg_url) as base,
            httpx.Client(base_url=base, timeout=600) as client,
        ):
            cat_id = client.post("/v1/categories", json={"name": "cups", "params": params})
            cat_id.raise_for_status()
            cat_id = cat_id.json()["id"]
            up = client.post(f"/v1/categories/{cat_id}/meshes", files=files)
            up.raise_for_status()
            seg = _wait_job(client, up.json()["jobs"][0]["id"], 1800)
            if seg["status"] != "succeeded":
                raise SystemExit(f"segment_category {seg['status']}: {seg['error']}")
            mesh_of = {Path(m["name"]).stem: m for m in up.json()["meshes"]}
            src = mesh_of[args.source]
            stored = client.get(f"/v1/meshes/{src['id']}").json()
            m = load_mesh(
                client.get(f"/v1/meshes/{src['id']}/file").content, file_type=stored["format"]
            )
            specs = handle_grasps(
                np.asarray(m.vertices) * stored["scale"],
                np.asarray(m.faces),
                truth[args.source].astype(str) == "handle",
                args.repeat,
                args.seed,
            )
            align = _align_job(client, cat_id)
            while client.get(f"/v1/jobs/{align}").json()["status"] == "queued":
                time.sleep(0.05)
            align_started = time.perf_counter()
            cups = [mesh_of[k]["id"] for k in sorted(mesh_of, key=int) if k != args.source]
            for i in range(args.repeat):
                for what in ("sample", "propagate"):
                    time.sleep(float(rng.uniform(*args.pause)))
                    sent = time.perf_counter()
                    if what == "sample":
                        r = client.post(
                            f"/v1/meshes/{cups[i % len(cups)]}/grasps/sample",
                            json={"n": 2, "seed": i, "propagate": False},
                        )
                        r.raise_for_status()
                        job_id = r.json()["id"]
                    else:
                        if i >= len(specs):
                            continue
                        r = client.post(
                            f"/v1/meshes/{src['id']}/grasps",
                            json={"grasps": [specs[i]], "propagate": True},
                        )
                        r.raise_for_status()
                        job_id = r.json()["job"]["id"]
                    row = _follow(client, job_id, sent)
                    state = client.get(f"/v1/jobs/{align}").json()
                    row.update(
                        what=what,
                        index=i,
                        align_running=state["status"] in ("queued", "running"),
                        align_progress=state["progress"],
                    )
                    if what == "propagate":
                        result = client.get(f"/v1/jobs/{job_id}").json()["result"] or {}
                        row["alignments_computed"] = result.get("alignments_computed")
                        row["mesh_alignments_computed"] = result.get("mesh_alignments_computed")
                        row["mesh_alignments_reused"] = result.get("mesh_alignments_reused")
                    rows.append(row)
            final = _wait_job(client, align, 3600)
            align_wall = time.perf_counter() - align_started
    return {
        "backend": args.backend,
        "rows": rows,
        "align": {
            "status": final["status"],
            "result": final["result"],
            "wall_from_first_claim": align_wall,
            "attempts": final["attempts"],
        },
        "segment_category_s": _when(seg["finished_at"]) - _when(seg["started_at"]),
    }


def report(out: dict, argv: list[str]) -> None:
    load = os.getloadavg()
    print(
        f"# Interactive before bulk — {time.strftime('%Y-%m-%d %H:%M')}, {platform.node()}, "
        f"{out['backend']}, load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, "
        f"`python benchmarks/priorities.py {' '.join(argv)}`\n"
    )
    a = out["align"]
    print(
        f"segment_category {out['segment_category_s']:.0f} s; align_category {a['status']} "
        f"{a['wall_from_first_claim']:.0f} s from its first claim to its end, result "
        f"{json.dumps(a['result'])}\n"
    )
    print("| job | n | while aligning | wall p50 | wall p95 | wall max | queued p95 | run p95 |")
    print("|---|---|---|---|---|---|---|---|")
    for what, label in (("sample", "sample 2, no propagation"), ("propagate", "propagate 1 grasp")):
        rows = [r for r in out["rows"] if r["what"] == what and r["status"] == "succeeded"]
        during = [r for r in rows if r["align_running"]]
        walls = [r["wall"] for r in during]
        queued = [r["queued"] for r in during if r["queued"] is not None]
        runs = [r["run"] for r in during if r["run"] is not None]
        print(
            f"| {label} | {len(rows)} | {len(during)} | {_pct(walls, 50):.2f} s | "
            f"{_pct(walls, 95):.2f} s | {max(walls, default=float('nan')):.2f} s | "
            f"{_pct(queued, 95):.2f} s | {_pct(runs, 95):.2f} s |"
        )
    failed = [r for r in out["rows"] if r["status"] != "succeeded"]
    if failed:
        print(f"\n{len(failed)} jobs did not succeed: {failed}")
    print("\nEach request (wall, queue wait, run; alignment progress when it finished):\n")
    for r in out["rows"]:
        extra = (
            f", {r['alignments_computed']} alignments computed"
            if r.get("alignments_computed") is not None
            else ""
        )
        if r.get("mesh_alignments_computed") is not None:
            extra += (
                f", whole-mesh {r['mesh_alignments_computed']} computed / "
                f"{r['mesh_alignments_reused']} reused"
            )
        print(
            f"- {r['what']} {r['index']}: {r['wall']:.2f} s (queued {r['queued'] or 0:.2f} s, "
            f"run {r['run'] or 0:.2f} s{extra}); alignment "
            f"{'running' if r['align_running'] else 'finished'} at {r['align_progress']:.2f}"
        )


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--backend", choices=["sqlite", "postgresql"], default="sqlite")
    p.add_argument("--psb", type=Path, default=None)
    p.add_argument("--source", default="21", help="PSB model id of the cup the grasps are on")
    p.add_argument("--repeat", type=int, default=10, help="measurements of each job")
    p.add_argument("--pause", type=float, nargs=2, default=(0.5, 2.0), help="seconds, min max")
    p.add_argument("--physical-size", type=float, default=0.12)
    p.add_argument("--n-jobs", type=int, default=2, help="SEGXFER_N_JOBS of the worker")
    p.add_argument(
        "--pg-url",
        default=os.environ.get(
            "SEGXFER_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
        ),
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    out = run(args)
    report(out, argv if argv is not None else sys.argv[1:])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
