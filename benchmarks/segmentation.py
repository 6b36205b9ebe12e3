"""Segmentation quality and speed on the Princeton Segmentation Benchmark.

Segments each category of the PSB subset jointly (20 meshes) and scores every
mesh against all of its human segmentations, as the benchmark does:

    python benchmarks/segmentation.py                      # every category present, both variants
    python benchmarks/segmentation.py --categories paper   # the paper's four (cup, glasses, plier, bearing)
    python benchmarks/segmentation.py --categories cup --variants segxfer --jobs 2

By default every PSB category with at least one mesh under the data root is run
(the shared subset has nine: the paper's four and five more, to check that no
parameter is fitted to the paper's categories).

Each (category, variant) runs in a fresh subprocess so its peak memory (main
process + largest joblib worker) is its own. Prints a Markdown table (paste it
into BENCHMARKS.md) and, with ``--json``, writes every figure to a file.

The data is read from ``--psb``, ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``;
without it the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: The paper's four categories (``--categories paper``).
PAPER_CATEGORIES = ("cup", "glasses", "plier", "bearing")
VARIANTS = ("segxfer", "paper")
METRICS = (
    "rand_index_error",
    "hamming",
    "hamming_rm",
    "hamming_rf",
    "cut_discrepancy",
    "gce",
    "lce",
)


def run_one(root: Path, category: str, variant: str, jobs: int, seed: int) -> dict:
    """Segment one category with one variant; returns its figures."""
    import trimesh
    from joblib.externals.loky import get_reusable_executor

    from segxfer.datasets.psb import list_models, load_human_segmentations
    from segxfer.evaluate import mean_scores, score_against_references
    from segxfer.io import load_mesh
    from segxfer.segmentation import SegmentationParams, mesh_candidates, segment_category

    models = list_models(root, category)
    meshes = [load_mesh(m.mesh_path) for m in models]
    params = SegmentationParams() if variant == "segxfer" else SegmentationParams.paper()
    start = time.perf_counter()
    result = segment_category(meshes, params, seed=seed, n_jobs=jobs)
    wall = time.perf_counter() - start
    get_reusable_executor().shutdown(wait=True)

    scores = []
    for model, mesh, seg in zip(models, meshes, result.meshes, strict=True):
        raw = trimesh.load(model.mesh_path, process=False)
        refs = load_human_segmentations(model, mesh.n_input_faces)
        scores.append(
            score_against_references(raw.vertices, raw.faces, mesh.to_input_order(seg.labels), refs)
        )
    mean = mean_scores(scores).as_dict()
    faces = np.array([m.n_input_faces for m in meshes])
    big = faces >= 29_000
    # Candidates of one 30k-face mesh, alone on one core (the parallel run above
    # shares the cores, so its per-mesh times are not this figure).
    cand_secs = np.array(
        [
            mesh_candidates(m.vertices, m.faces, params, np.random.SeedSequence(seed))[1]
            for m in [m for m, b in zip(meshes, big, strict=True) if b][:5]
        ]
    )
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {
        "category": category,
        "variant": variant,
        "meshes": len(meshes),
        "faces_median": int(np.median(faces)),
        "segments_per_mesh": result.mean_segments,
        "wall_seconds": wall,
        "seconds_per_mesh": wall / len(meshes),
        "candidate_seconds_30k_median": float(np.median(cand_secs)) if len(cand_secs) else None,
        "candidate_seconds_30k_max": float(cand_secs.max()) if len(cand_secs) else None,
        "peak_rss_mb_main": self_kb / 1024,
        "peak_rss_mb_worker": child_kb / 1024,
        "peak_rss_mb_total": (self_kb + max(jobs, 1) * child_kb if jobs != 1 else self_kb) / 1024,
        **mean,
    }


def human_row(root: Path, category: str) -> dict:
    """Each human segmentation against the others, averaged per model then over models."""
    import trimesh

    from segxfer.datasets.psb import list_models, load_human_segmentations
    from segxfer.evaluate import human_consistency, mean_scores

    scores = []
    for model in list_models(root, category):
        raw = trimesh.load(model.mesh_path, process=False)
        refs = load_human_segmentations(model, len(raw.faces))
        scores.append(human_consistency(raw.vertices, raw.faces, refs))
    return {"category": category, "variant": "human", **mean_scores(scores).as_dict()}


def _categories(root: Path, spec: str | None) -> list[str]:
    """The categories to run: ``spec`` split on commas, ``"paper"`` for the paper's four,
    or (``None``) every PSB category with at least one mesh under ``root``, in id order."""
    from segxfer.datasets.psb import PSB_CATEGORIES, list_models

    if spec is None:
        return [c for c in PSB_CATEGORIES if list_models(root, c)]
    if spec == "paper":
        return list(PAPER_CATEGORIES)
    return [c for c in spec.split(",") if c]


def _subprocess(args: list[str]) -> dict:
    proc = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark subprocess {args} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _fmt(x, digits=3) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}"


def markdown(rows: list[dict], humans: dict[str, dict]) -> str:
    head = (
        "| category | variant | 1 − RI | Hamming (Rm / Rf) | cut discr. | GCE | LCE | segments/mesh "
        "| s/mesh (wall) | cand. s, 30k mesh (median / max of 5) | peak RSS MB (main + workers) |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for r in rows:
        lines.append(
            f"| {r['category']} | {r['variant']} | {_fmt(r['rand_index_error'])} | "
            f"{_fmt(r['hamming'])} ({_fmt(r['hamming_rm'])} / {_fmt(r['hamming_rf'])}) | "
            f"{_fmt(r['cut_discrepancy'])} | {_fmt(r['gce'])} | {_fmt(r['lce'])} | "
            f"{_fmt(r['segments_per_mesh'], 2)} | {_fmt(r['seconds_per_mesh'], 2)} | "
            f"{_fmt(r['candidate_seconds_30k_median'], 2)} / {_fmt(r['candidate_seconds_30k_max'], 2)} | "
            f"{_fmt(r['peak_rss_mb_total'], 0)} |"
        )
    for cat, h in humans.items():
        lines.append(
            f"| {cat} | human vs human | {_fmt(h['rand_index_error'])} | "
            f"{_fmt(h['hamming'])} ({_fmt(h['hamming_rm'])} / {_fmt(h['hamming_rf'])}) | "
            f"{_fmt(h['cut_discrepancy'])} | {_fmt(h['gce'])} | {_fmt(h['lce'])} | | | | |"
        )
    variants = sorted({r["variant"] for r in rows})
    summary = []
    for v in variants:
        mine = [r for r in rows if r["variant"] == v]
        vals = [r["rand_index_error"] for r in mine]
        worst = max(mine, key=lambda r: r["rand_index_error"])
        summary.append(
            f"mean 1 − RI over {len(vals)} categories, {v}: {np.mean(vals):.3f} "
            f"(worst {worst['category']} {worst['rand_index_error']:.3f})"
        )
        paper = [r["rand_index_error"] for r in mine if r["category"] in PAPER_CATEGORIES]
        if 0 < len(paper) < len(vals):
            summary.append(
                f"mean 1 − RI over the paper's {len(paper)} categories, {v}: {np.mean(paper):.3f}"
            )
    if humans:
        summary.append(
            f"mean 1 − RI, human vs human: {np.mean([h['rand_index_error'] for h in humans.values()]):.3f}"
        )
    return head + "\n".join(lines) + "\n\n" + "\n".join(f"- {s}" for s in summary) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--psb", default=None, help="PSB root (off/ and seg/Benchmark/)")
    parser.add_argument(
        "--categories",
        default=None,
        help="comma-separated PSB categories, or 'paper' for the paper's four "
        "(default: every category with meshes under the data root)",
    )
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-human", action="store_true", help="skip the human-vs-human rows")
    parser.add_argument("--json", default=None, help="write all figures to this file")
    parser.add_argument("--one", nargs=2, metavar=("CATEGORY", "VARIANT"), help=argparse.SUPPRESS)
    parser.add_argument("--human-one", metavar="CATEGORY", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    from segxfer.datasets.psb import find_psb_root

    root = find_psb_root(args.psb)
    if root is None:
        where = args.psb or os.environ.get("SEGXFER_PSB_DIR") or "../shared/data/psb"
        print(f"skipped: PSB data not found at {where} (set --psb or SEGXFER_PSB_DIR)")
        return 0
    if args.one:
        print(json.dumps(run_one(root, args.one[0], args.one[1], args.jobs, args.seed)))
        return 0
    if args.human_one:
        print(json.dumps(human_row(root, args.human_one)))
        return 0

    cats = _categories(root, args.categories)
    variants = [v for v in args.variants.split(",") if v]
    rows = []
    for cat in cats:
        for v in variants:
            row = _subprocess(
                [
                    "--psb",
                    str(root),
                    "--one",
                    cat,
                    v,
                    "--jobs",
                    str(args.jobs),
                    "--seed",
                    str(args.seed),
                ]
            )
            rows.append(row)
            print(
                f"# {cat:8s} {v:8s} 1-RI {row['rand_index_error']:.3f}  segs {row['segments_per_mesh']:.2f}  "
                f"wall/mesh {row['seconds_per_mesh']:.2f} s  "
                f"wall {row['wall_seconds']:.1f} s  peak {row['peak_rss_mb_total']:.0f} MB",
                file=sys.stderr,
                flush=True,
            )
    humans = (
        {}
        if args.no_human
        else {c: _subprocess(["--psb", str(root), "--human-one", c]) for c in cats}
    )
    print(
        f"date: {time.strftime('%Y-%m-%d')}; machine: {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; jobs={args.jobs}, seed={args.seed}\n"
    )
    print(markdown(rows, humans))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "human": humans}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
