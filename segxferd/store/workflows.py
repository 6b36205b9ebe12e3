"""The service's workflows: what happens after a request, decided in one place.

A route validates its request, calls one of these in its transaction and shapes the
answer; a job calls :func:`ensure_ready` before it needs the segmentation. Each
function acts in the caller's transaction (flushes, never commits), so the rows it
writes and the jobs it queues commit together or not at all.

- an upload: :func:`jobs_for_new_meshes` (``add_mesh`` per mesh in a processed
  category, else one ``segment_category``, reusing a queued or running one);
- grasps: :func:`add_grasps_with_labels` (stored, labelled, optionally propagated),
  :func:`queue_sampling`, :func:`queue_transfer`;
- readiness: :func:`ensure_ready`, one rule for the API and the jobs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from segxferd.errors import CategoryNotReadyError, TransferredGraspError
from segxferd.store.grasps import add_grasps
from segxferd.store.jobs import (
    AddMesh,
    JobKind,
    PropagateGrasps,
    SampleGrasps,
    SegmentCategory,
    enqueue,
)
from segxferd.store.labels import add_grasp_label, get_grasp
from segxferd.store.models import Category, CategoryStatus, Grasp, GraspKind, Job, JobStatus, Mesh
from segxferd.store.repo import get_category, get_mesh

__all__ = [
    "add_grasps_with_labels",
    "ensure_ready",
    "jobs_for_new_meshes",
    "pending_segment_job",
    "queue_sampling",
    "queue_transfer",
]


def ensure_ready(category: Category, doing: str) -> None:
    """Raise :class:`~segxferd.errors.CategoryNotReadyError` unless ``category`` is
    ``ready`` (segmented and clustered); ``doing`` says what needed it.

    One rule everywhere: the API answers it 409; a job meeting it on a ``pending`` or
    ``processing`` category is retried with backoff (its ``segment_category`` job is
    queued or running), on a ``failed`` one it fails for good (the message carries the
    segmentation's error).
    """
    status = CategoryStatus(category.status)
    if status == CategoryStatus.READY:
        return
    message = (
        f"{doing}: category {category.id} is {status.value}, not ready "
        "(a segment_category job must finish first)"
    )
    if status == CategoryStatus.FAILED:
        message += f"; its last one failed: {category.error}"
    raise CategoryNotReadyError(message, category_status=status.value)


def pending_segment_job(session: Session, category_id: int) -> Job | None:
    """The category's oldest queued or running ``segment_category`` job, if any (a
    running one notices meshes added meanwhile when it writes, and runs again)."""
    return session.scalars(
        select(Job)
        .where(
            Job.kind == JobKind.SEGMENT_CATEGORY,
            Job.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]),
            Job.payload["category_id"].as_integer() == category_id,
        )
        .order_by(Job.id)
    ).first()


def jobs_for_new_meshes(session: Session, category: Category, new: Sequence[Mesh]) -> list[Job]:
    """The jobs that process meshes just stored in ``category``: one ``add_mesh`` per
    mesh in a ``ready`` category, else one ``segment_category`` (a pending one reused;
    the category set ``pending``). Nothing for no new mesh."""
    if not new:
        return []
    if category.status == CategoryStatus.READY:
        return [enqueue(session, AddMesh(mesh_id=m.id, category_id=category.id)) for m in new]
    queued = pending_segment_job(session, category.id)
    if queued is not None:
        return [queued]
    category.status = CategoryStatus.PENDING
    return [enqueue(session, SegmentCategory(category_id=category.id))]


def add_grasps_with_labels(
    session: Session,
    mesh_id: int,
    specs: Sequence[dict[str, Any]],
    kind: GraspKind,
    labels: Sequence[str] = (),
    *,
    propagate: bool = False,
    replan: bool = False,
) -> tuple[list[Grasp], Job | None]:
    """Store grasps on a mesh (:func:`~segxferd.store.grasps.add_grasps`), give each
    the task ``labels``, and with ``propagate`` queue their ``propagate_grasps`` job
    (the category must be ready: checked before anything is written).

    Returns the rows (spec order) and the job (None without ``propagate``).
    """
    mesh = get_mesh(session, mesh_id)
    if propagate:
        ensure_ready(mesh.category, f"propagating grasps of mesh {mesh_id}")
    rows = add_grasps(session, mesh, list(specs), kind)
    for row in rows:
        for name in labels:
            add_grasp_label(session, row.id, name)
    job = None
    if propagate:
        job = enqueue(
            session,
            PropagateGrasps(
                grasp_ids=[r.id for r in rows], replan=replan, category_id=mesh.category_id
            ),
        )
    return rows, job


def queue_sampling(
    session: Session,
    mesh_id: int,
    n: int,
    seed: int | None = None,
    *,
    propagate: bool = True,
    replan: bool = False,
) -> Job:
    """Queue a ``sample_grasps`` job on a mesh of a ready category."""
    mesh = get_mesh(session, mesh_id)
    ensure_ready(mesh.category, f"sampling grasps on mesh {mesh_id}")
    return enqueue(
        session,
        SampleGrasps(
            mesh_id=mesh_id,
            n=n,
            seed=seed,
            propagate=propagate,
            replan=replan,
            category_id=mesh.category_id,
        ),
    )


def queue_transfer(session: Session, grasp_id: int, *, replan: bool = False) -> Job:
    """Queue the (re-)transfer of an original grasp (``propagate_grasps``).

    Raises
    ------
    GraspNotFoundError, TransferredGraspError, CategoryNotReadyError
        No such grasp; it was transferred itself (its original is named); the category
        is not ready.
    """
    grasp = get_grasp(session, grasp_id)
    if grasp.kind == GraspKind.TRANSFERRED:
        raise TransferredGraspError(grasp_id, grasp.parent_id, grasp.root_id)
    category = get_category(session, get_mesh(session, grasp.mesh_id).category_id)
    ensure_ready(category, f"transferring grasp {grasp_id}")
    return enqueue(
        session,
        PropagateGrasps(grasp_ids=[grasp_id], replan=replan, category_id=category.id),
    )
