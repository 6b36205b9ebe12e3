"""Exports (JSON Lines, ACRONYM HDF5, GLB, GraspNet rows) and imports (JSON Lines,
ACRONYM) of a processed category.

One category is built once per module on a SQLite file: three synthetic mugs segmented
by the real ``segment_category`` job, a labelled handle grasp propagated by the real
``propagate_grasps`` job (so there are transferred grasps with provenance and label
copies), a second, unpropagated grasp and an affordance label on a cluster. The
import tests re-create it in a fresh database on SQLite and on Postgres.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker
from typer.testing import CliRunner

import segxferd.cli as cli
import segxferd.store.repo as repo
from segxfer.datasets.synthetic import make_category
from segxfer.grasp import POSE_CONVENTION, grasp_poses
from segxfer.grasp import Grasp as LibraryGrasp
from segxferd.api.app import create_app
from segxferd.client import Client
from segxferd.errors import CategoryExistsError, ExportTooLargeError, ImportFormatError
from segxferd.store.db import make_engine, make_sessionmaker, session_scope, upgrade
from segxferd.store.exports import (
    GRASPNET_HEIGHT,
    MAX_GLYPHS,
    CategoryExport,
    ExportFormat,
    glb_scene,
    graspnet_rows,
    iter_jsonl,
    load_export,
    write_export,
)
from segxferd.store.grasps import add_grasps
from segxferd.store.imports import import_acronym, import_jsonl
from segxferd.store.labels import add_cluster_label, add_grasp_label
from segxferd.store.models import Cluster, GraspKind, Job, JobStatus, Mesh
from segxferd.store.repo import add_mesh, create_category, load_category_meshes
from segxferd.workers import Worker, insert_job
from segxferd.workers.handlers import make_handlers
from tests.segxferd._apihelpers import make_settings, record_parses
from tests.segxferd._grasphelpers import handle_spec

pytest_plugins = ["tests.segxferd._db", "tests.segxferd._api"]

SM = sessionmaker[Session]
PARAMS = {"seed": 0, "robustness": {"n_samples": 10}}
runner = CliRunner()
#: The bounds of the store-level imports in these tests.
LIMITS = {"max_grasps": 1000, "max_faces": 20_000, "max_file_bytes": 10**7}


def _off(m) -> tuple[str, bytes]:
    text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
    return f"{m.name}.off", text.encode() if isinstance(text, str) else text


def _run(factory: SM, kind: str, payload: dict) -> None:
    with session_scope(factory) as s:
        insert_job(s, kind, payload)
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=[kind])
    assert worker.run(max_jobs=1) == 1


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> tuple[SM, int]:
    """The processed category on a SQLite file: (session factory, category id)."""
    path = tmp_path_factory.mktemp("export-source") / "source.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    factory = make_sessionmaker(engine)
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", PARAMS)
        for name, data in map(_off, make_category("mug", 3, seed=0, target_faces=1500)):
            add_mesh(s, cat, name, data, "off")
        cat_id = cat.id
    _run(factory, "segment_category", {"category_id": cat_id})
    with session_scope(factory) as s:
        first, second, _ = load_category_meshes(s, cat_id)
        (handle,) = add_grasps(s, first, [handle_spec(s, first.id)], GraspKind.HUMAN)
        add_grasp_label(s, handle.id, "hand-over")
        add_grasps(s, second, [handle_spec(s, second.id)], GraspKind.SAMPLED)
        cluster = s.scalars(select(Cluster).where(Cluster.category_id == cat_id)).first()
        add_cluster_label(s, cluster.id, "contain")
        handle_id = handle.id
    _run(factory, "propagate_grasps", {"grasp_ids": [handle_id]})
    yield factory, cat_id
    engine.dispose()


@pytest.fixture(scope="module")
def snapshot(source) -> CategoryExport:
    factory, cat_id = source
    with factory() as s:
        return load_export(s, cat_id, max_grasps=1000)


def _zip(tmp_path: Path, export: CategoryExport, fmt: ExportFormat) -> zipfile.ZipFile:
    path = tmp_path / f"export.{fmt.value}.zip"
    write_export(export, fmt, path)
    return zipfile.ZipFile(path)


def test_the_snapshot_has_lineage_labels_and_provenance(snapshot: CategoryExport) -> None:
    kinds = [g["kind"] for g in snapshot.grasps]
    assert kinds.count("transferred") == 2 and kinds.count("human") == 1
    for g in snapshot.grasps:
        if g["kind"] == "transferred":
            assert g["transfer"]["method"] == "segment" and g["transfer"]["reason"] is None
            assert g["transfer"]["target_segment_index"] is not None
            assert {lab["name"] for lab in g["labels"]} >= {"hand-over"}
            assert 0 <= g["robustness"] <= 1 and 0 < g["confidence"] < 1
        np.testing.assert_allclose(g["pose"], grasp_poses([g["center"]], [g["axis"]])[0])
    assert snapshot.cluster_labels[0]["name"] == "contain"


def test_export_over_the_bound_is_refused_naming_it(source) -> None:
    factory, cat_id = source
    with factory() as s, pytest.raises(ExportTooLargeError, match="SEGXFER_MAX_EXPORT_GRASPS"):
        load_export(s, cat_id, max_grasps=2)


def test_jsonl_states_units_and_convention_and_has_one_record_per_grasp(snapshot) -> None:
    records = [json.loads(line) for line in iter_jsonl(snapshot)]
    header = records[0]
    assert header["record"] == "header" and header["units"] == "m"
    assert header["pose_convention"] == POSE_CONVENTION
    assert header["category"]["params"] == PARAMS
    types = [r["record"] for r in records]
    assert types.count("mesh") == 3 and types.count("grasp") == len(snapshot.grasps)
    assert types.count("cluster_label") == 1


def _lineage(grasps: list[dict], key) -> list[tuple]:
    """Each grasp as comparable values, its parent and root as indices in the list."""
    index = {key(g): i for i, g in enumerate(grasps)}
    return [
        (
            g["kind"],
            None if g["parent_id"] is None else index[g["parent_id"]],
            None if g["root_id"] is None else index[g["root_id"]],
            round(g["width"], 9),
            g["robustness"],
            g["confidence"],
            sorted((lab["name"], lab["kind"], lab["direct"]) for lab in g["labels"]),
        )
        for g in grasps
    ]


def test_jsonl_round_trip_into_a_fresh_database(snapshot, factory: SM, tmp_path: Path) -> None:
    lines = list(iter_jsonl(snapshot))
    with session_scope(factory) as s:
        result = import_jsonl(s, lines, **LIMITS)
        new_id = result.category.id
        assert result.grasps == len(snapshot.grasps) and result.labels == 1
        assert result.cluster_labels_skipped == 0 and result.transfers_merged == 0
        assert result.cluster_labels_pending == 1
        assert [j.kind for j in result.jobs] == ["segment_category"]
        job_id = result.jobs[0].id
    with factory() as s:
        again = load_export(s, new_id, max_grasps=1000)
    assert again.category["name"] == "mugs" and again.category["params"] == PARAMS
    assert [m.sha256 for m in again.meshes] == [m.sha256 for m in snapshot.meshes]
    assert [m.scale for m in again.meshes] == [m.scale for m in snapshot.meshes]
    # Same grasps (poses, contacts, kinds, robustness), same lineage, same task labels.
    old_mesh = {m.id: k for k, m in enumerate(snapshot.meshes)}
    new_mesh = {m.id: k for k, m in enumerate(again.meshes)}
    assert [old_mesh[g["mesh_id"]] for g in snapshot.grasps] == [
        new_mesh[g["mesh_id"]] for g in again.grasps
    ]
    np.testing.assert_allclose(
        [g["pose"] for g in again.grasps], [g["pose"] for g in snapshot.grasps], atol=1e-12
    )
    for a, b in zip(again.grasps, snapshot.grasps, strict=True):
        assert [c["face"] for c in a["contacts"]] == [c["face"] for c in b["contacts"]]
    assert _lineage(again.grasps, lambda g: g["id"]) == _lineage(snapshot.grasps, lambda g: g["id"])
    # The transfers that made them, with their provenance.
    keys = ("method", "contacts", "lcp", "rms", "path", "fallback", "repaired")
    made = [{k: g["transfer"][k] for k in keys} for g in snapshot.grasps if g["transfer"]]
    assert made == [{k: g["transfer"][k] for k in keys} for g in again.grasps if g["transfer"]]
    np.testing.assert_allclose(
        [g["transfer"]["transform"] for g in again.grasps if g["transfer"]],
        [g["transfer"]["transform"] for g in snapshot.grasps if g["transfer"]],
    )
    assert len(again.failed_transfers) == len(snapshot.failed_transfers)

    # The queued segmentation reproduces the exported one (the same files, parameters
    # and seed): the affordance label is back on its cluster and reaches the grasps on
    # its segments, as in the source.
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=["segment_category"])
    assert worker.run(max_jobs=1) == 1
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.status == JobStatus.SUCCEEDED, job.error
        assert job.result["cluster_labels_restored"] == 1
        assert job.result["cluster_labels_not_restored"] == 0
        restored = load_export(s, new_id, max_grasps=1000)
    assert [m.segment_clusters for m in restored.meshes] == [
        m.segment_clusters for m in snapshot.meshes
    ]
    assert [(c["cluster_index"], c["name"]) for c in restored.cluster_labels] == [
        (c["cluster_index"], c["name"]) for c in snapshot.cluster_labels
    ]

    def affordances(export: CategoryExport) -> list[tuple[int, list[str]]]:
        return [
            (k, sorted(lab["name"] for lab in g["labels"] if lab["kind"] == "affordance"))
            for k, g in enumerate(export.grasps)
        ]

    assert affordances(restored) == affordances(snapshot)
    # Every grasp is on a segment again, the originals on the ones they had.
    assert all(g["segment_index"] is not None for g in restored.grasps)
    originals = [k for k, g in enumerate(snapshot.grasps) if g["kind"] != "transferred"]
    assert [restored.grasps[k]["segment_index"] for k in originals] == [
        snapshot.grasps[k]["segment_index"] for k in originals
    ]

    # A second import under the same name is a conflict; under another name it works.
    with pytest.raises(CategoryExistsError), session_scope(factory) as s:
        import_jsonl(s, lines, **LIMITS)
    with session_scope(factory) as s:
        assert import_jsonl(s, lines, name="mugs-2", **LIMITS).grasps


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda r: r.pop(0), "line 1"),
        (lambda r: r[0].update(units="mm"), "line 1.units"),
        (lambda r: r[0].update(version=99), "line 1.format"),
        (lambda r: r[1].update(data_base64="AAAA"), "line 2.data_base64"),
        (lambda r: r[-1].update(contacts=[{"face": 10**6, "barycentric": [1, 0, 0]}] * 2), "face"),
        (lambda r: r[-1].update(parent_id=987654), "parent_id"),
    ],
)
def test_jsonl_import_refuses_bad_files_naming_the_field(
    snapshot, factory: SM, mutate, field
) -> None:
    records = [json.loads(line) for line in iter_jsonl(snapshot)]
    records = [r for r in records if r["record"] != "failed_transfer"]
    mutate(records)
    with pytest.raises(ImportFormatError) as info, session_scope(factory) as s:
        import_jsonl(
            s,
            [json.dumps(r) for r in records],
            max_grasps=1000,
            max_faces=20_000,
            max_file_bytes=10**7,
        )
    assert field in info.value.field
    with factory() as s:
        assert s.scalars(select(Mesh)).first() is None  # rolled back whole


def test_jsonl_import_bounds_the_grasps(snapshot, factory: SM) -> None:
    with pytest.raises(ImportFormatError, match="MAX_IMPORT"), session_scope(factory) as s:
        import_jsonl(s, list(iter_jsonl(snapshot)), **{**LIMITS, "max_grasps": 2})


def test_acronym_h5_reads_back_with_h5py_and_acronym_keys(snapshot, tmp_path: Path) -> None:
    z = _zip(tmp_path, snapshot, ExportFormat.ACRONYM)
    manifest = json.loads(z.read("manifest.json"))
    assert manifest["units"] == "m" and manifest["pose_convention"] == POSE_CONVENTION
    first = snapshot.meshes[0]
    entry = next(e for e in manifest["files"] if e["mesh_id"] == first.id)
    # Only h5py and ACRONYM's documented keys (acronym_tools.load_mesh / load_grasps).
    with h5py.File(io.BytesIO(z.read(entry["path"])), "r") as f:
        transforms = np.array(f["grasps/transforms"])
        robustness = np.array(f["grasps/qualities/segxfer/robustness"])
        mesh_file = f["object/file"][()].decode()
        scale = float(f["object/scale"][()])
        assert f.attrs["units"] == "m" and f.attrs["pose_convention"] == POSE_CONVENTION
        assert f["gripper/type"][()].decode() == snapshot.gripper.name
    mine = [g for g in snapshot.grasps if g["mesh_id"] == first.id]
    assert transforms.shape == (len(mine), 4, 4) and entry["n_grasps"] == len(mine)
    np.testing.assert_allclose(transforms, [g["pose"] for g in mine])
    np.testing.assert_array_equal(np.isnan(robustness), [g["robustness"] is None for g in mine])
    # ACRONYM's loader: the file named by object/file, scaled by object/scale; the
    # transforms' x axis closes the jaws on its surface at the stored contacts.
    mesh = trimesh.load(io.BytesIO(z.read(mesh_file)), file_type="off").apply_scale(scale)
    np.testing.assert_allclose(mesh.bounds, [first.vertices.min(0), first.vertices.max(0)])
    for T, g in zip(transforms, mine, strict=True):
        c1, c2 = (np.asarray(c["point"]) for c in g["contacts"])
        np.testing.assert_allclose(T[:3, 3] + T[:3, 0] * g["width"] / 2, c2, atol=1e-12)
        np.testing.assert_allclose(T[:3, 3] - T[:3, 0] * g["width"] / 2, c1, atol=1e-12)


def test_acronym_import_brings_grasps_in_as_imported(snapshot, factory: SM, tmp_path) -> None:
    """Our own ACRONYM file (tcp_offset 0) and an ACRONYM-style one (panda frame: origin
    0.1034 m behind the fingertips, a flex success flag) both close on the mesh."""
    with session_scope(factory) as s:
        import_jsonl(s, list(iter_jsonl(snapshot)), **LIMITS)
    z = _zip(tmp_path, snapshot, ExportFormat.ACRONYM)
    entry = json.loads(z.read("manifest.json"))["files"][0]
    data = z.read(entry["path"])
    with factory() as s:
        mesh_id = s.scalars(select(Mesh.id).order_by(Mesh.id)).first()
    with session_scope(factory) as s:
        out = import_acronym(s, mesh_id, data, max_grasps=100)
        assert out.read == entry["n_grasps"] and out.tcp_offset == 0.0
        assert len(out.grasps) == out.read and not out.skipped
        assert {g.kind for g in out.grasps} == {GraspKind.IMPORTED}
        source = [g for g in snapshot.grasps if g["mesh_id"] == snapshot.meshes[0].id]
        np.testing.assert_allclose(
            [g.width for g in out.grasps], [g["width"] for g in source], atol=1e-9
        )

    poses = np.array([g["pose"] for g in source])
    panda = poses.copy()
    panda[:, :3, 3] -= 0.1034 * poses[:, :3, 2]  # ACRONYM's origin: the hand's base
    panda = np.concatenate([panda, panda[:1]])
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f["grasps/transforms"] = panda
        f["grasps/qualities/flex/object_in_gripper"] = np.r_[np.ones(len(source)), 0]
        f["object/file"] = "meshes/Mug/x.obj"
        f["object/scale"] = 1.0
    with session_scope(factory) as s:
        out = import_acronym(s, mesh_id, buf.getvalue(), max_grasps=100)
        assert out.read == len(source) + 1 and out.unsuccessful == 1
        np.testing.assert_allclose(
            [g.center for g in out.grasps], [g["center"] for g in source], atol=1e-9
        )
    with pytest.raises(ImportFormatError, match="HDF5"), session_scope(factory) as s:
        import_acronym(s, mesh_id, b"not hdf5", max_grasps=100)
    with pytest.raises(ImportFormatError, match="MAX_IMPORT"), session_scope(factory) as s:
        import_acronym(s, mesh_id, buf.getvalue(), max_grasps=1)


def test_glb_opens_with_the_mesh_and_one_node_per_glyph(snapshot, tmp_path: Path) -> None:
    z = _zip(tmp_path, snapshot, ExportFormat.GLB)
    manifest = json.loads(z.read("manifest.json"))
    assert manifest["max_glyphs"] == MAX_GLYPHS and manifest["units"] == "m"
    for entry in manifest["files"]:
        scene = trimesh.load(io.BytesIO(z.read(entry["path"])), file_type="glb", process=False)
        assert isinstance(scene, trimesh.Scene)
        assert len(scene.graph.nodes_geometry) == 1 + entry["n_glyphs"]
        assert entry["n_glyphs"] == min(entry["n_grasps"], MAX_GLYPHS)
        body = scene.geometry["mesh"]
        assert len(body.faces) == len(snapshot.meshes[entry["object_id"]].faces)
        # Faces are coloured by cluster: as many colours as clusters on the mesh.
        clusters = snapshot.meshes[entry["object_id"]].face_cluster
        colours = np.unique(body.visual.face_colors[:, :3], axis=0)
        assert len(colours) == len(np.unique(clusters))
        doc = json.loads(_gltf_json(z.read(entry["path"])))
        extras = json.dumps(doc)
        assert "pose_convention" in extras and '"units": "m"' in extras.replace('":"', '": "')


def _gltf_json(glb: bytes) -> bytes:
    """The JSON chunk of a GLB file (header 12 bytes, chunk length + type, then JSON)."""
    length = int.from_bytes(glb[12:16], "little")
    return glb[20 : 20 + length]


def test_glb_caps_the_glyphs(snapshot) -> None:
    mesh = snapshot.meshes[0]
    idx = np.repeat(np.flatnonzero(snapshot.mesh_ids == mesh.id), 40)
    scene = glb_scene(snapshot, mesh, idx)
    assert len(scene.graph.nodes_geometry) <= 1 + MAX_GLYPHS


def test_graspnet_rows_convert_the_frame_on_a_known_grasp() -> None:
    """A grasp closing along world x, approached top-down (world -z): GraspNet's x is
    the approach (-z), its y the closing axis (+x), z = x cross y (-y)."""
    rows = graspnet_rows(
        np.array([[0.1, 0.2, 0.3]]),
        np.array([[1.0, 0, 0]]),
        np.array([0.04]),
        np.array([0.75]),
        object_id=2,
        finger_depth=0.02,
    )
    assert rows.shape == (1, 17)
    score, width, height, depth = rows[0, :4]
    assert (score, width, height, depth) == (0.75, 0.04, GRASPNET_HEIGHT, 0.01)
    R = rows[0, 4:13].reshape(3, 3)
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)  # approach
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)  # closing
    np.testing.assert_allclose(R[:, 2], [0, -1, 0], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(rows[0, 13:16], [0.1, 0.2, 0.3])
    assert rows[0, 16] == 2
    # graspnetAPI's fingertips (t + depth * x) are segxfer's (center + finger_depth/2 * z).
    np.testing.assert_allclose(rows[0, 13:16] + depth * R[:, 0], [0.1, 0.2, 0.29])
    assert graspnet_rows(np.zeros((1, 3)), [[0, 1.0, 0]], [0.01], [np.nan], 0, 0.02)[0, 0] == -1


def test_graspnet_npy_rows_match_the_grasps(snapshot, tmp_path: Path) -> None:
    z = _zip(tmp_path, snapshot, ExportFormat.GRASPNET)
    manifest = json.loads(z.read("manifest.json"))
    assert manifest["units"] == "m" and len(manifest["columns"]) == 17
    assert "graspnet_frame" in manifest and manifest["pose_convention"] == POSE_CONVENTION
    by_id = {g["id"]: g for g in snapshot.grasps}
    for entry in manifest["files"]:
        rows = np.load(io.BytesIO(z.read(entry["path"])), allow_pickle=False)
        assert rows.shape == (entry["n_grasps"], 17)
        assert set(rows[:, 16]) <= {entry["object_id"]}
        for row, gid in zip(rows, entry["grasp_ids"], strict=True):
            g = by_id[gid]
            np.testing.assert_allclose(row[13:16], g["center"])
            np.testing.assert_allclose(row[4:13].reshape(3, 3)[:, 1], g["axis"], atol=1e-12)
            assert row[1] == pytest.approx(g["width"])


def test_library_pose_closes_back_on_the_mesh(snapshot) -> None:
    """The exported pose is the one Grasp.from_pose reads: the jaws close on the same
    contacts (what the ACRONYM import relies on)."""
    mesh = snapshot.meshes[0]
    body = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    for g in snapshot.grasps:
        if g["mesh_id"] != mesh.id:
            continue
        back = LibraryGrasp.from_pose(body, np.asarray(g["pose"]), snapshot.gripper)
        assert back.width == pytest.approx(g["width"], abs=1e-9)


# --------------------------------------------------------------------------- the API


def _jsonl(snapshot: CategoryExport) -> bytes:
    return b"".join(iter_jsonl(snapshot))


def _import(api: TestClient, snapshot: CategoryExport, **params) -> dict:
    r = api.post(
        "/v1/categories/import",
        params=params,
        files={"file": ("mugs.jsonl", _jsonl(snapshot), "application/x-ndjson")},
    )
    assert r.status_code == 202, r.text
    return r.json()


def test_api_import_parses_its_meshes_in_the_pool_outside_any_transaction(
    api: TestClient, snapshot, monkeypatch
) -> None:
    calls = record_parses(api)

    def no_parse_in_the_transaction(*args, **kwargs):
        raise AssertionError("a mesh file parsed inside the import's transaction")

    monkeypatch.setattr(repo, "parse_mesh_file", no_parse_in_the_transaction)
    out = _import(api, snapshot)
    assert calls == [[m.name for m in snapshot.meshes]]
    assert len(out["mesh_ids"]) == len(snapshot.meshes)


def test_api_import_then_export_every_format(api: TestClient, snapshot) -> None:
    out = _import(api, snapshot)
    assert out["grasps"] == len(snapshot.grasps) and out["labels"] == 1
    assert out["category"]["name"] == "mugs" and out["category"]["status"] == "pending"
    assert [j["kind"] for j in out["jobs"]] == ["segment_category"]
    cat = out["category"]["id"]
    assert (
        api.post("/v1/categories/import", files={"file": ("m.jsonl", _jsonl(snapshot))}).status_code
        == 409
    )

    r = api.get(f"/v1/categories/{cat}/export")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    assert "mugs.jsonl" in r.headers["content-disposition"]
    records = [json.loads(line) for line in r.text.splitlines()]
    assert records[0]["units"] == "m" and records[0]["pose_convention"] == POSE_CONVENTION
    assert sum(rec["record"] == "grasp" for rec in records) == len(snapshot.grasps)
    for fmt in ("acronym", "glb", "graspnet"):
        r = api.get(f"/v1/categories/{cat}/export", params={"format": fmt})
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
        manifest = json.loads(zipfile.ZipFile(io.BytesIO(r.content)).read("manifest.json"))
        assert manifest["units"] == "m" and len(manifest["files"]) == 3
    assert api.get(f"/v1/categories/{cat}/export", params={"format": "obj"}).status_code == 422
    assert api.get("/v1/categories/9999/export").status_code == 404

    bad = api.post("/v1/categories/import", files={"file": ("x.jsonl", b'{"record": "mesh"}\n')})
    assert bad.status_code == 422 and bad.json()["field"] == "line 1"


def test_api_acronym_import_onto_a_mesh(api: TestClient, snapshot, tmp_path) -> None:
    out = _import(api, snapshot)
    mesh_id = out["mesh_ids"][0]
    z = _zip(tmp_path, snapshot, ExportFormat.ACRONYM)
    entry = json.loads(z.read("manifest.json"))["files"][0]
    r = api.post(
        f"/v1/meshes/{mesh_id}/grasps/import",
        files={"file": ("m.h5", z.read(entry["path"]), "application/x-hdf5")},
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["read"] == entry["n_grasps"] == len(body["grasp_ids"]) and body["jobs"] == []
    kinds = {api.get(f"/v1/grasps/{g}").json()["kind"] for g in body["grasp_ids"]}
    assert kinds == {"imported"}
    r = api.post(
        f"/v1/meshes/{mesh_id}/grasps/import",
        params={"propagate": True},
        files={"file": ("m.h5", z.read(entry["path"]))},
    )
    assert r.status_code == 409  # the imported category is not segmented yet
    r = api.post(f"/v1/meshes/{mesh_id}/grasps/import", files={"file": ("m.h5", b"nope")})
    assert r.status_code == 422 and r.json()["field"] == "file"


def test_api_large_export_is_a_job_and_over_the_bound_413(engine, tmp_path, snapshot) -> None:
    settings = make_settings(tmp_path, export_sync_grasps=1, max_export_grasps=len(snapshot.grasps))
    with TestClient(create_app(settings, engine=engine), raise_server_exceptions=False) as api:
        cat = _import(api, snapshot)["category"]["id"]
        r = api.get(f"/v1/categories/{cat}/export", params={"format": "graspnet"})
        assert r.status_code == 202 and r.json()["kind"] == "export_category"
        job_id = r.json()["id"]
        assert api.get(f"/v1/exports/{job_id}").status_code == 409
        factory = api.app.state.factory
        handlers = make_handlers(factory, settings=settings)
        worker = Worker(factory, handlers, kinds=["export_category"])
        assert worker.run(max_jobs=1) == 1
        job = api.get(f"/v1/jobs/{job_id}").json()
        assert job["status"] == "succeeded", job
        assert job["result"]["grasps"] == len(snapshot.grasps)
        r = api.get(f"/v1/exports/{job_id}")
        assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
        names = zipfile.ZipFile(io.BytesIO(r.content)).namelist()
        assert "manifest.json" in names and sum(n.endswith(".npy") for n in names) == 3
        # The client waits for the job (here run between its polls) and downloads the file.
        dest = Client(http=api).export(
            cat, tmp_path / "c.jsonl", "jsonl", on_progress=lambda _: worker.run_once()
        )
        assert sum(b'"record":"grasp"' in line for line in dest.read_bytes().splitlines()) == len(
            snapshot.grasps
        )
        segment_job = api.get("/v1/jobs", params={"kind": "segment_category"}).json()["items"][0]
        r = api.get(f"/v1/exports/{segment_job['id']}")
        assert r.status_code == 404 and "not an export_category job" in r.json()["detail"]

    small = make_settings(tmp_path, max_export_grasps=1)
    with TestClient(create_app(small, engine=engine), raise_server_exceptions=False) as api:
        r = api.get(f"/v1/categories/{cat}/export")
        assert r.status_code == 413 and "SEGXFER_MAX_EXPORT_GRASPS" in r.json()["detail"]


def test_cli_import_export_and_acronym_import(api: TestClient, snapshot, tmp_path, monkeypatch):
    """`segxfer import` / `segxfer export` through the typed client, as the README shows."""
    monkeypatch.setattr(cli, "make_client", lambda url: Client(http=api))
    source = tmp_path / "mugs.jsonl"
    source.write_bytes(_jsonl(snapshot))
    result = runner.invoke(cli.app, ["import", str(source), "--name", "cups"])
    assert result.exit_code == 0, result.output
    assert (
        "category 'cups'" in result.output
        and "1 cluster labels restored by the segmentation job" in result.output
    )

    out = tmp_path / "again.jsonl"
    result = runner.invoke(cli.app, ["export", "cups", "-o", str(out)])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in out.read_bytes().splitlines()]
    assert sum(r["record"] == "grasp" for r in records) == len(snapshot.grasps)
    assert records[0]["category"]["name"] == "cups"
    result = runner.invoke(
        cli.app, ["export", "cups", "--format", "acronym", "-o", str(tmp_path / "a.zip")]
    )
    assert result.exit_code == 0, result.output
    z = zipfile.ZipFile(tmp_path / "a.zip")
    entry = json.loads(z.read("manifest.json"))["files"][0]
    h5 = tmp_path / "mesh.h5"
    h5.write_bytes(z.read(entry["path"]))
    with h5py.File(h5, "r") as f:
        assert f["grasps/transforms"].shape == (entry["n_grasps"], 4, 4)

    result = runner.invoke(
        cli.app,
        ["import", str(h5), "--format", "acronym", "--mesh", str(entry["mesh_id"]), "--json"],
    )
    assert result.exit_code == 0, result.output
    assert len(json.loads(result.stdout)["grasp_ids"]) == entry["n_grasps"]
    missing = runner.invoke(cli.app, ["import", str(h5), "--format", "acronym"])
    assert missing.exit_code == 1 and "--mesh" in missing.output
    bad = runner.invoke(cli.app, ["export", "cups", "--format", "obj"])
    assert bad.exit_code == 1 and "--format" in bad.output


def test_cluster_labels_come_back_only_onto_the_exported_clusters(snapshot, factory: SM) -> None:
    records = [json.loads(line) for line in iter_jsonl(snapshot)]
    # A file without the meshes' segment clusters: the labels cannot be placed.
    bare = [{k: v for k, v in r.items() if k != "segment_clusters"} for r in records]
    with session_scope(factory) as s:
        result = import_jsonl(s, [json.dumps(r) for r in bare], name="bare", **LIMITS)
        assert (result.cluster_labels_skipped, result.cluster_labels_pending) == (1, 0)
    # Segment clusters that the new segmentation does not reproduce: not restored.
    for r in records:
        if r["record"] == "mesh":
            r["segment_clusters"] = [c + 7 for c in r["segment_clusters"]]
    with session_scope(factory) as s:
        result = import_jsonl(s, [json.dumps(r) for r in records], name="other", **LIMITS)
        assert result.cluster_labels_pending == 1
        cat_id, job_id = result.category.id, result.jobs[0].id
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=["segment_category"])
    assert worker.run(max_jobs=2) == 2  # the two imports' segmentations, oldest first
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.status == JobStatus.SUCCEEDED, job.error
        assert (
            job.result["cluster_labels_restored"],
            job.result["cluster_labels_not_restored"],
        ) == (
            0,
            1,
        )
        assert load_export(s, cat_id, max_grasps=1000).cluster_labels == []
