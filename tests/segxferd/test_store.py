"""Store tests: migrations, array columns and constraints, on SQLite and Postgres.

Postgres runs in a fresh schema per test (``SEGXFER_TEST_PG_URL``, default the local
server at 127.0.0.1:5432); those cases are skipped when the server is unreachable.
"""

from __future__ import annotations

import hashlib
import io
import sqlite3
import threading
import time

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import Engine, func, inspect, literal, select, text
from sqlalchemy.exc import IntegrityError, OperationalError, StatementError
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store import NumpyArchive, NumpyArray, db
from segxferd.store.db import downgrade, make_engine, session_scope, upgrade
from segxferd.store.models import (
    Category,
    Cluster,
    ClusterModel,
    Grasp,
    GraspKind,
    Label,
    LabelKind,
    LabelTarget,
    Mesh,
    Segment,
    Segmentation,
    Transfer,
    metadata,
)

#: The shared ``engine``/``factory`` fixtures (SQLite file and fresh Postgres schema).
pytest_plugins = ["tests.segxferd._db"]


def _tables(engine: Engine) -> set[str]:
    with engine.connect() as conn:
        return set(inspect(conn).get_table_names())


# --------------------------------------------------------------------------- migrations


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


# SQLite cannot reflect the expression index ix_grasps_mesh_rank (migration 0004);
# test_queries checks that it exists and serves the grasp query on both backends.
@pytest.mark.filterwarnings("ignore:.*expression-based index")
def test_upgrade_creates_exactly_the_models_tables(engine: Engine) -> None:
    upgrade(engine)
    assert _tables(engine) == set(metadata.tables) | {"alembic_version"}
    with engine.connect() as conn:
        mc = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(mc, metadata) == []
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0011"
        # The expression index survives every later migration (a SQLite batch copy of
        # grasps would drop it silently: it cannot be reflected).
        if engine.dialect.name == "sqlite":
            names = "SELECT name FROM sqlite_master WHERE type = 'index'"
        else:
            names = "SELECT indexname FROM pg_indexes WHERE schemaname = current_schema()"
        assert "ix_grasps_mesh_rank" in set(conn.execute(text(names)).scalars())


def test_0002_adds_the_input_faces_and_keeps_older_rows(engine: Engine) -> None:
    upgrade(engine, "0001")
    assert "input_face_index" not in {c["name"] for c in inspect(engine).get_columns("meshes")}
    with engine.begin() as conn:
        conn.execute(
            text("INSERT INTO categories (name, params, status) VALUES ('c', '{}', 'pending')")
        )
        cat = conn.execute(text("SELECT id FROM categories")).scalar()
        blob = _npy(np.zeros(3))
        conn.execute(
            text(
                "INSERT INTO meshes (category_id, name, sha256, format, n_vertices, n_faces, "
                "bbox_min, bbox_max, scale, units, data, vertices, faces) VALUES "
                "(:c, 'm', 'x', 'off', 0, 0, :b, :b, 1.0, 'm', :d, :b, :b)"
            ),
            {"c": cat, "b": blob, "d": b"OFF"},
        )
    upgrade(engine)
    cols = {c["name"] for c in inspect(engine).get_columns("meshes")}
    assert {"input_face_index", "n_input_faces"} <= cols
    with engine.connect() as conn:
        row = conn.execute(text("SELECT name, n_input_faces, input_face_index FROM meshes")).one()
    assert row == ("m", None, None)  # the older row survives the batch rebuild
    downgrade(engine, "0001")
    assert "input_face_index" not in {c["name"] for c in inspect(engine).get_columns("meshes")}


def test_downgrade_base_drops_every_table(engine: Engine) -> None:
    upgrade(engine)
    downgrade(engine, "base")
    assert _tables(engine) <= {"alembic_version"}
    upgrade(engine)  # and back up again
    assert _tables(engine) == set(metadata.tables) | {"alembic_version"}


def test_sqlite_pragmas(tmp_path) -> None:
    eng = make_engine(f"sqlite:///{tmp_path / 'sub' / 'p.db'}")
    with eng.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() > 0
    eng.dispose()


def test_sqlite_wal_switch_waits_for_a_writer(tmp_path) -> None:
    """A new file is in rollback mode, where SQLite refuses the switch to WAL at once
    (no busy handler) while another connection writes: the connect waits instead."""
    path = tmp_path / "new.db"
    writer = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    writer.execute("CREATE TABLE t (a)")
    writer.execute("BEGIN IMMEDIATE")
    writer.execute("INSERT INTO t VALUES (1)")
    commit = threading.Timer(0.3, writer.execute, ("COMMIT",))
    commit.start()
    eng = make_engine(f"sqlite:///{path}")
    try:
        with eng.connect() as conn:
            assert not writer.in_transaction  # the connect returned after the commit only
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("SELECT count(*) FROM t").scalar() == 1
    finally:
        commit.join()
        eng.dispose()
        writer.close()


def test_sqlite_wal_switch_gives_up_at_the_busy_timeout(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(db, "SQLITE_BUSY_TIMEOUT_MS", 200)
    path = tmp_path / "held.db"
    writer = sqlite3.connect(path, isolation_level=None)
    writer.execute("CREATE TABLE t (a)")
    writer.execute("BEGIN IMMEDIATE")
    eng = make_engine(f"sqlite:///{path}")
    start = time.monotonic()
    try:
        with pytest.raises(OperationalError, match="locked"), eng.connect():
            pass
        assert time.monotonic() - start >= 0.2  # it waited out the timeout first
    finally:
        eng.dispose()
        writer.close()


# --------------------------------------------------------------------------- arrays

ARRAYS = [
    np.arange(5, dtype=np.float64) / 3,
    np.arange(12, dtype=np.int64).reshape(4, 3) - 6,
    np.linspace(0, 1, 24, dtype=np.float32).reshape(2, 3, 4),
    np.eye(4),
    np.zeros((0, 3)),
    np.array(2.5),
    np.array([np.nan, np.inf, -0.0]),
    np.asfortranarray(np.arange(6, dtype=np.int64).reshape(2, 3)),
    np.array([True, False]),
]


def test_numpy_array_round_trip(engine: Engine) -> None:
    with engine.connect() as conn:
        for a in ARRAYS:
            got = conn.execute(select(literal(a, NumpyArray()))).scalar_one()
            assert got.dtype == a.dtype and got.shape == a.shape
            np.testing.assert_array_equal(got, a)
        assert conn.execute(select(literal(None, NumpyArray()))).scalar_one() is None
        archive = {"weights": np.ones(3) / 3, "means": np.zeros((3, 384), np.float32)}
        got = conn.execute(select(literal(archive, NumpyArchive()))).scalar_one()
        assert set(got) == set(archive)
        for k, v in archive.items():
            assert got[k].dtype == v.dtype
            np.testing.assert_array_equal(got[k], v)


def test_numpy_array_rejects_object_dtype(engine: Engine) -> None:
    bad = np.array([1, "a", None], dtype=object)
    with pytest.raises(TypeError, match="object"):
        NumpyArray().process_bind_param(bad, engine.dialect)
    with pytest.raises(TypeError, match="object"):
        NumpyArchive().process_bind_param({"x": bad}, engine.dialect)
    with pytest.raises(ValueError, match="allow_pickle"):  # savez's own keyword
        NumpyArchive().process_bind_param({"allow_pickle": np.ones(2)}, engine.dialect)
    with engine.connect() as conn, pytest.raises(StatementError) as info:
        conn.execute(select(literal(bad, NumpyArray())))
    assert isinstance(info.value.orig, TypeError)


# --------------------------------------------------------------------------- rows


def _mesh(category: Category, name: str, n: int = 4) -> Mesh:
    rng = np.random.default_rng(len(name))
    vertices = rng.random((n, 3))
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], dtype=np.int64)
    data = rng.bytes(4096) + b"\x00\xff" + name.encode()
    return Mesh(
        category=category,
        name=name,
        sha256=hashlib.sha256(data).hexdigest(),
        format="obj",
        n_vertices=n,
        n_faces=len(faces),
        bbox_min=vertices.min(axis=0),
        bbox_max=vertices.max(axis=0),
        data=data,
        vertices=vertices,
        faces=faces,
    )


def _grasp(mesh: Mesh, segment: Segment | None, kind: GraspKind = GraspKind.SAMPLED, **kw) -> Grasp:
    return Grasp(
        mesh=mesh,
        segment=segment,
        kind=kind,
        c1_face=0,
        c2_face=1,
        barycentrics=np.full((2, 3), 1 / 3),
        center=np.zeros(3),
        axis=np.array([1.0, 0.0, 0.0]),
        width=0.02,
        **kw,
    )


def _populate(session: Session) -> dict[str, int]:
    """A category with two meshes, segments, a cluster, grasps, a transfer and labels."""
    cat = Category(name="mugs", params={"k": 10})
    a, b = _mesh(cat, "a"), _mesh(cat, "b")
    cluster = Cluster(category=cat, index=0)
    segs = {}
    for m in (a, b):
        seg = Segmentation(mesh=m, labels=np.zeros(4, np.int64), params={})
        segs[m.name] = Segment(
            segmentation=seg,
            index=0,
            area=1.0,
            perimeter=2.0,
            cut_cost=0.5,
            eigenvalues=np.array([3.0, 2.0, 1.0]),
            descriptor=np.linspace(0, 1, 384),
            cluster=cluster,
        )
    model = ClusterModel(category=cat, n_components=1, arrays={"weights": np.ones(1)})
    src = _grasp(a, segs["a"], robustness=0.9)
    session.add_all([cat, model, src])
    session.flush()
    out = _grasp(b, segs["b"], GraspKind.TRANSFERRED, parent=src, root=src)
    tr = Transfer(
        source_grasp=src,
        result_grasp=out,
        target_mesh=b,
        source_segment_id=segs["a"].id,
        target_segment_id=segs["b"].id,
        method="segment",
        contacts="segment",
        transform=np.eye(4),
        lcp=0.95,
        rms=0.01,
        path="frame",
    )
    task = Label(target=LabelTarget.GRASP, grasp=src, name="pour", kind=LabelKind.TASK)
    session.add_all([out, tr, task])
    session.flush()
    session.add_all(
        [
            Label(
                target=LabelTarget.GRASP, grasp=out, name="pour", kind=LabelKind.TASK, origin=task
            ),
            Label(
                target=LabelTarget.CLUSTER,
                cluster=cluster,
                name="handle",
                kind=LabelKind.AFFORDANCE,
            ),
        ]
    )
    session.flush()
    return {
        "category": cat.id,
        "a": a.id,
        "b": b.id,
        "seg_a": segs["a"].id,
        "seg_b": segs["b"].id,
        "src": src.id,
        "cluster": cluster.id,
    }


def test_mesh_bytes_round_trip(factory: sessionmaker[Session]) -> None:
    cat = Category(name="pliers")
    mesh = _mesh(cat, "p1", n=4)
    with session_scope(factory) as s:
        s.add(mesh)
    with session_scope(factory) as s:
        got = s.scalars(select(Mesh).where(Mesh.name == "p1")).one()
        assert got.data == mesh.data
        assert got.vertices.dtype == np.float64 and got.vertices.shape == (4, 3)
        np.testing.assert_array_equal(got.vertices, mesh.vertices)
        np.testing.assert_array_equal(got.faces, mesh.faces)
        np.testing.assert_array_equal(got.bbox_max, mesh.vertices.max(axis=0))
        assert (got.scale, got.units, got.category.status.value) == (1.0, "m", "pending")
        assert got.created_at.tzinfo is not None
    # re-uploading the same content into the same category is rejected
    with pytest.raises(IntegrityError), session_scope(factory) as s:
        c = s.scalars(select(Category)).one()
        dup = _mesh(c, "p1", n=4)
        s.add(dup)


def test_transfer_unique_makes_propagation_idempotent(factory: sessionmaker[Session]) -> None:
    with session_scope(factory) as s:
        ids = _populate(s)

    def failed(target_segment_id: int | None, method: str) -> Transfer:
        return Transfer(
            source_grasp_id=ids["src"],
            target_mesh_id=ids["b"],
            source_segment_id=ids["seg_a"] if method == "segment" else None,
            target_segment_id=target_segment_id,
            method=method,
            contacts="segment",
            path="none",
            reason="no_alignment",
        )

    with pytest.raises(IntegrityError), session_scope(factory) as s:
        s.add(failed(ids["seg_b"], "segment"))  # same key as the successful one
    with session_scope(factory) as s:
        s.add(failed(None, "full"))
    with pytest.raises(IntegrityError), session_scope(factory) as s:
        s.add(failed(None, "full"))  # NULL target segment counts as the same key
    with pytest.raises(IntegrityError), session_scope(factory) as s:
        # a success without a result grasp
        t = failed(None, "segment")
        t.reason = None
        s.add(t)
    with session_scope(factory) as s:
        assert s.scalar(select(func.count()).select_from(Transfer)) == 2


@pytest.mark.parametrize("which", ["both", "neither", "wrong_target"])
def test_label_check_constraint(factory: sessionmaker[Session], which: str) -> None:
    with session_scope(factory) as s:
        ids = _populate(s)
    grasp_id = None if which == "neither" else ids["src"]
    cluster_id = ids["cluster"] if which in ("both", "wrong_target") else None
    target = LabelTarget.GRASP if which == "wrong_target" else LabelTarget.CLUSTER
    if which == "wrong_target":
        grasp_id = None
    with pytest.raises(IntegrityError), session_scope(factory) as s:
        s.add(
            Label(
                target=target,
                grasp_id=grasp_id,
                cluster_id=cluster_id,
                name="x",
                kind=LabelKind.AFFORDANCE,
            )
        )


def test_label_direct_is_unique(factory: sessionmaker[Session]) -> None:
    with session_scope(factory) as s:
        ids = _populate(s)
    with pytest.raises(IntegrityError), session_scope(factory) as s:
        s.add(
            Label(target=LabelTarget.GRASP, grasp_id=ids["src"], name="pour", kind=LabelKind.TASK)
        )


def test_delete_category_cascades(factory: sessionmaker[Session]) -> None:
    with session_scope(factory) as s:
        ids = _populate(s)
        other = Category(name="other")
        s.add(_grasp(_mesh(other, "o"), None, GraspKind.HUMAN))
    owned = [Mesh, Segmentation, Segment, Cluster, ClusterModel, Grasp, Transfer, Label]
    with session_scope(factory) as s:
        before = {m: s.scalar(select(func.count()).select_from(m)) for m in owned}
        assert all(before.values())
        s.delete(s.get(Category, ids["category"]))
    with session_scope(factory) as s:
        after = {m.__name__: s.scalar(select(func.count()).select_from(m)) for m in owned}
        assert after == {
            "Mesh": 1,
            "Segmentation": 0,
            "Segment": 0,
            "Cluster": 0,
            "ClusterModel": 0,
            "Grasp": 1,
            "Transfer": 0,
            "Label": 0,
        }
        assert s.scalars(select(Category.name)).all() == ["other"]
