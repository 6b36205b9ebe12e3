"""SQLAlchemy 2 declarative models: the tables owned by the Alembic migrations.

Conventions:

- Integer ``id`` primary keys; ``created_at`` (and ``updated_at`` where rows change)
  are timezone-aware UTC datetimes.
- Arrays are :class:`~segxferd.store.arrays.NumpyArray` columns; shapes and dtypes are
  given per column. Bulky columns (mesh bytes, vertices, faces) are deferred.
- Owned children cascade on delete in the database (``ON DELETE CASCADE``; SQLite needs
  ``PRAGMA foreign_keys=ON``, which :func:`segxferd.store.db.make_engine` sets), and
  ORM relationships use ``passive_deletes=True`` to leave it to the database.
- Lineage: an original grasp has ``parent_id`` and ``root_id`` NULL; a transferred
  grasp points at the grasp it came from (``parent_id``) and the original of its
  lineage (``root_id``), so a lineage is ``id = R OR root_id = R``.
"""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
    func,
    text,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from segxferd.store.arrays import NumpyArchive, NumpyArray

__all__ = [
    "ApiKey",
    "Base",
    "Category",
    "CategoryStatus",
    "Cluster",
    "ClusterModel",
    "Grasp",
    "GraspKind",
    "Job",
    "JobPriority",
    "JobStatus",
    "Label",
    "LabelKind",
    "LabelTarget",
    "Mesh",
    "MeshAlignment",
    "Segment",
    "SegmentAlignment",
    "Segmentation",
    "Transfer",
    "UTCDateTime",
    "metadata",
    "utcnow",
]

NAMING_CONVENTION: dict[str, str] = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

metadata = MetaData(naming_convention=NAMING_CONVENTION)

#: JSON, stored as JSONB on Postgres.
JSONType = JSON().with_variant(JSONB(), "postgresql")


def utcnow() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(UTC)


def aware_or_now(now: datetime | None) -> datetime:
    """``now`` if it is timezone-aware, :func:`utcnow` for None; a naive datetime is refused
    (``ValueError``): the queue compares times across machines."""
    if now is None:
        return utcnow()
    if now.tzinfo is None:
        raise ValueError(f"expected a timezone-aware datetime, got {now!r}")
    return now


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend.

    Naive values are rejected on bind; values read back are always UTC-aware (SQLite
    stores naive UTC text, Postgres ``timestamptz``).
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if not isinstance(value, datetime) or value.tzinfo is None:
            raise ValueError(f"expected a timezone-aware datetime, got {value!r}")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _enum(cls: type[enum.Enum], name: str) -> Enum:
    """A portable enum: VARCHAR plus a named CHECK constraint (no native PG type)."""
    return Enum(
        cls,
        name=name,
        native_enum=False,
        create_constraint=True,
        length=16,
        values_callable=lambda e: [m.value for m in e],
        validate_strings=True,
    )


def _created_at() -> Mapped[datetime]:
    return mapped_column(UTCDateTime(), default=utcnow, server_default=func.now())


def _fk(target: str, ondelete: str = "CASCADE") -> ForeignKey:
    return ForeignKey(target, ondelete=ondelete)


class CategoryStatus(enum.StrEnum):
    PENDING = "pending"
    PROCESSING = "processing"
    READY = "ready"
    FAILED = "failed"


class GraspKind(enum.StrEnum):
    HUMAN = "human"
    SAMPLED = "sampled"
    IMPORTED = "imported"
    TRANSFERRED = "transferred"


class LabelTarget(enum.StrEnum):
    GRASP = "grasp"
    CLUSTER = "cluster"


class LabelKind(enum.StrEnum):
    TASK = "task"
    AFFORDANCE = "affordance"


class JobStatus(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


class JobPriority(enum.IntEnum):
    """A job's class (``jobs.priority``): a worker claims the lowest value first.

    ``INTERACTIVE`` is work a person waits for (adding, sampling, propagating grasps);
    ``BULK`` is long background work (segmentation, alignment, exports, imports), which
    yields its worker between chunks while interactive work is queued
    (:meth:`segxferd.workers.queue.JobContext.yield_to_interactive`).
    """

    INTERACTIVE = 0
    BULK = 10


class Base(DeclarativeBase):
    """Declarative base bound to :data:`metadata` (with the naming convention)."""

    metadata = metadata


class Category(Base):
    """A named set of similar meshes processed together; ``params`` overrides defaults."""

    __tablename__ = "categories"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    status: Mapped[CategoryStatus] = mapped_column(
        _enum(CategoryStatus, "category_status"),
        default=CategoryStatus.PENDING,
        server_default=CategoryStatus.PENDING.value,
    )
    error: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = _created_at()
    updated_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, onupdate=utcnow, server_default=func.now()
    )

    meshes: Mapped[list[Mesh]] = relationship(
        back_populates="category", cascade="all, delete-orphan", passive_deletes=True
    )
    clusters: Mapped[list[Cluster]] = relationship(
        back_populates="category", cascade="all, delete-orphan", passive_deletes=True
    )
    cluster_model: Mapped[ClusterModel | None] = relationship(
        back_populates="category", cascade="all, delete-orphan", passive_deletes=True
    )


class Mesh(Base):
    """One uploaded mesh, content-addressed by ``sha256`` within its category.

    ``data`` is the original file (``format`` e.g. ``"obj"``, ``"ply"``, ``"off"``);
    ``vertices`` ``(n, 3) float64`` in ``units`` before ``scale``; ``faces``
    ``(m, 3) int64``, the cleaned triangles; ``input_face_index`` ``(m,) int64`` the
    file's face each came from, of ``n_input_faces`` (NULL for rows stored before
    migration 0002); ``bbox_min``/``bbox_max`` ``(3,) float64``.
    """

    __tablename__ = "meshes"
    __table_args__ = (UniqueConstraint("category_id", "sha256"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    category_id: Mapped[int] = mapped_column(_fk("categories.id"))
    name: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str] = mapped_column(String(64))
    format: Mapped[str] = mapped_column(String(16))
    n_vertices: Mapped[int] = mapped_column(Integer)
    n_faces: Mapped[int] = mapped_column(Integer)
    bbox_min: Mapped[np.ndarray] = mapped_column(NumpyArray())
    bbox_max: Mapped[np.ndarray] = mapped_column(NumpyArray())
    scale: Mapped[float] = mapped_column(Float, default=1.0)
    units: Mapped[str] = mapped_column(String(16), default="m")
    data: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    vertices: Mapped[np.ndarray] = mapped_column(NumpyArray(), deferred=True)
    faces: Mapped[np.ndarray] = mapped_column(NumpyArray(), deferred=True)
    n_input_faces: Mapped[int | None] = mapped_column(Integer, nullable=True)
    input_face_index: Mapped[np.ndarray | None] = mapped_column(
        NumpyArray(), nullable=True, deferred=True
    )
    created_at: Mapped[datetime] = _created_at()

    category: Mapped[Category] = relationship(back_populates="meshes")
    segmentation: Mapped[Segmentation | None] = relationship(
        back_populates="mesh", cascade="all, delete-orphan", passive_deletes=True
    )
    grasps: Mapped[list[Grasp]] = relationship(
        back_populates="mesh", cascade="all, delete-orphan", passive_deletes=True
    )


class Segmentation(Base):
    """The segmentation of one mesh: ``labels`` ``(n_faces,) int64``, segment per face.

    ``candidates`` keeps what a later mesh is segmented against (Eq. 7-10): ``d2``
    ``(c, 3, b) float64``, ``eigenvalues`` ``(c, 3) float64`` and ``concavity`` ``(c,)
    float64`` of this mesh's candidates; ``eta_r``/``sigma_d`` are the category's
    (NULL for rows written before migration 0003).
    """

    __tablename__ = "segmentations"

    id: Mapped[int] = mapped_column(primary_key=True)
    mesh_id: Mapped[int] = mapped_column(_fk("meshes.id"), unique=True)
    labels: Mapped[np.ndarray] = mapped_column(NumpyArray())
    params: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    candidates: Mapped[dict[str, np.ndarray] | None] = mapped_column(
        NumpyArchive(), nullable=True, deferred=True
    )
    eta_r: Mapped[float | None] = mapped_column(Float)
    sigma_d: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = _created_at()

    mesh: Mapped[Mesh] = relationship(back_populates="segmentation")
    segments: Mapped[list[Segment]] = relationship(
        back_populates="segmentation",
        cascade="all, delete-orphan",
        passive_deletes=True,
        order_by="Segment.index",
    )


class Segment(Base):
    """One segment (``index`` = its label value in the segmentation).

    ``eigenvalues`` ``(3,) float64`` (PCA of the segment's points); ``descriptor``
    ``(384,) float64`` (D2: 128 bins × 3 scalings); ``cluster_id`` NULL until clustered;
    ``representative`` its rank among its cluster's representatives (0 first, migration
    0009; :mod:`segxfer.representatives`), NULL for the other segments.
    """

    __tablename__ = "segments"
    __table_args__ = (UniqueConstraint("segmentation_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    segmentation_id: Mapped[int] = mapped_column(_fk("segmentations.id"))
    index: Mapped[int] = mapped_column(Integer)
    area: Mapped[float] = mapped_column(Float)
    perimeter: Mapped[float] = mapped_column(Float)
    cut_cost: Mapped[float] = mapped_column(Float)
    eigenvalues: Mapped[np.ndarray] = mapped_column(NumpyArray())
    descriptor: Mapped[np.ndarray] = mapped_column(NumpyArray())
    cluster_id: Mapped[int | None] = mapped_column(_fk("clusters.id", "SET NULL"), index=True)
    representative: Mapped[int | None] = mapped_column(Integer, nullable=True)

    segmentation: Mapped[Segmentation] = relationship(back_populates="segments")
    cluster: Mapped[Cluster | None] = relationship(back_populates="segments")


class Cluster(Base):
    """A group of similar segments across a category (a mixture component ``index``)."""

    __tablename__ = "clusters"
    __table_args__ = (UniqueConstraint("category_id", "index"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    category_id: Mapped[int] = mapped_column(_fk("categories.id"))
    index: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = _created_at()

    category: Mapped[Category] = relationship(back_populates="clusters")
    segments: Mapped[list[Segment]] = relationship(back_populates="cluster", passive_deletes=True)
    labels: Mapped[list[Label]] = relationship(
        back_populates="cluster",
        cascade="all, delete-orphan",
        passive_deletes=True,
        foreign_keys="Label.cluster_id",
    )


class ClusterModel(Base):
    """The fitted mixture of a category, kept to classify segments of later meshes.

    ``arrays`` is one ``.npz`` archive (e.g. ``weights (g,)``, ``means (g, 384)``,
    ``covariances``, ``precisions_cholesky``), no pickles; ``params`` the fit settings.
    """

    __tablename__ = "cluster_models"

    id: Mapped[int] = mapped_column(primary_key=True)
    category_id: Mapped[int] = mapped_column(_fk("categories.id"), unique=True)
    n_components: Mapped[int] = mapped_column(Integer)
    arrays: Mapped[dict[str, np.ndarray]] = mapped_column(NumpyArchive())
    params: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = _created_at()

    category: Mapped[Category] = relationship(back_populates="cluster_model")


class Grasp(Base):
    """A two-contact grasp on a mesh.

    Contacts on faces ``c1_face``/``c2_face`` at ``barycentrics`` ``(2, 3) float64``;
    ``center`` ``(3,) float64`` = (c1 + c2) / 2, ``axis`` ``(3,) float64`` unit c1 → c2,
    ``width`` = |c2 − c1| (metres). ``robustness`` in [0, 1], NULL until evaluated.
    ``confidence`` in [0, 1]: for a transferred grasp, the predicted probability that
    it works (:mod:`segxfer.confidence`); NULL for originals.
    """

    __tablename__ = "grasps"
    __table_args__ = (
        CheckConstraint(
            "kind <> 'transferred' OR (parent_id IS NOT NULL AND root_id IS NOT NULL)",
            name="transferred_has_lineage",
        ),
        # The API's "best grasps of a mesh" order (migration 0004; see store.queries).
        Index(
            "ix_grasps_mesh_rank",
            "mesh_id",
            text("coalesce(robustness, -1.0) DESC"),
            text("id DESC"),
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    mesh_id: Mapped[int] = mapped_column(_fk("meshes.id"))
    segment_id: Mapped[int | None] = mapped_column(_fk("segments.id", "SET NULL"), index=True)
    kind: Mapped[GraspKind] = mapped_column(_enum(GraspKind, "grasp_kind"))
    parent_id: Mapped[int | None] = mapped_column(_fk("grasps.id"), index=True)
    root_id: Mapped[int | None] = mapped_column(_fk("grasps.id"), index=True)
    c1_face: Mapped[int] = mapped_column(Integer)
    c2_face: Mapped[int] = mapped_column(Integer)
    barycentrics: Mapped[np.ndarray] = mapped_column(NumpyArray())
    center: Mapped[np.ndarray] = mapped_column(NumpyArray())
    axis: Mapped[np.ndarray] = mapped_column(NumpyArray())
    width: Mapped[float] = mapped_column(Float)
    robustness: Mapped[float | None] = mapped_column(Float)
    confidence: Mapped[float | None] = mapped_column(Float)
    job_id: Mapped[int | None] = mapped_column(_fk("jobs.id", "SET NULL"), index=True)
    created_at: Mapped[datetime] = _created_at()

    mesh: Mapped[Mesh] = relationship(back_populates="grasps")
    segment: Mapped[Segment | None] = relationship()
    parent: Mapped[Grasp | None] = relationship(remote_side=[id], foreign_keys=[parent_id])
    root: Mapped[Grasp | None] = relationship(remote_side=[id], foreign_keys=[root_id])
    labels: Mapped[list[Label]] = relationship(
        back_populates="grasp",
        cascade="all, delete-orphan",
        passive_deletes=True,
        foreign_keys="Label.grasp_id",
    )


class Transfer(Base):
    """One attempted transfer of ``source_grasp`` onto a target segment (or mesh).

    Mirrors :class:`segxfer.transfer.TransferResult`: ``reason`` NULL on success (then
    ``result_grasp_id`` is set), else a key of ``FAILURE_REASONS``; ``transform``
    ``(4, 4) float64`` source → target (NULL if no alignment); ``lcp``/``rms`` NULL
    where the library gives NaN; segment ids NULL for ``method="full"``.
    ``fallback`` names what served a grasp whose cluster did not reach the target
    mesh (``"full"``: the whole-mesh transfer, see
    :meth:`segxfer.transfer.GraspTransferer.transfer`); NULL for the paper's method.
    Unique per (source grasp, target mesh, target segment, method), NULL segment
    included, so re-running a propagation adds no rows.
    """

    __tablename__ = "transfers"
    __table_args__ = (
        UniqueConstraint(
            "source_grasp_id",
            "target_mesh_id",
            "target_segment_id",
            "method",
            name="uq_transfers_source_target_method",
        ),
        Index(
            "uq_transfers_source_mesh_method_nullseg",
            "source_grasp_id",
            "target_mesh_id",
            "method",
            unique=True,
            sqlite_where=text("target_segment_id IS NULL"),
            postgresql_where=text("target_segment_id IS NULL"),
        ),
        CheckConstraint(
            "reason IS NOT NULL OR result_grasp_id IS NOT NULL",
            name="success_has_result",
        ),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    source_grasp_id: Mapped[int] = mapped_column(_fk("grasps.id"))
    result_grasp_id: Mapped[int | None] = mapped_column(_fk("grasps.id"), unique=True)
    target_mesh_id: Mapped[int] = mapped_column(_fk("meshes.id"), index=True)
    source_segment_id: Mapped[int | None] = mapped_column(_fk("segments.id"), index=True)
    target_segment_id: Mapped[int | None] = mapped_column(_fk("segments.id"), index=True)
    method: Mapped[str] = mapped_column(String(16))
    contacts: Mapped[str] = mapped_column(String(16))
    transform: Mapped[np.ndarray | None] = mapped_column(NumpyArray())
    lcp: Mapped[float | None] = mapped_column(Float)
    rms: Mapped[float | None] = mapped_column(Float)
    path: Mapped[str] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(String(32))
    repaired: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    fallback: Mapped[str | None] = mapped_column(String(16))
    seconds: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = _created_at()

    source_grasp: Mapped[Grasp] = relationship(foreign_keys=[source_grasp_id])
    result_grasp: Mapped[Grasp | None] = relationship(foreign_keys=[result_grasp_id])
    target_mesh: Mapped[Mesh] = relationship()
    source_segment: Mapped[Segment | None] = relationship(foreign_keys=[source_segment_id])
    target_segment: Mapped[Segment | None] = relationship(foreign_keys=[target_segment_id])


class SegmentAlignment(Base):
    """The stored alignment of a source segment onto a target segment (migration 0005).

    ``arrays``: :meth:`segxfer.alignment.Alignment.to_arrays`; ``params_key``: the
    alignment parameters, samples and seed it was computed with
    (:func:`segxferd.store.alignments.alignment_key`); ``via_segment_id``: for a map
    composed through a representative (``path == "composed"``, migration 0009) that
    representative, NULL for a registration.
    """

    __tablename__ = "segment_alignments"
    __table_args__ = (UniqueConstraint("source_segment_id", "target_segment_id", "params_key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    source_segment_id: Mapped[int] = mapped_column(_fk("segments.id"))
    target_segment_id: Mapped[int] = mapped_column(_fk("segments.id"), index=True)
    params_key: Mapped[str] = mapped_column(String(32))
    path: Mapped[str] = mapped_column(String(16))
    lcp: Mapped[float | None] = mapped_column(Float)
    arrays: Mapped[dict[str, np.ndarray]] = mapped_column(NumpyArchive())
    via_segment_id: Mapped[int | None] = mapped_column(_fk("segments.id"), nullable=True)
    created_at: Mapped[datetime] = _created_at()


class MeshAlignment(Base):
    """The stored whole-mesh alignment of a source mesh onto a target mesh (migration 0010).

    What the whole-mesh fallback transfer (``params.transfer.fallback``) registers
    onto a mesh the segment transfer does not serve: a transferer's ``((mesh, None),
    (mesh, None))`` pair. ``arrays``: :meth:`segxfer.alignment.Alignment.to_arrays`;
    ``params_key``: :func:`segxferd.store.alignments.alignment_key`, as for
    :class:`SegmentAlignment`. A mesh's geometry never changes (content-addressed,
    its scale fixed at upload), so rows stay valid until their meshes go.
    """

    __tablename__ = "mesh_alignments"
    __table_args__ = (UniqueConstraint("source_mesh_id", "target_mesh_id", "params_key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    source_mesh_id: Mapped[int] = mapped_column(_fk("meshes.id"))
    target_mesh_id: Mapped[int] = mapped_column(_fk("meshes.id"), index=True)
    params_key: Mapped[str] = mapped_column(String(32))
    path: Mapped[str] = mapped_column(String(16))
    lcp: Mapped[float | None] = mapped_column(Float)
    arrays: Mapped[dict[str, np.ndarray]] = mapped_column(NumpyArchive())
    created_at: Mapped[datetime] = _created_at()


class Label(Base):
    """A task label on a grasp or an affordance label on a cluster.

    Exactly one of ``grasp_id``/``cluster_id`` is set, matching ``target``. A label
    propagated along a lineage (or from a cluster to its grasps) records its source in
    ``origin_label_id`` and is deleted with it. Unique per (grasp, name, origin), a
    direct label (NULL origin) included, and per (cluster, name).
    """

    __tablename__ = "labels"
    __table_args__ = (
        CheckConstraint(
            "(target = 'grasp' AND grasp_id IS NOT NULL AND cluster_id IS NULL)"
            " OR (target = 'cluster' AND cluster_id IS NOT NULL AND grasp_id IS NULL)",
            name="one_target",
        ),
        UniqueConstraint("grasp_id", "name", "origin_label_id"),
        Index(
            "uq_labels_grasp_id_name_direct",
            "grasp_id",
            "name",
            unique=True,
            sqlite_where=text("origin_label_id IS NULL"),
            postgresql_where=text("origin_label_id IS NULL"),
        ),
        UniqueConstraint("cluster_id", "name"),
        Index(None, "name", "kind"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    target: Mapped[LabelTarget] = mapped_column(_enum(LabelTarget, "label_target"))
    grasp_id: Mapped[int | None] = mapped_column(_fk("grasps.id"))
    cluster_id: Mapped[int | None] = mapped_column(_fk("clusters.id"))
    name: Mapped[str] = mapped_column(String(100))
    kind: Mapped[LabelKind] = mapped_column(_enum(LabelKind, "label_kind"))
    origin_label_id: Mapped[int | None] = mapped_column(_fk("labels.id"), index=True)
    created_at: Mapped[datetime] = _created_at()

    grasp: Mapped[Grasp | None] = relationship(back_populates="labels", foreign_keys=[grasp_id])
    cluster: Mapped[Cluster | None] = relationship(
        back_populates="labels", foreign_keys=[cluster_id]
    )
    origin: Mapped[Label | None] = relationship(remote_side=[id], foreign_keys=[origin_label_id])


class Job(Base):
    """A unit of background work, claimed by a worker under a lease.

    ``payload``/``result`` JSON; ``run_after`` delays (retries with backoff);
    ``progress`` in [0, 1]; ``started_at`` the last claim, ``finished_at`` when it
    succeeded, failed or was cancelled. ``priority`` (:class:`JobPriority`, derived
    from the kind when the job is queued) orders the claim before ``created_at``.
    ``category_id`` is the payload's, copied when the job is queued (NULL for a job
    of no category; not a foreign key, so a job outlives its category) and indexed
    as ``(category_id, id)`` (a category's jobs, newest first), ``(category_id, kind,
    id)`` (its newest of a kind) and ``(category_id, status)`` (its active ones).
    """

    __tablename__ = "jobs"
    __table_args__ = (
        Index(None, "status", "run_after"),
        Index(None, "status", "created_at"),
        Index(None, "status", "priority", "created_at"),
        Index(None, "category_id", "id"),
        Index(None, "category_id", "kind", "id"),
        Index(None, "category_id", "status"),
        CheckConstraint("progress >= 0 AND progress <= 1", name="progress_range"),
        CheckConstraint("attempts >= 0 AND max_attempts >= 1", name="attempts_range"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(64))
    status: Mapped[JobStatus] = mapped_column(
        _enum(JobStatus, "job_status"),
        default=JobStatus.QUEUED,
        server_default=JobStatus.QUEUED.value,
    )
    payload: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    category_id: Mapped[int | None] = mapped_column(Integer)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSONType)
    error: Mapped[str | None] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    max_attempts: Mapped[int] = mapped_column(Integer, default=3, server_default="3")
    priority: Mapped[int] = mapped_column(
        Integer, default=int(JobPriority.BULK), server_default=str(int(JobPriority.BULK))
    )
    lease_owner: Mapped[str | None] = mapped_column(String(128))
    lease_expires_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    run_after: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, server_default=func.now()
    )
    progress: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    progress_message: Mapped[str | None] = mapped_column(Text)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    created_at: Mapped[datetime] = _created_at()
    updated_at: Mapped[datetime] = mapped_column(
        UTCDateTime(), default=utcnow, onupdate=utcnow, server_default=func.now()
    )


class ApiKey(Base):
    """An API key (:mod:`segxferd.store.keys`): only the SHA-256 of its secret is stored.

    ``key_id`` is the public part of the token (``sgx_<key_id>_<secret>``) that a
    request's key is looked up by; ``scope`` is ``read``, ``write`` or ``admin``; a
    key with ``revoked_at`` set is refused. Rows are never deleted, so a revoked key
    stays listed and its id is never reused.
    """

    __tablename__ = "api_keys"
    __table_args__ = (CheckConstraint("scope IN ('read', 'write', 'admin')", name="scope_known"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    key_id: Mapped[str] = mapped_column(String(32), unique=True)
    name: Mapped[str] = mapped_column(String(100))
    scope: Mapped[str] = mapped_column(String(8))
    secret_hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = _created_at()
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
