"""Tests of the parallel-jaw grasp model on tiny boxes whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.errors import ParameterError, SegxferError
from segxfer.grasp import (
    POSE_CONVENTION,
    Contact,
    Grasp,
    GraspError,
    GripperSpec,
    barycentric_of,
    contacts_from_barycentric,
)

SIZE = 0.05
GRIPPER = GripperSpec()


def box(size: float | tuple[float, float, float] = SIZE) -> trimesh.Trimesh:
    """Axis-aligned box centred at the origin (12 faces)."""
    extents = (size,) * 3 if np.isscalar(size) else size
    return trimesh.creation.box(extents=extents)


def face_containing(mesh: trimesh.Trimesh, point, normal) -> int:
    """Index of the face with outward ``normal`` whose triangle contains ``point``."""
    candidates = np.flatnonzero(mesh.face_normals @ np.asarray(normal, dtype=float) > 0.999)
    bary = barycentric_of(
        mesh.vertices,
        mesh.faces,
        candidates,
        np.tile(np.asarray(point, float), (len(candidates), 1)),
    )
    inside = candidates[(bary >= -1e-12).all(axis=1)]
    assert len(inside) >= 1
    return int(inside[0])


def box_grasp(mesh: trimesh.Trimesh, half: float, y: float = 0.01, z: float = 0.005) -> Grasp:
    """Grasp across the -x / +x faces of an axis-aligned box at height (y, z)."""
    p1, p2 = np.array([-half, y, z]), np.array([half, y, z])
    f1 = face_containing(mesh, p1, [-1, 0, 0])
    f2 = face_containing(mesh, p2, [1, 0, 0])
    return Grasp.from_contacts(mesh.vertices, mesh.faces, p1, f1, p2, f2)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ----------------------------------------------------------------------- gripper


def test_gripper_defaults_and_round_trip():
    g = GripperSpec()
    assert (g.max_opening, g.min_opening, g.finger_depth, g.name) == (
        0.085,
        0.0,
        0.02,
        "robotiq-2f85",
    )
    assert GripperSpec.from_dict(json.loads(json.dumps(g.to_dict()))) == g


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_opening": 0.0},
        {"max_opening": -0.1},
        {"max_opening": float("nan")},
        {"max_opening": float("inf")},
        {"min_opening": -0.01},
        {"min_opening": 0.085},
        {"min_opening": 0.09},
        {"finger_depth": 0.0},
        {"max_opening": True},
        {"max_opening": "0.08"},
        {"name": ""},
    ],
)
def test_gripper_rejects_bad_values(kwargs):
    with pytest.raises(ParameterError):
        GripperSpec(**kwargs)


# ---------------------------------------------------------------------- contacts


def test_box_grasp_across_opposite_faces():
    mesh = box()
    grasp = box_grasp(mesh, SIZE / 2)
    center, axis, width = grasp.center_axis()
    assert width == pytest.approx(SIZE, abs=1e-12)
    np.testing.assert_allclose(center, [0.0, 0.01, 0.005], atol=1e-12)
    np.testing.assert_allclose(axis, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(axis, -mesh.face_normals[grasp.c1.face], atol=1e-12)
    np.testing.assert_allclose(axis, mesh.face_normals[grasp.c2.face], atol=1e-12)
    grasp.validate(mesh.vertices, mesh.faces, GRIPPER)
    assert grasp.is_valid(mesh.vertices, mesh.faces, GRIPPER)


def test_contact_on_face_projects_and_reproduces_point():
    mesh = box()
    face = face_containing(mesh, [-SIZE / 2, 0.01, 0.005], [-1, 0, 0])
    # slightly off the plane (within tolerance): the stored point is the projection
    d = np.linalg.norm(mesh.extents)
    c = Contact.on_face(mesh.vertices, mesh.faces, face, [-SIZE / 2 - 1e-8 * d, 0.01, 0.005])
    np.testing.assert_allclose(c.point, [-SIZE / 2, 0.01, 0.005], atol=1e-15)
    np.testing.assert_allclose(c.position(mesh.vertices, mesh.faces), c.point, atol=1e-15)
    assert c.barycentric.sum() == pytest.approx(1.0)
    assert (c.barycentric >= 0).all()
    with pytest.raises(GraspError) as info:
        Contact.on_face(mesh.vertices, mesh.faces, face, [-SIZE / 2 - 1e-3, 0.01, 0.005])
    assert info.value.field == "point"
    with pytest.raises(GraspError) as info:
        Contact.on_face(mesh.vertices, mesh.faces, 12, [0, 0, 0])
    assert info.value.field == "face"


def test_contact_constructor_checks_barycentric():
    with pytest.raises(GraspError) as info:
        Contact([0, 0, 0], 0, [0.5, 0.6, -0.1])
    assert info.value.field == "barycentric"
    with pytest.raises(GraspError, match="sum"):
        Contact([0, 0, 0], 0, [0.5, 0.6, 0.1])
    with pytest.raises(GraspError) as info:
        Contact([0, 0, np.nan], 0, [1, 0, 0])
    assert info.value.field == "point"
    with pytest.raises(GraspError) as info:
        Contact([0, 0, 0], -1, [1, 0, 0])
    assert info.value.field == "face"
    c = Contact([0, 0, 0], np.int64(3), [1, 0, 0])
    assert type(c.face) is int
    with pytest.raises(ValueError):
        c.point[0] = 1.0  # read-only


def test_barycentric_round_trip_under_rigid_transform():
    mesh = box()
    grasp = box_grasp(mesh, SIZE / 2, y=-0.013, z=0.02)
    rng = np.random.default_rng(0)
    R, t = random_rotation(rng), rng.normal(size=3)
    moved = mesh.vertices @ R.T + t
    for c in (grasp.c1, grasp.c2):
        np.testing.assert_allclose(c.position(moved, mesh.faces), R @ c.point + t, atol=1e-12)
    moved_grasp = grasp.reapplied(moved, mesh.faces)
    np.testing.assert_allclose(moved_grasp.center, R @ grasp.center + t, atol=1e-12)
    np.testing.assert_allclose(moved_grasp.axis, R @ grasp.axis, atol=1e-12)
    assert moved_grasp.width == pytest.approx(grasp.width, abs=1e-12)
    moved_grasp.validate(moved, mesh.faces, GRIPPER)


def test_batch_barycentric_helpers_round_trip():
    mesh = box()
    rng = np.random.default_rng(1)
    ids = rng.integers(0, len(mesh.faces), size=50)
    bary = rng.dirichlet(np.ones(3), size=50)
    points = contacts_from_barycentric(mesh.vertices, mesh.faces, ids, bary)
    assert points.shape == (50, 3)
    np.testing.assert_allclose(
        barycentric_of(mesh.vertices, mesh.faces, ids, points), bary, atol=1e-12
    )
    # a point above the face plane gets the barycentrics of its projection
    normals = mesh.face_normals[ids]
    lifted = points + 0.01 * normals
    np.testing.assert_allclose(
        barycentric_of(mesh.vertices, mesh.faces, ids, lifted), bary, atol=1e-12
    )
    with pytest.raises(ParameterError):
        barycentric_of(mesh.vertices, mesh.faces, np.array([12]), np.zeros((1, 3)))
    with pytest.raises(ParameterError):
        contacts_from_barycentric(mesh.vertices, mesh.faces, ids, bary[:3])
    with pytest.raises(ParameterError, match="degenerate"):
        barycentric_of(np.zeros((3, 3)), [[0, 1, 2]], [0], np.zeros((1, 3)))


# -------------------------------------------------------------------- validation


def test_too_wide_for_the_gripper_is_named_width():
    big = 0.1  # wider than the 0.085 m opening
    mesh = box(big)
    grasp = box_grasp(mesh, big / 2)
    with pytest.raises(GraspError) as info:
        grasp.validate(mesh.vertices, mesh.faces, GRIPPER)
    assert info.value.field == "width"
    assert "width" in str(info.value)
    assert not grasp.is_valid(mesh.vertices, mesh.faces, GRIPPER)
    assert grasp.is_valid(mesh.vertices, mesh.faces, GripperSpec(max_opening=0.12))
    with pytest.raises(GraspError) as info:
        grasp.validate(mesh.vertices, mesh.faces, GripperSpec(max_opening=0.2, min_opening=0.15))
    assert info.value.field == "width"


def test_contact_off_its_face_is_detected():
    mesh = box()
    good = box_grasp(mesh, SIZE / 2)
    far = Contact(good.c1.point + np.array([0.0, 0.0, 0.01]), good.c1.face, good.c1.barycentric)
    # point on the face's plane but outside its triangle
    with pytest.raises(GraspError) as info:
        Grasp(far, good.c2).validate(mesh.vertices, mesh.faces, GRIPPER)
    assert info.value.field == "c1.point"
    # point well off the face's plane
    lifted = Contact(good.c2.point + np.array([0.002, 0.0, 0.0]), good.c2.face, good.c2.barycentric)
    with pytest.raises(GraspError) as info:
        Grasp(good.c1, lifted).validate(mesh.vertices, mesh.faces, GRIPPER)
    assert info.value.field == "c2.point"
    # point on its face but barycentrics that do not reproduce it
    wrong = Contact(good.c1.point, good.c1.face, good.c1.barycentric[[1, 2, 0]])
    with pytest.raises(GraspError) as info:
        Grasp(wrong, good.c2).validate(mesh.vertices, mesh.faces, GRIPPER)
    assert info.value.field == "c1.barycentric"
    # face index out of range for this mesh
    bad_face = Contact(good.c1.point, 99, good.c1.barycentric)
    with pytest.raises(GraspError) as info:
        Grasp(bad_face, good.c2).validate(mesh.vertices, mesh.faces, GRIPPER)
    assert info.value.field == "c1.face"
    assert not Grasp(bad_face, good.c2).is_valid(mesh.vertices, mesh.faces, GRIPPER)


def test_coincident_contacts_rejected():
    c = Contact([0, 0, 0], 0, [1, 0, 0])
    with pytest.raises(GraspError) as info:
        Grasp(c, c)
    assert info.value.field == "width"


def test_grasp_error_is_typed():
    assert issubclass(GraspError, SegxferError)
    e = GraspError("width", "too wide")
    assert (e.field, e.reason, str(e)) == ("width", "too wide", "width: too wide")


# ------------------------------------------------------------------ jaw closing


def test_from_center_axis_centered_and_off_center():
    mesh = box()
    for center in ([0.0, 0.0, 0.0], [0.01, -0.005, 0.007], [-0.015, 0.02, -0.01]):
        grasp = Grasp.from_center_axis(mesh, center, [1.0, 0.0, 0.0], GRIPPER)
        assert grasp.width == pytest.approx(SIZE, abs=1e-12)
        np.testing.assert_allclose(grasp.c1.point, [-SIZE / 2, center[1], center[2]], atol=1e-12)
        np.testing.assert_allclose(grasp.c2.point, [SIZE / 2, center[1], center[2]], atol=1e-12)
        np.testing.assert_allclose(mesh.face_normals[grasp.c1.face], [-1, 0, 0], atol=1e-12)
        np.testing.assert_allclose(mesh.face_normals[grasp.c2.face], [1, 0, 0], atol=1e-12)
        np.testing.assert_allclose(grasp.center, [0.0, center[1], center[2]], atol=1e-12)
    # reversed axis: c1 is now on the +x side
    grasp = Grasp.from_center_axis(mesh, [0.0, 0.01, 0.0], [-1.0, 0.0, 0.0], GRIPPER)
    assert grasp.c1.point[0] == pytest.approx(SIZE / 2)
    np.testing.assert_allclose(grasp.axis, [-1, 0, 0], atol=1e-12)


def test_from_center_axis_diagonal_axis():
    mesh = box()
    axis = np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
    grasp = Grasp.from_center_axis(mesh, [0.0, 0.0, 0.003], axis, GRIPPER)
    # the diagonal of a square face of side 0.05 through the box center
    assert grasp.width == pytest.approx(SIZE * np.sqrt(2), abs=1e-9)
    np.testing.assert_allclose(grasp.axis, axis, atol=1e-12)


def test_from_center_axis_line_missing_the_mesh():
    mesh = box()
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(mesh, [0.0, 0.1, 0.0], [1.0, 0.0, 0.0], GRIPPER)
    assert info.value.field == "center"
    # center beside the box along the axis: jaw 2 meets nothing before the center
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(mesh, [0.04, 0.0, 0.0], [1.0, 0.0, 0.0], GripperSpec(0.03))
    assert info.value.field == "c2"


def test_from_center_axis_object_wider_than_gripper():
    mesh = box(0.1)
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(mesh, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], GRIPPER)
    assert info.value.field == "c1"
    assert "inside" in info.value.reason
    # on an open (non-watertight) mesh the inside check is skipped: no surface
    # lies between either jaw start and the center
    open_mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[2:], process=False)
    assert not open_mesh.is_watertight
    with pytest.raises(GraspError):
        Grasp.from_center_axis(open_mesh, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], GRIPPER)


def test_from_center_axis_checks_axis_and_min_opening():
    mesh = box()
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(mesh, [0.0, 0.0, 0.0], [2.0, 0.0, 0.0], GRIPPER)
    assert info.value.field == "axis"
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(mesh, [0.0, 0.0, 0.0], [1.0, 1e-2, 0.0], GRIPPER)
    assert info.value.field == "axis"
    with pytest.raises(GraspError) as info:
        Grasp.from_center_axis(
            mesh, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], GripperSpec(max_opening=0.085, min_opening=0.06)
        )
    assert info.value.field == "width"
    with pytest.raises(ParameterError):
        Grasp.from_center_axis(mesh, [0.0, 0.0], [1.0, 0.0, 0.0], GRIPPER)
    with pytest.raises(ParameterError):
        Grasp.from_center_axis(mesh, [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], None)


def test_from_center_axis_non_convex_takes_first_hit():
    # two boxes side by side along x with a gap: the jaws close on the outer faces
    a = box(0.02)
    a.apply_translation([-0.02, 0.0, 0.0])
    b = box(0.02)
    b.apply_translation([0.02, 0.0, 0.0])
    mesh = trimesh.util.concatenate([a, b])
    grasp = Grasp.from_center_axis(mesh, [0.0, 0.001, 0.002], [1.0, 0.0, 0.0], GRIPPER)
    assert grasp.width == pytest.approx(0.06, abs=1e-12)
    # a center inside box b: jaw 1 reaches box a first, jaw 2 the +x face of b
    grasp = Grasp.from_center_axis(mesh, [0.012, 0.0, 0.001], [1.0, 0.0, 0.0], GRIPPER)
    np.testing.assert_allclose(grasp.c1.point[0], -0.03, atol=1e-12)
    np.testing.assert_allclose(grasp.c2.point[0], 0.03, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    axis_index=st.integers(0, 2),
    sign=st.sampled_from([-1.0, 1.0]),
    offset=st.tuples(*[st.floats(-0.45, 0.45)] * 3),
)
def test_from_center_axis_on_moved_box(seed, axis_index, sign, offset):
    rng = np.random.default_rng(seed)
    extents = rng.uniform(0.01, 0.1, size=3)
    extents[axis_index] = rng.uniform(0.01, 0.04)  # jaws start outside the box
    R, t = random_rotation(rng), rng.uniform(-1.0, 1.0, size=3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    mesh = box(tuple(extents))
    mesh.apply_transform(T)
    local_center = np.asarray(offset) * extents
    axis = sign * R[:, axis_index]
    grasp = Grasp.from_center_axis(mesh, R @ local_center + t, axis, GRIPPER)

    assert grasp.width == pytest.approx(extents[axis_index], abs=1e-9)
    np.testing.assert_allclose(
        grasp.axis, axis, atol=1e-6
    )  # float32 ray hits near an edge are snapped onto their triangle
    grasp.validate(mesh.vertices, mesh.faces, GRIPPER)
    for c, side in ((grasp.c1, -sign), (grasp.c2, sign)):
        local = R.T @ (c.point - t)
        # on the face of the box across the axis, inside its rectangle
        assert local[axis_index] == pytest.approx(side * extents[axis_index] / 2, abs=1e-9)
        others = [k for k in range(3) if k != axis_index]
        np.testing.assert_allclose(local[others], local_center[others], atol=1e-6)
        assert (np.abs(local) <= extents / 2 + 1e-9).all()
        np.testing.assert_allclose(c.position(mesh.vertices, mesh.faces), c.point, atol=1e-12)
        np.testing.assert_allclose(mesh.face_normals[c.face], side * R[:, axis_index], atol=1e-9)


# ---------------------------------------------------------------------- poses


def assert_rigid(T):
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-12)


def test_pose_frame_convention():
    mesh = box()
    grasp = box_grasp(mesh, SIZE / 2)
    T = grasp.pose()
    assert_rigid(T)
    np.testing.assert_allclose(T[:3, 0], grasp.axis, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], grasp.center, atol=1e-15)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-12)  # top-down default
    np.testing.assert_allclose(T[:3, 1], np.cross(T[:3, 2], T[:3, 0]), atol=1e-12)
    # explicit approach: its component orthogonal to the axis, normalised
    T = grasp.pose(approach=[0.3, 2.0, 0.0])
    assert_rigid(T)
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)
    with pytest.raises(GraspError) as info:
        grasp.pose(approach=[-3.0, 0.0, 0.0])
    assert info.value.field == "approach"
    for word in ("x axis", "z axis", "approach", "c1", "c2", "right-handed"):
        assert word in POSE_CONVENTION


def test_pose_vertical_axis_falls_back_to_world_y():
    mesh = box()
    grasp = Grasp.from_center_axis(mesh, [0.001, 0.002, 0.0], [0.0, 0.0, 1.0], GRIPPER)
    T = grasp.pose()
    assert_rigid(T)
    np.testing.assert_allclose(T[:3, 0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)


def test_pose_round_trip():
    mesh = box()
    rng = np.random.default_rng(2)
    R, t = random_rotation(rng), rng.normal(size=3)
    T_mesh = np.eye(4)
    T_mesh[:3, :3], T_mesh[:3, 3] = R, t
    mesh.apply_transform(T_mesh)
    grasp = Grasp.from_center_axis(mesh, R @ [0.004, -0.01, 0.012] + t, R[:, 1], GRIPPER)
    approach = R @ [0.2, 0.1, 1.0]
    P = grasp.pose(approach)
    assert_rigid(P)
    again = Grasp.from_pose(mesh, P, GRIPPER)
    np.testing.assert_allclose(again.center, grasp.center, atol=1e-12)
    np.testing.assert_allclose(again.axis, grasp.axis, atol=1e-12)
    assert again.c1.face == grasp.c1.face and again.c2.face == grasp.c2.face
    np.testing.assert_allclose(again.pose(P[:3, 2]), P, atol=1e-12)
    np.testing.assert_allclose(again.pose(), grasp.pose(), atol=1e-12)


def test_from_pose_rejects_non_rigid():
    mesh = box()
    P = box_grasp(mesh, SIZE / 2).pose()
    scaled = P.copy()
    scaled[:3, :3] *= 2.0
    mirrored = P.copy()
    mirrored[:3, 1] *= -1.0
    projective = P.copy()
    projective[3, 0] = 0.5
    for bad in (scaled, mirrored, projective, P[:3]):
        with pytest.raises(GraspError) as info:
            Grasp.from_pose(mesh, bad, GRIPPER)
        assert info.value.field == "pose"


# ------------------------------------------------------------------ serialising


def test_to_dict_round_trip_is_lossless():
    mesh = box()
    rng = np.random.default_rng(3)
    R = random_rotation(rng)
    mesh.apply_transform(np.r_[np.c_[R, rng.normal(size=3)], [[0, 0, 0, 1]]])
    grasp = Grasp.from_center_axis(mesh, mesh.centroid + 0.003 * R[:, 2], R[:, 0], GRIPPER)
    text = json.dumps(grasp.to_dict())
    back = Grasp.from_dict(json.loads(text))
    assert back == grasp
    assert hash(back) == hash(grasp)
    np.testing.assert_array_equal(back.c1.point, grasp.c1.point)
    np.testing.assert_array_equal(back.c2.barycentric, grasp.c2.barycentric)
    assert back.to_dict() == grasp.to_dict()
    assert isinstance(back.c1.face, int)


def test_from_dict_names_the_bad_field():
    data = box_grasp(box(), SIZE / 2).to_dict()
    missing = {"c1": data["c1"]}
    with pytest.raises(GraspError) as info:
        Grasp.from_dict(missing)
    assert info.value.field == "c2"
    broken = json.loads(json.dumps(data))
    del broken["c2"]["barycentric"]
    with pytest.raises(GraspError) as info:
        Grasp.from_dict(broken)
    assert info.value.field == "c2.barycentric"
    broken = json.loads(json.dumps(data))
    broken["c1"]["face"] = 1.5
    with pytest.raises(GraspError) as info:
        Grasp.from_dict(broken)
    assert info.value.field == "c1.face"
    with pytest.raises(GraspError):
        Grasp.from_dict({**data, "extra": 1})
    with pytest.raises(GraspError) as info:
        Grasp.from_dict({"c1": [1, 2], "c2": data["c2"]})
    assert info.value.field == "c1"


def test_grasp_poses_and_contact_points_match_one_grasp_at_a_time() -> None:
    from segxfer.grasp import contact_points, grasp_poses

    rng = np.random.default_rng(3)
    axes = rng.normal(size=(40, 3))
    axes[0] = [0.0, 0.0, 1.0]  # vertical: the +y fallback of the convention
    axes[1] = [0.0, 0.0, -1.0]
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    centers = rng.normal(size=(40, 3))
    widths = rng.uniform(0.01, 0.08, size=40)
    poses = grasp_poses(centers, axes)
    points = contact_points(centers, axes, widths)
    for i in range(40):
        half = widths[i] / 2 * axes[i]
        bary = np.array([1.0, 0.0, 0.0])
        g = Grasp(Contact(centers[i] - half, 0, bary), Contact(centers[i] + half, 0, bary))
        np.testing.assert_allclose(poses[i], g.pose(), atol=1e-12)
        np.testing.assert_allclose(points[i], [g.c1.point, g.c2.point], atol=1e-12)
        R = poses[i][:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    assert grasp_poses(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0, 4, 4)
