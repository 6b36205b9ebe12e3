"""The paper's grasp-transfer experiment (Section VII), both methods in one run.

For every category: scale each mesh to a physical size (:mod:`segxfer.scale`),
segment the category and cluster its segments, pick ``sources`` source meshes at
random, sample ``grasps`` antipodal grasps on each (:mod:`segxfer.sampling`) and
score their robustness R (:mod:`segxfer.robustness`). Then, for each method:

* ``"full"`` (the baseline): transfer every grasp to each other mesh, aligning
  whole meshes;
* ``"segment"`` (the paper's method): transfer every grasp to every other segment
  of its segment's cluster.

A transfer *succeeds* when a transferred grasp was found; its ΔR = R(transferred)
− R(original). With ``replan`` every successful transfer is also re-planned
locally (:mod:`segxfer.replan`) and ΔR after re-planning recorded.

The paper's success rate divides by the transfers attempted, and the segment
method attempts none onto a mesh with no segment in the source segment's
cluster. *Coverage* counts what a user gets: of all (source grasp, other mesh of
the category) pairs, the share where that mesh received at least one successful
transfer (onto another segment of the source mesh itself does not count). The
report gives it per category next to the success rate, with where the rest was
lost: ``not_attempted`` (no target segment in the cluster) or the failure reason
of the pair's attempts (:func:`coverage`).

:func:`run_experiment` writes into its output folder ``categories/<name>.json``
(one per finished category, so an interrupted run resumes where it stopped),
``results.json`` (every figure and per-transfer record, with the faces of the
source grasp's and the transferred grasp's contacts in the category's face order,
so a transfer can be judged against ground-truth parts), ``report.md`` (the
paper's table: attempts, successes, success rate, mean and sd of ΔR per method,
and the 95 % confidence interval of the difference in mean ΔR between the
methods), ``delta_r.png`` (ΔR histograms per method, the paper's Fig. 7) and
``success.png``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from joblib import Parallel, delayed

from segxfer._validation import check_int_seed
from segxfer.alignment import AlignmentParams
from segxfer.errors import ParameterError
from segxfer.grasp import GripperSpec
from segxfer.replan import ReplanParams, replan_grasp
from segxfer.representatives import (
    ALIGNMENT_PAIRS,
    DEFAULT_COMPOSE_MIN_LCP,
    DEFAULT_REPRESENTATIVES,
)
from segxfer.robustness import RobustnessParams, grasp_robustness, nominal_force_closure
from segxfer.sampling import SamplerParams, sample_antipodal_grasps
from segxfer.scale import (
    DEFAULT_LONGEST_EXTENT,
    MeshSize,
    longest_side,
    physical_scale,
    size_warning,
)
from segxfer.segmentation import SegmentationParams, segment_category
from segxfer.transfer import GraspTransferer, TransferMesh

__all__ = [
    "METHODS",
    "NOT_ATTEMPTED",
    "CategoryInput",
    "ExperimentConfig",
    "coverage",
    "run_category",
    "run_experiment",
    "summarize",
    "write_report",
]

log = logging.getLogger(__name__)

#: Methods compared, baseline last as in the paper's table.
METHODS = ("segment", "full")

#: Why a (source grasp, target mesh) pair got no grasp when nothing was tried on it.
NOT_ATTEMPTED = "not_attempted"

#: Progress callback: (category, stage, done, total).
Progress = Callable[[str, str, int, int], None]


@dataclass(frozen=True)
class CategoryInput:
    """One category's meshes: ``names[i]`` with ``vertices[i] (n, 3) float64`` and ``faces[i] (m, 3) int64``."""

    name: str
    names: list[str]
    vertices: list[np.ndarray]
    faces: list[np.ndarray]


@dataclass(frozen=True)
class ExperimentConfig:
    """Everything that decides an experiment's figures (stored with its results).

    Attributes
    ----------
    sources : int
        Source meshes per category, drawn at random.
    grasps : int
        Grasps sampled on each source mesh.
    seed : int
    replan : bool
        Also re-plan every successful transfer.
    longest_extent : float or None
        Metres; every mesh is scaled so its oriented bounding box's longest side is this
        (the paper's protocol; 0.15 m by default). None with ``scale``.
    scale : float or None
        Not the paper's protocol: metres per file unit, the same for every mesh
        (``--units``/``--scale``), instead of ``longest_extent``; a mesh whose scaled
        longest bounding-box side is over 1 m or under 1 cm is logged as a warning
        (:func:`segxfer.scale.size_warning`).
    jobs : int
        Processes for the segmentation, for the alignments the transfers need
        before any fallback, for the transfers (one source mesh a task) and for the
        re-planning (one target mesh a task). The records do not depend on it; the
        alignment counts add up every process's work.
    repair : int
        Nearby lines tried when a mapped line fails (``contacts="jaws"`` only;
        0 = off). Success rates are reported with and without the repaired ones.
    contacts : {"jaws", "segment"}
        How target contacts are chosen (:class:`segxfer.transfer.GraspTransferer`):
        by closing the jaws along the mapped line on the target mesh (at least one
        contact on the target segment), or on the target segment alone.
    fallback : {"full", "nearest", None}
        Not in the paper: for the segment method, onto every mesh a grasp did not
        reach through its cluster, the whole-mesh transfer (``"full"``), or first
        the transfer onto that mesh's segment nearest in D2 descriptor and then
        the whole mesh (``"nearest"``; :meth:`segxfer.transfer.GraspTransferer.transfer`);
        None is the paper's segment method alone.
    closure : bool
        Not in the paper: a transferred grasp must be in force closure at its
        contacts (friction ``robustness.friction_mean``), the repair search
        looking for the nearest line whose grasp is (``GraspTransferer(closure=...)``;
        needs ``contacts="jaws"``). Both methods.
    max_offset : float or None
        Not in the paper: a transferred grasp whose contacts lie farther than this
        many source widths from the mapped contacts fails ``off_target``
        (``GraspTransferer(max_offset=...)``; needs ``contacts="jaws"``). Both methods.
    on_segment : {"one", "as_source"}
        Not in the paper: how many contacts of a transferred grasp must touch the
        target segment (``GraspTransferer(on_segment=...)``; needs ``contacts="jaws"``).
        Segment method only (a whole-mesh transfer has no target segment).
    alignment_pairs : {"representatives", "all"}
        Not in the paper: which segment pairs are registered
        (``GraspTransferer(alignment_pairs=...)``, :mod:`segxfer.representatives`):
        only pairs with one of ``representatives`` medoids of the cluster, the others
        composed through them and registered directly when the composed map's LCP is
        below ``compose_min_lcp``; ``"all"`` registers every pair (the paper's).
        Segment method only (whole-mesh pairs are always registered).
    representatives, compose_min_lcp
        See ``alignment_pairs``.
    """

    sources: int = 5
    grasps: int = 50
    seed: int = 0
    replan: bool = False
    longest_extent: float | None = DEFAULT_LONGEST_EXTENT
    scale: float | None = None
    jobs: int = 1
    contacts: str = "jaws"
    repair: int = 64
    fallback: str | None = "nearest"
    closure: bool = True
    max_offset: float | None = None
    on_segment: str = "one"
    alignment_pairs: str = "representatives"
    representatives: int = DEFAULT_REPRESENTATIVES
    compose_min_lcp: float = DEFAULT_COMPOSE_MIN_LCP
    gripper: GripperSpec = field(default_factory=GripperSpec)
    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    alignment: AlignmentParams = field(default_factory=AlignmentParams)
    sampler: SamplerParams = field(default_factory=SamplerParams)
    robustness: RobustnessParams = field(default_factory=RobustnessParams)
    replanning: ReplanParams = field(default_factory=ReplanParams)

    def __post_init__(self) -> None:
        for name in ("sources", "grasps", "jobs"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ParameterError(
                    f"ExperimentConfig.{name} must be an integer >= 1, got {value!r}"
                )
        from segxfer.transfer import CONTACT_RULES

        if self.contacts not in CONTACT_RULES:
            raise ParameterError(
                f"ExperimentConfig.contacts must be one of {CONTACT_RULES}, got {self.contacts!r}"
            )
        if self.repair and self.contacts != "jaws":
            raise ParameterError("ExperimentConfig.repair needs contacts='jaws'")
        if self.closure and self.contacts != "jaws":
            raise ParameterError("ExperimentConfig.closure needs contacts='jaws'")
        if self.max_offset is not None and (self.contacts != "jaws" or not self.max_offset > 0):
            raise ParameterError(
                f"ExperimentConfig.max_offset must be > 0 with contacts='jaws', got {self.max_offset!r}"
            )
        from segxfer.transfer import FALLBACKS, ON_SEGMENT_RULES

        if self.on_segment not in ON_SEGMENT_RULES or (
            self.on_segment != "one" and self.contacts != "jaws"
        ):
            raise ParameterError(
                f"ExperimentConfig.on_segment must be one of {ON_SEGMENT_RULES} "
                f"('as_source' with contacts='jaws'), got {self.on_segment!r}"
            )

        if self.fallback not in FALLBACKS:
            raise ParameterError(
                f"ExperimentConfig.fallback must be one of {FALLBACKS}, got {self.fallback!r}"
            )
        object.__setattr__(self, "seed", check_int_seed(self.seed, "ExperimentConfig.seed"))
        if (self.longest_extent is None) == (self.scale is None):
            raise ParameterError(
                "ExperimentConfig: give one of longest_extent and scale, got "
                f"longest_extent={self.longest_extent!r}, scale={self.scale!r}"
            )
        MeshSize(physical_size=self.longest_extent, scale=self.scale)  # positive, finite
        if self.alignment_pairs not in ALIGNMENT_PAIRS:
            raise ParameterError(
                f"ExperimentConfig.alignment_pairs must be one of {ALIGNMENT_PAIRS}, "
                f"got {self.alignment_pairs!r}"
            )
        if not (isinstance(self.representatives, int) and self.representatives >= 1):
            raise ParameterError(
                f"ExperimentConfig.representatives must be an integer >= 1, got {self.representatives!r}"
            )
        if not 0 <= self.compose_min_lcp <= 1:
            raise ParameterError(
                f"ExperimentConfig.compose_min_lcp must be in [0, 1], got {self.compose_min_lcp!r}"
            )

    def as_dict(self) -> dict:
        """JSON-friendly; ``jobs`` omitted (results do not depend on it), ``scale`` too
        when unset, the representatives' settings with ``alignment_pairs="all"`` and
        ``on_segment`` when ``"one"`` (so runs from before them keep their fingerprint)."""
        d = asdict(self)
        d.pop("jobs")
        if d["scale"] is None:
            d.pop("scale")
        if d["alignment_pairs"] == "all":
            for key in ("alignment_pairs", "representatives", "compose_min_lcp"):
                d.pop(key)
        if d["on_segment"] == "one":
            d.pop("on_segment")
        return json.loads(json.dumps(d, default=float))

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]


def _scaled(vertices: np.ndarray, config: ExperimentConfig, name: str) -> np.ndarray:
    """``(n, 3) float64`` vertices of one mesh in metres, centred on their bounding
    box: scaled to ``config.longest_extent``, or by ``config.scale`` (a size over 1 m
    or under 1 cm logged as a warning)."""
    if config.scale is None:
        return physical_scale(vertices, config.longest_extent)[0]
    v = np.asarray(vertices, dtype=np.float64)
    scaled = (v - 0.5 * (v.min(axis=0) + v.max(axis=0))) * config.scale
    warning = size_warning(longest_side(scaled), f"scale {config.scale:g}")
    if warning is not None:
        log.warning("%s: %s", name, warning)
    return scaled


def _noop(category: str, stage: str, done: int, total: int) -> None:
    return None


def _seed(config: ExperimentConfig, *parts) -> np.random.Generator:
    tag = [int(hashlib.sha256(str(p).encode()).hexdigest()[:8], 16) for p in parts]
    return np.random.default_rng([config.seed, *tag])


def run_category(cat: CategoryInput, config: ExperimentConfig, progress: Progress = _noop) -> dict:
    """Run the protocol on one category; returns its JSON-friendly result (records included)."""
    start = time.perf_counter()
    n = len(cat.names)
    if n < 2:
        raise ParameterError(f"category {cat.name!r} needs at least 2 meshes, has {n}")
    if config.sources > n:
        raise ParameterError(
            f"category {cat.name!r} has {n} meshes, fewer than sources={config.sources}"
        )
    progress(cat.name, "segment", 0, 1)
    scaled = [
        _scaled(v, config, f"{cat.name}/{name}")
        for v, name in zip(cat.vertices, cat.names, strict=True)
    ]
    faces = [np.asarray(f, dtype=np.int64) for f in cat.faces]
    seg = segment_category(
        list(zip(scaled, faces, strict=True)),
        config.segmentation,
        seed=config.seed,
        n_jobs=config.jobs,
    )
    from segxfer.clustering import cluster_segments, segment_vectors

    X, mesh_index, _ = segment_vectors(seg)
    clusters = np.asarray(cluster_segments(X, mesh_index=mesh_index, seed=config.seed).labels)
    labels = [np.asarray(s.labels, dtype=np.int64) for s in seg.meshes]
    meshes = {
        cat.names[i]: TransferMesh(
            scaled[i],
            faces[i],
            labels[i],
            clusters[mesh_index == i],
            descriptors=X[mesh_index == i],
        )
        for i in range(n)
    }
    tms = {k: trimesh.Trimesh(m.vertices, m.faces, process=False) for k, m in meshes.items()}
    progress(cat.name, "segment", 1, 1)
    # What aligning the whole category ahead of time (the service's align_category
    # job) registers in each mode: counted, not run.
    category_pairs = {
        mode: len(
            GraspTransferer(
                meshes,
                seed=config.seed,
                alignment_pairs=mode,
                representatives=config.representatives,
            ).registration_pairs()
        )
        for mode in ALIGNMENT_PAIRS
    }
    t_seg = time.perf_counter() - start

    # Sources and their grasps.
    rng = _seed(config, cat.name, "sources")
    source_names = [cat.names[i] for i in sorted(rng.choice(n, config.sources, replace=False))]
    grasps, r_source, shortfall = {}, {}, 0
    for k, name in enumerate(source_names):
        progress(cat.name, "sample", k, len(source_names))
        res = sample_antipodal_grasps(
            tms[name],
            config.grasps,
            config.gripper,
            config.sampler,
            seed=_seed(config, cat.name, name, "grasps"),
        )
        shortfall += res.requested - res.found
        grasps[name] = res.grasps
        r_source[name] = grasp_robustness(
            tms[name],
            res.grasps,
            config.gripper,
            config.robustness,
            seed=_seed(config, cat.name, name, "R"),
        )
    progress(cat.name, "sample", len(source_names), len(source_names))

    records = []
    timing = {"segmentation": t_seg}
    alignments: dict[str, dict] = {}
    for method in METHODS:
        t0 = time.perf_counter()
        kwargs = _transferer_kwargs(config)
        tr = GraspTransferer(meshes, **kwargs)
        if config.jobs > 1:  # the same alignments as serial calls (prefetch's contract), sooner
            tr.prefetch(_planned_pairs(tr, grasps, source_names, method), n_jobs=config.jobs)
        results, alignments[method] = _transfer_sources(
            tr, kwargs, grasps, source_names, method, config, cat.name, progress
        )
        timing[f"transfer_{method}"] = time.perf_counter() - t0
        # Robustness of the successes, batched per target mesh.
        t0 = time.perf_counter()
        r_new = np.full(len(results), np.nan)
        closed = np.zeros(len(results), dtype=bool)
        by_target: dict[str, list[int]] = {}
        for j, (_, _, res) in enumerate(results):
            if res.ok:
                by_target.setdefault(res.target_mesh, []).append(j)
        for k, (target, idx) in enumerate(sorted(by_target.items())):
            progress(cat.name, f"robustness ({method})", k, len(by_target))
            new = [results[j][2].grasp for j in idx]
            r_new[idx] = grasp_robustness(
                tms[target],
                new,
                config.gripper,
                config.robustness,
                seed=_seed(config, cat.name, method, target, "R"),
            )
            closed[idx] = nominal_force_closure(tms[target], new, config.robustness)
        timing[f"robustness_{method}"] = time.perf_counter() - t0
        r_replan = np.full(len(results), np.nan)
        if config.replan:
            t0 = time.perf_counter()
            r_replan = _replan_successes(
                cat.name, method, results, meshes, config, progress=progress
            )
            timing[f"replan_{method}"] = time.perf_counter() - t0
        for j, (name, gi, res) in enumerate(results):
            r0 = float(r_source[name][gi])
            rec = {
                "category": cat.name,
                "method": method,
                "source": name,
                "grasp": gi,
                "target": res.target_mesh,
                "source_segment": res.source_segment,
                "target_segment": res.target_segment,
                "ok": res.ok,
                "reason": res.reason,
                "r_source": r0,
                "r_transfer": None,
                "delta_r": None,
                "lcp": None if not np.isfinite(res.lcp) else float(res.lcp),
                "path": res.path,
                "seconds": float(res.seconds),
                "repaired": bool(res.repaired),
                "fallback": res.fallback,
                "source_faces": [int(res.source_grasp.c1.face), int(res.source_grasp.c2.face)],
            }
            if res.ok:
                rec["target_faces"] = [int(res.grasp.c1.face), int(res.grasp.c2.face)]
                if res.target_segment is not None:
                    lab = meshes[res.target_mesh].labels
                    rec["both_on_segment"] = bool(
                        lab[res.grasp.c1.face] == res.target_segment
                        and lab[res.grasp.c2.face] == res.target_segment
                    )
                rec["r_transfer"] = float(r_new[j])
                rec["delta_r"] = float(r_new[j]) - r0
                rec["force_closure"] = bool(closed[j])
                rec.update(
                    offset=float(res.offset),
                    width_ratio=float(res.width_ratio),
                    cone_angle=float(res.cone_angle),
                )
                if config.replan:
                    rec["r_replanned"] = float(r_replan[j])
                    rec["delta_r_replanned"] = float(r_replan[j]) - r0
            records.append(rec)
    timing["total"] = time.perf_counter() - start
    return {
        "category": cat.name,
        "config": config.fingerprint(),
        "meshes": list(cat.names),
        "sources": source_names,
        "grasps_per_source": {k: len(v) for k, v in grasps.items()},
        "grasp_shortfall": shortfall,
        "segments_per_mesh": float(np.mean([len(s.segments) for s in seg.meshes])),
        "clusters": int(clusters.max() + 1),
        "seconds": timing,
        "alignments": alignments,
        "category_pairs": category_pairs,
        "records": records,
    }


def _transferer_kwargs(config: ExperimentConfig) -> dict:
    """:class:`GraspTransferer` keyword arguments of ``config`` (the same in every process)."""
    return dict(
        gripper=config.gripper,
        params=config.alignment,
        seed=config.seed,
        contacts=config.contacts,
        repair=config.repair,
        closure=config.robustness.friction_mean if config.closure else None,
        max_offset=config.max_offset,
        on_segment=config.on_segment,
        alignment_pairs=config.alignment_pairs,
        representatives=config.representatives,
        compose_min_lcp=config.compose_min_lcp,
    )


def _transfer_sources(
    tr: GraspTransferer,
    kwargs: dict,
    grasps: dict[str, list],
    source_names: Sequence[str],
    method: str,
    config: ExperimentConfig,
    category: str,
    progress: Progress = _noop,
) -> tuple[list[tuple], dict[str, float]]:
    """Every grasp of every source transferred with ``method``: ``(source, grasp index,
    TransferResult)`` in source order, and the alignment counts.

    With ``config.jobs > 1`` each source mesh is one joblib task on a transferer built
    from ``kwargs`` and given ``tr``'s cached alignments; an alignment a task still needs
    (a fallback's) is computed from its pair's seed, so every result is the serial one.
    The counts then add up each process's work: a pair two sources' fallbacks both need
    counts twice.
    """
    stage = f"transfer ({method})"
    progress(category, stage, 0, len(source_names))
    if config.jobs == 1:
        results = []
        for k, name in enumerate(source_names):
            idx = _transfer_indexed(tr, grasps[name], name, method, config.fallback)
            results += [(name, gi, res) for gi, res in idx]
            progress(category, stage, k + 1, len(source_names))
        return results, tr.alignment_counts
    cached = tr.alignments
    tasks = (
        delayed(_transfer_source)(
            tr.meshes, kwargs, cached, grasps[name], name, method, config.fallback
        )
        for name in source_names
    )
    results, counts = [], tr.alignment_counts
    outs = Parallel(n_jobs=config.jobs, return_as="generator")(tasks)
    for k, (name, (idx, task_counts)) in enumerate(zip(source_names, outs, strict=True)):
        results += [(name, gi, res) for gi, res in idx]
        counts = {key: counts[key] + task_counts[key] for key in counts}
        progress(category, stage, k + 1, len(source_names))
    return results, counts


def _transfer_source(
    meshes: dict[str, TransferMesh],
    kwargs: dict,
    alignments: dict[tuple, object],
    grasps: Sequence,
    source: str,
    method: str,
    fallback: str | None,
) -> tuple[list[tuple], dict[str, float]]:
    """One joblib task of :func:`_transfer_sources`: the grasps of one source mesh."""
    tr = GraspTransferer(meshes, **kwargs)
    for (src, tgt), alignment in alignments.items():
        tr.set_alignment(src, tgt, alignment)
    return _transfer_indexed(tr, grasps, source, method, fallback), tr.alignment_counts


def _replan_successes(
    category: str,
    method: str,
    results: Sequence[tuple],
    meshes: dict[str, TransferMesh],
    config: ExperimentConfig,
    progress: Progress = _noop,
) -> np.ndarray:
    """R after re-planning each successful transfer of ``results``; NaN for the others.

    ``results`` are ``(source, grasp index, TransferResult)``. Each grasp is re-planned
    on its target segment (the segment of its first contact's face after a whole-mesh
    transfer) with a seed of its own index, so the figures do not depend on
    ``config.jobs``: the work is split by target mesh over that many processes.

    Returns
    -------
    (len(results),) float64
    """
    out = np.full(len(results), np.nan)
    by_target: dict[str, list[tuple]] = {}
    for j, (_, _, res) in enumerate(results):
        if not res.ok:
            continue
        labels = meshes[res.target_mesh].labels
        seg_id = (
            res.target_segment if res.target_segment is not None else int(labels[res.grasp.c1.face])
        )
        seed = _seed(config, category, method, "replan", j)
        by_target.setdefault(res.target_mesh, []).append((j, res.grasp, seg_id, seed))
    total, done = sum(len(v) for v in by_target.values()), 0
    progress(category, f"replan ({method})", 0, total)
    tasks = (
        delayed(_replan_on_target)(meshes[target], items, config)
        for target, items in sorted(by_target.items())
    )
    for idx, r in Parallel(n_jobs=config.jobs, return_as="generator")(tasks):
        out[idx] = r
        done += len(idx)
        progress(category, f"replan ({method})", done, total)
    return out


def _replan_on_target(
    mesh: TransferMesh, items: Sequence[tuple], config: ExperimentConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Indices and R after re-planning of ``items`` ``(index, grasp, segment, seed)``,
    all on ``mesh`` (one joblib task: the ray scene is built once)."""
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    idx = np.array([j for j, *_ in items], dtype=np.int64)
    r = np.empty(len(items))
    for k, (_, grasp, seg_id, seed) in enumerate(items):
        r[k] = replan_grasp(
            tm,
            grasp,
            config.gripper,
            mesh.segment_faces(seg_id),
            config.replanning,
            config.robustness,
            seed=seed,
        ).robustness_after
    return idx, r


def _planned_pairs(
    tr: GraspTransferer, grasps: dict, source_names: Sequence[str], method: str
) -> list[tuple]:
    """The (source, target) pairs the transfers of ``grasps`` will align before any fallback."""
    pairs = []
    for name in source_names:
        segments = {None} if method == "full" else {tr.segment_of(name, g) for g in grasps[name]}
        for seg in sorted(segments, key=lambda x: -1 if x is None else x):
            pairs += [((name, seg), t) for t in tr.targets_for(name, seg, method)]
    return pairs


def _transfer_indexed(
    tr: GraspTransferer, grasps: Sequence, source: str, method: str, fallback: str | None = None
):
    """(grasp index, TransferResult) pairs for all grasps of one source mesh."""
    results = tr.transfer(
        list(grasps), source, method=method, fallback=fallback if method == "segment" else None
    )
    ids = {id(g): i for i, g in enumerate(grasps)}
    return [(ids[id(r.source_grasp)], r) for r in results]


# --------------------------------------------------------------------------- report


def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if len(v) == 0:
        return {"n": 0, "mean": None, "sd": None}
    return {"n": len(v), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0}


def _diff_ci(a: dict, b: dict, level: float = 0.95) -> list[float] | None:
    """Welch confidence interval of mean(a) - mean(b) from their summary statistics."""
    from scipy import stats

    if a["n"] < 2 or b["n"] < 2:
        return None
    va, vb = a["sd"] ** 2 / a["n"], b["sd"] ** 2 / b["n"]
    se = math.sqrt(va + vb)
    if se == 0:
        return [a["mean"] - b["mean"]] * 2
    df = (va + vb) ** 2 / (va**2 / (a["n"] - 1) + vb**2 / (b["n"] - 1))
    h = float(stats.t.ppf(0.5 + level / 2, df)) * se
    d = a["mean"] - b["mean"]
    return [d - h, d + h]


def coverage(records: Sequence[dict], categories: Sequence[dict], method: str) -> dict:
    """Share of (source grasp, other mesh) pairs that received a working grasp.

    Parameters
    ----------
    records : sequence of dict
        Transfer records (``category``, ``method``, ``source``, ``grasp``,
        ``target``, ``ok``, ``reason``) as :func:`run_category` writes them.
    categories : sequence of dict
        Per category ``category``, ``meshes`` (all names) and
        ``grasps_per_source`` (source name -> grasps sampled on it).
    method : str

    Returns
    -------
    dict
        ``pairs``, ``covered``, ``coverage`` (None without pairs), ``covered_closure``
        and ``coverage_closure`` (pairs with a successful transfer in nominal force
        closure on the target, where the records say — ``force_closure``) and ``lost``:
        reason -> uncovered pairs, where the reason is :data:`NOT_ATTEMPTED` or the
        most frequent failure reason among the pair's attempts (ties in the order
        of :data:`segxfer.transfer.FAILURE_REASONS`).
    """
    from segxfer.transfer import FAILURE_REASONS

    rank = {reason: i for i, reason in enumerate(FAILURE_REASONS)}
    attempts: dict[tuple, list[dict]] = {}
    for r in records:
        if r["method"] == method and r["target"] != r["source"]:
            attempts.setdefault((r["category"], r["source"], r["grasp"], r["target"]), []).append(r)
    pairs = covered = closed = 0
    lost: dict[str, int] = {}
    for cat in categories:
        for source, n_grasps in cat["grasps_per_source"].items():
            for grasp in range(int(n_grasps)):
                for target in cat["meshes"]:
                    if target == source:
                        continue
                    pairs += 1
                    tried = attempts.get((cat["category"], source, grasp, target), [])
                    if any(r["ok"] for r in tried):
                        covered += 1
                        closed += any(r["ok"] and r.get("force_closure") for r in tried)
                        continue
                    if not tried:
                        reason = NOT_ATTEMPTED
                    else:
                        counts: dict[str, int] = {}
                        for r in tried:
                            counts[r["reason"]] = counts.get(r["reason"], 0) + 1
                        reason = min(counts, key=lambda k: (-counts[k], rank.get(k, len(rank)), k))
                    lost[reason] = lost.get(reason, 0) + 1
    return {
        "pairs": pairs,
        "covered": covered,
        "coverage": covered / pairs if pairs else None,
        "covered_closure": closed,
        "coverage_closure": closed / pairs if pairs else None,
        "lost": dict(sorted(lost.items(), key=lambda kv: -kv[1])),
    }


def summarize(records: list[dict], replan: bool, categories: Sequence[dict] | None = None) -> dict:
    """Per category and overall, per method: attempts, successes, rate, ΔR statistics, CI of
    the difference; with ``categories`` (see :func:`coverage`) also the coverage."""
    cats = sorted({r["category"] for r in records} | {c["category"] for c in categories or ()})
    out = {}
    for cat in [*cats, "all"]:
        sel = [r for r in records if cat == "all" or r["category"] == cat]
        row = {}
        for method in METHODS:
            m = [r for r in sel if r["method"] == method]
            ok = [r for r in m if r["ok"]]
            reasons: dict[str, int] = {}
            for r in m:
                if not r["ok"]:
                    reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
            both = [r["both_on_segment"] for r in ok if r.get("both_on_segment") is not None]
            direct = [r for r in ok if not r.get("repaired")]
            row[method] = {
                "attempts": len(m),
                "successes": len(ok),
                "success_rate": len(ok) / len(m) if m else None,
                "successes_fallback": sum(1 for r in ok if r.get("fallback")),
                "successes_unrepaired": len(direct),
                "success_rate_unrepaired": len(direct) / len(m) if m else None,
                "both_contacts_on_segment": (sum(both) / len(both)) if both else None,
                "delta_r": _stats([r["delta_r"] for r in ok]),
                "failures": reasons,
            }
            if replan:
                row[method]["delta_r_replanned"] = _stats([r.get("delta_r_replanned") for r in ok])
            if categories is not None:
                these = [c for c in categories if cat == "all" or c["category"] == cat]
                row[method]["coverage"] = coverage(sel, these, method)
        row["delta_r_difference_ci95"] = _diff_ci(row["segment"]["delta_r"], row["full"]["delta_r"])
        if replan:
            row["delta_r_replanned_difference_ci95"] = _diff_ci(
                row["segment"]["delta_r_replanned"], row["full"]["delta_r_replanned"]
            )
        out[cat] = row
    return out


def _f(x, digits=3) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def report_markdown(summary: dict, config: ExperimentConfig, meta: dict) -> str:
    lines = [
        "# segxfer experiment (CASE 2017, Section VII protocol)",
        "",
        f"{meta.get('date', '')} · seed {config.seed} · {config.sources} source meshes per category, "
        f"{config.grasps} grasps each · "
        + (
            f"meshes scaled to a {config.longest_extent} m longest extent · "
            if config.scale is None
            else f"meshes at {config.scale:g} m per file unit · "
        )
        + f"gripper max opening {config.gripper.max_opening} m · R: {config.robustness.n_samples} samples, "
        f"friction mean {config.robustness.friction_mean} (sd {config.robustness.friction_sigma}) · "
        f"{meta.get('seconds', 0):.0f} s",
        "",
        "ΔR = R(transferred) − R(original) over successful transfers; CI = 95 % Welch confidence "
        "interval of mean ΔR(segment) − mean ΔR(full). Target contacts: "
        + (
            "jaws closed along the mapped line on the target mesh, "
            + (
                "at least one contact on the target segment"
                if config.on_segment == "one"
                else "both contacts on the target segment when the source grasp's two are "
                "on its segment, else at least one (on_segment 'as_source')"
            )
            + "; 'both on segment' is the share of successes with both there."
            if config.contacts == "jaws"
            else "on the target segment alone (both contacts there)."
        )
        + (
            f" Repair: when the mapped line fails, the nearest of {config.repair} lines within "
            "0.15 target-segment radii and 20° that works; 'without repair' counts the mapped lines only."
            if config.repair
            else ""
        ),
        "",
    ]
    with_coverage = any("coverage" in row[m] for row in summary.values() for m in METHODS)
    if with_coverage:
        lines += [
            "Coverage = share of (source grasp, other mesh of the category) pairs where that mesh got "
            "at least one successful transfer — what a user counts; the success rate (the paper's "
            "figure) divides by attempted transfers only, and the segment method attempts none onto a "
            "mesh with no segment in the source segment's cluster. *In closure*: the same, counting "
            "only transfers whose grasp is in force closure at its own contacts on the target "
            f"(friction {config.robustness.friction_mean}) — a grasp that can hold at all.",
            "",
        ]
    with_fallback = config.fallback is not None
    if with_fallback:
        lines += [
            f"Fallback ({config.fallback}): onto every mesh its cluster did not reach (no segment "
            "there, or no attempt worked) the segment method also transfers a grasp "
            + (
                "first onto that mesh's segment nearest in D2 descriptor, then "
                if config.fallback == "nearest"
                else ""
            )
            + "by whole-mesh alignment; 'of which fallback' counts those successes. `--fallback none` "
            "is the paper's method alone.",
            "",
        ]
    if config.closure:
        lines += [
            "Closure (not in the paper): a transfer succeeds only when its grasp is in force closure at "
            f"its own contacts (friction {config.robustness.friction_mean}); the repair looks for the "
            "nearest line whose grasp is. `--no-closure` accepts any grasp the jaws close on, as the paper.",
            "",
        ]
    head = (
        "| category | method |"
        + (" coverage | in closure |" if with_coverage else "")
        + (
            " attempts | successes |"
            + (" of which fallback |" if with_fallback else "")
            + " success rate | without repair | both on segment | mean ΔR | sd ΔR |"
        )
    )
    sep = (
        "|---|---|"
        + ("---|---|" if with_coverage else "")
        + ("---|" if with_fallback else "")
        + ("---|---|---|---|---|---|---|")
    )
    if config.replan:
        head += " mean ΔR re-planned | sd |"
        sep += "---|---|"
    head += " CI of difference |"
    sep += "---|"
    lines += [head, sep]
    for cat, row in summary.items():
        for method in METHODS:
            s = row[method]
            cells = [f"**{cat}**" if cat == "all" else cat, method]
            if with_coverage:
                cov = s.get("coverage") or {}
                cells.append(
                    "—"
                    if cov.get("coverage") is None
                    else f"**{100 * cov['coverage']:.1f} %** of {cov['pairs']}"
                )
                cells.append(
                    "—"
                    if cov.get("coverage_closure") is None
                    else f"{100 * cov['coverage_closure']:.1f} %"
                )
            cells += [str(s["attempts"]), str(s["successes"])]
            if with_fallback:
                cells.append(str(s.get("successes_fallback", 0)))
            cells += [
                "—" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %",
                "—"
                if s["success_rate_unrepaired"] is None
                else f"{100 * s['success_rate_unrepaired']:.1f} %",
                "—"
                if s["both_contacts_on_segment"] is None
                else f"{100 * s['both_contacts_on_segment']:.1f} %",
                _f(s["delta_r"]["mean"]),
                _f(s["delta_r"]["sd"]),
            ]
            if config.replan:
                cells += [_f(s["delta_r_replanned"]["mean"]), _f(s["delta_r_replanned"]["sd"])]
            ci = row["delta_r_difference_ci95"]
            cells.append(
                ("[" + ", ".join(_f(x) for x in ci) + "]") if (ci and method == "segment") else ""
            )
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Failure reasons (all categories):", ""]
    for method in METHODS:
        fails = summary["all"][method]["failures"]
        lines.append(
            f"- {method}: " + (", ".join(f"{k} {v}" for k, v in sorted(fails.items())) or "none")
        )
    if with_coverage:
        lines += [
            "",
            "Where coverage is lost (uncovered pairs by reason; `not_attempted`: the target "
            "has no segment in the source segment's cluster):",
            "",
            "| category | method | uncovered | reasons |",
            "|---|---|---|---|",
        ]
        for cat, row in summary.items():
            for method in METHODS:
                cov = row[method].get("coverage")
                if not cov:
                    continue
                reasons = ", ".join(f"{k} {v}" for k, v in cov["lost"].items()) or "none"
                lines.append(f"| {cat} | {method} | {cov['pairs'] - cov['covered']} | {reasons} |")
    return "\n".join(lines) + "\n"


def plot_figures(records: list[dict], summary: dict, out_dir: Path, replan: bool) -> list[Path]:
    """``delta_r.png`` (Fig. 7: ΔR histograms per method) and ``success.png`` (coverage,
    when the summary has it, above the paper's success rate)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    bins = np.linspace(-1, 1, 41)
    cols = 2 if replan else 1
    fig, axes = plt.subplots(1, cols, figsize=(6 * cols, 4), squeeze=False)
    for c, key in enumerate(["delta_r", "delta_r_replanned"][:cols]):
        ax = axes[0, c]
        for method in METHODS:
            v = [
                r[key]
                for r in records
                if r["method"] == method and r["ok"] and r.get(key) is not None
            ]
            if v:
                ax.hist(
                    v,
                    bins=bins,
                    alpha=0.55,
                    density=True,
                    label=f"{method} (n={len(v)}, mean {np.mean(v):.3f})",
                )
        ax.set_xlabel("ΔR" + (" after re-planning" if key.endswith("replanned") else ""))
        ax.set_ylabel("density")
        ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "delta_r.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    cats = [c for c in summary if c != "all"] + ["all"]
    panels = [("success_rate", "success rate of attempts (the paper's), %")]
    if any("coverage" in summary[c][m] for c in cats for m in METHODS):
        panels.insert(0, ("coverage", "coverage (pairs that got a grasp), %"))
    fig, axes = plt.subplots(
        len(panels), 1, figsize=(1.6 * len(cats) + 2, 3.6 * len(panels)), squeeze=False
    )
    x = np.arange(len(cats))
    for ax, (key, title) in zip(axes[:, 0], panels, strict=True):
        for k, method in enumerate(METHODS):
            values = [
                summary[c][method]["coverage"]["coverage"]
                if key == "coverage"
                else summary[c][method]["success_rate"]
                for c in cats
            ]
            ax.bar(x + (k - 0.5) * 0.4, [100 * (v or 0.0) for v in values], 0.4, label=method)
        ax.set_xticks(x, cats)
        ax.set_ylabel(title)
        ax.set_ylim(0, 100)
        ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "success.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths


def _write_json(path: Path, data) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float) + "\n")
    tmp.replace(path)


def write_report(
    out_dir: Path, categories: list[dict], config: ExperimentConfig, seconds: float
) -> dict:
    """Write ``results.json``, ``report.md`` and the figures from finished categories; returns the summary."""
    records = [r for c in categories for r in c["records"]]
    summary = summarize(records, config.replan, categories)
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "seconds": seconds}
    _write_json(
        out_dir / "results.json",
        {
            "config": config.as_dict(),
            "meta": meta,
            "summary": summary,
            "categories": [{k: v for k, v in c.items() if k != "records"} for c in categories],
            "records": records,
        },
    )
    (out_dir / "report.md").write_text(report_markdown(summary, config, meta))
    plot_figures(records, summary, out_dir, config.replan)
    return summary


def run_experiment(
    categories: Sequence[CategoryInput] | Callable[[str], CategoryInput],
    config: ExperimentConfig,
    out_dir: str | Path,
    names: Sequence[str] | None = None,
    resume: bool = False,
    progress: Progress = _noop,
) -> dict:
    """Run every category (or resume), then write the outputs; returns the summary.

    Parameters
    ----------
    categories : sequence of CategoryInput, or a loader ``name -> CategoryInput``
        With a loader, ``names`` lists the categories; a category is loaded only
        when it has to run.
    config : ExperimentConfig
    out_dir : path
    names : sequence of str, optional
    resume : bool
        Reuse ``categories/<name>.json`` written by an earlier run with the same
        configuration (a different one is an error, not silently mixed).
    progress : callable, optional
    """
    out_dir = Path(out_dir)
    (out_dir / "categories").mkdir(parents=True, exist_ok=True)
    if callable(categories):
        if names is None:
            raise ParameterError("run_experiment: names are needed with a category loader")
        loader, order = categories, list(names)
    else:
        by_name = {c.name: c for c in categories}
        loader, order = by_name.__getitem__, list(names or by_name)
    start = time.perf_counter()
    done = []
    for name in order:
        path = out_dir / "categories" / f"{name}.json"
        if resume and path.is_file():
            data = json.loads(path.read_text())
            if data.get("config") != config.fingerprint():
                raise ParameterError(
                    f"{path}: written with another configuration ({data.get('config')} != "
                    f"{config.fingerprint()}); use another --out or drop --resume"
                )
            log.info("experiment: %s resumed from %s", name, path)
            done.append(data)
            continue
        data = run_category(loader(name), config, progress)
        _write_json(path, data)
        done.append(data)
    return write_report(out_dir, done, config, time.perf_counter() - start)
