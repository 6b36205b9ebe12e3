"""Antipodal grasp sampling: every grasp is antipodal, fits the gripper and is distinct."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import trimesh

from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GripperSpec
from segxfer.sampling import (
    SampleResult,
    SamplerParams,
    in_friction_cone,
    sample_antipodal_grasps,
)

GRIPPER = GripperSpec()  # 0.085 m stroke


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box((0.04, 0.06, 0.2))  # centred at the origin


@pytest.fixture(scope="module")
def cylinder():
    return trimesh.creation.cylinder(radius=0.02, height=0.1, sections=32)


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=3, radius=0.03)


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    return float(np.arccos(np.clip(u @ v, -1.0, 1.0)))


def _check_grasp(g: Grasp, mesh: trimesh.Trimesh, gripper: GripperSpec, params: SamplerParams):
    """Re-check, independently of the sampler, everything it claims for a grasp."""
    g.validate(mesh.vertices, mesh.faces, gripper)  # contacts on their faces, width fits
    n1, n2 = mesh.face_normals[[g.c1.face, g.c2.face]]
    cone = math.atan(params.friction) + 1e-9
    assert _angle(g.axis, -n1) <= cone  # c1 -> c2 inside the cone around -n1
    assert _angle(-g.axis, -n2) <= cone  # c2 -> c1 inside the cone around -n2
    assert gripper.min_opening <= g.width <= gripper.max_opening
    assert g.width >= params.min_contact_distance
    # On a convex object the contacts are where the jaws close from the grasp center.
    again = Grasp.from_center_axis(mesh, g.center, g.axis, gripper)
    assert (again.c1.face, again.c2.face) == (g.c1.face, g.c2.face)
    np.testing.assert_allclose(
        [again.c1.point, again.c2.point], [g.c1.point, g.c2.point], atol=1e-7
    )


@pytest.mark.parametrize("name", ["box", "cylinder", "sphere"])
def test_every_grasp_is_antipodal_and_fits(name, request, caplog):
    mesh = request.getfixturevalue(name)
    params = SamplerParams()
    with caplog.at_level(logging.WARNING, logger="segxfer.sampling"):
        res = sample_antipodal_grasps(mesh, 15, GRIPPER, params, seed=0)
    assert isinstance(res, SampleResult)
    assert res.found == len(res.grasps) == 15 == res.requested
    assert res.shortfall == 0
    assert res.rounds >= 1
    assert res.candidates == res.rounds * params.candidates_per_grasp * 15
    assert not caplog.records  # no shortfall warning
    for g in res.grasps:
        _check_grasp(g, mesh, GRIPPER, params)


def test_box_grasps_only_cross_the_narrow_sides(box):
    # The box is 0.2 m along z: too wide for the gripper. Across x (0.04 m) and y
    # (0.06 m) it fits; with a narrow cone the axes are close to x or y.
    params = SamplerParams(friction=0.05)
    res = sample_antipodal_grasps(box, 10, GRIPPER, params, seed=1)
    assert res.found == 10
    cos = math.cos(math.atan(0.05))
    for g in res.grasps:
        _check_grasp(g, box, GRIPPER, params)
        assert abs(g.axis[2]) < 0.1
        assert max(abs(g.axis[0]), abs(g.axis[1])) >= cos - 1e-9
        assert min(abs(g.width - 0.04), abs(g.width - 0.06)) < 0.004


def test_min_contact_distance_and_min_opening_reject_thin_grasps(box):
    # Only the 0.06 m direction survives a 0.05 m minimum.
    for params, gripper in [
        (SamplerParams(min_contact_distance=0.05), GRIPPER),
        (SamplerParams(), GripperSpec(max_opening=0.085, min_opening=0.05)),
    ]:
        res = sample_antipodal_grasps(box, 8, gripper, params, seed=2)
        assert res.found == 8
        for g in res.grasps:
            _check_grasp(g, box, gripper, params)
            assert g.width >= 0.05
            assert abs(g.axis[1]) > 0.85


def test_deterministic_for_a_seed(cylinder):
    a = sample_antipodal_grasps(cylinder, 10, GRIPPER, seed=7)
    b = sample_antipodal_grasps(cylinder, 10, GRIPPER, seed=7)
    c = sample_antipodal_grasps(cylinder, 10, GRIPPER, seed=np.random.default_rng(7))
    d = sample_antipodal_grasps(cylinder, 10, GRIPPER, seed=8)
    assert [g.to_dict() for g in a.grasps] == [g.to_dict() for g in b.grasps]
    assert a.grasps == c.grasps
    assert (a.candidates, a.rounds) == (b.candidates, b.rounds)
    assert a.grasps != d.grasps
    assert not any(g in a.grasps for g in d.grasps)


def test_no_grasp_fits_a_big_sphere(caplog):
    big = trimesh.creation.icosphere(subdivisions=2, radius=0.2)  # 0.4 m across
    params = SamplerParams(max_rounds=3, candidates_per_grasp=4)
    with caplog.at_level(logging.WARNING, logger="segxfer.sampling"):
        res = sample_antipodal_grasps(big, 5, GRIPPER, params, seed=0)
    assert res.found == 0 and res.grasps == []
    assert res.requested == 5 and res.shortfall == 5
    assert res.rounds == 3 and res.candidates == 3 * 4 * 5
    assert any("found 0 of 5" in r.getMessage() for r in caplog.records)
    # The same sphere fits a gripper wide enough for it.
    wide = sample_antipodal_grasps(big, 5, GripperSpec(max_opening=0.45), params, seed=0)
    assert wide.found == 5


def test_shortfall_when_pruning_leaves_too_few(box, caplog):
    # With huge prune thresholds every grasp duplicates every other: only one survives.
    params = SamplerParams(prune_distance=1.0, prune_angle=math.pi / 2, max_rounds=2)
    with caplog.at_level(logging.WARNING, logger="segxfer.sampling"):
        res = sample_antipodal_grasps(box, 4, GRIPPER, params, seed=0)
    assert res.found == 1 and res.shortfall == 3
    assert res.rounds == 2
    assert caplog.records


def test_face_subset_keeps_both_contacts_on_it(box, sphere):
    normals = box.face_normals
    minus_x = np.flatnonzero(normals[:, 0] < -0.99)
    plus_x = np.flatnonzero(normals[:, 0] > 0.99)
    # Only one side: the opposite contact is never on the subset.
    one_side = sample_antipodal_grasps(
        box, 5, GRIPPER, faces=minus_x, seed=0, params=SamplerParams(max_rounds=2)
    )
    assert one_side.found == 0
    both = np.concatenate([minus_x, plus_x])
    res = sample_antipodal_grasps(box, 8, GRIPPER, faces=both, seed=0)
    assert res.found == 8
    for g in res.grasps:
        assert {g.c1.face, g.c2.face} <= set(both.tolist())
        assert abs(abs(g.axis[0]) - 1.0) < 0.2
        _check_grasp(g, box, GRIPPER, SamplerParams())
    # A boolean mask works too: the upper hemisphere (faces ~4 mm across).
    mask = sphere.triangles_center[:, 2] > 0.0
    res = sample_antipodal_grasps(sphere, 10, GRIPPER, faces=mask, seed=3)
    assert res.found == 10
    for g in res.grasps:
        assert mask[g.c1.face] and mask[g.c2.face]
        assert g.c1.point[2] > -0.005 and g.c2.point[2] > -0.005
        _check_grasp(g, sphere, GRIPPER, SamplerParams())
    # Unrestricted, the same sphere gives grasps with a contact on the lower half.
    free = sample_antipodal_grasps(sphere, 10, GRIPPER, seed=3)
    assert any(not (mask[g.c1.face] and mask[g.c2.face]) for g in free.grasps)


def _duplicate_pairs(grasps, distance, angle):
    pairs = []
    for i in range(len(grasps)):
        for j in range(i):
            near = np.linalg.norm(grasps[i].center - grasps[j].center) < distance
            aligned = abs(grasps[i].axis @ grasps[j].axis) >= math.cos(angle) - 1e-12
            if near and aligned:
                pairs.append((j, i))
    return pairs


def test_pruning_leaves_no_near_duplicates(cylinder):
    params = SamplerParams(prune_distance=0.02, prune_angle=math.radians(20))
    res = sample_antipodal_grasps(cylinder, 30, GRIPPER, params, seed=4)
    assert res.found >= 10
    assert _duplicate_pairs(res.grasps, params.prune_distance, params.prune_angle) == []
    # Without pruning the same thresholds would flag many pairs: the check is not vacuous.
    loose = SamplerParams(prune_distance=0.0)
    unpruned = sample_antipodal_grasps(cylinder, 30, GRIPPER, loose, seed=4)
    assert unpruned.found == 30
    assert len(_duplicate_pairs(unpruned.grasps, params.prune_distance, params.prune_angle)) > 5


def test_zero_requested():
    res = sample_antipodal_grasps(trimesh.creation.box((0.04, 0.04, 0.04)), 0, GRIPPER)
    assert (res.found, res.requested, res.candidates, res.rounds, res.shortfall) == (0, 0, 0, 0, 0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("friction", 0.0),
        ("friction", -0.1),
        ("friction", float("nan")),
        ("friction", "0.5"),
        ("min_contact_distance", -0.001),
        ("candidates_per_grasp", 0),
        ("candidates_per_grasp", 2.5),
        ("max_rounds", 0),
        ("max_rounds", True),
        ("prune_distance", -1.0),
        ("prune_angle", -0.1),
        ("prune_angle", 2.0),
    ],
)
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ParameterError, match=field):
        SamplerParams(**{field: value})


def test_bad_arguments(box):
    with pytest.raises(ParameterError, match="n must"):
        sample_antipodal_grasps(box, -1, GRIPPER)
    with pytest.raises(ParameterError, match="gripper"):
        sample_antipodal_grasps(box, 1, 0.085)
    with pytest.raises(ParameterError, match="seed"):
        sample_antipodal_grasps(box, 1, GRIPPER, seed=1.5)
    with pytest.raises(ParameterError, match="params"):
        sample_antipodal_grasps(box, 1, GRIPPER, params={"friction": 0.5})
    with pytest.raises(ParameterError, match="faces"):
        sample_antipodal_grasps(box, 1, GRIPPER, faces=np.array([0, 99]))
    with pytest.raises(ParameterError, match="faces"):
        sample_antipodal_grasps(box, 1, GRIPPER, faces=np.array([], dtype=np.int64))
    with pytest.raises(ParameterError, match="mesh"):
        sample_antipodal_grasps(box.vertices, 1, GRIPPER)


def test_in_friction_cone_on_hand_made_vectors():
    z = np.array([0.0, 0.0, 1.0])

    def tilted(deg):
        r = math.radians(deg)
        return [math.sin(r), 0.0, math.cos(r)]

    axes = np.array(
        [z, tilted(20), tilted(30), tilted(-25), 3.0 * np.array(tilted(20)), -z, [0, 0, 0]]
    )
    normals = np.tile(z, (len(axes), 1))
    normals[4] *= 0.1  # lengths do not matter
    # mu = 0.5: half-angle 26.57 degrees.
    np.testing.assert_array_equal(
        in_friction_cone(axes, normals, 0.5), [True, True, False, True, True, False, False]
    )
    # mu = 1: 45 degrees, so 30 degrees is now inside.
    assert in_friction_cone(axes, z, 1.0).tolist() == [True, True, True, True, True, False, False]
    # mu = 0: only the normal itself.
    assert in_friction_cone(axes[:3], z, 0.0).tolist() == [True, False, False]
    assert in_friction_cone(np.empty((0, 3)), np.empty((0, 3)), 0.5).shape == (0,)
    with pytest.raises(ParameterError, match="mu"):
        in_friction_cone(axes, normals, -1.0)
    with pytest.raises(ParameterError, match="differ"):
        in_friction_cone(axes, normals[:2], 0.5)


def test_cone_directions_are_uniform_in_the_cone():
    from segxfer.sampling import _cone_directions

    rng = np.random.default_rng(0)
    w = rng.normal(size=(20000, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    half = math.atan(0.5)
    d = _cone_directions(w, half, rng)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    cos = np.einsum("ij,ij->i", d, w)
    assert cos.min() >= math.cos(half) - 1e-12
    # Uniform on the cap: cos(theta) is uniform on [cos(half), 1] ...
    assert abs(cos.mean() - (1 + math.cos(half)) / 2) < 0.002
    assert abs(np.mean(cos < (1 + math.cos(half)) / 2) - 0.5) < 0.02
    # ... and the direction has no preferred azimuth around the center.
    assert np.linalg.norm((d - cos[:, None] * w).mean(axis=0)) < 0.01
