"""Whitening and segment alignment: known motions are recovered, reflections are not."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from segxfer.alignment import (
    PATHS,
    AlignmentParams,
    align_clouds,
    frame_rotations,
    polish_map,
    refine_map,
    rigid_part,
    score_map,
    segment_cloud,
    start_rotations,
    whitening_of_surface,
)
from segxfer.datasets.synthetic import make_mesh
from segxfer.errors import ParameterError


@pytest.fixture(scope="module")
def handle():
    """The handle of a synthetic mug: an asymmetric, curved segment."""
    mug = make_mesh("mug", 7)
    return mug.vertices, mug.faces, np.nonzero(mug.labels == 1)[0]


def _moved(vertices, seed):
    rot = Rotation.random(random_state=seed).as_matrix()
    shift = np.random.default_rng(seed).normal(size=3)
    return vertices @ rot.T + shift, rot, shift


def test_whitening_round_trips_and_has_unit_variance(handle):
    v, f, faces = handle
    w = whitening_of_surface(v[f[faces]])
    pts = v[f[faces]].reshape(-1, 3)
    np.testing.assert_allclose(w.invert(w.apply(pts)), pts, atol=1e-12)
    np.testing.assert_allclose(w.inverse_matrix @ w.matrix, np.eye(4), atol=1e-12)
    cloud = segment_cloud(v, f, faces, np.random.default_rng(0), 4000)
    np.testing.assert_allclose(cloud.points.mean(axis=0), 0.0, atol=0.05)
    np.testing.assert_allclose(np.cov(cloud.points.T), np.eye(3), atol=0.08)
    assert np.linalg.det(w.axes) == pytest.approx(1.0)


def test_frame_rotations_are_proper_signed_permutations():
    plain = frame_rotations()
    assert len(plain) == 4
    both = frame_rotations(((0, 1), (1, 2)))
    assert len(both) == 24  # the whole rotation group of the cube
    for rot in both:
        assert np.linalg.det(rot) == pytest.approx(1.0)
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert len({tuple(np.round(r, 6).ravel()) for r in both}) == 24


@pytest.fixture(scope="module")
def mug():
    """A whole synthetic mug: its only symmetry is a reflection, so a rotation is unique."""
    m = make_mesh("mug", 11)
    return m.vertices, m.faces, np.arange(len(m.faces))


@pytest.mark.parametrize("seed", range(6))
def test_known_rigid_motion_is_recovered(mug, seed):
    v, f, faces = mug
    moved, rot, shift = _moved(v, seed)
    rng = np.random.default_rng(seed)
    src = segment_cloud(v, f, faces, rng)
    tgt = segment_cloud(moved, f, faces, rng)  # an independent resample
    a = align_clouds(src, tgt, AlignmentParams(), rng)
    assert a.ok and a.lcp > 0.9
    pts = v[np.unique(f[faces])]
    size = np.linalg.norm(np.ptp(pts, axis=0))
    err = np.linalg.norm(a.map_points(pts) - (pts @ rot.T + shift), axis=1)
    assert err.max() < 0.01 * size


def test_identity_alignment(handle):
    v, f, faces = handle
    rng = np.random.default_rng(1)
    a = align_clouds(segment_cloud(v, f, faces, rng), segment_cloud(v, f, faces, rng))
    assert a.path == "frame"
    pts = v[np.unique(f[faces])]
    size = np.linalg.norm(np.ptp(pts, axis=0))
    assert np.abs(a.map_points(pts) - pts).max() < 0.01 * size


def test_a_mirror_image_is_not_aligned_by_a_reflection(handle):
    v, f, faces = handle
    mirror = v * np.array([-1.0, 1.0, 1.0])
    rng = np.random.default_rng(2)
    src = segment_cloud(v, f, faces, rng)
    tgt = segment_cloud(mirror, f[:, ::-1], faces, rng)
    a = align_clouds(src, tgt, AlignmentParams(), rng)
    assert np.linalg.det(a.rotation) == pytest.approx(1.0)


def test_dissimilar_shapes_score_lower_than_a_copy(handle):
    v, f, faces = handle
    rng = np.random.default_rng(3)
    box = trimesh.creation.box((1.0, 0.4, 0.2))
    same = align_clouds(segment_cloud(v, f, faces, rng), segment_cloud(v, f, faces, rng))
    other = align_clouds(
        segment_cloud(v, f, faces, rng), segment_cloud(box.vertices, box.faces, None, rng)
    )
    assert other.lcp < same.lcp


def test_alignment_params_are_validated():
    with pytest.raises(ParameterError, match="delta"):
        AlignmentParams(delta=0)
    with pytest.raises(ParameterError):
        AlignmentParams(min_lcp=0.9, accept_lcp=0.5)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_alignment_of_rotated_box_pieces_recovers_rotation(seed):
    # An asymmetric L-shaped solid: two boxes unioned.
    a = trimesh.creation.box((0.3, 0.1, 0.1))
    b = trimesh.creation.box((0.1, 0.2, 0.1))
    b.apply_translation((0.1, 0.1, 0.0))
    solid = a.union(b)
    solid = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(solid.vertices, solid.faces, 0.03))
    moved, rot, _ = _moved(solid.vertices, seed)
    rng = np.random.default_rng(seed)
    res = align_clouds(
        segment_cloud(solid.vertices, solid.faces, None, rng),
        segment_cloud(moved, solid.faces, None, rng),
        AlignmentParams(),
        rng,
    )
    angle = np.degrees(Rotation.from_matrix(res.matrix[:3, :3] @ rot.T).magnitude())
    assert res.ok and angle < 2.0


def test_start_rotations_are_distinct_proper_rotations():
    assert len(start_rotations()) == 4
    assert len(start_rotations(all_permutations=True)) == 24
    one = start_rotations(((1, 2),), sweep_degrees=30.0)
    assert len(one) == 24  # 12 turns about axis 0, with and without reversing it
    both = start_rotations(((0, 1), (1, 2)))
    assert len(both) == 84 - 12  # octahedral + icosahedral groups share 12 rotations
    for rots in (one, both):
        np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-9)
        np.testing.assert_allclose(
            rots @ rots.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rots.shape), atol=1e-9
        )
        assert len(np.unique(np.round(rots.reshape(len(rots), 9), 6), axis=0)) == len(rots)
    # The turns about axis 0 keep axis 0 fixed or reverse it.
    np.testing.assert_allclose(np.abs(one[:, 0, 0]), 1.0, atol=1e-9)


def test_score_map_prefers_the_true_map_to_a_flip(handle):
    v, f, faces = handle
    moved, rot, shift = _moved(v, 5)
    rng = np.random.default_rng(5)
    src, tgt = segment_cloud(v, f, faces, rng), segment_cloud(moved, f, faces, rng)
    truth = np.eye(4)
    truth[:3, :3], truth[:3, 3] = rot, shift
    flip = truth @ np.diag([-1.0, -1.0, 1.0, 1.0])
    lcp, rms, cost = score_map(src, tgt, truth)
    lcp_f, _, cost_f = score_map(src, tgt, flip)
    assert lcp > 0.95 and cost < cost_f and lcp_f < lcp
    assert 0 < rms < 0.1


def test_refine_map_corrects_a_small_error(handle):
    v, f, faces = handle
    rng = np.random.default_rng(6)
    src, tgt = segment_cloud(v, f, faces, rng), segment_cloud(v, f, faces, rng)
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.radians(8.0)]).as_matrix()
    off[:3, 3] = 0.1 * src.size
    fixed = refine_map(src, tgt, off)
    pts = v[np.unique(f[faces])]
    size = np.linalg.norm(np.ptp(pts, axis=0))
    before = np.abs(pts @ off[:3, :3].T + off[:3, 3] - pts).max()
    after = np.abs(pts @ fixed[:3, :3].T + fixed[:3, 3] - pts).max()
    assert before > 0.1 * size and after < before / 5
    np.testing.assert_allclose(np.linalg.det(fixed[:3, :3]), 1.0, atol=1e-9)


def test_thin_segment_recovered_in_its_own_coordinates():
    # A thin curved plate: whitening stretches its thickness 20-fold, so scoring
    # and refining in whitened space would weigh noise across it like its length.
    plate = trimesh.creation.box((0.4, 0.2, 0.01))
    plate = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(plate.vertices, plate.faces, 0.02))
    x = plate.vertices[:, 0]
    plate.vertices[:, 2] += 0.5 * x**2 + 0.2 * x**3  # bend it asymmetrically
    moved, _, _ = _moved(plate.vertices, 9)
    rng = np.random.default_rng(9)
    a = align_clouds(
        segment_cloud(plate.vertices, plate.faces, None, rng),
        segment_cloud(moved, plate.faces, None, rng),
    )
    size = np.linalg.norm(np.ptp(plate.vertices, axis=0))
    err = np.linalg.norm(a.map_points(plate.vertices) - moved, axis=1).max()
    assert a.ok and err < 0.01 * size


def test_alignment_matrix_is_map_points_and_rejects_bad_params(handle):
    v, f, faces = handle
    rng = np.random.default_rng(4)
    a = align_clouds(segment_cloud(v, f, faces, rng), segment_cloud(v, f, faces, rng))
    pts = v[:7]
    np.testing.assert_allclose(a.map_points(pts), pts @ a.matrix[:3, :3].T + a.matrix[:3, 3])
    assert a.path in PATHS and not a.super4pcs_ran and 0 <= a.cost <= 1
    for bad in (
        {"icp_type": "NDT"},
        {"frame_preference": -0.1},
        {"sweep_degrees": 0},
        {"frame_path": False, "super4pcs": False},
        {"icp_points": 0},
    ):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            AlignmentParams(**bad)


def test_paper_variant_runs_super4pcs_on_every_pair(handle):
    v, f, faces = handle
    moved, _, _ = _moved(v, 3)
    rng = np.random.default_rng(3)
    a = align_clouds(
        segment_cloud(v, f, faces, rng),
        segment_cloud(moved, f, faces, rng),
        AlignmentParams.paper(),
        rng,
    )
    assert a.super4pcs_ran and a.path in ("super4pcs", "none")
    params = AlignmentParams.paper(s4pcs_samples=50)
    assert params.s4pcs_samples == 50 and not params.frame_path and params.always_super4pcs


def test_alignment_with_the_super4pcs_fallback_is_deterministic(handle):
    v, f, faces = handle
    moved, _, _ = _moved(v, 8)
    params = AlignmentParams(always_super4pcs=True)
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(8)
        src, tgt = segment_cloud(v, f, faces, rng), segment_cloud(moved, f, faces, rng)
        runs.append(align_clouds(src, tgt, params, np.random.default_rng(1)))
    assert runs[0].super4pcs_ran and runs[1].super4pcs_ran
    np.testing.assert_array_equal(runs[0].matrix, runs[1].matrix)
    assert runs[0].cost == runs[1].cost and runs[0].path == runs[1].path


def _rough_copy(vertices, faces, seed, sigma_fraction=0.01):
    """The mesh moved by a random rotation and translation, with Gaussian noise of
    ``sigma_fraction`` of its bounding-box diagonal on every vertex."""
    moved, rot, shift = _moved(vertices, seed)
    size = np.linalg.norm(np.ptp(vertices, axis=0))
    noise = np.random.default_rng(100 + seed).normal(scale=sigma_fraction * size, size=moved.shape)
    return moved + noise, rot, shift, size


@pytest.fixture(scope="module")
def wedge():
    """A hand-built asymmetric shape: a box bent and sheared unevenly, finely subdivided
    (so vertex noise roughens the surface rather than tilting a few large faces)."""
    box = trimesh.creation.box((1.0, 0.6, 0.3))
    v, f = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, 0.04)
    v = np.array(v, dtype=np.float64)
    x, y = v[:, 0].copy(), v[:, 1].copy()
    v[:, 1] *= 1.0 + 0.6 * x  # tapered: no 180-degree turn maps it onto itself
    v[:, 2] += 0.3 * x**2 + 0.2 * x**3 + 0.2 * x * y
    return v, np.asarray(f)


@pytest.mark.parametrize("seed", range(4))
def test_a_rough_rotated_copy_is_recovered_within_two_degrees(wedge, seed):
    # The target's whitening is that of the rough surface: its frame is off and
    # its variances differ from the source's, so the whitened map stretches; the
    # rigid alternative and the polish (opt-in) remove it.
    v, f = wedge
    rough, rot, shift, size = _rough_copy(v, f, seed)
    rng = np.random.default_rng(seed)
    src, tgt = segment_cloud(v, f, None, rng), segment_cloud(rough, f, None, rng)
    a = align_clouds(src, tgt, AlignmentParams(rigid_alternative=True, polish_points=1000), rng)
    assert a.ok
    u, _, vt = np.linalg.svd(a.matrix[:3, :3])
    assert np.degrees(Rotation.from_matrix((u @ vt) @ rot.T).magnitude()) < 2.0
    err = np.linalg.norm(a.map_points(v) - (v @ rot.T + shift), axis=1)
    assert err.max() < 0.01 * size


def test_rigid_part_is_the_nearest_rigid_motion_and_keeps_the_centroid(handle):
    v, f, faces = handle
    src = segment_cloud(v, f, faces, np.random.default_rng(0))
    rot = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([1.05, 0.97, 1.02])
    affine[:3, 3] = (0.1, 0.2, -0.3)
    rigid = rigid_part(src, affine)
    np.testing.assert_allclose(rigid[:3, :3], rot, atol=1e-12)
    c = src.whitening.centroid
    np.testing.assert_allclose(
        rigid[:3, :3] @ c + rigid[:3, 3], affine[:3, :3] @ c + affine[:3, 3], atol=1e-12
    )
    np.testing.assert_array_equal(rigid[3], (0, 0, 0, 1))


def test_the_rigid_alternative_and_the_polish_make_a_rough_copy_more_accurate(wedge):
    # Without them the stretch of the two whitenings stays in the map.
    v, f = wedge
    errors = {}
    for name, params in (
        ("old", AlignmentParams()),
        ("new", AlignmentParams(rigid_alternative=True, polish_points=1000)),
    ):
        worst = []
        for seed in range(4):
            rough, rot, shift, size = _rough_copy(v, f, seed)
            rng = np.random.default_rng(seed)
            src, tgt = segment_cloud(v, f, None, rng), segment_cloud(rough, f, None, rng)
            a = align_clouds(src, tgt, params, rng)
            worst.append(np.linalg.norm(a.map_points(v) - (v @ rot.T + shift), axis=1).max() / size)
        errors[name] = np.mean(worst)
    assert errors["new"] < errors["old"]


def test_polish_map_converges_from_a_few_degrees_off(handle):
    v, f, faces = handle
    rng = np.random.default_rng(7)
    src, tgt = segment_cloud(v, f, faces, rng), segment_cloud(v, f, faces, rng)
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec([0.0, np.radians(3.0), 0.0]).as_matrix()
    c = src.whitening.centroid
    off[:3, 3] = c - off[:3, :3] @ c
    fixed = polish_map(src, tgt, off, AlignmentParams(polish_points=1000))
    pts = v[np.unique(f[faces])]
    size = np.linalg.norm(np.ptp(pts, axis=0))
    assert np.abs(pts @ fixed[:3, :3].T + fixed[:3, 3] - pts).max() < 0.01 * size
    np.testing.assert_array_equal(polish_map(src, tgt, off, AlignmentParams(polish_points=0)), off)


def test_paper_variant_keeps_the_old_refinement_off():
    p = AlignmentParams.paper()
    assert not p.refine and not p.rigid_alternative and p.polish_points == 0
    for bad in (
        {"polish_points": -1},
        {"polish_top": 0},
        {"rigid_preference": -1.0},
        {"rigid_max_stretch": -1.0},
        {"icp_rotation_epsilon": 0.0},
    ):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            AlignmentParams(**bad)
