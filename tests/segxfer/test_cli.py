"""The command line: `segxfer segment` round-trips .seg files; bad inputs are reported."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from segxfer.cli import app
from segxfer.datasets.synthetic import make_category
from segxfer.io import load_mesh
from segxfer.segfile import read_seg
from segxfer.segmentation import SegmentationParams, segment_category

runner = CliRunner()


@pytest.fixture(scope="module")
def mug_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mugs")
    shapes = make_category("mug", 2, seed=3, target_faces=1500)
    paths = []
    for shape in shapes:
        path = folder / f"{shape.name}.off"
        shape.to_trimesh().export(path)
        paths.append(path)
    return folder, paths


def test_segment_writes_seg_files_in_input_face_order(mug_files, tmp_path):
    folder, paths = mug_files
    out = tmp_path / "out"
    result = runner.invoke(app, ["segment", str(folder), "--out", str(out), "--seed", "1"])
    assert result.exit_code == 0, result.output
    meshes = [load_mesh(p) for p in paths]
    expected = segment_category(meshes, SegmentationParams(), seed=1)
    for path, mesh, seg in zip(paths, meshes, expected.meshes, strict=True):
        labels = read_seg(out / f"{path.stem}.seg", n_faces=mesh.n_input_faces)
        np.testing.assert_array_equal(labels, mesh.to_input_order(seg.labels))
    summary = json.loads((out / "summary.json").read_text())
    assert [m["name"] for m in summary["meshes"]] == [p.stem for p in paths]
    for entry, seg in zip(summary["meshes"], expected.meshes, strict=True):
        assert entry["segments"] == seg.n_segments
        assert entry["faces"] > 0 and entry["seconds"] >= 0
    assert summary["params"]["flat_merge"] == 0.8
    assert summary["failures"] == []


def test_segment_options_reach_the_parameters(mug_files, tmp_path):
    _, paths = mug_files
    out = tmp_path / "out"
    result = runner.invoke(
        app,
        ["segment", *map(str, paths), "--out", str(out), "--k", "6", "--beta", "0.4", "--paper"],
    )
    assert result.exit_code == 0, result.output
    params = json.loads((out / "summary.json").read_text())["params"]
    assert params["k"] == 6 and params["beta"] == 0.4 and params["flat_merge"] is None


def test_bad_file_is_reported_and_the_others_still_processed(mug_files, tmp_path):
    _, paths = mug_files
    bad = tmp_path / "broken.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")  # one triangle: too few faces
    missing = tmp_path / "missing.obj"
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["segment", str(paths[0]), str(bad), str(missing), "--out", str(out)]
    )
    assert result.exit_code == 1
    assert "broken.off" in result.output and "missing.obj" in result.output
    assert (out / f"{paths[0].stem}.seg").exists()
    assert not (out / "broken.seg").exists()
    failures = json.loads((out / "summary.json").read_text())["failures"]
    assert {f["path"] for f in failures} == {str(bad), str(missing)}


def test_no_valid_input_fails_without_output(tmp_path):
    bad = tmp_path / "x.stl"
    bad.write_bytes(b"not an stl")
    out = tmp_path / "out"
    result = runner.invoke(app, ["segment", str(bad), "--out", str(out)])
    assert result.exit_code == 1
    assert "x.stl" in result.output
    assert not out.exists()


def test_invalid_parameter_is_a_usage_error(mug_files, tmp_path):
    _, paths = mug_files
    result = runner.invoke(app, ["segment", str(paths[0]), "--out", str(tmp_path), "--beta", "2"])
    assert result.exit_code == 2
    assert "beta" in result.output


def test_demo_saves_meshes_segmentations_and_summary(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "--out", str(out), "--n", "2", "--kind", "pliers"])
    assert result.exit_code == 0, result.output
    assert "Rand index" in result.output
    offs = sorted(out.glob("*.off"))
    assert len(offs) == 2
    for off in offs:
        mesh = load_mesh(off)
        labels = read_seg(off.with_suffix(".seg"), n_faces=mesh.n_input_faces)
        assert labels.max() >= 1
    assert json.loads((out / "summary.json").read_text())["meshes"][0]["segments"] >= 2


def test_transfer_moves_handle_grasps_onto_the_other_handles(mug_files, tmp_path):
    folder, paths = mug_files
    segs = tmp_path / "segs"
    assert runner.invoke(app, ["segment", str(folder), "--out", str(segs)]).exit_code == 0
    shapes = make_category("mug", 2, seed=3, target_faces=1500)
    tm = shapes[0].to_trimesh()
    handle = np.nonzero(shapes[0].labels == 1)[0][::25][:4]
    grasps = [
        {
            "mesh": paths[0].stem,
            "id": f"g{i}",
            "center": (tm.triangles_center[f] - 0.003 * tm.face_normals[f]).tolist(),
            "axis": (-tm.face_normals[f]).tolist(),
        }
        for i, f in enumerate(handle)
    ]
    grasps_file = tmp_path / "grasps.json"
    grasps_file.write_text(json.dumps({"grasps": grasps}))
    out = tmp_path / "xfer.json"
    result = runner.invoke(app, ["transfer", str(segs), str(grasps_file), "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = json.loads(out.read_text())["transfers"]
    assert records and {r["source_mesh"] for r in records} == {paths[0].stem}
    ok = [r for r in records if r["ok"]]
    assert len(ok) >= 0.75 * len(records)
    source_labels, target_labels = shapes[0].labels, shapes[1].labels
    on_handle = 0
    for r in ok:
        assert r["target_mesh"] == paths[1].stem
        # contact faces are in the files' face order: a grasp with both contacts
        # on one part (ground truth) lands with both on the same part
        part = {source_labels[r["source_grasp"][c]["face"]] for c in ("c1", "c2")}
        if len(part) == 1:
            assert {target_labels[r["grasp"][c]["face"]] for c in ("c1", "c2")} == part
            on_handle += part == {1}
        assert r["grasp"]["width"] <= 0.085
    assert on_handle >= 2

    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps({"grasps": [{"mesh": "nope", "center": [0, 0, 0], "axis": [1, 0, 0]}]})
    )
    result = runner.invoke(
        app, ["transfer", str(segs), str(bad), "--out", str(tmp_path / "x.json")]
    )
    assert result.exit_code == 1 and "nope" in result.output


def test_transfer_takes_the_services_size_options(tmp_path):
    """Mugs in millimetres: --units mm puts them (and the grasps, in metres) at their
    size; taken as metres they are over 1 m and the command says so; two size options
    at once are refused naming them."""
    folder = tmp_path / "mm"
    folder.mkdir()
    shapes = make_category("mug", 2, seed=3, target_faces=1500)
    for shape in shapes:
        tm = shape.to_trimesh()
        tm.vertices = tm.vertices * 1000.0
        tm.export(folder / f"{shape.name}.off")
    segs = tmp_path / "segs"
    assert runner.invoke(app, ["segment", str(folder), "--out", str(segs)]).exit_code == 0
    tm = shapes[0].to_trimesh()  # metres
    faces = np.nonzero(shapes[0].labels == 1)[0][::25][:3]
    grasps = [
        {
            "mesh": shapes[0].name,
            "center": (tm.triangles_center[f] - 0.003 * tm.face_normals[f]).tolist(),
            "axis": (-tm.face_normals[f]).tolist(),
        }
        for f in faces
    ]
    grasps_file = tmp_path / "grasps.json"
    grasps_file.write_text(json.dumps({"grasps": grasps}))
    out = tmp_path / "xfer.json"
    args = ["transfer", str(segs), str(grasps_file), "--out", str(out)]
    result = runner.invoke(app, [*args, "--units", "mm"])
    assert result.exit_code == 0, result.output
    assert "warning" not in result.output
    body = json.loads(out.read_text())
    assert body["units"] == "m" and set(body["scale"].values()) == {0.001}
    ok = [r for r in body["transfers"] if r["ok"]]
    assert ok and all(0 < r["grasp"]["width"] <= 0.085 for r in ok)
    assert all(np.abs(r["grasp"]["center"]).max() < 0.2 for r in ok)  # metres

    as_metres = runner.invoke(app, args)  # the mm file taken as metres: a 120 m mug
    assert "warning" in as_metres.output and "over 1 m" in as_metres.output
    both = runner.invoke(app, [*args, "--units", "mm", "--scale", "0.001"])
    assert both.exit_code == 1 and "--units: give one of physical-size, scale and units" in (
        both.output
    )
    bad = runner.invoke(app, [*args, "--units", "ft"])
    assert bad.exit_code == 1 and "--units must be one of mm, cm, m, in" in bad.output


def test_experiment_size_options_are_exclusive(tmp_path):
    args = ["experiment", "--synthetic", "mug", "--out", str(tmp_path / "e")]
    result = runner.invoke(app, [*args, "--physical-size", "0.1", "--units", "mm"])
    assert result.exit_code == 1 and "give one of physical-size, scale and units" in result.output
    result = runner.invoke(app, [*args, "--units", "yd"])
    assert result.exit_code == 1 and "--units must be one of" in result.output
