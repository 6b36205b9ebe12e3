"""Time and quality of the composed maps, forward legs only vs both registrations (issue 15).

:func:`segxfer.representatives.composed_alignment` takes each leg of a route from
its registration and from the inverse of the registration the other way
(:func:`~segxfer.representatives.route_maps`). This measures what that costs and
gives, per PSB category: over a seeded sample of ``--pairs`` composable pairs (two
segments of one cluster, neither a representative), the composition with the
forward legs only (``(via, A_{s->r}, A_{r->t})``, before) and with both
(``(via, A_{s->r}, A_{r->t}, A_{r->s}, A_{t->r})``, now): milliseconds per pair and
mean LCP; with ``--direct`` also the pairs' own registrations' mean LCP.

The registrations (every segment to and from each representative, what
``align_category`` stores) are computed once and cached in ``--cache-dir``
(``--prepare``, untimed); a run under the benchmark lock then times compositions
only. Segmentation and clusters as ``segxfer experiment`` (seed ``--seed``, meshes
keyed by their PSB number, as there).

    python benchmarks/composition.py --prepare --categories teddy
    flock /tmp/bench.lock python benchmarks/composition.py --categories teddy

Without PSB data it says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from alignment_pairs import CATEGORIES, _segmented

from segxfer.alignment import Alignment, align_clouds
from segxfer.datasets.psb import find_psb_root, list_models
from segxfer.experiment import ExperimentConfig
from segxfer.representatives import composed_alignment
from segxfer.transfer import GraspTransferer, _stable_seed


def _transferer(root: Path, name: str, args) -> GraspTransferer:
    meshes = _segmented(root, name, args.seed, args.cache_dir, args.jobs)
    names = [str(m.model_id) for m in list_models(root, name)]
    keyed = {names[i]: m for i, m in meshes.items()}
    return GraspTransferer(keyed, params=ExperimentConfig(seed=args.seed).alignment, seed=args.seed)


def _registrations(tr: GraspTransferer, name: str, args) -> None:
    """Every registration pair into ``tr``'s cache (from ``--cache-dir`` when there)."""
    path = args.cache_dir / f"{name}-seed{args.seed}-registrations.npz"
    pairs = tr.registration_pairs()
    if path.exists():
        data = np.load(path)
        for k, (s, t) in enumerate(pairs):
            fields = {f: data[f"{k}/{f}"] for f in ("matrix", "rotation", "source", "target")}
            fields |= {f: data[f"{k}/{f}"] for f in ("scores", "path", "super4pcs_ran")}
            tr.set_alignment(s, t, Alignment.from_arrays(fields))
        return
    tr.prefetch(pairs, n_jobs=args.jobs)
    arrays = {}
    for k, p in enumerate(pairs):
        for f, v in tr.alignments[p].to_arrays().items():
            arrays[f"{k}/{f}"] = v
    np.savez(path, **arrays)


def _composable(tr: GraspTransferer, count: int, seed: int) -> list[tuple]:
    clusters = sorted({c for k in tr.meshes for c in np.asarray(tr.meshes[k].clusters) if c >= 0})
    pairs = [
        (s, t)
        for c in clusters
        for s in tr.members_of(int(c))
        for t in tr.members_of(int(c))
        if tr.composable(s, t)
    ]
    if len(pairs) > count:
        rng = np.random.default_rng(seed)
        pairs = [pairs[i] for i in sorted(rng.choice(len(pairs), count, replace=False))]
    return pairs


def _run(tr: GraspTransferer, pairs: list[tuple], both: bool) -> dict:
    a = tr.alignments
    lcps, seconds = [], []
    for s, t in pairs:
        routes = []
        for r in tr._routes(s, t):
            legs = (r, a[(s, r)], a[(r, t)])
            routes.append((*legs, a[(r, s)], a[(t, r)]) if both else legs)
        src, tgt = tr.cloud(*s), tr.cloud(*t)
        start = time.perf_counter()
        out = composed_alignment(src, tgt, routes, tr.params, tr.compose_min_lcp)
        seconds.append(time.perf_counter() - start)
        lcps.append(np.nan if out is None else out.lcp)
    return {
        "ms_per_pair": 1e3 * float(np.mean(seconds)),
        "ms_median": 1e3 * float(np.median(seconds)),
        "mean_lcp": float(np.nanmean(lcps)),
        "lcp": lcps,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--psb", type=Path, default=None)
    p.add_argument("--categories", default=CATEGORIES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--pairs", type=int, default=300)
    p.add_argument("--direct", action="store_true", help="also register the sampled pairs")
    p.add_argument("--cache-dir", type=Path, default=Path("/tmp/segxfer-alignment-pairs"))
    p.add_argument("--prepare", action="store_true")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    root = find_psb_root(args.psb)
    if root is None:
        print("PSB data not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb); skipping")
        return 0
    args.cache_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in [c for c in args.categories.split(",") if c]:
        tr = _transferer(root, name, args)
        _registrations(tr, name, args)
        if args.prepare:
            print(f"{name}: registrations cached")
            continue
        pairs = _composable(tr, args.pairs, args.seed)
        for s, t in pairs:  # sample the clouds before timing
            tr.cloud(*s), tr.cloud(*t)
        row = {"category": name, "pairs": len(pairs)}
        row["forward"] = _run(tr, pairs, both=False)
        row["both"] = _run(tr, pairs, both=True)
        if args.direct:
            lcps = [
                align_clouds(
                    tr.cloud(*s),
                    tr.cloud(*t),
                    tr.params,
                    np.random.default_rng(_stable_seed(args.seed, "align", (s, t))),
                ).lcp
                for s, t in pairs
            ]
            row["direct_mean_lcp"] = float(np.mean(lcps))
        rows.append(row)
        print(json.dumps(row, default=str)[:400], file=sys.stderr)
    if args.prepare:
        return 0
    print("| category | pairs | ms per pair: forward / both | mean LCP: forward / both | direct |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        f, b = r["forward"], r["both"]
        direct = f"{r['direct_mean_lcp']:.3f}" if "direct_mean_lcp" in r else "—"
        print(
            f"| {r['category']} | {r['pairs']} | {f['ms_per_pair']:.1f} / {b['ms_per_pair']:.1f} | "
            f"{f['mean_lcp']:.3f} / {b['mean_lcp']:.3f} | {direct} |"
        )
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args), "rows": rows}, default=str, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
