"""Which Gaussian mixture clusters D2 segment descriptors best (paper Section V).

Segments synthetic categories (``mug``, ``pliers``, ``table``; several seeds)
with :func:`segxfer.segmentation.segment_category`, gives each segment the
part type of the majority of its faces (both jaws of a plier are one type,
both handles another), and clusters all segments of each category with every
combination of

* preprocessing: the raw 384-d vectors (the paper), their square roots
  (Hellinger), standardized features, each optionally projected on a few
  principal axes;
* ``covariance_type`` in {full, tied, diag, spherical};
* relative ``reg_covar`` (see :func:`segxfer.clustering.cluster_segments`),

with ``g`` = mean segments per mesh (the paper's choice) and ``--gmm-seeds``
mixture seeds per category (scores are their mean); ``n_init`` is 5, or 1 on
the 384-d rows (sklearn's default, and what keeps a full 384 x 384 covariance
affordable here; in 384 dimensions EM stops at its k-means start after one or
two iterations anyway).

Scores: adjusted Rand index (ARI) of the clusters against the part types, its
worst single run, and homogeneity (1 = no cluster mixes part types); "pure
segments" repeats the ARI on the segments whose faces are at least 90% of one
part type, leaving segmentation errors (e.g. a jaw merged with the hinge) out.
Also reports the paper's literal setting (full covariance on the raw 384-d
vectors with the smallest ``reg_covar`` that fits) and, for two rows, the ARI
if ``g`` were the true number of part types.

    python benchmarks/clustering.py      # 9 categories of 12 meshes: ~1.5 min on 2 idle cores
    python benchmarks/clustering.py --seeds 0,1,2,3,4,5 --gmm-seeds 3      # the module docstring's
    python benchmarks/clustering.py --meshes 20 --seeds 10,11,12 --gmm-seeds 3

Prints Markdown (paste it into BENCHMARKS.md); progress goes to stderr. When
the Princeton Segmentation Benchmark is found (``--psb``, ``$SEGXFER_PSB_DIR``
or ``../shared/data/psb``) and ``--psb-categories`` names some categories, it
also prints the default clustering's cluster sizes for them, as information
only (the PSB has no part types to score against; a 20-mesh category takes
from about 20 s to several minutes to segment).
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import sys
import time
import warnings

import numpy as np
from threadpoolctl import threadpool_limits

KINDS = ("mug", "pliers", "table")
COVARIANCES = ("full", "tied", "diag", "spherical")
REGS = (1e-6, 1e-4, 1e-2, 0.1, 0.2, 0.3)
#: A segment is "pure" when at least this fraction of its faces belong to its part type.
PURE = 0.9
#: (label, transform, n_components)
PREPROCESSINGS = (
    ("raw 384-d", "none", None),
    ("sqrt 384-d", "sqrt", None),
    ("standardized 384-d", "standardize", None),
    ("raw + PCA 3", "none", 3),
    ("standardized + PCA 3", "standardize", 3),
    ("sqrt + PCA 2", "sqrt", 2),
    ("sqrt + PCA 3", "sqrt", 3),
    ("sqrt + PCA 5", "sqrt", 5),
    ("sqrt + PCA 10", "sqrt", 10),
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def make_dataset(kind: str, n_meshes: int, seed: int, jobs: int) -> dict:
    """Segment one synthetic category; descriptors, mesh ids and part types of its segments."""
    from segxfer.clustering import segment_vectors
    from segxfer.datasets.synthetic import make_category
    from segxfer.segmentation import segment_category

    meshes = make_category(kind, n_meshes, seed=seed)
    seg = segment_category(meshes, seed=seed, n_jobs=jobs)
    X, mesh_index, segment_index = segment_vectors(seg)
    types, purity = [], []
    for mi, si in zip(mesh_index, segment_index, strict=True):
        mesh = meshes[mi]
        names = np.asarray(mesh.part_types)[mesh.labels[seg.meshes[mi].segments[si].faces]]
        values, counts = np.unique(names, return_counts=True)
        types.append(str(values[np.argmax(counts)]))
        purity.append(counts.max() / counts.sum())
    parts = sum(len(m.part_types) for m in meshes) / n_meshes
    return {
        "kind": kind,
        "seed": seed,
        "X": X,
        "mesh_index": mesh_index,
        "types": np.asarray(types),
        "purity": np.asarray(purity),
        "segments_per_mesh": seg.mean_segments,
        "parts_per_mesh": parts,
        "seconds": seg.seconds,
    }


def score_one(
    data: dict, transform: str, n_components, cov: str, reg: float, n_clusters=None, gmm_seeds=1
) -> dict:
    """ARI, homogeneity and non-empty clusters of one setting on one category (mean over seeds)."""
    from sklearn.metrics import adjusted_rand_score, homogeneity_score

    from segxfer.clustering import cluster_segments

    scores = []
    for s in range(gmm_seeds):
        c = cluster_segments(
            data["X"],
            n_clusters,
            mesh_index=data["mesh_index"],
            transform=transform,
            n_components=n_components,
            covariance_type=cov,
            reg_covar=reg,
            n_init=1 if n_components is None else 5,
            seed=1000 * data["seed"] + s,
        )
        pure = data["purity"] >= PURE
        scores.append(
            (
                adjusted_rand_score(data["types"], c.labels),
                homogeneity_score(data["types"], c.labels),
                int((c.cluster_sizes > 0).sum()),
                adjusted_rand_score(data["types"][pure], c.labels[pure]),
            )
        )
    ari, hom, used, ari_pure = np.mean(scores, axis=0)
    worst = min(s[0] for s in scores)
    return {
        "ari": float(ari),
        "homogeneity": float(hom),
        "used": float(used),
        "worst": float(worst),
        "ari_pure": float(ari_pure),
    }


def smallest_fitting_reg(data: dict) -> float:
    """Smallest relative reg_covar (decades from 0) that a full 384-d raw GMM fits with."""
    from segxfer.clustering import cluster_segments

    for reg in (0.0, *(10.0**e for e in range(-15, 0))):
        try:
            cluster_segments(
                data["X"],
                mesh_index=data["mesh_index"],
                transform="none",
                n_components=None,
                covariance_type="full",
                reg_covar=reg,
                n_init=1,
                seed=data["seed"],
            )
        except ValueError:
            continue
        return reg
    return float("nan")


def _grid_task(datasets: dict, key, gmm_seeds: int) -> tuple:
    (_, transform, ncomp), cov, reg = key
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scores = {
            dk: score_one(d, transform, ncomp, cov, reg, gmm_seeds=gmm_seeds)
            for dk, d in datasets.items()
        }
    return key, scores


def summarize(scores: dict, kinds) -> dict:
    per = {k: np.mean([s["ari"] for (kk, _), s in scores.items() if kk == k]) for k in kinds}
    return {
        "per": per,
        "mean": float(np.mean(list(per.values()))),
        "homogeneity": float(np.mean([s["homogeneity"] for s in scores.values()])),
        "worst": float(min(s["worst"] for s in scores.values())),
        "used": float(np.mean([s["used"] for s in scores.values()])),
        "ari_pure": float(
            np.mean(
                [
                    np.mean([s["ari_pure"] for (kk, _), s in scores.items() if kk == k])
                    for k in kinds
                ]
            )
        ),
    }


def markdown_grid(rows: list, kinds, default_key) -> str:
    head = (
        "| preprocessing | covariance | reg_covar | "
        + " | ".join(kinds)
        + " | mean ARI | worst | homogeneity | clusters used | mean ARI, pure segments |\n"
        + "|---|---|---|"
        + "---|" * len(kinds)
        + "---|---|---|---|---|\n"
    )
    lines = []
    for key, s in rows:
        (label, _, _), cov, reg = key
        mark = " **(default)**" if key == default_key else ""
        paper = " (paper)" if label == "raw 384-d" and cov == "full" else ""
        lines.append(
            f"| {label}{paper} | {cov} | {reg:g}{mark} | "
            + " | ".join(f"{s['per'][k]:.3f}" for k in kinds)
            + f" | {s['mean']:.3f} | {s['worst']:.2f} | {s['homogeneity']:.3f} | {s['used']:.1f} "
            f"| {s['ari_pure']:.3f} |"
        )
    return head + "\n".join(lines) + "\n"


def psb_sizes(root, categories, jobs: int, seed: int) -> str:
    from segxfer.clustering import cluster_segments, segment_vectors
    from segxfer.datasets.psb import list_models
    from segxfer.io import load_mesh
    from segxfer.segmentation import segment_category

    lines = [
        "| PSB category | meshes | segments/mesh | g | cluster sizes | seconds |",
        "|---|---|---|---|---|---|",
    ]
    for cat in categories:
        start = time.perf_counter()
        meshes = [load_mesh(m.mesh_path) for m in list_models(root, cat)]
        seg = segment_category(meshes, seed=seed, n_jobs=jobs)
        X, mesh_index, _ = segment_vectors(seg)
        c = cluster_segments(X, mesh_index=mesh_index, seed=seed)
        secs = time.perf_counter() - start
        lines.append(
            f"| {cat} | {len(meshes)} | {seg.mean_segments:.2f} | {c.n_clusters} | "
            f"{sorted(c.cluster_sizes.tolist(), reverse=True)} | {secs:.0f} |"
        )
        log(f"# PSB {cat}: {secs:.0f} s")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--meshes", type=int, default=12, help="meshes per synthetic category")
    parser.add_argument(
        "--seeds", default="0,1,2", help="synthetic category seeds (also seed the segmentation)"
    )
    parser.add_argument("--gmm-seeds", type=int, default=1, help="mixture seeds per category")
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--psb", default=None, help="PSB root (off/ and seg/Benchmark/)")
    parser.add_argument(
        "--psb-categories", default="", help="e.g. plier,glasses or all (default: none)"
    )
    args = parser.parse_args(argv)

    from joblib import Parallel, delayed

    from segxfer.clustering import cluster_segments

    kinds = [k for k in args.kinds.split(",") if k]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    start = time.perf_counter()
    datasets = {}
    for kind, seed in itertools.product(kinds, seeds):
        d = make_dataset(kind, args.meshes, seed, args.jobs)
        datasets[(kind, seed)] = d
        log(
            f"# {kind} seed {seed}: {len(d['X'])} segments, {d['segments_per_mesh']:.2f}/mesh "
            f"({d['parts_per_mesh']:.0f} parts), purity min {d['purity'].min():.2f}, {d['seconds']:.1f} s"
        )
    t_seg = time.perf_counter() - start

    defaults = cluster_segments.__kwdefaults__
    default_key = None
    keys = []
    for prep, cov, reg in itertools.product(PREPROCESSINGS, COVARIANCES, REGS):
        keys.append((prep, cov, reg))
        if (prep[1], prep[2], cov, reg) == (
            defaults["transform"],
            defaults["n_components"],
            defaults["covariance_type"],
            defaults["reg_covar"],
        ):
            default_key = (prep, cov, reg)
    if default_key is None:  # the default is outside the grid: measure it too
        prep = ("default", defaults["transform"], defaults["n_components"])
        default_key = (prep, defaults["covariance_type"], defaults["reg_covar"])
        keys.append(default_key)
    results = Parallel(n_jobs=args.jobs)(
        delayed(_grid_task)(datasets, k, args.gmm_seeds) for k in keys
    )
    scored = {key: summarize(scores, kinds) for key, scores in results}
    t_grid = time.perf_counter() - start - t_seg
    log(f"# grid of {len(keys)} settings: {t_grid:.0f} s")

    # The paper's literal choice: full covariance on raw 384-d with the smallest reg that fits.
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minimal = {dk: smallest_fitting_reg(d) for dk, d in datasets.items()}
        paper = {
            dk: score_one(d, "none", None, "full", minimal[dk], gmm_seeds=args.gmm_seeds)
            for dk, d in datasets.items()
        }
        # What if g were known: the true number of part types.
        oracle_rows = []
        for key in (default_key, ((PREPROCESSINGS[0]), "full", 1e-6)):
            (_, transform, ncomp), cov, reg = key
            sc = {
                dk: score_one(
                    d, transform, ncomp, cov, reg, len(np.unique(d["types"])), args.gmm_seeds
                )
                for dk, d in datasets.items()
            }
            oracle_rows.append((key, summarize(sc, kinds)))
    paper_s = summarize(paper, kinds)

    eligible = [(k, s) for k, s in scored.items() if s["homogeneity"] >= 0.9]
    best_pure = max(eligible, key=lambda ks: ks[1]["mean"]) if eligible else None
    best_any = max(scored.items(), key=lambda ks: ks[1]["mean"])

    print(
        f"date: {time.strftime('%Y-%m-%d')}; machine: {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; {args.meshes} meshes per category, seeds {seeds}; "
        f"segmentation {t_seg:.0f} s, clustering grid {t_grid:.0f} s\n"
    )
    print("Segmentation of the synthetic categories (majority part type per segment):\n")
    print("| category | seed | segments/mesh | parts/mesh | segments per type | min purity |")
    print("|---|---|---|---|---|---|")
    for (kind, seed), d in datasets.items():
        vals, cnts = np.unique(d["types"], return_counts=True)
        per_type = ", ".join(f"{v} {c}" for v, c in zip(vals, cnts, strict=True))
        print(
            f"| {kind} | {seed} | {d['segments_per_mesh']:.2f} | {d['parts_per_mesh']:.0f} | "
            f"{per_type} | {d['purity'].min():.2f} |"
        )
    print()
    print("Key settings (ARI against part types, g = mean segments per mesh):\n")
    summary = [(default_key, scored[default_key])]
    if best_pure and best_pure[0] != default_key:
        summary.append(best_pure)
    if best_any[0] not in (default_key, best_pure and best_pure[0]):
        summary.append(best_any)
    print(markdown_grid(summary, kinds, default_key), end="")
    regs = sorted(set(minimal.values()))
    print(
        f"| raw 384-d (paper, smallest fitting reg_covar: {', '.join(f'{r:g}' for r in regs)}) | full | "
        f"min | "
        + " | ".join(f"{paper_s['per'][k]:.3f}" for k in kinds)
        + f" | {paper_s['mean']:.3f} | {paper_s['worst']:.2f} | {paper_s['homogeneity']:.3f} | {paper_s['used']:.1f} "
        f"| {paper_s['ari_pure']:.3f} |"
    )
    if best_pure:
        print(
            f"\n- best mean ARI with homogeneity >= 0.9: {best_pure[0][0][0]}, {best_pure[0][1]}, "
            f"reg_covar {best_pure[0][2]:g} ({best_pure[1]['mean']:.3f})"
        )
    print(
        f"- best mean ARI overall: {best_any[0][0][0]}, {best_any[0][1]}, reg_covar {best_any[0][2]:g} "
        f"({best_any[1]['mean']:.3f}, homogeneity {best_any[1]['homogeneity']:.3f})"
    )
    print()
    print("If g were the true number of part types (mug 2, pliers 3, table 2):\n")
    print(markdown_grid(oracle_rows, kinds, default_key))
    print(
        "All settings (g = mean segments per mesh; mean = mean over categories of the mean over seeds):\n"
    )
    print(markdown_grid([(k, scored[k]) for k in keys], kinds, default_key))

    if args.psb_categories:
        from segxfer.datasets.psb import find_psb_root

        root = find_psb_root(args.psb)
        if root is None:
            print("PSB: skipped, data not found (set --psb or SEGXFER_PSB_DIR)")
        else:
            cats = [c for c in args.psb_categories.split(",") if c]
            if cats == ["all"]:
                cats = ["cup", "glasses", "plier", "bearing"]
            print("PSB, default clustering (information only: no part types to score):\n")
            print(psb_sizes(root, cats, args.jobs, seeds[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
