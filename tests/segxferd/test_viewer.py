"""The viewer without a browser: its geometry (segment boundaries, the gripper glyph at
its grasp's width and pose, the grid, the colours) and, against a real service with the
demo category (``tests/segxferd/_viewer.py``), what it reads through the API and does
on a selection, a filter and a jump to the source.
"""

from __future__ import annotations

import ast
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from segxfer.grasp import grasp_poses
from segxferd import cli
from segxferd.api.schemas import TransferOut

viewer = pytest.importorskip("segxferd.viewer", reason="viser is not installed")

pytest_plugins = ["tests.segxferd._viewer"]


def test_boundary_edges_are_the_edges_between_segments():
    box = trimesh.creation.box()  # 12 triangles, 2 per side
    top = box.face_normals[:, 2] > 0.5
    labels = top.astype(int)
    edges = viewer.boundary_edges(box.faces, labels)
    # the top square's four sides, each an edge between a top and a side face
    assert len(edges) == 4
    assert np.allclose(box.vertices[edges][:, :, 2], box.vertices[:, 2].max())
    assert len(viewer.boundary_edges(box.faces, np.zeros(12, int))) == 0
    with pytest.raises(ValueError, match="labels"):
        viewer.boundary_edges(box.faces, np.zeros(5, int))


def test_gripper_glyph_touches_the_contacts():
    vertices, faces = viewer.gripper_glyph(0.04, 0.02, thickness=0.002)
    assert faces.max() < len(vertices) and faces.shape[1] == 3
    # the fingers' inner faces are at x = ±width/2, no vertex between them on the pads
    tips = vertices[np.isclose(vertices[:, 2], 0.01)]  # the fingertips' ends
    assert np.allclose(np.unique(np.round(np.abs(tips[:, 0]), 9)), [0.02, 0.022])
    assert np.isclose(vertices[:, 0].max(), 0.022)
    assert vertices[:, 2].max() == pytest.approx(0.01)  # pads end at finger_depth/2
    assert vertices[:, 2].min() < -0.01  # palm and stem behind


def test_grasp_pose_uses_the_api_pose_when_given(demo_api):
    api, category_id = demo_api
    grasp = next(api.iter_grasps(category_id=category_id, limit=1))
    expected = grasp_poses([grasp.center], [grasp.axis])[0]
    assert np.allclose(viewer.grasp_pose(grasp), expected)
    shifted = expected.copy()
    shifted[:3, 3] += 1.0
    with_pose = grasp.model_copy()
    object.__setattr__(with_pose, "pose", shifted.tolist())
    assert np.allclose(viewer.grasp_pose(with_pose), shifted)


def test_colours_and_grid():
    colours = viewer.robustness_colors([0.0, 1.0, None, float("nan")])
    assert colours.dtype == np.uint8 and colours.shape == (4, 3)
    assert tuple(colours[2]) == tuple(colours[3]) == viewer.UNKNOWN_ROBUSTNESS
    assert colours[1, 1] > colours[0, 1]  # viridis: yellow at 1, purple at 0
    assert viewer.cluster_color(0) == viewer.cluster_color(len(viewer.PALETTE))
    assert viewer.cluster_color(None) == viewer.UNCLUSTERED
    grid = viewer.grid_offsets([0.1, 0.2, 0.1, 0.1, 0.1])
    assert grid.shape == (5, 3) and len({tuple(p) for p in grid}) == 5
    assert np.isclose(grid[1, 0] - grid[0, 0], 0.3)  # cell = largest extent * 1.5
    assert grid[3, 1] < grid[0, 1]  # three columns: the fourth mesh starts row two


def test_failures_are_described_with_their_reason():
    failed = TransferOut(
        id=1,
        source_grasp_id=7,
        result_grasp_id=None,
        target_mesh_id=2,
        source_segment_id=1,
        target_segment_id=None,
        method="segment",
        contacts="line",
        transform=None,
        lcp=None,
        rms=None,
        path="direct",
        status="failed",
        reason="no_alignment",
        repaired=False,
        seconds=None,
        created_at="2026-01-01T00:00:00Z",
    )
    assert viewer.describe_failures([failed]) == "grasp 7: no alignment"
    many = viewer.describe_failures([failed] * 10, limit=3)
    assert many.splitlines()[-1] == "… 7 more"


@pytest.fixture(scope="module")
def view(demo_viewer):
    return demo_viewer


def test_the_view_holds_the_category_as_the_api_has_it(demo_api, view):
    api, category_id = demo_api
    meshes = api.meshes(category_id)
    assert [m.mesh.id for m in view.data.meshes] == [m.id for m in meshes]
    for m, out in zip(view.data.meshes, meshes, strict=True):
        assert len(m.faces) == out.n_faces and m.face_segments is not None
        # metres: the mesh's stored bounding box times its scale
        assert np.allclose(m.vertices.min(axis=0), np.asarray(out.bbox_min) * out.scale, atol=1e-6)
    # one cluster, one colour: the handles (the demo's small segments) share theirs
    clusters = {c.id: c.index for c in api.clusters(category_id)}
    for m in view.data.meshes:
        for s in api.segments(m.mesh.id):
            assert m.segment_clusters[s.index] == clusters[s.cluster_id]
    assert set(view.data.grasps) == {g.id for g in api.iter_grasps(category_id=category_id)}
    assert len(view._handles) == len(view.data.grasps)


def test_select_filter_and_jump(demo_api, view):
    api, category_id = demo_api
    child = next(g for g in view.data.grasps.values() if g.kind == "transferred")
    detail = view.select(child.id)
    assert f"source grasp **{child.parent_id}** on mesh" in view._record.content
    assert tuple(view._handles[child.id].color) == viewer.SELECTED
    assert detail.provenance.up[0].grasp.id == child.parent_id
    assert not view._jump.disabled
    assert view.jump_to_source() == child.parent_id
    assert tuple(view._handles[child.parent_id].color) == viewer.SOURCE

    view._kind.value = "sampled"
    view._min_r.value = 0.3
    shown = view.apply_filters()
    expected = {
        g.id for g in api.iter_grasps(category_id=category_id, kind="sampled", min_robustness=0.3)
    }
    assert shown == expected and shown
    assert all(view._handles[g].visible == (g in shown) for g in view.data.grasps)
    assert view._shown.content == f"{len(shown)} of {len(view.data.grasps)} grasps shown"
    view._kind.value = viewer.ANY
    view._min_r.value = 0.0
    assert view.apply_filters() == set(view.data.grasps)


def test_the_api_root_page_says_how_to_open_the_viewer(demo_api):
    api, _ = demo_api
    page = httpx.get(api.base_url + "/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert f"segxfer view CATEGORY --url {api.base_url}" in page.text
    assert 'href="docs"' in page.text
    assert httpx.get(api.base_url + "/docs").status_code == 200


def test_segxfer_view_refuses_an_unknown_category(demo_api):
    api, _ = demo_api
    args = ["view", "no-such-category", "--url", api.base_url]
    result = CliRunner().invoke(cli.app, [*args, "--key", api.api_key])
    assert result.exit_code == 1
    assert "no category 'no-such-category'" in result.output
    # the service requires keys: without one the viewer is refused, naming why
    result = CliRunner().invoke(cli.app, args, env={"SEGXFER_API_KEY": ""})
    assert result.exit_code == 1 and "401 unauthorized" in result.output


def test_the_viewer_reads_only_through_the_api():
    # a client, not a second data path: no store, workers, API app or database driver
    tree = ast.parse(Path(viewer.__file__).read_text())
    imported = {
        n.module if isinstance(n, ast.ImportFrom) else a.name
        for n in ast.walk(tree)
        if isinstance(n, (ast.Import, ast.ImportFrom))
        for a in (n.names if isinstance(n, ast.Import) else [n])
    }
    service = {m for m in imported if m and m.startswith("segxferd")}
    assert service == {"segxferd.client", "segxferd.api.schemas"}
    assert not {m for m in imported if m and m.split(".")[0] in {"sqlalchemy", "fastapi"}}
