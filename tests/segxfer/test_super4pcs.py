"""Tests of segxfer.super4pcs: global registration of whitened, resampled point clouds.

Every cloud is sampled (area-weighted) from a small asymmetric mesh and PCA-whitened
(unit variance per axis), as the grasp-transfer pipeline does; the target is an
*independent* resample of the same surface, moved by a random rigid motion, with
Gaussian noise of 1 % of the unit standard deviation. "Recovered" means within
2 degrees and 1 % of the cloud's diameter (bounding-box diagonal) of the true motion.
All randomness is seeded.
"""

from __future__ import annotations

import logging
import warnings

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from segxfer.d2 import sample_surface
from segxfer.errors import ParameterError
from segxfer.rigid import as_matrix, random_rotation, rotation_angle
from segxfer.super4pcs import Super4PCSResult, super4pcs

N_POINTS = 2000
NOISE = 0.01


def _box(extents, corner) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    mesh.apply_translation(np.asarray(corner, dtype=float) + np.asarray(extents) / 2)
    return mesh


def tripod() -> trimesh.Trimesh:
    """Three boxes of different sizes from one corner along x, y and z: chiral, no symmetry."""
    return trimesh.util.concatenate(
        [
            _box((3.0, 0.6, 0.5), (0, 0, 0)),
            _box((0.5, 2.0, 0.7), (0, 0, 0)),
            _box((0.8, 0.4, 1.4), (0, 0, 0)),
        ]
    )


def l_with_bump() -> trimesh.Trimesh:
    """An L of unequal arms with a bump on one arm (no rotational symmetry)."""
    return trimesh.util.concatenate(
        [
            _box((3.0, 0.8, 0.6), (0, 0, 0)),
            _box((0.8, 2.0, 0.6), (0, 0, 0)),
            _box((0.5, 0.5, 0.5), (2.3, 0.15, 0.6)),
        ]
    )


class WhitenedSampler:
    """Samples of a mesh's surface, whitened with one fixed map (from a dense sample)."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.triangles = np.asarray(mesh.triangles)
        ref = sample_surface(self.triangles, 20000, np.random.default_rng(123))
        self.centre = ref.mean(axis=0)
        values, vectors = np.linalg.eigh(np.cov((ref - self.centre).T))
        self.axes = vectors[:, ::-1]
        if np.linalg.det(self.axes) < 0:
            self.axes[:, 2] *= -1
        self.scales = np.sqrt(values[::-1])

    def __call__(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return ((sample_surface(self.triangles, n, rng) - self.centre) @ self.axes) / self.scales


@pytest.fixture(scope="module")
def samplers():
    return {"tripod": WhitenedSampler(tripod()), "l_with_bump": WhitenedSampler(l_with_bump())}


def make_pair(sample, seed: int, crop: float = 0.0, mirror: bool = False):
    """(source, target, R_true, t_true, diameter) for one trial."""
    rng = np.random.default_rng(seed)
    source = sample(N_POINTS, rng)
    target = sample(N_POINTS, rng)
    if crop:
        direction = rng.normal(size=3)
        proj = target @ direction
        target = target[proj >= np.quantile(proj, crop)]
    if mirror:
        target = target * [-1.0, 1.0, 1.0]
    R_true, t_true = random_rotation(rng), rng.normal(size=3)
    target = target @ R_true.T + t_true + rng.normal(scale=NOISE, size=target.shape)
    diameter = float(np.linalg.norm(source.max(axis=0) - source.min(axis=0)))
    return source, target, R_true, t_true, diameter


def assert_recovered(result: Super4PCSResult, R_true, t_true, diameter) -> None:
    angle = np.degrees(rotation_angle(result.R, R_true))
    shift = np.linalg.norm(result.t - t_true)
    assert angle <= 2.0, f"rotation off by {angle:.2f} deg (lcp {result.lcp:.3f})"
    assert shift <= 0.01 * diameter, f"translation off by {shift / diameter:.4f} x diameter"


def assert_proper(R: np.ndarray) -> None:
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)


# ---------------------------------------------------------------------- recovery


@pytest.mark.parametrize(
    ("shape", "seed"),
    [("tripod", 0), ("tripod", 1), ("tripod", 2), ("l_with_bump", 3), ("l_with_bump", 4)],
)
def test_recovers_random_motion_of_resampled_cloud(samplers, shape, seed):
    source, target, R_true, t_true, diameter = make_pair(samplers[shape], seed)
    result = super4pcs(source, target, rng=np.random.default_rng(seed))
    assert_proper(result.R)
    assert_recovered(result, R_true, t_true, diameter)
    assert result.lcp > 0.6  # ~0.75-0.8 at the true pose with the default delta
    assert result.n_bases_tried >= 1 and result.n_congruent > 0
    assert result.seconds > 0


@pytest.mark.parametrize(("shape", "seed"), [("tripod", 10), ("tripod", 11), ("l_with_bump", 12)])
def test_recovers_partial_overlap(samplers, shape, seed):
    # 20 % of the target is cut away by a random half-space.
    source, target, R_true, t_true, diameter = make_pair(samplers[shape], seed, crop=0.2)
    result = super4pcs(source, target, overlap=0.7, rng=np.random.default_rng(seed))
    assert_proper(result.R)
    assert_recovered(result, R_true, t_true, diameter)
    assert 0.5 < result.lcp < 0.95  # about 80 % of the source has a counterpart


def test_mirrored_target_is_not_matched_by_a_reflection(samplers):
    # The tripod is chiral: its mirror image is no rigid motion of it. The best
    # *proper* motion is returned, and it fits clearly worse than a true match.
    source, target, _, _, _ = make_pair(samplers["tripod"], 20, mirror=True)
    mirrored = super4pcs(source, target, max_bases=10, rng=np.random.default_rng(20))
    assert_proper(mirrored.R)
    source, target, _, _, _ = make_pair(samplers["tripod"], 20)
    normal = super4pcs(source, target, max_bases=10, rng=np.random.default_rng(20))
    assert mirrored.lcp < normal.lcp - 0.15


def test_units_do_not_matter(samplers):
    # Same problem in millimetres instead of whitened units: the defaults scale.
    source, target, R_true, t_true, diameter = make_pair(samplers["tripod"], 30)
    result = super4pcs(1000.0 * source, 1000.0 * target, rng=np.random.default_rng(30))
    assert_recovered(result, R_true, 1000.0 * t_true, 1000.0 * diameter)
    assert result.delta > 1.0  # resolved from the point spacing, in the input's units


def test_normal_filter(samplers):
    rng = np.random.default_rng(40)
    mesh = tripod()
    sampler = samplers["tripod"]
    source_raw, faces_s = trimesh.sample.sample_surface(mesh, N_POINTS, seed=41)
    target_raw, faces_t = trimesh.sample.sample_surface(mesh, N_POINTS, seed=42)

    def whiten(points, faces):
        points = ((np.asarray(points) - sampler.centre) @ sampler.axes) / sampler.scales
        normals = (mesh.face_normals[faces] @ sampler.axes) * sampler.scales  # inverse transpose
        return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)

    source, normals_s = whiten(source_raw, faces_s)
    target, normals_t = whiten(target_raw, faces_t)
    R_true, t_true = random_rotation(rng), rng.normal(size=3)
    target, normals_t = target @ R_true.T + t_true, normals_t @ R_true.T
    diameter = float(np.linalg.norm(source.max(axis=0) - source.min(axis=0)))
    plain = super4pcs(source, target, rng=np.random.default_rng(43), lcp_target=1.0, max_bases=2)
    filtered = super4pcs(
        source,
        target,
        normals_source=normals_s,
        normals_target=normals_t,
        max_normal_angle=np.radians(20),
        rng=np.random.default_rng(43),
    )
    assert_recovered(filtered, R_true, t_true, diameter)
    # Boxes have three normal directions only: the filter removes most pairs.
    assert filtered.n_congruent / filtered.n_bases_tried < plain.n_congruent / plain.n_bases_tried


# --------------------------------------------------------------------- behaviour


def test_deterministic_for_a_seed(samplers):
    source, target, *_ = make_pair(samplers["l_with_bump"], 50)
    a = super4pcs(source, target, rng=np.random.default_rng(7), max_bases=4)
    b = super4pcs(source, target, rng=7, max_bases=4)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.t, b.t)
    assert (a.lcp, a.rms, a.n_bases_tried, a.n_congruent) == (
        b.lcp,
        b.rms,
        b.n_bases_tried,
        b.n_congruent,
    )


def test_search_limits(samplers):
    source, target, *_ = make_pair(samplers["tripod"], 60)
    full = super4pcs(source, target, lcp_target=1.0, max_bases=3, rng=0)
    assert full.n_bases_tried == 3 and not full.stopped_early
    # A time budget already spent before the first base: no search at all.
    none = super4pcs(source, target, max_time=1e-9, rng=0)
    assert none.n_bases_tried == 0 and none.n_congruent == 0
    np.testing.assert_array_equal(none.R, np.eye(3))
    assert_proper(full.R)
    np.testing.assert_array_equal(full.matrix, as_matrix(full.R, full.t))


def test_raw_motion_without_refinement(samplers):
    # refine_iterations=0 returns the motion of the best congruent set as is:
    # coarse (sample spacing), but in the right basin.
    source, target, R_true, _, _ = make_pair(samplers["tripod"], 70)
    raw = super4pcs(source, target, refine_iterations=0, rng=70)
    assert_proper(raw.R)
    assert np.degrees(rotation_angle(raw.R, R_true)) < 15.0


def test_degenerate_cloud_returns_identity(caplog):
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0])
    with caplog.at_level(logging.WARNING, logger="segxfer.super4pcs"):
        result = super4pcs(line, line + 1.0, rng=0, max_bases=2)
    np.testing.assert_array_equal(result.R, np.eye(3))
    assert result.n_congruent == 0
    assert "no congruent" in caplog.text


@pytest.mark.parametrize(
    "kwargs",
    [
        {"overlap": 0.0},
        {"overlap": 1.5},
        {"delta": -1.0},
        {"delta": float("nan")},
        {"n_samples": 3},
        {"n_samples": 10.5},
        {"max_bases": 0},
        {"max_time": 0.0},
        {"lcp_target": 0.0},
        {"lcp_target": 1.5},
        {"refine_iterations": -1},
        {"max_normal_angle": 0.3},  # without normals
        {"rng": "seed"},
        {"rng": 1.5},
    ],
)
def test_rejects_bad_parameters(kwargs):
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(50, 3))
    with pytest.raises(ParameterError):
        super4pcs(cloud, cloud, **kwargs)


@pytest.mark.parametrize(
    ("source", "target"),
    [
        (np.zeros((10, 2)), np.zeros((10, 3))),
        (np.zeros((3, 3)), np.ones((10, 3))),
        (np.full((10, 3), np.nan), np.ones((10, 3))),
        (np.zeros((10, 3)), np.zeros((10, 3))),  # all one point
    ],
)
def test_rejects_bad_clouds(source, target):
    with pytest.raises(ParameterError):
        super4pcs(source, target)


def test_rejects_bad_normals():
    cloud = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ParameterError):
        super4pcs(
            cloud,
            cloud,
            normals_source=np.ones((49, 3)),
            normals_target=np.ones((50, 3)),
            max_normal_angle=0.3,
        )
    with pytest.raises(ParameterError):
        super4pcs(
            cloud,
            cloud,
            normals_source=np.zeros((50, 3)),
            normals_target=np.ones((50, 3)),
            max_normal_angle=0.3,
        )


def test_sets_without_a_frame_are_dropped_quietly(monkeypatch):
    # Two parallel target segments give no rotation frame (NaN): such sets must be
    # dropped before scoring, not cast to grid cells or propagated.
    import segxfer.super4pcs as mod

    real = mod._quad_motions

    def half_nan(base, target_pts):
        R, t = real(base, target_pts)
        R, t = R.copy(), t.copy()
        R[::2] = np.nan
        return R, t

    monkeypatch.setattr(mod, "_quad_motions", half_nan)
    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(400, 3)) * [3.0, 2.0, 1.0]
    rot = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        res = super4pcs(cloud, cloud @ rot.T + 0.5, rng=0)
    assert np.isfinite(res.R).all() and np.isfinite(res.t).all()
    np.testing.assert_allclose(res.R, rot, atol=0.05)
