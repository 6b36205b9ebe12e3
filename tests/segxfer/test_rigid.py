"""Tests of segxfer.rigid: Kabsch fits (single and batched), motion algebra, LCP score."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.spatial import cKDTree

from segxfer.errors import ParameterError
from segxfer.rigid import (
    apply,
    as_matrix,
    compose,
    from_matrix,
    invert,
    kabsch,
    kabsch_batch,
    lcp_score,
    random_rotation,
    rotation_angle,
)


def axis_angle(axis, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def assert_rotation(R: np.ndarray) -> None:
    assert R.shape[-2:] == (3, 3)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


# ------------------------------------------------------------------------ kabsch


@pytest.mark.parametrize("seed", range(5))
def test_kabsch_recovers_random_motion(seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(30, 3))
    R_true, t_true = random_rotation(rng), rng.normal(size=3) * 5
    R, t = kabsch(P, P @ R_true.T + t_true)
    assert_rotation(R)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-10)


@pytest.mark.parametrize(
    "axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0.3, -0.5, 0.8), (1, 1, 1)]
)
def test_kabsch_recovers_half_turns(axis):
    # 180-degree rotations: the cross-covariance is symmetric, a classic failure case
    # for quaternion/angle-based solvers.
    rng = np.random.default_rng(1)
    P = rng.normal(size=(12, 3))
    R_true = axis_angle(axis, np.pi)
    R, t = kabsch(P, P @ R_true.T + [1.0, -2.0, 0.5])
    assert_rotation(R)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-10)
    assert rotation_angle(R, np.eye(3)) == pytest.approx(np.pi, abs=1e-9)


@pytest.mark.parametrize("mirror", [(-1, 1, 1), (1, -1, 1), (1, 1, -1), (-1, -1, -1)])
def test_kabsch_never_returns_a_reflection(mirror):
    rng = np.random.default_rng(2)
    P = rng.normal(size=(40, 3)) * [3.0, 2.0, 1.0]
    Q = (P * mirror) @ random_rotation(rng).T  # an improper transform of P
    R, t = kabsch(P, Q)
    assert_rotation(R)
    Rb, _ = kabsch_batch(np.stack([P, P]), np.stack([Q, Q]))
    assert_rotation(Rb)
    # It is the best *rotation*: no random rotation fits better.
    best = np.sum((P @ R.T + t - Q) ** 2)
    for R_other in random_rotation(rng, size=200):
        t_other = Q.mean(0) - P.mean(0) @ R_other.T  # the best translation for R_other
        assert np.sum((P @ R_other.T + t_other - Q) ** 2) >= best - 1e-9


def test_kabsch_planar_input_is_still_proper():
    # Coplanar points: the best orthogonal fit is ambiguous up to a reflection
    # through the plane; the rotation is still recovered exactly.
    rng = np.random.default_rng(3)
    P = np.c_[rng.normal(size=(10, 2)), np.zeros(10)]
    R_true = random_rotation(rng)
    R, _ = kabsch(P, P @ R_true.T)
    assert_rotation(R)
    np.testing.assert_allclose(P @ R.T, P @ R_true.T, atol=1e-10)


def test_kabsch_degenerate_input_returns_a_rotation():
    P = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])  # collinear
    R, t = kabsch(P, P + 1.0)
    assert_rotation(R)
    assert np.all(np.isfinite(t))
    R, t = kabsch(np.zeros((1, 3)), np.ones((1, 3)))
    assert_rotation(R)
    np.testing.assert_allclose(np.zeros(3) @ R.T + t, np.ones(3))


def test_kabsch_weights_ignore_outliers():
    rng = np.random.default_rng(4)
    P = rng.normal(size=(20, 3))
    R_true, t_true = random_rotation(rng), rng.normal(size=3)
    Q = P @ R_true.T + t_true
    Q[:5] += rng.normal(size=(5, 3)) * 10  # outliers
    w = np.r_[np.zeros(5), np.ones(15)]
    R, t = kabsch(P, Q, w)
    np.testing.assert_allclose(R, R_true, atol=1e-10)
    np.testing.assert_allclose(t, t_true, atol=1e-10)
    R_bad, _ = kabsch(P, Q)
    assert rotation_angle(R_bad, R_true) > 1e-3


def test_kabsch_weighted_equals_repeated_points():
    rng = np.random.default_rng(5)
    P, Q = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    w = np.array([1, 2, 3, 1, 1, 2])
    R1, t1 = kabsch(P, Q, w.astype(float))
    R2, t2 = kabsch(np.repeat(P, w, axis=0), np.repeat(Q, w, axis=0))
    np.testing.assert_allclose(R1, R2, atol=1e-12)
    np.testing.assert_allclose(t1, t2, atol=1e-12)


@pytest.mark.parametrize("weighted", [False, True])
def test_kabsch_batch_equals_loop(weighted):
    rng = np.random.default_rng(6)
    b, k = 25, 4
    P = rng.normal(size=(b, k, 3))
    Q = np.einsum("bij,bkj->bki", random_rotation(rng, size=b), P) + rng.normal(size=(b, 1, 3))
    Q += rng.normal(scale=0.05, size=Q.shape)
    Q[3] = P[3] * [-1, 1, 1]  # a mirrored item among them
    w = rng.uniform(0.1, 2.0, size=(b, k)) if weighted else None
    R, t = kabsch_batch(P, Q, w)
    assert R.shape == (b, 3, 3) and t.shape == (b, 3)
    assert_rotation(R)
    for i in range(b):
        Ri, ti = kabsch(P[i], Q[i], None if w is None else w[i])
        np.testing.assert_allclose(R[i], Ri, atol=1e-12)
        np.testing.assert_allclose(t[i], ti, atol=1e-12)


def test_kabsch_batch_shared_weights_and_zero_weight_items():
    rng = np.random.default_rng(7)
    P = rng.normal(size=(3, 5, 3))
    Q = P + 1.0
    R, t = kabsch_batch(P, Q, np.ones(5))  # (k,) weights broadcast over the batch
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-12)
    w = np.ones((3, 5))
    w[1] = 0.0
    R, t = kabsch_batch(P, Q, w)
    np.testing.assert_array_equal(R[1], np.eye(3))
    np.testing.assert_array_equal(t[1], np.zeros(3))


@pytest.mark.parametrize(
    ("P", "Q", "w"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2)), None),
        (np.zeros((4, 3)), np.zeros((5, 3)), None),
        (np.zeros((4, 3)), np.zeros((4, 3)), np.ones(3)),
        (np.zeros((4, 3)), np.zeros((4, 3)), -np.ones(4)),
        (np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(4)),
        (np.zeros((0, 3)), np.zeros((0, 3)), None),
    ],
)
def test_kabsch_rejects_bad_input(P, Q, w):
    with pytest.raises(ParameterError):
        kabsch(P, Q, w)


def test_kabsch_batch_rejects_bad_input():
    with pytest.raises(ParameterError):
        kabsch_batch(np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ParameterError):
        kabsch_batch(np.zeros((2, 4, 3)), np.zeros((2, 4, 3)), np.ones((3, 4)))
    with pytest.raises(ParameterError):
        kabsch_batch(np.zeros((2, 4, 3)), np.zeros((2, 4, 3)), np.full((2, 4), np.nan))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(3, 50),
    scale=st.floats(1e-3, 1e3),
)
def test_kabsch_property_recovers_exact_motion(seed, n, scale):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3)) * scale
    # Skip (nearly) collinear draws, for which the rotation is not unique.
    s = np.linalg.svd(P - P.mean(0), compute_uv=False)
    if s[1] < 1e-3 * s[0]:
        return
    R_true, t_true = random_rotation(rng), rng.normal(size=3) * scale
    R, t = kabsch(P, P @ R_true.T + t_true)
    assert_rotation(R)
    assert rotation_angle(R, R_true) < 1e-6
    np.testing.assert_allclose(t, t_true, atol=1e-8 * scale)


# ---------------------------------------------------------------- motion algebra


def test_apply_compose_invert_matrix_agree():
    rng = np.random.default_rng(8)
    X = rng.normal(size=(7, 3))
    R1, t1 = random_rotation(rng), rng.normal(size=3)
    R2, t2 = random_rotation(rng), rng.normal(size=3)
    R, t = compose(R1, t1, R2, t2)
    np.testing.assert_allclose(apply(R, t, X), apply(R1, t1, apply(R2, t2, X)), atol=1e-12)
    Ri, ti = invert(R1, t1)
    np.testing.assert_allclose(apply(Ri, ti, apply(R1, t1, X)), X, atol=1e-12)
    M = as_matrix(R, t)
    assert M.shape == (4, 4)
    np.testing.assert_array_equal(M[3], [0, 0, 0, 1])
    homogeneous = np.c_[X, np.ones(len(X))] @ M.T
    np.testing.assert_allclose(homogeneous[:, :3], apply(R, t, X), atol=1e-12)
    np.testing.assert_allclose(as_matrix(R1, t1) @ as_matrix(R2, t2), M, atol=1e-12)
    Rb, tb = from_matrix(M)
    np.testing.assert_array_equal(Rb, R)
    np.testing.assert_array_equal(tb, t)
    Rc, tc = from_matrix(M[:3])
    np.testing.assert_array_equal(Rc, R)
    np.testing.assert_array_equal(tc, t)


def test_apply_batched():
    rng = np.random.default_rng(9)
    X = rng.normal(size=(5, 3))
    R, t = random_rotation(rng, size=4), rng.normal(size=(4, 3))
    Y = apply(R, t, X)
    assert Y.shape == (4, 5, 3)
    for i in range(4):
        np.testing.assert_allclose(Y[i], X @ R[i].T + t[i], atol=1e-12)


def test_motion_algebra_rejects_bad_shapes():
    with pytest.raises(ParameterError):
        apply(np.eye(3), np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(ParameterError):
        apply(np.eye(2), np.zeros(3), np.zeros((4, 3)))
    with pytest.raises(ParameterError):
        invert(np.eye(3), np.zeros(2))
    with pytest.raises(ParameterError):
        from_matrix(np.eye(3))


# --------------------------------------------------------------- rotation angle


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.3, np.pi / 2, 2.5, np.pi - 1e-7, np.pi])
def test_rotation_angle_known(angle):
    rng = np.random.default_rng(10)
    R0 = random_rotation(rng)
    R = R0 @ axis_angle(rng.normal(size=3), angle)
    assert rotation_angle(R0, R) == pytest.approx(angle, abs=1e-12 + 1e-9 * angle)
    assert rotation_angle(R, R0) == pytest.approx(angle, abs=1e-12 + 1e-9 * angle)


def test_rotation_angle_batched_and_range():
    rng = np.random.default_rng(11)
    A, B = random_rotation(rng, size=50), random_rotation(rng, size=50)
    angles = rotation_angle(A, B)
    assert angles.shape == (50,)
    assert np.all((angles >= 0) & (angles <= np.pi))
    for i in (0, 17, 49):
        assert angles[i] == pytest.approx(rotation_angle(A[i], B[i]))
    assert isinstance(rotation_angle(A[0], B[0]), float)


# -------------------------------------------------------------------- lcp score


def test_lcp_score_known_cases():
    target = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    tree = cKDTree(target)
    offsets = np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3], [0.0, 0, 0.5]])
    X = target + offsets  # distances 0.1, 0.2, 0.3, 0.5
    frac, rms = lcp_score(X, tree, 0.35)
    assert frac == pytest.approx(0.75)
    assert rms == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09) / 3))
    frac, rms = lcp_score(X, tree, 1.0)
    assert frac == 1.0
    assert rms == pytest.approx(np.sqrt((0.01 + 0.04 + 0.09 + 0.25) / 4))
    # delta is inclusive
    frac, _ = lcp_score(np.array([[0.5, 0, 0]]), tree, 0.5)
    assert frac == 1.0
    frac, rms = lcp_score(X + 100.0, tree, 1.0)
    assert frac == 0.0 and rms == np.inf
    frac, rms = lcp_score(target, tree, 1e-6)
    assert frac == 1.0 and rms == 0.0


@pytest.mark.parametrize("delta", [0.0, -1.0, np.nan, np.inf])
def test_lcp_score_rejects_bad_delta(delta):
    with pytest.raises(ParameterError):
        lcp_score(np.zeros((2, 3)), cKDTree(np.zeros((2, 3))), delta)


def test_lcp_score_rejects_empty():
    with pytest.raises(ParameterError):
        lcp_score(np.zeros((0, 3)), cKDTree(np.zeros((2, 3))), 1.0)


# -------------------------------------------------------------- random rotation


def test_random_rotation_is_deterministic_and_proper():
    R1 = random_rotation(np.random.default_rng(12), size=100)
    R2 = random_rotation(np.random.default_rng(12), size=100)
    np.testing.assert_array_equal(R1, R2)
    assert_rotation(R1)
    assert random_rotation(np.random.default_rng(12)).shape == (3, 3)
    with pytest.raises(ParameterError):
        random_rotation(12)


def test_random_rotation_is_uniform():
    # Haar measure on SO(3): E[R] = 0, and the rotation angle has CDF (t - sin t) / pi.
    R = random_rotation(np.random.default_rng(13), size=20000)
    np.testing.assert_allclose(R.mean(axis=0), 0.0, atol=0.03)
    angles = rotation_angle(np.eye(3), R)
    result = stats.kstest(angles, lambda x: (x - np.sin(x)) / np.pi)
    assert result.pvalue > 1e-3
