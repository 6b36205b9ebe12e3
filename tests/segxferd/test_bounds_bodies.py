"""Request bodies under their caps (issue 14, rows 3 and 9): JSON bodies over
SEGXFER_MAX_JSON_BYTES are 413 whether declared or chunked (chunked used to be 400),
uploads keep their own larger cap, and the upload routes the cap knows are exactly
the multipart routes of the OpenAPI document."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from segxferd.api.limits import UPLOAD_ROUTES
from tests.segxferd._apihelpers import make_settings, mug_off

pytest_plugins = ["tests.segxferd._db"]

JSON_CAP = 4096


@pytest.fixture
def api(engine, tmp_path):
    settings = make_settings(tmp_path, max_json_bytes=JSON_CAP, max_upload_bytes=2_000_000)
    with TestClient(create_app(settings, engine=engine), raise_server_exceptions=False) as c:
        yield c


def _big_json() -> bytes:
    return json.dumps({"name": "x", "params": {"pad": "y" * (JSON_CAP + 10)}}).encode()


def _is_413(resp, setting: str) -> None:
    assert resp.status_code == 413, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    assert setting in resp.json()["detail"]


def test_a_declared_json_body_over_the_cap_is_413(api: TestClient) -> None:
    resp = api.post(
        "/v1/categories", content=_big_json(), headers={"content-type": "application/json"}
    )
    _is_413(resp, "SEGXFER_MAX_JSON_BYTES")
    assert api.get("/v1/categories").json()["items"] == []


def test_a_chunked_json_body_over_the_cap_is_413(api: TestClient) -> None:
    data = _big_json()

    def chunks():
        for i in range(0, len(data), 1000):
            yield data[i : i + 1000]

    resp = api.post(
        "/v1/categories", content=chunks(), headers={"content-type": "application/json"}
    )
    assert "content-length" not in resp.request.headers
    _is_413(resp, "SEGXFER_MAX_JSON_BYTES")
    assert api.get("/v1/categories").json()["items"] == []


def test_a_json_body_under_the_cap_works(api: TestClient) -> None:
    assert api.post("/v1/categories", json={"name": "mugs"}).status_code == 201


def test_a_multipart_body_to_a_json_route_gets_the_json_cap(api: TestClient) -> None:
    resp = api.post("/v1/categories", files=[("files", ("a.off", b"x" * (JSON_CAP * 2)))])
    _is_413(resp, "SEGXFER_MAX_JSON_BYTES")


def test_an_upload_over_the_json_cap_uses_the_upload_cap(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    name, data = mug_off(1)[0]
    assert len(data) > JSON_CAP
    files = [("files", (name, data, "application/octet-stream"))]
    assert api.post(f"/v1/categories/{cat}/meshes", files=files).status_code == 202
    huge = [("files", (name, data * 100, "application/octet-stream"))]
    _is_413(api.post(f"/v1/categories/{cat}/meshes", files=huge), "SEGXFER_MAX_UPLOAD_BYTES")


def test_the_upload_routes_are_the_multipart_routes(api: TestClient) -> None:
    doc = api.app.openapi()
    multipart = {
        (method.upper(), path)
        for path, ops in doc["paths"].items()
        for method, op in ops.items()
        if "multipart/form-data" in op.get("requestBody", {}).get("content", {})
    }
    for method, path in multipart:
        concrete = path.replace("{category_id}", "1").replace("{mesh_id}", "1")
        assert any(m == method and p.fullmatch(concrete) for m, p in UPLOAD_ROUTES), path
    assert len(UPLOAD_ROUTES) == len(multipart)
