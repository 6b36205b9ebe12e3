"""Robot-ready grasps and units that cannot be missed (issue 13): every grasp of the API
carries its contact points and 4x4 gripper pose in metres on the scaled mesh; a
category or an upload declares its units; implausible sizes are warned about; a grasp
too wide for the gripper names the mesh's scaled size."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from sqlalchemy import select
from typer.testing import CliRunner

import segxferd.cli as cli
from segxfer.conventions import POSE_CONVENTION
from segxfer.datasets.synthetic import make_category
from segxferd.api.schemas import GraspOut
from segxferd.client import Client
from segxferd.service import create_service
from segxferd.settings import Settings
from segxferd.store.models import Job, JobStatus, Mesh
from segxferd.store.repo import mesh_geometry
from tests.segxferd._apihelpers import run_jobs

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

runner = CliRunner()


def _files(items: list[tuple[str, bytes]]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", (name, data, "application/octet-stream")) for name, data in items]


def _off(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    text = trimesh.Trimesh(vertices, faces, process=False).export(file_type="off")
    return text.encode() if isinstance(text, str) else text


def _mug(factor: float = 1.0, seed: int = 0) -> tuple[str, bytes]:
    """One synthetic mug (about 0.12 m long in metres), its coordinates times ``factor``."""
    m = make_category("mug", 1, seed=seed, target_faces=1200)[0]
    return f"mug{seed}.off", _off(m.vertices * factor, m.faces)


def _box(extents: tuple[float, float, float]) -> tuple[str, bytes]:
    box = trimesh.creation.box(extents)
    return "box.off", _off(box.vertices, box.faces)


def _category(api: TestClient, name: str, params: dict) -> int:
    resp = api.post("/v1/categories", json={"name": name, "params": params})
    assert resp.status_code == 201, resp.text
    return resp.json()["id"]


def _problem(resp, status: int) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    return resp.json()


def _stored(api: TestClient, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    with api.app.state.factory() as s:
        return mesh_geometry(s.get(Mesh, mesh_id))


def _line_on(vertices: np.ndarray, faces: np.ndarray) -> tuple[list[float], list[float]]:
    """A center/axis whose jaws close on the mesh (sampled with the library)."""
    from segxfer.grasp import GripperSpec
    from segxfer.sampling import sample_antipodal_grasps

    surface = trimesh.Trimesh(vertices, faces, process=False)
    grasp = sample_antipodal_grasps(surface, 1, GripperSpec(), seed=0).grasps[0]
    return grasp.center.tolist(), grasp.axis.tolist()


def _check_robot_ready(grasp: dict, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Contact points = the barycentric interpolation on the scaled mesh; the pose and
    width agree with them."""
    points = np.array([c["point"] for c in grasp["contacts"]])
    for c, p in zip(grasp["contacts"], points, strict=True):
        expected = np.asarray(c["barycentric"]) @ vertices[faces[c["face"]]]
        np.testing.assert_allclose(p, expected, rtol=0, atol=1e-9)
    c1, c2 = points
    assert grasp["width"] == pytest.approx(np.linalg.norm(c2 - c1), abs=1e-9)
    pose = np.asarray(grasp["pose"])
    assert pose.shape == (4, 4)
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1], atol=0)
    R = pose[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R[:, 0], (c2 - c1) / np.linalg.norm(c2 - c1), atol=1e-9)
    np.testing.assert_allclose(pose[:3, 3], (c1 + c2) / 2, atol=1e-9)
    np.testing.assert_allclose(R[:, 1], np.cross(R[:, 2], R[:, 0]), atol=1e-12)
    GraspOut.model_validate({**grasp, "labels": grasp.get("labels")})  # the client's model


def test_grasps_carry_points_and_pose_in_metres_on_a_mm_file(api: TestClient) -> None:
    """A mug in millimetres in a category with units "mm": stored scale 0.001, and every
    grasp the API gives (created, got, listed) is robot-ready in metres."""
    cat = _category(api, "mm-mugs", {"seed": 0, "units": "mm"})
    up = api.post(f"/v1/categories/{cat}/meshes", files=_files([_mug(1000.0)]))
    assert up.status_code == 202, up.text
    mesh = up.json()["meshes"][0]
    assert (mesh["scale"], mesh["units"], mesh["warnings"]) == (0.001, "mm", [])
    vertices, faces = _stored(api, mesh["id"])
    assert 0.05 < np.ptp(vertices, axis=0).max() < 0.2  # metres, not millimetres
    center, axis = _line_on(vertices, faces)
    body = {"grasps": [{"center": center, "axis": axis}], "propagate": False}
    created = api.post(f"/v1/meshes/{mesh['id']}/grasps", json=body)
    assert created.status_code == 201, created.text
    grasp = created.json()["grasps"][0]
    _check_robot_ready(grasp, vertices, faces)
    assert 0.0 < grasp["width"] <= 0.085
    _check_robot_ready(api.get(f"/v1/grasps/{grasp['id']}").json(), vertices, faces)
    listed = api.get(f"/v1/meshes/{mesh['id']}/grasps").json()["items"]
    assert [g["id"] for g in listed] == [grasp["id"]]
    _check_robot_ready(listed[0], vertices, faces)
    assert listed[0]["pose"] == grasp["pose"]


def test_transferred_grasps_are_robot_ready(api: TestClient) -> None:
    cat = _category(api, "mugs", {"seed": 0, "robustness": {"n_samples": 5}})
    files = [_mug(seed=s) for s in range(3)]
    meshes = api.post(f"/v1/categories/{cat}/meshes", files=_files(files)).json()["meshes"]
    run_jobs(api)
    vertices, faces = _stored(api, meshes[0]["id"])
    center, axis = _line_on(vertices, faces)
    body = {"grasps": [{"center": center, "axis": axis}]}
    assert api.post(f"/v1/meshes/{meshes[0]['id']}/grasps", json=body).status_code == 202
    run_jobs(api)
    items = api.get(f"/v1/categories/{cat}/grasps", params={"kind": "transferred"}).json()
    assert items["items"]
    for g in items["items"]:
        _check_robot_ready(g, *_stored(api, g["mesh_id"]))


def test_pose_convention_is_stated_in_the_openapi_schema(api: TestClient) -> None:
    schema = api.get("/openapi.json").json()["components"]["schemas"]
    assert POSE_CONVENTION in schema["GraspOut"]["properties"]["pose"]["description"]
    robustness = schema["GraspOut"]["properties"]["robustness"]["description"]
    assert "force closure" in robustness and "sqrt(R (1 - R) / n_samples)" in robustness
    assert "metres" in schema["ContactOut"]["properties"]["point"]["description"]


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"units": "ft"}, "params.units"),
        ({"units": 1}, "params.units"),
        ({"units": "mm", "scale": 0.001}, "params.units"),
        ({"physical_size": 0.1, "units": "cm"}, "params.units"),
    ],
)
def test_category_units_are_checked(api: TestClient, params: dict, field: str) -> None:
    problem = _problem(api.post("/v1/categories", json={"name": "c", "params": params}), 422)
    assert problem["field"] == field, problem


def test_upload_units_apply_where_the_category_declares_none(api: TestClient) -> None:
    free = _category(api, "free", {"seed": 0})
    up = api.post(
        f"/v1/categories/{free}/meshes", files=_files([_mug(100.0)]), data={"units": "cm"}
    )
    assert up.status_code == 202, up.text
    mesh = up.json()["meshes"][0]
    assert (mesh["scale"], mesh["units"], mesh["warnings"]) == (0.01, "cm", [])
    # the same file again with another size: the stored copy keeps its scale, and says so
    again = api.post(
        f"/v1/categories/{free}/meshes", files=_files([_mug(100.0)]), data={"scale": 1}
    ).json()["meshes"][0]
    assert again["scale"] == 0.01 and "not applied" in again["warnings"][0]

    both = api.post(
        f"/v1/categories/{free}/meshes",
        files=_files([_mug(seed=1)]),
        data={"units": "m", "scale": "1"},
    )
    assert _problem(both, 422)["field"] == "units"
    bad = api.post(
        f"/v1/categories/{free}/meshes", files=_files([_mug(seed=1)]), data={"units": "yd"}
    )
    problem = _problem(bad, 422)
    assert problem["field"] == "units" and problem["type"].endswith("/invalid-upload-size")


def test_upload_units_may_not_conflict_with_the_category(api: TestClient) -> None:
    mm = _category(api, "mm", {"seed": 0, "units": "mm"})
    files = _files([_mug(1000.0)])
    conflict = api.post(f"/v1/categories/{mm}/meshes", files=files, data={"units": "cm"})
    problem = _problem(conflict, 422)
    assert problem["field"] == "units" and "'mm'" in problem["detail"], problem
    with api.app.state.factory() as s:
        assert s.scalars(select(Mesh.id)).all() == []  # nothing stored
    same = api.post(f"/v1/categories/{mm}/meshes", files=files, data={"units": "mm"})
    assert same.status_code == 202 and same.json()["meshes"][0]["scale"] == 0.001


def test_an_implausible_size_is_warned_in_the_upload_and_the_job(api: TestClient) -> None:
    """PSB cup 21 taken as metres is a 1.66 m cup: the upload, and the job, say so."""
    cat = _category(api, "big", {"seed": 0})
    up = api.post(
        f"/v1/categories/{cat}/meshes",
        files=_files([_box((1.66, 0.5, 0.3)), _mug(0.05, seed=2), _mug(seed=3)]),
    )
    assert up.status_code == 202, up.text
    big, tiny, fine = up.json()["meshes"]
    assert len(big["warnings"]) == 1, big
    assert "longest side 1.66 m" in big["warnings"][0] and "over 1 m" in big["warnings"][0]
    assert "the file taken as metres" in big["warnings"][0]
    assert "physical_size, scale or units" in big["warnings"][0]
    assert "under 1 cm" in tiny["warnings"][0]
    assert fine["warnings"] == []
    run_jobs(api, max_jobs=1)
    with api.app.state.factory() as s:
        job = s.scalars(select(Job).where(Job.kind == "segment_category")).one()
        assert job.result["warnings"] == [big["warnings"][0], tiny["warnings"][0]]
    # A mesh added to the processed category: its add_mesh job says the same.
    later = api.post(f"/v1/categories/{cat}/meshes", files=_files([_box((2.5, 0.4, 0.3))]))
    assert later.status_code == 202, later.text
    (added,) = later.json()["meshes"]
    assert "longest side 2.5 m" in added["warnings"][0]
    run_jobs(api)
    with api.app.state.factory() as s:
        job = s.scalars(select(Job).where(Job.kind == "add_mesh")).one()
        assert job.status == JobStatus.SUCCEEDED, job.error
        assert job.result["warnings"] == added["warnings"]


@pytest.mark.parametrize("form", ["center_axis", "contacts"])
def test_a_too_wide_grasp_names_the_scaled_size(api: TestClient, form: str) -> None:
    cat = _category(api, "wide", {"seed": 0})
    up = api.post(f"/v1/categories/{cat}/meshes", files=_files([_box((1.66, 0.5, 0.3))]))
    mesh = up.json()["meshes"][0]
    if form == "center_axis":
        spec = {"center": [0.0, 0.0, 0.0], "axis": [1.0, 0.0, 0.0]}
    else:  # the two ends of the box: 1.66 m apart
        spec = {"contacts": [{"point": [-0.83, 0.0, 0.0]}, {"point": [0.83, 0.0, 0.0]}]}
    body = {"grasps": [spec], "propagate": False}
    problem = _problem(api.post(f"/v1/meshes/{mesh['id']}/grasps", json=body), 422)
    detail = problem["detail"]
    assert "max_opening" in detail and "the mesh is 1.66 m long" in detail, detail
    assert "scale 1: the file taken as metres" in detail
    assert "set the category's physical_size or units" in detail


@pytest.fixture
def cli_api(tmp_path, monkeypatch):
    settings = Settings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path}/db.sqlite")
    app = create_service(settings, worker=False)
    with TestClient(app) as http:
        api = Client(http=http)
        monkeypatch.setattr(cli, "make_client", lambda url: api)
        yield api


def test_cli_upload_takes_units_and_prints_warnings(cli_api, tmp_path) -> None:
    name, data = _box((1.66, 0.5, 0.3))
    (tmp_path / name).write_bytes(data)
    result = runner.invoke(cli.app, ["upload", "boxes", str(tmp_path / name)])
    assert result.exit_code == 0, result.output
    assert "warning:" in result.stderr and "1.66 m" in result.stderr
    name, data = _mug(1000.0)
    (tmp_path / name).write_bytes(data)
    result = runner.invoke(cli.app, ["upload", "mm-mugs", str(tmp_path / name), "--units", "mm"])
    assert result.exit_code == 0, result.output
    assert "warning" not in result.stderr
    cat = next(c for c in cli_api.categories() if c.name == "mm-mugs")
    assert cat.params == {"units": "mm"}
    assert [m.scale for m in cli_api.meshes(cat.id)] == [0.001]
    # an existing category without a size: the option sizes these files only
    name, data = _mug(100.0, seed=1)
    (tmp_path / name).write_bytes(data)
    result = runner.invoke(
        cli.app, ["upload", "boxes", str(tmp_path / name), "--units", "cm", "--json"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["meshes"][0]["scale"] == 0.01
