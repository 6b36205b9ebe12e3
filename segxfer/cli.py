"""The ``segxfer`` command line.

Offline verbs that need no server:

* ``segxfer segment PATH... --out DIR`` segments files and folders of meshes as
  one category and writes PSB ``.seg`` files and ``summary.json``;
* ``segxfer demo`` builds a synthetic category, segments it, scores it against
  its ground truth and saves everything to a folder;
* ``segxfer transfer SEGDIR GRASPS.json --out OUT.json`` transfers grasps over a
  segmented folder onto the matching segments of every other mesh;
* ``segxfer experiment --psb DIR --out DIR`` runs the paper's evaluation (Section
  VII) for the segment method and the whole-mesh baseline and writes its report.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from segxfer import __version__
from segxfer.errors import SegxferError
from segxfer.io import SUPPORTED_FILE_TYPES, load_mesh
from segxfer.mesh import Mesh
from segxfer.segfile import write_seg
from segxfer.segmentation import CategorySegmentation, SegmentationParams, segment_category

app = typer.Typer(
    name="segxfer",
    help="Segment categories of meshes into functional parts (CASE 2017) for grasp transfer.",
    no_args_is_help=True,
    add_completion=False,
)
err = Console(stderr=True)
out = Console()

_PAPER = SegmentationParams.paper()

# The size options of `transfer` and `experiment`: the service's physical_size, scale
# and units (segxfer.scale.MeshSize), at most one.
PhysicalSizeOpt = Annotated[
    float | None,
    typer.Option(
        "--physical-size",
        help="Scale every mesh so its longest oriented-bounding-box extent is this many metres.",
    ),
]
ScaleOpt = Annotated[float | None, typer.Option(help="Metres per file unit, for every mesh.")]
UnitsOpt = Annotated[
    str | None, typer.Option(help="The files' unit: mm, cm, m or in (same as --scale).")
]


def _mesh_size(physical_size: float | None, scale: float | None, units: str | None):
    """The :class:`~segxfer.scale.MeshSize` of the size options (a ParameterError names
    the option)."""
    from segxfer.errors import ParameterError
    from segxfer.scale import MeshSize

    try:
        return MeshSize(physical_size=physical_size, scale=scale, units=units)
    except ParameterError as exc:
        raise ParameterError(f"--{str(exc).replace('_', '-')}") from None


def _size_warnings(meshes: dict[str, Mesh], factors: dict[str, float], size) -> None:
    """Print, for each mesh, the warning of :func:`segxfer.scale.size_warning`."""
    from segxfer.scale import longest_side, size_warning

    for name, mesh in meshes.items():
        warning = size_warning(longest_side(mesh.vertices), size.describe(factors[name]))
        if warning is not None:
            err.print(f"[yellow]warning:[/] {name}: {warning}", highlight=False, soft_wrap=True)


def _version(value: bool) -> None:
    if value:
        out.print(f"segxfer {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
) -> None:
    """segxfer: grasp transfer between functional mesh segments."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )


def collect_inputs(paths: list[Path]) -> tuple[list[Path], list[tuple[str, str]]]:
    """Expand folders into their mesh files (sorted); report paths that are neither.

    Returns
    -------
    files : list of Path
    problems : list of (path, reason)
    """
    files: list[Path] = []
    problems: list[tuple[str, str]] = []
    for path in paths:
        if path.is_dir():
            found = sorted(
                p
                for p in path.iterdir()
                if p.is_file() and p.suffix.lower().lstrip(".") in SUPPORTED_FILE_TYPES
            )
            if not found:
                problems.append(
                    (
                        str(path),
                        "folder holds no mesh files (" + ", ".join(SUPPORTED_FILE_TYPES) + ")",
                    )
                )
            files.extend(found)
        elif path.is_file():
            files.append(path)
        else:
            problems.append((str(path), "no such file or folder"))
    return files, problems


def _progress(enabled: bool) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        disable=not enabled,
        transient=False,
    )


def _params(
    k, alpha, beta, lam, gamma, d2_samples, d2_bins, flat_merge, eta_floor, paper
) -> SegmentationParams:
    if paper:
        return SegmentationParams.paper(
            k=k,
            alpha=alpha,
            beta=beta,
            lam=lam,
            gamma=gamma,
            d2_samples=d2_samples,
            d2_bins=d2_bins,
        )
    return SegmentationParams(
        k=k,
        alpha=alpha,
        beta=beta,
        lam=lam,
        gamma=gamma,
        d2_samples=d2_samples,
        d2_bins=d2_bins,
        flat_merge=None if flat_merge is None or flat_merge >= 1.0 else flat_merge,
        eta_floor=eta_floor,
    )


def write_results(
    out_dir: Path,
    names: list[str],
    meshes: list[Mesh],
    result: CategorySegmentation,
    failures: list[tuple[str, str]],
    seed: int,
) -> Path:
    """Write ``NAME.seg`` per mesh (input face order) and ``summary.json``; returns the summary path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, mesh, seg in zip(names, meshes, result.meshes, strict=True):
        labels = mesh.to_input_order(seg.labels)
        write_seg(out_dir / f"{name}.seg", labels)
        entries.append(
            {
                "name": name,
                "source": mesh.source,
                "faces": int(mesh.n_input_faces),
                "segments": seg.n_segments,
                "seconds": round(seg.seconds, 4),
                "segment_areas": [round(s.area / float(mesh.area), 6) for s in seg.segments],
            }
        )
    summary = {
        "segxfer_version": __version__,
        "params": result.params.as_dict(),
        "seed": seed,
        "seconds_total": round(result.seconds, 3),
        "mean_segments": round(result.mean_segments, 3),
        "meshes": entries,
        "failures": [{"path": p, "reason": r} for p, r in failures],
    }
    path = out_dir / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(path)
    return path


@app.command()
def segment(
    paths: Annotated[
        list[Path], typer.Argument(help="Mesh files or folders; all form one category.")
    ],
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder for .seg files and summary.json.")
    ],
    k: Annotated[
        int, typer.Option(help="Segments after hierarchical clustering (2k-2 candidates).")
    ] = _PAPER.k,
    alpha: Annotated[float, typer.Option(help="Concavity exponent of Eq. 1.")] = _PAPER.alpha,
    beta: Annotated[
        float, typer.Option(help="Fuzzy-region fraction of Eq. 6 (0 = no refinement).")
    ] = _PAPER.beta,
    lam: Annotated[
        float, typer.Option("--lambda", help="Eigenvalue weight of the D2 distance.")
    ] = _PAPER.lam,
    gamma: Annotated[float, typer.Option(help="Concavity strength of Eq. 8.")] = _PAPER.gamma,
    d2_samples: Annotated[
        int, typer.Option(help="Point pairs per D2 histogram.")
    ] = _PAPER.d2_samples,
    d2_bins: Annotated[int, typer.Option(help="Bins per D2 histogram.")] = _PAPER.d2_bins,
    flat_merge: Annotated[
        float,
        typer.Option(
            help="Merge segments across boundaries flatter than this (not in the paper; >= 1 disables)."
        ),
    ] = SegmentationParams().flat_merge,
    eta_floor: Annotated[
        float,
        typer.Option(help="Lower bound on Eq. 8's eta_r (not in the paper, which only avoids 0)."),
    ] = SegmentationParams().eta_floor,
    paper: Annotated[
        bool,
        typer.Option(
            "--paper",
            help="The paper's Section IV exactly (no flat merge, eta floor 1e-3, closest match).",
        ),
    ] = False,
    seed: Annotated[int, typer.Option(help="Seed of the D2 sampling.")] = 0,
    jobs: Annotated[
        int, typer.Option("--jobs", "-j", help="Worker processes (-1 = all cores).")
    ] = 1,
) -> None:
    """Segment meshes jointly as one category; write NAME.seg per input and summary.json."""
    try:
        params = _params(
            k, alpha, beta, lam, gamma, d2_samples, d2_bins, flat_merge, eta_floor, paper
        )
    except SegxferError as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    files, failures = collect_inputs(paths)
    show = err.is_terminal
    meshes: list[Mesh] = []
    names: list[str] = []
    with _progress(show) as bar:
        task = bar.add_task("loading", total=len(files))
        for path in files:
            name = path.stem
            try:
                if name in names:
                    raise SegxferError(f"{path}: another input already writes {name}.seg")
                meshes.append(load_mesh(path))
                names.append(name)
            except SegxferError as exc:
                failures.append((str(path), str(exc)))
            bar.advance(task)
    for path, reason in failures:
        err.print(f"[red]error:[/] {reason if reason.startswith(path) else f'{path}: {reason}'}")
    if not meshes:
        err.print("[red]error:[/] no valid mesh to segment")
        raise typer.Exit(1)
    with _progress(show) as bar:
        task = bar.add_task("segmenting", total=len(meshes))
        start = time.perf_counter()
        result = segment_category(
            meshes, params, seed=seed, n_jobs=jobs, progress=lambda n: bar.advance(task, n)
        )
    summary = write_results(out_dir, names, meshes, result, failures, seed)
    out.print(
        f"segmented {len(meshes)} mesh(es) in {time.perf_counter() - start:.1f} s, "
        f"{result.mean_segments:.2f} segments per mesh -> {summary}"
    )
    if failures:
        err.print(f"[red]{len(failures)} input(s) failed[/]")
        raise typer.Exit(1)


@app.command()
def demo(
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Where to save meshes, .seg files, summary.")
    ] = Path("segxfer-demo"),
    kind: Annotated[str, typer.Option(help="Synthetic category: mug, pliers or table.")] = "mug",
    n: Annotated[int, typer.Option(help="Meshes in the category.")] = 6,
    seed: Annotated[int, typer.Option(help="Seed of the shapes and of the segmentation.")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", "-j", help="Worker processes.")] = 1,
) -> None:
    """Build a synthetic category, segment it jointly, score it against its ground truth."""
    from segxfer.datasets.synthetic import make_category
    from segxfer.evaluate import compare_segmentations
    from segxfer.mesh import mesh_from_arrays

    try:
        shapes = make_category(kind, n, seed=seed)
    except SegxferError as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(2) from exc
    out_dir.mkdir(parents=True, exist_ok=True)
    meshes = []
    for shape in shapes:
        shape.to_trimesh().export(out_dir / f"{shape.name}.off")
        meshes.append(mesh_from_arrays(shape.vertices, shape.faces, name=shape.name))
    with _progress(err.is_terminal) as bar:
        task = bar.add_task(f"segmenting {n} {kind}", total=len(meshes))
        result = segment_category(
            meshes, seed=seed, n_jobs=jobs, progress=lambda k: bar.advance(task, k)
        )
    write_results(out_dir, [s.name for s in shapes], meshes, result, [], seed)
    table = Table(title=f"segxfer demo: {n} synthetic {kind} meshes, segmented jointly")
    for col in ("mesh", "faces", "parts (truth)", "segments", "1 - Rand index", "seconds"):
        table.add_column(col, justify="right" if col != "mesh" else "left")
    errors = []
    for shape, mesh, seg in zip(shapes, meshes, result.meshes, strict=True):
        labels = mesh.to_input_order(seg.labels)
        ri = compare_segmentations(
            shape.vertices, shape.faces, labels, shape.labels
        ).rand_index_error
        errors.append(ri)
        table.add_row(
            shape.name,
            str(len(shape.faces)),
            str(shape.n_parts),
            str(seg.n_segments),
            f"{ri:.3f}",
            f"{seg.seconds:.2f}",
        )
    out.print(table)
    out.print(
        f"mean 1 - Rand index {np.mean(errors):.3f}; {result.seconds:.1f} s in all; "
        f"meshes (.off), segmentations (.seg) and summary.json in {out_dir}/"
    )


def _load_segmented(seg_dir: Path):
    """Meshes and per-face labels (kept-face order) of a ``segxfer segment`` output folder."""
    from segxfer.segfile import read_seg

    summary_path = seg_dir / "summary.json"
    if not summary_path.is_file():
        raise SegxferError(
            f"{seg_dir}: no summary.json (run `segxfer segment ... --out {seg_dir}` first)"
        )
    summary = json.loads(summary_path.read_text())
    out = {}
    for entry in summary["meshes"]:
        mesh = load_mesh(entry["source"])
        labels_in = read_seg(seg_dir / f"{entry['name']}.seg", n_faces=mesh.n_input_faces)
        _, labels = np.unique(labels_in[mesh.input_face_index], return_inverse=True)
        out[entry["name"]] = (mesh, labels.astype(np.int64).ravel())
    return out, summary


def _parse_grasp(spec: dict, mesh: Mesh, gripper, where: str):
    import trimesh

    from segxfer.grasp import Contact, Grasp

    tm = mesh.to_trimesh()
    if "center" in spec and "axis" in spec:
        axis = np.asarray(spec["axis"], dtype=np.float64)
        return Grasp.from_center_axis(
            tm, np.asarray(spec["center"], dtype=np.float64), axis / np.linalg.norm(axis), gripper
        )
    if "c1" in spec and "c2" in spec:
        pts = np.array([spec["c1"], spec["c2"]], dtype=np.float64).reshape(2, 3)
        _, _, tri = trimesh.proximity.closest_point(tm, pts)
        return Grasp(
            Contact.on_face(mesh.vertices, mesh.faces, int(tri[0]), pts[0]),
            Contact.on_face(mesh.vertices, mesh.faces, int(tri[1]), pts[1]),
        )
    raise SegxferError(
        f"{where}: a grasp needs 'center' and 'axis', or contact points 'c1' and 'c2'"
    )


def _grasp_json(grasp, mesh: Mesh) -> dict:
    d = grasp.to_dict()
    for key in ("c1", "c2"):
        d[key]["face"] = int(mesh.input_face_index[d[key]["face"]])
    d["center"] = grasp.center.tolist()
    d["axis"] = grasp.axis.tolist()
    d["width"] = float(grasp.width)
    return d


@app.command()
def transfer(
    seg_dir: Annotated[
        Path, typer.Argument(help="Output folder of `segxfer segment` (summary.json + .seg files).")
    ],
    grasps_file: Annotated[
        Path,
        typer.Argument(
            help="JSON grasps: {'grasps': [{'mesh', 'center', 'axis'} | {'mesh', 'c1', 'c2'}]}."
        ),
    ],
    out_file: Annotated[
        Path, typer.Option("--out", "-o", help="Where to write the transferred grasps (JSON).")
    ],
    method: Annotated[
        str, typer.Option(help="segment (the paper's method) or full (whole-mesh baseline).")
    ] = "segment",
    max_opening: Annotated[float, typer.Option(help="Gripper's maximum opening, metres.")] = 0.085,
    clusters: Annotated[
        int, typer.Option(help="Segment clusters (0 = mean segments per mesh).")
    ] = 0,
    seed: Annotated[int, typer.Option(help="Seed of sampling, clustering and registration.")] = 0,
    physical_size: PhysicalSizeOpt = None,
    scale: ScaleOpt = None,
    units: UnitsOpt = None,
    alignment_pairs: Annotated[
        str,
        typer.Option(
            help="Segment pairs registered: 'all' (each source segment to each target, the "
            "paper's; fewest registrations for grasps on a few meshes) or 'representatives' "
            "(each segment to a few medoids of its cluster, other pairs composed)."
        ),
    ] = "all",
) -> None:
    """Transfer grasps from their meshes onto the matching segments of every other mesh.

    Grasps in and out are in metres on the scaled meshes (file units times the scale
    of --physical-size, --scale or --units; none: the files are taken as metres)."""
    from segxfer.candidates import describe_segments
    from segxfer.clustering import cluster_segments
    from segxfer.dual_graph import build_dual_graph
    from segxfer.grasp import GripperSpec
    from segxfer.transfer import METHODS, GraspTransferer, TransferMesh

    try:
        if method not in METHODS:
            raise SegxferError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
        gripper = GripperSpec(max_opening=max_opening)
        size = _mesh_size(physical_size, scale, units)
        loaded, summary = _load_segmented(seg_dir)
        factors = {name: size.factor(mesh.vertices) for name, (mesh, _) in loaded.items()}
        # Descriptors and clusters on the files' coordinates (as `segxfer segment` and
        # the service); grasps, alignments and transfers in metres.
        metric = {
            name: dataclasses.replace(mesh, vertices=mesh.vertices * factors[name])
            for name, (mesh, _) in loaded.items()
        }
        _size_warnings(metric, factors, size)
        spec = json.loads(grasps_file.read_text())
        items = spec["grasps"] if isinstance(spec, dict) else spec
        params = SegmentationParams(**summary.get("params", {}))
        vectors, owner = [], []
        for i, (mesh, labels) in enumerate(loaded.values()):
            graph = build_dual_graph(mesh.vertices, mesh.faces, params.alpha)
            rng = np.random.default_rng([seed, i])
            _, d2 = describe_segments(
                graph, labels, rng, params.d2_samples, params.d2_bins, params.d2_max_distance
            )
            vectors.append(d2.reshape(len(d2), -1))
            owner.append(np.full(len(d2), i))
        fitted = cluster_segments(
            np.concatenate(vectors), clusters or None, mesh_index=np.concatenate(owner), seed=seed
        )
        splits = np.cumsum([len(v) for v in vectors])[:-1]
        cluster_of = dict(zip(loaded, np.split(fitted.labels, splits), strict=True))
        meshes = {
            name: TransferMesh(metric[name].vertices, mesh.faces, labels, cluster_of[name])
            for name, (mesh, labels) in loaded.items()
        }
        # Grasps on a few meshes: registering their pairs alone is the least work
        # (representatives pay 3 registrations per target before composing any).
        transferer = GraspTransferer(
            meshes, gripper=gripper, seed=seed, alignment_pairs=alignment_pairs
        )
        records = []
        for k, item in enumerate(items):
            where = f"{grasps_file}: grasps[{k}]"
            name = item.get("mesh")
            if name not in loaded:
                raise SegxferError(f"{where}: unknown mesh {name!r}; known: {', '.join(loaded)}")
            grasp = _parse_grasp(item, metric[name], gripper, where)
            for r in transferer.transfer(grasp, name, method=method):
                target = metric[r.target_mesh]
                records.append(
                    {
                        "grasp_id": item.get("id", k),
                        "source_mesh": name,
                        "target_mesh": r.target_mesh,
                        "method": method,
                        "ok": r.ok,
                        "reason": r.reason,
                        "source_segment": r.source_segment,
                        "target_segment": r.target_segment,
                        "source_grasp": _grasp_json(grasp, metric[name]),
                        "grasp": _grasp_json(r.grasp, target) if r.grasp is not None else None,
                        "alignment": {
                            "lcp": r.lcp,
                            "rms": r.rms,
                            "path": r.path,
                            "transform": r.transform.tolist(),
                        },
                    }
                )
    except (SegxferError, KeyError, json.JSONDecodeError) as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from exc
    out_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_file.with_suffix(out_file.suffix + ".tmp")
    tmp.write_text(
        json.dumps(
            {
                "method": method,
                "gripper": gripper.to_dict(),
                "units": "m",
                "scale": factors,
                "transfers": records,
            },
            indent=1,
        )
        + "\n"
    )
    tmp.replace(out_file)
    n_ok = sum(r["ok"] for r in records)
    out.print(f"{n_ok} of {len(records)} transfers succeeded ({method}) -> {out_file}")


@app.command()
def experiment(
    out_dir: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder (results.json, report.md, figures).")
    ],
    psb: Annotated[
        Path | None,
        typer.Option(
            help="PSB root (off/ and seg/); default $SEGXFER_PSB_DIR or ../shared/data/psb."
        ),
    ] = None,
    categories: Annotated[
        str, typer.Option(help="Comma-separated PSB categories.")
    ] = "cup,glasses,plier,bearing",
    synthetic: Annotated[
        str,
        typer.Option(
            help="Comma-separated synthetic categories (mug, pliers, table) instead of PSB."
        ),
    ] = "",
    meshes: Annotated[int, typer.Option(help="Meshes per synthetic category.")] = 6,
    sources: Annotated[int, typer.Option(help="Source meshes per category, drawn at random.")] = 5,
    grasps: Annotated[int, typer.Option(help="Grasps sampled on each source mesh.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of every random choice.")] = 0,
    replan: Annotated[
        bool, typer.Option("--replan", help="Also re-plan every transferred grasp locally.")
    ] = False,
    longest: Annotated[
        float | None,
        typer.Option(
            "--physical-size",
            "--longest",
            help="Longest oriented-bounding-box extent every mesh is scaled to, metres "
            "(the paper's protocol; 0.15 unless --scale or --units).",
        ),
    ] = None,
    scale: ScaleOpt = None,
    units: UnitsOpt = None,
    max_opening: Annotated[float, typer.Option(help="Gripper's maximum opening, metres.")] = 0.085,
    jobs: Annotated[
        int,
        typer.Option(
            "--jobs",
            "-j",
            help="Processes for the segmentation, alignments, transfers and re-planning.",
        ),
    ] = 1,
    resume: Annotated[
        bool, typer.Option("--resume", help="Keep categories an earlier run finished.")
    ] = False,
    contacts: Annotated[
        str,
        typer.Option(
            help="Target contacts: jaws (closed on the target mesh) or segment (on the segment alone)."
        ),
    ] = "jaws",
    repair: Annotated[
        int, typer.Option(help="Nearby lines tried when a mapped line fails (0 = off).")
    ] = 64,
    fallback: Annotated[
        str,
        typer.Option(
            help="Segment method, onto every mesh its cluster did not reach: 'full' the "
            "whole-mesh transfer; 'nearest' first the segment nearest in D2, then the "
            "whole mesh; 'none' is the paper's method alone."
        ),
    ] = "nearest",
    closure: Annotated[
        bool,
        typer.Option(
            "--closure/--no-closure",
            help="A transferred grasp must be in force closure (the repair seeks one that is); "
            "--no-closure accepts any grasp the jaws close on, as the paper.",
        ),
    ] = True,
    max_offset: Annotated[
        float,
        typer.Option(
            help="A transferred grasp's contacts at most this many source widths from the "
            "mapped ones (0 = no limit)."
        ),
    ] = 0.0,
    on_segment: Annotated[
        str,
        typer.Option(
            help="Contacts of a transferred grasp on the target segment: 'one' (at least "
            "one) or 'as_source' (both when the source grasp's two are on its segment)."
        ),
    ] = "one",
    alignment_pairs: Annotated[
        str,
        typer.Option(
            help="Segment pairs registered: 'representatives' (each segment to a few "
            "medoids of its cluster, other pairs composed through them) or 'all' "
            "(every pair, the paper's)."
        ),
    ] = "representatives",
    representatives: Annotated[
        int,
        typer.Option(help="Representatives per cluster (with --alignment-pairs representatives)."),
    ] = 3,
    compose_min_lcp: Annotated[
        float,
        typer.Option(help="A composed map scoring an LCP below this is registered directly."),
    ] = 0.3,
) -> None:
    """Run the paper's experiment: both methods, success rates, ΔR, the table and Fig. 7."""
    from segxfer.experiment import CategoryInput, ExperimentConfig, run_experiment
    from segxfer.grasp import GripperSpec
    from segxfer.scale import DEFAULT_LONGEST_EXTENT

    try:
        size = _mesh_size(longest, scale, units)
        fixed = None if size.source in (None, "physical_size") else size.fixed_factor
        config = ExperimentConfig(
            sources=sources,
            grasps=grasps,
            seed=seed,
            replan=replan,
            longest_extent=None if fixed is not None else (longest or DEFAULT_LONGEST_EXTENT),
            scale=fixed,
            jobs=jobs,
            contacts=contacts,
            repair=repair if contacts == "jaws" else 0,
            fallback=None if fallback == "none" else fallback,
            closure=closure,
            max_offset=max_offset or None,
            on_segment=on_segment,
            alignment_pairs=alignment_pairs,
            representatives=representatives,
            compose_min_lcp=compose_min_lcp,
            gripper=GripperSpec(max_opening=max_opening),
        )
        if synthetic:
            from segxfer.datasets.synthetic import make_category

            names = [c for c in synthetic.split(",") if c]

            def loader(name: str) -> CategoryInput:
                shapes = make_category(name, meshes, seed=seed)
                return CategoryInput(
                    name,
                    [s.name for s in shapes],
                    [s.vertices for s in shapes],
                    [s.faces for s in shapes],
                )
        else:
            from segxfer.datasets.psb import find_psb_root, list_models

            root = find_psb_root(psb)
            if root is None:
                raise SegxferError(
                    f"PSB data not found at {psb or '$SEGXFER_PSB_DIR or ../shared/data/psb'}"
                )
            names = [c for c in categories.split(",") if c]

            def loader(name: str) -> CategoryInput:
                models = list_models(root, name)
                loaded = [load_mesh(m.mesh_path) for m in models]
                return CategoryInput(
                    name,
                    [str(m.model_id) for m in models],
                    [m.vertices for m in loaded],
                    [m.faces for m in loaded],
                )

        with _progress(err.is_terminal) as bar:
            tasks: dict[tuple[str, str], int] = {}

            def progress(category: str, stage: str, done: int, total: int) -> None:
                key = (category, stage)
                if key not in tasks:
                    tasks[key] = bar.add_task(f"{category}: {stage}", total=total)
                bar.update(tasks[key], completed=done, total=total)

            summary = run_experiment(
                loader, config, out_dir, names=names, resume=resume, progress=progress
            )
    except SegxferError as exc:
        err.print(f"[red]error:[/] {exc}")
        raise typer.Exit(1) from exc
    table = Table(title="segxfer experiment")
    for col in ("category", "method", "coverage", "attempts", "success rate", "mean ΔR", "sd ΔR"):
        table.add_column(col, justify="left" if col in ("category", "method") else "right")
    for cat, row in summary.items():
        for method in ("segment", "full"):
            s = row[method]
            share = (s.get("coverage") or {}).get("coverage")
            cov = "—" if share is None else f"{100 * share:.1f} %"
            rate = "—" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %"
            mean = "—" if s["delta_r"]["mean"] is None else f"{s['delta_r']['mean']:.3f}"
            sd = "—" if s["delta_r"]["sd"] is None else f"{s['delta_r']['sd']:.3f}"
            table.add_row(cat, method, cov, str(s["attempts"]), rate, mean, sd)
    out.print(table)
    out.print(f"report.md, results.json, delta_r.png and success.png in {out_dir}/")


def run() -> None:  # pragma: no cover - console entry point alias
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
