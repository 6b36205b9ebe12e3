"""Local re-planning: never loses robustness, stays on its segment."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GripperSpec
from segxfer.replan import ReplanParams, replan_grasp
from segxfer.robustness import RobustnessParams

FAST = RobustnessParams(n_samples=30)


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box((0.04, 0.06, 0.2))


def test_an_edge_grasp_is_moved_towards_the_middle(box):
    gripper = GripperSpec()
    # Across x, 2 mm from the +y edge: perturbations slide it off the face often.
    edge = Grasp.from_center_axis(
        box, np.array([0.0, 0.028, 0.0]), np.array([1.0, 0.0, 0.0]), gripper
    )
    res = replan_grasp(
        box,
        edge,
        gripper,
        params=ReplanParams(radius=0.02, n_candidates=24),
        robustness_params=FAST,
        seed=0,
    )
    assert res.robustness_after >= res.robustness_before
    assert res.improved and res.robustness_after - res.robustness_before > 0.2
    assert abs(res.grasp.center[1]) < 0.028  # moved away from the edge
    assert res.candidates > 0


def test_never_lower_and_stays_on_the_segment(box):
    gripper = GripperSpec()
    # The segment: the faces of the two x-facing sides only.
    segment = np.flatnonzero(np.abs(box.face_normals[:, 0]) > 0.9)
    rng = np.random.default_rng(1)
    for _ in range(5):
        y, z = rng.uniform(-0.025, 0.025), rng.uniform(-0.08, 0.08)
        g = Grasp.from_center_axis(box, np.array([0.0, y, z]), np.array([1.0, 0.0, 0.0]), gripper)
        res = replan_grasp(
            box,
            g,
            gripper,
            segment_faces=segment,
            robustness_params=FAST,
            seed=int(rng.integers(1000)),
        )
        assert res.robustness_after >= res.robustness_before
        assert res.grasp.c1.face in segment and res.grasp.c2.face in segment


def test_zero_radius_and_angle_keeps_the_grasp(box):
    gripper = GripperSpec()
    g = Grasp.from_center_axis(box, np.zeros(3), np.array([1.0, 0.0, 0.0]), gripper)
    res = replan_grasp(
        box,
        g,
        gripper,
        params=ReplanParams(radius=0.0, max_angle=0.0, n_candidates=4),
        robustness_params=FAST,
    )
    assert res.grasp.c1.face == g.c1.face and res.grasp.c2.face == g.c2.face


def test_params_are_validated():
    for bad, field in (
        ({"radius": -1.0}, "radius"),
        ({"max_angle": 3.0}, "max_angle"),
        ({"n_candidates": -1}, "n_candidates"),
    ):
        with pytest.raises(ParameterError, match=field):
            ReplanParams(**bad)
