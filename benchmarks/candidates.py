"""Candidates of one 30k-face mesh: cold (new process, first call) and warm, per stage.

The per-mesh step of the segmentation (:func:`segxfer.segmentation.mesh_candidates`:
dual graph, Eqs. 2-4 clustering, fuzzy cuts, union statistics, D2) on the largest
PSB mesh of every category that has one of at least 29,000 faces (cup 24,
table 144, teddy 171, bearing 355, four-legged 387 in the shared subset):

    python benchmarks/candidates.py                          # every backend available
    python benchmarks/candidates.py --backends python,compiled --runs 5
    python benchmarks/candidates.py --backends default       # code without the backend parameter

* **cold**: a new Python process per run imports segxfer, loads the mesh and times
  the first call (so a JIT compile or a cache load, and the compiled extension's
  import, count); the import of ``segxfer.segmentation`` is timed apart.
* **warm**: one process, one untimed call, then ``--runs`` timed calls, each split
  into its stages.

Every child runs with one BLAS/OpenMP thread (like a joblib worker). Prints a Markdown
table of medians (and min-max) over the runs; ``--json`` writes every figure. The data
is read from ``--psb``, ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``; without it the
script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: The largest PSB mesh of each category with one of >= 29,000 faces.
MESHES = {"cup": 24, "table": 144, "teddy": 171, "bearing": 355, "fourleg": 387}
STAGES = ("dual_graph", "agglomerate", "fuzzy_cuts", "statistics", "d2")
_THREADS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _kwargs(backend: str) -> dict:
    """``generate_candidates`` keyword for a backend; ``default`` passes none (old code)."""
    return {} if backend == "default" else {"backend": backend}


def _load(root: Path, model_id: int):
    from segxfer.io import load_mesh

    return load_mesh(root / "off" / f"{model_id}.off")


def cold_one(root: Path, model_id: int, backend: str) -> dict:
    """In this (new) process: import, load, and time the first candidates call."""
    start = time.perf_counter()
    from segxfer.dual_graph import build_dual_graph
    from segxfer.segmentation import SegmentationParams

    import_s = time.perf_counter() - start
    from segxfer.candidates import generate_candidates

    mesh = _load(root, model_id)
    params = SegmentationParams()
    start = time.perf_counter()
    graph = build_dual_graph(mesh.vertices, mesh.faces, params.alpha)
    generate_candidates(
        graph,
        np.random.default_rng(np.random.SeedSequence(0)),
        k=params.k,
        beta=params.beta,
        d2_samples=params.d2_samples,
        d2_bins=params.d2_bins,
        d2_max_distance=params.d2_max_distance,
        **_kwargs(backend),
    )
    return {"import_s": import_s, "first_call_s": time.perf_counter() - start}


def _staged(mesh, params, backend: str) -> dict:
    """One candidates run, mirroring :func:`segxfer.candidates.generate_candidates`, per stage."""
    from segxfer import candidates as cand
    from segxfer.dual_graph import build_dual_graph
    from segxfer.fuzzy_cuts import refine_boundaries, segment_adjacency
    from segxfer.hierarchical import agglomerate

    kw = _kwargs(backend)
    t = [time.perf_counter()]
    graph = build_dual_graph(mesh.vertices, mesh.faces, params.alpha)
    t.append(time.perf_counter())
    initial = agglomerate(graph.face_areas, graph.pairs, graph.cost, params.k, **kw).labels
    t.append(time.perf_counter())
    base = refine_boundaries(graph, initial, params.beta)
    t.append(time.perf_counter())
    n_base = int(base.max()) + 1
    seg_area = np.bincount(base, weights=graph.face_areas, minlength=n_base)
    seg_pairs, shared = segment_adjacency(graph.pairs, base, graph.cost)
    membership = cand._merge_candidates(seg_area, seg_pairs, shared, **kw)
    sums = cand.base_sums(graph, base)
    stats = cand.union_statistics(membership, *sums)
    t.append(time.perf_counter())
    cand.union_d2(
        graph.vertices,
        graph.faces,
        base,
        membership,
        stats,
        np.random.default_rng(0),
        params.d2_samples,
        params.d2_bins,
        params.d2_max_distance,
    )
    t.append(time.perf_counter())
    out = {s: t[i + 1] - t[i] for i, s in enumerate(STAGES)}
    out["total"] = t[-1] - t[0]
    return out


def warm_runs(root: Path, model_id: int, backend: str, runs: int) -> dict:
    """One untimed call, then ``runs`` timed ones, in this process."""
    from segxfer.segmentation import SegmentationParams

    mesh = _load(root, model_id)
    params = SegmentationParams()
    _staged(mesh, params, backend)
    rows = [_staged(mesh, params, backend) for _ in range(runs)]
    return {"faces": len(mesh.faces), **{k: [r[k] for r in rows] for k in rows[0]}}


def _child(args: list[str]) -> dict:
    env = dict(os.environ, **dict.fromkeys(_THREADS, "1"))
    proc = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False, env=env
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child {args} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _med(values: list[float]) -> str:
    return f"{np.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--psb", default=None)
    parser.add_argument(
        "--backends",
        default="python,compiled",
        help="comma-separated agglomerate backends (python, compiled, auto; 'default' "
        "calls without the parameter, for code that predates it)",
    )
    parser.add_argument("--categories", default=",".join(MESHES))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--json", default=None)
    parser.add_argument("--cold-one", nargs=2, metavar=("MODEL", "BACKEND"), help=argparse.SUPPRESS)
    parser.add_argument("--warm-one", nargs=2, metavar=("MODEL", "BACKEND"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    from segxfer.datasets.psb import find_psb_root

    root = find_psb_root(args.psb)
    if root is None:
        where = args.psb or os.environ.get("SEGXFER_PSB_DIR") or "../shared/data/psb"
        print(f"skipped: PSB data not found at {where} (set --psb or SEGXFER_PSB_DIR)")
        return 0
    if args.cold_one:
        print(json.dumps(cold_one(root, int(args.cold_one[0]), args.cold_one[1])))
        return 0
    if args.warm_one:
        print(json.dumps(warm_runs(root, int(args.warm_one[0]), args.warm_one[1], args.runs)))
        return 0

    rows = []
    for backend in [b for b in args.backends.split(",") if b]:
        for cat in [c for c in args.categories.split(",") if c]:
            model = str(MESHES[cat])
            cold = [
                _child(["--psb", str(root), "--cold-one", model, backend]) for _ in range(args.runs)
            ]
            warm = _child(
                ["--psb", str(root), "--runs", str(args.runs), "--warm-one", model, backend]
            )
            row = {
                "backend": backend,
                "category": cat,
                "model": int(model),
                "faces": warm.pop("faces"),
                "cold_first_call": [c["first_call_s"] for c in cold],
                "cold_import": [c["import_s"] for c in cold],
                **{f"warm_{k}": v for k, v in warm.items()},
            }
            rows.append(row)
            print(
                f"# {backend:8s} {cat:8s} cold {np.median(row['cold_first_call']):.3f} s  "
                f"warm {np.median(row['warm_total']):.3f} s",
                file=sys.stderr,
                flush=True,
            )
    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; machine: {platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}; "
        f"load {os.getloadavg()[0]:.2f}; runs={args.runs}; median (min-max) seconds\n"
    )
    print(
        "| backend | mesh (faces) | cold: first call | cold: import | warm: total "
        "| dual graph | Eqs. 2-4 | fuzzy cuts | statistics | D2 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        stages = " | ".join(f"{np.median(r[f'warm_{s}']):.3f}" for s in STAGES)
        print(
            f"| {r['backend']} | {r['category']} {r['model']} ({r['faces']}) "
            f"| {_med(r['cold_first_call'])} | {_med(r['cold_import'])} "
            f"| {_med(r['warm_total'])} | {stages} |"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
