"""Category parameters and request fields refused at the API, naming the field (issue
14, rows 2 and 9): the parameter bomb, numbers past BOUNDS or +-MAX_MAGNITUDE, values
of the wrong type without Python's exception text, a negative or huge seed, and
booleans or integers given as other JSON types."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from tests.segxferd._apihelpers import mug_off

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"segmentation": {"d2_samples": 20_000_000}}, "params.segmentation.d2_samples"),
        ({"segmentation": {"k": 10**9}}, "params.segmentation.k"),
        ({"clustering": {"n_init": 10**9}}, "params.clustering.n_init"),
        ({"robustness": {"n_samples": 10**9}}, "params.robustness.n_samples"),
        ({"transfer": {"n_points": 10**9}}, "params.transfer.n_points"),
        ({"physical_size": 1e308}, "params.physical_size"),
        ({"scale": 1e-320}, "params.scale"),
        ({"transfer": {"repair_radius": 1e308}}, "params.transfer.repair_radius"),
        ({"gripper": {"max_width": 1e308}}, "params.gripper.max_width"),
        (
            {"transfer": {"alignment": {"score_points": "x"}}},
            "params.transfer.alignment.score_points",
        ),
        ({"segmentation": {"k": "x"}}, "params.segmentation.k"),
        ({"clustering": {"covariance_type": 5}}, "params.clustering.covariance_type"),
        ({"clustering": {"covariance_type": "round"}}, "params.clustering.covariance_type"),
        ({"clustering": {"balance": 1}}, "params.clustering.balance"),
        ({"seed": -1}, "params.seed"),
    ],
)
def test_parameter_bombs_and_bad_values_are_422_naming_the_field(
    api: TestClient, params: dict, field: str
) -> None:
    resp = api.post("/v1/categories", json={"name": "bomb", "params": params})
    assert resp.status_code == 422, resp.text
    body = resp.json()
    assert body["field"] == field, body
    for word in ("TypeError", "AssertionError", "not supported between", "Traceback"):
        assert word not in body["detail"]
    assert api.get("/v1/categories").json()["items"] == []


def test_defaults_and_in_bound_values_are_accepted(api: TestClient) -> None:
    params = {
        "seed": 3,
        "segmentation": {"d2_samples": 2000},
        "clustering": {"covariance_type": "full", "n_init": 3},
        "transfer": {"repair_radius": 0.01},
    }
    assert api.post("/v1/categories", json={"name": "ok", "params": params}).status_code == 201


@pytest.fixture
def mesh_id(api: TestClient) -> int:
    cat = api.post("/v1/categories", json={"name": "mugs"}).json()["id"]
    files = [("files", (n, d, "application/octet-stream")) for n, d in mug_off(1)]
    return api.post(f"/v1/categories/{cat}/meshes", files=files).json()["meshes"][0]["id"]


@pytest.mark.parametrize(
    ("body", "loc"),
    [
        ({"seed": -1}, ["body", "seed"]),
        ({"seed": 2**64}, ["body", "seed"]),
        ({"n": "5"}, ["body", "n"]),
        ({"n": 0}, ["body", "n"]),
        ({"n": 1001}, ["body", "n"]),
        ({"replan": 0}, ["body", "replan"]),
        ({"propagate": "yes"}, ["body", "propagate"]),
    ],
)
def test_sample_request_fields_out_of_bounds_are_422(
    api: TestClient, mesh_id: int, body: dict, loc: list[str]
) -> None:
    resp = api.post(f"/v1/meshes/{mesh_id}/grasps/sample", json=body)
    assert resp.status_code == 422, resp.text
    assert resp.json()["errors"][0]["loc"] == loc


def test_transfer_and_grasp_bodies_are_strict(api: TestClient, mesh_id: int) -> None:
    resp = api.post("/v1/grasps/1/transfer", json={"replan": 0})
    assert resp.status_code == 422 and resp.json()["errors"][0]["loc"] == ["body", "replan"]
    grasp = {"center": [0, 0, 0.05], "axis": [1, 0, 0]}
    resp = api.post(f"/v1/meshes/{mesh_id}/grasps", json={"grasps": [grasp], "propagate": 1})
    assert resp.status_code == 422 and resp.json()["errors"][0]["loc"] == ["body", "propagate"]


def test_validation_messages_carry_no_exception_names(api: TestClient) -> None:
    resp = api.get("/v1/meshes/+5")
    assert resp.status_code == 422
    msg = resp.json()["errors"][0]["msg"]
    assert not msg.startswith("Value error")
    assert "ASCII digits" in msg
