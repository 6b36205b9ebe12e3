"""Joint segmentation of a category of meshes (paper Section IV).

``segment_category`` runs the whole of Section IV: candidates per mesh
(independent, fanned out with joblib), weights computed jointly over the
category, then one LP and rounding per mesh.

``segment_mesh_against`` segments one more mesh of an already-segmented category
without changing the others: its candidates are weighted (Eq. 7) against the
category's stored candidates (:meth:`CategorySegmentation.reference`), with the
category's ``eta_r`` (Eq. 8) and ``sigma_d`` (Eq. 9).

Example
-------
>>> from segxfer.datasets.synthetic import make_category
>>> from segxfer.segmentation import segment_category
>>> mugs = make_category("mug", 4, seed=0)
>>> result = segment_category([(m.vertices, m.faces) for m in mugs], seed=0)
>>> result.meshes[0].labels.shape == (len(mugs[0].faces),)
True
>>> extra = make_category("mug", 5, seed=0)[4]
>>> seg = segment_mesh_against((extra.vertices, extra.faces), result.reference(), seed=0)
>>> seg.labels.shape == (len(extra.faces),)
True
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from joblib import Parallel, delayed

from segxfer._validation import check_int_seed
from segxfer.candidates import Candidates, generate_candidates, union_d2
from segxfer.dual_graph import build_dual_graph
from segxfer.errors import ParameterError
from segxfer.selection import (
    MATCH_MODES,
    CategoryReference,
    category_weights,
    concavity_of,
    merge_flat_boundaries,
    reference_weights,
    select_segments,
)

__all__ = [
    "CategorySegmentation",
    "MeshSegmentation",
    "Segment",
    "SegmentationParams",
    "mesh_candidates",
    "segment_category",
    "segment_mesh_against",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmentationParams:
    """Every parameter of Section IV, with the paper's defaults.

    Attributes
    ----------
    k : int
        Segments after hierarchical clustering; ``2k - 2`` candidates per mesh.
    alpha : float
        Concavity exponent of Eq. 1.
    beta : float
        Fuzzy-region fraction of Eq. 6 (0 disables refinement).
    lam : float
        Eigenvalue term weight of the D2 distance.
    gamma : float
        Concavity strength of Eq. 8 (log 4).
    d2_samples, d2_bins : int
        Point pairs and bins of each D2 histogram.
    d2_max_distance : float
        Histogram range in scaled units (see :func:`segxfer.d2.d2_histograms`).
    flat_merge : float or None
        Not in the paper: after the LP, merge adjacent segments whose boundary's
        mean Eq. 1 cost per length exceeds this (see
        :func:`segxfer.selection.merge_flat_boundaries`). ``None`` is the paper's
        Section IV exactly; :meth:`paper` builds that variant.
    eta_floor : float
        Not in the paper: lower bound on Eq. 8's ``eta_r = gamma (mu_r - sigma_r)``
        in ``H = exp(-gamma (c / p) / eta_r**2)``, i.e. a bound on how sharp H
        can get. Computed ``eta_r`` is 0.21-0.85 on the nine shared PSB
        categories; below about 0.7 ``H``, which enters Eq. 7 twice (``H(S_i)``
        and ``H(S_k*)``), differs 10-100x between candidates, and the cover
        ``{small sharply cut part, its complement}`` (the complement, almost the
        whole mesh, shares the part's concave boundary) outweighs every finer one:
        with a floor of 0.5 every PSB teddy came out in 2 segments and half the
        four-legged animals too. The default 0.8 keeps ``H`` within a few times
        between merely concave and sharp cuts. The paper's variant keeps only a
        numerical floor of ``1e-3``.
    match : {"support", "closest"}
        How Eq. 7's sum takes its term from each other mesh ``k``. ``"closest"``
        is the paper's Eq. 10 (``D(S_i, S_k*) H(S_k*)``, ``S_k*`` the D2-closest
        candidate); ``"support"`` (not in the paper, the default) takes
        ``max_j D(S_i, S_kj) H(S_kj)`` (see
        :func:`segxfer.selection.category_weights`). D2 distances to another
        mesh's candidates are often near-ties, so the argmin picks an almost
        arbitrary ``H(S_k*)``; with the flatter ``H`` of ``eta_floor=0.8`` that
        noise alone split a synthetic mug's inner floor off its body (the body
        without the floor happened to match a body with ``H`` 0.99, the body
        with it a half-body with ``H`` 0.16). The maximum does not jump between
        near-ties.
    """

    k: int = 10
    alpha: float = 10.0
    beta: float = 0.25
    lam: float = 0.1
    gamma: float = float(np.log(4.0))
    d2_samples: int = 10_000
    d2_bins: int = 128
    d2_max_distance: float = 6.0
    flat_merge: float | None = 0.8
    eta_floor: float = 0.8
    match: str = "support"

    @classmethod
    def paper(cls, **overrides) -> SegmentationParams:
        """The paper's Section IV with nothing added.

        ``flat_merge=None``, ``eta_floor=1e-3``, ``match="closest"``.
        """
        return cls(**{"flat_merge": None, "eta_floor": 1e-3, "match": "closest", **overrides})

    def __post_init__(self) -> None:
        def integer(value) -> bool:
            return isinstance(value, (int, np.integer)) and not isinstance(value, bool)

        checks = {
            "k": integer(self.k) and self.k >= 2,
            "alpha": np.isfinite(self.alpha) and self.alpha > 0,
            "beta": 0.0 <= self.beta <= 1.0,
            "lam": np.isfinite(self.lam) and self.lam >= 0,
            "gamma": np.isfinite(self.gamma) and self.gamma > 0,
            "d2_samples": integer(self.d2_samples) and self.d2_samples >= 1,
            "d2_bins": integer(self.d2_bins) and self.d2_bins >= 1,
            "d2_max_distance": np.isfinite(self.d2_max_distance) and self.d2_max_distance > 0,
            "flat_merge": self.flat_merge is None or np.isfinite(self.flat_merge),
            "eta_floor": np.isfinite(self.eta_floor) and self.eta_floor > 0,
            "match": self.match in MATCH_MODES,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            values = ", ".join(f"{n}={getattr(self, n)!r}" for n in bad)
            raise ParameterError(f"invalid segmentation parameter(s): {values}")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class Segment:
    """One selected segment of a mesh.

    Attributes
    ----------
    faces : (f,) int64
        Indices of its faces in the mesh given to :func:`segment_category`.
    area, perimeter, cut_cost : float
    eigenvalues : (3,) float64
        Principal variances, descending.
    d2 : (3, n_bins) float64
        Its three normalized D2 histograms.
    weight : float
        Its Eq. 7 weight (for a merge of selected candidates, the sum of theirs).
    candidate : int
        Its index among the mesh's candidates, or -1 when it is a merge of
        several (see ``SegmentationParams.flat_merge``).
    """

    faces: np.ndarray
    area: float
    perimeter: float
    cut_cost: float
    eigenvalues: np.ndarray
    d2: np.ndarray
    weight: float
    candidate: int

    @property
    def descriptor(self) -> np.ndarray:
        """(3 * n_bins,) float64: the D2 histograms concatenated (the clustering vector)."""
        return self.d2.ravel()


@dataclass(frozen=True, eq=False)
class MeshSegmentation:
    """The segmentation of one mesh.

    Attributes
    ----------
    labels : (m,) int64
        Segment of each face, ``0..s-1``, segments numbered by their lowest face.
    segments : list of Segment
        ``segments[i]`` holds the faces labelled ``i``.
    candidates : Candidates
    lp_solution : (c,) float64
    weights : (c,) float64
        Eq. 7 weight of each candidate.
    seconds : float
        Wall time spent on this mesh's candidates.
    concavity : (c,) float64 or None
        Eq. 8's ``H`` of each candidate, with the category's ``eta_r`` (``None``
        only when built by hand; :meth:`CategorySegmentation.reference` needs it).
    """

    labels: np.ndarray
    segments: list[Segment]
    candidates: Candidates
    lp_solution: np.ndarray
    weights: np.ndarray
    seconds: float
    concavity: np.ndarray | None = None

    @property
    def n_segments(self) -> int:
        return len(self.segments)


@dataclass(frozen=True, eq=False)
class CategorySegmentation:
    """Result of :func:`segment_category`: one :class:`MeshSegmentation` per input mesh."""

    meshes: list[MeshSegmentation]
    params: SegmentationParams
    eta_r: float
    sigma_d: float
    seconds: float
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def mean_segments(self) -> float:
        return float(np.mean([m.n_segments for m in self.meshes]))

    def reference(self) -> CategoryReference:
        """Every mesh's candidates as a :class:`~segxfer.selection.CategoryReference`.

        Reference mesh ``k`` is ``meshes[k]``: its candidates' D2 histograms
        ``(c_k, 3, b)``, eigenvalues ``(c_k, 3)`` and Eq. 8 ``H`` ``(c_k,)``, with
        this category's ``eta_r`` and ``sigma_d`` (NaN for one mesh).

        Raises
        ------
        ParameterError
            A mesh has no ``concavity`` (a hand-built :class:`MeshSegmentation`).
        """
        missing = [k for k, m in enumerate(self.meshes) if m.concavity is None]
        if missing:
            raise ParameterError(f"meshes {missing} have no concavity: cannot build a reference")
        return CategoryReference(
            d2=[m.candidates.d2 for m in self.meshes],
            eigenvalues=[m.candidates.eigenvalues for m in self.meshes],
            concavity=[m.concavity for m in self.meshes],
            eta_r=self.eta_r,
            sigma_d=self.sigma_d,
        )


def mesh_candidates(
    vertices: np.ndarray,
    faces: np.ndarray,
    params: SegmentationParams,
    seed: np.random.SeedSequence,
) -> tuple[Candidates, float]:
    """Candidates of one mesh and the seconds they took (the per-mesh, parallel step).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    params : SegmentationParams
    seed : numpy.random.SeedSequence
    """
    start = time.perf_counter()
    graph = build_dual_graph(vertices, faces, params.alpha)
    cands = generate_candidates(
        graph,
        np.random.default_rng(seed),
        k=params.k,
        beta=params.beta,
        d2_samples=params.d2_samples,
        d2_bins=params.d2_bins,
        d2_max_distance=params.d2_max_distance,
    )
    return cands, time.perf_counter() - start


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(mesh, tuple):
        vertices, faces = mesh
    else:
        vertices, faces = mesh.vertices, mesh.faces
    return np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)


def _mesh_seeds(seed: int, n: int) -> list[list[np.random.SeedSequence]]:
    """Per mesh ``i``, two seeds (candidates' D2, merged segments' D2) spawned from ``seed``."""
    return [ms.spawn(2) for ms in np.random.SeedSequence(check_int_seed(seed)).spawn(n)]


def _labels_of_groups(base_labels: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Per-face labels of an exact cover of base segments; ``groups[i]`` gets label ``i``."""
    owner = np.argmax(groups, axis=0)
    return owner[base_labels].astype(np.int64)


def _order_by_first_face(base_labels: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Reorder groups so labels number segments by their lowest face."""
    first_face = np.full(groups.shape[1], len(base_labels), dtype=np.int64)
    np.minimum.at(first_face, base_labels, np.arange(len(base_labels)))
    lowest = np.where(groups, first_face[None, :], len(base_labels)).min(axis=1)
    return groups[np.argsort(lowest, kind="stable")]


def _finish_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    cands: Candidates,
    weights: np.ndarray,
    params: SegmentationParams,
    seed: np.random.SeedSequence,
    seconds: float,
    concavity: np.ndarray | None = None,
) -> MeshSegmentation:
    """LP, rounding, the optional flat-boundary merge and the final segments of one mesh."""
    selected, x = select_segments(cands, weights)
    groups = cands.membership[selected]
    if params.flat_merge is not None:
        groups = merge_flat_boundaries(
            groups, cands.base_cost, cands.base_length, params.flat_merge
        )
    groups = _order_by_first_face(cands.base_labels, groups)
    labels = _labels_of_groups(cands.base_labels, groups)
    stats = cands.union_statistics(groups)
    # A final segment is either a candidate (reuse its descriptors) or a merge of several.
    match = (groups[:, None, :] == cands.membership[None, :, :]).all(axis=2)
    cand_index = np.where(match.any(axis=1), np.argmax(match, axis=1), -1)
    d2 = np.empty((len(groups), *cands.d2.shape[1:]))
    fresh = cand_index < 0
    d2[~fresh] = cands.d2[cand_index[~fresh]]
    if fresh.any():
        fresh_stats = cands.union_statistics(groups[fresh])
        d2[fresh] = union_d2(
            vertices,
            faces,
            cands.base_labels,
            groups[fresh],
            fresh_stats,
            np.random.default_rng(seed),
            params.d2_samples,
            params.d2_bins,
            params.d2_max_distance,
        )
    chosen = np.zeros(len(cands), dtype=bool)
    chosen[selected] = True
    contained = (cands.membership[None, :, :] <= groups[:, None, :]).all(axis=2) & chosen[None, :]
    segments = [
        Segment(
            faces=np.nonzero(labels == i)[0],
            area=float(stats.area[i]),
            perimeter=float(stats.perimeter[i]),
            cut_cost=float(stats.cut_cost[i]),
            eigenvalues=stats.eigenvalues[i].copy(),
            d2=d2[i],
            weight=float(weights[contained[i]].sum()),
            candidate=int(cand_index[i]),
        )
        for i in range(len(groups))
    ]
    return MeshSegmentation(labels, segments, cands, x, weights, seconds, concavity)


def segment_category(
    meshes: Sequence,
    params: SegmentationParams | None = None,
    seed: int = 0,
    n_jobs: int = 1,
    progress: Callable[[int], None] | None = None,
) -> CategorySegmentation:
    """Segment a category of similar meshes jointly (Section IV).

    Parameters
    ----------
    meshes : sequence
        Each a :class:`segxfer.mesh.Mesh`, any object with ``vertices`` (n, 3)
        float64 and ``faces`` (m, 3) int64, or a ``(vertices, faces)`` tuple.
        Each must be one edge-connected, consistently wound triangle surface
        (validate with :mod:`segxfer.mesh` first).
    params : SegmentationParams, optional
        Paper defaults when omitted.
    seed : int
        Seeds the D2 sampling; the result depends only on it, not on ``n_jobs``.
    n_jobs : int
        Processes for the per-mesh candidate step (joblib; -1 = all cores).
    progress : callable, optional
        Called with 1 after each mesh's candidates are ready.

    Returns
    -------
    CategorySegmentation
    """
    params = params or SegmentationParams()
    if len(meshes) == 0:
        raise ParameterError("segment_category needs at least one mesh")
    start = time.perf_counter()
    arrays = [_mesh_arrays(m) for m in meshes]
    mesh_seeds = _mesh_seeds(seed, len(arrays))
    final_seeds = [ms[1] for ms in mesh_seeds]
    jobs = (
        delayed(mesh_candidates)(v, f, params, ms[0])
        for (v, f), ms in zip(arrays, mesh_seeds, strict=True)
    )
    results = []
    if n_jobs == 1:
        for job in jobs:
            fn, args, kwargs = job
            results.append(fn(*args, **kwargs))
            if progress:
                progress(1)
    else:
        for res in Parallel(n_jobs=n_jobs, return_as="generator")(jobs):
            results.append(res)
            if progress:
                progress(1)
    t_cand = time.perf_counter() - start

    cands = [r[0] for r in results]
    cw = category_weights(
        cands, lam=params.lam, gamma=params.gamma, eta_floor=params.eta_floor, match=params.match
    )
    out = [
        _finish_mesh(v, f, c, w, params, fs, secs, h)
        for (v, f), c, w, h, (_, secs), fs in zip(
            arrays, cands, cw.weights, cw.concavity, results, final_seeds, strict=True
        )
    ]
    total = time.perf_counter() - start
    log.info(
        "segmented %d meshes in %.2f s (candidates %.2f s), %.2f segments per mesh",
        len(out),
        total,
        t_cand,
        np.mean([m.n_segments for m in out]),
    )
    return CategorySegmentation(
        meshes=out,
        params=params,
        eta_r=cw.eta_r,
        sigma_d=cw.sigma_d,
        seconds=total,
        timings={"candidates": t_cand, "selection": total - t_cand},
    )


def segment_mesh_against(
    mesh,
    reference: CategoryReference,
    params: SegmentationParams | None = None,
    seed: int = 0,
) -> MeshSegmentation:
    """Segment one new mesh against an already-segmented category (Section IV, Eqs. 7-13).

    The mesh's candidates (Section IV.A) are weighted by Eq. 7 against the
    reference's stored candidates (:func:`segxfer.selection.reference_weights`):
    ``H`` (Eq. 8) with the category's ``eta_r``, ``D`` (Eq. 9) with its
    ``sigma_d``, ``S_k*`` (Eq. 10) the closest candidate of each reference mesh.
    Then the mesh's own LP and rounding (Eqs. 11-13) and, unless
    ``params.flat_merge`` is ``None``, the flat-boundary merge, exactly as in
    :func:`segment_category`. The reference meshes' segmentations do not change.

    A reference with ``sigma_d`` NaN (a category of one mesh) has no scale for
    Eq. 9: the new mesh then gets the one-mesh rule of
    :func:`segxfer.selection.category_weights`, ``w = H**2 sqrt(A(S) / A(M))``.

    Parameters
    ----------
    mesh : Mesh, object with ``vertices``/``faces``, or ``(vertices, faces)`` tuple
        ``vertices`` (n, 3) float64, ``faces`` (m, 3) int64: one edge-connected,
        consistently wound triangle surface, as :func:`segment_category` takes.
    reference : CategoryReference
        E.g. :meth:`CategorySegmentation.reference`, or read back from a store
        with :meth:`~segxfer.selection.CategoryReference.from_mesh_arrays`.
    params : SegmentationParams, optional
        Should be the category's (``d2_bins`` must match the reference's
        histograms; ``eta_floor`` is unused, ``eta_r`` comes from the reference).
        Paper defaults when omitted.
    seed : int
        Seeds the D2 sampling exactly as :func:`segment_category` seeds its first
        mesh (``SeedSequence(seed).spawn(1)[0].spawn(2)``).

    Returns
    -------
    MeshSegmentation
        With ``weights`` the Eq. 7 weights against the reference and
        ``concavity`` the candidates' ``H`` (with the reference's ``eta_r``).

    Raises
    ------
    ParameterError
        The reference's D2 bins differ from ``params.d2_bins``.
    """
    params = params or SegmentationParams()
    if reference.n_bins != params.d2_bins:
        raise ParameterError(
            f"d2_bins={params.d2_bins} but the reference's histograms have {reference.n_bins} bins"
        )
    start = time.perf_counter()
    vertices, faces = _mesh_arrays(mesh)
    cand_seed, final_seed = _mesh_seeds(seed, 1)[0]
    cands, secs = mesh_candidates(vertices, faces, params, cand_seed)
    weights = reference_weights(
        cands, reference, lam=params.lam, gamma=params.gamma, match=params.match
    )
    H = concavity_of(cands.cut_cost, cands.perimeter, params.gamma, reference.eta_r)
    out = _finish_mesh(vertices, faces, cands, weights, params, final_seed, secs, H)
    log.info(
        "segmented one mesh against %d reference meshes in %.2f s: %d segments",
        reference.n_meshes,
        time.perf_counter() - start,
        out.n_segments,
    )
    return out
