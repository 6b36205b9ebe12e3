"""Segment candidates of one mesh (paper Section IV.A).

1. Hierarchical clustering (Eqs. 2-4) of the faces down to ``k`` segments.
2. One pass of fuzzy-cut refinement (Eqs. 5-6) over every boundary.
3. Hierarchical clustering of the refined segments from ``k`` down to 2,
   recording each merged segment: with the ``k`` refined segments that makes
   ``2k - 2`` candidates, a laminar family (any two are disjoint or nested).

Each candidate gets its area, perimeter, cut cost (Eq. 2), principal frame and
its three D2 descriptors.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from segxfer.d2 import PrincipalFrame, d2_histograms, principal_frame, triangle_moments
from segxfer.dual_graph import DualGraph
from segxfer.errors import ParameterError
from segxfer.fuzzy_cuts import refine_boundaries, segment_adjacency
from segxfer.hierarchical import agglomerate

__all__ = [
    "Candidates",
    "UnionStatistics",
    "base_sums",
    "describe_segments",
    "generate_candidates",
    "union_d2",
    "union_statistics",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class Candidates:
    """The candidate segments of one mesh.

    Candidates are unions of the ``k`` refined segments ("base" segments), so
    every statistic of any union is computed from per-base sums kept here.

    Attributes
    ----------
    initial_labels : (m,) int64
        Hierarchical clustering into ``k`` segments, before refinement.
    base_labels : (m,) int64
        The ``k`` refined segments, ``0..k-1``.
    membership : (c, k) bool
        ``membership[i, b]``: candidate ``i`` contains refined segment ``b``.
        Rows ``0..k-1`` are the refined segments themselves, then one per merge.
    base_cost, base_length : (k, k) float64
        Cut cost and length of the boundary between each pair of base segments.
    base_area : (k,) float64
    base_first : (k, 3) float64
    base_second : (k, 3, 3) float64
        Summed surface moments of each base segment (see
        :func:`segxfer.d2.triangle_moments`).
    area, perimeter, cut_cost : (c,) float64
        Surface area, boundary length and Eq. 2 cut cost of each candidate.
    centroids : (c, 3) float64
    eigenvalues : (c, 3) float64
        Principal variances of each candidate's surface, descending.
    axes : (c, 3, 3) float64
        Principal axes (columns) of each candidate.
    d2 : (c, 3, n_bins) float64
        The three normalized D2 histograms of each candidate.
    mesh_area : float
    """

    initial_labels: np.ndarray
    base_labels: np.ndarray
    membership: np.ndarray
    base_cost: np.ndarray
    base_length: np.ndarray
    base_area: np.ndarray
    base_first: np.ndarray
    base_second: np.ndarray
    area: np.ndarray
    perimeter: np.ndarray
    cut_cost: np.ndarray
    centroids: np.ndarray
    eigenvalues: np.ndarray
    axes: np.ndarray
    d2: np.ndarray
    mesh_area: float

    def __len__(self) -> int:
        return len(self.membership)

    @property
    def n_base(self) -> int:
        return self.membership.shape[1]

    def face_mask(self, i: int) -> np.ndarray:
        """(m,) bool: the faces of candidate ``i``."""
        return self.membership[i][self.base_labels]

    def face_membership(self) -> np.ndarray:
        """(m, c) bool: which candidates each face belongs to."""
        return self.membership.T[self.base_labels]

    def union_statistics(self, groups: np.ndarray) -> UnionStatistics:
        """Area, perimeter, cut cost and principal frames of unions of base segments.

        Parameters
        ----------
        groups : (g, k) bool
            Each row a union of base segments.
        """
        return union_statistics(
            groups,
            self.base_cost,
            self.base_length,
            self.base_area,
            self.base_first,
            self.base_second,
        )


@dataclass(frozen=True)
class UnionStatistics:
    """Statistics of unions of base segments; every array has one row per union.

    Attributes
    ----------
    area, perimeter, cut_cost : (g,) float64
    centroids : (g, 3) float64
    eigenvalues : (g, 3) float64
    axes : (g, 3, 3) float64
    """

    area: np.ndarray
    perimeter: np.ndarray
    cut_cost: np.ndarray
    centroids: np.ndarray
    eigenvalues: np.ndarray
    axes: np.ndarray


def union_statistics(
    groups: np.ndarray,
    base_cost: np.ndarray,
    base_length: np.ndarray,
    base_area: np.ndarray,
    base_first: np.ndarray,
    base_second: np.ndarray,
) -> UnionStatistics:
    """Statistics of unions of base segments from per-base sums (Eq. 2 for the cut).

    Parameters
    ----------
    groups : (g, k) bool
    base_cost, base_length : (k, k) float64
    base_area : (k,) float64
    base_first : (k, 3) float64
    base_second : (k, 3, 3) float64
    """
    inside = np.asarray(groups, dtype=np.float64)
    outside = 1.0 - inside
    cut_cost = np.einsum("ca,ab,cb->c", inside, base_cost, outside)
    perimeter = np.einsum("ca,ab,cb->c", inside, base_length, outside)
    area = inside @ base_area
    first = inside @ base_first
    second = np.einsum("ca,aij->cij", inside, base_second)
    n = len(inside)
    centroids, eigenvalues, axes = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3, 3))
    for c in range(n):
        frame = principal_frame(area[c], first[c], second[c])
        centroids[c], eigenvalues[c], axes[c] = frame.centroid, frame.eigenvalues, frame.axes
    return UnionStatistics(area, perimeter, cut_cost, centroids, eigenvalues, axes)


def _merge_candidates(
    seg_area: np.ndarray, seg_pairs: np.ndarray, shared: np.ndarray, backend: str = "auto"
) -> np.ndarray:
    """Membership rows of the refined segments and of every merge from k down to 2."""
    k = len(seg_area)
    member = np.eye(k, dtype=bool)
    rows = [member[i].copy() for i in range(k)]
    if k > 2:
        merges = agglomerate(seg_area, seg_pairs, shared, 2, backend=backend).merges
        for i, j in merges.tolist():
            member[i] |= member[j]
            rows.append(member[i].copy())
    return np.array(rows, dtype=bool).reshape(-1, k)


def _pair_matrix(k: int, seg_pairs: np.ndarray, totals: np.ndarray) -> np.ndarray:
    mat = np.zeros((k, k))
    mat[seg_pairs[:, 0], seg_pairs[:, 1]] = totals
    mat[seg_pairs[:, 1], seg_pairs[:, 0]] = totals
    return mat


def union_d2(
    vertices: np.ndarray,
    faces: np.ndarray,
    base_labels: np.ndarray,
    groups: np.ndarray,
    stats: UnionStatistics,
    rng: np.random.Generator,
    n_samples: int = 10_000,
    n_bins: int = 128,
    max_distance: float = 6.0,
) -> np.ndarray:
    """D2 histograms of unions of base segments.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    base_labels : (m,) int64
    groups : (g, k) bool
    stats : UnionStatistics
        Of the same groups (for their principal frames).
    rng : numpy.random.Generator

    Returns
    -------
    d2 : (g, 3, n_bins) float64
    """
    triangles = vertices[faces]
    out = np.empty((len(groups), 3, n_bins))
    for c, row in enumerate(groups):
        frame = PrincipalFrame(stats.centroids[c], stats.eigenvalues[c], stats.axes[c])
        out[c] = d2_histograms(
            triangles[row[base_labels]], frame, rng, n_samples, n_bins, max_distance
        )
    return out


def base_sums(graph: DualGraph, labels: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-segment sums from which any union's statistics follow.

    Parameters
    ----------
    graph : DualGraph
    labels : (m,) int64
        Segments ``0..k-1``.

    Returns
    -------
    cost, length : (k, k) float64
        Boundary cut cost and length between each pair of segments.
    area : (k,) float64
    first : (k, 3) float64
    second : (k, 3, 3) float64
        Summed surface moments (see :func:`segxfer.d2.triangle_moments`).
    """
    k = int(labels.max()) + 1
    m = graph.n_faces
    seg_pairs, shared_cost = segment_adjacency(graph.pairs, labels, graph.cost)
    _, shared_length = segment_adjacency(graph.pairs, labels, graph.lengths)
    f_area, f_first, f_second = triangle_moments(graph.vertices, graph.faces)
    area = np.bincount(labels, weights=f_area, minlength=k)
    first = np.stack(
        [np.bincount(labels, weights=f_first[:, i], minlength=k) for i in range(3)], axis=1
    )
    flat = f_second.reshape(m, 9)
    second = np.stack(
        [np.bincount(labels, weights=flat[:, i], minlength=k) for i in range(9)], axis=1
    ).reshape(k, 3, 3)
    return (
        _pair_matrix(k, seg_pairs, shared_cost),
        _pair_matrix(k, seg_pairs, shared_length),
        area,
        first,
        second,
    )


def describe_segments(
    graph: DualGraph,
    labels: np.ndarray,
    rng: np.random.Generator,
    d2_samples: int = 10_000,
    d2_bins: int = 128,
    d2_max_distance: float = 6.0,
) -> tuple[UnionStatistics, np.ndarray]:
    """Statistics and D2 descriptors of the segments of a given labelling.

    For segmentations made elsewhere (a ``.seg`` file, a person's labels), so
    their segments can be clustered or classified like segxfer's own.

    Parameters
    ----------
    graph : DualGraph
    labels : (m,) int64
        Segment of each face, ``0..k-1``.
    rng : numpy.random.Generator

    Returns
    -------
    stats : UnionStatistics
        One row per segment.
    d2 : (k, 3, d2_bins) float64
    """
    labels = np.asarray(labels, dtype=np.int64)
    if labels.shape != (graph.n_faces,) or labels.min() < 0:
        raise ParameterError(
            f"labels must be {graph.n_faces} non-negative segment ids, got shape {labels.shape}"
        )
    k = int(labels.max()) + 1
    groups = np.eye(k, dtype=bool)
    stats = union_statistics(groups, *base_sums(graph, labels))
    d2 = union_d2(
        graph.vertices,
        graph.faces,
        labels,
        groups,
        stats,
        rng,
        d2_samples,
        d2_bins,
        d2_max_distance,
    )
    return stats, d2


def generate_candidates(
    graph: DualGraph,
    rng: np.random.Generator,
    k: int = 10,
    beta: float = 0.25,
    d2_samples: int = 10_000,
    d2_bins: int = 128,
    d2_max_distance: float = 6.0,
    backend: Literal["auto", "compiled", "python"] = "auto",
) -> Candidates:
    """Candidates of one mesh (``2k - 2`` of them when the mesh has at least ``k`` faces).

    Parameters
    ----------
    graph : DualGraph
        The mesh's dual graph with Eq. 1 costs (``alpha`` is fixed there).
    rng : numpy.random.Generator
        Drives the D2 sampling only; everything else is deterministic.
    k : int
        Segments after hierarchical clustering (paper: 10).
    beta : float
        Fuzzy-region fraction (paper: 0.25); 0 skips refinement.
    d2_samples, d2_bins, d2_max_distance
        D2 descriptor parameters, see :func:`segxfer.d2.d2_histograms`.
    backend : {"auto", "compiled", "python"}
        Merge loop of both clusterings, see :func:`segxfer.hierarchical.agglomerate`
        (the same candidates from each).
    """
    if k < 2:
        raise ParameterError(f"k must be >= 2, got {k}")
    m = graph.n_faces
    k_eff = min(k, m)
    initial = agglomerate(graph.face_areas, graph.pairs, graph.cost, k_eff, backend=backend).labels
    base = refine_boundaries(graph, initial, beta) if beta > 0 else initial
    n_base = int(base.max()) + 1

    seg_area = np.bincount(base, weights=graph.face_areas, minlength=n_base)
    seg_pairs, shared_cost = segment_adjacency(graph.pairs, base, graph.cost)
    membership = _merge_candidates(seg_area, seg_pairs, shared_cost, backend)
    base_cost, base_length, base_area, base_first, base_second = base_sums(graph, base)
    stats = union_statistics(membership, base_cost, base_length, base_area, base_first, base_second)
    d2 = union_d2(
        graph.vertices,
        graph.faces,
        base,
        membership,
        stats,
        rng,
        d2_samples,
        d2_bins,
        d2_max_distance,
    )
    log.debug("%d faces -> %d refined segments, %d candidates", m, n_base, len(membership))
    return Candidates(
        initial_labels=initial,
        base_labels=base,
        membership=membership,
        base_cost=base_cost,
        base_length=base_length,
        base_area=base_area,
        base_first=base_first,
        base_second=base_second,
        area=stats.area,
        perimeter=stats.perimeter,
        cut_cost=stats.cut_cost,
        centroids=stats.centroids,
        eigenvalues=stats.eigenvalues,
        axes=stats.axes,
        d2=d2,
        mesh_area=float(graph.face_areas.sum()),
    )
