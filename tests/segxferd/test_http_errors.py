"""How the API answers what is not a client's fault: a database that cannot answer is
``503`` problem+json with ``Retry-After`` (never a 500), on SQLite and on Postgres; and
every response carries the security headers, JSON ones ``Cache-Control: no-store``."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from segxferd.api.security_headers import CONTENT_SECURITY_POLICY
from segxferd.store.db import make_engine
from tests.segxferd._apihelpers import make_settings
from tests.segxferd._db import fresh_pg_databases

PROBLEM = "application/problem+json"
#: A data route and the readiness probe: both need the database.
NEEDS_DB = ["/v1/categories", "/v1/jobs", "/readyz"]


def _assert_unavailable(resp) -> None:
    assert resp.status_code == 503, resp.text
    assert resp.headers["content-type"] == PROBLEM
    assert resp.headers["retry-after"] == "5"
    body = resp.json()
    assert body["status"] == 503 and body["type"].endswith("/not-ready")
    assert "SELECT" not in body["detail"] and "/" not in body["detail"]


def test_sqlite_database_unreachable_is_503(tmp_path: Path) -> None:
    gone = tmp_path / "no-such-dir" / "segxfer.db"  # SQLite cannot open it: an outage
    engine = make_engine(f"sqlite:///{gone}")
    app = create_app(make_settings(tmp_path), engine=engine, migrate=False)
    with TestClient(app, raise_server_exceptions=False) as client:
        for path in NEEDS_DB:
            _assert_unavailable(client.get(path))
        assert client.get("/healthz").status_code == 200  # the process itself is alive
    engine.dispose()


def test_sqlite_unmigrated_database_is_503(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'empty.db'}")  # never migrated: no tables
    app = create_app(make_settings(tmp_path), engine=engine, migrate=False)
    with TestClient(app, raise_server_exceptions=False) as client:
        for path in NEEDS_DB:
            _assert_unavailable(client.get(path))
    engine.dispose()


@pytest.fixture
def pg_database() -> Iterator[tuple[str, object]]:
    """A new Postgres database's URL and an admin engine (skipped without a server)."""
    with fresh_pg_databases("segxfer_outage") as (admin, [name]):
        try:
            yield name, admin
        finally:  # the test closed it to connections: open it again to drop it
            with admin.connect() as conn:
                conn.exec_driver_sql(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')


def test_postgres_outage_is_503_then_recovers(tmp_path: Path, pg_database) -> None:
    name, admin = pg_database
    url = admin.url.set(database=name).render_as_string(hide_password=False)
    engine = make_engine(url, connect_args={"connect_timeout": 3})
    app = create_app(make_settings(tmp_path), engine=engine)
    with TestClient(app, raise_server_exceptions=False) as client:
        assert client.get("/v1/categories").status_code == 200
        with admin.connect() as conn:  # the database goes away under the open pool
            conn.exec_driver_sql(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
            conn.exec_driver_sql(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s",
                (name,),
            )
        for path in NEEDS_DB:
            _assert_unavailable(client.get(path))
        with admin.connect() as conn:
            conn.exec_driver_sql(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
        assert client.get("/v1/categories").status_code == 200  # no restart needed
        assert client.get("/readyz").status_code == 200
    engine.dispose()


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    tmp = tmp_path_factory.mktemp("headers")
    settings = make_settings(tmp)
    settings.database_url = f"sqlite:///{tmp / 'h.db'}"
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize(
    ("path", "json"),
    [
        ("/", False),
        ("/docs", False),
        ("/redoc", False),
        ("/openapi.json", True),
        ("/healthz", True),
        ("/v1/categories", True),
        ("/v1/meshes/4242", True),  # a 404 problem
        ("/no/such/route", True),
    ],
)
def test_every_response_has_the_security_headers(client: TestClient, path: str, json) -> None:
    resp = client.get(path)
    assert resp.headers["x-content-type-options"] == "nosniff"
    assert resp.headers["x-frame-options"] == "DENY"
    assert resp.headers["referrer-policy"] == "no-referrer"
    assert resp.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
    assert "frame-ancestors 'none'" in CONTENT_SECURITY_POLICY
    assert (resp.headers.get("cache-control") == "no-store") is json, resp.headers


def _chunks(data: bytes, size: int = 100) -> Iterator[bytes]:
    for i in range(0, len(data), size):
        yield data[i : i + size]


def test_an_over_limit_chunked_body_is_413_not_400(tmp_path: Path) -> None:
    """A body without Content-Length, cut off at its cap (SEGXFER_MAX_JSON_BYTES for
    JSON, SEGXFER_MAX_UPLOAD_BYTES for an upload), answers 413 (FastAPI's own answer to
    the aborted read, 400, is replaced) and stores nothing."""
    settings = make_settings(tmp_path, max_upload_bytes=1000, max_json_bytes=1000)
    settings.database_url = f"sqlite:///{tmp_path / 'c.db'}"
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert client.post("/v1/categories", json={"name": "mugs"}).status_code == 201
        json_body = b'{"name": "' + b"a" * 3000 + b'"}'
        b = "XyZ"
        multipart = (
            f'--{b}\r\nContent-Disposition: form-data; name="files"; filename="a.off"\r\n'
            "Content-Type: application/octet-stream\r\n\r\nOFF\n" + " " * 3000 + f"\r\n--{b}--\r\n"
        ).encode()
        for path, body, ctype, setting in [
            ("/v1/categories", json_body, "application/json", "SEGXFER_MAX_JSON_BYTES"),
            (
                "/v1/categories/1/meshes",
                multipart,
                f"multipart/form-data; boundary={b}",
                "SEGXFER_MAX_UPLOAD_BYTES",
            ),
        ]:
            resp = client.post(path, content=_chunks(body), headers={"content-type": ctype})
            assert resp.status_code == 413, resp.text
            assert resp.headers["content-type"] == PROBLEM
            assert resp.headers["connection"] == "close"
            assert setting in resp.json()["detail"]
        assert [c["name"] for c in client.get("/v1/categories").json()["items"]] == ["mugs"]
        assert client.get("/v1/categories/1/meshes").json()["items"] == []
