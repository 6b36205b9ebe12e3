"""API v1 through the real app (TestClient, lifespan and migrations included), on SQLite
and on a fresh Postgres schema: categories, uploads and their limits, bad input
(problem+json naming the file and reason, nothing stored), jobs, health, 404s."""

from __future__ import annotations

import io
import struct
import zipfile

import numpy as np
import pytest
import trimesh
from _apihelpers import make_settings, mug_off, run_jobs
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from segxferd.api.app import create_app
from segxferd.store.models import Job, Mesh

pytest_plugins = ["_db", "_api"]

PROBLEM = "application/problem+json"


def _problem(resp, status: int) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["status"] == status
    assert body["type"].startswith("https://segxfer.dev/problems/")
    assert body["title"] and body["detail"]
    return body


def _category(api: TestClient, name: str = "mugs", params: dict | None = None) -> int:
    resp = api.post("/v1/categories", json={"name": name, "params": params or {"seed": 0}})
    assert resp.status_code == 201, resp.text
    return resp.json()["id"]


def _counts(api: TestClient) -> tuple[int, int]:
    factory = api.app.state.factory
    with factory() as s:
        return s.scalar(select(func.count(Mesh.id))), s.scalar(select(func.count(Job.id)))


def _files(items: list[tuple[str, bytes]]) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("files", (name, data, "application/octet-stream")) for name, data in items]


# --------------------------------------------------------------------------- health


def test_health_and_readiness(api: TestClient) -> None:
    assert api.get("/healthz").json() == {"status": "ok"}
    ready = api.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["status"] == "ready"


def test_readyz_is_503_on_an_unmigrated_database(engine, tmp_path) -> None:
    app = create_app(make_settings(tmp_path), engine=engine, migrate=False)
    with TestClient(app) as client:
        body = _problem(client.get("/readyz"), 503)
        assert "schema" in body["detail"]
        assert client.get("/healthz").status_code == 200


def test_openapi_document_lists_every_resource(api: TestClient) -> None:
    doc = api.get("/openapi.json").json()
    paths = set(doc["paths"])
    for p in (
        "/v1/categories",
        "/v1/categories/{category_id}/meshes",
        "/v1/meshes/{mesh_id}/grasps",
        "/v1/grasps/{grasp_id}",
        "/v1/grasps/{grasp_id}/labels",
        "/v1/clusters/{cluster_id}/labels",
        "/v1/labels/{label_id}",
        "/v1/jobs/{job_id}/cancel",
        "/healthz",
        "/readyz",
    ):
        assert p in paths, p


# --------------------------------------------------------------------------- categories


def test_category_create_get_list_and_conflict(api: TestClient) -> None:
    a = _category(api, "mugs")
    b = _category(api, "pliers", {"seed": 3, "physical_size": 0.15})
    got = api.get(f"/v1/categories/{b}").json()
    assert got["name"] == "pliers" and got["status"] == "pending"
    assert got["params"] == {"seed": 3, "physical_size": 0.15}
    assert got["counts"]["meshes"] == 0
    body = _problem(api.post("/v1/categories", json={"name": "mugs"}), 409)
    assert "mugs" in body["detail"]
    page = api.get("/v1/categories", params={"limit": 1}).json()
    assert [c["id"] for c in page["items"]] == [a]
    rest = api.get("/v1/categories", params={"limit": 1, "cursor": page["next_cursor"]}).json()
    assert [c["id"] for c in rest["items"]] == [b] and rest["next_cursor"] is None


@pytest.mark.parametrize(
    "body",
    [{}, {"name": ""}, {"name": "   "}, {"name": "x" * 201}, {"name": "a", "colour": "red"}],
)
def test_category_validation_is_422(api: TestClient, body: dict) -> None:
    problem = _problem(api.post("/v1/categories", json=body), 422)
    assert problem["errors"]


# --------------------------------------------------------------------------- uploads


def test_upload_many_then_duplicate_is_idempotent(api: TestClient) -> None:
    cat = _category(api)
    files = mug_off(2)
    resp = api.post(f"/v1/categories/{cat}/meshes", files=_files(files))
    assert resp.status_code == 202, resp.text
    body = resp.json()
    assert [m["created"] for m in body["meshes"]] == [True, True]
    assert [j["kind"] for j in body["jobs"]] == ["segment_category"]
    assert body["jobs"][0]["payload"]["category_id"] == cat
    # The same bytes again: nothing new, no job; the same ids come back.
    again = api.post(f"/v1/categories/{cat}/meshes", files=_files(files[:1]))
    assert again.status_code == 200
    assert again.json()["meshes"][0]["id"] == body["meshes"][0]["id"]
    assert again.json()["meshes"][0]["created"] is False and again.json()["jobs"] == []
    assert _counts(api) == (2, 1)
    # A new mesh before processing reuses the queued segmentation job.
    third = api.post(f"/v1/categories/{cat}/meshes", files=_files(mug_off(3)[2:]))
    assert third.json()["jobs"][0]["id"] == body["jobs"][0]["id"]
    listed = api.get(f"/v1/categories/{cat}/meshes").json()["items"]
    assert [m["name"] for m in listed] == [n for n, _ in mug_off(3)]


def test_upload_zip_download_and_segmentation(api: TestClient) -> None:
    cat = _category(api)
    files = mug_off(2)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("mugs/", b"")
        for name, data in files:
            zf.writestr(f"mugs/{name}", data)
        zf.writestr("__MACOSX/._junk", b"xx")
    resp = api.post(f"/v1/categories/{cat}/meshes", files=_files([("mugs.zip", buf.getvalue())]))
    assert resp.status_code == 202, resp.text
    meshes = resp.json()["meshes"]
    assert [m["name"] for m in meshes] == [f"mugs.zip/mugs/{n}" for n, _ in files]
    mesh_id = meshes[0]["id"]
    download = api.get(f"/v1/meshes/{mesh_id}/file")
    assert download.status_code == 200 and download.content == files[0][1]
    assert "attachment" in download.headers["content-disposition"]
    _problem(api.get(f"/v1/meshes/{mesh_id}/segmentation"), 409)

    assert run_jobs(api) == 1
    cat_out = api.get(f"/v1/categories/{cat}").json()
    assert cat_out["status"] == "ready"
    assert cat_out["counts"]["segmented_meshes"] == 2 and cat_out["counts"]["clusters"] >= 1
    seg = api.get(f"/v1/meshes/{mesh_id}/segmentation").json()
    mesh = api.get(f"/v1/meshes/{mesh_id}").json()
    assert mesh["segmented"] is True
    assert len(seg["labels"]) == mesh["n_faces"]
    assert len(seg["input_labels"]) == mesh["n_input_faces"]
    assert sorted(set(seg["labels"])) == list(range(seg["n_segments"]))
    segments = api.get(f"/v1/meshes/{mesh_id}/segments").json()
    assert sum(s["n_faces"] for s in segments) == mesh["n_faces"]
    clusters = api.get(f"/v1/categories/{cat}/clusters").json()
    members = sorted(i for c in clusters for i in c["segment_ids"])
    assert set(s["id"] for s in segments) <= set(members)
    jobs = api.get("/v1/jobs", params={"category": cat}).json()["items"]
    assert jobs[0]["status"] == "succeeded" and jobs[0]["finished_at"] is not None


def _off(vertices, faces) -> bytes:
    lines = ["OFF", f"{len(vertices)} {len(faces)} 0"]
    lines += [" ".join(repr(float(x)) for x in v) for v in vertices]
    lines += ["3 " + " ".join(str(int(i)) for i in f) for f in faces]
    return ("\n".join(lines) + "\n").encode()


def _two_boxes() -> bytes:
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([5, 0, 0])
    both = trimesh.util.concatenate([a, b])
    return _off(both.vertices, both.faces)


def _nan_box() -> bytes:
    box = trimesh.creation.box()
    v = np.array(box.vertices)
    v[0, 0] = np.nan
    return _off(v, box.faces)


def _flat() -> bytes:
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]], dtype=float)
    f = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [0, 2, 4]])
    return _off(v, f)


def _bad_stl() -> bytes:
    return b"\0" * 80 + struct.pack("<I", 1000) + b"\0" * 50  # claims 1000 triangles


BAD_FILES = [
    ("notes.off", b"hello, this is not a mesh\n", 422, "notes.off"),
    ("broken.obj", b"v 0 0 0\nv 1 0 0\nf 1 2 9\n", 422, "broken.obj"),
    ("short.stl", _bad_stl(), 422, "short.stl"),
    ("bad.ply", b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n", 422, "bad.ply"),
    ("two.off", _two_boxes(), 422, "two.off"),
    ("nan.off", _nan_box(), 422, "nan.off"),
    ("flat.off", _flat(), 422, "flat.off"),
    ("mesh.docx", b"PK\x03\x04", 415, "mesh.docx"),
]


@pytest.mark.parametrize(
    ("name", "data", "status", "named"), BAD_FILES, ids=[b[0] for b in BAD_FILES]
)
def test_bad_file_is_refused_and_nothing_is_stored(api, name, data, status, named) -> None:
    cat = _category(api)
    good = mug_off(1)
    resp = api.post(f"/v1/categories/{cat}/meshes", files=_files([*good, (name, data)]))
    body = _problem(resp, status)
    assert named in body["detail"]
    assert _counts(api) == (0, 0)  # the good file in the same request was rolled back too


def test_zip_slip_is_400_and_nothing_is_stored(api: TestClient) -> None:
    cat = _category(api)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("ok.off", mug_off(1)[0][1])
        zf.writestr("../x.off", mug_off(1)[0][1])
    body = _problem(
        api.post(f"/v1/categories/{cat}/meshes", files=_files([("a.zip", buf.getvalue())])), 400
    )
    assert "../x.off" in body["detail"] and body["file"] == "a.zip/../x.off"
    assert _counts(api) == (0, 0)


def test_not_a_zip_is_422(api: TestClient) -> None:
    cat = _category(api)
    body = _problem(
        api.post(f"/v1/categories/{cat}/meshes", files=_files([("a.zip", b"nope")])), 422
    )
    assert "a.zip" in body["detail"]


def test_limits_faces_file_and_body(engine, tmp_path) -> None:
    settings = make_settings(
        tmp_path, max_faces=500, max_file_bytes=200_000, max_upload_bytes=300_000
    )
    with TestClient(create_app(settings, engine=engine)) as client:
        cat = _category(client)
        name, data = mug_off(1, target_faces=1200)[0]
        body = _problem(
            client.post(f"/v1/categories/{cat}/meshes", files=_files([(name, data)])), 413
        )
        assert "faces" in body["detail"] and name in body["detail"]
        big = data + b"\n" * 200_000
        body = _problem(
            client.post(f"/v1/categories/{cat}/meshes", files=_files([(name, big)])), 413
        )
        assert "SEGXFER_MAX_FILE_BYTES" in body["detail"]
        huge = b"x" * 400_000
        body = _problem(
            client.post(f"/v1/categories/{cat}/meshes", files=_files([(name, huge)])), 413
        )
        assert "SEGXFER_MAX_UPLOAD_BYTES" in body["detail"]
        assert _counts(client) == (0, 0)


def test_upload_without_files_is_422(api: TestClient) -> None:
    cat = _category(api)
    _problem(api.post(f"/v1/categories/{cat}/meshes"), 422)


# --------------------------------------------------------------------------- jobs and 404s


def test_jobs_get_list_and_cancel(api: TestClient) -> None:
    cat = _category(api)
    job = api.post(f"/v1/categories/{cat}/meshes", files=_files(mug_off(1))).json()["jobs"][0]
    assert api.get(f"/v1/jobs/{job['id']}").json()["status"] == "queued"
    assert api.get("/v1/jobs", params={"status": "queued"}).json()["items"][0]["id"] == job["id"]
    cancelled = api.post(f"/v1/jobs/{job['id']}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["status"] == "cancelled"
    assert cancelled.json()["finished_at"] is not None
    _problem(api.post(f"/v1/jobs/{job['id']}/cancel"), 409)
    assert run_jobs(api) == 0  # a cancelled job is never claimed


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("get", "/v1/categories/999"),
        ("get", "/v1/categories/999/clusters"),
        ("get", "/v1/categories/999/meshes"),
        ("get", "/v1/categories/999/grasps"),
        ("get", "/v1/meshes/999"),
        ("get", "/v1/meshes/999/file"),
        ("get", "/v1/meshes/999/segmentation"),
        ("get", "/v1/meshes/999/grasps"),
        ("get", "/v1/grasps/999"),
        ("get", "/v1/grasps/999/transfers"),
        ("get", "/v1/grasps/999/labels"),
        ("get", "/v1/clusters/999/labels"),
        ("delete", "/v1/labels/999"),
        ("get", "/v1/jobs/999"),
        ("post", "/v1/jobs/999/cancel"),
        ("get", "/v1/nothing-here"),
    ],
)
def test_unknown_ids_are_404_problems(api: TestClient, method: str, path: str) -> None:
    body = _problem(getattr(api, method)(path), 404)
    if "999" in path:
        assert "999" in body["detail"]


def test_upload_to_unknown_category_is_404(api: TestClient) -> None:
    _problem(api.post("/v1/categories/999/meshes", files=_files(mug_off(1))), 404)


def test_bad_cursor_is_400(api: TestClient) -> None:
    cat = _category(api)
    _problem(api.get(f"/v1/categories/{cat}/grasps", params={"cursor": "!!nope"}), 400)
