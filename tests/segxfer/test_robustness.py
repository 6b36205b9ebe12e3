"""Force closure and the Dex-Net style Monte Carlo robustness of parallel-jaw grasps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

import segxfer.robustness as rob
from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GraspError, GripperSpec
from segxfer.robustness import (
    RobustnessParams,
    force_closure,
    grasp_robustness,
    nominal_force_closure,
    robustness,
)

GRIPPER = GripperSpec()  # max_opening 0.085
STILL = RobustnessParams(
    object_translation_sigma=0.0,
    object_rotation_sigma=0.0,
    gripper_translation_sigma=0.0,
    gripper_rotation_sigma=0.0,
    friction_sigma=0.0,
)


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box((0.04, 0.06, 0.2))  # centred at the origin


# Centred across x; 1.5 mm from the vertical edges at y = +0.03, across x; along z
# (0.2 m > max_opening, cannot close).
CENTRED, NEAR_EDGE, TOO_WIDE = 0, 1, 2
CENTERS = np.array([[0.0, 0.0, 0.0], [0.0, 0.0285, 0.0], [0.0, 0.0, 0.0]])
AXES = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _slanted(theta1: float, theta2: float) -> tuple[np.ndarray, np.ndarray]:
    """Contacts on two parallel faces (x = 0 and x = 1) with the line tilted.

    The angle between the line and the inward normal of contact 1 is ``theta1``;
    normal 2 is tilted so that contact 2's angle is ``theta2``.
    """
    p = np.array([[0.0, 0.0, 0.0], [1.0, math.tan(theta1), 0.0]])
    n1 = np.array([-1.0, 0.0, 0.0])
    # -d makes angle theta1 with -x; rotate n2 = +x about z so -n2 is at theta2 from -d.
    phi = theta1 - theta2
    n2 = np.array([math.cos(phi), math.sin(phi), 0.0])
    return p, np.stack([n1, n2])


# ------------------------------------------------------------------ force closure


def test_force_closure_on_hand_made_pairs():
    opposite_p = np.array([[-0.02, 0.0, 0.0], [0.02, 0.0, 0.0]])
    opposite_n = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    adjacent_p = np.array([[-0.02, 0.0, 0.0], [0.0, 0.03, 0.0]])
    adjacent_n = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert force_closure(opposite_p, opposite_n, 0.5)  # a box squeezed across its faces
    assert force_closure(opposite_p, opposite_n, 0.0)  # exactly antipodal: no friction needed
    assert not force_closure(opposite_p, -opposite_n, 0.5)  # inward normals: the jaws pull
    assert not force_closure(adjacent_p, adjacent_n, 0.5)  # normals at 90 degrees
    # The line is atan(1.5) = 56.3 deg from -n1 and 33.7 deg from -n2: only cones wider
    # than 56.3 deg (mu > 1.5) contain it.
    assert not force_closure(adjacent_p, adjacent_n, 1.45)
    assert force_closure(adjacent_p, adjacent_n, 1.55)

    cone = math.atan(0.5)
    for theta, expected in ((cone - 1e-3, True), (cone + 1e-3, False)):
        p, n = _slanted(theta, theta)
        assert bool(force_closure(p, n, 0.5)) is expected
    p, n = _slanted(cone - 1e-3, cone + 1e-3)  # one contact inside its cone, one outside
    assert not force_closure(p, n, 0.5)
    p, n = _slanted(1e-4, 1e-4)
    assert not force_closure(p, n, 0.0)  # mu = 0: only exactly antipodal
    assert not force_closure(p, n, -0.2)

    nan_p = opposite_p.copy()
    nan_p[1] = np.nan
    assert not force_closure(nan_p, opposite_n, 0.5)
    assert not force_closure(opposite_p, np.full((2, 3), np.nan), 0.5)
    assert not force_closure(opposite_p, opposite_n, np.nan)
    assert not force_closure(np.zeros((2, 3)), opposite_n, 0.5)  # coincident contacts


def test_force_closure_is_vectorized_and_broadcasts_mu():
    cone = math.atan(0.5)
    pairs = [_slanted(t, t) for t in (0.0, cone - 1e-3, cone + 1e-3, 0.2, 0.7, 1e-4)]
    points = np.stack([p for p, _ in pairs]).reshape(2, 3, 2, 3)
    normals = np.stack([n for _, n in pairs]).reshape(2, 3, 2, 3)
    out = force_closure(points, normals, 0.5)
    assert out.shape == (2, 3) and out.dtype == bool
    np.testing.assert_array_equal(out, [[True, True, False], [True, False, True]])
    mu = np.array([[0.0, 0.5, 1.0], [0.1, 1.0, 0.0]])  # per pair
    np.testing.assert_array_equal(
        force_closure(points, normals, mu), [[True, True, True], [False, True, False]]
    )
    with pytest.raises(ParameterError, match="points"):
        force_closure(np.zeros((3, 3)), np.zeros((3, 3)), 0.5)
    with pytest.raises(ParameterError, match="mu"):
        force_closure(points, normals, np.ones(4))


# --------------------------------------------------------------------- robustness


def test_robustness_on_a_box(box):
    r = robustness(box, CENTERS, AXES, GRIPPER, seed=0)
    assert r.shape == (3,) and r.dtype == np.float64
    assert r[CENTRED] >= 0.9
    assert r[NEAR_EDGE] <= r[CENTRED] - 0.2
    assert r[TOO_WIDE] == 0.0


def test_shape_range_and_sample_grid(box):
    rng = np.random.default_rng(5)
    centers = rng.uniform(-0.03, 0.03, (20, 3))
    axes = rng.normal(size=(20, 3))
    params = RobustnessParams(n_samples=16)
    r = robustness(box, centers, axes, GRIPPER, params, seed=1)
    assert r.shape == (20,)
    assert ((r >= 0) & (r <= 1)).all()
    np.testing.assert_allclose(r * 16, np.round(r * 16), atol=1e-12)  # k / n_samples
    assert robustness(box, np.zeros((0, 3)), np.zeros((0, 3)), GRIPPER).shape == (0,)
    # A zero axis never closes.
    assert robustness(box, [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], GRIPPER)[0] == 0.0


def test_reproducible_and_seed_dependent(box):
    first = robustness(box, CENTERS, AXES, GRIPPER, seed=7)
    np.testing.assert_array_equal(first, robustness(box, CENTERS, AXES, GRIPPER, seed=7))
    # A Generator seeded alike gives the same values.
    gen = np.random.default_rng(7)
    np.testing.assert_array_equal(first, robustness(box, CENTERS, AXES, GRIPPER, seed=gen))
    others = [robustness(box, CENTERS, AXES, GRIPPER, seed=s)[NEAR_EDGE] for s in range(8, 13)]
    assert len({first[NEAR_EDGE], *others}) > 1  # the borderline grasp moves with the seed


def test_no_uncertainty_gives_nominal_force_closure(box):
    rng = np.random.default_rng(0)
    grasps = []
    while len(grasps) < 30:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        try:
            grasps.append(Grasp.from_center_axis(box, rng.uniform(-0.015, 0.015, 3), axis, GRIPPER))
        except GraspError:
            continue
    # Plus two squeezes across the box's faces, which are surely in force closure.
    for axis in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]):
        grasps.append(Grasp.from_center_axis(box, [0.0, 0.0, 0.01], np.array(axis), GRIPPER))
    nominal = nominal_force_closure(box, grasps, STILL)
    assert nominal.dtype == bool and 0 < nominal.sum() < len(nominal)  # a mix of both
    r = grasp_robustness(box, grasps, GRIPPER, STILL, seed=3)
    np.testing.assert_array_equal(r, nominal.astype(np.float64))


def test_uses_the_contacts_found_after_perturbation(box):
    # Gripper translation alone (sigma 5 mm) keeps a centred squeeze in force
    # closure, but a grasp 3.5 mm from the +y face then often misses the box: the
    # nominal contacts alone would call both robust.
    params = RobustnessParams(
        object_translation_sigma=0.0,
        object_rotation_sigma=0.0,
        gripper_rotation_sigma=0.0,
        friction_sigma=0.0,
    )
    centers = [[0.0, 0.0, 0.0], [0.0, 0.0265, 0.0]]
    r = robustness(box, centers, [[1.0, 0.0, 0.0]] * 2, GRIPPER, params)
    assert r[0] == 1.0
    assert 0.1 < r[1] < 0.9
    # Friction alone: mu ~ N(0.5, 0.1) against a line tilted atan(0.4) from the
    # faces' normals, which needs mu >= 0.4: P(mu >= 0.4) is about 0.84.
    tilt = math.atan(0.4)
    params = RobustnessParams(
        object_translation_sigma=0.0,
        object_rotation_sigma=0.0,
        gripper_rotation_sigma=0.0,
        gripper_translation_sigma=0.0,
    )
    r = robustness(box, [[0.0, 0.0, 0.0]], [[math.cos(tilt), math.sin(tilt), 0.0]], GRIPPER, params)
    assert 0.7 <= r[0] <= 0.97


def test_batch_is_one_call_and_equals_one_grasp_at_a_time(box, monkeypatch):
    calls = []
    real = rob.close_jaws

    def counting(mesh, centers, axes, *args, **kwargs):
        calls.append(len(centers))
        return real(mesh, centers, axes, *args, **kwargs)

    monkeypatch.setattr(rob, "close_jaws", counting)
    rng = np.random.default_rng(2)
    centers = np.vstack([CENTERS, rng.uniform(-0.02, 0.02, (7, 3))])
    axes = np.vstack([AXES, rng.normal(size=(7, 3))])
    batch = robustness(box, centers, axes, GRIPPER, seed=11)
    assert calls == [10 * 50]  # one close_jaws call for all n x n_samples lines
    # Common random numbers: a grasp gets the same value alone or in a batch, any order.
    single = [robustness(box, centers[i], axes[i], GRIPPER, seed=11)[0] for i in range(10)]
    np.testing.assert_array_equal(batch, single)
    order = rng.permutation(10)
    np.testing.assert_array_equal(
        robustness(box, centers[order], axes[order], GRIPPER, seed=11), batch[order]
    )


# ---------------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("n_samples", 0),
        ("n_samples", 2.5),
        ("n_samples", True),
        ("object_translation_sigma", -0.001),
        ("object_rotation_sigma", float("nan")),
        ("gripper_translation_sigma", float("inf")),
        ("gripper_rotation_sigma", "0.1"),
        ("friction_mean", -0.5),
        ("friction_sigma", -1e-9),
    ],
)
def test_bad_params_name_the_field(field, value):
    with pytest.raises(ParameterError, match=field):
        RobustnessParams(**{field: value})


def test_params_are_stored_as_numbers():
    p = RobustnessParams(n_samples=np.int64(10), friction_sigma=0)
    assert type(p.n_samples) is int and type(p.friction_sigma) is float


def test_bad_inputs_raise(box):
    with pytest.raises(ParameterError, match="differ"):
        robustness(box, np.zeros((2, 3)), np.ones((3, 3)), GRIPPER)
    with pytest.raises(ParameterError, match="centers"):
        robustness(box, [[np.nan, 0.0, 0.0]], [[1.0, 0.0, 0.0]], GRIPPER)
    with pytest.raises(ParameterError, match="axes"):
        robustness(box, [[0.0, 0.0, 0.0]], [[1.0, 0.0]], GRIPPER)
    with pytest.raises(ParameterError, match="seed"):
        robustness(box, CENTERS, AXES, GRIPPER, seed=-1)
    with pytest.raises(ParameterError, match="params"):
        robustness(box, CENTERS, AXES, GRIPPER, params={"n_samples": 5})
    with pytest.raises(ParameterError, match="gripper"):
        robustness(box, CENTERS, AXES, 0.085)
    with pytest.raises(ParameterError, match="grasps"):
        grasp_robustness(box, [CENTERS[0]], GRIPPER)
