"""Alembic environment for the segxfer store (shipped in the ``segxferd`` package).

The database comes from, in order: ``config.attributes["connection"]`` (an open
connection, used as is), ``config.attributes["url"]``, ``sqlalchemy.url`` in the ini
file, else :class:`segxferd.store.settings.StoreSettings` (``SEGXFER_DATABASE_URL``).
SQLite runs in batch mode (``render_as_batch``), with foreign keys switched off while
migrating (a table rebuild would otherwise cascade deletes) and checked afterwards.
"""

from __future__ import annotations

import logging
from logging.config import fileConfig
from typing import Any

from alembic import context
from sqlalchemy import Connection, pool
from sqlalchemy.types import TypeDecorator

from segxferd.store.db import make_engine, normalize_url
from segxferd.store.models import metadata

config = context.config
log = logging.getLogger("alembic.env")

if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = metadata


def _url() -> Any:
    url = config.attributes.get("url") or config.get_main_option("sqlalchemy.url")
    return normalize_url(url or None)


def _render_item(type_: str, obj: Any, autogen_context: Any) -> str | bool:
    """Render the store's column types as their plain SQLAlchemy implementation."""
    if type_ == "type" and isinstance(obj, TypeDecorator):
        return f"sa.{obj.impl_instance!r}"
    return False


def _configure(**kwargs: Any) -> None:
    context.configure(
        target_metadata=target_metadata,
        compare_type=True,
        render_item=_render_item,
        **kwargs,
    )


def _sqlite_pragma(connection: Connection, pragma: str) -> list[Any]:
    """Run a PRAGMA on the raw sqlite3 connection (outside SQLAlchemy's autobegin)."""
    cur = connection.connection.driver_connection.execute(f"PRAGMA {pragma}")
    return cur.fetchall()


def run_migrations_offline() -> None:
    """Emit SQL to stdout (``alembic upgrade --sql``)."""
    url = _url()
    _configure(
        url=url,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        render_as_batch=url.get_backend_name() == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


def _run_on(connection: Connection) -> None:
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        _sqlite_pragma(connection, "foreign_keys=OFF")
    try:
        _configure(connection=connection, render_as_batch=sqlite, transactional_ddl=True)
        with context.begin_transaction():
            context.run_migrations()
            if sqlite:
                bad = connection.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
                if bad:
                    raise RuntimeError(f"foreign key violations after migrating: {bad[:10]}")
    finally:
        if sqlite:
            _sqlite_pragma(connection, "foreign_keys=ON")


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run_on(connection)
        return
    engine = make_engine(_url(), poolclass=pool.NullPool)
    try:
        with engine.connect() as conn:
            _run_on(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
