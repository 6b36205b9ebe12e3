"""Engines, sessions and schema upgrades.

SQLite engines get ``journal_mode=WAL``, ``foreign_keys=ON`` and a ``busy_timeout`` on
every connection, and real transactions (``BEGIN`` emitted by SQLAlchemy rather than
by the sqlite3 module, so DDL and SAVEPOINTs are transactional). ``postgresql://``
URLs use psycopg 3.
"""

from __future__ import annotations

import logging
import sqlite3
import time
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import URL, Connection, Engine, create_engine, event, make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

from segxferd.store.settings import StoreSettings

__all__ = [
    "SQLITE_BUSY_TIMEOUT_MS",
    "alembic_config",
    "downgrade",
    "make_engine",
    "make_sessionmaker",
    "normalize_url",
    "reopen_args",
    "session_scope",
    "upgrade",
]

log = logging.getLogger(__name__)

#: How long a SQLite connection waits for a lock before failing (milliseconds).
SQLITE_BUSY_TIMEOUT_MS = 10_000

#: Where the packaged Alembic environment lives (``package:directory``).
SCRIPT_LOCATION = "segxferd:migrations"


def normalize_url(url: str | URL | None = None) -> URL:
    """``url`` (default :class:`StoreSettings`' URL) with ``postgresql`` → psycopg 3."""
    u = make_url(url if url is not None else StoreSettings().database_url)
    if u.drivername in ("postgresql", "postgres"):
        u = u.set(drivername="postgresql+psycopg")
    return u


#: Pause between tries of the switch to WAL while another connection holds a lock (s).
WAL_RETRY_SECONDS = 0.01


def _switch_to_wal(cur: sqlite3.Cursor) -> None:
    """``PRAGMA journal_mode=WAL``, retried until :data:`SQLITE_BUSY_TIMEOUT_MS`.

    On a file still in rollback mode (a new database) the switch needs the write lock
    after a read lock, and SQLite answers "database is locked" at once rather than
    calling the busy handler when another connection holds the write lock: processes
    of a service started together on a new file hit it (an API and its workers).
    Once the file is in WAL mode the pragma takes no lock and never waits.
    """
    deadline = time.monotonic() + SQLITE_BUSY_TIMEOUT_MS / 1000
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() >= deadline:
                raise
            time.sleep(WAL_RETRY_SECONDS)


def _sqlite_setup(engine: Engine) -> None:
    memory = engine.url.database in (None, "", ":memory:")

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (see below)
        cur = dbapi_conn.cursor()
        try:
            # busy_timeout first: switching a new file to WAL takes a lock too, and
            # another process may be doing the same at that moment.
            cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            if not memory:
                _switch_to_wal(cur)
            cur.execute("PRAGMA foreign_keys=ON")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        immediate = conn.get_execution_options().get("sqlite_begin_immediate", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")


def make_engine(url: str | URL | None = None, **kwargs: Any) -> Engine:
    """An engine for ``url`` (default from :class:`StoreSettings`).

    For a SQLite file the parent directory is created. ``kwargs`` go to
    :func:`sqlalchemy.create_engine`.
    """
    u = normalize_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:" and not u.database.startswith("file:"):
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(u, **kwargs)
        _sqlite_setup(engine)
    else:
        kwargs.setdefault("pool_pre_ping", True)
        engine = create_engine(u, **kwargs)
    _CONNECT_ARGS[engine.dialect] = dict(kwargs.get("connect_args") or {})
    return engine


#: The ``connect_args`` each engine was made with, by its dialect (one per engine, shared
#: with its ``execution_options`` copies and kept across ``dispose``).
_CONNECT_ARGS: weakref.WeakKeyDictionary[Any, dict[str, Any]] = weakref.WeakKeyDictionary()


def reopen_args(bind: Engine) -> tuple[str, dict[str, Any]]:
    """``(url, connect_args)`` to open the database of ``bind`` (an engine from
    :func:`make_engine`, or a copy of it with execution options) in another process:
    the URL with its password, and the connection arguments it was made with (a
    Postgres ``search_path``, a SQLite timeout)."""
    return (
        bind.url.render_as_string(hide_password=False),
        dict(_CONNECT_ARGS.get(bind.dialect, {})),
    )


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory on ``engine`` (objects stay usable after commit).

    On SQLite every transaction of these sessions is ``BEGIN IMMEDIATE``: it takes the
    write lock up front (waiting up to ``busy_timeout``). A deferred transaction that
    reads and then writes fails at once with "database is locked" when another
    connection committed in between (WAL's snapshot rule), which a web request and a
    worker writing together hit. For read-only work use :func:`make_read_sessionmaker`.
    """
    if engine.dialect.name == "sqlite":
        engine = engine.execution_options(sqlite_begin_immediate=True)
    return sessionmaker(engine, expire_on_commit=False)


def make_read_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory for read-only work: deferred transactions on SQLite (readers
    never wait for the write lock), no transaction at all on Postgres (psycopg
    autocommit is client-side: one round trip per query instead of BEGIN, query,
    ROLLBACK). Each statement still sees one consistent snapshot."""
    if engine.dialect.name == "postgresql":
        engine = engine.execution_options(isolation_level="AUTOCOMMIT")
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session] | Engine) -> Iterator[Session]:
    """One transaction: commit on success, roll back on error, always close."""
    if isinstance(factory, Engine):
        factory = make_sessionmaker(factory)
    with factory() as session, session.begin():
        yield session


def alembic_config(url: str | URL | None = None, connection: Connection | None = None) -> Config:
    """An Alembic config for the packaged migrations, without an ini file.

    ``connection`` (if given) is used as is; else ``url`` (default from settings).
    """
    cfg = Config()
    cfg.set_main_option("script_location", SCRIPT_LOCATION)
    if connection is not None:
        cfg.attributes["connection"] = connection
    else:
        cfg.attributes["url"] = normalize_url(url)
    return cfg


#: Postgres advisory lock key that serialises concurrent migrations of one database.
MIGRATION_LOCK_KEY = 0x5E6_0F0E


def _run(fn: Any, target: str | URL | Engine | None, revision: str) -> None:
    """Run an Alembic command in one transaction that holds the migration lock.

    Several processes (an API and its workers) may migrate a new database at once:
    on Postgres the transaction first takes an advisory lock, on SQLite it is a
    ``BEGIN IMMEDIATE`` (the write lock, waiting up to ``busy_timeout``), so they run
    one after the other and the later ones find the schema at head. On SQLite foreign
    keys are switched off *before* that transaction (the pragma is a no-op inside
    one; batch migrations recreate tables) and back on after it.
    """
    engine = target if isinstance(target, Engine) else make_engine(target, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            sqlite = conn.dialect.name == "sqlite"
            if sqlite:
                conn.connection.driver_connection.execute("PRAGMA foreign_keys=OFF")
                conn.execution_options(sqlite_begin_immediate=True)
                conn.begin()
            elif conn.dialect.name == "postgresql":
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK_KEY})")
            try:
                fn(alembic_config(connection=conn), revision)
                conn.commit()
            finally:
                if sqlite:
                    conn.rollback()  # no-op after the commit; ends a failed one
                    conn.connection.driver_connection.execute("PRAGMA foreign_keys=ON")
    finally:
        if engine is not target:
            engine.dispose()


def _upgrade_if_behind(cfg: Config, revision: str) -> None:
    """``alembic upgrade <revision>`` in the migration lock's transaction, logged only
    when the schema is not at ``revision`` already (every process of a service
    migrates on start; most find nothing to do)."""
    current = set(MigrationContext.configure(cfg.attributes["connection"]).get_current_heads())
    wanted = {s.revision for s in ScriptDirectory.from_config(cfg).get_revisions(revision) if s}
    if current == wanted:
        log.debug("database schema already at %s", revision)
        return
    log.info(
        "upgrading database schema from %s to %s",
        ", ".join(sorted(current)) or "an empty database",
        revision,
    )
    command.upgrade(cfg, revision)


def upgrade(target: str | URL | Engine | None = None, revision: str = "head") -> None:
    """Run ``alembic upgrade <revision>`` on a URL (default from settings) or an engine."""
    _run(_upgrade_if_behind, target, revision)


def downgrade(target: str | URL | Engine | None = None, revision: str = "base") -> None:
    """Run ``alembic downgrade <revision>`` on a URL (default from settings) or an engine."""
    log.info("downgrading database schema to %s", revision)
    _run(command.downgrade, target, revision)
