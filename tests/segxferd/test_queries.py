"""The store's read side (segxferd.store.queries) on SQLite and Postgres: grasp order,
filters, keyset pagination, and that the mesh query is served by the rank index."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import text
from sqlalchemy.orm import Session, sessionmaker

from segxferd.errors import CursorError
from segxferd.store.db import session_scope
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
from segxferd.store.queries import (
    GraspFilter,
    decode_cursor,
    encode_cursor,
    list_grasps,
)

pytest_plugins = ["tests.segxferd._db"]


def _mesh(session: Session, category: Category, name: str) -> Mesh:
    v = np.eye(3)
    m = Mesh(
        category_id=category.id,
        name=name,
        sha256=name.ljust(64, "0"),
        format="off",
        n_vertices=3,
        n_faces=1,
        bbox_min=v.min(axis=0),
        bbox_max=v.max(axis=0),
        data=b"",
        vertices=v,
        faces=np.array([[0, 1, 2]]),
    )
    session.add(m)
    session.flush()
    return m


def _grasp(session: Session, mesh: Mesh, robustness: float | None, **kw) -> Grasp:
    g = Grasp(
        mesh_id=mesh.id,
        kind=kw.pop("kind", GraspKind.HUMAN),
        c1_face=0,
        c2_face=0,
        barycentrics=np.full((2, 3), 1 / 3),
        center=np.zeros(3),
        axis=np.array([1.0, 0, 0]),
        width=0.01,
        robustness=robustness,
        **kw,
    )
    session.add(g)
    session.flush()
    return g


@pytest.fixture
def store(factory: sessionmaker[Session]) -> dict:
    """Two meshes; mesh a has 40 grasps (ties, NULLs), labels on some, a cluster."""
    rng = np.random.default_rng(0)
    with session_scope(factory) as s:
        cat = Category(name="c", params={})
        s.add(cat)
        s.flush()
        a, b = _mesh(s, cat, "a"), _mesh(s, cat, "b")
        cluster = Cluster(category_id=cat.id, index=0)
        s.add(cluster)
        s.flush()
        seg = Segmentation(mesh_id=a.id, labels=np.zeros(1, dtype=np.int64))
        s.add(seg)
        s.flush()
        segment = Segment(
            segmentation_id=seg.id,
            index=0,
            area=1.0,
            perimeter=1.0,
            cut_cost=0.0,
            eigenvalues=np.ones(3),
            descriptor=np.zeros(384),
            cluster_id=cluster.id,
        )
        s.add(segment)
        s.flush()
        values = [None, None, 0.5, 0.5, 0.5, 1.0, 0.0, *np.round(rng.random(33), 1)]
        grasps = []
        for i, r in enumerate(values):
            g = _grasp(
                s,
                a,
                None if r is None else float(r),
                segment_id=segment.id if i % 2 == 0 else None,
                kind=GraspKind.SAMPLED if i % 3 == 0 else GraspKind.HUMAN,
            )
            grasps.append(g)
            if i % 4 == 0:
                s.add(
                    Label(target=LabelTarget.GRASP, grasp_id=g.id, name="pour", kind=LabelKind.TASK)
                )
        other = _grasp(s, b, 0.99)
        s.flush()
        rows = [(g.id, g.robustness, g.segment_id, g.kind) for g in grasps]
        labelled = {g.id for i, g in enumerate(grasps) if i % 4 == 0}
        return {
            "mesh": a.id,
            "other": other.id,
            "cat": cat.id,
            "rows": rows,
            "labelled": labelled,
            "cluster": cluster.id,
        }


def _expected(rows, keep=lambda r: True) -> list[int]:
    kept = [r for r in rows if keep(r)]
    kept.sort(key=lambda r: (-(-1.0 if r[1] is None else r[1]), -r[0]))
    return [r[0] for r in kept]


def _all_pages(factory, limit, **kw) -> list[int]:
    ids, cursor = [], None
    with factory() as s:
        for _ in range(100):
            page = list_grasps(s, limit=limit, cursor=cursor, **kw)
            assert len(page.items) <= limit
            ids += [d["id"] for d in page.items]
            cursor = page.next_cursor
            if cursor is None:
                return ids
    raise AssertionError("pagination did not end")


@pytest.mark.parametrize("limit", [1, 3, 7, 40, 100])
def test_pages_concatenate_to_the_best_first_order(factory, store, limit) -> None:
    ids = _all_pages(factory, limit, mesh_id=store["mesh"])
    assert ids == _expected(store["rows"])
    assert len(set(ids)) == len(ids)


def test_nulls_come_last_and_ties_break_by_newest(factory, store) -> None:
    with factory() as s:
        items = list_grasps(s, mesh_id=store["mesh"], limit=100).items
    robust = [d["robustness"] for d in items]
    assert robust[-2:] == [None, None]
    finite = [r for r in robust if r is not None]
    assert finite == sorted(finite, reverse=True)


def test_filters(factory, store) -> None:
    rows, mesh = store["rows"], store["mesh"]
    got = _all_pages(factory, 5, mesh_id=mesh, filters=GraspFilter(label="pour"))
    assert got == _expected(rows, lambda r: r[0] in store["labelled"])
    got = _all_pages(factory, 5, mesh_id=mesh, filters=GraspFilter(min_robustness=0.5))
    assert got == _expected(rows, lambda r: r[1] is not None and r[1] >= 0.5)
    got = _all_pages(factory, 5, mesh_id=mesh, filters=GraspFilter(kind=GraspKind.SAMPLED))
    assert got == _expected(rows, lambda r: r[3] == GraspKind.SAMPLED)
    got = _all_pages(factory, 5, mesh_id=mesh, filters=GraspFilter(cluster_id=store["cluster"]))
    assert got == _expected(rows, lambda r: r[2] is not None)
    assert _all_pages(factory, 5, mesh_id=mesh, filters=GraspFilter(label="nothing")) == []


def test_min_confidence_keeps_originals_and_confident_transfers(factory, store) -> None:
    with session_scope(factory) as s:
        mesh = s.get(Mesh, store["mesh"])
        root = store["rows"][0][0]
        made = {
            c: _grasp(
                s, mesh, 0.3, kind=GraspKind.TRANSFERRED, parent_id=root, root_id=root, confidence=c
            ).id
            for c in (0.2, 0.6, 0.95, None)
        }
    rows = [*store["rows"], *((gid, 0.3, None, GraspKind.TRANSFERRED) for gid in made.values())]
    got = _all_pages(factory, 4, mesh_id=store["mesh"], filters=GraspFilter(min_confidence=0.5))
    keep = {made[0.6], made[0.95]} | {r[0] for r in store["rows"]}
    assert got == _expected(rows, lambda r: r[0] in keep)
    with factory() as s:
        items = {d["id"]: d for d in list_grasps(s, mesh_id=store["mesh"], limit=100).items}
    assert items[made[0.6]]["confidence"] == 0.6 and items[root]["confidence"] is None


def test_category_query_spans_its_meshes(factory, store) -> None:
    ids = _all_pages(factory, 6, category_id=store["cat"])
    rows = [*store["rows"], (store["other"], 0.99, None, GraspKind.HUMAN)]
    assert ids == _expected(rows)


def test_cursor_round_trip_and_garbage() -> None:
    assert decode_cursor(encode_cursor(None, 7)) == (-1.0, 7)
    assert decode_cursor(encode_cursor(0.25, 3)) == (0.25, 3)
    for bad in ["", "!!", "bm9wZQ", encode_cursor(0.1, 1)[:-3]]:
        with pytest.raises(CursorError):
            decode_cursor(bad)


def test_mesh_query_uses_the_rank_index(factory, store, engine) -> None:
    """The hot query reads the index in order instead of sorting the mesh's grasps."""
    with factory() as s:
        from segxferd.store import queries

        q = (
            queries._grasp_select()
            .where(Grasp.mesh_id == store["mesh"])
            .order_by(queries._sort_key().desc(), Grasp.id.desc())
            .limit(51)
        )
        compiled = q.compile(engine, compile_kwargs={"literal_binds": True})
        if engine.dialect.name == "postgresql":
            # Tiny test tables make any plan cheap; forbid the alternatives so the plan
            # shows whether the index *can* serve the order (a Sort would remain if not).
            for knob in ("seqscan", "bitmapscan", "sort"):
                s.execute(text(f"SET enable_{knob} = off"))
            plan = "\n".join(r[0] for r in s.execute(text(f"EXPLAIN {compiled}")))
        else:
            plan = "\n".join(str(r[-1]) for r in s.execute(text(f"EXPLAIN QUERY PLAN {compiled}")))
    assert "ix_grasps_mesh_rank" in plan, plan
    assert "TEMP B-TREE" not in plan, plan  # SQLite: no sort step
    assert "Sort" not in plan, plan  # Postgres: no Sort node
