"""Grasp transfer between the meshes of a category: success, correctness and time.

Runs the whole Section V–VI pipeline — segxfer's segmentation, segment clusters,
one alignment per (source segment, target segment) pair, contact re-casting —
and measures it for ``method="segment"`` (the paper's method) and
``method="full"`` (its whole-mesh baseline), each with segxfer's registration
(``AlignmentParams()``) and the paper's (``AlignmentParams.paper()``: Super4PCS
on every pair).

1. **Synthetic categories** (mug, pliers, table; ground-truth part labels): a
   transfer is *correct* when both transferred contacts lie on a part of the same
   type (``part_types``) as the source grasp's contacts.
2. **PSB categories** (cup, glasses, plier, bearing; no cross-mesh ground truth):
   every mesh scaled to a 0.2 m bounding-box diagonal; each successful transfer
   is transferred back onto its source segment (same method and alignment
   parameters) and the *round-trip error* is the larger distance of the two
   returned contacts from the originals, as a fraction of the source mesh's
   bounding-box diagonal. Read from ``--psb``, ``$SEGXFER_PSB_DIR`` or
   ``../shared/data/psb``; without it that part says so and is skipped.

Source grasps: faces drawn at random on the first ``--sources`` meshes; the jaws
close along the face's inward normal around the midpoint between the face and the
surface behind it (:meth:`segxfer.grasp.Grasp.from_center_axis`); grasps wider
than the gripper are redrawn.

Times: *per pair* is one ``align_clouds`` call (clouds built beforehand), *per
grasp* the contact re-casting of one grasp on an aligned pair; both one process,
one BLAS thread.

    python benchmarks/transfer.py
    python benchmarks/transfer.py --grasps 10 --psb-categories cup --no-paper
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

SYNTHETIC = ("mug", "pliers", "table")
PSB = ("cup", "glasses", "plier", "bearing")
PSB_DIAGONAL = 0.2  # metres


def sample_grasps(vertices, faces, n, rng, gripper, labels=None):
    """``n`` grasps closing along inward face normals (see the module notes)."""
    import trimesh

    from segxfer.grasp import Grasp, GraspError

    tm = trimesh.Trimesh(vertices, faces, process=False)
    diag = float(np.linalg.norm(tm.extents))
    out = []
    for face in rng.permutation(len(faces)):
        if len(out) == n:
            break
        normal = tm.face_normals[face]
        start = tm.triangles_center[face] - 1e-4 * diag * normal
        locs, _, _ = tm.ray.intersects_location(start[None], -normal[None], multiple_hits=False)
        if len(locs) == 0:
            continue
        depth = float(np.linalg.norm(locs[0] - start))
        if depth >= gripper.max_opening * 0.95:
            continue
        try:
            g = Grasp.from_center_axis(tm, start - 0.5 * depth * normal, -normal, gripper)
        except GraspError:
            continue
        if labels is not None and labels[g.c1.face] != labels[g.c2.face]:
            continue
        out.append(g)
    return out


def cluster(meshes_labels, seg_result, seed):
    """Per-mesh cluster of each segment, from segxfer's descriptors."""
    from segxfer.clustering import cluster_segments, segment_vectors

    X, mesh_index, _ = segment_vectors(seg_result)
    labels = np.asarray(cluster_segments(X, mesh_index=mesh_index, seed=seed).labels)
    return [labels[mesh_index == i] for i in range(len(meshes_labels))]


class Timer:
    """Collects align_clouds times by wrapping GraspTransferer.alignment's call."""

    def __init__(self):
        import segxfer.transfer as mod

        self.mod, self.original, self.ms = mod, mod.align_clouds, []

    def __enter__(self):
        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return self.original(*a, **k)
            finally:
                self.ms.append(1e3 * (time.perf_counter() - t0))

        self.mod.align_clouds = timed
        return self

    def __exit__(self, *exc):
        self.mod.align_clouds = self.original
        return False


def run_transfers(meshes, grasps_by_source, method, params, gripper, seed, round_trip=False):
    """Transfer every source grasp; returns (results, alignment ms, grasp ms, round-trip errors)."""
    from segxfer.transfer import GraspTransferer

    tr = GraspTransferer(meshes, gripper=gripper, params=params, seed=seed)
    results, grasp_ms, trips = [], [], []
    with Timer() as timer:
        for src, grasps in grasps_by_source.items():
            results += tr.transfer(grasps, src, method=method)
    # Again on the cached alignments: the re-casting alone, per grasp and target.
    for src, grasps in grasps_by_source.items():
        t0 = time.perf_counter()
        res = tr.transfer(grasps, src, method=method)
        grasp_ms.append(1e3 * (time.perf_counter() - t0) / max(len(res), 1))
    align_ms = list(timer.ms)
    if round_trip:
        sizes = {k: float(np.linalg.norm(np.ptp(m.vertices, axis=0))) for k, m in meshes.items()}
        for r in results:
            if not r.ok:
                continue
            back = tr.transfer(
                r.grasp,
                r.target_mesh,
                method=method,
                targets=[(r.source_mesh, r.source_segment)],
                source_segment=r.target_segment,
            )
            if not back or not back[0].ok:
                trips.append(None)
                continue
            m = meshes[r.source_mesh]
            a = np.array(
                [
                    r.source_grasp.c1.position(m.vertices, m.faces),
                    r.source_grasp.c2.position(m.vertices, m.faces),
                ]
            )
            g = back[0].grasp
            b = np.array([g.c1.position(m.vertices, m.faces), g.c2.position(m.vertices, m.faces)])
            trips.append(float(np.linalg.norm(a - b, axis=1).max()) / sizes[r.source_mesh])
    return results, align_ms, grasp_ms, trips


def _q(v, q):
    v = [x for x in v if x is not None]
    return float(np.percentile(v, q)) if v else float("nan")


def summarize(label, results, align_ms, grasp_ms, correct=None, trips=None) -> dict:
    n = len(results)
    ok = [r for r in results if r.ok]
    reasons: dict[str, int] = {}
    for r in results:
        if not r.ok:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
    row = {
        "run": label,
        "transfers": n,
        "ok": len(ok),
        "ok_rate": len(ok) / n if n else float("nan"),
        "reasons": reasons,
        "pairs": len(align_ms),
        "pair_ms_median": _q(align_ms, 50),
        "pair_ms_p95": _q(align_ms, 95),
        "grasp_ms_median": _q(grasp_ms, 50),
    }
    if correct is not None:
        good = sum(correct(r) for r in ok)
        row["correct_of_ok"] = good / len(ok) if ok else float("nan")
        row["correct_of_all"] = good / n if n else float("nan")
    if trips is not None:
        done = [t for t in trips if t is not None]
        row["round_trip_median"] = _q(done, 50)
        row["round_trip_p90"] = _q(done, 90)
        row["round_trip_within_2pct"] = (
            (sum(t <= 0.02 for t in done) / len(trips)) if trips else float("nan")
        )
    return row


def table(rows, extra) -> str:
    head = [
        "run",
        "transfers",
        "ok",
        *[e[0] for e in extra],
        "failures",
        "pairs",
        "ms / pair (median / p95)",
        "ms / grasp",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items())) or "—"
        cells = [
            r["run"],
            str(r["transfers"]),
            f"{100 * r['ok_rate']:.1f} %",
            *[e[1](r) for e in extra],
            fails,
            str(r["pairs"]),
            f"{r['pair_ms_median']:.1f} / {r['pair_ms_p95']:.1f}",
            f"{r['grasp_ms_median']:.2f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def configs(args):
    from segxfer.alignment import AlignmentParams

    out = [("segment", "segxfer", AlignmentParams()), ("full", "segxfer", AlignmentParams())]
    if not args.no_paper:
        out += [
            ("segment", "paper", AlignmentParams.paper()),
            ("full", "paper", AlignmentParams.paper()),
        ]
    return out


def synthetic_part(args, gripper) -> list[dict]:
    from segxfer.datasets.synthetic import make_category
    from segxfer.segmentation import SegmentationParams, segment_category
    from segxfer.transfer import TransferMesh

    rows = []
    for kind in args.synthetic.split(","):
        if not kind:
            continue
        cat = make_category(kind, args.meshes, seed=args.seed)
        seg = segment_category(
            [(m.vertices, m.faces) for m in cat],
            SegmentationParams(),
            seed=args.seed,
            n_jobs=args.jobs,
        )
        labels = [np.asarray(s.labels) for s in seg.meshes]
        clusters = cluster(labels, seg, args.seed)
        meshes = {
            m.name: TransferMesh(m.vertices, m.faces, lab, cl)
            for m, lab, cl in zip(cat, labels, clusters, strict=True)
        }
        truth = {m.name: (m.labels, m.part_types) for m in cat}
        rng = np.random.default_rng([args.seed, 1])
        grasps = {
            m.name: sample_grasps(m.vertices, m.faces, args.grasps, rng, gripper, m.labels)
            for m in cat[: args.sources]
        }

        def correct(r, truth=truth):
            sl, st = truth[r.source_mesh]
            tl, tt = truth[r.target_mesh]
            want = st[sl[r.source_grasp.c1.face]]
            return tt[tl[r.grasp.c1.face]] == want and tt[tl[r.grasp.c2.face]] == want

        for method, variant, params in configs(args):
            res, ams, gms, _ = run_transfers(meshes, grasps, method, params, gripper, args.seed)
            rows.append(summarize(f"{kind}, {method}, {variant}", res, ams, gms, correct=correct))
            print(
                f"# {rows[-1]['run']}: {rows[-1]['ok']}/{rows[-1]['transfers']} ok, "
                f"{rows[-1]['pairs']} pairs",
                file=sys.stderr,
                flush=True,
            )
    return rows


def psb_part(args, gripper) -> list[dict] | None:
    sys.path.insert(0, str(Path(__file__).parent))
    from registration import load_category, source_mesh_indices

    from segxfer.datasets.psb import find_psb_root
    from segxfer.transfer import TransferMesh

    root = find_psb_root(args.psb)
    if root is None:
        where = args.psb or os.environ.get("SEGXFER_PSB_DIR") or "../shared/data/psb"
        print(f"PSB part skipped: data not found at {where} (set --psb or SEGXFER_PSB_DIR)")
        return None
    rows = []
    cache = Path(args.cache_dir) if args.cache_dir else None
    for cat in args.psb_categories.split(","):
        if not cat:
            continue
        d = load_category(root, cat, args.seed, args.jobs, cache, False)
        counts = [len(x) for x in d.descriptors]
        from segxfer.clustering import cluster_segments

        mesh_index = np.repeat(np.arange(len(counts)), counts)
        lab = np.asarray(
            cluster_segments(
                np.concatenate(d.descriptors), mesh_index=mesh_index, seed=args.seed
            ).labels
        )
        meshes = {}
        for i, m in enumerate(d.meshes):
            v = np.asarray(m.vertices, dtype=np.float64)
            v = (v - v.mean(axis=0)) * (PSB_DIAGONAL / np.linalg.norm(np.ptp(v, axis=0)))
            meshes[d.model_ids[i]] = TransferMesh(
                v, np.asarray(m.faces), d.labels[i], lab[mesh_index == i]
            )
        rng = np.random.default_rng([args.seed, 2])
        src_ids = [d.model_ids[i] for i in source_mesh_indices(len(d.meshes), args.sources)]
        grasps = {
            k: sample_grasps(meshes[k].vertices, meshes[k].faces, args.grasps, rng, gripper)
            for k in src_ids
        }
        for method, variant, params in configs(args):
            if variant == "paper" and args.no_paper_psb:
                continue
            res, ams, gms, trips = run_transfers(
                meshes, grasps, method, params, gripper, args.seed, round_trip=True
            )
            rows.append(summarize(f"{cat}, {method}, {variant}", res, ams, gms, trips=trips))
            print(
                f"# {rows[-1]['run']}: {rows[-1]['ok']}/{rows[-1]['transfers']} ok, "
                f"{rows[-1]['pairs']} pairs",
                file=sys.stderr,
                flush=True,
            )
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--synthetic", default=",".join(SYNTHETIC))
    p.add_argument(
        "--meshes", type=int, default=6, help="synthetic meshes per category (default 6)"
    )
    p.add_argument("--psb", default=None)
    p.add_argument("--psb-categories", default=",".join(PSB))
    p.add_argument("--sources", type=int, default=2, help="source meshes per category (default 2)")
    p.add_argument("--grasps", type=int, default=20, help="grasps per source mesh (default 20)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=2, help="processes for the segmentation")
    p.add_argument(
        "--cache-dir",
        default="/tmp/segxfer-bench-registration",
        help="segmentation cache shared with benchmarks/registration.py ('' = none)",
    )
    p.add_argument("--no-paper", action="store_true", help="skip AlignmentParams.paper()")
    p.add_argument(
        "--no-paper-psb", action="store_true", help="skip the paper variant on PSB (slow)"
    )
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    from segxfer.grasp import GripperSpec

    gripper = GripperSpec()
    t0 = time.perf_counter()
    syn = synthetic_part(args, gripper)
    psb = psb_part(args, gripper)
    import numpy
    import scipy

    print(
        f"date: {time.strftime('%Y-%m-%d %H:%M')}; machine: {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {numpy.__version__}, scipy {scipy.__version__}; "
        f"command: `python benchmarks/transfer.py{' ' + ' '.join(argv if argv is not None else sys.argv[1:])}`; "
        f"total {time.perf_counter() - t0:.0f} s\n"
    )
    print(
        f"**Synthetic categories** ({args.meshes} meshes each, {args.grasps} grasps on each of "
        f"{args.sources} source meshes; correct = both contacts on a part of the source part's type)\n"
    )
    print(
        table(
            syn,
            [
                (
                    "correct (of ok / of all)",
                    lambda r: (
                        f"{100 * r['correct_of_ok']:.1f} % / {100 * r['correct_of_all']:.1f} %"
                    ),
                )
            ],
        )
        + "\n"
    )
    if psb is not None:
        print(
            f"**PSB categories** (20 meshes each, scaled to a {PSB_DIAGONAL} m diagonal; {args.grasps} grasps "
            f"on each of {args.sources} source meshes; round trip = transfer back onto the source segment, "
            "larger contact error / source diagonal)\n"
        )
        print(
            table(
                psb,
                [
                    (
                        "round trip median / p90",
                        lambda r: (
                            f"{100 * r['round_trip_median']:.1f} % / "
                            f"{100 * r['round_trip_p90']:.1f} %"
                        ),
                    ),
                    ("round trip ≤ 2 %", lambda r: f"{100 * r['round_trip_within_2pct']:.1f} %"),
                ],
            )
            + "\n"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"synthetic": syn, "psb": psb}, indent=1, default=float)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
