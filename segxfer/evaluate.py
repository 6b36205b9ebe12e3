"""The Princeton Segmentation Benchmark (PSB) metrics.

Chen, Golovinskiy, Funkhouser, "A Benchmark for 3D Mesh Segmentation",
SIGGRAPH 2009, and the benchmark's evaluation program (``segEval``). All four
metrics are errors in ``[0, 1]`` (cut discrepancy: ``[0, inf)``), 0 meaning the
two segmentations agree; the benchmark averages each over the human
segmentations of a model, then over models.

Notation: ``S1`` is the evaluated (computed) segmentation ``labels``, ``S2`` the
``reference`` (a human segmentation), ``N`` the number of faces, ``A`` the
total surface area, ``n_ij = |S1_i ∩ S2_j|`` in faces and ``IA_ij`` the area
of that intersection. Segment ids are arbitrary integers (not necessarily
contiguous or starting at 0); only the partition they induce matters.

Rand Index error (``rand_index_error``), counted in faces as the benchmark does::

    1 - RI = [sum_i C(|S1_i|, 2) + sum_j C(|S2_j|, 2) - 2 sum_ij C(n_ij, 2)] / C(N, 2)

(The benchmark's C++ divides by ``N * floor((N - 1) / 2)`` through an integer
division where ``C(N, 2)`` is meant; the difference is ``O(1/N)`` and is not
reproduced.)

Hamming distance (Huang & Dom 1995), by area::

    Rm = (A - sum_j max_i IA_ij) / A     "missing rate"
    Rf = (A - sum_i max_j IA_ij) / A     "false alarm rate"
    HD = (Rm + Rf) / 2

Naming as in the paper (``Rm = D_H(S1 => S2) / |S|``, ``Rf = D_H(S2 => S1) / |S|``
with ``S2`` the ground truth, "missing rate" and "false alarm rate") and as in
``segEval``, which stores ``dh12 / area`` as ``missingRate`` and ``dh21 / area``
as ``falseAlarmRate``. ``Rm`` is the part of each *reference* segment lying
outside its best-matching computed segment: it grows when the computed
segmentation *over*-segments (a reference part split into pieces is mostly
"missing" from its best match). ``Rf`` is the part of each *computed* segment
lying outside its best-matching reference segment: it grows when the computed
segmentation *under*-segments (a computed segment spanning several reference
parts is mostly "false").
A single segment has ``Rm = 0``; one segment per face has ``Rf = 0``.

Cut discrepancy: the cut of a segmentation is the set of interior mesh edges
(shared by exactly two faces) whose two faces have different labels; ``C1`` and
``C2`` are the sets of vertices of those edges. With ``d_G`` the geodesic
distance along mesh edges (Dijkstra, Euclidean edge lengths)::

    CD = [sum_{p in C1} d_G(p, C2) + sum_{q in C2} d_G(q, C1)] / (|C1| + |C2|) / R

where ``R`` is the mesh's average radius: the area-weighted mean distance of
the face centroids to the area-weighted centroid of the surface. This pools
both directions into one mean, as ``segEval`` does (the paper writes the sum of
the two directional means instead).

Empty cuts (a one-segment labelling) make the cut discrepancy undefined:
``CD = nan`` when *either or both* cuts are empty. This is the benchmark's
convention: ``segEval`` returns no cut-discrepancy entry in both cases (when
neither labelling has a cut it prints "the score is 0" but still writes no
entry), so such comparisons drop out of its averages rather than counting as 0.
Consequently the one-segment baseline has no cut discrepancy, and identical
one-segment labellings score 0 on every metric but this one.
:func:`score_against_references`, :func:`human_consistency` and
:func:`mean_scores` average the cut discrepancy over the defined values only,
and give ``nan`` when none is defined.

If a cut vertex cannot reach the other cut (a mesh with several connected
components), the distance and so the cut discrepancy is ``inf``.

Consistency errors (Martin et al. 2001): for a face ``f`` in ``S1_i ∩ S2_j``,
``E12(f) = 1 - |S1_i ∩ S2_j| / |S1_i|`` and ``E21(f) = 1 - |S1_i ∩ S2_j| / |S2_j|``
(refinement errors); ``GCE = min(sum_f E12, sum_f E21) / N`` and
``LCE = sum_f min(E12, E21) / N``. Sizes and sums can be counted in faces or
weighted by area; ``consistency_weighting`` chooses:

* ``"benchmark"`` (default): what the benchmark reports (``segEval``'s ``GCEa`` /
  ``LCEa``, the columns its plots show): segment sizes ``|.|`` are *areas*, the
  sums run over *faces* and are divided by ``N``;
* ``"area"``: fully area-weighted: sizes are areas and each face counts by its
  area, ``sum_f`` becoming ``sum_f area(f) ...`` divided by ``A``;
* ``"faces"``: unweighted: sizes in faces, sums over faces divided by ``N``
  (``segEval``'s ``GCE`` / ``LCE``).

Both are 0 when one segmentation refines the other (GCE) or when, locally,
one of them does (LCE); ``LCE <= GCE``.
"""

from __future__ import annotations

import inspect
import logging
import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.cluster.vq import kmeans2
from scipy.sparse.csgraph import dijkstra

from segxfer._validation import as_points, check_seed
from segxfer.errors import ParameterError

__all__ = [
    "ConsistencyWeighting",
    "SegmentationScores",
    "compare_segmentations",
    "human_consistency",
    "kmeans_centroid_baseline",
    "mean_scores",
    "minor_part_of_two",
    "one_segment_baseline",
    "score_against_references",
]

logger = logging.getLogger(__name__)

ConsistencyWeighting = Literal["benchmark", "area", "faces"]
_WEIGHTINGS: tuple[str, ...] = ("benchmark", "area", "faces")


@dataclass(frozen=True)
class SegmentationScores:
    """The PSB scores of one comparison, or a mean of several.

    Attributes
    ----------
    rand_index_error : float
        ``1 - RI``, in faces; in [0, 1].
    hamming : float
        Hamming distance ``(hamming_rm + hamming_rf) / 2``, by area; in [0, 1].
    hamming_rm : float
        Missing rate ``Rm`` (grows with over-segmentation); in [0, 1].
    hamming_rf : float
        False alarm rate ``Rf`` (grows with under-segmentation); in [0, 1].
    cut_discrepancy : float
        Mean geodesic distance between the two cuts over the average radius;
        in [0, inf), ``nan`` when undefined (a cut is empty).
    gce : float
        Global consistency error; in [0, 1].
    lce : float
        Local consistency error; in [0, 1].
    """

    rand_index_error: float
    hamming: float
    hamming_rm: float
    hamming_rf: float
    cut_discrepancy: float
    gce: float
    lce: float

    def as_dict(self) -> dict[str, float]:
        """The scores by field name, in field order."""
        return asdict(self)


# ----------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------


def _check_weighting(weighting: str) -> None:
    if weighting not in _WEIGHTINGS:
        raise ParameterError(
            f"consistency_weighting must be one of {', '.join(map(repr, _WEIGHTINGS))}, "
            f"got {weighting!r}"
        )


def _as_vertices_faces(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = as_points(vertices, "vertices")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ParameterError(f"faces must have shape (m, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise ParameterError("faces must hold at least one face, got 0")
    if f.dtype == np.bool_ or not np.issubdtype(f.dtype, np.integer):
        raise ParameterError(f"faces must have an integer dtype, got {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ParameterError(
            f"faces index vertices 0..{v.shape[0] - 1}, found indices {f.min()}..{f.max()}"
        )
    return v, f


def _as_labels(name: str, labels: object, n_faces: int) -> np.ndarray:
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise ParameterError(
            f"{name} must be a 1-D array of per-face labels, got shape {arr.shape}"
        )
    if arr.shape[0] != n_faces:
        raise ParameterError(f"{name} has {arr.shape[0]} labels but the mesh has {n_faces} faces")
    if np.issubdtype(arr.dtype, np.integer):
        return arr.astype(np.int64, copy=False)
    if arr.dtype == np.bool_:
        return arr.astype(np.int64)
    if np.issubdtype(arr.dtype, np.floating):
        if np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            return arr.astype(np.int64)
        raise ParameterError(f"{name} must hold integer segment ids, found non-integer values")
    raise ParameterError(f"{name} must be an integer array, got dtype {arr.dtype}")


# ----------------------------------------------------------------------------
# Mesh geometry shared by all comparisons on one mesh
# ----------------------------------------------------------------------------


class _MeshContext:
    """Face areas, average radius and edge graph of one mesh, built once.

    Attributes: ``n_faces`` (int), ``areas`` ((m,) float64), ``total_area``
    (float), ``avg_radius`` (float), ``edge_faces`` ((k, 2) int64: the two
    faces of each interior edge), ``edge_verts`` ((k, 2) int64: its two
    vertices) and ``graph`` ((n, n) CSR of edge lengths, one triangle).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        v, f = _as_vertices_faces(vertices, faces)
        n, m = v.shape[0], f.shape[0]
        self.n_vertices = n
        self.n_faces = m

        tri = v[f]  # (m, 3, 3)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.areas = 0.5 * np.linalg.norm(cross, axis=1)
        self.total_area = float(self.areas.sum())
        if not self.total_area > 0.0:
            raise ParameterError("the mesh has zero total area: the metrics are undefined")
        centroids = tri.mean(axis=1)
        center = (self.areas @ centroids) / self.total_area
        self.avg_radius = float(
            self.areas @ np.linalg.norm(centroids - center, axis=1) / self.total_area
        )

        # Undirected edges from the three sides of every face.
        sides = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3m, 2)
        side_face = np.tile(np.arange(m, dtype=np.int64), 3)
        sides.sort(axis=1)
        keep = sides[:, 0] != sides[:, 1]  # sides of degenerate faces
        sides, side_face = sides[keep], side_face[keep]
        key = sides[:, 0] * n + sides[:, 1]
        order = np.argsort(key, kind="stable")
        key_sorted = key[order]
        uniq, first, counts = np.unique(key_sorted, return_index=True, return_counts=True)
        eu, ev = uniq // n, uniq % n
        lengths = np.linalg.norm(v[eu] - v[ev], axis=1)
        # Explicit zero-length edges stay edges in scipy.sparse.csgraph.
        self.graph = sp.csr_matrix((lengths, (eu, ev)), shape=(n, n))

        interior = counts == 2  # boundary (1) and non-manifold (>2) edges are no cut edges
        pos = first[interior]
        self.edge_faces = np.stack([side_face[order[pos]], side_face[order[pos + 1]]], axis=1)
        self.edge_verts = np.stack([eu[interior], ev[interior]], axis=1)

    def check_labels(self, name: str, labels: object) -> np.ndarray:
        return _as_labels(name, labels, self.n_faces)

    def cut_field(self, labels: np.ndarray) -> _CutField:
        """Cut vertices of a labelling and the geodesic distance field from them."""
        is_cut = labels[self.edge_faces[:, 0]] != labels[self.edge_faces[:, 1]]
        cut = np.unique(self.edge_verts[is_cut])
        if cut.size == 0:
            return _CutField(cut, None)
        dist = dijkstra(self.graph, directed=False, indices=cut, min_only=True)
        return _CutField(cut, np.asarray(dist, dtype=np.float64))


@dataclass(frozen=True)
class _CutField:
    vertices: np.ndarray  # (c,) int64, sorted cut vertex ids
    distance: np.ndarray | None  # (n,) float64 geodesic distance to the cut; None if c == 0


def _cut_discrepancy(ctx: _MeshContext, c1: _CutField, c2: _CutField) -> float:
    n1, n2 = c1.vertices.size, c2.vertices.size
    if n1 == 0 or n2 == 0:
        return math.nan  # undefined, as in segEval (see the module docstring)
    assert c1.distance is not None and c2.distance is not None
    total = float(c2.distance[c1.vertices].sum() + c1.distance[c2.vertices].sum())
    if math.isinf(total):
        logger.warning(
            "cut discrepancy: a cut vertex cannot reach the other cut (disconnected mesh)"
        )
        return math.inf
    if not ctx.avg_radius > 0.0:
        return math.nan
    return total / (n1 + n2) / ctx.avg_radius


# ----------------------------------------------------------------------------
# Region-based metrics from a sparse contingency table
# ----------------------------------------------------------------------------


def _choose2(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    return 0.5 * x * (x - 1.0)


def _safe_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den, and 1 where den == 0 (a zero-area segment: num is 0 too, and the
    intersection is the whole segment, so the refinement error is 0)."""
    out = np.ones_like(num, dtype=np.float64)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _region_metrics(
    ctx: _MeshContext, a: np.ndarray, b: np.ndarray, weighting: str
) -> tuple[float, float, float, float, float]:
    """(1 - RI, Rm, Rf, GCE, LCE) of labelling ``a`` (evaluated) against ``b`` (reference)."""
    ua, ia = np.unique(a, return_inverse=True)
    ub, ib = np.unique(b, return_inverse=True)
    na, nb = ua.size, ub.size
    pair, pinv, n_ij = np.unique(ia * nb + ib, return_inverse=True, return_counts=True)
    pi, pj = pair // nb, pair % nb
    areas = ctx.areas
    ia_ij = np.bincount(pinv, weights=areas, minlength=pair.size)
    size_a = np.bincount(ia, minlength=na)
    size_b = np.bincount(ib, minlength=nb)
    N = ctx.n_faces
    A = ctx.total_area

    # Rand Index error, in faces.
    pairs_total = N * (N - 1) / 2.0
    if pairs_total > 0:
        rie = _choose2(size_a).sum() + _choose2(size_b).sum() - 2.0 * _choose2(n_ij).sum()
        rie = float(rie / pairs_total)
    else:
        rie = 0.0

    # Hamming distance, by area.
    best_for_b = np.zeros(nb)
    np.maximum.at(best_for_b, pj, ia_ij)
    best_for_a = np.zeros(na)
    np.maximum.at(best_for_a, pi, ia_ij)
    # sum_j (area(S2_j) - max_i IA_ij) = A - sum_j max_i IA_ij, summed per segment
    # so that a segment matched whole contributes exactly 0.
    area_b = np.bincount(pj, weights=ia_ij, minlength=nb)
    area_a = np.bincount(pi, weights=ia_ij, minlength=na)
    rm = max(0.0, float((area_b - best_for_b).sum()) / A)
    rf = max(0.0, float((area_a - best_for_a).sum()) / A)

    # Consistency errors.
    if weighting == "faces":
        inter, sa, sb = (
            n_ij.astype(np.float64),
            size_a.astype(np.float64),
            size_b.astype(np.float64),
        )
    else:
        inter = ia_ij
        sa = np.bincount(ia, weights=areas, minlength=na)
        sb = np.bincount(ib, weights=areas, minlength=nb)
    e12 = 1.0 - _safe_ratio(inter, sa[pi])
    e21 = 1.0 - _safe_ratio(inter, sb[pj])
    if weighting == "area":
        freq, norm = ia_ij, A
    else:
        freq, norm = n_ij.astype(np.float64), float(N)
    gce = float(min(freq @ e12, freq @ e21) / norm)
    lce = float(freq @ np.minimum(e12, e21) / norm)
    return rie, rm, rf, max(0.0, gce), max(0.0, lce)


def _scores(region: tuple[float, float, float, float, float], cd: float) -> SegmentationScores:
    rie, rm, rf, gce, lce = region
    return SegmentationScores(
        rand_index_error=rie,
        hamming=0.5 * (rm + rf),
        hamming_rm=rm,
        hamming_rf=rf,
        cut_discrepancy=cd,
        gce=gce,
        lce=lce,
    )


def _mean(scores: Sequence[SegmentationScores]) -> SegmentationScores:
    values: dict[str, float] = {}
    for fld in fields(SegmentationScores):
        col = np.array([getattr(s, fld.name) for s in scores], dtype=np.float64)
        if fld.name == "cut_discrepancy":
            defined = col[~np.isnan(col)]
            values[fld.name] = float(defined.mean()) if defined.size else math.nan
        else:
            values[fld.name] = float(col.mean())
    return SegmentationScores(**values)


# ----------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------


def compare_segmentations(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    reference: np.ndarray,
    *,
    consistency_weighting: ConsistencyWeighting = "benchmark",
) -> SegmentationScores:
    """Score one per-face labelling against one reference segmentation.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Mesh vertex positions.
    faces : (m, 3) int64 array
        Triangles, as indices into ``vertices``.
    labels : (m,) int array
        The evaluated segmentation ``S1``: a segment id per face (any integers).
    reference : (m,) int array
        The reference segmentation ``S2`` (e.g. a human one), same convention.
    consistency_weighting : {"benchmark", "area", "faces"}
        How GCE/LCE weight faces (see the module docstring); the default is
        what the benchmark reports.

    Returns
    -------
    SegmentationScores
        ``cut_discrepancy`` is ``nan`` if either cut is empty.

    Raises
    ------
    ParameterError
        If the mesh is malformed or has zero area, a label array's length is
        not ``m`` (the message names the argument and both lengths), or
        ``consistency_weighting`` is unknown.
    """
    _check_weighting(consistency_weighting)
    ctx = _MeshContext(vertices, faces)
    a = ctx.check_labels("labels", labels)
    b = ctx.check_labels("reference", reference)
    cd = _cut_discrepancy(ctx, ctx.cut_field(a), ctx.cut_field(b))
    return _scores(_region_metrics(ctx, a, b, consistency_weighting), cd)


def score_against_references(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    references: Sequence[np.ndarray],
    *,
    consistency_weighting: ConsistencyWeighting = "benchmark",
) -> SegmentationScores:
    """Score a labelling against every reference of one model and average.

    This is the benchmark's per-model score: the mean over the model's human
    segmentations. The mesh's edge graph and the labelling's cut distance field
    are computed once.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Mesh vertex positions.
    faces : (m, 3) int64 array
        Triangles, as indices into ``vertices``.
    labels : (m,) int array
        The evaluated segmentation.
    references : sequence of (m,) int arrays
        The reference segmentations (at least one).
    consistency_weighting : {"benchmark", "area", "faces"}
        See :func:`compare_segmentations`.

    Returns
    -------
    SegmentationScores
        The mean of each score over ``references``; the cut discrepancy is
        averaged over the references for which it is defined (``nan`` if none).

    Raises
    ------
    ParameterError
        As :func:`compare_segmentations` (a bad reference is named
        ``references[k]``), or if ``references`` is empty.
    """
    _check_weighting(consistency_weighting)
    ctx = _MeshContext(vertices, faces)
    a = ctx.check_labels("labels", labels)
    refs = [ctx.check_labels(f"references[{k}]", r) for k, r in enumerate(references)]
    if not refs:
        raise ParameterError("references must hold at least one reference segmentation")
    cut_a = ctx.cut_field(a)
    per_ref = [
        _scores(
            _region_metrics(ctx, a, b, consistency_weighting),
            _cut_discrepancy(ctx, cut_a, ctx.cut_field(b)),
        )
        for b in refs
    ]
    return _mean(per_ref)


def mean_scores(scores: Sequence[SegmentationScores]) -> SegmentationScores:
    """Average scores, e.g. per-model scores over the models of a category.

    Parameters
    ----------
    scores : sequence of SegmentationScores
        At least one.

    Returns
    -------
    SegmentationScores
        Field-wise means; the cut discrepancy ignores ``nan`` (undefined)
        entries and is ``nan`` only if all are.

    Raises
    ------
    ParameterError
        If ``scores`` is empty.
    """
    scores = list(scores)
    if not scores:
        raise ParameterError("scores must hold at least one SegmentationScores")
    return _mean(scores)


def human_consistency(
    vertices: np.ndarray,
    faces: np.ndarray,
    references: Sequence[np.ndarray],
    *,
    consistency_weighting: ConsistencyWeighting = "benchmark",
) -> SegmentationScores:
    """How consistently people segmented one model: the "human vs human" row.

    Every reference is scored, as the evaluated segmentation, against every
    other one, and the scores of all these pairs are averaged, as the
    benchmark's ``groupSegEval`` does (cut discrepancy over the pairs where it
    is defined). Without undefined cut discrepancies this equals scoring each
    reference against the others (:func:`score_against_references`) and
    averaging those means. Each cut distance field is computed once.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Mesh vertex positions.
    faces : (m, 3) int64 array
        Triangles, as indices into ``vertices``.
    references : sequence of (m,) int arrays
        The human segmentations of the model (at least two).
    consistency_weighting : {"benchmark", "area", "faces"}
        See :func:`compare_segmentations`.

    Returns
    -------
    SegmentationScores
        Since every ordered pair is used, ``hamming_rm`` equals ``hamming_rf``.

    Raises
    ------
    ParameterError
        As :func:`score_against_references`, or if fewer than two references.
    """
    _check_weighting(consistency_weighting)
    ctx = _MeshContext(vertices, faces)
    refs = [ctx.check_labels(f"references[{k}]", r) for k, r in enumerate(references)]
    k = len(refs)
    if k < 2:
        raise ParameterError(f"human_consistency needs at least two references, got {k}")
    cuts = [ctx.cut_field(r) for r in refs]
    pair_scores: dict[tuple[int, int], SegmentationScores] = {}  # all ordered pairs
    for i in range(k):
        for j in range(i + 1, k):
            rie, rm, rf, gce, lce = _region_metrics(ctx, refs[i], refs[j], consistency_weighting)
            cd = _cut_discrepancy(ctx, cuts[i], cuts[j])
            # Every metric is symmetric under swapping the two, except Rm <-> Rf.
            pair_scores[i, j] = _scores((rie, rm, rf, gce, lce), cd)
            pair_scores[j, i] = _scores((rie, rf, rm, gce, lce), cd)
    return _mean(list(pair_scores.values()))


def one_segment_baseline(n_faces: int) -> np.ndarray:
    """The trivial segmentation: the whole mesh as one segment.

    Parameters
    ----------
    n_faces : int
        Number of faces ``m`` (>= 1).

    Returns
    -------
    (m,) int64 ndarray
        All zeros.
    """
    if isinstance(n_faces, bool) or not isinstance(n_faces, int | np.integer) or n_faces < 1:
        raise ParameterError(f"n_faces must be a positive integer, got {n_faces!r}")
    return np.zeros(int(n_faces), dtype=np.int64)


_KMEANS_TAKES_RNG = "rng" in inspect.signature(kmeans2).parameters


def kmeans_centroid_baseline(
    vertices: np.ndarray,
    faces: np.ndarray,
    n_segments: int,
    seed: int | np.random.Generator,
) -> np.ndarray:
    """A naive baseline: k-means on face centroids.

    Uses :func:`scipy.cluster.vq.kmeans2` (k-means++ initialisation) on the
    unweighted, unwhitened face centroids. Segments are not necessarily
    connected, and a cluster may end up empty (then fewer than ``n_segments``
    ids occur); that is acceptable for a baseline.

    Parameters
    ----------
    vertices : (n, 3) float64 array
        Mesh vertex positions.
    faces : (m, 3) int64 array
        Triangles, as indices into ``vertices``.
    n_segments : int
        Number of clusters ``k``, ``1 <= k <= m``.
    seed : int or numpy.random.Generator
        Makes the result reproducible.

    Returns
    -------
    (m,) int64 ndarray
        Cluster id in ``0..k-1`` per face.
    """
    v, f = _as_vertices_faces(vertices, faces)
    m = f.shape[0]
    if (
        isinstance(n_segments, bool)
        or not isinstance(n_segments, int | np.integer)
        or not 1 <= n_segments <= m
    ):
        raise ParameterError(f"n_segments must be an integer in 1..{m}, got {n_segments!r}")
    rng = check_seed(seed)
    centroids = v[f].mean(axis=1)
    seed_kw = {"rng": rng} if _KMEANS_TAKES_RNG else {"seed": rng}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, labels = kmeans2(centroids, int(n_segments), minit="++", **seed_kw)
    for w in caught:
        logger.info("kmeans_centroid_baseline: %s", w.message)
    return np.asarray(labels, dtype=np.int64)


def minor_part_of_two(segmentations: Sequence[np.ndarray], areas: np.ndarray) -> np.ndarray | None:
    """Faces in the smaller part of the two-part human segmentations, by majority.

    A ground truth for a part that two-part segmentations agree on, such as a cup's
    handle: each segmentation with exactly two segments votes for the faces of its
    smaller segment (by area); a face is in the minor part when more than half of
    those segmentations put it there.

    Parameters
    ----------
    segmentations : sequence of (m,) int64
        Segment id per face, every array in one face order.
    areas : (m,) float64
        Face areas in that order.

    Returns
    -------
    (m,) bool ndarray, or None when no segmentation has exactly two segments.
    """
    areas = np.asarray(areas, dtype=np.float64)
    votes, n_two = np.zeros(len(areas), dtype=np.int64), 0
    for labels in segmentations:
        labels = np.asarray(labels)
        if labels.shape != areas.shape:
            raise ParameterError(
                f"a segmentation has {labels.shape} labels for {areas.shape} face areas"
            )
        ids = np.unique(labels)
        if len(ids) != 2:
            continue
        part_area = np.array([areas[labels == i].sum() for i in ids])
        votes += labels == ids[int(np.argmin(part_area))]
        n_two += 1
    if n_two == 0:
        return None
    return votes * 2 > n_two
