"""ORM rows → response schemas (one function per resource)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from segxferd.api.schemas import CategoryOut, JobOut, LabelOut, MeshOut
from segxferd.store.models import Category, Job, JobPriority, Label, Mesh
from segxferd.store.queries import category_counts, category_stages

__all__ = ["category_out", "category_state_out", "job_out", "label_out", "mesh_out"]


def category_state_out(session: Session, c: Category) -> CategoryOut:
    """The category with its counts and stages, read in ``session``."""
    counts = category_counts(session, c.id)
    return category_out(c, counts, category_stages(session, c, counts))


def category_out(
    c: Category,
    counts: dict[str, int] | None = None,
    stages: dict[str, Any] | None = None,
) -> CategoryOut:
    return CategoryOut(
        id=c.id,
        name=c.name,
        params=dict(c.params or {}),
        status=c.status.value,
        error=c.error,
        counts=counts,
        stages=stages,
        created_at=c.created_at,
        updated_at=c.updated_at,
    )


def mesh_out(m: Mesh, segmented: bool, cls: type[MeshOut] = MeshOut, **extra: Any) -> MeshOut:
    return cls(
        id=m.id,
        category_id=m.category_id,
        name=m.name,
        sha256=m.sha256,
        format=m.format,
        n_vertices=m.n_vertices,
        n_faces=m.n_faces,
        n_input_faces=m.n_input_faces,
        bbox_min=[float(x) for x in m.bbox_min],
        bbox_max=[float(x) for x in m.bbox_max],
        scale=m.scale,
        units=m.units,
        segmented=segmented,
        created_at=m.created_at,
        **extra,
    )


def job_out(j: Job) -> JobOut:
    return JobOut(
        id=j.id,
        kind=j.kind,
        status=j.status.value,
        priority="interactive" if j.priority <= JobPriority.INTERACTIVE else "bulk",
        payload=dict(j.payload or {}),
        result=j.result,
        error=j.error,
        attempts=j.attempts,
        max_attempts=j.max_attempts,
        progress=j.progress,
        progress_message=j.progress_message,
        lease_owner=j.lease_owner,
        created_at=j.created_at,
        started_at=j.started_at,
        finished_at=j.finished_at,
        updated_at=j.updated_at,
    )


def label_out(label: Label) -> LabelOut:
    return LabelOut(
        id=label.id,
        target=label.target.value,
        grasp_id=label.grasp_id,
        cluster_id=label.cluster_id,
        name=label.name,
        kind=label.kind.value,
        origin_label_id=label.origin_label_id,
        direct=label.origin_label_id is None,
        created_at=label.created_at,
    )
