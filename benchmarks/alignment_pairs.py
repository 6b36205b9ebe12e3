"""Alignment work of a whole category, every pair vs representatives (issue 15).

What the service's ``align_category`` job registers ahead of time, per PSB category:
every ordered same-cluster segment pair on different meshes (``alignment_pairs="all"``,
the paper's) against each segment to and from the cluster's representatives
(``"representatives"``, :mod:`segxfer.representatives`). Both modes on the same
segmentation and clustering (those of ``segxfer experiment``: meshes scaled to
0.15 m, ``segment_category`` and ``cluster_segments`` with ``--seed``), timed as
:meth:`segxfer.transfer.GraspTransferer.prefetch` of
:meth:`~segxfer.transfer.GraspTransferer.registration_pairs` with ``--jobs`` workers.

``--all-sample N`` times only a seeded random sample of N of the every-pair mode's
pairs and scales the time to its count (stated in the table as "sampled"): the full
every-pair work of a category takes minutes. Segmentations are cached in
``--cache-dir`` (``--prepare`` fills the cache without timing anything, so a run under
the benchmark lock times alignments only).

    python benchmarks/alignment_pairs.py --prepare --categories cup,plier
    flock /tmp/bench.lock python benchmarks/alignment_pairs.py --categories cup --jobs 2

Prints a Markdown table; ``--json`` writes the figures. Without PSB data it says so
and exits 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from segxfer.clustering import cluster_segments, segment_vectors
from segxfer.datasets.psb import find_psb_root, list_models
from segxfer.experiment import ExperimentConfig, _scaled
from segxfer.io import load_mesh
from segxfer.segmentation import segment_category
from segxfer.transfer import GraspTransferer, TransferMesh

CATEGORIES = "cup,glasses,airplane,table,teddy,plier,fish,bearing,fourleg"


def _segmented(root: Path, name: str, seed: int, cache: Path, jobs: int) -> dict:
    """Scaled meshes, labels, clusters and descriptors of a category (cached)."""
    models = list_models(root, name)
    config = ExperimentConfig(seed=seed)
    loaded = [load_mesh(m.mesh_path) for m in models]
    scaled = [_scaled(m.vertices, config, f"{name}/{i}") for i, m in enumerate(loaded)]
    faces = [np.asarray(m.faces, dtype=np.int64) for m in loaded]
    path = cache / f"{name}-seed{seed}.npz"
    if path.exists():
        data = np.load(path)
        labels = [data[f"labels{i}"] for i in range(len(models))]
        X, mesh_index, clusters = data["X"], data["mesh_index"], data["clusters"]
    else:
        seg = segment_category(
            list(zip(scaled, faces, strict=True)), config.segmentation, seed=seed, n_jobs=jobs
        )
        X, mesh_index, _ = segment_vectors(seg)
        clusters = np.asarray(cluster_segments(X, mesh_index=mesh_index, seed=seed).labels)
        labels = [np.asarray(s.labels, dtype=np.int64) for s in seg.meshes]
        cache.mkdir(parents=True, exist_ok=True)
        np.savez(
            path,
            X=X,
            mesh_index=mesh_index,
            clusters=clusters,
            **{f"labels{i}": lab for i, lab in enumerate(labels)},
        )
    return {
        i: TransferMesh(
            scaled[i],
            faces[i],
            labels[i],
            clusters[mesh_index == i],
            descriptors=X[mesh_index == i],
        )
        for i in range(len(models))
    }


def _time_mode(meshes: dict, mode: str, args, sample: int | None) -> dict:
    tr = GraspTransferer(meshes, seed=args.seed, alignment_pairs=mode)
    pairs = tr.registration_pairs()
    timed = pairs
    if sample is not None and sample < len(pairs):
        rng = np.random.default_rng(args.seed)
        timed = [pairs[i] for i in sorted(rng.choice(len(pairs), sample, replace=False))]
    start = time.perf_counter()
    tr.prefetch(timed, n_jobs=args.jobs)
    wall = time.perf_counter() - start
    lcps = np.array([tr.alignments[p].lcp for p in timed])
    return {
        "pairs": len(pairs),
        "timed": len(timed),
        "seconds": wall * len(pairs) / max(len(timed), 1),
        "measured_seconds": wall,
        "sampled": len(timed) < len(pairs),
        "mean_lcp": float(np.mean(lcps)) if len(lcps) else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--psb", type=Path, default=None)
    p.add_argument("--categories", default=CATEGORIES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--all-sample", type=int, default=None)
    p.add_argument("--cache-dir", type=Path, default=Path("/tmp/segxfer-alignment-pairs"))
    p.add_argument("--prepare", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    root = find_psb_root(args.psb)
    if root is None:
        print("PSB data not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb); skipping")
        return 0
    rows = []
    for name in [c for c in args.categories.split(",") if c]:
        meshes = _segmented(root, name, args.seed, args.cache_dir, args.jobs)
        if args.prepare:
            print(f"{name}: segmentation cached")
            continue
        row = {"category": name, "meshes": len(meshes)}
        row["all"] = _time_mode(meshes, "all", args, args.all_sample)
        row["representatives"] = _time_mode(meshes, "representatives", args, None)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    if args.prepare:
        return 0
    print(
        "| category | pairs (all) | time (all) | pairs (representatives) | time (representatives) |"
    )
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        a, b = r["all"], r["representatives"]
        note = f" (sampled {a['timed']})" if a["sampled"] else ""
        print(
            f"| {r['category']} | {a['pairs']} | {a['seconds']:.1f} s{note} | "
            f"{b['pairs']} | {b['seconds']:.1f} s |"
        )
    if args.json:
        args.json.write_text(
            json.dumps(
                {"args": vars(args) | {"psb": str(root)}, "rows": rows}, default=str, indent=1
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
