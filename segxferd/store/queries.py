"""The read side of the store: grasp queries with filters and keyset pagination,
provenance chains, and per-category counts.

Every function takes a :class:`~sqlalchemy.orm.Session` and only reads. Grasp queries
return plain dicts built from selected columns (no ORM objects): the grasp query is
the service's hot path.

Order of grasp lists: best first — robustness descending (grasps not evaluated yet,
``NULL``, last), then newest (id descending) among equals; the expression index
``ix_grasps_mesh_rank`` (migration 0004) holds a mesh's grasps in exactly this order. A cursor is the opaque, URL-safe encoding of the
last row's ``(robustness, id)``; the next page starts strictly after it, so a page is
stable while rows are added.
"""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from sqlalchemy import (
    Float,
    Integer,
    LargeBinary,
    and_,
    bindparam,
    exists,
    func,
    literal_column,
    or_,
    select,
    tuple_,
    type_coerce,
)
from sqlalchemy.orm import Session

from segxfer.grasp import contact_points, grasp_poses
from segxferd.errors import CursorError
from segxferd.store.arrays import load_stacked
from segxferd.store.ids import in_id_range, parse_id
from segxferd.store.jobs import JobKind
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Cluster,
    Grasp,
    GraspKind,
    Job,
    JobStatus,
    Label,
    Mesh,
    Segment,
    Segmentation,
    Transfer,
)

__all__ = [
    "ClusterMembers",
    "GraspFilter",
    "GraspPage",
    "category_clusters",
    "category_counts",
    "category_stages",
    "decode_cursor",
    "decode_id_cursor",
    "encode_cursor",
    "grasp_dicts",
    "job_rows",
    "lineage_descendants",
    "list_grasps",
    "mesh_rows",
    "provenance_up",
    "transfer_dict",
    "transfers_from",
]

#: Sort key standing in for NULL robustness: below every real value in [0, 1].
_NULL_ROBUSTNESS = -1.0

#: Longest cursor text decoded at all (one encodes two numbers in ~40 characters).
_MAX_CURSOR_CHARS = 200


def encode_cursor(robustness: float | None, grasp_id: int) -> str:
    """The opaque cursor after a row with ``robustness`` (None for NULL) and ``grasp_id``."""
    key = _NULL_ROBUSTNESS if robustness is None else float(robustness)
    raw = json.dumps([key, int(grasp_id)], separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[float, int]:
    """``(sort key, id)`` of a cursor from :func:`encode_cursor`; :class:`CursorError`
    (422 naming ``cursor``) for anything else, an id outside ``1..MAX_ID`` or a key
    that is not a finite number included."""
    bad = CursorError(f"cursor {cursor[:64]!r} is not a cursor of this list")
    if len(cursor) > _MAX_CURSOR_CHARS or not cursor.isascii():
        raise bad
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        key, grasp_id = json.loads(raw)
    except (binascii.Error, ValueError, TypeError) as exc:
        raise bad from exc
    if isinstance(key, bool) or not isinstance(key, (int, float)):
        raise bad
    if isinstance(grasp_id, bool) or not isinstance(grasp_id, int) or not in_id_range(grasp_id):
        raise bad
    key = float(key)
    if not np.isfinite(key):
        raise bad
    return key, grasp_id


def decode_id_cursor(cursor: str | None) -> int | None:
    """The id in a list cursor of the id-ordered lists (categories, meshes, jobs,
    labels): plain ASCII digits of an id in ``1..MAX_ID``; :class:`CursorError` (422
    naming ``cursor``) for anything else."""
    if cursor is None:
        return None
    try:
        value = parse_id(cursor)
    except ValueError:
        value = 0
    if not in_id_range(value):
        raise CursorError(f"cursor {cursor[:64]!r} is not a cursor of this list")
    return value


@dataclass(frozen=True)
class GraspFilter:
    """Filters of a grasp query; ``None`` = no filter.

    ``label``: carries a label of that name (task or affordance, direct or
    propagated); ``min_robustness``: robustness ≥ it (excludes unevaluated grasps);
    ``kind``: one of :class:`GraspKind`; ``cluster_id``: on a segment of that cluster;
    ``min_confidence``: transferred grasps with confidence ≥ it (originals pass).
    """

    label: str | None = None
    min_robustness: float | None = None
    min_confidence: float | None = None
    kind: GraspKind | None = None
    cluster_id: int | None = None


#: No filter at all (a frozen instance, shared as the default argument).
NO_FILTER = GraspFilter()


@dataclass(frozen=True)
class GraspPage:
    """One page: ``items`` (grasp dicts, best first) and the cursor of the next page."""

    items: list[dict[str, Any]]
    next_cursor: str | None


# The array columns are read as raw bytes and decoded for a whole page at once
# (load_stacked): per-row decoding was most of the cost of a page of grasps.
_GRASP_COLUMNS = (
    Grasp.id,
    Grasp.mesh_id,
    Grasp.segment_id,
    Segment.cluster_id,
    Grasp.kind,
    Grasp.parent_id,
    Grasp.root_id,
    Grasp.c1_face,
    Grasp.c2_face,
    type_coerce(Grasp.barycentrics, LargeBinary).label("barycentrics"),
    type_coerce(Grasp.center, LargeBinary).label("center"),
    type_coerce(Grasp.axis, LargeBinary).label("axis"),
    Grasp.width,
    Grasp.robustness,
    Grasp.confidence,
    Grasp.created_at,
)


def _sort_key() -> Any:
    # Rendered as a literal, not a bound parameter: the expression must match the
    # index's text for Postgres to use it.
    return func.coalesce(Grasp.robustness, literal_column("-1.0"))


#: A grasp kind's JSON text (a dict look-up: ``Enum.value`` is a descriptor call).
_KIND_TEXT: dict[Any, str] = {
    **{k: k.value for k in GraspKind},
    **{k.value: k.value for k in GraspKind},
}


def grasp_dicts(rows: Sequence[Any]) -> list[dict[str, Any]]:
    """Rows of :data:`_GRASP_COLUMNS` as JSON-ready dicts (arrays as nested lists).

    Robot-ready: each contact carries its ``point`` (metres, mesh frame, the mesh's
    scale applied: ``center -+ width / 2 * axis``, :func:`segxfer.grasp.contact_points`)
    besides its face and barycentric coordinates, and each grasp its 4x4 gripper
    ``pose`` (:func:`segxfer.grasp.grasp_poses`, :data:`segxfer.grasp.POSE_CONVENTION`),
    both computed for the whole page at once.

    The rows are unpacked by position, in :data:`_GRASP_COLUMNS`' order: a result
    row's attribute access by name cost about 0.3 µs each, 650 of them per page of
    50 — more than the arrays' decoding.
    """
    if not rows:
        return []
    columns = list(zip(*rows, strict=True))
    (ids, mesh_ids, segment_ids, cluster_ids, kinds, parent_ids, root_ids, c1_faces) = columns[:8]
    c2_faces, bary_blobs, center_blobs, axis_blobs = columns[8:12]
    widths, robustness, confidence, created_at = columns[12:]
    bary = load_stacked(bary_blobs, (2, 3)).tolist()
    centers = load_stacked(center_blobs, (3,))
    axes = load_stacked(axis_blobs, (3,))
    points = contact_points(centers, axes, np.asarray(widths, dtype=np.float64)).tolist()
    poses = grasp_poses(centers, axes).tolist()
    center, axis = centers.tolist(), axes.tolist()
    kind_text = _KIND_TEXT
    return [
        {
            "id": ids[i],
            "mesh_id": mesh_ids[i],
            "segment_id": segment_ids[i],
            "cluster_id": cluster_ids[i],
            "kind": kind_text.get(kinds[i], kinds[i]),
            "parent_id": parent_ids[i],
            "root_id": root_ids[i],
            "contacts": [
                {"face": c1_faces[i], "barycentric": bary[i][0], "point": points[i][0]},
                {"face": c2_faces[i], "barycentric": bary[i][1], "point": points[i][1]},
            ],
            "center": center[i],
            "axis": axis[i],
            "width": widths[i],
            "pose": poses[i],
            "robustness": robustness[i],
            "confidence": confidence[i],
            "created_at": created_at[i],
        }
        for i in range(len(ids))
    ]


def _grasp_select() -> Any:
    return select(*_GRASP_COLUMNS).outerjoin(Segment, Segment.id == Grasp.segment_id)


@lru_cache(maxsize=128)
def _list_statement(
    by_mesh: bool,
    label: bool,
    min_robustness: bool,
    kind: bool,
    cluster: bool,
    cursor: bool,
    min_confidence: bool = False,
) -> Any:
    """The grasp-list SELECT for one combination of filters, with bound parameters.

    Built once per combination and reused: constructing the statement (and its cache
    key) cost about as much as running it.
    """
    q = _grasp_select()
    if by_mesh:
        q = q.where(Grasp.mesh_id == bindparam("mesh_id"))
    else:
        q = q.where(
            Grasp.mesh_id.in_(select(Mesh.id).where(Mesh.category_id == bindparam("category_id")))
        )
    if kind:
        q = q.where(Grasp.kind == bindparam("kind"))
    if min_robustness:
        q = q.where(Grasp.robustness >= bindparam("min_robustness"))
    if cluster:
        q = q.where(Segment.cluster_id == bindparam("cluster_id"))
    if min_confidence:
        q = q.where(
            or_(
                Grasp.kind != GraspKind.TRANSFERRED,
                Grasp.confidence >= bindparam("min_confidence"),
            )
        )
    if label:
        q = q.where(
            exists().where(and_(Label.grasp_id == Grasp.id, Label.name == bindparam("label")))
        )
    key = _sort_key()
    if cursor:
        q = q.where(
            tuple_(key, Grasp.id)
            < tuple_(bindparam("after_key", type_=Float), bindparam("after_id", type_=Integer))
        )
    return q.order_by(key.desc(), Grasp.id.desc()).limit(bindparam("n", type_=Integer))


def list_grasps(
    session: Session,
    *,
    mesh_id: int | None = None,
    category_id: int | None = None,
    filters: GraspFilter = NO_FILTER,
    limit: int = 50,
    cursor: str | None = None,
) -> GraspPage:
    """Grasps of one mesh (``mesh_id``) or of a whole category, best first, paged.

    ``limit`` ≥ 1 rows per page (the caller caps it); ``cursor`` from a previous page's
    ``next_cursor``. Raises :class:`CursorError` for a cursor it cannot read.
    """
    if (mesh_id is None) == (category_id is None):
        raise ValueError("give exactly one of mesh_id and category_id")
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    params: dict[str, Any] = {"n": limit + 1}
    if mesh_id is not None:
        params["mesh_id"] = mesh_id
    else:
        params["category_id"] = category_id
    if filters.kind is not None:
        params["kind"] = GraspKind(filters.kind).value
    if filters.min_robustness is not None:
        params["min_robustness"] = float(filters.min_robustness)
    if filters.cluster_id is not None:
        params["cluster_id"] = filters.cluster_id
    if filters.min_confidence is not None:
        params["min_confidence"] = float(filters.min_confidence)
    if filters.label is not None:
        params["label"] = filters.label
    if cursor is not None:
        params["after_key"], params["after_id"] = decode_cursor(cursor)
    stmt = _list_statement(
        mesh_id is not None,
        filters.label is not None,
        filters.min_robustness is not None,
        filters.kind is not None,
        filters.cluster_id is not None,
        cursor is not None,
        filters.min_confidence is not None,
    )
    # On the session's connection, not session.execute: a Core statement needs none of
    # the ORM's execution layer (about 0.1 ms of a 1.5 ms request).
    rows = session.connection().execute(stmt, params).all()
    more = len(rows) > limit
    rows = rows[:limit]
    next_cursor = encode_cursor(rows[-1].robustness, rows[-1].id) if more else None
    return GraspPage(grasp_dicts(rows), next_cursor)


def get_grasp_dict(session: Session, grasp_id: int) -> dict[str, Any] | None:
    """One grasp as a dict (see :func:`grasp_dicts`), or ``None``."""
    row = session.execute(_grasp_select().where(Grasp.id == grasp_id)).one_or_none()
    return None if row is None else grasp_dicts([row])[0]


def transfer_dict(t: Transfer) -> dict[str, Any]:
    """A transfer row as a JSON-ready dict (``transform`` as a 4×4 nested list)."""
    return {
        "id": t.id,
        "source_grasp_id": t.source_grasp_id,
        "result_grasp_id": t.result_grasp_id,
        "target_mesh_id": t.target_mesh_id,
        "source_segment_id": t.source_segment_id,
        "target_segment_id": t.target_segment_id,
        "method": t.method,
        "contacts": t.contacts,
        "transform": None if t.transform is None else np.asarray(t.transform).tolist(),
        "lcp": t.lcp,
        "rms": t.rms,
        "path": t.path,
        "status": "succeeded" if t.reason is None else "failed",
        "reason": t.reason,
        "repaired": bool(t.repaired),
        "fallback": t.fallback,
        "seconds": t.seconds,
        "created_at": t.created_at,
    }


def provenance_up(session: Session, grasp_id: int, max_depth: int = 64) -> list[dict[str, Any]]:
    """The chain from a grasp to the original of its lineage, nearest first.

    Each step is ``{"grasp": <the parent grasp dict>, "transfer": <the transfer that
    made the child from it>}``; empty for an original grasp.
    """
    chain: list[dict[str, Any]] = []
    current = grasp_id
    for _ in range(max_depth):
        t = session.scalars(select(Transfer).where(Transfer.result_grasp_id == current)).first()
        if t is None:
            break
        parent = get_grasp_dict(session, t.source_grasp_id)
        chain.append({"grasp": parent, "transfer": transfer_dict(t)})
        current = t.source_grasp_id
    return chain


def lineage_descendants(
    session: Session, grasp_id: int, max_depth: int = 64
) -> list[dict[str, Any]]:
    """Every grasp transferred from this one, directly or through others (breadth first).

    Each item is ``{"grasp": <dict>, "transfer": <dict>, "depth": 1, 2, ...}``.
    """
    out: list[dict[str, Any]] = []
    frontier = [grasp_id]
    for depth in range(1, max_depth + 1):
        if not frontier:
            break
        transfers = list(
            session.scalars(
                select(Transfer)
                .where(
                    Transfer.source_grasp_id.in_(frontier), Transfer.result_grasp_id.is_not(None)
                )
                .order_by(Transfer.id)
            )
        )
        ids = [t.result_grasp_id for t in transfers]
        rows = session.execute(_grasp_select().where(Grasp.id.in_(ids))).all()
        by_id = {d["id"]: d for d in grasp_dicts(rows)}
        for t in transfers:
            out.append(
                {"grasp": by_id[t.result_grasp_id], "transfer": transfer_dict(t), "depth": depth}
            )
        frontier = [i for i in ids if i is not None]
    return out


def category_counts(session: Session, category_id: int) -> dict[str, int]:
    """``{"meshes", "segmented_meshes", "segments", "clusters", "grasps", "transferred_grasps",
    "active_jobs"}`` of a category."""
    mesh_ids = select(Mesh.id).where(Mesh.category_id == category_id)
    seg_ids = select(Segmentation.id).where(Segmentation.mesh_id.in_(mesh_ids))

    def count(q: Any) -> int:
        return int(session.scalar(q) or 0)

    active = count(
        select(func.count(Job.id)).where(
            Job.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]),
            Job.category_id == category_id,
        )
    )
    return {
        "meshes": count(select(func.count()).select_from(mesh_ids.subquery())),
        "segmented_meshes": count(select(func.count()).select_from(seg_ids.subquery())),
        "segments": count(
            select(func.count(Segment.id)).where(Segment.segmentation_id.in_(seg_ids))
        ),
        "clusters": count(select(func.count(Cluster.id)).where(Cluster.category_id == category_id)),
        "grasps": count(select(func.count(Grasp.id)).where(Grasp.mesh_id.in_(mesh_ids))),
        "transferred_grasps": count(
            select(func.count(Grasp.id)).where(
                Grasp.mesh_id.in_(mesh_ids), Grasp.kind == GraspKind.TRANSFERRED
            )
        ),
        "active_jobs": active,
    }


#: The jobs that segment (and cluster) a category's meshes.
_SEGMENTING_KINDS = (JobKind.SEGMENT_CATEGORY.value, JobKind.ADD_MESH.value)


def _stage(done: bool, job: Any | None) -> dict[str, Any]:
    """One stage: a job still working on it wins over ``done`` (a re-segmentation, a
    re-alignment); else ``done``; else the last job's end (failed, cancelled); else
    ``not_started``."""
    active = job is not None and job.status in (JobStatus.QUEUED, JobStatus.RUNNING)
    if done and not active:
        return {"state": "done", "job_id": job.id if job is not None else None, "progress": 1.0}
    if job is None or (job.status == JobStatus.SUCCEEDED and not done):
        return {"state": "not_started", "job_id": None, "progress": None}
    return {"state": JobStatus(job.status).value, "job_id": job.id, "progress": job.progress}


def category_stages(
    session: Session, category: Category, counts: dict[str, int]
) -> dict[str, dict[str, Any]]:
    """Which stages of ``category`` are done: ``{"segmented", "clustered", "aligned"}``,
    each ``{"state", "job_id", "progress"}`` (:class:`segxferd.api.schemas.StageOut`).

    ``counts`` is :func:`category_counts` of the category. Segmented: every mesh has a
    segmentation; clustered: that, and the category ``ready`` (one job,
    ``segment_category`` or ``add_mesh``, does both); aligned: clustered, and the
    category's last ``align_category`` job succeeded. The job of a stage is the oldest
    queued or running job of its kinds, else the last one.
    """

    def of_category(kinds: Sequence[str]) -> Any:
        return select(Job.id, Job.status, Job.progress).where(
            Job.kind.in_(kinds), Job.category_id == category.id
        )

    def newest(kinds: Sequence[str]) -> Any:
        # One look-up per kind: each is the last entry of the (category_id, kind, id)
        # index, where Postgres plans "kind IN (…) ORDER BY id DESC LIMIT 1" as a
        # backward walk of the whole table from its newest row.
        rows = [
            session.execute(of_category([kind]).order_by(Job.id.desc()).limit(1)).first()
            for kind in kinds
        ]
        return max((r for r in rows if r is not None), key=lambda r: r.id, default=None)

    active = (JobStatus.QUEUED, JobStatus.RUNNING)
    seg_job = session.execute(
        of_category(_SEGMENTING_KINDS).where(Job.status.in_(active)).order_by(Job.id).limit(1)
    ).first() or newest(_SEGMENTING_KINDS)
    align_job = newest([JobKind.ALIGN_CATEGORY.value])
    segmented = counts["meshes"] > 0 and counts["segmented_meshes"] == counts["meshes"]
    clustered = segmented and CategoryStatus(category.status) == CategoryStatus.READY
    aligned = clustered and align_job is not None and align_job.status == JobStatus.SUCCEEDED
    return {
        "segmented": _stage(segmented, seg_job),
        "clustered": _stage(clustered, seg_job),
        "aligned": _stage(aligned, align_job),
    }


def category_rows(
    session: Session, *, limit: int, after_id: int | None = None
) -> tuple[list[Category], int | None]:
    """Categories in id order after ``after_id``; and the next ``after_id`` or None."""
    q = select(Category).order_by(Category.id).limit(limit + 1)
    if after_id is not None:
        q = q.where(Category.id > after_id)
    rows = list(session.scalars(q))
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1].id if more else None)


def mesh_rows(
    session: Session, category_id: int, *, limit: int, after_id: int | None = None
) -> tuple[list[Mesh], int | None]:
    """A category's meshes in id order after ``after_id``; and the next ``after_id`` or None."""
    q = select(Mesh).where(Mesh.category_id == category_id).order_by(Mesh.id).limit(limit + 1)
    if after_id is not None:
        q = q.where(Mesh.id > after_id)
    rows = list(session.scalars(q))
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1].id if more else None)


def job_rows(
    session: Session,
    *,
    limit: int,
    before_id: int | None = None,
    status: JobStatus | None = None,
    kind: str | None = None,
    category_id: int | None = None,
) -> tuple[list[Job], int | None]:
    """Jobs newest first (ids below ``before_id``), filtered by ``status``, ``kind`` and
    their ``category_id``; and the next ``before_id`` or None."""
    q = select(Job).order_by(Job.id.desc()).limit(limit + 1)
    if status is not None:
        q = q.where(Job.status == status)
    if kind is not None:
        q = q.where(Job.kind == kind)
    if category_id is not None:
        q = q.where(Job.category_id == category_id)
    if before_id is not None:
        q = q.where(Job.id < before_id)
    rows = list(session.scalars(q))
    more = len(rows) > limit
    rows = rows[:limit]
    return rows, (rows[-1].id if more else None)


def transfers_from(session: Session, grasp_id: int) -> list[Transfer]:
    """Every transfer attempted from a grasp, failures included, in id order."""
    return list(
        session.scalars(
            select(Transfer).where(Transfer.source_grasp_id == grasp_id).order_by(Transfer.id)
        )
    )


@dataclass(frozen=True)
class ClusterMembers:
    """A cluster row with the ids of its segments and its labels (id order)."""

    cluster: Cluster
    segment_ids: list[int]
    labels: list[Label]


def category_clusters(session: Session, category_id: int) -> list[ClusterMembers]:
    """The clusters of a category in index order, each with its segments and labels."""
    rows = list(
        session.scalars(
            select(Cluster).where(Cluster.category_id == category_id).order_by(Cluster.index)
        )
    )
    ids = [c.id for c in rows]
    members: dict[int, list[int]] = {i: [] for i in ids}
    labels: dict[int, list[Label]] = {i: [] for i in ids}
    if ids:
        for seg_id, cluster_id in session.execute(
            select(Segment.id, Segment.cluster_id)
            .where(Segment.cluster_id.in_(ids))
            .order_by(Segment.id)
        ):
            members[cluster_id].append(seg_id)
        for label in session.scalars(
            select(Label).where(Label.cluster_id.in_(ids)).order_by(Label.id)
        ):
            labels[label.cluster_id].append(label)
    return [ClusterMembers(c, members[c.id], labels[c.id]) for c in rows]
