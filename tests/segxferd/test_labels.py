"""Labels: task labels along lineages, affordance labels from clusters, removal, errors.

Each test runs on SQLite and on a fresh Postgres schema (the shared ``_db`` fixtures).
The store is built by hand: three box meshes, two clusters, and a lineage

    O (mesh a, cluster 0) ─┬─ C1 (mesh b, cluster 0) ── GC (mesh c, cluster 1)
                           └─ C2 (mesh c, cluster 0)

plus an unrelated original U (mesh b, cluster 1) and a grasp without a segment.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import trimesh
from sqlalchemy import event, func, insert, select
from sqlalchemy.orm import Session, sessionmaker

from segxferd.errors import (
    ClusterNotFoundError,
    GraspNotFoundError,
    Invalid,
    LabelError,
    LabelNotFoundError,
    PropagatedLabelError,
)
from segxferd.store.db import session_scope
from segxferd.store.labels import (
    add_cluster_label,
    add_grasp_label,
    inherit_labels,
    labels_of_cluster,
    labels_of_grasp,
    list_labels,
    remove_label,
    validate_label_name,
)
from segxferd.store.models import (
    Category,
    Cluster,
    Grasp,
    GraspKind,
    Label,
    LabelKind,
    LabelTarget,
    Mesh,
    Segment,
    Segmentation,
)

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


def _mesh(category: Category, name: str) -> Mesh:
    box = trimesh.creation.box()
    vertices = np.asarray(box.vertices, dtype=np.float64)
    faces = np.asarray(box.faces, dtype=np.int64)
    data = name.encode() + vertices.tobytes()
    return Mesh(
        category=category,
        name=name,
        sha256=hashlib.sha256(data).hexdigest(),
        format="off",
        n_vertices=len(vertices),
        n_faces=len(faces),
        bbox_min=vertices.min(axis=0),
        bbox_max=vertices.max(axis=0),
        data=data,
        vertices=vertices,
        faces=faces,
    )


def _segment(segmentation: Segmentation, index: int, cluster: Cluster) -> Segment:
    return Segment(
        segmentation=segmentation,
        index=index,
        area=1.0,
        perimeter=1.0,
        cut_cost=0.1,
        eigenvalues=np.array([3.0, 2.0, 1.0]),
        descriptor=np.zeros(384),
        cluster=cluster,
    )


def _grasp_row(mesh_id: int, segment_id: int | None, parent: int | None, root: int | None):
    return {
        "mesh_id": mesh_id,
        "segment_id": segment_id,
        "kind": GraspKind.TRANSFERRED if parent is not None else GraspKind.HUMAN,
        "parent_id": parent,
        "root_id": root,
        "c1_face": 0,
        "c2_face": 1,
        "barycentrics": np.full((2, 3), 1 / 3),
        "center": np.zeros(3),
        "axis": np.array([1.0, 0.0, 0.0]),
        "width": 0.02,
    }


def _add_grasp(s: Session, mesh_id: int, segment_id: int | None, parent=None, root=None) -> int:
    g = Grasp(**_grasp_row(mesh_id, segment_id, parent, root))
    s.add(g)
    s.flush()
    return g.id


def _build(factory: SM) -> dict[str, int]:
    """The store of the module docstring; the ids by name."""
    with session_scope(factory) as s:
        cat = Category(name="boxes")
        k0, k1 = Cluster(category=cat, index=0), Cluster(category=cat, index=1)
        meshes = {n: _mesh(cat, n) for n in "abc"}
        segs = {}
        for n, m in meshes.items():
            seg = Segmentation(mesh=m, labels=np.zeros(12, np.int64), params={})
            segs[n + "0"] = _segment(seg, 0, k0)
            segs[n + "1"] = _segment(seg, 1, k1)
        s.add(cat)
        s.flush()
        ids = {"k0": k0.id, "k1": k1.id} | {n: m.id for n, m in meshes.items()}
        ids |= {f"seg_{n}": seg.id for n, seg in segs.items()}
        o = _add_grasp(s, ids["a"], ids["seg_a0"])
        c1 = _add_grasp(s, ids["b"], ids["seg_b0"], o, o)
        c2 = _add_grasp(s, ids["c"], ids["seg_c0"], o, o)
        gc = _add_grasp(s, ids["c"], ids["seg_c1"], c1, o)
        u = _add_grasp(s, ids["b"], ids["seg_b1"])
        loose = _add_grasp(s, ids["a"], None)
        return ids | {"O": o, "C1": c1, "C2": c2, "GC": gc, "U": u, "loose": loose}


def _rows(factory: SM) -> list[tuple]:
    """Every label as (grasp_id, cluster_id, name, kind, origin_label_id), sorted."""
    with factory() as s:
        rows = s.execute(
            select(Label.grasp_id, Label.cluster_id, Label.name, Label.kind, Label.origin_label_id)
        ).all()
    return sorted((tuple(r) for r in rows), key=repr)


def _count(factory: SM) -> int:
    with factory() as s:
        return s.scalar(select(func.count()).select_from(Label))


def test_task_label_reaches_the_whole_lineage(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        label = add_grasp_label(s, ids["C1"], "  pour ")
        direct = label.id
        assert (label.name, label.kind, label.target) == ("pour", LabelKind.TASK, LabelTarget.GRASP)
        assert label.origin_label_id is None and label.grasp_id == ids["C1"]
    lineage = [ids[n] for n in ("O", "C1", "C2", "GC")]
    expected = sorted(
        [(g, None, "pour", LabelKind.TASK, None if g == ids["C1"] else direct) for g in lineage],
        key=repr,
    )
    assert _rows(factory) == expected  # U and the loose grasp get nothing

    with factory() as s:
        got = labels_of_grasp(s, ids["GC"])
        assert [(lb.name, lb.origin_label_id) for lb in got] == [("pour", direct)]
        assert got[0].origin is not None and got[0].origin.grasp_id == ids["C1"]
        assert labels_of_grasp(s, ids["U"]) == []

    # idempotent: the same label again is the same row, and nothing is added
    with session_scope(factory) as s:
        assert add_grasp_label(s, ids["C1"], "pour").id == direct
        assert inherit_labels(s, lineage) == 0
    assert _rows(factory) == expected

    with session_scope(factory) as s:
        assert remove_label(s, direct) == 4
    assert _count(factory) == 0


def test_same_name_from_two_grasps_keeps_one_copy_per_origin(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        on_o = add_grasp_label(s, ids["O"], "pour").id
        on_c2 = add_grasp_label(s, ids["C2"], "pour").id
        add_grasp_label(s, ids["O"], "hand-over")
    with factory() as s:
        got = labels_of_grasp(s, ids["O"])
        assert [(lb.name, lb.origin_label_id) for lb in got] == [
            ("pour", None),
            ("hand-over", None),
            ("pour", on_c2),
        ]
    assert _count(factory) == 4 + 4 + 4
    with session_scope(factory) as s:
        assert remove_label(s, on_o) == 4
    with factory() as s:
        left = {(lb.grasp_id, lb.name, lb.origin_label_id) for lb in s.scalars(select(Label))}
    assert {(g, n, o) for g, n, o in left if n == "pour"} == {
        (ids["C2"], "pour", None),
        *((ids[n], "pour", on_c2) for n in ("O", "C1", "GC")),
    }


def test_cluster_label_reaches_grasps_on_its_segments_only(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        label = add_cluster_label(s, ids["k0"], "handle")
        direct = label.id
        assert (label.kind, label.target, label.cluster_id) == (
            LabelKind.AFFORDANCE,
            LabelTarget.CLUSTER,
            ids["k0"],
        )
    on_k0 = [ids[n] for n in ("O", "C1", "C2")]  # GC, U on cluster 1; loose on none
    expected = sorted(
        [(None, ids["k0"], "handle", LabelKind.AFFORDANCE, None)]
        + [(g, None, "handle", LabelKind.AFFORDANCE, direct) for g in on_k0],
        key=repr,
    )
    assert _rows(factory) == expected
    with session_scope(factory) as s:
        assert add_cluster_label(s, ids["k0"], "handle").id == direct
        assert inherit_labels(s, [ids[n] for n in ("O", "C1", "C2", "GC", "U", "loose")]) == 0
        assert [lb.id for lb in labels_of_cluster(s, ids["k0"])] == [direct]
        assert labels_of_cluster(s, ids["k1"]) == []
    assert _rows(factory) == expected
    with session_scope(factory) as s:
        assert remove_label(s, direct) == 4
    assert _count(factory) == 0


def test_inherit_labels_on_a_new_descendant(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        task = add_grasp_label(s, ids["C1"], "pour").id
        task2 = add_grasp_label(s, ids["O"], "stir").id
        add_grasp_label(s, ids["U"], "other lineage")
        aff = add_cluster_label(s, ids["k1"], "rim").id
        add_cluster_label(s, ids["k0"], "handle")
    with session_scope(factory) as s:
        new = _add_grasp(s, ids["a"], ids["seg_a1"], ids["GC"], ids["O"])  # cluster 1
        new2 = _add_grasp(s, ids["b"], None, ids["O"], ids["O"])  # no segment
        assert inherit_labels(s, [new, new, new2, 10**9]) == 3 + 2
    with factory() as s:
        got = {(lb.name, lb.kind, lb.origin_label_id) for lb in labels_of_grasp(s, new)}
        assert got == {
            ("pour", LabelKind.TASK, task),
            ("stir", LabelKind.TASK, task2),
            ("rim", LabelKind.AFFORDANCE, aff),
        }
        got2 = {(lb.name, lb.origin_label_id) for lb in labels_of_grasp(s, new2)}
        assert got2 == {("pour", task), ("stir", task2)}
    before = _rows(factory)
    with session_scope(factory) as s:
        assert inherit_labels(s, [new, new2]) == 0
        assert inherit_labels(s, []) == 0
        # labelling again tops up nothing either: the new grasps already carry the copies
        add_grasp_label(s, ids["C1"], "pour")
        add_cluster_label(s, ids["k1"], "rim")
    assert _rows(factory) == before
    with session_scope(factory) as s:
        assert remove_label(s, task) == 6  # C1 itself, O, C2, GC, new, new2


@contextmanager
def _statements(factory: SM) -> Iterator[list[str]]:
    engine = factory.kw["bind"]
    seen: list[str] = []

    def record(conn, cursor, statement, parameters, context, executemany) -> None:
        seen.append(statement)

    event.listen(engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", record)


def test_large_lineage_is_labelled_in_bulk(factory: SM) -> None:
    ids = _build(factory)
    n = 1200
    with session_scope(factory) as s:
        rows = [_grasp_row(ids["b"], ids["seg_b0"], ids["O"], ids["O"]) for _ in range(n)]
        s.execute(insert(Grasp), rows)
    with _statements(factory) as seen, session_scope(factory) as s:
        add_grasp_label(s, ids["O"], "pour")
    inserts = [q for q in seen if q.lstrip().upper().startswith("INSERT INTO LABELS")]
    assert len(inserts) == 2  # the direct label, then one INSERT ... SELECT
    with factory() as s:
        copies = s.scalar(select(func.count()).where(Label.origin_label_id.is_not(None)))
        assert copies == n + 3
        new = list(s.scalars(select(Grasp.id).where(Grasp.parent_id == ids["O"])))
    with session_scope(factory) as s:
        add_cluster_label(s, ids["k0"], "handle")
    with _statements(factory) as seen, session_scope(factory) as s:
        assert inherit_labels(s, new) == 0
    assert sum("INSERT INTO labels" in q for q in seen) == 2 * 3  # 2 per chunk of 500


def test_errors(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        direct = add_grasp_label(s, ids["O"], "pour").id
        copy = s.scalars(select(Label.id).where(Label.grasp_id == ids["C1"])).one()
    with factory() as s:
        with pytest.raises(
            PropagatedLabelError, match=rf"label {copy} was propagated from label {direct}"
        ):
            remove_label(s, copy)
        with pytest.raises(LabelNotFoundError, match="label 999999 not found"):
            remove_label(s, 999999)
        with pytest.raises(GraspNotFoundError, match="grasp 999999 not found") as info:
            add_grasp_label(s, 999999, "pour")
        assert info.value.grasp_id == 999999
        with pytest.raises(GraspNotFoundError):
            labels_of_grasp(s, 999999)
        with pytest.raises(ClusterNotFoundError, match="cluster 999999 not found"):
            add_cluster_label(s, 999999, "handle")
        with pytest.raises(ClusterNotFoundError):
            labels_of_cluster(s, 999999)
        for bad, reason in [
            ("", "empty"),
            ("   ", "empty"),
            ("x" * 101, "101 characters"),
            ("po\nur", "U+000A at position 2"),
            ("pour\x00", "U+0000"),
            ("tab\there", "U+0009"),
        ]:
            with pytest.raises(LabelError, match=re.escape(reason)):
                add_grasp_label(s, ids["O"], bad)
            with pytest.raises(LabelError, match=re.escape(reason)):
                add_cluster_label(s, ids["k0"], bad)
        assert issubclass(LabelError, Invalid)
        assert validate_label_name(" x" * 50) == ("x " * 50).strip()
        assert validate_label_name("y" * 100) == "y" * 100
        assert validate_label_name("verser 注ぐ") == "verser 注ぐ"
    assert _count(factory) == 4  # nothing else was written


def test_list_labels_filters_and_cursor(factory: SM) -> None:
    ids = _build(factory)
    with session_scope(factory) as s:
        pour = add_grasp_label(s, ids["O"], "pour").id
        stir = add_grasp_label(s, ids["U"], "stir").id
        handle = add_cluster_label(s, ids["k0"], "handle").id
    with factory() as s:
        assert [lb.id for lb in list_labels(s, limit=10)] == [pour, stir, handle]
        assert [lb.id for lb in list_labels(s, limit=2)] == [pour, stir]
        assert [lb.id for lb in list_labels(s, limit=2, after_id=stir)] == [handle]
        assert [lb.id for lb in list_labels(s, kind="affordance", limit=10)] == [handle]
        assert [lb.id for lb in list_labels(s, target=LabelTarget.GRASP, limit=10)] == [pour, stir]
        assert [lb.id for lb in list_labels(s, name=" stir ", limit=10)] == [stir]
        assert list_labels(s, name="st\x00ir", limit=10) == []  # impossible name: no match
        assert list_labels(s, name="", limit=10) == []
        everything = list_labels(s, direct_only=False, limit=100)
        assert len(everything) == 4 + 1 + 4
    assert _count(factory) == 4 + 1 + 4  # outside: a second session would wait for the first
    with factory() as s:
        copies = list_labels(s, name="pour", direct_only=False, limit=100)
        assert {lb.origin_label_id for lb in copies} == {None, pour}
        with pytest.raises(LabelError, match="kind must be one of task, affordance"):
            list_labels(s, kind="colour", limit=10)
        with pytest.raises(LabelError, match="target must be one of"):
            list_labels(s, target="mesh", limit=10)
        with pytest.raises(LabelError, match="limit must be at least 1, got 0"):
            list_labels(s, limit=0)


def test_deleting_a_labelled_grasp_removes_its_copies(factory: SM) -> None:
    """The schema's cascades: grasp → its direct label → the copies (origin FK)."""
    ids = _build(factory)
    with session_scope(factory) as s:
        add_grasp_label(s, ids["U"], "stir")
        add_grasp_label(s, ids["C2"], "pour")
    assert _count(factory) == 1 + 4
    with session_scope(factory) as s:
        s.delete(s.get(Grasp, ids["C2"]))
    assert _count(factory) == 1
