"""Surface moments, principal frames and D2 shape descriptors (paper Section IV.B.1).

A D2 descriptor is the histogram of Euclidean distances between random pairs of
points drawn uniformly from a surface (Osada et al. 2002). Following Huang et al.
each segment gets three, one per scaling of its principal axes:

1. isotropic, so that the first eigenvalue becomes 1;
2. anisotropic, so that the first two eigenvalues become 1 (the third axis is
   scaled like the second, keeping its ratio to it);
3. anisotropic, so that all three eigenvalues become 1.

Each is sampled on the *rescaled* surface: the face areas, and so the sampling
density, are recomputed after scaling (the paper's own code sampled all three on
the unscaled mesh, which made them identical).

Eigenvalues are those of the area-weighted covariance of the surface, computed
exactly from per-triangle second moments rather than from samples.
"""

from __future__ import annotations

import numpy as np

from segxfer.errors import ParameterError

__all__ = [
    "N_SCALINGS",
    "PrincipalFrame",
    "d2_distance",
    "d2_distance_matrix",
    "d2_histograms",
    "principal_frame",
    "sample_surface",
    "scaling_factors",
    "triangle_moments",
]

N_SCALINGS = 3

#: Relative floor on eigenvalues, so flat segments can still be "scaled to one".
_EIGEN_FLOOR = 1e-12


def triangle_moments(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, ...]:
    """Area, first and second moments of each triangle under uniform density.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    area : (m,) float64
    first : (m, 3) float64
        ``area * centroid``.
    second : (m, 3, 3) float64
        ``area * E[p p^T]`` with ``E[p p^T] = (sum_i v_i v_i^T + 9 c c^T) / 12``.
    """
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centroid = tri.mean(axis=1)
    outer = np.einsum("mvi,mvj->mij", tri, tri) + 9.0 * np.einsum("mi,mj->mij", centroid, centroid)
    return area, area[:, None] * centroid, area[:, None, None] * outer / 12.0


class PrincipalFrame:
    """Centroid, eigenvalues (descending) and axes of a surface's covariance.

    Attributes
    ----------
    centroid : (3,) float64
    eigenvalues : (3,) float64
        Variances along the principal axes, largest first.
    axes : (3, 3) float64
        Columns are the unit principal axes, a right-handed frame.
    """

    __slots__ = ("axes", "centroid", "eigenvalues")

    def __init__(self, centroid: np.ndarray, eigenvalues: np.ndarray, axes: np.ndarray):
        self.centroid = centroid
        self.eigenvalues = eigenvalues
        self.axes = axes


def principal_frame(area: float, first: np.ndarray, second: np.ndarray) -> PrincipalFrame:
    """Principal frame from summed moments (see :func:`triangle_moments`).

    Parameters
    ----------
    area : float
        Total area (> 0).
    first : (3,) float64
        Summed first moments.
    second : (3, 3) float64
        Summed second moments.
    """
    centroid = first / area
    cov = second / area - np.outer(centroid, centroid)
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    order = np.argsort(values)[::-1]
    values = np.maximum(values[order], 0.0)
    return PrincipalFrame(centroid, values, canonical_axes(vectors[:, order]))


def canonical_axes(vectors: np.ndarray) -> np.ndarray:
    """Principal axes with the sign fixed, whatever sign the eigensolver returned.

    An eigenvector is defined up to sign, and LAPACK builds differ in the sign
    they return.  The first two axes are turned so that their component of
    largest magnitude is positive (the first of those within a relative 1e-9 of
    it, so a diagonal axis does not flip with rounding; cf. scikit-learn's
    ``svd_flip``); the third is their cross product, so the frame is right-handed.

    Parameters
    ----------
    vectors : (3, 3) float64
        Orthonormal columns, the principal axes in order.

    Returns
    -------
    axes : (3, 3) float64
        A new array.
    """
    axes = np.array(vectors, dtype=np.float64)
    for k in range(2):
        column = axes[:, k]
        size = np.abs(column)
        # the first component within rounding of the largest: a 45-degree axis has two
        # equal ones, and which is larger by 1e-16 must not decide the sign
        lead = int(np.flatnonzero(size >= size.max() * (1.0 - 1e-9))[0])
        if column[lead] < 0:
            axes[:, k] = -column
    axes[:, 2] = np.cross(axes[:, 0], axes[:, 1])
    return axes


def scaling_factors(eigenvalues: np.ndarray) -> np.ndarray:
    """Per-axis scale factors of the three D2 scalings.

    Parameters
    ----------
    eigenvalues : (3,) float64
        Descending variances.

    Returns
    -------
    factors : (3, 3) float64
        ``factors[s, a]`` multiplies principal coordinate ``a`` in scaling ``s``.
    """
    lam = np.maximum(eigenvalues, _EIGEN_FLOOR * max(float(eigenvalues[0]), np.finfo(float).tiny))
    inv = 1.0 / np.sqrt(lam)
    return np.array(
        [
            [inv[0], inv[0], inv[0]],
            [inv[0], inv[1], inv[1]],
            [inv[0], inv[1], inv[2]],
        ]
    )


def sample_surface(triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Points drawn uniformly (area-weighted) from a set of triangles.

    Parameters
    ----------
    triangles : (m, 3, 3) float64
    n : int
    rng : numpy.random.Generator

    Returns
    -------
    points : (n, 3) float64
    """
    origin = triangles[:, 0]
    e1, e2 = triangles[:, 1] - origin, triangles[:, 2] - origin
    area = np.linalg.norm(np.cross(e1, e2), axis=1)
    return _sample_triangles(origin, e1, e2, area, n, rng)


def _sample_triangles(
    origin: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    weight: np.ndarray,
    n: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """``n`` points uniform on triangles ``origin + u e1 + v e2``, triangles drawn by ``weight``.

    The triangle of each draw is searched for in order of the draws (a sorted
    search is several times faster than one of random keys, and each key's result
    is the same either way).
    """
    cdf = np.cumsum(weight)
    keys = rng.random(n) * cdf[-1]
    order = np.argsort(keys)
    pick = np.empty(n, dtype=np.intp)
    pick[order] = np.searchsorted(cdf, keys[order], side="right")
    np.minimum(pick, len(origin) - 1, out=pick)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip] = 1.0 - u[flip]
    v[flip] = 1.0 - v[flip]
    points = np.take(origin, pick, axis=0)
    points += u[:, None] * np.take(e1, pick, axis=0)
    points += v[:, None] * np.take(e2, pick, axis=0)
    return points


def d2_histograms(
    triangles: np.ndarray,
    frame: PrincipalFrame,
    rng: np.random.Generator,
    n_samples: int = 10_000,
    n_bins: int = 128,
    max_distance: float = 6.0,
) -> np.ndarray:
    """The three normalized D2 histograms of a surface.

    Parameters
    ----------
    triangles : (m, 3, 3) float64
        The segment's triangles.
    frame : PrincipalFrame
        Its principal frame.
    rng : numpy.random.Generator
    n_samples : int
        Point pairs per histogram (paper: 10,000).
    n_bins : int
        Histogram bins (paper: 128).
    max_distance : float
        Upper edge of the last bin in scaled units (unit variance along a scaled
        axis); longer distances count in the last bin.

    Returns
    -------
    hist : (3, n_bins) float64
        One histogram per scaling, each summing to 1.
    """
    if n_samples < 1 or n_bins < 1 or max_distance <= 0:
        raise ParameterError(
            f"D2 needs n_samples >= 1, n_bins >= 1 and max_distance > 0; got "
            f"{n_samples}, {n_bins}, {max_distance}"
        )
    local = (triangles - frame.centroid) @ frame.axes
    origin = local[:, 0]
    e1, e2 = local[:, 1] - origin, local[:, 2] - origin
    cross = np.cross(e1, e2)
    hist = np.empty((N_SCALINGS, n_bins))
    for s, f in enumerate(scaling_factors(frame.eigenvalues)):
        # Areas of the rescaled triangles: diag(f) maps the cross product by its cofactors.
        area = np.linalg.norm(cross * np.array([f[1] * f[2], f[0] * f[2], f[0] * f[1]]), axis=1)
        points = _sample_triangles(origin, e1, e2, area, 2 * n_samples, rng) * f
        dist = np.linalg.norm(points[:n_samples] - points[n_samples:], axis=1)
        bins = np.minimum((dist * (n_bins / max_distance)).astype(np.int64), n_bins - 1)
        hist[s] = np.bincount(bins, minlength=n_bins) / n_samples
    return hist


def d2_distance_matrix(
    hist_a: np.ndarray,
    eig_a: np.ndarray,
    hist_b: np.ndarray,
    eig_b: np.ndarray,
    lam: float = 0.1,
) -> np.ndarray:
    """Shape distance of Section IV.B.1 between every pair of segments, as printed::

        d(S, S') = (min_i ||d_i(S) - d_i(S')||^2 + lam * ||Lambda(S) - Lambda(S')||^2) ** 0.5

    Parameters
    ----------
    hist_a : (na, 3, b) float64
        D2 histograms of the first set.
    eig_a : (na, 3) float64
        Principal eigenvalues (unscaled) of the first set.
    hist_b : (nb, 3, b) float64
    eig_b : (nb, 3) float64
    lam : float
        Weight of the eigenvalue term (paper: 0.1).

    Returns
    -------
    d : (na, nb) float64
    """
    # Same arithmetic as sqrt(min_i sq_i + lam * eig), in place: two (na, nb) arrays
    # live at a time, not five.
    closest = _squared_distances(hist_a[:, 0], hist_b[:, 0])
    for i in range(1, hist_a.shape[1]):
        np.minimum(closest, _squared_distances(hist_a[:, i], hist_b[:, i]), out=closest)
    eig = _squared_distances(eig_a, eig_b)
    eig *= lam
    closest += eig
    return np.sqrt(closest, out=closest)


#: Squared distances below this share of ``||a||^2 + ||b||^2`` are recomputed directly.
_CANCELLATION = 1e-9


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``||a_i - b_j||^2`` for every pair of rows, never negative, exactly 0 for equal rows.

    Expanded as ``|a|^2 + |b|^2 - 2 a.b`` (one matrix product), which loses
    everything to cancellation for nearly equal rows: there, pairs whose result
    is below ``_CANCELLATION`` times ``|a|^2 + |b|^2`` are recomputed from the
    differences, so a segment's distance to an identical one is 0, not 1e-9, on
    every BLAS.

    Parameters
    ----------
    a : (na, d) float64
    b : (nb, d) float64

    Returns
    -------
    sq : (na, nb) float64
    """
    norm_a = (a**2).sum(1)[:, None]
    norm_b = (b**2).sum(1)[None, :]
    # sq = (|a|^2 + |b|^2) - 2 a.b and the test sq <= c (|a|^2 + |b|^2), in place.
    scale = norm_a + norm_b
    sq = a @ b.T
    sq *= 2.0
    np.subtract(scale, sq, out=sq)
    scale *= _CANCELLATION
    rows, cols = np.nonzero(sq <= scale)
    del scale
    if len(rows):
        sq[rows, cols] = ((a[rows] - b[cols]) ** 2).sum(1)
    return np.maximum(sq, 0.0, out=sq)


def d2_distance(
    hist_a: np.ndarray, eig_a: np.ndarray, hist_b: np.ndarray, eig_b: np.ndarray, lam: float = 0.1
) -> float:
    """Distance between two segments; ``hist`` (3, b) float64, ``eig`` (3,) float64."""
    return float(
        d2_distance_matrix(hist_a[None], eig_a[None], hist_b[None], eig_b[None], lam)[0, 0]
    )
