"""Batched jaw closing agrees with Grasp.from_center_axis and reports why it fails."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GraspError, GripperSpec
from segxfer.jaws import JAW_FAILURES, close_jaws


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box((0.04, 0.06, 0.2))  # centred at the origin


def test_squeezing_a_box_across_its_faces(box):
    res = close_jaws(
        box, [[0.0, 0.0, 0.0], [0.0, 0.01, 0.05]], [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]], 0.085
    )
    assert res.ok.all()
    np.testing.assert_allclose(res.width, [0.04, 0.06], atol=1e-9)
    np.testing.assert_allclose(res.points[0], [[-0.02, 0, 0], [0.02, 0, 0]], atol=1e-9)
    # Outward normals: jaw 1 touches the -x face, jaw 2 the +x face.
    np.testing.assert_allclose(res.normals[0], [[-1, 0, 0], [1, 0, 0]], atol=1e-9)


def test_failures_are_coded(box):
    centers = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    axes = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    res = close_jaws(box, centers, axes, 0.085)
    assert JAW_FAILURES[int(res.failure[0])] == "too_wide"  # 0.2 m along z
    assert res.failure[1] == 0
    assert JAW_FAILURES[int(res.failure[2])] == "miss"
    assert JAW_FAILURES[int(res.failure[3])] == "miss"  # zero axis
    narrow = close_jaws(box, centers[4:], axes[4:], 0.085, min_opening=0.05)
    assert JAW_FAILURES[int(narrow.failure[0])] == "too_narrow"
    # An open plate off-centre: only jaw 1 meets it within max_opening / 2.
    plate = trimesh.Trimesh(
        [[-0.01, -1, -1], [-0.01, 1, -1], [-0.01, 1, 1], [-0.01, -1, 1]],
        [[0, 2, 1], [0, 3, 2]],
        process=False,
    )
    one = close_jaws(plate, [[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], 0.085)
    assert JAW_FAILURES[int(one.failure[0])] == "one_jaw_misses"


def test_agrees_with_from_center_axis(box):
    rng = np.random.default_rng(0)
    gripper = GripperSpec()
    centers = rng.uniform(-0.03, 0.03, (40, 3))
    axes = rng.normal(size=(40, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    res = close_jaws(box, centers, axes, gripper.max_opening)
    for i in range(40):
        try:
            g = Grasp.from_center_axis(box, centers[i], axes[i], gripper)
        except GraspError:
            assert not res.ok[i]
            continue
        assert res.ok[i]
        assert (g.c1.face, g.c2.face) == tuple(res.faces[i])
        np.testing.assert_allclose([g.c1.point, g.c2.point], res.points[i], atol=1e-9)


def test_rejects_bad_input(box):
    with pytest.raises(ParameterError, match="differ"):
        close_jaws(box, np.zeros((2, 3)), np.ones((3, 3)), 0.085)
    with pytest.raises(ParameterError, match="finite"):
        close_jaws(box, [[np.nan, 0, 0]], [[1, 0, 0]], 0.085)
    with pytest.raises(ParameterError, match="min_opening"):
        close_jaws(box, [[0, 0, 0]], [[1, 0, 0]], 0.01, min_opening=0.02)


def test_a_known_watertightness_gives_the_same_contacts(box):
    """``watertight=`` (the caller's :func:`segxfer.mesh.is_watertight`) stands for
    ``mesh.is_watertight``: the same result; and it is what decides a jaw starting
    inside the solid (``too_wide``) from one meeting the far wall."""
    rng = np.random.default_rng(1)
    centers = rng.uniform(-0.03, 0.03, (30, 3))
    axes = rng.normal(size=(30, 3))
    asked = close_jaws(box, centers, axes, 0.085)
    known = close_jaws(box, centers, axes, 0.085, watertight=True)
    for name in ("faces", "points", "normals", "failure"):
        np.testing.assert_array_equal(getattr(asked, name), getattr(known, name))
    # Along the box's 0.2 m, near its top: jaw 1 starts inside the solid.
    opened = close_jaws(box, [[0.0, 0.0, 0.09]], [[0.0, 0.0, 1.0]], 0.085, watertight=False)
    closed = close_jaws(box, [[0.0, 0.0, 0.09]], [[0.0, 0.0, 1.0]], 0.085, watertight=True)
    assert JAW_FAILURES[int(closed.failure[0])] == "too_wide"  # a jaw starts inside
    assert JAW_FAILURES[int(opened.failure[0])] == "one_jaw_misses"
