"""Task and affordance labels, and their propagation along lineages and clusters.

A *direct* label (``origin_label_id`` NULL) is one a person put on a grasp (kind
``task``) or on a cluster (kind ``affordance``). Its *propagated* copies are task or
affordance labels on grasps whose ``origin_label_id`` names the direct label:

- a task label on grasp ``g`` is copied to every other grasp of ``g``'s lineage (root
  ``R = g.root_id or g.id``; lineage ``id = R OR root_id = R``), so it reaches the source
  and everything transferred from it;
- an affordance label on cluster ``c`` is copied to every grasp whose segment is in
  ``c``.

Copies always point at the direct label (never at another copy) and are deleted with it
(``ON DELETE CASCADE`` on ``labels.origin_label_id``; :func:`remove_label` also deletes
them explicitly and counts them). A grasp may carry the same name from several origins
(e.g. its own direct ``"pour"`` and a copy of a sibling's), one row per origin.

Like :mod:`segxferd.store.repo`, every function takes a :class:`~sqlalchemy.orm.Session`
and acts in the caller's transaction (flush, never commit). Copies are written with one
``INSERT ... SELECT`` per statement, skipping rows that exist (``NOT EXISTS``, plus ``ON
CONFLICT DO NOTHING`` on SQLite and Postgres against a concurrent writer), so every call
is idempotent. Those bulk statements bypass the ORM: a ``Grasp.labels`` collection loaded
earlier in the same session is not refreshed (query again, e.g. :func:`labels_of_grasp`).
"""

from __future__ import annotations

import logging
import unicodedata
from collections.abc import Iterable, Sequence
from typing import TypeVar

from sqlalchemy import (
    ColumnElement,
    Select,
    and_,
    delete,
    exists,
    func,
    insert,
    literal,
    or_,
    select,
)
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, aliased, selectinload

from segxferd.errors import (
    ClusterNotFoundError,
    LabelError,
    LabelNotFoundError,
    PropagatedLabelError,
)
from segxferd.store.models import (
    Cluster,
    Grasp,
    Label,
    LabelKind,
    LabelTarget,
    Segment,
    UTCDateTime,
    utcnow,
)
from segxferd.store.repo import get_grasp

__all__ = [
    "MAX_NAME_LENGTH",
    "add_cluster_label",
    "add_grasp_label",
    "get_label",
    "inherit_labels",
    "label_names_of",
    "labels_of_cluster",
    "labels_of_grasp",
    "list_labels",
    "propagated_count",
    "remove_label",
    "validate_label_name",
]

log = logging.getLogger(__name__)

#: Longest label name (characters, after stripping), the width of ``labels.name``.
MAX_NAME_LENGTH = 100

#: Grasp ids per statement in :func:`inherit_labels` (below SQLite's variable limit).
_CHUNK = 500

_LABELS = Label.__table__
_E = TypeVar("_E", LabelKind, LabelTarget)
_COPY_COLUMNS = ["target", "grasp_id", "name", "kind", "origin_label_id", "created_at"]


def validate_label_name(name: str) -> str:
    """``name`` stripped; raises :class:`LabelError` unless 1-100 chars, no control chars."""
    if not isinstance(name, str):
        raise LabelError(f"label name must be a string, got {type(name).__name__}")
    stripped = name.strip()
    if not stripped:
        raise LabelError("label name must not be empty")
    if len(stripped) > MAX_NAME_LENGTH:
        raise LabelError(
            f"label name is {len(stripped)} characters long; at most {MAX_NAME_LENGTH} allowed"
        )
    for i, ch in enumerate(stripped):
        if unicodedata.category(ch) in ("Cc", "Cs"):
            raise LabelError(
                f"label name contains control character U+{ord(ch):04X} at position {i}"
            )
    return stripped


# ---------------------------------------------------------------------- lookups


def _cluster(session: Session, cluster_id: int) -> Cluster:
    cluster = session.get(Cluster, cluster_id)
    if cluster is None:
        raise ClusterNotFoundError(cluster_id)
    return cluster


def get_label(session: Session, label_id: int) -> Label:
    """The label with ``label_id``; raises :class:`LabelNotFoundError`."""
    label = session.get(Label, label_id)
    if label is None:
        raise LabelNotFoundError(label_id)
    return label


def labels_of_grasp(session: Session, grasp_id: int) -> list[Label]:
    """Every label on a grasp, direct ones first, then by id; ``origin`` loaded.

    Raises :class:`GraspNotFoundError` for an unknown grasp.
    """
    get_grasp(session, grasp_id)
    return list(
        session.scalars(
            select(Label)
            .where(Label.grasp_id == grasp_id)
            .options(selectinload(Label.origin))
            .order_by(Label.origin_label_id.is_not(None), Label.id)
        )
    )


def labels_of_cluster(session: Session, cluster_id: int) -> list[Label]:
    """The (direct, affordance) labels on a cluster by id; :class:`ClusterNotFoundError`."""
    _cluster(session, cluster_id)
    return list(
        session.scalars(select(Label).where(Label.cluster_id == cluster_id).order_by(Label.id))
    )


def label_names_of(session: Session, grasp_ids: Sequence[int]) -> dict[int, list[str]]:
    """``{grasp id: sorted distinct label names}`` for every id in ``grasp_ids``."""
    names: dict[int, set[str]] = {int(i): set() for i in grasp_ids}
    for ids in _chunks(names):
        for grasp_id, name in session.execute(
            select(Label.grasp_id, Label.name).where(Label.grasp_id.in_(ids))
        ):
            names[grasp_id].add(name)
    return {i: sorted(n) for i, n in names.items()}


def propagated_count(session: Session, label_id: int) -> int:
    """How many copies of the label its propagation made."""
    n = session.scalar(select(func.count(Label.id)).where(Label.origin_label_id == label_id))
    return int(n or 0)


def list_labels(
    session: Session,
    *,
    name: str | None = None,
    kind: LabelKind | str | None = None,
    target: LabelTarget | str | None = None,
    direct_only: bool = True,
    limit: int,
    after_id: int | None = None,
) -> list[Label]:
    """Up to ``limit`` labels in id order after ``after_id`` (the cursor: last id seen).

    Filters: exact ``name`` (stripped; a name no label could have matches nothing),
    ``kind`` (``task``/``affordance``), ``target`` (``grasp``/``cluster``);
    ``direct_only`` (default) leaves out propagated copies. Raises :class:`LabelError`
    for a bad ``kind``/``target`` or ``limit < 1``.
    """
    if limit < 1:
        raise LabelError(f"limit must be at least 1, got {limit}")
    stmt = select(Label)
    if name is not None:
        try:
            name = validate_label_name(name)
        except LabelError:
            return []  # no label can have that name
        stmt = stmt.where(Label.name == name)
    if kind is not None:
        stmt = stmt.where(Label.kind == _enum_value(LabelKind, kind, "kind"))
    if target is not None:
        stmt = stmt.where(Label.target == _enum_value(LabelTarget, target, "target"))
    if direct_only:
        stmt = stmt.where(Label.origin_label_id.is_(None))
    if after_id is not None:
        stmt = stmt.where(Label.id > after_id)
    return list(session.scalars(stmt.order_by(Label.id).limit(limit)))


def _enum_value(cls: type[_E], value: _E | str, field: str) -> _E:
    try:
        return cls(value)
    except ValueError:
        allowed = ", ".join(m.value for m in cls)
        raise LabelError(f"{field} must be one of {allowed}, got {value!r}") from None


# ---------------------------------------------------------------------- writes


def _insert_copies(session: Session, rows: Select) -> int:
    """Run ``INSERT INTO labels (...) <rows>``, skipping conflicts; rows added.

    ``rows`` selects ``(target, grasp_id, name, kind, origin_label_id, created_at)`` and
    already leaves out existing copies.
    """
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        stmt = postgresql.insert(_LABELS).from_select(_COPY_COLUMNS, rows).on_conflict_do_nothing()
    elif dialect == "sqlite":
        stmt = sqlite.insert(_LABELS).from_select(_COPY_COLUMNS, rows).on_conflict_do_nothing()
    else:
        stmt = insert(_LABELS).from_select(_COPY_COLUMNS, rows)
    session.flush()
    result = session.execute(stmt.execution_options(preserve_rowcount=True))
    return max(int(result.rowcount or 0), 0)


def _copy_columns(
    grasp_id: ColumnElement, name: ColumnElement, kind: LabelKind, origin_id: ColumnElement
) -> list[ColumnElement]:
    return [
        literal(LabelTarget.GRASP.value),
        grasp_id,
        name,
        literal(kind.value),
        origin_id,
        literal(utcnow(), UTCDateTime()),
    ]


def _missing(grasp_id: ColumnElement, origin_id: ColumnElement) -> ColumnElement[bool]:
    """No copy of label ``origin_id`` on grasp ``grasp_id`` yet."""
    have = aliased(Label, name="have")
    return ~exists().where(have.grasp_id == grasp_id, have.origin_label_id == origin_id)


def _lineage(grasp: type[Grasp], root: ColumnElement | int) -> ColumnElement[bool]:
    return or_(grasp.id == root, grasp.root_id == root)


def _add_direct(session: Session, label: Label, existing: Select) -> tuple[Label, bool]:
    """Insert ``label`` in a SAVEPOINT unless ``existing`` finds one; (label, created)."""
    found = session.scalars(existing).one_or_none()
    if found is not None:
        return found, False
    try:
        with session.begin_nested():
            session.add(label)
    except IntegrityError:  # a concurrent writer added the same label
        found = session.scalars(existing).one_or_none()
        if found is None:
            raise
        return found, False
    return label, True


def add_grasp_label(session: Session, grasp_id: int, name: str) -> Label:
    """Label a grasp with a task; copies reach every other grasp of its lineage.

    Returns the direct label. Idempotent: the same name on the same grasp again returns
    the existing label (and only adds copies that are missing). Raises
    :class:`GraspNotFoundError` or :class:`LabelError` (bad name).
    """
    name = validate_label_name(name)
    grasp = get_grasp(session, grasp_id)
    label, created = _add_direct(
        session,
        Label(target=LabelTarget.GRASP, grasp_id=grasp.id, name=name, kind=LabelKind.TASK),
        select(Label).where(
            Label.grasp_id == grasp.id, Label.name == name, Label.origin_label_id.is_(None)
        ),
    )
    root = grasp.root_id if grasp.root_id is not None else grasp.id
    g = aliased(Grasp, name="g")
    rows = select(*_copy_columns(g.id, literal(name), LabelKind.TASK, literal(label.id))).where(
        _lineage(g, root), g.id != grasp.id, _missing(g.id, literal(label.id))
    )
    n = _insert_copies(session, rows)
    log.info(
        "task label %d %r on grasp %d (%s): %d copies added in lineage %d",
        label.id,
        name,
        grasp.id,
        "new" if created else "existing",
        n,
        root,
    )
    return label


def add_cluster_label(session: Session, cluster_id: int, name: str) -> Label:
    """Label a cluster with an affordance; copies reach every grasp on its segments.

    Returns the direct label; idempotent like :func:`add_grasp_label`. Raises
    :class:`ClusterNotFoundError` or :class:`LabelError` (bad name).
    """
    name = validate_label_name(name)
    cluster = _cluster(session, cluster_id)
    label, created = _add_direct(
        session,
        Label(
            target=LabelTarget.CLUSTER,
            cluster_id=cluster.id,
            name=name,
            kind=LabelKind.AFFORDANCE,
        ),
        select(Label).where(Label.cluster_id == cluster.id, Label.name == name),
    )
    g = aliased(Grasp, name="g")
    rows = (
        select(*_copy_columns(g.id, literal(name), LabelKind.AFFORDANCE, literal(label.id)))
        .join(Segment, Segment.id == g.segment_id)
        .where(Segment.cluster_id == cluster.id, _missing(g.id, literal(label.id)))
    )
    n = _insert_copies(session, rows)
    log.info(
        "affordance label %d %r on cluster %d (%s): %d grasp copies added",
        label.id,
        name,
        cluster.id,
        "new" if created else "existing",
        n,
    )
    return label


def _chunks(ids: Iterable[int]) -> Iterable[list[int]]:
    unique = sorted({int(i) for i in ids})
    for start in range(0, len(unique), _CHUNK):
        yield unique[start : start + _CHUNK]


def inherit_labels(session: Session, grasp_ids: Sequence[int]) -> int:
    """Give new grasps the copies they should carry; rows added.

    For each grasp: a copy of every direct task label on another grasp of its lineage,
    and of every direct affordance label on its segment's cluster, unless it has that
    copy already (so repeating the call adds nothing). Call after the grasps are
    inserted (flushed) in this transaction; unknown ids are ignored.
    """
    added = 0
    g = aliased(Grasp, name="g")
    h = aliased(Grasp, name="h")
    d = aliased(Label, name="d")
    for chunk in _chunks(grasp_ids):
        root = func.coalesce(g.root_id, g.id)
        tasks = (
            select(*_copy_columns(g.id, d.name, LabelKind.TASK, d.id))
            .select_from(g)
            .join(h, and_(_lineage(h, root), h.id != g.id))
            .join(d, d.grasp_id == h.id)
            .where(
                g.id.in_(chunk),
                d.origin_label_id.is_(None),
                d.target == LabelTarget.GRASP,
                d.kind == LabelKind.TASK,
                _missing(g.id, d.id),
            )
        )
        added += _insert_copies(session, tasks)
        affordances = (
            select(*_copy_columns(g.id, d.name, LabelKind.AFFORDANCE, d.id))
            .select_from(g)
            .join(Segment, Segment.id == g.segment_id)
            .join(d, d.cluster_id == Segment.cluster_id)
            .where(
                g.id.in_(chunk),
                d.origin_label_id.is_(None),
                d.target == LabelTarget.CLUSTER,
                _missing(g.id, d.id),
            )
        )
        added += _insert_copies(session, affordances)
    log.info("inherited %d label copies onto %d grasps", added, len(set(grasp_ids)))
    return added


def remove_label(session: Session, label_id: int) -> int:
    """Delete a direct label and every copy propagated from it; rows deleted (itself incl.).

    Raises :class:`LabelNotFoundError`, or :class:`PropagatedLabelError` for a
    propagated copy (remove its origin instead).
    """
    label = get_label(session, label_id)
    if label.origin_label_id is not None:
        raise PropagatedLabelError(label_id, label.origin_label_id)
    session.flush()
    copies = session.execute(
        delete(Label)
        .where(Label.origin_label_id == label_id)
        .execution_options(synchronize_session="fetch")
    )
    n = max(int(copies.rowcount or 0), 0)
    session.delete(label)
    session.flush()
    log.info("removed label %d %r and %d propagated copies", label_id, label.name, n)
    return n + 1
