"""Do transferred grasps land on the right part? Judged against ground truth, not our segments.

A transfer can succeed (a grasp was found on the target) on the wrong part: a
handle grasp moved onto a cup's body. This benchmark runs the experiment's
protocol (:func:`segxfer.experiment.run_category`: segmentation, clustering,
antipodal grasps on ``--sources`` random meshes, both methods) and judges every
successful transfer by the category's *ground-truth* parts, independent of the
segmentation that produced it:

* synthetic categories (mug, pliers, table): the generator's part of every face,
  by type (a plier's two jaws are one type, its two handles another);
* PSB cups: the handle is the smaller part (by area) of the mesh's two-part human
  segmentations, by majority vote (:func:`segxfer.evaluate.minor_part_of_two`);
  the body is the rest. A cup without a two-part segmentation is left out.

For each part type, among the successful transfers whose source grasp has both
contacts on that part, *correct part* is the share whose two target contacts are
both on the target's part of the same type. The headline is the handle (mugs,
cups): a grasp on one mug's handle must become a grasp on the other mugs' handles.

    python benchmarks/correct_part.py                       # synthetic (10 each) + PSB cups
    python benchmarks/correct_part.py --synthetic mug --meshes 20 --no-psb
    python benchmarks/correct_part.py --sources 5 --grasps 50 --jobs 2

Prints Markdown (paste it into BENCHMARKS.md); progress goes to stderr. PSB data
from ``--psb``, ``$SEGXFER_PSB_DIR`` or ``../shared/data/psb``; without it the
cups are skipped with a message.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from datetime import date
from importlib.metadata import version

import numpy as np

from segxfer.datasets.synthetic import make_category
from segxfer.evaluate import minor_part_of_two
from segxfer.experiment import METHODS, CategoryInput, ExperimentConfig, run_category


def synthetic_category(kind: str, n: int, seed: int) -> tuple[CategoryInput, dict[str, np.ndarray]]:
    """The category and, per mesh, the part type of every face ((m,) str array)."""
    shapes = make_category(kind, n, seed=seed)
    cat = CategoryInput(
        kind, [s.name for s in shapes], [s.vertices for s in shapes], [s.faces for s in shapes]
    )
    truth = {s.name: np.asarray(s.part_types, dtype=object)[s.labels] for s in shapes}
    return cat, truth


def psb_cups(root) -> tuple[CategoryInput, dict[str, np.ndarray], list[str]]:
    """PSB cups with handle/body per face from the human segmentations, and the left-out ids."""
    from segxfer.datasets.psb import list_models, load_human_segmentations
    from segxfer.io import load_mesh

    names, vertices, faces, truth, left_out = [], [], [], {}, []
    for model in list_models(root, "cup"):
        mesh = load_mesh(model.mesh_path)
        name = str(model.model_id)
        names.append(name)
        vertices.append(mesh.vertices)
        faces.append(mesh.faces)
        human = [
            seg[mesh.input_face_index]
            for seg in load_human_segmentations(model, mesh.n_input_faces)
        ]
        handle = minor_part_of_two(human, mesh.face_areas)
        if handle is None:
            left_out.append(name)
            continue
        truth[name] = np.where(handle, "handle", "body").astype(object)
    return CategoryInput("cup", names, vertices, faces), truth, left_out


def correct_part(records: list[dict], truth: dict[str, np.ndarray]) -> dict:
    """``{(method, part): [transfers judged, on the right part]}`` over successful transfers."""
    out: dict[tuple[str, str], list[int]] = {}
    for r in records:
        if not r["ok"] or r["source"] not in truth or r["target"] not in truth:
            continue
        source = truth[r["source"]][r["source_faces"]]
        if source[0] != source[1]:
            continue
        target = truth[r["target"]][r["target_faces"]]
        cell = out.setdefault((r["method"], str(source[0])), [0, 0])
        cell[0] += 1
        cell[1] += int(target[0] == source[0] and target[1] == source[0])
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--synthetic", default="mug,pliers,table", help="kinds, comma-separated")
    parser.add_argument("--meshes", type=int, default=10, help="meshes per synthetic category")
    parser.add_argument(
        "--psb", default=None, help="PSB folder (default: $SEGXFER_PSB_DIR, ../shared)"
    )
    parser.add_argument("--no-psb", action="store_true", help="skip the PSB cups")
    parser.add_argument("--sources", type=int, default=3)
    parser.add_argument("--grasps", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument(
        "--on-segment",
        default="one",
        choices=("one", "as_source"),
        help="contacts of a transferred grasp on the target segment (GraspTransferer)",
    )
    parser.add_argument(
        "--repair", type=int, default=64, help="nearby lines tried when a mapped line fails"
    )
    args = parser.parse_args(argv)
    config = ExperimentConfig(
        sources=args.sources,
        grasps=args.grasps,
        seed=args.seed,
        jobs=args.jobs,
        on_segment=args.on_segment,
        repair=args.repair,
    )

    runs = []
    for kind in [k for k in args.synthetic.split(",") if k]:
        cat, truth = synthetic_category(kind, args.meshes, args.seed)
        runs.append((f"synthetic {kind} ({args.meshes})", cat, truth, []))
    if not args.no_psb:
        from segxfer.datasets.psb import find_psb_root

        root = find_psb_root(args.psb)
        if root is None:
            print(
                "PSB data not found (--psb, $SEGXFER_PSB_DIR or ../shared/data/psb): cups skipped",
                file=sys.stderr,
            )
        else:
            cat, truth, left_out = psb_cups(root)
            runs.append(("PSB cup (20)", cat, truth, left_out))

    print(
        f"{date.today()}, {platform.node()} ({platform.machine()}), Python "
        f"{platform.python_version()}, segxfer {version('segxfer')}; `python benchmarks/correct_part.py "
        f"{' '.join(argv if argv is not None else sys.argv[1:])}` — sources {args.sources}, grasps "
        f"{args.grasps}, seed {args.seed}, the experiment's defaults otherwise\n"
    )
    print("| category | method | part | transfers judged | on the right part | share |")
    print("|---|---|---|---|---|---|")
    for label, cat, truth, left_out in runs:
        start = time.perf_counter()
        result = run_category(cat, config, progress=lambda *a: None)
        print(f"{label}: {time.perf_counter() - start:.0f} s", file=sys.stderr)
        judged = correct_part(result["records"], truth)
        parts = sorted({part for _, part in judged}, key=lambda p: (p != "handle", p))
        for method in METHODS:
            for part in parts:
                n, good = judged.get((method, part), [0, 0])
                share = (
                    f"**{100 * good / n:.1f} %**"
                    if part == "handle" and n
                    else (f"{100 * good / n:.1f} %" if n else "—")
                )
                print(f"| {label} | {method} | {part} | {n} | {good} | {share} |")
        if left_out:
            print(f"| {label} | | (no two-part human segmentation: {', '.join(left_out)}) | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
