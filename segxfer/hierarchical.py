"""Greedy hierarchical clustering of a graph by area-normalized cut cost (Eqs. 2-4).

Starting from the given nodes (faces of a mesh, or segments), the pair of
adjacent clusters whose merge saves the most area-normalized cut cost,

    c_bar(S_i) + c_bar(S_j) - c_bar(S_i u S_j),   c_bar(S) = c(S) / A(S),

is merged until ``n_segments`` clusters remain. The cut cost of a merged cluster
is ``c_i + c_j - 2 c_ij`` with ``c_ij`` the cost of their shared boundary, so
nothing but per-cluster scalars and neighbour maps is ever updated: each merge
folds the smaller neighbour map into the larger one and pushes the new pair
priorities onto a max-heap whose stale entries are skipped lazily (a version
counter per cluster). Face sets are never copied; membership is a union-find
parent array resolved once at the end. The whole run is O(n log n).

The merge loop runs compiled (``segxfer._agglomerate``, C, built with the
package when a compiler is present) or in pure Python (the reference); both give
the same merges in the same order with bit-identical savings, ties included
(the heap orders ``(-saving, i, j, version_i, version_j)`` like Python tuples).
``backend="auto"`` takes the compiled loop when it is importable and logs once
when it is not.
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from segxfer.errors import ParameterError

try:
    from segxfer import _agglomerate
except ImportError:  # built optionally: no compiler at install time
    _agglomerate = None

__all__ = [
    "BACKENDS",
    "Agglomeration",
    "agglomerate",
    "compiled_available",
    "initial_cut_costs",
    "merge_saving",
]

log = logging.getLogger(__name__)

#: Values of ``agglomerate(backend=...)``.
BACKENDS = ("auto", "compiled", "python")

_fallback_logged = False


def compiled_available() -> bool:
    """Whether the compiled merge loop (``segxfer._agglomerate``) was built and imports."""
    return _agglomerate is not None


def merge_saving(c_i: float, a_i: float, c_j: float, a_j: float, c_ij: float) -> float:
    """Eq. 4 objective for merging clusters ``i`` and ``j`` (larger is better)."""
    return c_i / a_i + c_j / a_j - (c_i + c_j - 2.0 * c_ij) / (a_i + a_j)


def initial_cut_costs(n_nodes: int, pairs: np.ndarray, shared: np.ndarray) -> np.ndarray:
    """Eq. 2 for singleton clusters: the sum of a node's incident edge costs.

    Parameters
    ----------
    n_nodes : int
    pairs : (e, 2) int64
    shared : (e,) float64
        Cost of each edge.

    Returns
    -------
    cut : (n_nodes,) float64
    """
    cut = np.bincount(pairs[:, 0], weights=shared, minlength=n_nodes)
    cut += np.bincount(pairs[:, 1], weights=shared, minlength=n_nodes)
    return cut


@dataclass(frozen=True)
class Agglomeration:
    """Result of :func:`agglomerate`.

    Attributes
    ----------
    labels : (n_nodes,) int64
        Final cluster of each node, numbered ``0..n_clusters-1`` in order of each
        cluster's smallest node.
    merges : (n_nodes - n_clusters, 2) int64
        The merges in order, as node ids representing the two clusters: after
        merge ``t``, the cluster represented by ``merges[t, 0]`` holds both.
    savings : (n_nodes - n_clusters,) float64
        The Eq. 4 value of each merge.
    """

    labels: np.ndarray
    merges: np.ndarray
    savings: np.ndarray

    @property
    def n_clusters(self) -> int:
        return int(self.labels.max()) + 1 if len(self.labels) else 0


def _resolve_roots(parent: np.ndarray) -> np.ndarray:
    """Union-find roots of every node by vectorized pointer jumping."""
    root = parent.copy()
    while True:
        nxt = root[root]
        if np.array_equal(nxt, root):
            return root
        root = nxt


def _merge_loop_python(
    area: list[float],
    cost: list[float],
    pairs: np.ndarray,
    shared: np.ndarray,
    n_segments: int,
) -> tuple[np.ndarray, list[tuple[int, int]], list[float]]:
    """The reference merge loop (Eq. 4 on a lazy max-heap); returns (parent, merges, savings).

    ``area`` and ``cost`` (one float per node) are updated in place.
    """
    n = len(area)
    neighbours: list[dict[int, float]] = [dict() for _ in range(n)]
    for (i, j), w in zip(pairs.tolist(), shared.tolist(), strict=True):
        if i == j:
            continue
        neighbours[i][j] = neighbours[i].get(j, 0.0) + w
        neighbours[j][i] = neighbours[j].get(i, 0.0) + w
    version = [0] * n
    alive = [True] * n

    heap: list[tuple[float, int, int, int, int]] = []
    for i in range(n):
        ci, ai = cost[i], area[i]
        for j, w in neighbours[i].items():
            if j > i:
                saving = ci / ai + cost[j] / area[j] - (ci + cost[j] - 2.0 * w) / (ai + area[j])
                heap.append((-saving, i, j, 0, 0))
    heapq.heapify(heap)

    parent = np.arange(n, dtype=np.int64)
    merges: list[tuple[int, int]] = []
    savings: list[float] = []
    n_clusters = n
    push, pop = heapq.heappush, heapq.heappop
    while n_clusters > n_segments and heap:
        neg, i, j, vi, vj = pop(heap)
        if not (alive[i] and alive[j]) or version[i] != vi or version[j] != vj:
            continue
        # Keep the cluster with the larger neighbour map; fold the other into it.
        if len(neighbours[i]) < len(neighbours[j]):
            i, j = j, i
        nbr_i, nbr_j = neighbours[i], neighbours[j]
        c_ij = nbr_i.pop(j)
        del nbr_j[i]
        for t, w in nbr_j.items():
            nbr_t = neighbours[t]
            del nbr_t[j]
            total = nbr_i.get(t, 0.0) + w
            nbr_i[t] = total
            nbr_t[i] = total
        neighbours[j] = {}
        alive[j] = False
        cost[i] = cost[i] + cost[j] - 2.0 * c_ij
        area[i] = area[i] + area[j]
        version[i] += 1
        parent[j] = i
        merges.append((i, j))
        savings.append(-neg)
        n_clusters -= 1
        ci, ai, vi = cost[i], area[i], version[i]
        for t, w in nbr_i.items():
            saving = ci / ai + cost[t] / area[t] - (ci + cost[t] - 2.0 * w) / (ai + area[t])
            if i < t:
                push(heap, (-saving, i, t, vi, version[t]))
            else:
                push(heap, (-saving, t, i, version[t], vi))
    return parent, merges, savings


def _merge_loop_compiled(
    area: np.ndarray,
    cost: np.ndarray,
    pairs: np.ndarray,
    shared: np.ndarray,
    n_segments: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The same loop in C; ``None`` where it does not apply (the reference is used).

    That is when an input or a saving is not finite (Python's tuple order on NaN is
    not a total order, so C could not reproduce it), a node id is outside
    ``0..n-1`` (Python would wrap a negative one around) or the lengths disagree.
    """
    n = len(area)
    if len(cost) != n or len(shared) != len(pairs):
        return None  # the reference raises its own error
    if n >= 2**31 - 1:
        return None  # the C heap stores node ids in 32 bits
    if len(pairs) and (pairs.min() < 0 or pairs.max() >= n):
        return None
    if not (np.isfinite(area).all() and np.isfinite(cost).all() and np.isfinite(shared).all()):
        return None
    parent = np.empty(n, dtype=np.int64)
    merges = np.empty((max(n - 1, 0), 2), dtype=np.int64)
    savings = np.empty(max(n - 1, 0), dtype=np.float64)
    n_merges = _agglomerate.merge_loop(
        area.copy(),
        cost.copy(),
        np.ascontiguousarray(pairs),
        np.ascontiguousarray(shared),
        int(n_segments),
        parent,
        merges,
        savings,
    )
    if n_merges < 0:
        return None
    return parent, merges[:n_merges], savings[:n_merges]


def _use_compiled(backend: str) -> bool:
    global _fallback_logged
    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "python":
        return False
    if _agglomerate is not None:
        return True
    if backend == "compiled":
        raise ParameterError(
            "backend='compiled': segxfer._agglomerate is not built (no C compiler when "
            "segxfer was installed); reinstall with one, or use backend='auto'"
        )
    if not _fallback_logged:
        _fallback_logged = True
        log.info(
            "segxfer._agglomerate is not built: hierarchical clustering uses the "
            "pure-Python merge loop (the same result, several times slower)"
        )
    return False


def agglomerate(
    areas: np.ndarray,
    pairs: np.ndarray,
    shared: np.ndarray,
    n_segments: int,
    cut: np.ndarray | None = None,
    backend: Literal["auto", "compiled", "python"] = "auto",
) -> Agglomeration:
    """Merge adjacent clusters greedily by Eq. 4 until ``n_segments`` remain.

    Parameters
    ----------
    areas : (n,) float64
        Area of each node (must be positive).
    pairs : (e, 2) int64
        Adjacent node pairs, each undirected pair at most once.
    shared : (e,) float64
        Cut cost of the boundary between each pair (Eq. 1 summed over the edges).
    n_segments : int
        Number of clusters to stop at (clamped to at least the number of
        connected components of the graph).
    cut : (n,) float64, optional
        Cut cost of each node (Eq. 2); defaults to the sum of its incident
        ``shared`` costs, which is right when the nodes are faces or when the
        pairs list every boundary of a segmentation.
    backend : {"auto", "compiled", "python"}
        Merge loop: ``"compiled"`` (C; :class:`~segxfer.errors.ParameterError` if
        it was not built), ``"python"`` (the reference) or ``"auto"`` (compiled
        when built, else the reference, logged once). Same result from each.

    Returns
    -------
    Agglomeration
    """
    areas = np.asarray(areas, dtype=np.float64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    shared = np.asarray(shared, dtype=np.float64)
    n = len(areas)
    if n_segments < 1:
        raise ParameterError(f"n_segments must be >= 1, got {n_segments}")
    if np.any(areas <= 0):
        raise ParameterError("every node needs a positive area")
    if cut is None:
        cut = initial_cut_costs(n, pairs, shared)
    cost = np.asarray(cut, dtype=np.float64)

    result = None
    if _use_compiled(backend):
        result = _merge_loop_compiled(areas, cost, pairs, shared, n_segments)
    if result is None:
        result = _merge_loop_python(areas.tolist(), cost.tolist(), pairs, shared, n_segments)
    parent, merges, savings = result

    roots = _resolve_roots(parent)
    _, first, inverse = np.unique(roots, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first, kind="stable"), kind="stable")
    return Agglomeration(
        labels=rank[inverse.ravel()].astype(np.int64),
        merges=np.asarray(merges, dtype=np.int64).reshape(-1, 2),
        savings=np.asarray(savings, dtype=np.float64),
    )
