"""Access: API keys and scopes on every route, 401/403 as problem+json, hashed storage,
revocation, the ``auto``/``keys``/``open`` modes, Origin checks, the bootstrap key, the
client and CLI sending a key, ``segxfer keys``, ``serve``'s bind check, migration 0007.

The route checks iterate over the app's OpenAPI operations, so a route added later is
covered without editing this file.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import re
from collections.abc import Iterator
from pathlib import Path

import anyio
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import Engine, inspect, select, text
from sqlalchemy.orm import Session, sessionmaker
from typer.testing import CliRunner

import segxferd.cli as cli
from segxferd.api.app import create_app
from segxferd.api.auth import ADMIN_OPERATIONS, OPEN_PATHS, required_scope
from segxferd.client import ApiError, Client
from segxferd.errors import ApiKeyError, ApiKeyNotFoundError, AuthenticationError
from segxferd.settings import Settings
from segxferd.store import keys
from segxferd.store.db import downgrade, make_engine, make_sessionmaker, upgrade
from segxferd.store.keys import Scope
from segxferd.store.models import ApiKey
from tests.segxferd._apihelpers import make_settings

pytest_plugins = ["tests.segxferd._db"]

PROBLEM = "application/problem+json"
METHODS = ("get", "post", "put", "patch", "delete")
runner = CliRunner()


def _add_key(factory: sessionmaker[Session], scope: str, name: str = "test") -> str:
    with factory() as session, session.begin():
        _, token = keys.create_key(session, name, scope)
    return token


def _bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _operations(client: TestClient) -> list[tuple[str, str, str]]:
    """(method, route path, concrete path) of every operation in the OpenAPI document."""
    doc = client.get("/openapi.json").json()
    out = []
    for path, item in doc["paths"].items():
        concrete = re.sub(r"\{[^}]+\}", "1", path)
        for method in METHODS:
            if method in item:
                out.append((method.upper(), path, concrete))
    return out


def _problem(resp, status: int, slug: str) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["type"] == f"https://segxfer.dev/problems/{slug}" and body["status"] == status
    return body


@pytest.fixture
def keyed(tmp_path: Path) -> Iterator[tuple[TestClient, sessionmaker[Session]]]:
    """The app in ``keys`` mode on a SQLite file (no cache: every request looks up)."""
    url = f"sqlite:///{tmp_path / 'keys.db'}"
    settings = Settings(data_dir=tmp_path, database_url=url, auth="keys", auth_cache_seconds=0)
    app = create_app(settings)
    with TestClient(app, raise_server_exceptions=False) as client:
        yield client, app.state.factory


# --------------------------------------------------------------------------- routes


def test_every_operation_but_health_needs_a_key_and_declares_it(keyed) -> None:
    client, _ = keyed
    doc = client.get("/openapi.json").json()
    assert doc["components"]["securitySchemes"]["apiKey"] == {
        "type": "http",
        "scheme": "bearer",
        "description": doc["components"]["securitySchemes"]["apiKey"]["description"],
    }
    operations = _operations(client)
    assert len(operations) > 25
    open_ops = set()
    for method, path, concrete in operations:
        op = doc["paths"][path][method.lower()]
        if path in OPEN_PATHS:
            open_ops.add(path)
            assert "security" not in op, path
            continue
        assert op.get("security") == [{"apiKey": []}], (method, path)
        assert {"401", "403"} <= set(op["responses"]), (method, path)
        resp = client.request(method, concrete)
        body = _problem(resp, 401, "unauthorized")
        assert "needs an API key" in body["detail"], (method, path)
        assert resp.headers["WWW-Authenticate"] == 'Bearer realm="segxfer"'
    assert open_ops == {"/healthz", "/readyz"}
    # the open routes outside the schema answer without a key
    for path in ("/", "/healthz", "/readyz", "/docs", "/redoc", "/openapi.json"):
        assert client.get(path).status_code == 200, path
    # an unknown path is not an oracle of which paths exist
    _problem(client.get("/v1/nothing-here"), 401, "unauthorized")


def test_admin_operations_exist(keyed) -> None:
    client, _ = keyed
    ops = {(m, p) for m, p, _ in _operations(client)}
    assert ADMIN_OPERATIONS <= ops


@pytest.mark.parametrize("scope", list(Scope))
def test_each_scope_allows_exactly_its_operations(keyed, scope: Scope) -> None:
    client, factory = keyed
    headers = _bearer(_add_key(factory, scope.value))
    for method, path, concrete in _operations(client):
        if path in OPEN_PATHS:
            continue
        needed = required_scope(method, path)
        resp = client.request(method, concrete, headers=headers)
        if scope.allows(needed):
            assert resp.status_code not in (401, 403), (scope, method, path, resp.text)
        else:
            body = _problem(resp, 403, "insufficient-scope")
            assert body["needed_scope"] == needed.value and body["scope"] == scope.value


def test_scopes_are_ordered() -> None:
    assert Scope.ADMIN.allows(Scope.WRITE) and Scope.ADMIN.allows(Scope.READ)
    assert Scope.WRITE.allows(Scope.READ) and not Scope.WRITE.allows(Scope.ADMIN)
    assert not Scope.READ.allows(Scope.WRITE)
    assert required_scope("GET", "/v1/jobs") is Scope.READ
    assert required_scope("HEAD", "/v1/jobs") is Scope.READ
    assert required_scope("POST", "/v1/categories") is Scope.WRITE
    assert required_scope("POST", "/v1/jobs/{job_id}/cancel") is Scope.ADMIN
    assert required_scope("DELETE", "/v1/labels/{label_id}") is Scope.ADMIN


# --------------------------------------------------------------------------- 401s


def test_bad_keys_are_401_with_an_invalid_token_challenge(keyed) -> None:
    client, factory = keyed
    token = _add_key(factory, "read")
    key_id = keys.parse_token(token)
    wrong_secret = f"sgx_{key_id}_{'A' * 43}"
    unknown = keys.generate_token()
    for value, words in [
        ("Basic dXNlcjpwYXNz", "must be 'Bearer <key>'"),
        ("Bearer", "must be 'Bearer <key>'"),
        ("Bearer not-a-key", "malformed"),
        ("Bearer " + "x" * 10_000, "malformed"),
        (f"Bearer {wrong_secret}", "invalid API key"),
        (f"Bearer {unknown}", "invalid API key"),
    ]:
        resp = client.get("/v1/jobs", headers={"Authorization": value})
        body = _problem(resp, 401, "unauthorized")
        assert words in body["detail"], (value[:40], body)
        assert resp.headers["WWW-Authenticate"] == 'Bearer realm="segxfer", error="invalid_token"'
    assert client.get("/v1/jobs", headers=_bearer(token)).status_code == 200
    assert client.get("/v1/jobs", headers={"Authorization": f"bearer  {token}"}).status_code == 200


def test_revoked_key_is_refused(keyed) -> None:
    client, factory = keyed
    token = _add_key(factory, "write")
    assert client.get("/v1/categories", headers=_bearer(token)).status_code == 200
    with factory() as session, session.begin():
        keys.revoke_key(session, keys.parse_token(token))
    body = _problem(client.get("/v1/categories", headers=_bearer(token)), 401, "unauthorized")
    assert "revoked" in body["detail"]


def test_last_use_is_recorded_once_a_minute(keyed, monkeypatch) -> None:
    client, factory = keyed
    token = _add_key(factory, "read")
    key_id = keys.parse_token(token)
    auth = client.app.state.auth
    writes = []
    real_touch = auth.touch
    monkeypatch.setattr(auth, "touch", lambda k: (writes.append(k), real_touch(k)))
    for _ in range(3):
        assert client.get("/v1/jobs", headers=_bearer(token)).status_code == 200
    assert writes == [key_id]
    with factory() as session:
        row = session.scalar(select(ApiKey).where(ApiKey.key_id == key_id))
        assert row.last_used_at is not None


# --------------------------------------------------------------------------- modes


def test_auto_mode_is_open_until_a_key_exists_and_never_reopens(tmp_path, caplog) -> None:
    caplog.set_level(logging.INFO, logger="segxferd.api.auth")
    url = f"sqlite:///{tmp_path / 'auto.db'}"
    settings = Settings(data_dir=tmp_path, database_url=url, auth="auto", auth_cache_seconds=0)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "NO AUTHENTICATION" in warnings[0].getMessage()
        assert client.post("/v1/categories", json={"name": "open"}).status_code == 201
        token = _add_key(client.app.state.factory, "read")
        _problem(client.get("/v1/categories"), 401, "unauthorized")  # at once
        assert client.get("/v1/categories", headers=_bearer(token)).status_code == 200
        with client.app.state.factory() as session, session.begin():
            keys.revoke_key(session, keys.parse_token(token))
        _problem(client.get("/v1/categories"), 401, "unauthorized")  # revoked: still keyed
    caplog.clear()
    # a restarted service finds the (revoked) key: keys required, no warning
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        assert not [r for r in caplog.records if r.levelno == logging.WARNING]
        assert any("API keys required" in r.getMessage() for r in caplog.records)
        _problem(client.get("/v1/categories"), 401, "unauthorized")


def test_auto_mode_without_keys_looks_up_once_per_cache_window(tmp_path, monkeypatch) -> None:
    """An open ``auto`` service trusts "no key yet" for SEGXFER_AUTH_CACHE_SECONDS: the
    hot routes cost no look-up per request, and a new key takes effect after it."""
    import time

    looked: list[int] = []
    real_any_keys = keys.any_keys

    def counted(session: Session) -> bool:
        looked.append(1)
        return real_any_keys(session)

    monkeypatch.setattr(keys, "any_keys", counted)
    url = f"sqlite:///{tmp_path / 'auto_cache.db'}"
    settings = Settings(data_dir=tmp_path, database_url=url, auth="auto", auth_cache_seconds=60)
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        looked.clear()  # start-up's own check
        for _ in range(5):
            assert client.get("/v1/categories").status_code == 200
        assert len(looked) == 1
    short = Settings(data_dir=tmp_path, database_url=url, auth="auto", auth_cache_seconds=0.2)
    with TestClient(create_app(short), raise_server_exceptions=False) as client:
        assert client.get("/v1/categories").status_code == 200
        token = _add_key(client.app.state.factory, "read")
        time.sleep(0.3)  # past the window: the key is found and required
        _problem(client.get("/v1/categories"), 401, "unauthorized")
        assert client.get("/v1/categories", headers=_bearer(token)).status_code == 200


def test_open_mode_ignores_keys_and_keys_mode_needs_one(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'modes.db'}"
    factory = make_sessionmaker(make_engine(url))
    upgrade(factory.kw["bind"])
    _add_key(factory, "read")
    opened = Settings(data_dir=tmp_path, database_url=url, auth="open")
    with TestClient(create_app(opened)) as client:
        assert client.post("/v1/categories", json={"name": "x"}).status_code == 201
    url2 = f"sqlite:///{tmp_path / 'empty.db'}"
    keyed = Settings(data_dir=tmp_path, database_url=url2, auth="keys")
    with TestClient(create_app(keyed)) as client:
        _problem(client.get("/v1/categories"), 401, "unauthorized")


def test_bootstrap_key_is_created_once_hashed_as_admin(tmp_path) -> None:
    url = f"sqlite:///{tmp_path / 'boot.db'}"
    token = keys.generate_token()
    settings = Settings(data_dir=tmp_path, database_url=url, auth="auto", bootstrap_key=token)
    with TestClient(create_app(settings)) as client:
        _problem(client.get("/v1/jobs"), 401, "unauthorized")
        assert client.get("/v1/jobs", headers=_bearer(token)).status_code == 200
        with client.app.state.factory() as session:
            (row,) = keys.list_keys(session)
            assert (row.name, row.scope, row.secret_hash) == (
                "bootstrap",
                "admin",
                hashlib.sha256(token.encode()).hexdigest(),
            )
    other = Settings(
        data_dir=tmp_path, database_url=url, auth="auto", bootstrap_key=keys.generate_token()
    )
    with TestClient(create_app(other)) as client:  # keys exist: the new one is ignored
        with client.app.state.factory() as session:
            assert len(keys.list_keys(session)) == 1
    bad = Settings(
        data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'b.db'}", bootstrap_key="x"
    )
    with pytest.raises(ApiKeyError, match="sgx_"), TestClient(create_app(bad)):
        pass


# --------------------------------------------------------------------------- Origin


def test_cross_origin_changes_are_refused(tmp_path) -> None:
    settings = make_settings(tmp_path, allowed_origins="https://lab.example, http://ui:3000/")
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        created = client.post("/v1/categories", json={"name": "mugs"})
        assert created.status_code == 201
        cid = created.json()["id"]
        upload = {"files": ("a.off", io.BytesIO(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"))}
        # the probe of issue 14 row 8: a cross-origin multipart upload
        resp = client.post(
            f"/v1/categories/{cid}/meshes", files=upload, headers={"Origin": "https://evil.example"}
        )
        body = _problem(resp, 403, "cross-origin")
        assert body["origin"] == "https://evil.example"
        with client.app.state.factory() as session:
            assert session.execute(text("SELECT count(*) FROM meshes")).scalar() == 0
        for origin in ("null", "http://testserver.evil", "https://testserver"):
            _problem(client.delete("/v1/labels/1", headers={"Origin": origin}), 403, "cross-origin")
        # same origin (the API's own pages), the allow-list, and reads pass
        for origin in (
            "http://testserver",
            "http://testserver:80",
            "HTTPS://LAB.EXAMPLE",
            "http://ui:3000",
        ):
            resp = client.post("/v1/categories", json={"name": origin}, headers={"Origin": origin})
            assert resp.status_code == 201, (origin, resp.text)
        assert (
            client.get("/v1/categories", headers={"Origin": "https://evil.example"}).status_code
            == 200
        )


# --------------------------------------------------------------------------- store


def test_only_the_hash_is_stored_on_both_backends(factory) -> None:
    with factory() as session, session.begin():
        row, token = keys.create_key(session, "robot arm 2", "write")
    assert token.startswith(f"sgx_{row.key_id}_") and len(token) == 60
    secret = token[len(f"sgx_{row.key_id}_") :]
    with factory() as session:
        dump = json.dumps(
            [list(map(str, r)) for r in session.execute(text("SELECT * FROM api_keys"))]
        )
        assert secret not in dump and token not in dump
        assert hashlib.sha256(token.encode()).hexdigest() in dump
        info = keys.verify(session, token)
        assert (info.key_id, info.name, info.scope) == (row.key_id, "robot arm 2", Scope.WRITE)
        with pytest.raises(AuthenticationError):
            keys.verify(session, token[:-1] + ("B" if token[-1] != "B" else "C"))
    with factory() as session, session.begin():
        first = keys.revoke_key(session, row.key_id).revoked_at
        assert keys.revoke_key(session, row.key_id).revoked_at == first
    with factory() as session:
        with pytest.raises(AuthenticationError, match="revoked"):
            keys.verify(session, token)
        assert keys.any_keys(session)
        with pytest.raises(ApiKeyNotFoundError):
            keys.revoke_key(session, "0" * 12)


@pytest.mark.parametrize(
    ("name", "scope", "words"),
    [
        ("", "read", "name"),
        ("a\x00b", "read", "name"),
        ("x" * 101, "read", "name"),
        ("k", "root", "scope"),
    ],
)
def test_bad_key_arguments_are_refused(factory, name, scope, words) -> None:
    with factory() as session, pytest.raises(ApiKeyError, match=words):
        keys.create_key(session, name, scope)


def test_migration_0007_up_and_down(engine: Engine) -> None:
    upgrade(engine)
    assert "api_keys" in inspect(engine).get_table_names()
    with make_sessionmaker(engine)() as session, session.begin():
        keys.create_key(session, "k", "admin")
    downgrade(engine, "0006")
    assert "api_keys" not in inspect(engine).get_table_names()
    with engine.connect() as conn:
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar() == "0006"
    upgrade(engine)
    with make_sessionmaker(engine)() as session:
        assert not keys.any_keys(session)


# --------------------------------------------------------------------------- client, CLI


def test_client_and_cli_send_the_key(keyed, monkeypatch) -> None:
    client, factory = keyed
    token = _add_key(factory, "write")
    with pytest.raises(ApiError) as info:
        Client(http=client).categories()
    assert info.value.status == 401
    api = Client(http=client, api_key=token)
    api.create_category("mugs")
    assert [c.name for c in api.categories()] == ["mugs"]
    monkeypatch.setenv("SEGXFER_API_KEY", token)
    assert [c.name for c in Client(http=client).categories()] == ["mugs"]
    monkeypatch.delenv("SEGXFER_API_KEY")
    # the verbs (and `segxfer view`, which resolves its category the same way) take
    # --key or $SEGXFER_API_KEY
    monkeypatch.setattr(cli, "make_client", lambda url: Client(http=client))
    result = runner.invoke(cli.app, ["categories", "--json"])
    assert result.exit_code == 1 and "401" in result.output
    result = runner.invoke(cli.app, ["categories", "--json", "--key", token])
    assert result.exit_code == 0, result.output
    assert [c["name"] for c in json.loads(result.stdout)] == ["mugs"]
    result = runner.invoke(cli.app, ["categories", "--json"], env={"SEGXFER_API_KEY": token})
    assert result.exit_code == 0, result.output
    found = cli._resolve_category(
        Client(http=client, api_key=token), "mugs", create=False, params=None
    )
    assert found.name == "mugs"


def test_keys_commands(tmp_path) -> None:
    env = {"SEGXFER_DATABASE_URL": f"sqlite:///{tmp_path / 'cli.db'}"}
    made = runner.invoke(cli.app, ["keys", "create", "--scope", "write", "--name", "ci"], env=env)
    assert made.exit_code == 0, made.output
    token = made.stdout.strip()
    key_id = keys.parse_token(token)
    assert key_id is not None and "shown only now" in made.stderr
    listed = runner.invoke(cli.app, ["keys", "list"], env=env)
    assert listed.exit_code == 0 and key_id in listed.stdout and "write" in listed.stdout
    assert token[len(f"sgx_{key_id}_") :] not in listed.stdout
    revoked = runner.invoke(cli.app, ["keys", "revoke", key_id], env=env)
    assert revoked.exit_code == 0 and "revoked" in revoked.stdout
    again = runner.invoke(cli.app, ["keys", "revoke", "0" * 12], env=env)
    assert again.exit_code == 1 and "no API key" in again.output
    bad = runner.invoke(cli.app, ["keys", "create", "--scope", "root", "--name", "x"], env=env)
    assert bad.exit_code == 1 and "scope" in bad.output
    generated = runner.invoke(cli.app, ["keys", "generate"])
    assert keys.parse_token(generated.stdout.strip()) is not None


@pytest.fixture
def served(monkeypatch) -> list[dict]:
    """``uvicorn.Server.run`` replaced by a recorder: serve checks access, then 'runs'."""
    import uvicorn

    calls: list[dict] = []

    def record(server: uvicorn.Server, sockets: object = None) -> None:
        config = server.config
        calls.append({"host": config.host, "port": config.port, "log_level": config.log_level})

    monkeypatch.setattr(uvicorn.Server, "run", record)
    return calls


@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.7", "::", "example.org"])
def test_serve_refuses_a_network_address_without_keys(tmp_path, served, host) -> None:
    env = {"SEGXFER_DATA_DIR": str(tmp_path), "SEGXFER_DATABASE_URL": ""}
    result = runner.invoke(cli.app, ["serve", "--host", host], env=env)
    assert result.exit_code == 2 and "refusing to serve" in result.output and served == []
    result = runner.invoke(cli.app, ["serve", "--host", host, "--insecure-open"], env=env)
    assert result.exit_code == 0, result.output
    assert served == [{"host": host, "port": 8000, "log_level": "info"}]


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_serve_on_loopback_starts_open(tmp_path, served, host) -> None:
    env = {"SEGXFER_DATA_DIR": str(tmp_path), "SEGXFER_DATABASE_URL": ""}
    result = runner.invoke(cli.app, ["serve", "--host", host], env=env)
    assert result.exit_code == 0, result.output
    assert served[0]["host"] == host


def test_serve_with_keys_starts_anywhere_and_keys_mode_needs_one(tmp_path, served) -> None:
    env = {"SEGXFER_DATA_DIR": str(tmp_path), "SEGXFER_DATABASE_URL": ""}
    refused = runner.invoke(cli.app, ["serve"], env={**env, "SEGXFER_AUTH": "keys"})
    assert refused.exit_code == 2 and "SEGXFER_AUTH=keys" in refused.output
    opened = runner.invoke(
        cli.app, ["serve", "--host", "0.0.0.0"], env={**env, "SEGXFER_AUTH": "open"}
    )
    assert opened.exit_code == 2 and "SEGXFER_AUTH=open" in opened.output
    boot = {**env, "SEGXFER_BOOTSTRAP_KEY": keys.generate_token()}
    assert runner.invoke(cli.app, ["serve", "--host", "0.0.0.0"], env=boot).exit_code == 0
    assert runner.invoke(cli.app, ["serve", "--host", "0.0.0.0"], env=env).exit_code == 0
    # docker-compose passes an empty SEGXFER_BOOTSTRAP_KEY when none is set: no key
    empty = {**env, "SEGXFER_DATA_DIR": str(tmp_path / "empty"), "SEGXFER_BOOTSTRAP_KEY": ""}
    refused = runner.invoke(cli.app, ["serve", "--host", "0.0.0.0"], env=empty)
    assert refused.exit_code == 2 and "refusing to serve" in refused.output
    fresh = {"SEGXFER_DATA_DIR": str(tmp_path / "fresh"), "SEGXFER_DATABASE_URL": ""}
    bad = runner.invoke(cli.app, ["serve"], env={**fresh, "SEGXFER_BOOTSTRAP_KEY": "pw"})
    assert bad.exit_code == 2 and "SEGXFER_BOOTSTRAP_KEY" in bad.output
    assert len(served) == 2


def test_an_anonymous_upload_is_refused_before_its_body_is_read(tmp_path) -> None:
    """The 401 comes from the middleware, before a route (or FastAPI's form parser)
    reads a byte of the body: an anonymous client cannot make the server read one."""
    app = create_app(make_settings(tmp_path, auth="keys"), migrate=False)
    reads: list[dict] = []
    sent: list[dict] = []

    async def receive() -> dict:
        reads.append({})
        return {"type": "http.request", "body": b"x" * 1024, "more_body": True}

    async def send(message: dict) -> None:
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/categories/1/meshes",
        "raw_path": b"/v1/categories/1/meshes",
        "root_path": "",
        "query_string": b"",
        "headers": [
            (b"host", b"testserver"),
            (b"content-type", b"multipart/form-data; boundary=x"),
            (b"content-length", b"100000000"),
        ],
        "client": ("127.0.0.1", 1),
        "server": ("testserver", 80),
    }
    anyio.run(app, scope, receive, send)
    assert reads == []
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 401
