"""Plain-text fields on SQLite and Postgres alike: a NUL or other control character,
a lone surrogate, or more characters than the column holds is refused 422 naming
the field (Postgres used to answer 500, SQLite stored it) — issue 14, row 4."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from tests.segxferd._apihelpers import mug_off

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

BAD = ["a\x00b", "tab\there", "line\nbreak", "bell\x07", "\ud800"]


def _post_json(api: TestClient, path: str, body: dict):
    """POST ``body`` as JSON with every non-ASCII character escaped (a lone surrogate
    travels as ``\\ud800``, as a client that writes JSON by hand sends it)."""
    return api.post(
        path, content=json.dumps(body).encode(), headers={"content-type": "application/json"}
    )


def _loc(resp) -> list[str]:
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    return resp.json()["errors"][0]["loc"]


@pytest.mark.parametrize("name", BAD)
def test_category_names_with_control_characters_are_422(api: TestClient, name: str) -> None:
    assert _loc(_post_json(api, "/v1/categories", {"name": name})) == ["body", "name"]
    assert api.get("/v1/categories").json()["items"] == []


def test_category_name_over_the_column_is_422(api: TestClient) -> None:
    assert _loc(api.post("/v1/categories", json={"name": "x" * 201})) == ["body", "name"]
    assert api.post("/v1/categories", json={"name": "杯子 " + "x" * 190}).status_code == 201


@pytest.mark.parametrize("value", [*BAD[:-1], "x" * 101])  # httpx cannot send a surrogate
def test_filters_with_control_characters_or_too_long_are_422(api: TestClient, value: str) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    assert _loc(api.get(f"/v1/categories/{cat}/grasps", params={"label": value})) == [
        "query",
        "label",
    ]
    assert _loc(api.get("/v1/labels", params={"name": value})) == ["query", "name"]
    assert _loc(api.get("/v1/jobs", params={"kind": value + "x" * 64})) == ["query", "kind"]


def test_grasp_labels_with_control_characters_are_422(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    up = api.post(
        f"/v1/categories/{cat}/meshes",
        files=[("files", (n, d, "application/octet-stream")) for n, d in mug_off(1)],
    )
    mesh = up.json()["meshes"][0]["id"]
    body = {"grasps": [{"center": [0, 0, 0.05], "axis": [1, 0, 0]}], "labels": ["po\x00ur"]}
    assert _loc(api.post(f"/v1/meshes/{mesh}/grasps", json=body))[:2] == ["body", "labels"]


def _multipart(name: str, data: bytes) -> tuple[bytes, str]:
    """A multipart body with the file name's bytes as they are (httpx would
    percent-encode a control character; a hand-written client need not)."""
    boundary = "b0undary"
    body = (
        (
            f"--{boundary}\r\n"
            f'Content-Disposition: form-data; name="files"; filename="{name}"\r\n'
            "Content-Type: application/octet-stream\r\n\r\n"
        ).encode()
        + data
        + f"\r\n--{boundary}--\r\n".encode()
    )
    return body, f"multipart/form-data; boundary={boundary}"


@pytest.mark.parametrize("name", ["a\x00.off", "x" * 252 + ".off", "bad\x07.off"])
def test_upload_file_names_with_control_characters_or_too_long_are_422(
    api: TestClient, name: str
) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    body, content_type = _multipart(name, mug_off(1)[0][1])
    resp = api.post(
        f"/v1/categories/{cat}/meshes", content=body, headers={"content-type": content_type}
    )
    assert resp.status_code == 422, resp.text
    assert resp.json()["type"].endswith("/invalid-file-name")
    assert api.get(f"/v1/categories/{cat}/meshes").json()["items"] == []


def test_a_255_character_unicode_name_is_stored(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    name = "杯" * 251 + ".off"
    body, content_type = _multipart(name, mug_off(1)[0][1])
    resp = api.post(
        f"/v1/categories/{cat}/meshes", content=body, headers={"content-type": content_type}
    )
    assert resp.status_code == 202, resp.text
    assert resp.json()["meshes"][0]["name"] == name
