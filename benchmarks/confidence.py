"""Calibration of the transfer confidence (:mod:`segxfer.confidence`) on an experiment's transfers.

Reads the per-category results an experiment wrote (``segxfer experiment --out DIR``:
``DIR/categories/*.json``), takes every successful transfer of both methods, and
asks of each whether it *works* when re-checked on its target mesh
(:func:`segxfer.confidence.works`: force closure at its own contacts and at least
half the source grasp's robustness). Then:

1. **Left-out calibration.** For each category, the model is fitted on the other
   categories and scores this one; the pooled left-out scores give the reliability
   table (score bin → share that worked) and the threshold: the lowest score above
   which the left-out transfers worked at least ``--target`` (98 %) of the time.
   Per category: transfers above the threshold, the share of them that worked, and
   the coverage that remains when only those count (pairs of source grasp and other
   mesh with a confident working grasp).
2. **The shipped model.** Fitted on every category, with that threshold; printed
   as the Python literal of :data:`segxfer.confidence.DEFAULT`.

    segxfer experiment --out exp --categories cup,glasses,... && python benchmarks/confidence.py exp
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def load(results: Path) -> list[dict]:
    """Per category: its result dict (records included), sorted by name."""
    files = sorted((results / "categories").glob("*.json"))
    if not files:
        raise SystemExit(
            f"no {results}/categories/*.json: run `segxfer experiment --out {results}` first"
        )
    return [json.loads(f.read_text()) for f in files]


def table(records: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Features (n, 6) and worked (n,) of the successful transfers among ``records``."""
    from segxfer.confidence import feature_matrix, works

    ok = [r for r in records if r["ok"]]
    missing = [k for k in ("offset", "force_closure") if ok and k not in ok[0]]
    if missing:
        raise SystemExit(f"these records have no {missing}: rerun the experiment with this version")
    x = feature_matrix(
        [r["lcp"] for r in ok],
        [r["offset"] for r in ok],
        [r["width_ratio"] for r in ok],
        [r["cone_angle"] for r in ok],
        [r["repaired"] for r in ok],
        [r["fallback"] is not None for r in ok],
    )
    y = works(
        [r["force_closure"] for r in ok], [r["r_transfer"] for r in ok], [r["r_source"] for r in ok]
    )
    return x, y


def lowest_threshold(scores: np.ndarray, worked: np.ndarray, target: float) -> float:
    """The lowest cut t (a score value) with share worked among ``scores >= t`` at least ``target``."""
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], worked[order]
    precision = np.cumsum(y) / np.arange(1, len(y) + 1)
    good = np.flatnonzero(precision >= target)
    if len(good) == 0:
        return 1.0
    # The last prefix that still meets the target; a cut only at a change of score.
    k = int(good[-1])
    while k + 1 < len(s) and s[k + 1] == s[k]:
        k += 1
    return float(s[k])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=Path, help="an experiment's --out folder")
    p.add_argument(
        "--target", type=float, default=0.98, help="share that must work above the threshold"
    )
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)

    from segxfer.confidence import ConfidenceModel, calibration
    from segxfer.experiment import coverage

    cats = load(args.results)
    data = {c["category"]: table(c["records"]) for c in cats}
    held: dict[str, np.ndarray] = {}
    for name in data:
        rest = [data[o] for o in data if o != name]
        model = ConfidenceModel.fit(
            np.concatenate([x for x, _ in rest]), np.concatenate([y for _, y in rest])
        )
        held[name] = model.score(data[name][0])
    scores = np.concatenate([held[n] for n in data])
    worked = np.concatenate([data[n][1] for n in data])
    cut = lowest_threshold(scores, worked, args.target)

    print(
        f"# Transfer confidence — `python benchmarks/confidence.py {' '.join(argv or sys.argv[1:])}`\n"
    )
    print(
        f"{len(worked)} successful transfers of {len(data)} categories; {100 * worked.mean():.1f} % work "
        f"(force closure and at least half the source's robustness). Threshold for "
        f"{100 * args.target:.0f} % (left-out scores pooled): **{cut:.3f}**.\n"
    )
    print("Cuts of the left-out scores: the lowest score above which transfers worked at least")
    print("this often, and the share of transfers above it:\n")
    print("| worked above | cut | transfers above |")
    print("|---|---|---|")
    cuts = {}
    for share in sorted({0.85, 0.9, 0.95, args.target}):
        c = lowest_threshold(scores, worked, share)
        cuts[share] = c
        print(f"| {100 * share:.0f} % | {c:.3f} | {100 * (scores >= c).mean():.1f} % |")
    print("\nReliability of the left-out scores:\n")
    print("| score | transfers | mean score | worked |")
    print("|---|---|---|---|")
    for b in calibration(scores, worked):
        if b["n"]:
            print(
                f"| {b['lo']:.1f}–{b['hi']:.1f} | {b['n']} | {b['mean_score']:.3f} | {100 * b['worked']:.1f} % |"
            )
    print("\nPer category (left out of the fit), method by method:\n")
    print(
        "| category | method | transfers | worked (all) | above threshold | worked above | coverage | "
        "coverage, confident & working |"
    )
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for c in cats:
        name = c["category"]
        ok = [r for r in c["records"] if r["ok"]]
        y = data[name][1]
        confident = held[name] >= cut
        for r, conf, w in zip(ok, confident, y, strict=True):
            r["_confident_working"] = bool(conf and w)
        for method in ("segment", "full"):
            sel = np.array([r["method"] == method for r in ok])
            recs = [r for r in c["records"] if r["method"] == method]
            strict = [dict(r, ok=r["ok"] and r.get("_confident_working", False)) for r in recs]
            cov = coverage(recs, [c], method)["coverage"]
            cov_conf = coverage(strict, [c], method)["coverage"]
            n_above = int((confident & sel).sum())
            share = float(y[confident & sel].mean()) if n_above else None
            rows.append(
                {
                    "category": name,
                    "method": method,
                    "transfers": int(sel.sum()),
                    "worked": float(y[sel].mean()) if sel.any() else None,
                    "above": n_above,
                    "worked_above": share,
                    "coverage": cov,
                    "coverage_confident": cov_conf,
                }
            )
            print(
                f"| {name} | {method} | {int(sel.sum())} | {100 * y[sel].mean():.1f} % | {n_above} | "
                + ("—" if share is None else f"{100 * share:.1f} %")
                + f" | {100 * cov:.1f} % | {100 * cov_conf:.1f} % |"
            )
    final = ConfidenceModel.fit(
        np.concatenate([x for x, _ in data.values()]),
        np.concatenate([y for _, y in data.values()]),
        threshold=round(cut, 4),
    )
    print("\nThe model fitted on every category (segxfer.confidence.DEFAULT):\n")
    print("```python")
    print("DEFAULT = ConfidenceModel(")
    print(f"    coef={tuple(round(v, 6) for v in final.coef)},")
    print(f"    intercept={round(final.intercept, 6)},")
    print(f"    mean={tuple(round(v, 6) for v in final.mean)},")
    print(f"    scale={tuple(round(v, 6) for v in final.scale)},")
    print(f"    threshold={final.threshold},")
    print(")\n```")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "threshold": cut,
                    "cuts": {str(k): v for k, v in cuts.items()},
                    "rows": rows,
                    "calibration": calibration(scores, worked),
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
