"""The ``segment_category`` job: segment and cluster every mesh of a category.

Runs :func:`segxfer.segmentation.segment_category` on the category's meshes (per-mesh
candidates fanned out with :func:`segxferd.workers.fanout.fanout`) and
:func:`segxfer.clustering.cluster_segments`, with the category's parameters
(:func:`segxferd.store.params.category_params`), and replaces the stored results
(:func:`segxferd.store.segmentations.replace_category_results`) in one transaction;
then queues ``align_category``.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxfer.clustering import cluster_segments, segment_vectors
from segxfer.segmentation import segment_category as _segment_meshes
from segxferd.errors import ServiceError
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.jobs import AlignCategory, SegmentCategory, enqueue
from segxferd.store.models import Category, CategoryStatus
from segxferd.store.params import category_params
from segxferd.store.repo import get_category, load_category_meshes, mesh_size_warnings
from segxferd.store.segmentations import (
    delete_transferred_grasps,
    replace_category_results,
    restore_cluster_labels,
    stored_counts,
)
from segxferd.workers.fanout import fanout
from segxferd.workers.queue import JobContext, PermanentJobError

__all__ = ["segment_category"]

log = logging.getLogger(__name__)

#: Share of the progress bar for the per-mesh candidate step (the slow part).
_CANDIDATES_SHARE = 0.8


def segment_category(
    ctx: JobContext,
    payload: SegmentCategory,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """Segment and cluster every mesh of the category ``payload.category_id``.

    Runs :func:`segxfer.segmentation.segment_category` (the category's
    ``segmentation`` parameters and ``seed``; per-mesh candidates fanned out with
    :func:`segxferd.workers.fanout.fanout`) and
    :func:`segxfer.clustering.cluster_segments` (its ``clustering`` keywords), then, in one transaction, replaces the
    category's segmentations, segments, clusters and cluster model and sets its status
    to ``ready``. The category is ``processing`` while it runs and ``failed`` (with
    ``error``) when the job fails for good.

    Idempotent: when the category is already ``ready`` with a segmentation of every
    one of its meshes, a re-delivered job returns the stored counts and writes
    nothing (replacing the segments would drop the transfers and cluster labels that
    refer to them). ``force`` re-segments anyway and then also deletes the category's
    transferred grasps, whose transfers went with the old segments.

    Returns ``{"meshes": n, "segments": total, "clusters": g}`` (plus ``"unchanged":
    true`` when nothing was rewritten).

    Raises
    ------
    PermanentJobError
        The category does not exist (the message names the id), has invalid
        parameters or has no meshes: failed at once, not retried.
    ValueError
        The category's meshes changed while it ran (retried: the rerun recomputes).
    """
    category_id = payload.category_id
    try:
        return _segment_category(ctx, factory, settings, payload)
    except (PermanentJobError, ServiceError) as exc:  # both fail the job for good
        _mark_failed(factory, category_id, str(exc))
        raise
    except Exception as exc:
        if ctx.attempt >= ctx.max_attempts:
            _mark_failed(factory, category_id, f"{type(exc).__name__}: {exc}")
        raise


def _mark_failed(factory: sessionmaker[Session], category_id: int, error: str) -> None:
    with session_scope(factory) as session:
        category = session.get(Category, category_id)
        if category is not None:
            category.status = CategoryStatus.FAILED
            category.error = error


def _segment_category(
    ctx: JobContext,
    factory: sessionmaker[Session],
    settings: Settings | None,
    payload: SegmentCategory,
) -> dict[str, Any]:
    category_id, force = payload.category_id, payload.force
    # Read, then release the connection: the geometry below holds no transaction.
    with session_scope(factory) as session:
        category = get_category(session, category_id)
        params = category_params(category.params)
        rows = load_category_meshes(session, category_id)
        mesh_ids = [m.id for m in rows]
        arrays = [(m.vertices, m.faces) for m in rows]
        if not arrays:
            raise PermanentJobError(f"category {category_id} has no meshes to segment")
        warnings = mesh_size_warnings(rows)
        if category.status == CategoryStatus.READY and not force:
            stored = stored_counts(session, category_id, mesh_ids)
            if stored is not None:
                log.info("category %d already segmented; nothing to do", category_id)
                return {**stored, "warnings": warnings, "unchanged": True}
        category.status = CategoryStatus.PROCESSING
        category.error = None

    seg_params, seed = params.segmentation, params.seed
    cluster_kwargs = dict(params.clustering)
    n = len(arrays)
    done = 0

    def on_mesh(count: int) -> None:
        nonlocal done
        done += count
        ctx.progress(_CANDIDATES_SHARE * done / n, f"segment candidates: {done}/{n} meshes")

    ctx.progress(0.0, f"segmenting {n} meshes")
    with fanout(settings) as n_jobs:
        seg = _segment_meshes(arrays, seg_params, seed=seed, n_jobs=n_jobs, progress=on_mesh)
    ctx.progress(_CANDIDATES_SHARE + 0.05, "clustering segments")
    X, mesh_index, _ = segment_vectors(seg)
    clusters = cluster_segments(X, mesh_index=mesh_index, seed=seed, **cluster_kwargs)
    ctx.progress(0.95, "writing results")  # also: stop here if cancelled or lease lost

    with session_scope(factory) as session:
        if force:
            delete_transferred_grasps(session, mesh_ids)
        replace_category_results(
            session,
            category_id,
            mesh_ids,
            seg,
            clusters,
            seg_params={"segmentation": seg_params.as_dict(), "seed": seed},
            cluster_params={"seed": seed, **cluster_kwargs},
        )
        restored = _restore_labels(session, payload)
        # Register the same-cluster segment pairs ahead of the first grasp.
        enqueue(session, AlignCategory(category_id=category_id))
    result: dict[str, Any] = {
        "meshes": n,
        "segments": len(X),
        "clusters": clusters.n_clusters,
        "warnings": warnings,
    }
    if payload.restore_labels:
        result["cluster_labels_restored"] = restored
        result["cluster_labels_not_restored"] = len(payload.restore_labels) - restored
    log.info("category %d segmented: %s", category_id, result)
    return result


def _restore_labels(session: Session, payload: SegmentCategory) -> int:
    """The payload's affordance labels back on their clusters, when the segmentation
    reproduced the exported one (:func:`~segxferd.store.segmentations.restore_cluster_labels`)."""
    if not payload.restore_labels:
        return 0
    restored, why_not = restore_cluster_labels(
        session,
        payload.category_id,
        {m.mesh_id: m.clusters for m in payload.expected_clusters},
        [(lab.cluster_index, lab.name) for lab in payload.restore_labels],
    )
    if why_not is not None:
        log.warning(
            "category %d: %d affordance labels not restored, the segmentation differs "
            "from the exported one (%s)",
            payload.category_id,
            len(payload.restore_labels),
            why_not,
        )
    return restored
