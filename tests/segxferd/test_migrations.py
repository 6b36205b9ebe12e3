"""Every migration down and up on a populated database, on SQLite and Postgres.

The store is filled at head through the normal store API and the real jobs (every
table holds rows, :mod:`tests.segxferd._populate`), then walked one revision at a time
down to the first and back up to head, over whatever revisions exist
(``alembic.script.ScriptDirectory``, so a new migration is covered when it lands). At
every step each row of a table that exists on both sides keeps its id and the value
of every column that exists on both sides: a migration may add or drop a table or a
column, never change or lose other data. Back at head the schema equals the models,
the surviving data still serves the store, and the walk to ``base`` and up again ends
empty at head.
"""

from __future__ import annotations

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, inspect, select, text
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store.db import (
    alembic_config,
    downgrade,
    make_engine,
    make_sessionmaker,
    session_scope,
    upgrade,
)
from segxferd.store.models import Grasp, Mesh, metadata
from segxferd.store.queries import list_grasps
from segxferd.store.repo import add_mesh, get_category
from tests.segxferd._populate import populate, row_counts

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


def _revisions() -> list[str]:
    """Every revision, oldest first (one line of history: no branches)."""
    script = ScriptDirectory.from_config(alembic_config())
    assert len(script.get_heads()) == 1, script.get_heads()
    return [r.revision for r in reversed(list(script.walk_revisions()))]


def _rows(engine: Engine) -> dict[str, dict[int, dict[str, str]]]:
    """Every row of every table but ``alembic_version``: table → id → column → repr."""
    out: dict[str, dict[int, dict[str, str]]] = {}
    with engine.connect() as conn:
        insp = inspect(conn)
        for table in insp.get_table_names():
            if table == "alembic_version":
                continue
            cols = [c["name"] for c in insp.get_columns(table)]
            quoted = ", ".join(f'"{c}"' for c in cols)
            rows = conn.execute(text(f'SELECT {quoted} FROM "{table}"')).mappings().all()
            out[table] = {int(r["id"]): {c: repr(r[c]) for c in cols} for r in rows}
    return out


def _assert_kept(before: dict, after: dict, step: str) -> None:
    """Rows of the tables on both sides keep their ids and their common columns' values."""
    for table in before.keys() & after.keys():
        old, new = before[table], after[table]
        assert old.keys() == new.keys(), f"{step}: {table} ids changed"
        common = next(iter(old.values())).keys() & next(iter(new.values())).keys() if old else ()
        for row_id, row in old.items():
            kept = {c: row[c] for c in common}
            assert kept == {c: new[row_id][c] for c in common}, f"{step}: {table} {row_id}"


def _grasp_ids(session: Session, mesh_id: int) -> list[int]:
    """The mesh's grasps in the API's order (best first), by id."""
    return [g["id"] for g in list_grasps(session, mesh_id=mesh_id, limit=100).items]


def _version(engine: Engine) -> str | None:
    with engine.connect() as conn:
        if "alembic_version" not in inspect(conn).get_table_names():
            return None
        return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()


# SQLite cannot reflect the expression index ix_grasps_mesh_rank (migration 0004);
# test_store checks that it exists at head.
@pytest.mark.filterwarnings("ignore:.*expression-based index")
def test_every_migration_down_and_up_keeps_the_data(engine: Engine, tmp_path) -> None:
    revisions = _revisions()
    assert revisions[0] == "0001" and len(revisions) >= 6
    upgrade(engine)
    factory: SM = make_sessionmaker(engine)
    cat_id = populate(factory, tmp_path / "data")
    counts = row_counts(engine)
    assert all(counts.values()), counts  # every table holds rows
    with factory() as s:
        mesh_ids = [m.id for m in s.scalars(select(Mesh).order_by(Mesh.id))]
        grasps_before = {m: _grasp_ids(s, m) for m in mesh_ids}
    assert sum(map(len, grasps_before.values())) == counts["grasps"]

    # Down one revision at a time to the first, then up one at a time to head.
    path = [*reversed(revisions[:-1]), *revisions[1:]]
    for target in path:
        before = _rows(engine)
        step = f"{_version(engine)} -> {target}"
        if revisions.index(target) < revisions.index(_version(engine)):
            downgrade(engine, target)
        else:
            upgrade(engine, target)
        assert _version(engine) == target, step
        _assert_kept(before, _rows(engine), step)
    assert _version(engine) == revisions[-1]

    # The schema at head is the models' again (indexes and constraints put back) ...
    with engine.connect() as conn:
        mc = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(mc, metadata) == []
    # ... and the rows of the first revision's tables are all there and usable.
    after = row_counts(engine)
    first_tables = {"categories", "meshes", "segmentations", "segments", "clusters"}
    first_tables |= {"cluster_models", "grasps", "labels", "transfers", "jobs"}
    assert {t: after[t] for t in first_tables} == {t: counts[t] for t in first_tables}
    with factory() as s:
        assert {m: _grasp_ids(s, m) for m in mesh_ids} == grasps_before
    with session_scope(factory) as s:  # the content-address constraint is back
        mesh = s.get(Mesh, mesh_ids[0])
        again = add_mesh(s, get_category(s, cat_id), "again.off", mesh.data, mesh.format)
        assert again.id == mesh_ids[0]
        assert s.scalar(select(Grasp.id).order_by(Grasp.id.desc()).limit(1)) is not None

    downgrade(engine, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    upgrade(engine)
    assert _version(engine) == revisions[-1]
    assert set(row_counts(engine).values()) == {0}


def test_0008_gives_queued_jobs_the_class_of_their_kind(engine: Engine) -> None:
    """Jobs queued before 0008 are claimed in the new order once it ran: the
    interactive kinds get priority 0, every other kind 10; the downgrade drops it."""
    upgrade(engine, "0007")
    kinds = ["align_category", "sample_grasps", "segment_category", "propagate_grasps", "x"]
    with engine.begin() as conn:
        for kind in kinds:
            conn.execute(
                text("INSERT INTO jobs (kind, payload, status) VALUES (:k, '{}', 'queued')"),
                {"k": kind},
            )
    upgrade(engine, "0008")
    with engine.connect() as conn:
        rows = dict(conn.execute(text("SELECT kind, priority FROM jobs")).all())
    assert rows == {
        "align_category": 10,
        "sample_grasps": 0,
        "segment_category": 10,
        "propagate_grasps": 0,
        "x": 10,
    }
    downgrade(engine, "0007")
    assert "priority" not in {c["name"] for c in inspect(engine).get_columns("jobs")}


def test_0011_copies_each_jobs_category_from_its_payload(engine: Engine) -> None:
    """Jobs queued before 0011 get the integer ``category_id`` of their payload, and
    NULL where the payload has none, a null or a non-integer one (stored payloads are
    not validated); the index serves a category's jobs; the downgrade drops both."""
    upgrade(engine, "0010")
    payloads = [
        '{"category_id": 3}',
        '{"category_id": 3, "grasp_ids": [1]}',
        '{"category_id": 7}',
        "{}",
        '{"category_id": null}',
        '{"category_id": "4"}',
        '{"category_id": true}',
        '{"category_id": 2.5}',
    ]
    with engine.begin() as conn:
        for payload in payloads:
            conn.execute(
                text("INSERT INTO jobs (kind, payload, status) VALUES ('x', :p, 'queued')"),
                {"p": payload},
            )
    upgrade(engine, "0011")
    with engine.connect() as conn:
        got = [r[0] for r in conn.execute(text("SELECT category_id FROM jobs ORDER BY id"))]
    assert got == [3, 3, 7, None, None, None, None, None]
    indexes = {i["name"]: i["column_names"] for i in inspect(engine).get_indexes("jobs")}
    assert indexes["ix_jobs_category_id_id"] == ["category_id", "id"]
    assert indexes["ix_jobs_category_id_kind_id"] == ["category_id", "kind", "id"]
    assert indexes["ix_jobs_category_id_status"] == ["category_id", "status"]
    downgrade(engine, "0010")
    assert "category_id" not in {c["name"] for c in inspect(engine).get_columns("jobs")}


def test_an_upgrade_is_logged_only_when_the_schema_is_behind(tmp_path, caplog) -> None:
    """Each process of a service migrates on start (``segxfer serve`` checks the keys,
    then the app starts); only the one that finds the schema behind says so."""
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    first, last = _revisions()[0], _revisions()[-1]

    def upgrading(revision: str) -> list[str]:
        caplog.clear()
        with caplog.at_level("INFO", logger="segxferd.store.db"):
            upgrade(url, revision)
        return [r.getMessage() for r in caplog.records if r.name == "segxferd.store.db"]

    assert upgrading(first) == [f"upgrading database schema from an empty database to {first}"]
    assert upgrading("head") == [f"upgrading database schema from {first} to head"]
    assert upgrading("head") == []  # at head already: nothing to say
    assert upgrading(last) == []
    engine = make_engine(url)
    try:
        assert _version(engine) == last
    finally:
        engine.dispose()
