"""What the OpenAPI document promises and the API keeps: every operation documents the
statuses any request may meet (400, 401, 403, 413, 422, 503 with ``Retry-After``, 500;
408 where there is a body) as problem+json; booleans are strict; multipart forms say
what a form can send; a download's name is RFC 6266 (``filename*``), never a 500 nor
an injected parameter; an import file that is not UTF-8 is a 422."""

from __future__ import annotations

from collections.abc import Iterator
from urllib.parse import quote, unquote

import pytest
from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from segxferd.api.disposition import content_disposition
from segxferd.api.openapi import COMMON_RESPONSES
from tests.segxferd._apihelpers import make_settings, mug_off

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    tmp = tmp_path_factory.mktemp("contract")
    settings = make_settings(tmp, max_faces=20_000)
    settings.database_url = f"sqlite:///{tmp / 'c.db'}"
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c


def test_every_operation_documents_the_common_statuses(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            codes = set(op["responses"])
            expected = {401, 403, 413, 503, 500}
            if op.get("parameters") or op.get("requestBody"):
                expected |= {400, 422}
            if op.get("requestBody"):
                expected.add(408)
            assert {str(c) for c in expected} <= codes, (method, path, codes)
            assert set(COMMON_RESPONSES) >= expected
            unavailable = op["responses"]["503"]
            assert list(unavailable["content"]) == [PROBLEM]
            assert unavailable["headers"]["Retry-After"]["required"] is True


def test_forms_state_what_a_form_can_send(client: TestClient) -> None:
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    upload = schemas["Body_upload_v1_categories__category_id__meshes_post"]["properties"]
    assert upload["files"]["minItems"] == 1
    assert upload["scale"]["type"] == "number" and "anyOf" not in upload["scale"]
    label = schemas["LabelCreate"]["properties"]["name"]
    assert "pattern" in label  # no control character, not blank


@pytest.mark.parametrize("body", [{"replan": 0}, {"replan": "false"}, {"replan": 1}])
def test_booleans_are_strict(client: TestClient, body: dict) -> None:
    resp = client.post("/v1/grasps/1/transfer", json=body)
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["loc"] == ["body", "replan"]
    sample = client.post("/v1/meshes/1/grasps/sample", json={"n": 1, "propagate": 0})
    assert sample.status_code == 422 and sample.json()["errors"][0]["loc"] == ["body", "propagate"]


def _params(header: str) -> dict[str, str]:
    """The parameters of a Content-Disposition value (quoted strings have no ';')."""
    out = {}
    for part in header.split(";")[1:]:
        key, _, value = part.strip().partition("=")
        out[key] = value
    return out


@pytest.mark.parametrize("name", ["杯子.off", 'evil.exe"; dummy=".off', "mug 01.off"])
def test_a_download_names_its_file_per_rfc_6266(client: TestClient, name: str) -> None:
    cat = client.post("/v1/categories", json={"name": f"cd-{len(name)}"}).json()["id"]
    (_, data), *_ = mug_off(1, 600)
    up = client.post(
        f"/v1/categories/{cat}/meshes",
        files=[("files", (name, data, "application/octet-stream"))],
    )
    assert up.status_code == 202, up.text
    stored = up.json()["meshes"][0]["name"]  # as the multipart encoder sent it
    resp = client.get(f"/v1/meshes/{up.json()['meshes'][0]['id']}/file")
    assert resp.status_code == 200 and resp.content == data
    header = resp.headers["content-disposition"]
    assert header == content_disposition(stored)
    params = _params(header)
    assert set(params) <= {"filename", "filename*"}, params  # nothing injected
    fallback = params["filename"]
    assert fallback.startswith('"') and fallback.endswith('"') and '"' not in fallback[1:-1]
    assert fallback.isascii()
    exact = params.get("filename*", "UTF-8''" + quote(stored, safe=""))
    assert unquote(exact.removeprefix("UTF-8''")) == stored


def test_content_disposition_value() -> None:
    assert (
        content_disposition("mug.off")
        == "attachment; filename=\"mug.off\"; filename*=UTF-8''mug.off"
    )
    assert content_disposition("杯子.off") == (
        "attachment; filename=\"__.off\"; filename*=UTF-8''%E6%9D%AF%E5%AD%90.off"
    )
    assert content_disposition('a"; b=".off') == (
        "attachment; filename=\"a__ b=_.off\"; filename*=UTF-8''a%22%3B%20b%3D%22.off"
    )


def test_an_import_that_is_not_utf8_is_422(client: TestClient) -> None:
    png = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"
    resp = client.post(
        "/v1/categories/import", files={"file": ("x.jsonl", png, "application/octet-stream")}
    )
    assert resp.status_code == 422, resp.text
    problem = resp.json()
    assert problem["type"].endswith("/invalid-import") and problem["field"] == "line 1"
    assert "not UTF-8" in problem["reason"]
