"""Persistence layer: settings, array column types, models, engine and sessions.

The schema is owned by the Alembic migrations in :mod:`segxferd.migrations`; call
:func:`segxferd.store.db.upgrade` (or ``alembic upgrade head``) before use.
This package imports neither the API nor the workers.
"""

from segxferd.store.arrays import NumpyArchive, NumpyArray
from segxferd.store.db import downgrade, make_engine, make_sessionmaker, session_scope, upgrade
from segxferd.store.models import Base, metadata
from segxferd.store.settings import StoreSettings

__all__ = [
    "Base",
    "NumpyArchive",
    "NumpyArray",
    "StoreSettings",
    "downgrade",
    "make_engine",
    "make_sessionmaker",
    "metadata",
    "session_scope",
    "upgrade",
]
