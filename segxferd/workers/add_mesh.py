"""The ``add_mesh`` job: a mesh uploaded to an already processed category.

Payload :class:`~segxferd.store.jobs.AddMesh` (``mesh_id``, ``replan``; ``category_id``,
as the API sends, checked against the mesh's). The category
must be ``ready`` — segmented and clustered by a ``segment_category`` job
(:func:`segxferd.store.workflows.ensure_ready`: retried while it is pending or
processing, failed for good when its segmentation failed; the API queues
``segment_category`` instead for a category that is not ready).

a. Segment the mesh against the category
   (:func:`segxfer.segmentation.segment_mesh_against`, the category's stored
   candidates from :func:`segxferd.store.repo.load_category_reference`, with the
   segmentation parameters and seed the category was segmented with), on the mesh's
   stored (file-unit) coordinates as ``segment_category`` does;
b. classify its segments with the category's stored mixture
   (:meth:`segxfer.clustering.SegmentClusters.predict` on their 384-float D2
   descriptors, no refit), and write the ``Segmentation`` (with its own candidates'
   ``d2``/``eigenvalues``/``concavity`` and the category's ``eta_r``/``sigma_d``, so
   it can serve as a reference later) and its ``Segment`` rows in one transaction.
   Original grasps already on the mesh get their segment. A mesh that already has a
   segmentation (a re-run) keeps it;
b'. with ``params.transfer.alignment_pairs = "representatives"`` (the default),
   register the mesh's segments to and from the representatives of their clusters
   only (:meth:`segxfer.transfer.GraspTransferer.registration_pairs`; the
   representatives chosen when the category was aligned, or now if it was not) and
   store them: propagation composes every other pair through them;
c. transfer every original grasp of the category's other meshes whose segment's
   cluster matches a segment of this mesh onto this mesh's segments (only), and the
   original grasps on this mesh to every matching segment of the category, with
   :func:`segxferd.workers.propagate.propagate` (idempotent, labels inherited).

Returns ``{"mesh_id", "segmented", "segments", "clusters", "registered",
"propagation"}``: ``segmented`` false when the segmentation existed already,
``clusters`` the cluster index of each segment, ``registered`` the alignments step b'
computed, ``propagation`` the counts of step c (None when nothing matched).
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import Any

import numpy as np
from sqlalchemy import or_, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.clustering import SegmentClusters
from segxfer.errors import ParameterError
from segxfer.segmentation import segment_mesh_against
from segxfer.selection import CategoryReference
from segxfer.transfer import TransferMesh
from segxferd.settings import Settings
from segxferd.store.alignments import (
    apply_representatives,
    choose_representatives,
    load_alignments,
    store_alignments,
)
from segxferd.store.db import session_scope
from segxferd.store.jobs import AddMesh
from segxferd.store.models import (
    Cluster,
    ClusterModel,
    Grasp,
    GraspKind,
    Mesh,
    Segment,
    Segmentation,
)
from segxferd.store.params import CategoryParams, params_of, segmentation_used
from segxferd.store.repo import (
    get_mesh,
    load_category_reference,
    mesh_size_warnings,
)
from segxferd.store.segmentations import (
    load_mesh_data,
    segment_id_map,
    segments_by_mesh,
    write_mesh_segmentation,
)
from segxferd.store.workflows import ensure_ready
from segxferd.workers.fanout import fanout
from segxferd.workers.propagate import propagate
from segxferd.workers.queue import JobContext, PermanentJobError

__all__ = ["add_mesh"]

log = logging.getLogger(__name__)


def add_mesh(
    ctx: JobContext,
    payload: AddMesh,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """The ``add_mesh`` handler (see the module notes).

    Raises
    ------
    PermanentJobError
        Unknown mesh (or not of the payload's category), a category whose segmentation
        failed, no stored candidates or mixture to classify against, bad segmentation
        parameters.
    CategoryNotReadyError
        The category is pending or processing (retried: its ``segment_category`` job
        segments this mesh with the others).
    ValueError
        The category's clusters changed while the job ran (retried).
    """
    mesh_id, replan, payload_category = payload.mesh_id, payload.replan, payload.category_id
    ctx.progress(0.0, f"adding mesh {mesh_id}")

    # Read what the geometry needs; no transaction is held while it runs.
    with factory() as session:
        mesh = get_mesh(session, mesh_id)
        category = mesh.category
        if payload_category is not None and payload_category != category.id:
            raise PermanentJobError(
                f"payload category_id {payload_category} is not mesh {mesh_id}'s "
                f"category {category.id}"
            )
        ensure_ready(category, f"adding mesh {mesh_id}")
        params = params_of(category)
        warnings = mesh_size_warnings([mesh])
        category_id = category.id
        existing = session.scalar(select(Segmentation.id).where(Segmentation.mesh_id == mesh_id))
        if existing is None:
            try:
                reference, reference_ids = load_category_reference(
                    session, category_id, exclude_mesh_id=mesh_id
                )
            except ParameterError as exc:  # the stored candidates do not fit together
                raise PermanentJobError(str(exc)) from exc
            model = session.scalars(
                select(ClusterModel).where(ClusterModel.category_id == category_id)
            ).one_or_none()
            if model is None:
                raise PermanentJobError(
                    f"category {category_id} has no cluster model: run its segment_category job"
                )
            model_arrays = dict(model.arrays)
            stored = session.scalar(
                select(Segmentation.params).where(Segmentation.mesh_id == reference_ids[0])
            )
            seg_params, seed = segmentation_used(stored, params)
            vertices = np.asarray(mesh.vertices, dtype=np.float64)
            faces = np.asarray(mesh.faces, dtype=np.int64)

    segmented = existing is None
    if segmented:
        ctx.progress(0.05, f"segmenting mesh {mesh_id} against {reference.n_meshes} meshes")
        mseg = segment_mesh_against((vertices, faces), reference, seg_params, seed=seed)
        clusters = SegmentClusters.from_arrays(model_arrays)
        X = np.stack([np.asarray(s.descriptor, dtype=np.float64) for s in mseg.segments])
        # One mesh: the category's per-mesh caps apply to its segments.
        predicted = clusters.predict(X, mesh_index=np.zeros(len(X), dtype=np.int64))
        candidates = CategoryReference(
            d2=[mseg.candidates.d2],
            eigenvalues=[mseg.candidates.eigenvalues],
            concavity=[mseg.concavity],
            eta_r=reference.eta_r,
            sigma_d=reference.sigma_d,
        ).mesh_arrays(0)
        ctx.progress(0.4, f"writing the segmentation of mesh {mesh_id}")
        with session_scope(factory) as session:
            write_mesh_segmentation(
                session,
                mesh_id,
                category_id,
                mseg,
                predicted,
                candidates,
                reference,
                params={
                    "segmentation": seg_params.as_dict(),
                    "seed": seed,
                    "reference_mesh_ids": list(reference_ids),
                },
            )

    registered = 0
    if params.alignment_pairs == "representatives":
        ctx.progress(0.42, f"registering mesh {mesh_id} to the representatives")
        registered = _register_to_representatives(factory, category_id, mesh_id, params, settings)

    # (c) the category's grasps onto this mesh, and this mesh's grasps onto the category.
    with factory() as session:
        segs = session.execute(
            select(Segment.index, Segment.cluster_id)
            .join(Segmentation, Segmentation.id == Segment.segmentation_id)
            .where(Segmentation.mesh_id == mesh_id)
            .order_by(Segment.index)
        ).all()
        cluster_ids = {c for _, c in segs if c is not None}
        cluster_index = dict(
            session.execute(
                select(Cluster.id, Cluster.index).where(Cluster.id.in_(cluster_ids))
            ).all()
        )
        originals = (
            select(Grasp.id)
            .join(Mesh, Mesh.id == Grasp.mesh_id)
            .outerjoin(Segment, Segment.id == Grasp.segment_id)
            .where(
                Mesh.category_id == category_id,
                Grasp.kind != GraspKind.TRANSFERRED,
                or_(Segment.cluster_id.in_(cluster_ids), Grasp.segment_id.is_(None)),
            )
            .order_by(Grasp.id)
        )
        onto_this = list(session.scalars(originals.where(Grasp.mesh_id != mesh_id)))
        own = list(
            session.scalars(
                select(Grasp.id)
                .where(Grasp.mesh_id == mesh_id, Grasp.kind != GraspKind.TRANSFERRED)
                .order_by(Grasp.id)
            )
        )

    propagation = None
    if cluster_ids and (onto_this or own):
        parts = []
        if onto_this:

            def first(fraction: float, message: str) -> None:
                ctx.progress(0.45 + 0.45 * fraction, message)

            parts.append(
                propagate(
                    factory, onto_this, replan, settings, progress=first, target_mesh_id=mesh_id
                )
            )
        if own:

            def second(fraction: float, message: str) -> None:
                ctx.progress(0.9 + 0.1 * fraction, message)

            parts.append(propagate(factory, own, replan, settings, progress=second))
        propagation = _merge(parts)
    result = {
        "mesh_id": mesh_id,
        "segmented": segmented,
        "segments": len(segs),
        "clusters": [cluster_index.get(c, -1) if c is not None else -1 for _, c in segs],
        "registered": registered,
        "propagation": propagation,
        "warnings": warnings,
    }
    log.info("add_mesh %d: %s", mesh_id, result)
    return result


def _register_to_representatives(
    factory: sessionmaker[Session],
    category_id: int,
    mesh_id: int,
    params: CategoryParams,
    settings: Settings | None,
) -> int:
    """Step b': register the mesh's clustered segments to and from their clusters'
    representatives and store the alignments; returns how many were computed."""
    with factory() as session:
        segments = segments_by_mesh(session, category_id)
        clusters = {c for _, _, c in segments.get(mesh_id, []) if c >= 0}
        if not clusters:
            return 0
    with session_scope(factory) as session:
        reps = choose_representatives(
            session, category_id, params.representatives, params.seed, clusters=clusters
        )
    mesh_of = {sid: m for m, segs in segments.items() for _, sid, _ in segs}
    involved = {mesh_id} | {mesh_of[s] for c in clusters for s in reps.get(c, [])}
    with factory() as session:
        meshes, _ = load_mesh_data(session, involved, segments)
    transferer = params.transferer(
        {k: TransferMesh(m.vertices, m.faces, m.labels, m.cluster_ids) for k, m in meshes.items()}
    )
    segment_ids = segment_id_map(meshes)
    apply_representatives(transferer, reps, segment_ids)
    own = [(mesh_id, i) for i, _, c in segments.get(mesh_id, []) if c >= 0]
    pairs = transferer.registration_pairs(own)
    with factory() as session:
        load_alignments(session, transferer, pairs, segment_ids)
    with fanout(settings) as n_jobs:
        computed = transferer.prefetch(pairs, n_jobs=n_jobs)
    with session_scope(factory) as session:
        store_alignments(session, transferer, segment_ids, only=pairs)
    log.info("mesh %d: %d alignments to the representatives", mesh_id, computed)
    return computed


def _merge(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Sum the counts of several :func:`propagate` results."""
    out: dict[str, Any] = {}
    failed: Counter = Counter()
    for part in parts:
        for key, value in part.items():
            if key == "failed_by_reason":
                failed.update(value)
            else:
                out[key] = out.get(key, 0) + value
    out["failed_by_reason"] = dict(sorted(failed.items()))
    return out
