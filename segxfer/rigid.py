"""Small rigid-motion utilities: Kabsch fits, composition, LCP scoring.

A rigid motion is a pair ``(R, t)`` with ``R`` a proper rotation (``(3, 3)
float64``, orthonormal, determinant +1) and ``t`` a translation (``(3,)
float64``). It maps row-vector points ``X`` (``(n, 3) float64``) to
``X @ R.T + t`` — the same convention as ``R @ x + t`` on column vectors and as
the upper rows of the ``(4, 4)`` homogeneous matrix of :func:`as_matrix`.

Nothing here ever returns a reflection: :func:`kabsch` and :func:`kabsch_batch`
fix the sign of the last singular direction so that ``det(R) = +1`` even when the
best orthogonal fit of the data is a mirror image.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from segxfer._validation import as_points
from segxfer.errors import ParameterError

__all__ = [
    "apply",
    "as_matrix",
    "compose",
    "from_matrix",
    "invert",
    "kabsch",
    "kabsch_batch",
    "lcp_score",
    "random_rotation",
    "rotation_angle",
]


def _rotation(name: str, R) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ParameterError(f"{name} must have shape (3, 3) (or (b, 3, 3)), got {R.shape}")
    return R


def _translation(name: str, t) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape[-1:] != (3,):
        raise ParameterError(f"{name} must have shape (3,) (or (b, 3)), got {t.shape}")
    return t


def kabsch_batch(
    P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares proper rotations and translations of many point sets at once.

    For each batch item ``i`` finds ``R[i]`` (det +1) and ``t[i]`` minimizing
    ``sum_j w[i, j] * ||R[i] @ P[i, j] + t[i] - Q[i, j]||^2`` (Kabsch/Umeyama
    without scaling), with one batched SVD — no Python loop over the batch.

    Parameters
    ----------
    P : (b, k, 3) float64
        Source point sets.
    Q : (b, k, 3) float64
        Target point sets, ``Q[i, j]`` corresponding to ``P[i, j]``.
    weights : (b, k) float64 or (k,) float64, optional
        Non-negative weights (default: all ones). An item whose weights sum to
        zero gets the identity rotation and ``t = 0``.

    Returns
    -------
    R : (b, 3, 3) float64
        Proper rotations (``det = +1``; reflections are never returned: when the
        best orthogonal fit is a reflection, the closest rotation is returned).
    t : (b, 3) float64
        Translations, so that ``Q[i] ≈ P[i] @ R[i].T + t[i]``.

    Notes
    -----
    Degenerate sets (fewer than three non-collinear points) have no unique
    rotation; a proper rotation is still returned, the one the SVD picks.
    """
    P = as_points(P, "P", batch=True, finite=False)
    Q = as_points(Q, "Q", batch=True, finite=False)
    if P.shape != Q.shape:
        raise ParameterError(f"P and Q must have the same shape, got {P.shape} and {Q.shape}")
    b, k, _ = P.shape
    if k == 0:
        raise ParameterError("kabsch needs at least one point per set")
    if weights is None:
        w = np.ones((b, k))
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape == (k,):
            w = np.broadcast_to(w, (b, k))
        if w.shape != (b, k):
            raise ParameterError(f"weights must have shape ({b}, {k}) or ({k},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ParameterError("weights must be finite and non-negative")
    total = w.sum(axis=1)
    empty = total <= 0
    safe = np.where(empty, 1.0, total)
    cp = np.einsum("bk,bkd->bd", w, P) / safe[:, None]
    cq = np.einsum("bk,bkd->bd", w, Q) / safe[:, None]
    # Cross-covariance H = sum_j w_j (p_j - cp)(q_j - cq)^T.
    H = np.einsum("bk,bki,bkj->bij", w, P - cp[:, None, :], Q - cq[:, None, :])
    U, _, Vt = np.linalg.svd(H)
    # R = V diag(1, 1, s) U^T with s = sign(det(V U^T)) keeps det(R) = +1.
    s = np.sign(np.linalg.det(np.matmul(Vt.transpose(0, 2, 1), U.transpose(0, 2, 1))))
    s[s == 0] = 1.0
    Vt[:, 2, :] *= s[:, None]
    R = np.matmul(Vt.transpose(0, 2, 1), U.transpose(0, 2, 1))
    R[empty] = np.eye(3)
    t = cq - np.einsum("bij,bj->bi", R, cp)
    t[empty] = 0.0
    return R, t


def kabsch(
    P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares proper rotation and translation mapping ``P`` onto ``Q``.

    Parameters
    ----------
    P : (n, 3) float64
        Source points.
    Q : (n, 3) float64
        Corresponding target points.
    weights : (n,) float64, optional
        Non-negative weights (default: all ones); must not all be zero.

    Returns
    -------
    R : (3, 3) float64
        Proper rotation (``det = +1``), never a reflection: for mirrored input the
        best *rotation* is returned, not the best orthogonal map.
    t : (3,) float64
        Translation, with ``Q ≈ P @ R.T + t``.
    """
    P = as_points(P, "P", finite=False)
    Q = as_points(Q, "Q", finite=False)
    if P.shape != Q.shape:
        raise ParameterError(f"P and Q must have the same shape, got {P.shape} and {Q.shape}")
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (len(P),):
            raise ParameterError(f"weights must have shape ({len(P)},), got {weights.shape}")
        if not np.all(np.isfinite(weights)) or np.any(weights < 0) or weights.sum() <= 0:
            raise ParameterError("weights must be finite, non-negative and not all zero")
        weights = weights[None]
    R, t = kabsch_batch(P[None], Q[None], weights)
    return R[0], t[0]


def apply(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a rigid motion (or a batch of them) to points.

    Parameters
    ----------
    R : (3, 3) float64 or (b, 3, 3) float64
    t : (3,) float64 or (b, 3) float64
    X : (n, 3) float64

    Returns
    -------
    Y : (n, 3) float64 or (b, n, 3) float64
        ``X @ R.T + t`` (per batch item).
    """
    R = _rotation("R", R)
    t = _translation("t", t)
    X = as_points(X, "X", finite=False)
    return np.matmul(X, np.swapaxes(R, -1, -2)) + t[..., None, :]


def compose(
    R1: np.ndarray, t1: np.ndarray, R2: np.ndarray, t2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The motion "first ``(R2, t2)``, then ``(R1, t1)``", i.e. ``T1 ∘ T2``.

    Parameters
    ----------
    R1, R2 : (3, 3) float64
    t1, t2 : (3,) float64

    Returns
    -------
    R : (3, 3) float64
        ``R1 @ R2``.
    t : (3,) float64
        ``R1 @ t2 + t1``.
    """
    R1, R2 = _rotation("R1", R1), _rotation("R2", R2)
    t1, t2 = _translation("t1", t1), _translation("t2", t2)
    return R1 @ R2, R1 @ t2 + t1


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse motion: ``(R.T, -R.T @ t)``.

    Parameters
    ----------
    R : (3, 3) float64
    t : (3,) float64

    Returns
    -------
    R_inv : (3, 3) float64
    t_inv : (3,) float64
    """
    R, t = _rotation("R", R), _translation("t", t)
    return R.T.copy(), -(R.T @ t)


def as_matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous ``(4, 4) float64`` matrix of ``(R (3, 3), t (3,))``."""
    R, t = _rotation("R", R), _translation("t", t)
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


def from_matrix(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,))`` from a homogeneous ``(4, 4)`` or ``(3, 4)`` float64 matrix.

    The rotation block is returned as is (not re-orthonormalized).
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape not in ((4, 4), (3, 4)):
        raise ParameterError(f"M must have shape (4, 4) or (3, 4), got {M.shape}")
    return M[:3, :3].copy(), M[:3, 3].copy()


def rotation_angle(R1: np.ndarray, R2: np.ndarray) -> float | np.ndarray:
    """Geodesic angle in radians, in ``[0, pi]``, between rotations.

    Computed as ``atan2(|axis vector| / 2, (trace - 1) / 2)`` of ``R1.T @ R2``,
    which stays accurate near both 0 and pi (``arccos`` of the trace does not).

    Parameters
    ----------
    R1, R2 : (3, 3) float64 or broadcastable (..., 3, 3) float64

    Returns
    -------
    angle : float, or (...) float64 array for batched input
    """
    R1, R2 = _rotation("R1", R1), _rotation("R2", R2)
    D = np.matmul(np.swapaxes(R1, -1, -2), R2)
    cos = 0.5 * (np.trace(D, axis1=-2, axis2=-1) - 1.0)
    axis = np.stack(
        [D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]],
        axis=-1,
    )
    sin = 0.5 * np.linalg.norm(axis, axis=-1)
    angle = np.arctan2(sin, cos)
    return float(angle) if np.ndim(angle) == 0 else angle


def lcp_score(X_transformed: np.ndarray, tree_Q: cKDTree, delta: float) -> tuple[float, float]:
    """Largest-common-point-set score of aligned points against a target.

    Parameters
    ----------
    X_transformed : (n, 3) float64
        Source points already moved by the candidate motion.
    tree_Q : scipy.spatial.cKDTree
        KD-tree of the target points.
    delta : float
        Inlier distance (> 0), in the units of the point sets.

    Returns
    -------
    fraction : float
        Fraction of the ``n`` points whose nearest target point is within ``delta``
        (inclusive).
    trimmed_rms : float
        RMS of those inlier distances; ``inf`` when there is no inlier.
    """
    X = as_points(X_transformed, "X_transformed", finite=False)
    if len(X) == 0:
        raise ParameterError("lcp_score needs at least one point")
    if not (np.isfinite(delta) and delta > 0):
        raise ParameterError(f"delta must be a positive finite distance, got {delta!r}")
    # distance_upper_bound is exclusive; nudge it so that d == delta counts.
    d, _ = tree_Q.query(X, k=1, distance_upper_bound=float(np.nextafter(delta, np.inf)))
    inlier = np.isfinite(d)
    n_in = int(inlier.sum())
    if n_in == 0:
        return 0.0, float("inf")
    return n_in / len(X), float(np.sqrt(np.mean(d[inlier] ** 2)))


def random_rotation(rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Rotation(s) drawn uniformly (Haar measure) on SO(3).

    Normalizes a 4-vector of independent standard normals into a unit quaternion,
    which is uniform on the 3-sphere and so gives uniform rotations.

    Parameters
    ----------
    rng : numpy.random.Generator
    size : int, optional
        Number of rotations; ``None`` for a single one.

    Returns
    -------
    R : (3, 3) float64, or (size, 3, 3) float64
    """
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    n = 1 if size is None else int(size)
    if n < 0:
        raise ParameterError(f"size must be >= 0, got {size}")
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.empty((n, 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R[0] if size is None else R
