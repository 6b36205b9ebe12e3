"""Super4PCS global rigid registration of two point clouds, on numpy and scipy.

Follows Mellado, Aiger and Mitra, *Super 4PCS: Fast Global Pointcloud
Registration via Smart Indexing* (SGP 2014), itself built on 4PCS (Aiger, Mitra
and Cohen-Or, SIGGRAPH 2008). For each of up to ``max_bases`` bases:

1. (once) both clouds are subsampled to about ``n_samples`` evenly spread points
   (one random point per voxel);
2. a wide, nearly coplanar 4-point *base* is picked in the source sample, all
   four points within ``overlap * diameter`` of each other; its invariants under
   rigid motion are the segment lengths ``d1 = |p1 p2|``, ``d2 = |p3 p4|`` and the
   ratios ``r1, r2`` at which the two segments (nearly) cross;
3. all target-sample pairs at distance ``d1 ± eps`` and ``d2 ± eps`` are
   extracted (the "smart indexing" step, see below), optionally filtered by the
   angle between their normals;
4. each pair ``(a, b)`` gives its intermediate point ``a + r (b - a)``, in both
   orientations; pairs of the two sets whose intermediate points coincide (one
   vectorized KD-tree range join, ``cKDTree.sparse_distance_matrix``) form the
   4-point sets congruent to the base; sets whose two segments cross at another
   angle than the base's are dropped (Super4PCS's angle test), and so are those
   whose four other pairwise distances differ from the base's;
5. each congruent set gives a rigid motion, verified by its largest common point
   set (LCP): the fraction of source points with a target point within
   ``delta``. The best motion over all bases wins.

Where this implementation departs from the paper, deliberately:

* **Pair extraction.** Super4PCS rasterizes spheres of radius ``d`` in a grid
  to find the pairs at distance ``d ± eps`` in time linear in the output. Here the
  target-sample pairs up to the largest possible base length are extracted *once*
  with ``cKDTree.query_pairs(r = width + eps)`` and sorted by length; each base
  then reads its ``[d - eps, d + eps]`` band by binary search. This is the
  practical scipy equivalent of the rasterization: output-sensitive (only pairs
  no longer than the base width are ever formed) and shared by all bases.
* **Tolerances follow the sampling.** A base's four correspondents exist in the
  independently drawn target sample only to within about the samples' spacing,
  so the congruence tolerance ``eps`` is that spacing (median nearest-neighbour
  distance of the search samples), not ``delta``.
* **Verification in stages.** Thousands of congruent sets per base are common.
  Their motions are first computed in closed form (the frames of the two segment
  directions) and scored on 40 source points against a rasterized occupancy
  grid of the target (one array lookup per point); the best 32 are re-fitted by
  least squares (:func:`segxfer.rigid.kabsch_batch`) and re-scored on 300
  points; the best 2 are refined by a short trimmed point-to-plane ICP and
  scored exactly (KD-tree) at ``delta``. The winner is refined once more on up to
  2,000 source points and scored on the full source. Raw congruent-set motions
  are only as accurate as the sample spacing; the refinement makes the result
  as accurate as the point density and noise allow (``refine_iterations=0``
  disables it).
* **Early stop with confirmation.** Whitened shapes often have flipped poses that
  score almost as well as the right one; the search stops only once the best LCP
  has reached ``lcp_target`` *and* two further bases found nothing clearly better.

Reflections are never returned: every rotation is a product of proper
rotations (frame alignment, Kabsch with the sign fix, Rodrigues updates),
projected back onto SO(3) at the end.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from segxfer._validation import as_points, check_seed
from segxfer.errors import ParameterError
from segxfer.rigid import as_matrix, kabsch_batch, lcp_score

__all__ = ["Super4PCSResult", "super4pcs"]

log = logging.getLogger(__name__)

#: Ratios r1, r2 of a base must lie in [_RATIO_MARGIN, 1 - _RATIO_MARGIN]: the
#: segments really cross, away from their endpoints (where r carries no information).
_RATIO_MARGIN = 0.15
#: Congruence tolerances, in units of the search samples' spacing: pair lengths,
#: intermediate-point coincidence (on top of the base's non-coplanarity) and the
#: four cross distances of the quadrilateral.
_EPS_PAIR = 0.75
_EPS_MATCH = 0.75
_EPS_CROSS = 1.5
#: Non-coplanarity of a base allowed, in units of the congruence tolerance.
_PLANE_TOL = 0.5
#: Random (p2, p3) draws per base when maximizing the base triangle's area.
_TRIANGLE_DRAWS = 128
#: Base picks attempted per searched base before giving up (degenerate clouds).
_PICK_ATTEMPTS = 20
#: Candidates of one base kept for LCP scoring (smallest cross-distance error first).
_MAX_CANDIDATES = 4000
#: Source points of the quick first LCP stage and of the second (refined) stage.
_N_QUICK = 40
_N_CHECK = 300
#: Candidates of one base re-scored on ``_N_CHECK`` points, and then refined.
_STAGE2_TOP = 32
_REFINE_TOP = 2
#: Source points used by the final refinement (all when fewer).
_N_FINAL = 2000
#: Default lcp_target, as a fraction of ``overlap`` times the LCP a perfect alignment
#: of a resampled copy of the target would reach at ``delta``.
_TARGET_FACTOR = 0.95
#: Early stop: the best LCP must have reached ``lcp_target`` and not have improved by
#: more than _SIGNIFICANT over the last _CONFIRM bases (a whitened shape's flipped
#: poses often score almost as well as the right one, and are found first).
_CONFIRM = 2
_SIGNIFICANT = 0.02
#: Default delta, in units of the target's median nearest-neighbour distance.
_DELTA_SPACING = 1.5


@dataclass(frozen=True)
class Super4PCSResult:
    """Outcome of :func:`super4pcs`.

    Attributes
    ----------
    R : (3, 3) float64
        Proper rotation (det +1) of the best motion.
    t : (3,) float64
        Translation: ``source @ R.T + t`` lies on ``target``.
    lcp : float
        Fraction of source points within ``delta`` of a target point after the motion
        (largest common point set), in [0, 1].
    rms : float
        RMS distance of those inliers (``inf`` when there is none).
    n_bases_tried : int
        Bases whose congruent sets were searched.
    n_congruent : int
        Congruent 4-point sets found over all bases (those passing the angle and
        cross-distance tests; at most 4,000 per base are then scored).
    seconds : float
        Wall time of the call.
    delta : float
        The LCP distance used (``delta`` as given, or the default it resolved to).
    stopped_early : bool
        True when the early stop (``lcp_target``, confirmed) ended the search before
        ``max_bases`` or ``max_time``.
    """

    R: np.ndarray
    t: np.ndarray
    lcp: float
    rms: float
    n_bases_tried: int
    n_congruent: int
    seconds: float
    delta: float
    stopped_early: bool

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix of ``(R, t)``."""
        return as_matrix(self.R, self.t)


# --------------------------------------------------------------------------- inputs


def _cloud(name: str, X) -> np.ndarray:
    X = as_points(X, name)
    if len(X) < 4:
        raise ParameterError(f"{name} needs at least 4 points, got {len(X)}")
    return X


def _normals(name: str, N, n: int) -> np.ndarray:
    N = as_points(N, name, n=n, finite=False)
    norm = np.linalg.norm(N, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm <= 0):
        raise ParameterError(f"{name} must be finite and non-zero")
    return N / norm[:, None]


# ------------------------------------------------------------------------- sampling


def _voxel_keys(X: np.ndarray, size: float) -> np.ndarray:
    cells = np.floor((X - X.min(axis=0)) / size).astype(np.int64)
    dims = cells.max(axis=0) + 1
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


def _uniform_sample(X: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of about ``n`` evenly spread points of ``X`` (one random point per voxel).

    The voxel size is found by bisection so that 0.9 n to n voxels are occupied.
    Unlike a plain random subset, the sample covers the cloud evenly: every point
    has a sample nearby, which is what lets a base's correspondents be found.
    """
    if len(X) <= n:
        return np.arange(len(X))
    pool = np.arange(len(X))
    if len(X) > 20 * n:  # voxelize a random subset: same spread, bounded cost
        pool = np.sort(rng.choice(len(X), 20 * n, replace=False))
    Y = X[pool]
    hi = float(np.linalg.norm(Y.max(axis=0) - Y.min(axis=0))) + 1e-12
    lo = 0.0
    for _ in range(30):  # stop once the count is within 10 % below n
        mid = 0.5 * (lo + hi)
        count = len(np.unique(_voxel_keys(Y, mid)))
        if count > n:
            lo = mid
        else:
            hi = mid
            if count >= 0.9 * n:
                break
    keys = _voxel_keys(Y, hi)
    perm = rng.permutation(len(Y))
    _, first = np.unique(keys[perm], return_index=True)
    return np.sort(pool[perm[first]])


def _nn_distances(X: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """(n,) float64 distance from each point of ``X`` to its nearest other point."""
    tree = tree if tree is not None else cKDTree(X)
    d, _ = tree.query(X, k=2)
    return d[:, 1]


def _median_spacing(X: np.ndarray) -> float:
    """Median distance from a point of ``X`` to its nearest other (distinct) point."""
    d = _nn_distances(X)
    positive = d[d > 0]
    return float(np.median(positive)) if len(positive) else 0.0


def _diameter(X: np.ndarray, rng: np.random.Generator) -> float:
    if len(X) > 1000:
        X = X[rng.choice(len(X), 1000, replace=False)]
    return float(pdist(X).max())


# ----------------------------------------------------------------------------- base


@dataclass(frozen=True)
class _Base:
    points: np.ndarray  # (4, 3): p1, p2 (first segment), p3, p4 (second segment)
    index: np.ndarray  # (4,) indices into the source sample
    d1: float
    d2: float
    r1: float
    r2: float
    cos: float  # cosine of the angle between p2 - p1 and p4 - p3
    h: float  # distance between the two intermediate points (non-coplanarity)


def _crossing(A, B, C, D):
    """Closest points of lines AB and CD: parameters s, u and their distance.

    All inputs broadcast to (..., 3); returns (...) arrays.
    """
    u, w, r = B - A, D - C, A - C
    a = np.einsum("...i,...i->...", u, u)
    b = np.einsum("...i,...i->...", u, w)
    c = np.einsum("...i,...i->...", w, w)
    d = np.einsum("...i,...i->...", u, r)
    e = np.einsum("...i,...i->...", w, r)
    den = a * c - b * b
    ok = den > 1e-12 * np.maximum(a * c, 1e-300)
    den = np.where(ok, den, 1.0)
    s = np.where(ok, (b * e - c * d) / den, -1.0)
    v = np.where(ok, (a * e - b * d) / den, -1.0)
    gap = np.linalg.norm(A + s[..., None] * u - (C + v[..., None] * w), axis=-1)
    return s, v, gap


def _pick_base(
    P: np.ndarray, width: float, plane_tol: float, rng: np.random.Generator
) -> _Base | None:
    """A wide, nearly coplanar 4-point base of ``P`` (all points within ``width``)."""
    i1 = int(rng.integers(len(P)))
    dist1 = np.linalg.norm(P - P[i1], axis=1)
    pool = np.flatnonzero((dist1 > 0) & (dist1 <= width))
    if len(pool) < 3:
        return None
    draws = pool[rng.integers(len(pool), size=(_TRIANGLE_DRAWS, 2))]
    draws = draws[draws[:, 0] != draws[:, 1]]
    a, b = P[draws[:, 0]] - P[i1], P[draws[:, 1]] - P[i1]
    area = np.linalg.norm(np.cross(a, b), axis=1)
    area[np.linalg.norm(a - b, axis=1) > width] = 0.0
    if len(area) == 0 or area.max() <= 0:
        return None
    i2, i3 = (int(i) for i in draws[np.argmax(area)])
    p1, p2, p3 = P[i1], P[i2], P[i3]
    cand = pool[
        (pool != i2)
        & (pool != i3)
        & (np.linalg.norm(P[pool] - p2, axis=1) <= width)
        & (np.linalg.norm(P[pool] - p3, axis=1) <= width)
    ]
    if len(cand) == 0:
        return None
    x = P[cand]
    # The three ways of splitting {p1, p2, p3, x} into two segments.
    layouts = (
        (p1, p2, p3, x, (i1, i2, i3, -1)),
        (p1, p3, p2, x, (i1, i3, i2, -1)),
        (p1, x, p2, p3, (i1, -1, i2, i3)),
    )
    best = None
    for A, B, C, D, order in layouts:
        s, v, gap = _crossing(A, B, C, D)
        valid = (
            (s >= _RATIO_MARGIN)
            & (s <= 1 - _RATIO_MARGIN)
            & (v >= _RATIO_MARGIN)
            & (v <= 1 - _RATIO_MARGIN)
            & (gap <= plane_tol)
        )
        if not valid.any():
            continue
        seg1 = np.broadcast_to(B - A, x.shape)
        seg2 = np.broadcast_to(D - C, x.shape)
        quad = np.where(valid, np.linalg.norm(np.cross(seg1, seg2), axis=1), -1.0)
        k = int(np.argmax(quad))
        if best is None or quad[k] > best[0]:
            best = (quad[k], k, order, s[k], v[k], gap[k])
    if best is None:
        return None
    _, k, order, s, v, gap = best
    index = np.array([int(cand[k]) if o < 0 else o for o in order])
    pts = P[index]
    seg1, seg2 = pts[1] - pts[0], pts[3] - pts[2]
    d1, d2 = float(np.linalg.norm(seg1)), float(np.linalg.norm(seg2))
    return _Base(pts, index, d1, d2, float(s), float(v), float(seg1 @ seg2 / (d1 * d2)), float(gap))


# ------------------------------------------------------------------ target pair index


class _PairIndex:
    """All target-sample pairs no longer than ``max_length``, sorted by length."""

    def __init__(self, Q: np.ndarray, max_length: float, normals: np.ndarray | None):
        pairs = cKDTree(Q).query_pairs(max_length, output_type="ndarray").astype(np.int64)
        length = np.linalg.norm(Q[pairs[:, 0]] - Q[pairs[:, 1]], axis=1)
        order = np.argsort(length, kind="stable")
        self.pairs = pairs[order]
        self.length = length[order]
        self.normal_angle = None
        if normals is not None:
            cos = np.einsum("ij,ij->i", normals[self.pairs[:, 0]], normals[self.pairs[:, 1]])
            self.normal_angle = np.arccos(np.clip(cos, -1.0, 1.0))

    def band(self, d: float, eps: float, normal_angle: float | None, max_angle: float | None):
        """Ordered pairs (both orientations) with length in [d - eps, d + eps]: (k, 2) int64."""
        # Zero-length pairs (duplicate points) never match: they have no direction.
        lo = np.searchsorted(self.length, max(d - eps, np.finfo(float).tiny), side="left")
        hi = np.searchsorted(self.length, d + eps, side="right")
        sel = self.pairs[lo:hi]
        if normal_angle is not None and self.normal_angle is not None and max_angle is not None:
            sel = sel[np.abs(self.normal_angle[lo:hi] - normal_angle) <= max_angle]
        return np.concatenate([sel, sel[:, ::-1]])


# ------------------------------------------------------------------- occupancy grid


class _BallGrid:
    """Boolean voxel grid: cells whose centre is within ``radius`` of a target point.

    Built by rasterizing a ball around every target point, so that "is there a
    target point within ``radius`` of x" costs one array lookup; the answer is
    exact up to a cell's diagonal (``0.58 radius``). Used for the quick
    LCP of the many raw candidates.
    """

    def __init__(self, Q: np.ndarray, radius: float, max_cells: int = 4_000_000):
        cell = radius / 3.0
        extent = Q.max(axis=0) - Q.min(axis=0) + 2 * radius
        if np.prod(np.ceil(extent / cell) + 3) > max_cells:
            cell = float(np.cbrt(np.prod(extent + 3 * cell) / max_cells)) * 1.05
        # A margin of radius + one cell keeps every rasterized cell in the grid.
        lo = Q.min(axis=0) - radius - cell
        extent = Q.max(axis=0) + radius + cell - lo
        self.origin, self.cell = lo, cell
        self.dims = np.ceil(extent / cell).astype(np.int64) + 1
        # Offsets (in cells) of the ball, measured between cell centres: a point
        # marks every cell whose centre is within ``radius`` of its own cell's centre.
        reach = math.ceil(radius / cell)
        offsets = np.stack(
            np.meshgrid(*[np.arange(-reach, reach + 1)] * 3, indexing="ij"), axis=-1
        ).reshape(-1, 3)
        offsets = offsets[np.sum(offsets**2, axis=1) * cell**2 <= radius**2]
        grid = np.zeros(int(np.prod(self.dims)), dtype=bool)
        home = np.unique(np.floor((Q - lo) / cell).astype(np.int64), axis=0)
        step = max(1, 2_000_000 // len(offsets))
        for start in range(0, len(home), step):  # bounded memory
            cells = (home[start : start + step, None, :] + offsets[None]).reshape(-1, 3)
            grid[self._flat(cells)] = True  # in range: the grid has a radius + cell margin
        self.grid = grid

    def _flat(self, cells: np.ndarray) -> np.ndarray:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def contains(self, X: np.ndarray) -> np.ndarray:
        """(...) bool for points ``X (..., 3)``: a target point is (about) within radius."""
        cells = np.floor((X - self.origin) / self.cell).astype(np.int64)
        inside = np.all((cells >= 0) & (cells < self.dims), axis=-1)
        out = np.zeros(X.shape[:-1], dtype=bool)
        out[inside] = self.grid[self._flat(cells[inside])]
        return out


# ------------------------------------------------------------------------ search step


def _congruent_sets(
    base: _Base,
    Q: np.ndarray,
    index: _PairIndex,
    spacing: float,
    base_normal_angles,
    max_normal_angle,
) -> tuple[np.ndarray, np.ndarray]:
    """Target 4-point sets congruent to the base.

    Returns ``(c, 4) int64`` indices into ``Q`` and ``(c,) float64``, the largest
    mismatch of the four cross distances (p1p3, p1p4, p2p3, p2p4) to the base's.
    """
    eps = _EPS_PAIR * spacing
    pairs1 = index.band(base.d1, eps, base_normal_angles[0], max_normal_angle)
    pairs2 = index.band(base.d2, eps, base_normal_angles[1], max_normal_angle)
    if len(pairs1) == 0 or len(pairs2) == 0:
        return np.empty((0, 4), dtype=np.int64), np.empty(0)
    seg1 = Q[pairs1[:, 1]] - Q[pairs1[:, 0]]
    seg2 = Q[pairs2[:, 1]] - Q[pairs2[:, 0]]
    e1 = Q[pairs1[:, 0]] + base.r1 * seg1
    e2 = Q[pairs2[:, 0]] + base.r2 * seg2
    match = cKDTree(e1).sparse_distance_matrix(
        cKDTree(e2), base.h + _EPS_MATCH * spacing, output_type="ndarray"
    )
    if len(match) == 0:
        return np.empty((0, 4), dtype=np.int64), np.empty(0)
    i = np.ascontiguousarray(match["i"], dtype=np.intp)
    j = np.ascontiguousarray(match["j"], dtype=np.intp)
    # Super4PCS's angle test: the two segments must cross at the base's angle
    # (within the angle the length tolerance allows), compared as cosines.
    seg1 /= np.linalg.norm(seg1, axis=1, keepdims=True)
    seg2 /= np.linalg.norm(seg2, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", seg1[i], seg2[j])
    theta = math.acos(max(-1.0, min(1.0, base.cos)))
    tol = eps / base.d1 + eps / base.d2
    keep = (cos >= math.cos(min(math.pi, theta + tol))) & (cos <= math.cos(max(0.0, theta - tol)))
    quads = np.concatenate([pairs1[i[keep]], pairs2[j[keep]]], axis=1)
    # The four other distances of the quadrilateral must match the base's too.
    err = np.zeros(len(quads))
    for a, b in ((0, 2), (1, 3), (0, 3), (1, 2)):
        ref = float(np.linalg.norm(base.points[a] - base.points[b]))
        miss = np.abs(np.linalg.norm(Q[quads[:, a]] - Q[quads[:, b]], axis=1) - ref)
        keep = miss <= _EPS_CROSS * spacing
        quads, err = quads[keep], np.maximum(err[keep], miss[keep])
    return quads, err


def _frame(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Orthonormal frames ``(..., 3, 3)`` (columns) of two segment directions.

    The first two axes are the bisectors of the unit directions, so both
    segments weigh equally; the third is their cross product (right-handed).
    """
    u = u / np.linalg.norm(u, axis=-1, keepdims=True)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    a, b = u + w, u - w
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b /= np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([a, b, np.cross(a, b)], axis=-1)


def _quad_motions(base: _Base, target_pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form rigid motions mapping the base onto each ``(c, 4, 3)`` target set.

    Rotation from the frames of the two segments' directions (no SVD: the raw motions
    are only as good as the sampling, and are refined later), translation matching the
    centroids. Always proper rotations.
    """
    fb = _frame(base.points[1] - base.points[0], base.points[3] - base.points[2])
    fc = _frame(target_pts[:, 1] - target_pts[:, 0], target_pts[:, 3] - target_pts[:, 2])
    R = np.matmul(fc, fb.T)
    t = target_pts.mean(axis=1) - base.points.mean(axis=0) @ R.transpose(0, 2, 1)
    return R, t


def _score_many(
    R: np.ndarray, t: np.ndarray, X: np.ndarray, tree: cKDTree, tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """LCP fraction and trimmed RMS of each of ``b`` motions on points ``X (n, 3)``."""
    Y = np.matmul(X, R.transpose(0, 2, 1)) + t[:, None, :]
    d, _ = tree.query(Y.reshape(-1, 3), distance_upper_bound=tol)
    d = d.reshape(len(R), len(X))
    inlier = np.isfinite(d)
    n_in = inlier.sum(axis=1)
    sq = np.where(inlier, d, 0.0) ** 2
    rms = np.where(n_in > 0, np.sqrt(sq.sum(axis=1) / np.maximum(n_in, 1)), np.inf)
    return n_in / len(X), rms


def _pca_normals(X: np.ndarray, k: int = 10) -> np.ndarray:
    """Unoriented unit normals ``(n, 3) float64``: least-variance axis of k neighbours."""
    k = min(k, len(X))
    _, j = cKDTree(X).query(X, k=k)
    nb = X[j] - X[j].mean(axis=1, keepdims=True)
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vectors[:, :, 0]


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors ``(b, 3)`` -> proper rotations ``(b, 3, 3)``."""
    theta = np.linalg.norm(w, axis=1)
    k = w / np.where(theta > 0, theta, 1.0)[:, None]
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], (1 - np.cos(theta))[:, None, None]
    return np.eye(3) + s * K + c * np.matmul(K, K)


def _project_rotation(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotation of each ``(b, 3, 3)`` matrix (removes rounding drift)."""
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(np.matmul(U, Vt)))
    d[d == 0] = 1.0
    U[:, :, 2] *= d[:, None]
    return np.matmul(U, Vt)


def _icp(
    R: np.ndarray,
    t: np.ndarray,
    X: np.ndarray,
    Q: np.ndarray,
    NQ: np.ndarray,
    tree: cKDTree,
    tolerances: np.ndarray,
    converged: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP of ``b`` motions at once, one tolerance per iteration.

    ``R (b, 3, 3)``, ``t (b, 3)``; ``X (n, 3)`` source points; ``Q (m, 3)`` target
    points with unoriented normals ``NQ (m, 3)`` and KD-tree ``tree``. Each
    iteration pairs every moved source point with its nearest target point within
    the tolerance and solves the linearized point-to-plane least squares (6 x 6 per
    motion, batched); the rotation update is an exact rotation (Rodrigues). Stops
    early once at the last tolerance and every update component (radians, and
    distance units) is below ``converged``.
    """
    R, t = R.copy(), t.copy()
    b = len(R)
    for tol in tolerances:
        Y = np.matmul(X, R.transpose(0, 2, 1)) + t[:, None, :]
        d, j = tree.query(Y.reshape(-1, 3), distance_upper_bound=tol)
        w = np.isfinite(d).reshape(b, len(X)).astype(np.float64)
        j = np.minimum(j, len(Q) - 1).reshape(b, len(X))
        enough = w.sum(axis=1) >= 6
        if not enough.any():
            break
        n = NQ[j]
        r = np.einsum("bki,bki->bk", Y - Q[j], n)
        J = np.concatenate([np.cross(Y, n), n], axis=2)
        A = np.einsum("bk,bki,bkj->bij", w, J, J)
        g = np.einsum("bk,bki,bk->bi", w, J, r)
        A += (1e-9 * np.trace(A, axis1=1, axis2=2) + 1e-12)[:, None, None] * np.eye(6)
        x = -np.linalg.solve(A, g[..., None])[..., 0]
        x[~enough] = 0.0
        dR = _rotvec_to_matrix(x[:, :3])
        R = np.matmul(dR, R)
        t = np.einsum("bij,bj->bi", dR, t) + x[:, 3:]
        if tol <= tolerances[-1] and np.abs(x).max() < converged:
            break
    return _project_rotation(R), t


# ------------------------------------------------------------------------------- api


def super4pcs(
    source: np.ndarray,
    target: np.ndarray,
    *,
    overlap: float = 0.7,
    delta: float | None = None,
    n_samples: int = 200,
    max_bases: int = 40,
    max_time: float | None = None,
    lcp_target: float | None = None,
    normals_source: np.ndarray | None = None,
    normals_target: np.ndarray | None = None,
    max_normal_angle: float | None = None,
    refine_iterations: int = 10,
    rng: np.random.Generator | int | None = None,
) -> Super4PCSResult:
    """Global rigid registration of ``source`` onto ``target`` with Super4PCS.

    Finds a proper rigid motion ``(R, t)`` such that ``source @ R.T + t`` overlaps
    ``target`` as much as possible, from any initial pose (no initial guess).

    Parameters
    ----------
    source : (n, 3) float64
        Points to move, n >= 4.
    target : (m, 3) float64
        Points to align to, m >= 4.
    overlap : float, default 0.7
        Estimated fraction in (0, 1] of the source that has a counterpart in the
        target. Bounds the base width (the four base points lie within ``overlap *
        diameter`` of each other, diameter of the source sample) and scales the
        default ``lcp_target``. Wide bases are discriminative; narrow ones are
        likelier to fall inside the overlap. On whitened 2,000-point PSB parts,
        0.7 recovered 100 % of full-overlap pairs and 97-98 % with 20 % of the
        target cut away (the paper's 0.25: 100 % and 94 %, at similar speed).
        Under-estimating makes the early stop likelier to accept a plausible
        wrong pose; over-estimating makes it rarer (slower, not less accurate).
    delta : float, optional
        LCP inlier distance, absolute, in the units of the point sets. Default:
        1.5 x the target's median nearest-neighbour distance, so that the LCP of
        a perfect alignment of a resampled copy is ~0.75-0.9 whatever the scale
        or density; for 2,000 points on a PCA-whitened segment (unit variance
        per axis) that is about 0.09-0.15. The paper's implementation used 0.002
        in whitened units, far below the spacing of such clouds: a ``delta`` below
        the point spacing makes LCP fractions small and noisy (but still
        comparable). ``delta`` sets the final score, the last ICP tolerance (not
        below the target spacing) and the early stop; the congruent-set search
        uses the spacing of the search samples instead (see the module notes).
    n_samples : int, default 200
        Points drawn (evenly) from each cloud for the base and congruent-set search,
        as Super4PCS suggests (~200; the paper's pipeline used 100, which is
        faster here and about as reliable on whitened parts).
    max_bases : int, default 40
        Bases searched at most.
    max_time : float, optional
        Seconds; no new base is started once this much time has passed since the
        call began (the final refinement still runs). With it the result depends
        on the machine's speed, not only on ``rng``.
    lcp_target : float, optional
        Early stop: once the best LCP (on 300 source points) reaches this and two
        more bases found no LCP better by 0.02, the search ends. Default
        ``0.95 * overlap * ideal``, where ``ideal`` is the fraction of target
        points with another target point within ``delta`` — what a perfect
        alignment of a resampled copy of the target scores. Set 1.0 to always
        search ``max_bases`` bases.
    normals_source : (n, 3) float64, optional
    normals_target : (m, 3) float64, optional
        Consistently oriented normals (need not be unit length). Used only with
        ``max_normal_angle``.
    max_normal_angle : float, optional
        Radians. A target pair is kept only if the angle between its two normals
        is within this of the angle between the corresponding base pair's normals
        (Super4PCS's normal filter). Needs both normal arrays.
    refine_iterations : int, default 10
        Point-to-plane ICP iterations applied to the two best candidates of each
        base before they are compared, and up to three times as many to the
        winner. 0 returns the raw motion of the best congruent set, as the
        original does (coarse: about the sample spacing).
    rng : numpy.random.Generator or int, optional
        Randomness of the sampling and base selection (a Generator, or an int
        seed >= 0); None means seed 0. The result is a deterministic function of the
        inputs and the generator's state unless ``max_time`` cuts the search.

    Returns
    -------
    Super4PCSResult
        ``R (3, 3)`` (det +1), ``t (3,)``, the LCP fraction and RMS at ``delta`` on
        the full source, bases tried, congruent sets found, seconds, the ``delta``
        used and whether the early stop ended the search.

    Raises
    ------
    segxfer.errors.ParameterError
        On malformed clouds (shape, fewer than 4 points, non-finite, all one point)
        or parameters out of range.

    Notes
    -----
    Cost per base is dominated by the congruent sets, whose number grows with
    ``n_samples`` (roughly as its 1.5 power) and with narrower bases (shorter
    segments fall where pair distances are dense). When no base can be formed
    (e.g. collinear clouds) or no congruent set is found, the identity is
    returned with its LCP, ``n_congruent = 0`` and a logged warning.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> source = rng.normal(size=(500, 3)) * [3.0, 2.0, 1.0]
    >>> R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    >>> result = super4pcs(source, source @ R.T + 1.0, rng=rng)
    >>> bool(np.allclose(result.R, R, atol=1e-6))
    True
    """
    start = time.perf_counter()
    P = _cloud("source", source)
    Q = _cloud("target", target)
    if not (0 < overlap <= 1):
        raise ParameterError(f"overlap must be in (0, 1], got {overlap!r}")
    if delta is not None and not (np.isfinite(delta) and delta > 0):
        raise ParameterError(f"delta must be a positive distance or None, got {delta!r}")
    if int(n_samples) != n_samples or n_samples < 4:
        raise ParameterError(f"n_samples must be an integer >= 4, got {n_samples!r}")
    if int(max_bases) != max_bases or max_bases < 1:
        raise ParameterError(f"max_bases must be an integer >= 1, got {max_bases!r}")
    if max_time is not None and not max_time > 0:
        raise ParameterError(f"max_time must be > 0 seconds or None, got {max_time!r}")
    if lcp_target is not None and not (0 < lcp_target <= 1):
        raise ParameterError(f"lcp_target must be in (0, 1] or None, got {lcp_target!r}")
    if int(refine_iterations) != refine_iterations or refine_iterations < 0:
        raise ParameterError(
            f"refine_iterations must be an integer >= 0, got {refine_iterations!r}"
        )
    use_normals = max_normal_angle is not None
    if use_normals:
        if normals_source is None or normals_target is None:
            raise ParameterError("max_normal_angle needs both normals_source and normals_target")
        if not (0 <= max_normal_angle <= math.pi):
            raise ParameterError(
                f"max_normal_angle must be in [0, pi] radians, got {max_normal_angle!r}"
            )
        NP = _normals("normals_source", normals_source, len(P))
        NQ = _normals("normals_target", normals_target, len(Q))
    n_samples, max_bases, refine_iterations = int(n_samples), int(max_bases), int(refine_iterations)
    rng = check_seed(0 if rng is None else rng, "rng")

    # Samples, scales and tolerances.
    ip = _uniform_sample(P, n_samples, rng)
    iq = _uniform_sample(Q, n_samples, rng)
    Ps, Qs = P[ip], Q[iq]
    tree_Q = cKDTree(Q)
    nn_target = _nn_distances(Q, tree_Q)
    spacing_target = float(np.median(nn_target[nn_target > 0])) if np.any(nn_target > 0) else 0.0
    diameter = _diameter(Ps, rng)
    if diameter <= 0 or _diameter(Qs, rng) <= 0:
        raise ParameterError("source and target must not be all one point")
    if delta is None:
        delta = _DELTA_SPACING * spacing_target if spacing_target > 0 else 1e-3 * diameter
        delta = max(delta, 1e-9 * max(diameter, 1e-300))
    delta = float(delta)
    spacing_search = max(_median_spacing(Ps), _median_spacing(Qs))
    eps = max(spacing_search, 1e-6 * diameter)
    width = overlap * diameter
    if lcp_target is None:
        # What a perfect alignment of a resampled copy would score at this delta:
        # the fraction of target points with another target point within delta.
        ideal = float(np.mean(nn_target <= delta))
        lcp_target = _TARGET_FACTOR * overlap * ideal
    check = P[rng.choice(len(P), min(_N_CHECK, len(P)), replace=False)]
    quick = check[: min(_N_QUICK, len(check))]
    final = P if len(P) <= _N_FINAL else P[rng.choice(len(P), _N_FINAL, replace=False)]
    # ICP tolerances shrink from the search tolerance to the LCP distance.
    tol_end = max(delta, spacing_target)
    icp_tols = np.geomspace(max(eps, tol_end), tol_end, refine_iterations)
    final_tols = np.concatenate([icp_tols, np.full(2 * refine_iterations, tol_end)])
    log.debug(
        "super4pcs: %d/%d points, samples %d/%d, diameter %.4g, width %.4g, eps %.4g, delta %.4g",
        len(P),
        len(Q),
        len(Ps),
        len(Qs),
        diameter,
        width,
        eps,
        delta,
    )

    index = _PairIndex(Qs, width + eps, NQ[iq] if use_normals else None)
    grid = _BallGrid(Q, eps)
    NQ_est = _pca_normals(Q) if refine_iterations else None
    best_R, best_t = np.eye(3), np.zeros(3)
    best_score = (-1.0, -np.inf)
    n_bases = n_congruent = 0
    stopped_early = False
    best_base = 0
    attempts = 0
    while n_bases < max_bases and attempts < _PICK_ATTEMPTS * max_bases:
        if max_time is not None and time.perf_counter() - start > max_time:
            break
        attempts += 1
        base = _pick_base(Ps, width, _PLANE_TOL * eps, rng)
        if base is None:
            continue
        n_bases += 1
        normal_angles = (None, None)
        if use_normals:
            nb = NP[ip[base.index]]
            normal_angles = (
                math.acos(max(-1.0, min(1.0, float(nb[0] @ nb[1])))),
                math.acos(max(-1.0, min(1.0, float(nb[2] @ nb[3])))),
            )
        quads, err = _congruent_sets(base, Qs, index, eps, normal_angles, max_normal_angle)
        n_congruent += len(quads)
        if len(quads) > _MAX_CANDIDATES:
            keep = np.argpartition(err, _MAX_CANDIDATES)[:_MAX_CANDIDATES]
            quads = quads[np.sort(keep)]
        log.debug("super4pcs: base %d: %d congruent sets", n_bases, len(quads))
        if len(quads) == 0:
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            R, t = _quad_motions(base, Qs[quads])
        # A target set whose two segments are parallel (or of zero length) has no frame.
        good = np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)
        if not good.all():
            quads, R, t = quads[good], R[good], t[good]
            if len(quads) == 0:
                continue
        # Stage 1: every candidate on a few source points, at the coarse tolerance of
        # the raw motions. Stage 2: the best, re-fitted by least squares (batched
        # Kabsch on their four points), on more points. Stage 3: the best few of
        # those refined by ICP and scored exactly at delta.
        moved = np.matmul(quick, R.transpose(0, 2, 1)) + t[:, None, :]
        frac = grid.contains(moved).mean(axis=1)
        top = np.argsort(-frac, kind="stable")[:_STAGE2_TOP]
        target_pts = Qs[quads[top]]
        R, t = kabsch_batch(np.broadcast_to(base.points, target_pts.shape), target_pts)
        moved = np.matmul(check, R.transpose(0, 2, 1)) + t[:, None, :]
        frac = grid.contains(moved).mean(axis=1)
        top = np.argsort(-frac, kind="stable")[:_REFINE_TOP]
        R, t = R[top], t[top]
        if refine_iterations:
            R, t = _icp(R, t, check, Q, NQ_est, tree_Q, icp_tols)
        frac, rms = _score_many(R, t, check, tree_Q, delta)
        k = int(np.lexsort((rms, -frac))[0])
        if (frac[k], -rms[k]) > best_score:
            if frac[k] > best_score[0] + _SIGNIFICANT:
                best_base = n_bases
            best_score, best_R, best_t = (float(frac[k]), -float(rms[k])), R[k], t[k]
            log.debug("super4pcs: base %d: lcp %.3f rms %.4g", n_bases, frac[k], rms[k])
        if best_score[0] >= lcp_target and n_bases - best_base >= _CONFIRM:
            stopped_early = True
            break

    R, t = best_R, best_t
    score = lcp_score(P @ R.T + t, tree_Q, delta)
    if best_score[0] < 0:
        log.warning("super4pcs: no congruent 4-point set found; returning the identity")
    elif refine_iterations:
        R2, t2 = _icp(
            R[None], t[None], final, Q, NQ_est, tree_Q, final_tols, converged=1e-4 * spacing_target
        )
        score2 = lcp_score(P @ R2[0].T + t2[0], tree_Q, delta)
        if score2[0] >= score[0] - _SIGNIFICANT / 2:  # keep the polish unless clearly worse
            R, t, score = R2[0], t2[0], score2
    seconds = time.perf_counter() - start
    log.debug(
        "super4pcs: %d bases, %d congruent sets, lcp %.3f, %.3f s",
        n_bases,
        n_congruent,
        score[0],
        seconds,
    )
    return Super4PCSResult(
        R=np.array(R),
        t=np.array(t),
        lcp=float(score[0]),
        rms=float(score[1]),
        n_bases_tried=n_bases,
        n_congruent=n_congruent,
        seconds=seconds,
        delta=delta,
        stopped_early=stopped_early,
    )
