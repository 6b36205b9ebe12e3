"""Fixtures for the API tests: the real app (with its lifespan: migrations run on start)
on the shared SQLite/Postgres ``engine`` fixture, driven by Starlette's TestClient.

Use with ``pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]``; helpers are in ``_apihelpers``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine

from segxferd.api.app import create_app
from tests.segxferd._apihelpers import make_settings

__all__ = ["api"]


@pytest.fixture
def api(engine: Engine, tmp_path: Path) -> Iterator[TestClient]:
    """A TestClient on the app over the (empty) test database, migrated on start."""
    app = create_app(make_settings(tmp_path, max_faces=20_000), engine=engine)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client
