"""Database fixtures shared by the store and queue tests: SQLite and Postgres.

Every test that uses :func:`engine` (or :func:`factory`) runs twice: on a SQLite file in
``tmp_path``, and in a fresh Postgres schema (``SEGXFER_TEST_PG_URL``, default the local
server at 127.0.0.1:5432, trust auth), dropped afterwards. The Postgres case is skipped,
with the reason shown, when the server is unreachable.

Use from a test module with ``pytest_plugins = ["tests.segxferd._db"]``; importing the
fixtures by name would trip ruff's
F811 on every test that takes them as arguments.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from sqlalchemy import Engine
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store.db import make_engine, make_sessionmaker, upgrade

__all__ = ["PG_URL", "engine", "factory", "fresh_pg_databases"]

PG_URL = os.environ.get("SEGXFER_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request: pytest.FixtureRequest, tmp_path) -> Iterator[Engine]:
    """An engine on an empty database: a SQLite file, or a fresh Postgres schema."""
    if request.param == "sqlite":
        eng = make_engine(f"sqlite:///{tmp_path / 'store.db'}")
        yield eng
        eng.dispose()
        return
    admin = make_engine(PG_URL, connect_args={"connect_timeout": 3})
    try:
        with admin.connect():
            pass
    except OperationalError as exc:
        admin.dispose()
        pytest.skip(f"Postgres not reachable at {PG_URL}: {exc.orig}")
    schema = f"segxfer_test_{secrets.token_hex(6)}"
    with admin.begin() as conn:
        conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    eng = make_engine(PG_URL, connect_args={"options": f"-csearch_path={schema}"})
    try:
        yield eng
    finally:
        eng.dispose()
        with admin.begin() as conn:
            conn.exec_driver_sql(f'DROP SCHEMA "{schema}" CASCADE')
        admin.dispose()


@pytest.fixture
def factory(engine: Engine) -> sessionmaker[Session]:
    """A session factory on the engine's database migrated to head."""
    upgrade(engine)
    return make_sessionmaker(engine)


@contextmanager
def fresh_pg_databases(prefix: str, n: int = 1) -> Iterator[tuple[Engine, list[str]]]:
    """An AUTOCOMMIT admin engine on :data:`PG_URL` and the names of ``n`` new, empty
    Postgres databases (``<prefix>_<hex>``), dropped afterwards; skips the test, naming
    why, when the server is unreachable."""
    admin = make_engine(PG_URL, isolation_level="AUTOCOMMIT", connect_args={"connect_timeout": 3})
    try:
        with admin.connect():
            pass
    except OperationalError as exc:
        admin.dispose()
        pytest.skip(f"Postgres not reachable at {PG_URL}: {exc.orig}")
    names = [f"{prefix}_{secrets.token_hex(5)}" for _ in range(n)]
    with admin.connect() as conn:
        for name in names:
            conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
    try:
        yield admin, names
    finally:
        with admin.connect() as conn:
            for name in names:
                conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()
