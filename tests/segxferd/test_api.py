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
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from segxferd.api.app import create_app
from segxferd.store.models import Grasp, Job, Mesh
from tests.segxferd._apihelpers import make_settings, mug_off, run_jobs

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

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


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"colour": "red"}, "params.colour"),
        ({"segmentation": {"k": 0}}, "params.segmentation"),
        ({"segmentation": {"kk": 3}}, "params.segmentation"),
        ({"clustering": {"n_init": 2, "bogus": 1}}, "params.clustering.bogus"),
        ({"physical_size": -1}, "params.physical_size"),
        ({"physical_size": 0.1, "scale": 1}, "params.scale"),
        ({"robustness": {"n_samples": 0}}, "params.robustness"),
        ({"gripper": {"max_opening": "wide"}}, "params.gripper"),
        ({"transfer": {"contacts": "glue"}}, "params.transfer"),
        ({"seed": -3}, "params.seed"),
    ],
)
def test_category_params_are_checked_at_creation(api: TestClient, params, field) -> None:
    problem = _problem(api.post("/v1/categories", json={"name": "x", "params": params}), 422)
    assert problem["field"].startswith(field), problem
    assert api.get("/v1/categories").json()["items"] == []  # nothing stored


def test_every_documented_param_is_accepted(api: TestClient) -> None:
    params = {
        "seed": 1,
        "physical_size": 0.15,
        "segmentation": {"k": 8},
        "clustering": {"n_init": 2},
        "gripper": {"max_opening": 0.1},
        "robustness": {"n_samples": 20},
        "transfer": {"contacts": "segment"},
        "replan": {},
        "sampler": {},
    }
    assert api.post("/v1/categories", json={"name": "ok", "params": params}).status_code == 201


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

    assert run_jobs(api) == 2  # segment_category, then the align_category it queues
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


def test_bad_cursor_is_422(api: TestClient) -> None:
    cat = _category(api)
    _problem(api.get(f"/v1/categories/{cat}/grasps", params={"cursor": "!!nope"}), 422)


@pytest.mark.parametrize("path", ["/v1/categories", "/v1/jobs", "/v1/labels"])
def test_bad_id_cursor_is_422(api: TestClient, path: str) -> None:
    _problem(api.get(path, params={"cursor": "abc"}), 422)


# --------------------------------------------------------------------------- grasps


def _sampled_line(api: TestClient, mesh_id: int) -> tuple[list[float], list[float], float]:
    """A center/axis whose jaws close on the stored mesh (sampled with the library)."""
    import trimesh as tm

    from segxfer.grasp import GripperSpec
    from segxfer.io import load_mesh
    from segxfer.sampling import sample_antipodal_grasps

    mesh = api.get(f"/v1/meshes/{mesh_id}").json()
    m = load_mesh(api.get(f"/v1/meshes/{mesh_id}/file").content, file_type=mesh["format"])
    surface = tm.Trimesh(np.asarray(m.vertices) * mesh["scale"], np.asarray(m.faces), process=False)
    grasp = sample_antipodal_grasps(surface, 1, GripperSpec(), seed=0).grasps[0]
    center, axis, width = grasp.center, grasp.axis, grasp.width
    return center.tolist(), axis.tolist(), float(width)


def test_a_bad_label_on_new_grasps_is_a_422(api: TestClient) -> None:
    """A control character in a label is refused at the body (422 naming the label and
    the character; the store's LabelError would say the same), nothing stored."""
    cat = _category(api)
    m0 = api.post(f"/v1/categories/{cat}/meshes", files=_files(mug_off(1))).json()["meshes"][0]
    center, axis, _ = _sampled_line(api, m0["id"])
    body = {"grasps": [{"center": center, "axis": axis}], "propagate": False, "labels": ["po\nur"]}
    problem = _problem(api.post(f"/v1/meshes/{m0['id']}/grasps", json=body), 422)
    assert problem["errors"][0]["loc"] == ["body", "labels", "0"]
    assert "U+000A" in problem["detail"]
    with api.app.state.factory() as s:
        assert s.scalar(select(func.count(Grasp.id))) == 0  # the grasp went with it


def test_grasps_add_validate_query_page_and_label(api: TestClient) -> None:
    cat = _category(api, params={"seed": 0, "robustness": {"n_samples": 10}})
    meshes = api.post(f"/v1/categories/{cat}/meshes", files=_files(mug_off(3))).json()["meshes"]
    m0 = meshes[0]["id"]
    # Before processing, propagation is refused; storing alone is fine.
    center, axis, width = _sampled_line(api, m0)
    body = {"grasps": [{"center": center, "axis": axis}], "propagate": True}
    _problem(api.post(f"/v1/meshes/{m0}/grasps", json=body), 409)
    assert run_jobs(api) == 2  # segment, align

    bad = [
        ({"center": center, "axis": [1.0, 1.0, 0.0]}, "axis"),
        ({"contacts": [{"point": [5.0, 5.0, 5.0]}, {"point": center}]}, "contacts[0].point"),
        (
            {
                "contacts": [
                    {"face": 10**6, "barycentric": [1, 0, 0]},
                    {"face": 0, "barycentric": [1, 0, 0]},
                ]
            },
            "contacts[0]",
        ),
    ]
    for spec, field in bad:
        problem = _problem(
            api.post(f"/v1/meshes/{m0}/grasps", json={"grasps": [body["grasps"][0], spec]}), 422
        )
        assert problem["index"] == 1 and problem["field"].startswith(field), problem
    # The same line on a category whose gripper opens only half as wide.
    tiny = _category(api, "tiny-gripper", {"seed": 0, "gripper": {"max_opening": width / 2}})
    t0 = api.post(f"/v1/categories/{tiny}/meshes", files=_files(mug_off(1))).json()["meshes"][0]
    problem = _problem(
        api.post(f"/v1/meshes/{t0['id']}/grasps", json={**body, "propagate": False}), 422
    )
    assert "max_opening" in problem["detail"], problem
    _problem(api.post("/v1/meshes/999/grasps", json=body), 404)
    with api.app.state.factory() as s:
        assert s.scalar(select(func.count()).select_from(select(Grasp.id).subquery())) == 0

    created = api.post(f"/v1/meshes/{m0}/grasps", json={**body, "labels": ["pour"]})
    assert created.status_code == 202, created.text
    grasp = created.json()["grasps"][0]
    assert grasp["labels"] == ["pour"] and grasp["kind"] == "human"
    assert grasp["segment_id"] is not None and created.json()["job"]["kind"] == "propagate_grasps"
    assert run_jobs(api) == 3  # the tiny-gripper category's segment + align, then this
    detail = api.get(f"/v1/grasps/{grasp['id']}").json()
    assert detail["robustness"] is not None
    down = detail["provenance"]["down"]
    assert down and all(step["transfer"]["status"] == "succeeded" for step in down)
    child = down[0]["grasp"]
    assert child["kind"] == "transferred" and child["root_id"] == grasp["id"]
    assert "pour" in child["labels"]
    up = api.get(f"/v1/grasps/{child['id']}").json()["provenance"]["up"]
    assert up[0]["grasp"]["id"] == grasp["id"]

    # Paging one by one gives the full best-first list, for the mesh and the category.
    full = api.get(f"/v1/categories/{cat}/grasps", params={"limit": 500}).json()["items"]
    ids, cursor = [], None
    while True:
        params = {"limit": 1, **({"cursor": cursor} if cursor else {})}
        page = api.get(f"/v1/categories/{cat}/grasps", params=params).json()
        ids += [g["id"] for g in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert ids == [g["id"] for g in full] and len(ids) == 1 + len(down)
    keys = [(-1.0 if g["robustness"] is None else g["robustness"]) for g in full]
    assert keys == sorted(keys, reverse=True)
    other = child["mesh_id"]
    poured = api.get(f"/v1/meshes/{other}/grasps", params={"label": "pour"}).json()["items"]
    assert child["id"] in [g["id"] for g in poured]
    assert api.get(f"/v1/meshes/{other}/grasps", params={"kind": "human"}).json()["items"] == []
    assert api.get(f"/v1/meshes/{other}/grasps", params={"min_robustness": 1.01}).status_code == 422

    # Removing the direct label takes it off the whole lineage.
    labels = api.get(f"/v1/grasps/{grasp['id']}/labels").json()
    direct = next(x for x in labels if x["direct"])
    propagated = api.get(f"/v1/grasps/{child['id']}/labels").json()
    _problem(api.delete(f"/v1/labels/{propagated[0]['id']}"), 409)
    assert api.delete(f"/v1/labels/{direct['id']}").status_code == 204
    assert api.get(f"/v1/meshes/{other}/grasps", params={"label": "pour"}).json()["items"] == []

    # An affordance on the child's cluster reaches the grasps on its segments.
    cluster = child["cluster_id"]
    made = api.post(f"/v1/clusters/{cluster}/labels", json={"name": "handle"})
    assert made.status_code == 201 and made.json()["propagated"] >= 1
    hits = api.get(f"/v1/categories/{cat}/grasps", params={"label": "handle", "limit": 500}).json()
    assert {g["cluster_id"] for g in hits["items"]} == {cluster}
    _problem(api.post(f"/v1/grasps/{child['id']}/transfer", json={}), 422)
    again = api.post(f"/v1/grasps/{grasp['id']}/transfer", json={})
    assert again.status_code == 202
    assert run_jobs(api) == 1  # re-transferring adds no rows
    after = api.get(f"/v1/categories/{cat}/grasps", params={"limit": 500}).json()["items"]
    assert len(after) == len(full)
