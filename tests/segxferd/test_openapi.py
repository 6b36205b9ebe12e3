"""The OpenAPI document and the docs pages: examples on every body, problem+json on
every error, Swagger UI and ReDoc served without a network."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from segxferd.api.app import create_app
from segxferd.api.openapi import _PROBLEMS, EXAMPLES, ProblemOut, _problem_example
from segxferd.settings import Settings


@pytest.fixture(scope="module")
def client(tmp_path_factory) -> TestClient:
    db = tmp_path_factory.mktemp("openapi") / "store.db"
    app = create_app(Settings(database_url=f"sqlite:///{db}"))
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def doc(client) -> dict:
    r = client.get("/openapi.json")
    assert r.status_code == 200
    return r.json()


def _operations(doc: dict):
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            yield f"{method.upper()} {path}", path, op


@pytest.mark.parametrize(
    ("model", "example"), list(EXAMPLES.items()), ids=lambda v: getattr(v, "__name__", "")
)
def test_every_example_is_valid_for_its_model(model, example) -> None:
    model.model_validate(example)


@pytest.mark.parametrize("status", sorted(_PROBLEMS))
def test_problem_examples_are_problems(status) -> None:
    body = ProblemOut.model_validate(_problem_example(status))
    assert body.status == status and body.type.startswith("https://segxfer.dev/problems/")


def test_every_json_body_and_success_has_an_example(doc) -> None:
    missing = []
    for name, _, op in _operations(doc):
        for media, body in op.get("requestBody", {}).get("content", {}).items():
            if "example" not in body:
                missing.append(f"{name} request {media}")
        for code, response in op["responses"].items():
            content = response.get("content", {})
            if int(code) < 400 and "application/json" in content:
                if "example" not in content["application/json"]:
                    missing.append(f"{name} {code}")
    assert missing == []


def test_every_error_is_a_problem_and_every_operation_documents_500(doc) -> None:
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    problem = doc["components"]["schemas"]["ProblemOut"]
    assert {"type", "title", "status", "detail"} <= set(problem["required"])
    for name, path, op in _operations(doc):
        responses = op["responses"]
        assert "500" in responses, name
        if re.search(r"\{\w+_id\}", path):
            assert "404" in responses, name
        for code, response in responses.items():
            if int(code) >= 400:
                content = response["content"]
                assert list(content) == ["application/problem+json"], (name, code)
                media = content["application/problem+json"]
                assert media["schema"] == {"$ref": "#/components/schemas/ProblemOut"}
                assert media["example"]["status"] == int(code), (name, code)


def test_a_real_error_matches_its_documented_schema(client) -> None:
    r = client.get("/v1/meshes/4242")
    assert r.status_code == 404
    assert r.headers["content-type"].startswith("application/problem+json")
    assert ProblemOut.model_validate(r.json()).detail == "mesh 4242 not found"


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_their_assets_from_the_app(client, page) -> None:
    html = client.get(page)
    assert html.status_code == 200
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", html.text)
    urls += re.findall(r"""url: ?["']([^"']+)["']""", html.text)
    external = [u for u in urls if u.startswith(("http:", "https:", "//"))]
    assert external == [], external
    assets = [u for u in urls if u.endswith((".js", ".css"))]
    assert assets, html.text[:500]
    for url in assets:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 10_000, url


def test_the_grasp_example_is_one_grasp() -> None:
    # Points, pose and width of the documented grasp agree with the pose convention.
    import numpy as np

    from segxfer.grasp import contact_points, grasp_poses
    from segxferd.api import schemas

    g = EXAMPLES[schemas.GraspOut]
    c, a, w = np.array([g["center"]]), np.array([g["axis"]]), np.array([g["width"]])
    np.testing.assert_allclose(grasp_poses(c, a)[0], g["pose"], atol=1e-12)
    np.testing.assert_allclose(contact_points(c, a, w)[0], [x["point"] for x in g["contacts"]])
