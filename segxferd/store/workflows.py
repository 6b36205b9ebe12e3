"""The service's workflows: what happens after a request, decided in one place.

A route validates its request, calls one of these in its transaction and shapes the
answer; a job calls :func:`ensure_ready` before it needs the segmentation. Each
function acts in the caller's transaction (flushes, never commits), so the rows it
writes and the jobs it queues commit together or not at all.

- an upload: :func:`jobs_for_new_meshes` (``add_mesh`` per mesh in a processed
  category, else one ``segment_category``, reusing a queued or running one);
- grasps: :func:`add_grasps_with_labels` (stored, labelled, optionally propagated),
  :func:`queue_sampling`, :func:`queue_transfer`;
- readiness: :func:`ensure_ready`, one rule for the API and the jobs;
- a category's segmentation by hand, and after it stopped: :func:`queue_segmentation`
  (``POST /v1/categories/{id}/process``), :func:`cancel_job`, :func:`settle_segmentation`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from segxferd.errors import (
    CategoryNotFoundError,
    CategoryNotReadyError,
    NothingToProcessError,
    SegmentationQueuedError,
    TransferredGraspError,
)
from segxferd.store.grasps import add_grasps
from segxferd.store.jobs import (
    AddMesh,
    JobKind,
    PropagateGrasps,
    SampleGrasps,
    SegmentCategory,
    cancel,
    enqueue,
)
from segxferd.store.labels import add_grasp_label, get_grasp
from segxferd.store.models import Category, CategoryStatus, Grasp, GraspKind, Job, JobStatus, Mesh
from segxferd.store.repo import get_category, get_mesh

__all__ = [
    "add_grasps_with_labels",
    "cancel_job",
    "ensure_ready",
    "jobs_for_new_meshes",
    "pending_segment_job",
    "queue_sampling",
    "queue_segmentation",
    "queue_transfer",
    "settle_segmentation",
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
            Job.category_id == category_id,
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


def queue_segmentation(session: Session, category_id: int, *, force: bool = False) -> Job:
    """Queue the category's ``segment_category`` job again (``POST
    /v1/categories/{id}/process``) and set it ``pending``: after a failed or cancelled
    segmentation, or, with ``force``, to re-segment a ``ready`` one (its transferred
    grasps are deleted, their transfers went with the old segments).

    Raises
    ------
    CategoryNotFoundError
        No such category (404).
    SegmentationQueuedError
        Its segmentation is already queued or running (409, the job's id named).
    NothingToProcessError
        It has no meshes, or it is ``ready`` and ``force`` was not given (409).
    """
    # the row locked (Postgres): two concurrent requests cannot both queue one
    category = session.scalar(select(Category).where(Category.id == category_id).with_for_update())
    if category is None:
        raise CategoryNotFoundError(category_id)
    queued = pending_segment_job(session, category_id)
    if queued is not None:
        raise SegmentationQueuedError(category_id, queued.id)
    has_mesh = session.scalar(select(Mesh.id).where(Mesh.category_id == category_id).limit(1))
    if has_mesh is None:
        raise NothingToProcessError(
            f"category {category_id} has no meshes to segment: upload some first"
        )
    if category.status == CategoryStatus.READY and not force:
        raise NothingToProcessError(
            f"category {category_id} is already ready; pass force=true to re-segment it "
            "(its transferred grasps are deleted)"
        )
    category.status = CategoryStatus.PENDING
    category.error = None
    return enqueue(session, SegmentCategory(category_id=category_id, force=force))


def cancel_job(session: Session, job_id: int) -> bool:
    """Cancel a queued or running job (:func:`segxferd.store.jobs.cancel`) and settle
    what it leaves (:func:`settle_segmentation`); ``False`` when it already finished
    or does not exist."""
    if not cancel(session, job_id):
        return False
    settle_segmentation(session, job_id)
    return True


def settle_segmentation(session: Session, job_id: int) -> None:
    """After job ``job_id`` ended: when it is a ``segment_category`` that failed or was
    cancelled, and no other one of its category is queued or running, a category left
    ``pending`` or ``processing`` becomes ``failed`` with an error saying what happened
    and that ``POST /v1/categories/{id}/process`` runs it again. Anything else: nothing.

    Idempotent (the worker calls it after every job that did not succeed, the cancel
    route in its transaction). A ``ready`` category stays ready: a cancelled forced
    re-segmentation left its results as they were.
    """
    job = session.get(Job, job_id)
    if job is None or job.kind != JobKind.SEGMENT_CATEGORY:
        return
    if job.status not in (JobStatus.FAILED, JobStatus.CANCELLED):
        return
    category_id = (job.payload or {}).get("category_id")
    if not isinstance(category_id, int) or isinstance(category_id, bool):
        return
    category = session.get(Category, category_id)
    if category is None or category.status not in (
        CategoryStatus.PENDING,
        CategoryStatus.PROCESSING,
    ):
        return
    if pending_segment_job(session, category_id) is not None:
        return
    what = "was cancelled" if job.status == JobStatus.CANCELLED else f"failed: {job.error}"
    category.status = CategoryStatus.FAILED
    category.error = (
        f"segmentation job {job.id} {what}; POST /v1/categories/{category_id}/process "
        "(segxfer process) runs it again"
    )
