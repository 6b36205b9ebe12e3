"""Job handlers: one function per job kind, bound to a session factory by
:func:`make_handlers` for :class:`~segxferd.workers.queue.Worker`.

Handlers are idempotent (jobs are delivered at least once): each replaces its own
previous output in one transaction, so a re-run leaves the same rows, not more, and a
failure leaves nothing partial. Geometry runs outside any database transaction; only
the final write holds one.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

import numpy as np
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.clustering import SegmentClusters, cluster_segments, segment_vectors
from segxfer.segmentation import CategorySegmentation, SegmentationParams
from segxfer.segmentation import segment_category as _segment_meshes
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.jobs import enqueue
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Cluster,
    ClusterModel,
    Grasp,
    GraspKind,
    Mesh,
    Segment,
    Segmentation,
    Transfer,
)
from segxferd.store.repo import CategoryNotFoundError, get_category, load_category_meshes
from segxferd.workers.add_mesh import add_mesh
from segxferd.workers.align import align_category
from segxferd.workers.fanout import fanout
from segxferd.workers.propagate import propagate_grasps
from segxferd.workers.queue import JobContext, PermanentJobError
from segxferd.workers.sample import sample_grasps

__all__ = ["make_handlers", "segment_category"]

log = logging.getLogger(__name__)

#: Share of the progress bar for the per-mesh candidate step (the slow part).
_CANDIDATES_SHARE = 0.8


def make_handlers(
    factory: sessionmaker[Session], *, settings: Settings | None = None
) -> dict[str, Callable[[JobContext], Any]]:
    """Every job kind's handler, bound to ``factory`` (and ``settings``, for fan-out).

    ``segment_category``, ``propagate_grasps`` (:mod:`segxferd.workers.propagate`),
    ``sample_grasps`` (:mod:`segxferd.workers.sample`), ``add_mesh``
    (:mod:`segxferd.workers.add_mesh`) and ``align_category``
    (:mod:`segxferd.workers.align`, queued by ``segment_category``). ``settings`` default: from the environment,
    read when a job fans out.
    """
    return {
        "segment_category": partial(segment_category, factory=factory, settings=settings),
        "propagate_grasps": partial(propagate_grasps, factory=factory, settings=settings),
        "sample_grasps": partial(sample_grasps, factory=factory, settings=settings),
        "add_mesh": partial(add_mesh, factory=factory, settings=settings),
        "align_category": partial(align_category, factory=factory, settings=settings),
    }


def segment_category(
    ctx: JobContext, factory: sessionmaker[Session], settings: Settings | None = None
) -> dict[str, int]:
    """Segment and cluster every mesh of a category (payload ``{"category_id": int}``,
    optionally ``"force": true``).

    Runs :func:`segxfer.segmentation.segment_category` (parameters from
    ``category.params["segmentation"]``, seed ``category.params["seed"]``, default 0;
    per-mesh candidates fanned out with :func:`segxferd.workers.fanout.fanout`) and
    :func:`segxfer.clustering.cluster_segments` (keyword overrides from
    ``category.params["clustering"]``), then, in one transaction, replaces the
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
        The category does not exist (the message names the id), the payload is
        bad or the category has no meshes: failed at once, not retried.
    ValueError
        The category's meshes changed while it ran (retried: the rerun recomputes).
    """
    category_id = _category_id(ctx.payload)
    force = bool(ctx.payload.get("force", False))
    try:
        return _segment_category(ctx, factory, settings, category_id, force)
    except PermanentJobError as exc:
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


def _stored_counts(session: Session, category_id: int, mesh_ids: list[int]) -> dict | None:
    """The stored result's counts when every mesh is segmented and clustered, else None."""
    n_seg = session.scalar(
        select(func.count(Segmentation.id)).where(Segmentation.mesh_id.in_(mesh_ids))
    )
    model = session.scalars(
        select(ClusterModel).where(ClusterModel.category_id == category_id)
    ).one_or_none()
    if n_seg != len(mesh_ids) or model is None:
        return None
    n_segments = session.scalar(
        select(func.count(Segment.id))
        .join(Segmentation, Segmentation.id == Segment.segmentation_id)
        .where(Segmentation.mesh_id.in_(mesh_ids))
    )
    return {"meshes": len(mesh_ids), "segments": int(n_segments), "clusters": model.n_components}


def _segment_category(
    ctx: JobContext,
    factory: sessionmaker[Session],
    settings: Settings | None,
    category_id: int,
    force: bool,
) -> dict[str, int]:
    # Read, then release the connection: the geometry below holds no transaction.
    with session_scope(factory) as session:
        try:
            category = get_category(session, category_id)
        except CategoryNotFoundError as exc:
            raise PermanentJobError(str(exc)) from exc
        params: dict[str, Any] = dict(category.params or {})
        rows = load_category_meshes(session, category_id)
        mesh_ids = [m.id for m in rows]
        arrays = [(m.vertices, m.faces) for m in rows]
        if not arrays:
            raise PermanentJobError(f"category {category_id} has no meshes to segment")
        if category.status == CategoryStatus.READY and not force:
            stored = _stored_counts(session, category_id, mesh_ids)
            if stored is not None:
                log.info("category %d already segmented; nothing to do", category_id)
                return {**stored, "unchanged": True}
        category.status = CategoryStatus.PROCESSING
        category.error = None

    seg_params = SegmentationParams(**params.get("segmentation", {}))
    seed = int(params.get("seed", 0))
    cluster_kwargs = dict(params.get("clustering", {}))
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
            _delete_transferred(session, mesh_ids)
        _replace_results(
            session,
            category_id,
            mesh_ids,
            seg,
            clusters,
            seg_params={"segmentation": seg_params.as_dict(), "seed": seed},
            cluster_params={"seed": seed, **cluster_kwargs},
        )
        # Register the same-cluster segment pairs ahead of the first grasp.
        enqueue(session, "align_category", {"category_id": category_id})
    result = {"meshes": n, "segments": len(X), "clusters": clusters.n_clusters}
    log.info("category %d segmented: %s", category_id, result)
    return result


def _delete_transferred(session: Session, mesh_ids: list[int]) -> None:
    """Delete the transferred grasps on these meshes (children first: parent FKs)."""
    while True:
        leaves = select(Grasp.id).where(
            Grasp.mesh_id.in_(mesh_ids),
            Grasp.kind == GraspKind.TRANSFERRED,
            ~Grasp.id.in_(select(Grasp.parent_id).where(Grasp.parent_id.is_not(None))),
        )
        ids = list(session.scalars(leaves))
        if not ids:
            return
        session.execute(delete(Transfer).where(Transfer.result_grasp_id.in_(ids)))
        session.execute(
            delete(Grasp).where(Grasp.id.in_(ids)), execution_options={"synchronize_session": False}
        )


def _category_id(payload: Mapping[str, Any]) -> int:
    value = payload.get("category_id")
    if isinstance(value, bool) or not isinstance(value, int):
        raise PermanentJobError(f"payload needs an integer 'category_id', got {value!r}")
    return value


def _replace_results(
    session: Session,
    category_id: int,
    mesh_ids: list[int],
    seg: CategorySegmentation,
    clusters: SegmentClusters,
    seg_params: dict[str, Any],
    cluster_params: dict[str, Any],
) -> None:
    """Delete the category's previous results and write the new ones (caller's txn).

    Each segmentation row also keeps what a later mesh is segmented against
    (:meth:`segxfer.segmentation.CategorySegmentation.reference`): ``candidates`` =
    ``{"d2": (c, 3, b), "eigenvalues": (c, 3), "concavity": (c,)}`` float64 of its
    mesh, and the category's ``eta_r`` and ``sigma_d``. A NaN ``sigma_d`` (a category
    of one mesh) is stored as NULL on every backend (SQLite cannot hold NaN).
    """
    # Lock the category row (Postgres) so concurrent runs of this job serialise here.
    category = session.scalars(
        select(Category).where(Category.id == category_id).with_for_update()
    ).one_or_none()
    if category is None:
        raise CategoryNotFoundError(category_id)
    current = list(
        session.scalars(select(Mesh.id).where(Mesh.category_id == category_id).order_by(Mesh.id))
    )
    if current != mesh_ids:
        raise ValueError(
            f"category {category_id}: meshes changed while segmenting "
            f"({len(mesh_ids)} then {len(current)}); run the job again"
        )

    # Previous results. Segments go with their segmentations (ON DELETE CASCADE);
    # grasps keep their rows with segment_id NULL (ON DELETE SET NULL).
    no_sync = {"synchronize_session": False}
    session.execute(
        delete(Segmentation).where(Segmentation.mesh_id.in_(mesh_ids)), execution_options=no_sync
    )
    session.execute(
        delete(Cluster).where(Cluster.category_id == category_id), execution_options=no_sync
    )
    session.execute(
        delete(ClusterModel).where(ClusterModel.category_id == category_id),
        execution_options=no_sync,
    )

    reference = seg.reference()
    sigma_d = reference.sigma_d if np.isfinite(reference.sigma_d) else None
    cluster_rows = [Cluster(category_id=category_id, index=i) for i in range(clusters.n_clusters)]
    session.add_all(cluster_rows)
    row = 0
    for i, (mesh_id, mesh_seg) in enumerate(zip(mesh_ids, seg.meshes, strict=True)):
        segments = []
        for j, s in enumerate(mesh_seg.segments):
            segments.append(
                Segment(
                    index=j,
                    area=s.area,
                    perimeter=s.perimeter,
                    cut_cost=s.cut_cost,
                    eigenvalues=np.asarray(s.eigenvalues, dtype=np.float64),
                    descriptor=np.asarray(s.descriptor, dtype=np.float64),
                    cluster=cluster_rows[int(clusters.labels[row])],
                )
            )
            row += 1
        session.add(
            Segmentation(
                mesh_id=mesh_id,
                labels=np.asarray(mesh_seg.labels, dtype=np.int64),
                params=seg_params,
                segments=segments,
                candidates=reference.mesh_arrays(i),
                eta_r=reference.eta_r,
                sigma_d=sigma_d,
            )
        )
    session.add(
        ClusterModel(
            category_id=category_id,
            n_components=clusters.n_clusters,
            arrays=clusters.to_arrays(),
            params={
                **cluster_params,
                "covariance_type": clusters.covariance_type,
                "transform": clusters.transform,
                "reg_covar": clusters.reg_covar,
                "converged": clusters.converged,
            },
        )
    )
    category.status = CategoryStatus.READY
    session.flush()
