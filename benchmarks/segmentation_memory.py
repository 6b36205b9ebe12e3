"""Peak memory of joint segmentation as the category grows (synthetic mugs, one process).

Segments ``n`` synthetic mugs jointly (:func:`segxfer.segmentation.segment_category`,
``n_jobs=1``, default parameters) for each size, each in a fresh subprocess, and
reports the process's peak RSS (``ru_maxrss``), the traced peak of the category
weights alone (:func:`segxfer.selection.category_weights` rerun under
``tracemalloc`` on the same candidates) and the time of each step.

With ``--before-src DIR`` every size also runs with another checkout's ``segxfer``
first on the path (e.g. ``/work/main`` before the blocked weights), and the two
runs' labels, weights and ``sigma_d`` are compared:

    python benchmarks/segmentation_memory.py                          # 8 64 128 256
    python benchmarks/segmentation_memory.py --sizes 8 64 --before-src /work/main
    python benchmarks/segmentation_memory.py --lock /tmp/bench.lock   # flock per run

Prints Markdown (paste it into BENCHMARKS.md); ``--json`` writes every figure.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
OWN_SRC = HERE.parent.parent


def run_one(n: int, seed: int, dump: Path) -> dict:
    """Segment ``n`` mugs in this process; write labels and weights to ``dump`` (npz)."""
    import resource
    import tracemalloc

    import segxfer
    from segxfer.datasets.synthetic import make_category
    from segxfer.segmentation import SegmentationParams, segment_category
    from segxfer.selection import category_weights

    start = time.perf_counter()
    mugs = make_category("mug", n, seed=seed)
    t_make = time.perf_counter() - start
    rss_meshes = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    params = SegmentationParams()
    result = segment_category([(m.vertices, m.faces) for m in mugs], params, seed=seed, n_jobs=1)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    cands = [m.candidates for m in result.meshes]
    tracemalloc.start()
    t0 = time.perf_counter()
    cw = category_weights(cands, params.lam, params.gamma, params.eta_floor, params.match)
    t_weights = time.perf_counter() - t0
    _, traced = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    np.savez(
        dump,
        labels=np.concatenate([m.labels for m in result.meshes]),
        weights=np.concatenate([m.weights for m in result.meshes]),
        sigma_d=np.array([result.sigma_d]),
    )
    return {
        "meshes": n,
        "src": str(Path(segxfer.__file__).resolve().parent.parent),
        "faces_median": int(np.median([len(m.faces) for m in mugs])),
        "candidates": int(sum(len(c) for c in cands)),
        "segments_per_mesh": result.mean_segments,
        "make_seconds": t_make,
        "candidates_seconds": result.timings["candidates"],
        "selection_seconds": result.timings["selection"],
        "weights_seconds": t_weights,
        "peak_rss_mb_meshes": rss_meshes,
        "peak_rss_mb": rss,
        "weights_traced_peak_mb": traced / 2**20,
        "sigma_d": cw.sigma_d,
    }


@contextmanager
def maybe_locked(path: str | None):
    """Hold ``flock(path)`` for the block (nothing when ``path`` is None)."""
    if path is None:
        yield
        return
    with open(path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _subprocess(n: int, seed: int, src: Path, dump: Path, lock: str | None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    with maybe_locked(lock):
        load = os.getloadavg()[0]
        proc = subprocess.run(
            [sys.executable, str(HERE), "--one", str(n), "--seed", str(seed), "--dump", str(dump)],
            capture_output=True,
            text=True,
            check=False,
            env=env,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark subprocess ({n} meshes, {src}) failed:\n{proc.stderr}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["load_1min_before"] = load
    return row


def compare(a: Path, b: Path) -> dict:
    """Labels equal?  Largest relative weight difference, sigma_d equal?"""
    x, y = np.load(a), np.load(b)
    w0, w1 = x["weights"], y["weights"]
    scale = np.maximum(np.abs(w0), np.finfo(float).tiny)
    return {
        "labels_equal": bool(np.array_equal(x["labels"], y["labels"])),
        "weights_max_rel_diff": float(np.max(np.abs(w0 - w1) / scale)) if len(w0) else 0.0,
        "sigma_d_equal": bool(x["sigma_d"][0] == y["sigma_d"][0]),
    }


def markdown(rows: list[dict]) -> str:
    head = (
        "| meshes | code | candidates | peak RSS MB | weights traced peak MB | candidates s "
        "| selection s | weights s | same labels as before | max rel. weight diff | load |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        same = r.get("compare")
        lines.append(
            f"| {r['meshes']} | {r['code']} | {r['candidates']} | {r['peak_rss_mb']:.0f} | "
            f"{r['weights_traced_peak_mb']:.1f} | {r['candidates_seconds']:.1f} | "
            f"{r['selection_seconds']:.1f} | {r['weights_seconds']:.2f} | "
            f"{'—' if same is None else ('yes' if same['labels_equal'] else '**no**')} | "
            f"{'—' if same is None else format(same['weights_max_rel_diff'], '.1e')} | "
            f"{r['load_1min_before']:.2f} |"
        )
    return head + "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[8, 64, 128, 256])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--before-src", default=None, help="another checkout whose segxfer runs first, to compare"
    )
    parser.add_argument("--lock", default=None, help="flock this file around each run")
    parser.add_argument("--json", default=None, help="write all figures to this file")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--dump", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.one is not None:
        print(json.dumps(run_one(args.one, args.seed, Path(args.dump))))
        return 0

    rows = []
    with tempfile.TemporaryDirectory(prefix="segmem-") as tmp:
        for n in args.sizes:
            before = None
            if args.before_src:
                dump_b = Path(tmp) / f"before-{n}.npz"
                before = _subprocess(n, args.seed, Path(args.before_src), dump_b, args.lock)
                before["code"] = "before"
                rows.append(before)
            dump_a = Path(tmp) / f"after-{n}.npz"
            after = _subprocess(n, args.seed, OWN_SRC, dump_a, args.lock)
            after["code"] = "after" if args.before_src else "this"
            if before is not None:
                after["compare"] = compare(dump_b, dump_a)
            rows.append(after)
            print(
                f"# {n} meshes: peak {after['peak_rss_mb']:.0f} MB"
                + (f" (before {before['peak_rss_mb']:.0f} MB)" if before else ""),
                file=sys.stderr,
                flush=True,
            )
    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; machine: {platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}; seed={args.seed}; "
        f"sizes {args.sizes}\n"
    )
    print(markdown(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
