"""The job contract and the producer side of the queue: job kinds, their payloads,
enqueue and cancel, in the caller's transaction.

Every job the service runs has a kind (:class:`JobKind`) and a payload model
(:data:`PAYLOADS`): a frozen, strict pydantic model whose fields are the job's
inputs, bounded. A producer builds the model (``SegmentCategory(category_id=3)``)
and :func:`enqueue` stores it; the worker validates the stored JSON against the
same model before the handler runs (:func:`parse_payload`), so a handler never
re-checks its payload and a row that does not validate fails at once, naming the
field.

The worker side (claim, heartbeat, complete, fail and the
:class:`~segxferd.workers.queue.Worker` loop) lives in :mod:`segxferd.workers.queue`.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import update
from sqlalchemy.orm import Session

from segxferd.store.models import Job, JobPriority, JobStatus, aware_or_now, utcnow

__all__ = [
    "INTERACTIVE_KINDS",
    "MAX_GRASP_IDS",
    "MAX_SAMPLES",
    "PAYLOADS",
    "AddMesh",
    "AlignCategory",
    "ClusterLabelSpec",
    "ExportCategory",
    "InvalidJobPayload",
    "JobKind",
    "JobPayload",
    "MeshClusters",
    "PropagateGrasps",
    "SampleGrasps",
    "SegmentCategory",
    "cancel",
    "enqueue",
    "insert_job",
    "parse_payload",
    "priority_of",
]

_KIND_MAX = 64  # jobs.kind is VARCHAR(64)

#: Most grasps one ``sample_grasps`` job may sample.
MAX_SAMPLES = 1000
#: Most grasps one ``propagate_grasps`` job may propagate.
MAX_GRASP_IDS = 10_000


class JobKind(StrEnum):
    """The kinds of job the service's workers run (``jobs.kind``)."""

    #: Segment and cluster every mesh of a category (:mod:`segxferd.workers.segment`).
    SEGMENT_CATEGORY = "segment_category"
    #: Register every same-cluster segment pair of a category (:mod:`segxferd.workers.align`).
    ALIGN_CATEGORY = "align_category"
    #: Segment one mesh uploaded to a processed category, transfer grasps onto it
    #: (:mod:`segxferd.workers.add_mesh`).
    ADD_MESH = "add_mesh"
    #: Sample antipodal grasps on a mesh, optionally propagate them
    #: (:mod:`segxferd.workers.sample`).
    SAMPLE_GRASPS = "sample_grasps"
    #: Transfer original grasps to every matching segment (:mod:`segxferd.workers.propagate`).
    PROPAGATE_GRASPS = "propagate_grasps"
    #: Write a category's export to a file under the data dir (:mod:`segxferd.workers.export`).
    EXPORT_CATEGORY = "export_category"


#: The kinds of job a person waits for: claimed before every other kind (bulk work:
#: segmentation, alignment, adding a mesh, exports), see :func:`priority_of`. Labels
#: are written by the API itself, in the request, and queue no job.
INTERACTIVE_KINDS: frozenset[str] = frozenset(
    {JobKind.SAMPLE_GRASPS.value, JobKind.PROPAGATE_GRASPS.value}
)


def priority_of(kind: str) -> JobPriority:
    """The class a job of ``kind`` is queued with: :attr:`JobPriority.INTERACTIVE` for
    :data:`INTERACTIVE_KINDS`, :attr:`JobPriority.BULK` for every other kind (any kind
    the service does not know too, such as the queue tests' own)."""
    return JobPriority.INTERACTIVE if kind in INTERACTIVE_KINDS else JobPriority.BULK


#: A row id: a strict positive integer (JSON booleans and strings are refused).
RowId = Annotated[int, Field(strict=True, ge=1)]


class JobPayload(BaseModel):
    """The base of every payload model: frozen, strict, no unknown keys."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)

    #: The kind of job this payload is for (set by each subclass).
    kind: ClassVar[str]


class ClusterLabelSpec(BaseModel):
    """An affordance label to put on the cluster of index ``cluster_index``."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    cluster_index: int = Field(ge=0, le=10_000)
    name: str = Field(min_length=1, max_length=100)


class MeshClusters(BaseModel):
    """The cluster index of each segment of a mesh (by segment index; -1: none)."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True)
    mesh_id: RowId
    clusters: list[Annotated[int, Field(ge=-1, le=10_000)]] = Field(max_length=10_000)


class SegmentCategory(JobPayload):
    """``segment_category``: ``force`` re-segments a category that is already ready
    (and deletes its transferred grasps, whose transfers went with the old segments).

    ``restore_labels`` (an imported category's affordance labels) are put on their
    clusters only when the segmentation reproduces ``expected_clusters`` exactly (every
    mesh's segments in the same clusters as when the labels were given); then the
    category's grasps without a segment also get theirs, so the labels reach them.
    """

    kind: ClassVar[str] = JobKind.SEGMENT_CATEGORY
    category_id: RowId
    force: bool = False
    restore_labels: list[ClusterLabelSpec] = Field(default_factory=list, max_length=1000)
    expected_clusters: list[MeshClusters] = Field(default_factory=list, max_length=100_000)


class AlignCategory(JobPayload):
    """``align_category``: the category whose same-cluster segment pairs to register."""

    kind: ClassVar[str] = JobKind.ALIGN_CATEGORY
    category_id: RowId


class AddMesh(JobPayload):
    """``add_mesh``: the new mesh; ``category_id`` (as the API sends) must be its
    category; ``replan`` re-plans the grasps transferred onto it."""

    kind: ClassVar[str] = JobKind.ADD_MESH
    mesh_id: RowId
    category_id: RowId | None = None
    replan: bool = False


class SampleGrasps(JobPayload):
    """``sample_grasps``: up to ``n`` grasps on the mesh, seeded by ``seed`` (default:
    the category's) and the mesh id; ``propagate`` them, re-``replan`` the transfers."""

    kind: ClassVar[str] = JobKind.SAMPLE_GRASPS
    mesh_id: RowId
    n: int = Field(ge=1, le=MAX_SAMPLES)
    seed: int | None = Field(default=None, ge=0)
    propagate: bool = False
    replan: bool = False
    category_id: RowId | None = None


class PropagateGrasps(JobPayload):
    """``propagate_grasps``: original grasps (of one category when ``category_id`` is
    given) to transfer; ``replan`` re-plans every successful transfer."""

    kind: ClassVar[str] = JobKind.PROPAGATE_GRASPS
    grasp_ids: list[RowId] = Field(min_length=1, max_length=MAX_GRASP_IDS)
    replan: bool = False
    category_id: RowId | None = None


class ExportCategory(JobPayload):
    """``export_category``: the category and the format (``jsonl``, ``acronym``, ``glb``,
    ``graspnet``; :class:`segxferd.store.exports.ExportFormat`) of a large export."""

    kind: ClassVar[str] = JobKind.EXPORT_CATEGORY
    category_id: RowId
    format: Literal["jsonl", "acronym", "glb", "graspnet"]


#: The payload model of each job kind.
PAYLOADS: dict[JobKind, type[JobPayload]] = {
    model.kind: model  # type: ignore[misc]
    for model in (
        SegmentCategory,
        AlignCategory,
        AddMesh,
        SampleGrasps,
        PropagateGrasps,
        ExportCategory,
    )
}


class InvalidJobPayload(ValueError):
    """A stored payload does not validate against its kind's model; the message names
    the kind and the first bad field (``sample_grasps payload field 'n': ...``)."""


def parse_payload(kind: str, data: Mapping[str, Any]) -> JobPayload:
    """The payload model of a stored job (``kind`` one of :class:`JobKind`).

    Raises
    ------
    InvalidJobPayload
        Unknown kind, or a field missing, of the wrong type or out of bounds.
    """
    try:
        model = PAYLOADS[JobKind(kind)]
    except ValueError:
        raise InvalidJobPayload(f"unknown job kind {kind!r}") from None
    try:
        return model.model_validate(dict(data))
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        raise InvalidJobPayload(
            f"{kind} payload field {where!r}: {first['msg']} (got {first.get('input')!r})"
        ) from None


def enqueue(
    session: Session,
    payload: JobPayload,
    *,
    max_attempts: int = 3,
    run_after: datetime | None = None,
    priority: JobPriority | None = None,
) -> Job:
    """Queue the job ``payload`` describes (its kind from its model), in the caller's
    transaction, flushed (so ``job.id`` is set).

    Nothing is committed: the job becomes visible to workers when the caller commits,
    together with whatever else the transaction wrote (and disappears on rollback).
    ``run_after`` (timezone-aware, default now) delays the first claim; ``priority``
    (default :func:`priority_of` the kind) its class, e.g. ``BULK`` for the
    propagation of a whole imported file.
    """
    if not isinstance(payload, JobPayload):
        raise TypeError(f"expected a JobPayload model, got {type(payload).__name__}")
    return insert_job(
        session,
        payload.kind,
        payload.model_dump(mode="json"),
        max_attempts=max_attempts,
        run_after=run_after,
        priority=priority,
    )


def insert_job(
    session: Session,
    kind: str,
    payload: Mapping[str, Any],
    *,
    max_attempts: int = 3,
    run_after: datetime | None = None,
    priority: JobPriority | int | None = None,
) -> Job:
    """The queue's untyped insert: a ``queued`` row of any ``kind`` with a JSON
    ``payload``, as :func:`enqueue` writes it; ``priority`` default
    :func:`priority_of` the kind.

    For the queue itself (its tests run handlers of their own kinds) and for rows a
    producer cannot build from a model (a test of what a worker does with a stored
    payload that no longer validates); the service's producers use :func:`enqueue`.
    """
    if not kind or len(kind) > _KIND_MAX:
        raise ValueError(f"kind must be 1..{_KIND_MAX} characters, got {kind!r}")
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    now = utcnow()
    job = Job(
        kind=str(kind),
        payload=dict(payload),
        category_id=_category_of(payload),
        status=JobStatus.QUEUED,
        attempts=0,
        max_attempts=max_attempts,
        priority=int(priority_of(kind) if priority is None else priority),
        run_after=aware_or_now(run_after) if run_after is not None else now,
        progress=0.0,
        created_at=now,
        updated_at=now,
    )
    session.add(job)
    session.flush()
    return job


def _category_of(payload: Mapping[str, Any]) -> int | None:
    """The payload's ``category_id`` when it is an integer (a job's category column)."""
    value = payload.get("category_id")
    return value if isinstance(value, int) and not isinstance(value, bool) else None


def cancel(session: Session, job_id: int) -> bool:
    """Cancel a job in the caller's transaction (flushed, not committed).

    A queued job is cancelled at once and will never be claimed. A running job is
    marked cancelled; its worker finds out at its next heartbeat (``heartbeat`` returns
    ``False``, :meth:`JobContext.progress` raises :class:`JobCancelled`) and stops, and
    its ``complete``/``fail`` change nothing. Returns ``False`` for a job that is
    already finished (succeeded, failed, cancelled) or does not exist.
    """
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]))
        .values(status=JobStatus.CANCELLED, lease_expires_at=None, finished_at=utcnow()),
        execution_options={"synchronize_session": "fetch"},
    )
    return res.rowcount == 1
