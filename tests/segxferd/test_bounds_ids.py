"""Ids at the API boundary, on SQLite and Postgres alike: every path id beyond the
``INTEGER`` column's range is 404 (never a 500 from the driver), ids that are not
plain ASCII digits are 422 naming the parameter, id filters and cursors are refused
422 naming theirs (issue 14, rows 4 and 9)."""

from __future__ import annotations

import base64
import re

import pytest
from fastapi.testclient import TestClient

from segxferd.store.ids import MAX_ID

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

PROBLEM = "application/problem+json"


def _id_routes(api: TestClient) -> list[tuple[str, str]]:
    """``(method, path template)`` of every route with an id in its path."""
    paths = api.app.openapi()["paths"]
    return [
        (method.upper(), path)
        for path, operations in sorted(paths.items())
        if re.search(r"\{\w+_id\}", path)
        for method in sorted(operations)
    ]


def _fill(template: str, value: str) -> str:
    return re.sub(r"\{\w+_id\}", value, template)


def test_every_id_route_is_covered(api: TestClient) -> None:
    routes = _id_routes(api)
    assert len(routes) >= 22, routes  # the issue counted 22 id routes


@pytest.mark.parametrize("value", [str(2**31), str(2**63), str(2**64), "9" * 40])
def test_out_of_range_path_ids_are_404(api: TestClient, value: str) -> None:
    for method, template in _id_routes(api):
        resp = api.request(method, _fill(template, value))
        assert resp.status_code == 404, (method, template, resp.status_code, resp.text)
        assert resp.headers["content-type"].startswith(PROBLEM)
        assert value in resp.json()["detail"]


def test_largest_id_in_range_is_an_ordinary_404(api: TestClient) -> None:
    for method, template in _id_routes(api):
        if method == "GET":
            resp = api.get(_fill(template, str(MAX_ID)))
            assert resp.status_code == 404, (template, resp.text)


@pytest.mark.parametrize("value", ["+5", "%201", "%EF%BC%91", "%C2%B2", "1_0", "0", "-1", "5.0"])
def test_path_ids_other_than_ascii_digits_are_422(api: TestClient, value: str) -> None:
    for method, template in _id_routes(api):
        resp = api.request(method, _fill(template, value))
        assert resp.status_code == 422, (method, template, value, resp.text)
        body = resp.json()
        param = re.search(r"\{(\w+_id)\}", template).group(1)
        assert body["errors"][0]["loc"] == ["path", param], body


@pytest.mark.parametrize(
    ("path", "param"),
    [("/v1/jobs", "category"), ("/v1/categories/{c}/grasps", "cluster")],
)
@pytest.mark.parametrize("value", [str(2**31), str(2**63), "+5", " 1", "１", "0"])
def test_id_filters_out_of_range_or_malformed_are_422(
    api: TestClient, path: str, param: str, value: str
) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    resp = api.get(path.format(c=cat), params={param: value})
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["loc"] == ["query", param]


def test_id_filters_in_range_work(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    assert api.get("/v1/jobs", params={"category": MAX_ID}).json()["items"] == []
    resp = api.get(f"/v1/categories/{cat}/grasps", params={"cluster": MAX_ID})
    assert resp.status_code == 200 and resp.json()["items"] == []


def _grasp_cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


@pytest.mark.parametrize(
    "cursor",
    [
        "999999999999999999",
        str(2**31),
        str(2**63),
        "²",
        "１",
        "+5",
        " 1",
        "0",
        "",
        "9" * 300,
    ],
)
@pytest.mark.parametrize(
    "path", ["/v1/categories", "/v1/jobs", "/v1/labels", "/v1/categories/{c}/meshes"]
)
def test_bad_id_cursors_are_422_naming_cursor(api: TestClient, path: str, cursor: str) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    resp = api.get(path.format(c=cat), params={"cursor": cursor})
    assert resp.status_code == 422, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    assert resp.json()["field"] == "cursor"


@pytest.mark.parametrize(
    "cursor",
    [
        "WzAuNSwgMWUzMF0",  # [0.5, 1e30]: an id of 1e30
        _grasp_cursor(f"[0.5,{2**31}]"),
        _grasp_cursor(f"[0.5,{2**63}]"),
        _grasp_cursor("[0.5,0]"),
        _grasp_cursor("[1e400,5]"),
        _grasp_cursor("[true,5]"),
        _grasp_cursor('["x",5]'),
        _grasp_cursor("[0.5,5.5]"),
        _grasp_cursor("[0.5]"),
        "%C2%B2",
        "A" * 1000,
    ],
)
def test_bad_grasp_cursors_are_422_naming_cursor(api: TestClient, cursor: str) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    resp = api.get(f"/v1/categories/{cat}/grasps?cursor={cursor}")
    assert resp.status_code == 422, resp.text
    assert resp.json()["field"] == "cursor"


def test_a_valid_grasp_cursor_still_pages(api: TestClient) -> None:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    resp = api.get(f"/v1/categories/{cat}/grasps", params={"cursor": _grasp_cursor("[0.5,7]")})
    assert resp.status_code == 200, resp.text


def _list_routes(api: TestClient) -> list[str]:
    """The path template of every GET route that takes a ``limit``."""
    paths = api.app.openapi()["paths"]
    return [
        path
        for path, operations in sorted(paths.items())
        if any(p["name"] == "limit" for p in operations.get("get", {}).get("parameters", []))
    ]


@pytest.mark.parametrize("value", ["+5", " 5", "５", "²", "1_0", "5.0", "0", "-1", ""])
def test_page_sizes_other_than_ascii_digits_are_422_naming_limit(
    api: TestClient, value: str
) -> None:
    """``limit`` follows the ids' rule: a page size written any other way than plain
    ASCII digits (or below 1) is refused on every list, naming the parameter."""
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    routes = _list_routes(api)
    assert len(routes) >= 6, routes
    for template in routes:
        path = _fill(template.replace("{category_id}", str(cat)), str(cat))
        resp = api.get(path, params={"limit": value})
        assert resp.status_code == 422, (template, value, resp.text)
        assert resp.json()["errors"][0]["loc"] == ["query", "limit"], resp.json()
        assert api.get(path, params={"limit": "5"}).status_code in (200, 404), template
