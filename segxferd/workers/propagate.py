"""The ``propagate_grasps`` job: transfer original grasps to every matching segment.

Payload :class:`~segxferd.store.jobs.PropagateGrasps` (``grasp_ids``, ``replan``, and
``category_id``, as the API sends, checked against the grasps'). For the original grasps (kind ``human``/``sampled``/``imported``), in their categories:

a. robustness of those whose robustness is NULL (:func:`segxfer.robustness.grasp_robustness`
   on :func:`~segxferd.store.repo.mesh_geometry`, seeded by the category seed and the
   grasp id);
b. transfer of each to every other segment of its segment's cluster
   (:class:`segxfer.transfer.GraspTransferer`, ``method="segment"``, the category's
   ``transfer`` parameters, by default the experiment's ``contacts="jaws"``,
   ``repair=64``, ``closure`` on). One transferer per category and job: each (source segment,
   target segment) alignment is computed once (fanned out with
   :meth:`~segxfer.transfer.GraspTransferer.prefetch` through
   :func:`segxferd.workers.fanout.fanout`) and reused for every grasp on it; a target
   segment the category's alignment job has not reached yet gets its pair registered
   directly rather than composed (``prefetch(direct_when_unaligned=True)``);
b'. with ``params.transfer.fallback`` set (default ``"full"``), onto every other
   segmented mesh that has no successful transfer of the grasp — stored or from
   step b (no segment in its cluster, or every attempt failed): with ``"nearest"``
   first the transfer onto that mesh's segment nearest the source segment in D2
   descriptor, unless it was tried (``fallback="nearest"`` in the row); then, where the
   mesh is still not served, the whole-mesh transfer (``method="full"``, target
   segment NULL, ``fallback="full"``; the grasp lies on the segment of its first
   contact);
c. robustness of each transferred grasp (seeded by the category seed, the source
   grasp id and the target segment id, or the target mesh id for a fallback) and
   its confidence (:data:`segxfer.confidence.DEFAULT`, from the transfer's own fit:
   the predicted probability that it works);
d. with ``replan``, :func:`segxfer.replan.replan_grasp` of each, keeping the
   re-planned grasp when it scores higher on fresh samples (as the experiment does);
e. one write transaction: a ``transfers`` row per attempt and a ``transferred``
   grasp per success (:func:`segxferd.store.grasps.write_transfers`), the robustness
   and missing segment of the sources, and the labels the new grasps inherit
   (:func:`segxferd.store.labels.inherit_labels`).

With local fan-out (``SEGXFER_N_JOBS`` ≥ 2) and :data:`FORK_MIN_TARGETS` target meshes
or more, steps b–d are split by target mesh between forks of the job's process
(:func:`_compute_shared`; a transfer depends only on its target mesh), with the same
results.

Idempotent: only the targets without a ``transfers`` row for (source grasp, target
mesh, target segment, method) are computed, so a re-run adds no rows; the
seeds depend only on ids, so a partial earlier run and a full run agree.

Returns ``{"grasps": n, "transfers": attempted, "succeeded": k, "failed_by_reason":
{reason: count}, "existing": already stored, "replanned": improved by re-planning,
"alignments_reused"/"alignments_computed": segment pairs read from ``segment_alignments``
/ registered, "mesh_alignments_reused"/"mesh_alignments_computed": the same for the
whole-mesh fallback's pairs and ``mesh_alignments``}``. Both kinds of new alignment
are stored in step e, so a later grasp on the same meshes registers nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from segxfer.confidence import DEFAULT as CONFIDENCE
from segxfer.grasp import Grasp as LibraryGrasp
from segxfer.replan import replan_grasp
from segxfer.robustness import grasp_robustness
from segxfer.transfer import GraspTransferer, TransferMesh, TransferResult
from segxferd.settings import Settings
from segxferd.store.alignments import (
    apply_representatives,
    choose_representatives,
    load_alignments,
    load_mesh_alignments,
    load_representatives,
    store_alignments,
    store_mesh_alignments,
)
from segxferd.store.db import session_scope
from segxferd.store.grasps import (
    TransferRecord,
    grasp_row_to_library,
    stored_transfers,
    write_transfers,
)
from segxferd.store.jobs import PropagateGrasps
from segxferd.store.labels import inherit_labels
from segxferd.store.models import (
    Category,
    Grasp,
    GraspKind,
    Mesh,
    Segmentation,
)
from segxferd.store.params import CategoryParams, params_of, seeded
from segxferd.store.segmentations import (
    MeshData,
    load_mesh_data,
    segment_id_map,
    segments_by_mesh,
)
from segxferd.store.workflows import ensure_ready
from segxferd.workers.fanout import fanout, workers_for
from segxferd.workers.queue import JobContext, PermanentJobError

__all__ = [
    "METHOD",
    "Progress",
    "propagate",
    "propagate_grasps",
]

log = logging.getLogger(__name__)

#: Transfers are between matching segments (the paper's method) …
METHOD = "segment"
#: … with the whole-mesh transfer as the fallback (``params.transfer.fallback``).
FALLBACK_METHOD = "full"

#: ``progress(fraction in [0, 1], message)``; :meth:`JobContext.progress` fits.
Progress = Callable[[float, str], None]

#: Meshes whose clouds and surfaces (trimesh, ray accelerator) the job's transferer
#: keeps, least recently used released (``GraspTransferer(max_cached_meshes=...)``):
#: a few MB a 3,000-face mesh, so some tens of MB for a category of any size, where
#: keeping every one took 3 GB at 1,000 meshes (BENCHMARKS.md, *A thousand meshes*).
CACHED_MESHES = 16
#: Target meshes transferred, then scored (robustness, re-planning), at a time: fewer
#: than CACHED_MESHES, so a target's surface is still cached when its grasps are scored.
TARGET_CHUNK = CACHED_MESHES // 2

# Seed tags: one stream per random step, so no two steps share samples.
_SOURCE_R, _TRANSFER_R, _REPLAN, _FALLBACK_R, _FALLBACK_REPLAN = 1, 2, 3, 4, 5


def _noop(fraction: float, message: str) -> None:
    return None


# --------------------------------------------------------------------------- job


def propagate_grasps(
    ctx: JobContext,
    payload: PropagateGrasps,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """The ``propagate_grasps`` handler: :func:`propagate` of the payload's grasps."""
    return propagate(
        factory,
        payload.grasp_ids,
        payload.replan,
        settings,
        progress=ctx.progress,
        category_id=payload.category_id,
    )


# --------------------------------------------------------------------------- snapshot


@dataclass(eq=False)
class _Source:
    """An original grasp as read: its row's values and its library grasp."""

    id: int
    root_id: int
    mesh_id: int
    grasp: LibraryGrasp
    robustness: float | None
    segment_index: int | None = None
    segment_id: int | None = None
    stored_segment_id: int | None = None


@dataclass(eq=False)
class _Plan:
    """One category's share of the job."""

    category_id: int
    params: CategoryParams
    sources: list[_Source]
    meshes: dict[int, MeshData]
    existing: set[tuple[int, int, int | None, str]]
    source_meshes: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    served: set[tuple[int, int]] = field(default_factory=set)  # (source id, mesh id) with a grasp
    # cluster id -> representative segment ids (alignment_pairs="representatives")
    representatives: dict[int, list[int]] = field(default_factory=dict)


def _load(
    session: Session,
    grasp_ids: Sequence[int],
    target_mesh_id: int | None,
    category_id: int | None,
) -> list[_Plan]:
    ids = list(dict.fromkeys(int(i) for i in grasp_ids))
    rows = list(session.scalars(select(Grasp).where(Grasp.id.in_(ids)).order_by(Grasp.id)))
    found = {r.id for r in rows}
    missing = [i for i in ids if i not in found]
    if missing:
        raise PermanentJobError(f"grasps {missing} not found")
    transferred = [r.id for r in rows if r.kind == GraspKind.TRANSFERRED]
    if transferred:
        raise PermanentJobError(
            f"grasps {transferred} were transferred themselves; propagate their originals"
        )
    mesh_category = dict(
        session.execute(
            select(Mesh.id, Mesh.category_id).where(Mesh.id.in_({r.mesh_id for r in rows}))
        ).all()
    )
    by_category: dict[int, list[Grasp]] = {}
    for r in rows:
        by_category.setdefault(int(mesh_category[r.mesh_id]), []).append(r)
    if category_id is not None and set(by_category) != {category_id}:
        raise PermanentJobError(
            f"payload category_id {category_id} does not match the grasps' categories "
            f"{sorted(by_category)}"
        )
    plans = []
    for cat_id, cat_rows in sorted(by_category.items()):
        category = session.get(Category, cat_id)
        ensure_ready(category, "propagating grasps")
        params = params_of(category)
        plans.append(_load_category(session, cat_id, params, cat_rows, target_mesh_id))
    return plans


def _load_category(
    session: Session,
    category_id: int,
    params: CategoryParams,
    rows: list[Grasp],
    target_mesh_id: int | None,
) -> _Plan:
    segments = segments_by_mesh(session, category_id)
    labels_of = dict(
        session.execute(
            select(Segmentation.mesh_id, Segmentation.labels).where(
                Segmentation.mesh_id.in_({r.mesh_id for r in rows})
            )
        ).all()
    )
    # Which clusters the sources touch, so only the meshes holding them are loaded.
    clusters: set[int] = set()
    for r in rows:
        labels = labels_of.get(r.mesh_id)
        if labels is None:
            continue
        index = int(np.asarray(labels)[r.c1_face])
        for i, _, c in segments.get(r.mesh_id, []):
            if i == index and c >= 0:
                clusters.add(c)
    involved = {r.mesh_id for r in rows}
    for mesh_id, segs in segments.items():
        if target_mesh_id is not None and mesh_id != target_mesh_id:
            continue
        # The fallback may reach every segmented mesh, not only those of the clusters.
        if params.fallback is not None or any(c in clusters for _, _, c in segs):
            involved.add(mesh_id)
    representatives: dict[int, list[int]] = {}
    if params.alignment_pairs == "representatives" and clusters:
        representatives = _representatives(session, category_id, params, clusters)
        # Composed maps go through them: their meshes are needed even for one target.
        mesh_of = {sid: mesh_id for mesh_id, segs in segments.items() for _, sid, _ in segs}
        involved |= {mesh_of[s] for c in clusters for s in representatives.get(c, [])}
    meshes, geometry = load_mesh_data(session, involved, segments)
    sources = []
    for r in rows:
        vertices, faces = geometry[r.mesh_id]
        src = _Source(
            id=r.id,
            root_id=r.root_id if r.root_id is not None else r.id,
            mesh_id=r.mesh_id,
            grasp=grasp_row_to_library(r, vertices, faces),
            robustness=r.robustness,
            stored_segment_id=r.segment_id,
        )
        data = meshes.get(r.mesh_id)
        if data is not None:
            src.segment_index = int(data.labels[r.c1_face])
            sid = int(data.segment_ids[src.segment_index])
            src.segment_id = sid if sid >= 0 else None
        sources.append(src)
    ids = [s.id for s in sources]
    stored = stored_transfers(session, ids)  # one read: the keys, and which meshes have a grasp
    existing = set(stored)
    served = {(key[0], key[1]) for key, ok in stored.items() if ok}
    return _Plan(category_id, params, sources, meshes, existing, geometry, served, representatives)


def _representatives(
    session: Session, category_id: int, params: CategoryParams, clusters: set[int]
) -> dict[int, list[int]]:
    """The stored representatives of the category's clusters, those of ``clusters``
    that have none chosen (and committed) first: a category aligned before migration
    0009, or propagated before its ``align_category`` job ran."""
    stored = load_representatives(session, category_id)
    missing = clusters - set(stored)
    if not missing:
        return stored
    chosen = choose_representatives(
        session, category_id, params.representatives, params.seed, clusters=missing
    )
    session.commit()
    return chosen


# --------------------------------------------------------------------------- compute


@dataclass
class _Outcome:
    records: list[TransferRecord] = field(default_factory=list)
    robustness: dict[int, float] = field(default_factory=dict)  # source id -> R
    segments: dict[int, int] = field(default_factory=dict)  # source id -> segment id
    unattempted: Counter = field(default_factory=Counter)  # reason -> grasps
    # (reason, source id) of the grasps no target can be attempted for (off_segment):
    # a set, so that the shares of _compute_shared, which each see them, count them once.
    untransferable: set[tuple[str, int]] = field(default_factory=set)
    existing: int = 0
    replanned: int = 0
    # The transferer, its pairs and segment ids, so new alignments can be stored.
    aligned: tuple[GraspTransferer, list, dict] | None = None
    reused_alignments: int = 0
    computed_alignments: int = 0
    # The whole-mesh fallback pairs ((mesh id, None), (mesh id, None)), to store.
    mesh_pairs: list = field(default_factory=list)
    reused_mesh_alignments: int = 0
    computed_mesh_alignments: int = 0


def _segment_id(mesh: MeshData, index: int | None) -> int | None:
    if index is None:
        return None
    sid = int(mesh.segment_ids[index])
    return sid if sid >= 0 else None


def _record(src: _Source, res: TransferResult, plan: _Plan, contacts: str) -> TransferRecord:
    target = plan.meshes[int(res.target_mesh)]
    source = plan.meshes[src.mesh_id]
    grasp_segment = None
    if res.grasp is not None and res.target_segment is None:
        grasp_segment = _segment_id(target, int(target.labels[res.grasp.c1.face]))
    return TransferRecord(
        source_grasp_id=src.id,
        source_root_id=src.root_id,
        target_mesh_id=int(res.target_mesh),
        source_segment_id=_segment_id(source, res.source_segment),
        target_segment_id=_segment_id(target, res.target_segment),
        fallback=res.fallback,
        grasp_segment_id=grasp_segment,
        method=res.method,
        contacts=contacts,
        reason=res.reason,
        transform=res.transform,
        lcp=res.lcp,
        rms=res.rms,
        path=res.path,
        repaired=bool(res.repaired),
        seconds=float(res.seconds),
        grasp=res.grasp,
    )


def _compute(
    plan: _Plan,
    replan: bool,
    settings: Settings | None,
    target_mesh_id: int | None,
    progress: Progress,
    span: tuple[float, float],
    *,
    factory: sessionmaker[Session] | None = None,
    share: frozenset[int] | None = None,
    primary: bool = True,
) -> _Outcome:
    """Steps a-d of one category's plan onto every target mesh (``target_mesh_id``
    alone when given; of those, the ``share`` of them when given: see
    :func:`_compute_shared`). The sources' own results (step a, their segments and
    the grasps that cannot be attempted) only when ``primary``."""
    p = plan.params
    out = _Outcome()
    lo, hi = span
    allowed: set[int] | None = None  # the target meshes, None for all
    if target_mesh_id is not None or share is not None:
        allowed = {target_mesh_id} if target_mesh_id is not None else set(plan.meshes)
        if share is not None:
            allowed &= share

    def report(fraction: float, message: str) -> None:
        progress(lo + (hi - lo) * fraction, f"category {plan.category_id}: {message}")

    # (a) robustness of the sources that have none yet.
    unsegmented: dict[int, trimesh.Trimesh] = {}
    for src in plan.sources if primary else ():
        if src.robustness is None:
            if src.mesh_id in plan.meshes:
                tm = plan.meshes[src.mesh_id].trimesh
            else:
                if src.mesh_id not in unsegmented:
                    v, f = plan.source_meshes[src.mesh_id]
                    unsegmented[src.mesh_id] = trimesh.Trimesh(v, f, process=False)
                tm = unsegmented[src.mesh_id]
            r = grasp_robustness(
                tm, [src.grasp], p.gripper, p.robustness, seed=seeded(p.seed, _SOURCE_R, src.id)
            )
            out.robustness[src.id] = float(r[0])
        if src.segment_id is not None and src.stored_segment_id != src.segment_id:
            out.segments[src.id] = src.segment_id
    report(0.05, "source robustness done")

    # (b) targets still missing, and their alignments.
    # No surface passed: the transferer builds each target's trimesh when it needs it
    # and keeps CACHED_MESHES meshes' (with their clouds), not every one for the job.
    transferer: GraspTransferer = p.transferer(
        {
            k: TransferMesh(m.vertices, m.faces, m.labels, m.cluster_ids, descriptors=m.descriptors)
            for k, m in plan.meshes.items()
        },
        max_cached_meshes=CACHED_MESHES,
    )
    segment_ids = segment_id_map(plan.meshes)
    apply_representatives(transferer, plan.representatives, segment_ids)
    groups: dict[tuple[int, int, tuple], list[_Source]] = {}
    for src in plan.sources:
        if src.segment_index is None or src.segment_id is None:
            if primary:
                out.unattempted["no_segment"] += 1
            continue
        if plan.meshes[src.mesh_id].cluster_ids[src.segment_index] < 0:
            if primary:
                out.unattempted["no_cluster"] += 1
            continue
        targets = []
        for tmesh, tseg in transferer.targets_for(src.mesh_id, src.segment_index, METHOD):
            if allowed is not None and tmesh not in allowed:
                continue
            key = (src.id, int(tmesh), int(plan.meshes[tmesh].segment_ids[tseg]), METHOD)
            if key in plan.existing:
                out.existing += 1
                continue
            targets.append((int(tmesh), int(tseg)))
        if targets:
            groups.setdefault((src.mesh_id, src.segment_index, tuple(targets)), []).append(src)
    pairs = [((m, s), t) for (m, s, targets) in groups for t in targets]

    def on_alignment(done: int, total: int) -> None:
        report(0.05 + 0.55 * done / max(total, 1), f"alignments {done}/{total}")

    if factory is not None and pairs:
        # The pairs and, for composed maps, the registrations they go through.
        wanted = set(pairs) | set(transferer.support_pairs(pairs))
        with factory() as session:  # a short read; the geometry holds no transaction
            out.reused_alignments = load_alignments(session, transferer, wanted, segment_ids)
    start = time.perf_counter()
    missing = len(set(pairs) - transferer.alignments.keys())
    with fanout(settings) as n_jobs:
        n_jobs = workers_for(settings, n_jobs, missing)  # a few pairs: no process start
        # A target the category's alignment has not reached yet gets its pair
        # registered directly, not the legs of its composition: that is the
        # alignment job's work, six registrations a target against one.
        computed = transferer.prefetch(
            pairs, n_jobs=n_jobs, progress=on_alignment, direct_when_unaligned=True
        )
    out.computed_alignments = computed
    out.aligned = (transferer, pairs, segment_ids)
    log.info(
        "category %d: %d alignments (%d pairs) in %.2f s",
        plan.category_id,
        computed,
        len(set(pairs)),
        time.perf_counter() - start,
    )

    # (b), (c) and (d) a chunk of target meshes at a time, so each target's surface
    # (its trimesh and ray accelerator) is built once, for its transfers and their
    # robustness, and released with the transferer's least recently used meshes.
    results: list[tuple[_Source, TransferResult]] = []
    records: list[TransferRecord] = []  # one per results entry, in the same order
    n_targets = sum(len(targets) * len(members) for (_, _, targets), members in groups.items())
    done = 0
    for (mesh_id, segment, targets), members in groups.items():
        by_identity = {id(s.grasp): s for s in members}
        # Per member, its results in target order: transfer() orders them by grasp,
        # then target, and so do the rows, whatever the chunks.
        per_member: dict[int, list[tuple[_Source, TransferResult, TransferRecord]]] = {
            id(s): [] for s in members
        }
        for start in range(0, len(targets), TARGET_CHUNK):
            chunk = list(targets[start : start + TARGET_CHUNK])
            for res in transferer.transfer(
                [s.grasp for s in members],
                mesh_id,
                method=METHOD,
                targets=chunk,
                source_segment=segment,
            ):
                src = by_identity[id(res.source_grasp)]
                if res.target_mesh is None or res.target_segment is None:
                    # off_segment: no target row, the same in every chunk and share
                    out.untransferable.add((res.reason or "unknown", src.id))
                    continue
                per_member[id(src)].append(
                    (src, res, _finish(src, res, plan, transferer, replan, out))
                )
            done += len(chunk) * len(members)
            report(0.6 + 0.3 * done / max(n_targets, 1), f"transfers {done}/{n_targets}")
        for src in members:
            for src_, res, record in per_member[id(src)]:
                results.append((src_, res))
                records.append(record)
    if p.fallback is not None:
        with fanout(settings) as n_jobs:
            extra = _fallbacks(plan, transferer, results, allowed, n_jobs, settings, out, factory)
        results.extend(extra)
        records.extend(_finish(src, res, plan, transferer, replan, out) for src, res in extra)
        # The nearest-segment pairs are segment pairs too: store them with the others.
        pairs = pairs + [
            ((src.mesh_id, res.source_segment), (int(res.target_mesh), res.target_segment))
            for src, res in extra
            if res.target_segment is not None
        ]
        out.aligned = (transferer, pairs, segment_ids)
    out.records = records
    report(1.0, "computed")
    return out


def _finish(
    src: _Source,
    res: TransferResult,
    plan: _Plan,
    transferer: GraspTransferer,
    replan: bool,
    out: _Outcome,
) -> TransferRecord:
    """Steps c and d of one transfer: its record, and for a success its robustness
    and confidence (and with ``replan`` its re-planned grasp when that scores higher),
    on the target's surface as the transfer left it in ``transferer``'s cache."""
    p = plan.params
    record = _record(src, res, plan, p.contacts)
    if not res.ok:
        return record
    target = plan.meshes[int(res.target_mesh)]
    surface = transferer.surface(int(res.target_mesh))
    grasp = res.grasp
    if res.target_segment is None:  # a fallback: seeded by the target mesh
        r_seed = seeded(p.seed, _FALLBACK_R, src.id, res.target_mesh)
        replan_seed = seeded(p.seed, _FALLBACK_REPLAN, src.id, res.target_mesh)
        on = int(target.labels[grasp.c1.face])
    else:
        tseg_id = record.target_segment_id
        r_seed = seeded(p.seed, _TRANSFER_R, src.id, tseg_id)
        replan_seed = seeded(p.seed, _REPLAN, src.id, tseg_id)
        on = res.target_segment
    r = float(
        grasp_robustness(
            surface,
            [grasp],
            p.gripper,
            p.robustness,
            seed=r_seed,
            watertight=transferer.watertight(int(res.target_mesh)),
        )[0]
    )
    if replan:
        rp = replan_grasp(
            surface,
            grasp,
            p.gripper,
            np.flatnonzero(target.labels == on),
            p.replan,
            p.robustness,
            seed=replan_seed,
        )
        if rp.improved:
            grasp, r = rp.grasp, float(rp.robustness_after)
            out.replanned += 1
    confidence = float(CONFIDENCE.score_results([res])[0])
    return dataclasses.replace(record, grasp=grasp, robustness=r, confidence=confidence)


#: Target meshes from which a propagation's transfers are split between forks of the
#: job's process (:func:`_compute_shared`), with local fan-out of 2 or more processes.
FORK_MIN_TARGETS = 8

# What the forks of _compute_shared compute: inherited by fork, never pickled.
_FORKED: tuple | None = None


def _shares(
    plan: _Plan, settings: Settings | None, target_mesh_id: int | None
) -> list[frozenset[int]] | None:
    """The target meshes split between the local fan-out's processes (``SEGXFER_N_JOBS``,
    at most one share per target), or None: fan-out on a cluster, one process, fewer
    than :data:`FORK_MIN_TARGETS` targets, or no ``fork`` on this platform."""
    settings = settings if settings is not None else Settings()
    n = int(settings.n_jobs) if settings.n_jobs > 0 else (os.cpu_count() or 1)
    targets = sorted(m for m in plan.meshes if target_mesh_id in (None, m))
    if (
        settings.dask_scheduler.strip()
        or n < 2
        or len(targets) < FORK_MIN_TARGETS
        or "fork" not in multiprocessing.get_all_start_methods()
    ):
        return None
    return [frozenset(targets[k::n]) for k in range(n)]


def _compute_share(index: int) -> tuple[_Outcome, list, dict]:
    """In a fork: :func:`_compute` of share ``index`` of :data:`_FORKED`; its outcome
    without the transferer, its segment pairs, and the alignments to store."""
    compute, shares, factory = _FORKED
    factory.kw["bind"].dispose(close=False)  # the parent's pooled connections stay its own
    out = compute(_noop, (0.0, 1.0), share=shares[index], primary=False)
    pairs: list = []
    alignments: dict = {}
    if out.aligned is not None:
        transferer, pairs, _ = out.aligned
        cached = transferer.alignments
        wanted = [*pairs, *transferer.support_pairs(pairs), *out.mesh_pairs]
        alignments = {k: cached[k] for k in wanted if k in cached}
        out.aligned = None
    return out, pairs, alignments


def _compute_shared(
    plan: _Plan,
    replan: bool,
    settings: Settings | None,
    target_mesh_id: int | None,
    progress: Progress,
    span: tuple[float, float],
    factory: sessionmaker[Session],
) -> _Outcome:
    """:func:`_compute`, its target meshes split between forks of this process.

    A transfer onto a mesh depends only on that mesh (its seeds on ids; step b' on
    what step b did on the same mesh), so each share of the targets (:func:`_shares`)
    is computed in a process of its own with the same results: this process does the
    first share (with the progress, and the sources' own results), forks of it (the
    geometry inherited, nothing to load or import) the others, each registering
    serially what its share needs that is not stored, and the outcomes are merged.
    One more core and a larger share of a loaded machine for a propagation's fixed
    per-mesh costs (the ray scenes, the meshes' caches, the rays).
    ``alignments_reused``/``computed`` add up the shares' counts (a route pair that
    two shares need is counted by each). The forks are in the job's process group.
    """
    global _FORKED
    shares = _shares(plan, settings, target_mesh_id)
    if shares is None:
        return _compute(plan, replan, settings, target_mesh_id, progress, span, factory=factory)
    serial = (settings if settings is not None else Settings()).model_copy(update={"n_jobs": 1})
    compute = functools.partial(_compute, plan, replan, serial, target_mesh_id, factory=factory)
    _FORKED = (compute, shares, factory)
    try:
        with multiprocessing.get_context("fork").Pool(len(shares) - 1) as pool:
            others = pool.map_async(_compute_share, range(1, len(shares)))
            out = compute(progress, span, share=shares[0])
            results = others.get()
    finally:
        _FORKED = None
    assert out.aligned is not None  # _compute always leaves its transferer
    transferer, pairs, segment_ids = out.aligned
    pairs = list(pairs)
    for share, share_pairs, alignments in results:
        out.records += share.records
        out.unattempted.update(share.unattempted)
        out.untransferable |= share.untransferable
        out.existing += share.existing
        out.replanned += share.replanned
        out.reused_alignments += share.reused_alignments
        out.computed_alignments += share.computed_alignments
        out.reused_mesh_alignments += share.reused_mesh_alignments
        out.computed_mesh_alignments += share.computed_mesh_alignments
        out.mesh_pairs += share.mesh_pairs
        pairs += share_pairs
        have = transferer.alignments.keys()
        for (source, target), alignment in alignments.items():
            if (source, target) not in have:
                transferer.set_alignment(source, target, alignment)
    out.aligned = (transferer, pairs, segment_ids)
    log.info(
        "category %d: transfers computed in %d processes (%s target meshes)",
        plan.category_id,
        len(shares),
        "/".join(str(len(s)) for s in shares),
    )
    return out


def _fallbacks(
    plan: _Plan,
    transferer: GraspTransferer,
    results: Sequence[tuple[_Source, TransferResult]],
    allowed: set[int] | None,
    n_jobs: int,
    settings: Settings | None = None,
    outcome: _Outcome | None = None,
    factory: sessionmaker[Session] | None = None,
) -> list[tuple[_Source, TransferResult]]:
    """Step b': the fallback transfers of each source onto the meshes it has no grasp on.

    A mesh counts as served when a stored transfer or one of ``results`` put a
    working grasp of the source on it. ``"nearest"`` first tries the mesh's segment
    nearest the source segment in D2, unless it was tried (by a stored row or in
    ``results``); then every mesh still not served, without a stored whole-mesh row
    (idempotence), gets the whole-mesh transfer, its alignments read from
    ``mesh_alignments`` when stored (with ``factory``), the others computed with
    ``n_jobs`` workers (serially when they are few: :func:`~segxferd.workers.fanout.workers_for`).
    ``outcome`` gets the whole-mesh pairs (stored with the results) and how many were
    reused and computed.
    """
    served = set(plan.served)
    tried: set[tuple[int, int, int]] = set()  # (source id, mesh id, segment index)
    for src, res in results:
        tried.add((src.id, int(res.target_mesh), int(res.target_segment)))
        if res.ok:
            served.add((src.id, int(res.target_mesh)))
    index_of = {
        (mesh_id, int(sid)): i
        for mesh_id, m in plan.meshes.items()
        for i, sid in enumerate(m.segment_ids)
        if sid >= 0
    }
    for source_id, mesh_id, segment_id, method in plan.existing:
        if method == METHOD and segment_id is not None and (mesh_id, segment_id) in index_of:
            tried.add((source_id, mesh_id, index_of[(mesh_id, segment_id)]))

    def unserved(src: _Source) -> list[int]:
        if src.mesh_id not in plan.meshes:
            return []  # an unsegmented source mesh: it is not in the transferer
        return [
            mesh_id
            for mesh_id in plan.meshes
            if mesh_id != src.mesh_id
            and (allowed is None or mesh_id in allowed)
            and (src.id, mesh_id) not in served
        ]

    out: list[tuple[_Source, TransferResult]] = []
    if plan.params.fallback == "nearest":
        near: dict[tuple[int, int, int, int], list[_Source]] = {}
        for src in plan.sources:
            if src.segment_index is None:
                continue
            for mesh_id in unserved(src):
                seg = transferer.nearest_segment(src.mesh_id, src.segment_index, mesh_id)
                # Only a segment not tried yet: a failed nearest segment is the right
                # part, and any other would be another part.
                if (
                    seg is not None
                    and (src.id, mesh_id, seg) not in tried
                    and plan.meshes[mesh_id].segment_ids[seg] >= 0
                ):
                    near.setdefault((src.mesh_id, src.segment_index, mesh_id, seg), []).append(src)
        if near:
            _nearest_alignments(plan, transferer, near, outcome, factory)
        for (mesh_id, segment, target, seg), members in near.items():
            by_identity = {id(s.grasp): s for s in members}
            for res in transferer.transfer(
                [s.grasp for s in members],
                mesh_id,
                method=METHOD,
                targets=[(target, seg)],
                source_segment=segment,
            ):
                src = by_identity[id(res.source_grasp)]
                if res.target_mesh is None:  # off its own segment: no target row
                    if outcome is not None:
                        outcome.untransferable.add((res.reason or "unknown", src.id))
                    continue
                out.append((src, dataclasses.replace(res, fallback="nearest")))
                if res.ok:
                    served.add((src.id, target))

    groups: dict[tuple[int, tuple[int, ...]], list[_Source]] = {}
    for src in plan.sources:
        targets = tuple(
            m for m in unserved(src) if (src.id, m, None, FALLBACK_METHOD) not in plan.existing
        )
        if targets:
            groups.setdefault((src.mesh_id, targets), []).append(src)
    pairs = [((m, None), (t, None)) for (m, targets) in groups for t in targets]
    reused = 0
    if factory is not None and pairs:
        with factory() as session:  # a short read, like the segment pairs'
            reused = load_mesh_alignments(session, transferer, pairs)
    missing = len(set(pairs) - transferer.alignments.keys())
    computed = transferer.prefetch(pairs, n_jobs=workers_for(settings, n_jobs, missing))
    if outcome is not None:
        outcome.mesh_pairs = pairs
        outcome.reused_mesh_alignments = reused
        outcome.computed_mesh_alignments = computed
    for (mesh_id, targets), members in groups.items():
        by_identity = {id(s.grasp): s for s in members}
        for res in transferer.transfer(
            [s.grasp for s in members],
            mesh_id,
            method=FALLBACK_METHOD,
            targets=[(t, None) for t in targets],
        ):
            out.append(
                (by_identity[id(res.source_grasp)], dataclasses.replace(res, fallback="full"))
            )
    if out:
        log.info(
            "category %d: %d fallback transfers (%s), %d served",
            plan.category_id,
            len(out),
            plan.params.fallback,
            sum(res.ok for _, res in out),
        )
    return out


def _nearest_alignments(
    plan: _Plan,
    transferer: GraspTransferer,
    near: dict[tuple[int, int, int, int], list[_Source]],
    outcome: _Outcome | None,
    factory: sessionmaker[Session] | None,
) -> None:
    """The ``"nearest"`` fallback's segment pairs: read the stored ones into
    ``transferer`` (an earlier grasp's propagation stored them with its segment
    pairs), so that only new ones are registered, and count both in ``outcome``."""
    cached = transferer.alignments.keys()
    pairs = [((m, s), (t, g)) for m, s, t, g in near if ((m, s), (t, g)) not in cached]
    reused = 0
    if factory is not None and pairs:
        with factory() as session:  # a short read, like the other pairs'
            reused = load_alignments(session, transferer, pairs, segment_id_map(plan.meshes))
    if outcome is not None:
        outcome.reused_alignments += reused
        outcome.computed_alignments += len(pairs) - reused


# --------------------------------------------------------------------------- propagate


def propagate(
    factory: sessionmaker[Session],
    grasp_ids: Sequence[int],
    replan: bool = False,
    settings: Settings | None = None,
    progress: Progress | None = None,
    *,
    target_mesh_id: int | None = None,
    category_id: int | None = None,
) -> dict[str, Any]:
    """Propagate original grasps (steps a–e of the module notes); the job's work.

    Parameters
    ----------
    factory : sessionmaker
        Reads run in one short session, the geometry in none, the writes in one
        transaction.
    grasp_ids : sequence of int
        Original grasps (not ``transferred``), of any categories (each must be ready).
    replan : bool
        Re-plan every successful transfer locally.
    settings : Settings, optional
        Fan-out configuration (:func:`segxferd.workers.fanout.fanout`); default from
        the environment.
    progress : callable, optional
        ``progress(fraction, message)``; may raise to stop (a job's cancellation).
    target_mesh_id : int, optional
        Transfer only onto this mesh's segments (the ``add_mesh`` job).
    category_id : int, optional
        When given, the grasps must all be of this category.

    Returns
    -------
    dict
        ``{"grasps", "transfers", "succeeded", "failed_by_reason", "existing",
        "replanned"}``: ``transfers`` counts the rows added by this run (attempts),
        ``succeeded`` the transferred grasps added, ``failed_by_reason`` the failed
        attempts by reason (plus grasps that could not be attempted: ``no_segment``,
        ``no_cluster``), ``existing`` the attempts skipped because already stored.

    Raises
    ------
    PermanentJobError
        Unknown or transferred grasps, a failed category, bad category parameters.
    CategoryNotReadyError
        A category is still pending or processing (a retry may succeed).
    """
    progress = progress or _noop
    progress(0.0, f"propagating {len(grasp_ids)} grasps")
    with factory() as session:
        plans = _load(session, grasp_ids, target_mesh_id, category_id)
    outcomes = []
    share = 0.9 / max(len(plans), 1)
    for k, plan in enumerate(plans):
        span = (0.02 + k * share, 0.02 + (k + 1) * share)
        outcomes.append(
            _compute_shared(plan, replan, settings, target_mesh_id, progress, span, factory)
        )
    progress(0.95, "writing results")

    with session_scope(factory) as session:
        transfers, grasps = _write(session, outcomes)
        for outcome in outcomes:
            if outcome.aligned is not None:
                transferer, pairs, segment_ids = outcome.aligned
                # The pairs, and the registrations their composed maps went through.
                only = list(pairs) + transferer.support_pairs(pairs)
                store_alignments(session, transferer, segment_ids, only=only)
                store_mesh_alignments(session, transferer, outcome.mesh_pairs)
    failed = Counter()
    for outcome in outcomes:
        failed.update(outcome.unattempted)
        failed.update(reason for reason, _ in outcome.untransferable)
    failed.update(t.reason for t in transfers if t.reason is not None)
    result = {
        "grasps": sum(len(p.sources) for p in plans),
        "transfers": len(transfers),
        "succeeded": len(grasps),
        "failed_by_reason": dict(sorted(failed.items())),
        "existing": sum(o.existing for o in outcomes),
        "replanned": sum(o.replanned for o in outcomes),
        "alignments_reused": sum(o.reused_alignments for o in outcomes),
        "alignments_computed": sum(o.computed_alignments for o in outcomes),
        "mesh_alignments_reused": sum(o.reused_mesh_alignments for o in outcomes),
        "mesh_alignments_computed": sum(o.computed_mesh_alignments for o in outcomes),
    }
    log.info("propagated grasps %s: %s", list(grasp_ids)[:10], result)
    return result


def _write(session: Session, outcomes: Sequence[_Outcome]) -> tuple[list, list]:
    """Step e, in the caller's transaction."""
    for outcome in outcomes:
        for grasp_id, r in outcome.robustness.items():
            session.execute(
                update(Grasp)
                .where(Grasp.id == grasp_id, Grasp.robustness.is_(None))
                .values(robustness=r),
                execution_options={"synchronize_session": False},
            )
        for grasp_id, segment_id in outcome.segments.items():
            session.execute(
                update(Grasp).where(Grasp.id == grasp_id).values(segment_id=segment_id),
                execution_options={"synchronize_session": False},
            )
    records = [r for o in outcomes for r in o.records]
    transfers, grasps = write_transfers(session, records)
    if grasps:
        inherit_labels(session, [g.id for g in grasps])
    return transfers, grasps
