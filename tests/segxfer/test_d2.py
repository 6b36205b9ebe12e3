"""Tests of segxfer.d2: surface moments, principal frames, the three D2 scalings, distance.

Sampling tolerances. For two independent normalized histograms ``h, h'`` of ``n``
distance samples from the same distribution ``p`` (multinomial counts),
``E ||h - h'||^2 = 2 (1 - sum p_i^2) / n <= 2 / n`` (measured: ~0.9-1.0 x 2/n
here). The statistic is a sum over ~50-100 occupied bins, so its standard
deviation is a small fraction (~15-20 %) of its mean: ``SAME = 2.5 * 2 / n`` is
many standard deviations above what sampling noise alone produces, while
genuinely different distributions give ``>= 5 * 2 / n`` in the cases below. All
generators are seeded, so the tests are deterministic anyway.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from segxfer.d2 import (
    N_SCALINGS,
    PrincipalFrame,
    d2_distance,
    d2_distance_matrix,
    d2_histograms,
    principal_frame,
    sample_surface,
    scaling_factors,
    triangle_moments,
)
from segxfer.errors import ParameterError
from tests import _meshes

N = 10_000
SAME = 2.5 * 2.0 / N
DIFFERENT = 5 * 2.0 / N


def frame_of(vertices, faces) -> PrincipalFrame:
    area, first, second = triangle_moments(vertices, faces)
    return principal_frame(area.sum(), first.sum(axis=0), second.sum(axis=0))


def sqdist(a, b) -> float:
    return float(((a - b) ** 2).sum())


def reference_histogram(triangles, n, n_bins=128, max_distance=6.0, seed=0):
    """D2 of a triangle soup with trimesh's sampler (independent of segxfer)."""
    mesh = trimesh.Trimesh(
        triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3), process=False
    )
    points, _ = trimesh.sample.sample_surface(mesh, 2 * n, seed=seed)
    d = np.linalg.norm(points[:n] - points[n:], axis=1)
    bins = np.minimum((d * (n_bins / max_distance)).astype(int), n_bins - 1)
    return np.bincount(bins, minlength=n_bins) / n


# ---------------------------------------------------------------- triangle moments


def test_triangle_moments_exact_by_edge_midpoint_quadrature():
    # The three edge midpoints with weight 1/3 integrate quadratics exactly on a triangle.
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(30, 3))
    faces = np.array([rng.choice(30, 3, replace=False) for _ in range(20)])
    area, first, second = triangle_moments(vertices, faces)
    tri = vertices[faces]
    mids = (tri + np.roll(tri, -1, axis=1)) / 2.0
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert area == pytest.approx(0.5 * np.linalg.norm(cross, axis=1))
    assert np.allclose(first, area[:, None] * tri.mean(axis=1))
    expected = area[:, None, None] * np.einsum("mvi,mvj->mij", mids, mids) / 3.0
    assert np.allclose(second, expected)


def test_triangle_moments_match_monte_carlo():
    v, f = _meshes.icosphere(1)
    v = v * np.array([3.0, 1.0, 0.5]) + np.array([1.0, -2.0, 0.5])
    area, first, second = triangle_moments(v, f)
    pts = sample_surface(v[f], 400_000, np.random.default_rng(0))
    mean = pts.mean(axis=0)
    assert first.sum(axis=0) / area.sum() == pytest.approx(mean, abs=0.01)
    mc_second = pts.T @ pts / len(pts)
    # E[p p^T] entries are O(5); MC standard error ~ 5 / sqrt(4e5) ~ 0.008
    assert np.allclose(second.sum(axis=0) / area.sum(), mc_second, atol=0.04)


# ------------------------------------------------------------------ principal frame


def box_variance(a, b, c):
    """Variance along x of the surface of the box [-a, a] x [-b, b] x [-c, c]."""
    return a * a * (b * c + a * c / 3 + a * b / 3) / (a * b + b * c + c * a)


def test_principal_frame_of_a_long_thin_box():
    ext = np.array([4.0, 1.0, 0.5])
    v, f = _meshes.box(tuple(ext))
    rot = _meshes.random_rotation(np.random.default_rng(1))
    shift = np.array([3.0, -1.0, 2.0])
    # the box's long side along rot[:, 0], then its medium side along rot[:, 1]
    frame = frame_of(v @ rot.T + shift, f)
    a, b, c = ext / 2
    expected = [box_variance(a, b, c), box_variance(b, c, a), box_variance(c, a, b)]
    assert frame.eigenvalues == pytest.approx(expected, rel=1e-9)
    assert np.all(np.diff(frame.eigenvalues) < 0)
    assert frame.centroid == pytest.approx(shift)
    for axis in range(3):
        assert abs(frame.axes[:, axis] @ rot[:, axis]) == pytest.approx(1.0)
    assert np.allclose(frame.axes.T @ frame.axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0)


def test_principal_frame_is_right_handed_for_random_shapes():
    rng = np.random.default_rng(5)
    for _ in range(20):
        v = rng.normal(size=(12, 3)) * rng.uniform(0.1, 3.0, 3)
        f = np.array([rng.choice(12, 3, replace=False) for _ in range(15)])
        frame = frame_of(v, f)
        assert np.linalg.det(frame.axes) == pytest.approx(1.0)
        assert np.all(np.diff(frame.eigenvalues) <= 1e-12)
        assert np.all(frame.eigenvalues >= 0.0)


def test_flat_surface_has_a_zero_eigenvalue_and_finite_factors():
    v, f = _meshes.grid(3, 2)
    frame = frame_of(v, f)
    assert frame.eigenvalues[2] == pytest.approx(0.0, abs=1e-12)
    factors = scaling_factors(frame.eigenvalues)
    assert np.all(np.isfinite(factors)) and np.all(factors > 0)
    hist = d2_histograms(v[f], frame, np.random.default_rng(0), n_samples=500, n_bins=16)
    assert np.all(np.isfinite(hist))
    assert hist.sum(axis=1) == pytest.approx(np.ones(3))


# ------------------------------------------------------------------ scalings


def test_scaling_factors_values():
    factors = scaling_factors(np.array([4.0, 1.0, 0.25]))
    assert factors == pytest.approx(np.array([[0.5, 0.5, 0.5], [0.5, 1.0, 1.0], [0.5, 1.0, 2.0]]))


def test_scalings_set_the_eigenvalues_as_the_paper_lists():
    """1) first eigenvalue -> 1; 2) first two -> 1; 3) all three -> 1.

    Checked on the covariance mapped by each scaling (``F Sigma F`` in the principal
    frame). For the isotropic scaling the rescaled *surface* has exactly those
    eigenvalues too; for the anisotropic ones re-sampling the rescaled surface
    uniformly changes the relative density of its faces, so its own covariance is
    not exactly the mapped one (see ``test_each_scaling_is_sampled_on_the_rescaled_surface``).
    """
    v, f = _meshes.box((4.0, 1.0, 0.5), max_edge=0.5)
    frame = frame_of(v, f)
    lam = frame.eigenvalues
    local = (v - frame.centroid) @ frame.axes
    cov = frame_of(local, f)
    assert np.allclose(cov.axes, np.eye(3), atol=1e-9)  # already principal
    factors = scaling_factors(lam)
    mapped = [factors[s] ** 2 * lam for s in range(N_SCALINGS)]
    assert mapped[0] == pytest.approx([1.0, lam[1] / lam[0], lam[2] / lam[0]])
    assert mapped[1] == pytest.approx([1.0, 1.0, lam[2] / lam[1]])
    assert mapped[2] == pytest.approx([1.0, 1.0, 1.0])
    iso = frame_of(local * factors[0], f).eigenvalues
    assert iso == pytest.approx(mapped[0], rel=1e-9)


# ----------------------------------------------------------------- D2 histograms


def test_histograms_sum_to_one_and_are_deterministic():
    v, f = _meshes.l_shape(0.5)
    frame = frame_of(v, f)
    h1 = d2_histograms(v[f], frame, np.random.default_rng(42), n_samples=N, n_bins=128)
    h2 = d2_histograms(v[f], frame, np.random.default_rng(42), n_samples=N, n_bins=128)
    h3 = d2_histograms(v[f], frame, np.random.default_rng(43), n_samples=N, n_bins=128)
    assert h1.shape == (3, 128)
    assert h1.sum(axis=1) == pytest.approx(np.ones(3), abs=1e-12)
    assert np.all(h1 >= 0)
    assert np.array_equal(h1, h2)
    assert not np.array_equal(h1, h3)
    assert np.allclose(h1 * N, np.round(h1 * N), atol=1e-6)  # counts over n_samples


def test_long_distances_count_in_the_last_bin():
    v, f = _meshes.box((4.0, 1.0, 0.5))
    hist = d2_histograms(v[f], frame_of(v, f), np.random.default_rng(0), 1000, 8, 1e-6)
    assert hist[:, -1] == pytest.approx(np.ones(3), abs=1e-3)


@pytest.mark.parametrize(
    "kwargs", [{"n_samples": 0}, {"n_bins": 0}, {"max_distance": 0.0}, {"max_distance": -1.0}]
)
def test_histogram_parameter_validation(kwargs):
    v, f = _meshes.box()
    with pytest.raises(ParameterError):
        d2_histograms(v[f], frame_of(v, f), np.random.default_rng(0), **kwargs)


def test_three_scalings_differ_for_an_anisotropic_shape():
    v, f = _meshes.box((4.0, 1.0, 0.5))
    hist = d2_histograms(v[f], frame_of(v, f), np.random.default_rng(0), n_samples=N)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        assert sqdist(hist[i], hist[j]) > DIFFERENT, (i, j)


def test_three_scalings_coincide_for_a_sphere():
    v, f = _meshes.icosphere(3)
    frame = frame_of(v, f)
    assert frame.eigenvalues == pytest.approx(np.full(3, frame.eigenvalues[0]), rel=1e-3)
    hist = d2_histograms(v[f], frame, np.random.default_rng(0), n_samples=N)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        assert sqdist(hist[i], hist[j]) < SAME, (i, j)


def test_each_scaling_is_sampled_on_the_rescaled_surface():
    """Compare with trimesh's sampler on the explicitly rescaled triangles.

    200k samples: noise 2/n = 1e-5; sampling the unscaled surface and then scaling
    the points (uniform density lost) is off by > 1e-4 for the anisotropic scalings.
    """
    n = 200_000
    v, f = _meshes.box((4.0, 1.0, 0.5))
    tri = v[f]
    frame = frame_of(v, f)
    hist = d2_histograms(tri, frame, np.random.default_rng(0), n_samples=n)
    local = (tri - frame.centroid) @ frame.axes
    factors = scaling_factors(frame.eigenvalues)
    for s in range(N_SCALINGS):
        ref = reference_histogram(local * factors[s], n, seed=s)
        assert sqdist(hist[s], ref) < 2.5 * 2 / n, s
    # the unscaled-density variant is distinguishable at this sample size
    pts = sample_surface(local, 2 * n, np.random.default_rng(9)) * factors[2]
    d = np.linalg.norm(pts[:n] - pts[n:], axis=1)
    wrong = np.bincount(np.minimum((d * 128 / 6).astype(int), 127), minlength=128) / n
    assert sqdist(hist[2], wrong) > 5 * 2 / n


def test_descriptors_invariant_to_rigid_motion():
    v, f = _meshes.box((3.0, 1.5, 0.7), max_edge=0.6)
    rng = np.random.default_rng(11)
    rot = _meshes.random_rotation(rng)
    moved = v @ rot.T + rng.normal(size=3) * 10
    fa, fb = frame_of(v, f), frame_of(moved, f)
    assert fb.eigenvalues == pytest.approx(fa.eigenvalues, rel=1e-9)
    ha = d2_histograms(v[f], fa, np.random.default_rng(0), n_samples=N)
    # same random stream: the same points up to axis signs, so (almost) the same bins
    hb_same = d2_histograms(moved[f], fb, np.random.default_rng(0), n_samples=N)
    assert np.abs(ha - hb_same).sum(axis=1).max() <= 10 / N
    # independent stream: equal up to sampling noise
    hb = d2_histograms(moved[f], fb, np.random.default_rng(1), n_samples=N)
    for s in range(N_SCALINGS):
        assert sqdist(ha[s], hb[s]) < SAME, s


def test_sample_surface_is_uniform_by_area():
    # two triangles with areas 1 and 3
    tri = np.array(
        [
            [[0, 0, 0], [1, 0, 0], [0, 2, 0]],
            [[5, 0, 0], [8, 0, 0], [5, 2, 0]],
        ],
        dtype=float,
    )
    pts = sample_surface(tri, 40_000, np.random.default_rng(0))
    share = np.mean(pts[:, 0] >= 5)
    assert share == pytest.approx(0.75, abs=0.01)  # 4 sigma ~ 0.009
    first = pts[pts[:, 0] < 5]
    assert np.all(first[:, 0] >= -1e-12) and np.all(first[:, 1] >= -1e-12)
    assert np.all(2 * first[:, 0] + first[:, 1] <= 2 + 1e-12)  # inside the triangle


# -------------------------------------------------------------------- distance


def printed_distance(ha, ea, hb, eb, lam):
    """The formula as printed: sqrt(min_i ||d_i - d_i'||^2 + lam ||Lambda - Lambda'||^2)."""
    best = min(float(np.sum((ha[i] - hb[i]) ** 2)) for i in range(3))
    return np.sqrt(best + lam * float(np.sum((ea - eb) ** 2)))


@pytest.mark.parametrize("lam", [0.0, 0.1, 2.0])
def test_distance_matrix_equals_the_printed_formula(lam):
    rng = np.random.default_rng(7)
    hist_a = rng.dirichlet(np.ones(16), size=(5, 3))
    hist_b = rng.dirichlet(np.ones(16), size=(4, 3))
    eig_a = np.sort(rng.uniform(0, 2, (5, 3)))[:, ::-1]
    eig_b = np.sort(rng.uniform(0, 2, (4, 3)))[:, ::-1]
    got = d2_distance_matrix(hist_a, eig_a, hist_b, eig_b, lam)
    assert got.shape == (5, 4)
    for i in range(5):
        for j in range(4):
            want = printed_distance(hist_a[i], eig_a[i], hist_b[j], eig_b[j], lam)
            assert got[i, j] == pytest.approx(want, rel=1e-9, abs=1e-12)
            assert d2_distance(hist_a[i], eig_a[i], hist_b[j], eig_b[j], lam) == pytest.approx(
                want, rel=1e-9, abs=1e-12
            )


def test_distance_takes_the_minimum_over_matching_scalings():
    # scaling 1 identical, scalings 0 and 2 very different: distance uses scaling 1 only
    ha = np.zeros((3, 4))
    hb = np.zeros((3, 4))
    ha[:, 0] = 1.0
    hb[0, 3] = hb[2, 3] = 1.0
    hb[1, 0] = 1.0
    eig = np.array([1.0, 0.5, 0.1])
    assert d2_distance(ha, eig, hb, eig, 0.1) == pytest.approx(0.0)
    assert d2_distance(ha, eig, hb, eig + np.array([1.0, 0, 0]), 0.1) == pytest.approx(np.sqrt(0.1))


def test_distance_matrix_of_a_set_with_itself():
    rng = np.random.default_rng(8)
    hist = rng.dirichlet(np.ones(32), size=(6, 3))
    eig = rng.uniform(0, 1, (6, 3))
    d = d2_distance_matrix(hist, eig, hist, eig)
    assert np.allclose(np.diag(d), 0.0, atol=1e-7)
    assert np.allclose(d, d.T)
    assert np.all(d >= 0)


def _direct_sample(triangles, n, rng):
    """The sampler as first written: one searchsorted on the draws in their own order."""
    origin = triangles[:, 0]
    e1, e2 = triangles[:, 1] - origin, triangles[:, 2] - origin
    cdf = np.cumsum(np.linalg.norm(np.cross(e1, e2), axis=1))
    pick = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(e1) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    return origin[pick] + u[:, None] * e1[pick] + v[:, None] * e2[pick]


@pytest.mark.parametrize("n_triangles", [1, 7, 5000])
def test_sorted_search_draws_exactly_the_direct_samples(n_triangles):
    # Triangles of very unequal areas, some degenerate (zero area: never drawn), so
    # many draws share a triangle and some cdf steps are flat.
    rng = np.random.default_rng(n_triangles)
    tri = rng.normal(size=(n_triangles, 3, 3)) * rng.uniform(0.0, 3.0, (n_triangles, 1, 1)) ** 3
    tri[::4, 2] = tri[::4, 1]
    if n_triangles == 1:
        tri[0, 2] = tri[0, 0] + 1.0
    got = sample_surface(tri, 20_000, np.random.default_rng(3))
    want = _direct_sample(tri, 20_000, np.random.default_rng(3))
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
