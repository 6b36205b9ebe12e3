"""Joint segment selection across a category (paper Section IV.B.2, Eqs. 7-13).

Every candidate of every mesh gets a weight (Eq. 7)::

    w(S_i) = H(S_i) * sqrt(A(S_i) / A(M_i)) * sum_k D(S_i, S_k*) H(S_k*)

with the concavity weight H (Eq. 8), the shape-match weight D (Eq. 9) and S_k*
the candidate of mesh k closest in shape to S_i (Eq. 10). The sum runs over the
*other* meshes of the category; a one-mesh category uses S_i itself (D = 1).
With ``match="support"`` (not the paper; :class:`segxfer.segmentation.SegmentationParams`
default) Eq. 10's hard argmin is replaced by the candidate of mesh k that best
supports S_i, ``max_j D(S_i, S_kj) H(S_kj)`` (see :func:`category_weights`).
Each mesh's segmentation is then the linear relaxation of the exact-cover
program ``max w.x  s.t. A x = 1, 0 <= x <= 1`` solved with HiGHS, rounded
iteratively (Eq. 13): snap the largest remaining indicator to 1 and zero every
candidate overlapping it, until none remain.

A mesh added to an already-segmented category is weighted against the category's
stored candidates instead (:class:`CategoryReference`, :func:`reference_weights`):
same Eq. 7, with the category's ``eta_r`` and ``sigma_d`` kept fixed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linprog

from segxfer.candidates import Candidates
from segxfer.d2 import d2_distance_matrix
from segxfer.errors import ParameterError, SegxferError

__all__ = [
    "MATCH_MODES",
    "REFERENCE_ARRAYS",
    "CategoryReference",
    "CategoryWeights",
    "category_weights",
    "closest_match_distances",
    "concavity_eta",
    "concavity_of",
    "concavity_weights",
    "distinct_cover_rows",
    "merge_flat_boundaries",
    "reference_weights",
    "round_selection",
    "select_segments",
    "solve_cover_lp",
    "streamed_median",
]

log = logging.getLogger(__name__)

#: How Eq. 7's sum picks its term from each other mesh: ``"closest"`` is the
#: paper's Eq. 10 (``D(S_i, S_k*) H(S_k*)`` with ``S_k*`` the D2-closest
#: candidate), ``"support"`` the best-supporting one (``max_j D(S_i, S_kj) H(S_kj)``).
MATCH_MODES = ("closest", "support")

#: Floor on eta_r of Eq. 8, so a category whose candidates all have the same
#: perimeter-normalized cut cost does not divide by zero.
_ETA_FLOOR = 1e-3


def _cut_ratio(cut_cost: np.ndarray, perimeter: np.ndarray) -> np.ndarray:
    """(n,) float64: perimeter-normalized cut cost ``c / p`` of Eq. 8."""
    return cut_cost / np.maximum(perimeter, np.finfo(float).tiny)


def concavity_eta(
    cut_cost: np.ndarray,
    perimeter: np.ndarray,
    gamma: float = float(np.log(4.0)),
    eta_floor: float = _ETA_FLOOR,
) -> float:
    """Eq. 8's ``eta_r = gamma (mu_r - sigma_r)`` of a set of candidates, floored.

    Parameters
    ----------
    cut_cost, perimeter : (n,) float64
        Of every candidate of the category (``mu_r`` and ``sigma_r`` are the mean
        and standard deviation of ``cut_cost / perimeter`` over all of them).
    gamma : float
    eta_floor : float
        Lower bound on ``eta_r`` (logged when it applies).
    """
    ratio = _cut_ratio(cut_cost, perimeter)
    eta = gamma * (float(ratio.mean()) - float(ratio.std()))
    if eta < eta_floor:
        log.info("eta_r = %.3g below its floor %.3g; using the floor", eta, eta_floor)
        eta = eta_floor
    return eta


def concavity_of(
    cut_cost: np.ndarray, perimeter: np.ndarray, gamma: float, eta: float
) -> np.ndarray:
    """Eq. 8 with a given ``eta_r``: ``H = exp(-gamma * (c / p) / eta_r**2)``.

    Parameters
    ----------
    cut_cost, perimeter : (n,) float64
        Eq. 2 cut cost and boundary length of each candidate.
    gamma : float
    eta : float
        ``eta_r``, e.g. from :func:`concavity_eta` or a stored category.

    Returns
    -------
    H : (n,) float64
    """
    return np.exp(-gamma * _cut_ratio(cut_cost, perimeter) / eta**2)


def concavity_weights(
    cut_cost: np.ndarray,
    perimeter: np.ndarray,
    gamma: float = float(np.log(4.0)),
    eta_floor: float = _ETA_FLOOR,
) -> tuple[np.ndarray, float]:
    """Eq. 8: ``H = exp(-gamma * (c / p) / eta_r**2)``, ``eta_r = gamma (mu_r - sigma_r)``.

    Parameters
    ----------
    cut_cost, perimeter : (n,) float64
        Of every candidate of the category (``mu_r`` and ``sigma_r`` are taken
        over all of them).
    gamma : float
    eta_floor : float
        Lower bound on ``eta_r`` (default ``1e-3``, only to avoid dividing by zero).

    Returns
    -------
    H : (n,) float64
    eta_r : float
        After flooring (logged when the floor applies).
    """
    eta = concavity_eta(cut_cost, perimeter, gamma, eta_floor)
    return concavity_of(cut_cost, perimeter, gamma, eta), eta


def _check_match(match: str) -> None:
    if match not in MATCH_MODES:
        raise ParameterError(f"match must be one of {MATCH_MODES}, got {match!r}")


def _support_per_mesh(dh: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(n, n_mesh) float64: per row and mesh, the largest of ``dh`` over that mesh's columns.

    Parameters
    ----------
    dh : (n, sum(sizes)) float64
        ``D(S_i, S_j) H(S_j)`` for every pair, columns grouped by mesh.
    sizes : (n_mesh,) int64
        Candidates per mesh, each at least 1.
    """
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return np.maximum.reduceat(dh, starts, axis=1)


@dataclass(frozen=True)
class CategoryWeights:
    """Eq. 7 weights of every candidate of a category, with the terms that made them.

    Attributes
    ----------
    weights : list of (c_i,) float64
        Per mesh, the weight of each of its candidates.
    concavity : list of (c_i,) float64
        Per mesh, Eq. 8's H of each candidate.
    eta_r : float
    sigma_d : float
        Median closest-match distance (Eq. 9).
    """

    weights: list[np.ndarray]
    concavity: list[np.ndarray]
    eta_r: float
    sigma_d: float


def category_weights(
    candidates: Sequence[Candidates],
    lam: float = 0.1,
    gamma: float = float(np.log(4.0)),
    eta_floor: float = _ETA_FLOOR,
    match: str = "closest",
    block_rows: int | None = None,
) -> CategoryWeights:
    """Eq. 7 weights computed jointly over all meshes of a category.

    The ``n x n`` D2 distances between the category's ``n`` candidates (Eqs. 9-10)
    are never held at once: they are computed ``block_rows`` rows at a time, and
    Eq. 9's ``sigma_d`` (the median of ``n (n_mesh - 1)`` closest-match distances)
    is selected exactly from the streamed blocks (:func:`streamed_median`), so
    peak memory grows linearly with the category (``n`` candidates, not ``n**2``
    pairs) while the time stays ``O(n**2)``. The result is that of the whole
    matrix at once: every entry is the same arithmetic on the same numbers, so
    the blocks change nothing but possibly the last bit of the BLAS dot
    products (a row block is a smaller matrix product).

    Parameters
    ----------
    candidates : sequence of Candidates
        One per mesh.
    lam : float
        Eigenvalue weight of the D2 distance (paper: 0.1).
    gamma : float
        Concavity strength of Eq. 8 (paper: log 4).
    eta_floor : float
        Lower bound on Eq. 8's ``eta_r``.
    match : {"closest", "support"}
        ``"closest"`` (paper, Eq. 10): mesh ``k`` contributes ``D(S_i, S_k*) H(S_k*)``
        with ``S_k*`` its candidate closest to ``S_i`` in D2 distance.
        ``"support"`` (not in the paper): it contributes ``max_j D(S_i, S_kj) H(S_kj)``,
        its candidate that best supports ``S_i``. The D2 distances between a
        candidate and all candidates of another mesh are often nearly equal
        (synthetic mugs: 0.013-0.021 with ``sigma_d`` 0.014), so the argmin, and
        with it ``H(S_k*)``, is close to arbitrary; the maximum does not jump
        between near-ties. ``sigma_d`` is the same in both modes.
    block_rows : int, optional
        Candidates whose distances to every candidate are computed at once
        (>= 1). By default as many as keep a block near ``2**22`` distances
        (32 MB), at least 256; a value of at least the category's candidate
        count computes the whole matrix at once. Memory only: the result does
        not depend on it beyond the last bit of a dot product.

    Raises
    ------
    ParameterError
        No meshes, an unknown ``match``, a mesh without candidates or a
        ``block_rows`` below 1.
    """
    _check_match(match)
    if not candidates:
        raise ParameterError("a category needs at least one mesh")
    sizes = np.array([len(c) for c in candidates], dtype=np.int64)
    if (sizes == 0).any():
        raise ParameterError(f"meshes {np.flatnonzero(sizes == 0).tolist()} have no candidates")
    cut = np.concatenate([c.cut_cost for c in candidates])
    perim = np.concatenate([c.perimeter for c in candidates])
    area_frac = np.concatenate([c.area / c.mesh_area for c in candidates])
    H, eta = concavity_weights(cut, perim, gamma, eta_floor)

    n_mesh = len(candidates)
    if n_mesh == 1:
        weights = H * np.sqrt(area_frac) * H
        return CategoryWeights([weights], [H], eta, float("nan"))

    pool = _CandidatePool(
        hist=np.concatenate([c.d2 for c in candidates]),
        eig=np.concatenate([c.eigenvalues for c in candidates]),
        sizes=sizes,
        lam=lam,
    )
    blocks = pool.row_blocks(block_rows)
    sigma_d = streamed_median(
        lambda: (pool.closest_distances(rows)[pool.others(rows)] for rows in blocks),
        count=pool.n * (n_mesh - 1),
    )
    if sigma_d <= 0:
        sigma_d = float(np.finfo(float).eps)
    # Eq. 7's sum over the other meshes, one row block at a time.
    support = np.empty(pool.n)
    for rows in blocks:
        dist = pool.distances(rows)
        if match == "closest":
            best, best_d = _closest_per_mesh(dist, pool.starts, pool.sizes)
            term = np.exp(-(best_d**2) / (2.0 * sigma_d**2)) * H[best]
        else:
            term = _support_per_mesh(_supports(dist, H, sigma_d), pool.sizes)
        support[rows] = np.where(pool.others(rows), term, 0.0).sum(axis=1)
    weights = H * np.sqrt(area_frac) * support
    split = np.cumsum(sizes)[:-1]
    return CategoryWeights(np.split(weights, split), np.split(H, split), eta, sigma_d)


#: Distances per row block of :func:`category_weights` by default (32 MB of float64)...
_BLOCK_DISTANCES = 1 << 22
#: ...but at least this many rows: each block reads every candidate's histograms
#: once, so thinner blocks are slower (at 18,000 candidates 16 rows took 5x as long
#: per row as 512). Block sizes are multiples of 8, the row unroll of OpenBLAS's
#: matrix kernels: with one BLAS thread the blocks then reproduce the whole product
#: bit for bit (measured, OpenBLAS 0.3.31); otherwise the weights agree to about 1e-14.
_MIN_BLOCK_ROWS = 256


@dataclass(frozen=True, eq=False)
class _CandidatePool:
    """Every candidate of a category, concatenated mesh after mesh (for Eqs. 9-10 in blocks).

    Attributes
    ----------
    hist : (n, 3, b) float64
        D2 histograms.
    eig : (n, 3) float64
        Principal eigenvalues.
    sizes : (n_mesh,) int64
        Candidates per mesh, each at least 1.
    lam : float
        Eigenvalue weight of the D2 distance.
    """

    hist: np.ndarray
    eig: np.ndarray
    sizes: np.ndarray
    lam: float
    _kept: dict = field(default_factory=dict, repr=False)

    @property
    def n(self) -> int:
        return len(self.hist)

    @property
    def starts(self) -> np.ndarray:
        """(n_mesh,) int64: index of each mesh's first candidate."""
        return np.concatenate([[0], np.cumsum(self.sizes)[:-1]])

    @property
    def owner(self) -> np.ndarray:
        """(n,) int64: the mesh of each candidate."""
        return np.repeat(np.arange(len(self.sizes)), self.sizes)

    def row_blocks(self, block_rows: int | None) -> list[slice]:
        """Consecutive row ranges covering ``0..n`` of ``block_rows`` rows each (the last fewer)."""
        if block_rows is None:
            block_rows = max(_MIN_BLOCK_ROWS, _BLOCK_DISTANCES // self.n // 8 * 8)
        if isinstance(block_rows, bool) or not isinstance(block_rows, (int, np.integer)):
            raise ParameterError(f"block_rows must be an integer >= 1, got {block_rows!r}")
        if block_rows < 1:
            raise ParameterError(f"block_rows must be an integer >= 1, got {block_rows!r}")
        return [slice(a, min(a + int(block_rows), self.n)) for a in range(0, self.n, block_rows)]

    def distances(self, rows: slice) -> np.ndarray:
        """(r, n) float64: D2 distance of candidates ``rows`` to every candidate.

        The whole matrix (``rows`` all of them) is computed once and kept: one
        block is what a small category fits in, and it is asked for twice.
        """
        if rows == slice(0, self.n):
            if "whole" not in self._kept:
                self._kept["whole"] = d2_distance_matrix(
                    self.hist, self.eig, self.hist, self.eig, self.lam
                )
            return self._kept["whole"].copy()
        return d2_distance_matrix(self.hist[rows], self.eig[rows], self.hist, self.eig, self.lam)

    def closest_distances(self, rows: slice) -> np.ndarray:
        """(r, n_mesh) float64: Eq. 10's distance to the closest candidate of each mesh."""
        return np.minimum.reduceat(self.distances(rows), self.starts, axis=1)

    def others(self, rows: slice) -> np.ndarray:
        """(r, n_mesh) bool: mesh ``k`` is not the one candidate ``i`` belongs to."""
        return np.arange(len(self.sizes))[None, :] != self.owner[rows, None]


def _supports(dist: np.ndarray, H: np.ndarray, sigma_d: float) -> np.ndarray:
    """(r, n) float64: ``D(S_i, S_j) H(S_j)`` (Eq. 9 times Eq. 8) computed over ``dist`` itself.

    Parameters
    ----------
    dist : (r, n) float64
        D2 distances; overwritten.
    H : (n,) float64
        Eq. 8 concavity of each column's candidate.
    sigma_d : float
    """
    np.square(dist, out=dist)
    np.negative(dist, out=dist)
    dist /= 2.0 * sigma_d**2
    np.exp(dist, out=dist)
    dist *= H[None, :]
    return dist


def _closest_per_mesh(
    dist: np.ndarray, starts: np.ndarray, sizes: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 10 for a block of rows: per row and mesh, the closest candidate and its distance.

    Parameters
    ----------
    dist : (r, n) float64
        Distances of ``r`` candidates to every candidate, columns grouped by mesh.
    starts, sizes : (n_mesh,) int64
        First column and number of columns of each mesh (sizes at least 1).

    Returns
    -------
    best : (r, n_mesh) int64
        Column of the closest candidate of each mesh; the first one on ties, as
        ``argmin`` picks.
    best_d : (r, n_mesh) float64
        Its distance.
    """
    best_d = np.minimum.reduceat(dist, starts, axis=1)
    at_min = dist == np.repeat(best_d, sizes, axis=1)
    columns = np.where(at_min, np.arange(dist.shape[1])[None, :], dist.shape[1])
    return np.minimum.reduceat(columns, starts, axis=1), best_d


#: Most values :func:`streamed_median` gathers at once (32 MB of float64).
_MEDIAN_GATHER = 1 << 22

#: Bits of a value's float64 pattern :func:`streamed_median` resolves per counting pass.
_RADIX_BITS = 16


def streamed_median(
    blocks: Callable[[], Iterable[np.ndarray]], count: int, gather: int | None = None
) -> float:
    """``np.median`` of every value a re-playable stream yields, without holding them all.

    Exact radix selection on the values' bit patterns (for non-negative floats
    their order as unsigned integers is their numeric order): each pass over
    the stream counts, among the values sharing the bits resolved so far, the
    next ``16`` bits, until the values left around the middle rank number at
    most ``gather``; one more pass gathers those and picks the middle one (or
    the mean of the middle two, as ``np.median`` does). With
    ``count <= gather`` that is a single pass. Memory: ``2**16`` counters and
    at most ``gather`` values, whatever ``count``.

    Parameters
    ----------
    blocks : callable
        Each call returns an iterable over the same 1-d float64 arrays, in any
        order, non-negative and not NaN (e.g. distances recomputed block by block).
    count : int
        How many values the stream holds in all (>= 1).
    gather : int, optional
        Most values gathered at once (>= 1); default ``2**22`` (32 MB).

    Returns
    -------
    float

    Raises
    ------
    ParameterError
        ``count`` or ``gather`` below 1, or the stream does not hold ``count`` values.
    """
    gather = _MEDIAN_GATHER if gather is None else gather
    if count < 1 or gather < 1:
        raise ParameterError(
            f"streamed_median needs count >= 1 and gather >= 1, got {count}, {gather}"
        )
    ranks = sorted({(count - 1) // 2, count // 2})
    # Per middle rank: [resolved bits, their value, rank among the values sharing them,
    # how many share them]; both ranks usually share every pass.
    states = [[0, 0, r, count] for r in ranks]
    while True:
        todo = {(known, prefix) for known, prefix, _, held in states if known < 64}
        if not todo:
            break
        gathering = {key for key in todo if _held(states, key) <= gather}
        counters = {key: np.zeros(1 << _RADIX_BITS, dtype=np.int64) for key in todo - gathering}
        gathered: dict[tuple[int, int], list[np.ndarray]] = {key: [] for key in gathering}
        seen = 0
        for values in blocks():
            keys = (np.asarray(values, dtype=np.float64).ravel() + 0.0).view(np.uint64)
            seen += len(keys)
            for known, prefix in todo:
                mine = keys if known == 0 else keys[(keys >> np.uint64(64 - known)) == prefix]
                if (known, prefix) in gathering:
                    gathered[known, prefix].append(mine)
                else:
                    digit = (mine >> np.uint64(64 - known - _RADIX_BITS)) & np.uint64(0xFFFF)
                    counters[known, prefix] += np.bincount(
                        digit.astype(np.int64), minlength=1 << _RADIX_BITS
                    )
        if seen != count:
            raise ParameterError(f"streamed_median: the stream held {seen} values, not {count}")
        for state in states:
            key = (state[0], state[1])
            if key in gathering:
                chosen = np.concatenate(gathered[key])
                state[1] = int(np.partition(chosen, state[2])[state[2]])
                state[0] = 64
            elif key in counters:
                cum = np.cumsum(counters[key])
                digit = int(np.searchsorted(cum, state[2], side="right"))
                state[2] -= int(cum[digit - 1]) if digit else 0
                state[3] = int(counters[key][digit])
                state[0] += _RADIX_BITS
                state[1] = (state[1] << _RADIX_BITS) | digit
    middle = np.array([s[1] for s in states], dtype=np.uint64).view(np.float64)
    return float(middle[0]) if len(middle) == 1 else float((middle[0] + middle[1]) / 2.0)


def _held(states: list[list[int]], key: tuple[int, int]) -> int:
    """How many values share the resolved bits ``key`` (from whichever state has them)."""
    return next(held for known, prefix, _, held in states if (known, prefix) == key)


#: The arrays :class:`CategoryReference` keeps per mesh (keys of :meth:`~CategoryReference.mesh_arrays`).
REFERENCE_ARRAYS = ("d2", "eigenvalues", "concavity")


def _reference_array(value, field: str, k: int, ndim: int) -> np.ndarray:
    """``value`` as a float64 array of ``ndim`` dimensions with finite entries, else ParameterError."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != ndim or len(a) == 0:
        raise ParameterError(
            f"CategoryReference.{field}[{k}] must be a non-empty {ndim}-d array, "
            f"got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"CategoryReference.{field}[{k}] has non-finite entries")
    return a


@dataclass(frozen=True, eq=False)
class CategoryReference:
    """What a later mesh is weighted against (Eqs. 7-10): a segmented category's candidates.

    Attributes
    ----------
    d2 : list of (c_k, 3, b) float64
        Per reference mesh ``k``, the three D2 histograms of each of its candidates
        (every mesh the same ``b``).
    eigenvalues : list of (c_k, 3) float64
        Per mesh, the unscaled principal eigenvalues of each candidate.
    concavity : list of (c_k,) float64
        Per mesh, Eq. 8's ``H`` of each candidate (computed with ``eta_r``).
    eta_r : float
        The category's Eq. 8 ``eta_r`` (after flooring), positive.
    sigma_d : float
        The category's Eq. 9 ``sigma_d``, positive; NaN for a category of one mesh
        (no between-mesh match was measured), see :func:`reference_weights`.

    Raises
    ------
    ParameterError
        On construction, naming the field: shapes that disagree, no meshes, a
        mesh without candidates, non-finite entries or a bad ``eta_r``/``sigma_d``.
    """

    d2: list[np.ndarray]
    eigenvalues: list[np.ndarray]
    concavity: list[np.ndarray]
    eta_r: float
    sigma_d: float

    def __post_init__(self) -> None:
        n = len(self.d2)
        if n == 0:
            raise ParameterError("CategoryReference.d2: a reference needs at least one mesh")
        for name in ("eigenvalues", "concavity"):
            if len(getattr(self, name)) != n:
                raise ParameterError(
                    f"CategoryReference.{name} has {len(getattr(self, name))} meshes, d2 has {n}"
                )
        d2 = [_reference_array(a, "d2", k, 3) for k, a in enumerate(self.d2)]
        eig = [_reference_array(a, "eigenvalues", k, 2) for k, a in enumerate(self.eigenvalues)]
        conc = [_reference_array(a, "concavity", k, 1) for k, a in enumerate(self.concavity)]
        bins = d2[0].shape[2]
        for k in range(n):
            c = len(d2[k])
            if d2[k].shape[1:] != (3, bins):
                raise ParameterError(
                    f"CategoryReference.d2[{k}] must be (c, 3, {bins}), got {d2[k].shape}"
                )
            if eig[k].shape != (c, 3):
                raise ParameterError(
                    f"CategoryReference.eigenvalues[{k}] must be ({c}, 3), got {eig[k].shape}"
                )
            if conc[k].shape != (c,):
                raise ParameterError(
                    f"CategoryReference.concavity[{k}] must be ({c},), got {conc[k].shape}"
                )
        eta_r, sigma_d = float(self.eta_r), float(self.sigma_d)
        if not (np.isfinite(eta_r) and eta_r > 0):
            raise ParameterError(f"CategoryReference.eta_r must be finite and > 0, got {eta_r!r}")
        if not (np.isnan(sigma_d) or (np.isfinite(sigma_d) and sigma_d > 0)):
            raise ParameterError(
                f"CategoryReference.sigma_d must be finite and > 0 or NaN, got {sigma_d!r}"
            )
        object.__setattr__(self, "d2", d2)
        object.__setattr__(self, "eigenvalues", eig)
        object.__setattr__(self, "concavity", conc)
        object.__setattr__(self, "eta_r", eta_r)
        object.__setattr__(self, "sigma_d", sigma_d)

    @property
    def n_meshes(self) -> int:
        return len(self.d2)

    @property
    def n_bins(self) -> int:
        """``b``, the bins of every D2 histogram."""
        return self.d2[0].shape[2]

    def mesh_arrays(self, k: int) -> dict[str, np.ndarray]:
        """Mesh ``k``'s arrays: ``{"d2": (c_k, 3, b), "eigenvalues": (c_k, 3), "concavity": (c_k,)}``.

        All float64; what the service stores per mesh (``segmentations.candidates``).
        """
        return {
            "d2": self.d2[k],
            "eigenvalues": self.eigenvalues[k],
            "concavity": self.concavity[k],
        }

    @classmethod
    def from_mesh_arrays(
        cls, arrays: Sequence[Mapping[str, np.ndarray]], eta_r: float, sigma_d: float
    ) -> CategoryReference:
        """The reference of meshes given by their :meth:`mesh_arrays` (e.g. read back from a store).

        Parameters
        ----------
        arrays : sequence of mapping
            One per mesh, with the keys ``"d2"``, ``"eigenvalues"``, ``"concavity"``
            (shapes as in :meth:`mesh_arrays`; extra keys are ignored).
        eta_r, sigma_d : float
            The category's (``sigma_d`` NaN for a one-mesh category).
        """
        for k, mesh in enumerate(arrays):
            missing = [name for name in REFERENCE_ARRAYS if name not in mesh]
            if missing:
                raise ParameterError(f"reference mesh {k} lacks the array(s) {', '.join(missing)}")
        return cls(
            d2=[m["d2"] for m in arrays],
            eigenvalues=[m["eigenvalues"] for m in arrays],
            concavity=[m["concavity"] for m in arrays],
            eta_r=eta_r,
            sigma_d=sigma_d,
        )


def closest_match_distances(
    hist: np.ndarray, eig: np.ndarray, reference: CategoryReference, lam: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 10 against a reference: per segment and reference mesh, the closest candidate.

    Parameters
    ----------
    hist : (n, 3, b) float64
        D2 histograms of the segments to match.
    eig : (n, 3) float64
        Their principal eigenvalues.
    reference : CategoryReference
    lam : float
        Eigenvalue weight of the D2 distance.

    Returns
    -------
    best_d : (n, n_meshes) float64
        Distance to ``S_k*``, the closest candidate of reference mesh ``k``.
    best_h : (n, n_meshes) float64
        Its Eq. 8 ``H``.
    """
    dist = d2_distance_matrix(
        hist, eig, np.concatenate(reference.d2), np.concatenate(reference.eigenvalues), lam
    )
    sizes = np.array([len(h) for h in reference.concavity])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    best = np.stack(
        [
            starts[k] + np.argmin(dist[:, starts[k] : starts[k] + sizes[k]], axis=1)
            for k in range(len(sizes))
        ],
        axis=1,
    )
    return np.take_along_axis(dist, best, axis=1), np.concatenate(reference.concavity)[best]


def reference_weights(
    candidates: Candidates,
    reference: CategoryReference,
    lam: float = 0.1,
    gamma: float = float(np.log(4.0)),
    match: str = "closest",
) -> np.ndarray:
    """Eq. 7 weights of a new mesh's candidates against an already-segmented category::

        w(S_i) = H(S_i) * sqrt(A(S_i) / A(M)) * sum_k D(S_i, S_k*) H(S_k*)

    ``H(S_i)`` is Eq. 8 with the reference's ``eta_r``; the sum runs over every
    reference mesh ``k`` (the new mesh is not one of them), ``S_k*`` its candidate
    closest by :func:`segxfer.d2.d2_distance_matrix` (Eq. 10) and ``D`` Eq. 9 with
    the reference's ``sigma_d``; ``H(S_k*)`` is the stored concavity. For the same
    set of meshes this equals what :func:`category_weights` gives the new mesh.

    When ``reference.sigma_d`` is NaN (the category had one mesh, so no
    between-mesh distance was measured) no ``D`` can be formed and the one-mesh
    rule of :func:`category_weights` applies: the sum is replaced by ``H(S_i)``
    (``S_i`` matched with itself, ``D = 1``), i.e. ``w = H**2 sqrt(A / A(M))``.

    Parameters
    ----------
    candidates : Candidates
        Of the new mesh (their D2 histograms must have the reference's bins).
    reference : CategoryReference
    lam : float
        Eigenvalue weight of the D2 distance (the category's; paper: 0.1).
    gamma : float
        Concavity strength of Eq. 8 (the category's; paper: log 4).
    match : {"closest", "support"}
        How each reference mesh's term is picked, as in :func:`category_weights`
        (the category's; paper: ``"closest"``).

    Returns
    -------
    weights : (c,) float64
    """
    _check_match(match)
    if candidates.d2.shape[1:] != (3, reference.n_bins):
        raise ParameterError(
            f"candidates.d2 must be (c, 3, {reference.n_bins}) like the reference's, "
            f"got {candidates.d2.shape}"
        )
    H = concavity_of(candidates.cut_cost, candidates.perimeter, gamma, reference.eta_r)
    local = H * np.sqrt(candidates.area / candidates.mesh_area)
    if np.isnan(reference.sigma_d):
        log.info("reference sigma_d is NaN (one-mesh category): one-mesh rule of Eq. 7")
        return local * H
    if match == "support":
        dist = d2_distance_matrix(
            candidates.d2,
            candidates.eigenvalues,
            np.concatenate(reference.d2),
            np.concatenate(reference.eigenvalues),
            lam,
        )
        dh = (
            np.exp(-(dist**2) / (2.0 * reference.sigma_d**2))
            * np.concatenate(reference.concavity)[None, :]
        )
        sizes = np.array([len(h) for h in reference.concavity])
        return local * _support_per_mesh(dh, sizes).sum(axis=1)
    best_d, best_h = closest_match_distances(candidates.d2, candidates.eigenvalues, reference, lam)
    D = np.exp(-(best_d**2) / (2.0 * reference.sigma_d**2))
    return local * (D * best_h).sum(axis=1)


def distinct_cover_rows(face_membership: np.ndarray) -> np.ndarray:
    """Collapse the per-face exact-cover rows to their distinct patterns.

    Parameters
    ----------
    face_membership : (m, c) bool
        Which candidates cover each face.

    Returns
    -------
    rows : (r, c) bool
        The distinct rows (for a laminar candidate family, one per refined segment).
    """
    packed = np.packbits(face_membership, axis=1)
    _, first = np.unique(packed, axis=0, return_index=True)
    return face_membership[np.sort(first)]


def solve_cover_lp(rows: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """LP relaxation of the exact cover: ``max w.x, rows @ x = 1, 0 <= x <= 1`` (HiGHS).

    Parameters
    ----------
    rows : (r, c) bool
    weights : (c,) float64

    Returns
    -------
    x : (c,) float64
    """
    w = np.asarray(weights, dtype=np.float64)
    # HiGHS ignores objective coefficients below ~1e-7: rescale (the optimum is unchanged).
    top = float(np.abs(w).max()) if len(w) else 0.0
    res = linprog(
        -(w / top if top > 0 else w),
        A_eq=rows.astype(np.float64),
        b_eq=np.ones(len(rows)),
        bounds=(0.0, 1.0),
        method="highs",
    )
    if res.status != 0:
        raise SegxferError(f"segment selection LP failed: {res.message}")
    return np.clip(res.x, 0.0, 1.0)


def round_selection(x: np.ndarray, weights: np.ndarray, membership: np.ndarray) -> np.ndarray:
    """Eq. 13 iterative rounding.

    Repeatedly snap the largest remaining indicator to 1 (ties: larger weight,
    then lower index) and drop every remaining candidate overlapping it. Since
    the refined segments are candidates themselves, the result is an exact cover.

    Parameters
    ----------
    x : (c,) float64
        LP solution.
    weights : (c,) float64
    membership : (c, k) bool
        Candidates over refined segments.

    Returns
    -------
    selected : (s,) int64
        Candidate indices, in the order they were snapped.
    """
    order = np.lexsort((np.arange(len(x)), -weights, -x))
    remaining = np.ones(len(x), dtype=bool)
    chosen = []
    for i in order.tolist():
        if not remaining[i]:
            continue
        chosen.append(i)
        remaining &= ~(membership @ membership[i])
    return np.asarray(chosen, dtype=np.int64)


def select_segments(candidates: Candidates, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve and round one mesh's LP.

    Returns
    -------
    selected : (s,) int64
        Chosen candidate indices.
    x : (c,) float64
        The LP solution before rounding.
    """
    rows = distinct_cover_rows(candidates.face_membership())
    x = solve_cover_lp(rows, weights)
    return round_selection(x, weights, candidates.membership), x


def merge_flat_boundaries(
    groups: np.ndarray, base_cost: np.ndarray, base_length: np.ndarray, threshold: float
) -> np.ndarray:
    """Merge selected segments across boundaries that are not concave (not in the paper).

    The boundary between two adjacent segments has a mean Eq. 1 cost per unit
    length in ``[0, 1]``: near 0 along a concave crease, 1 where the surface is
    flat or convex. Repeatedly merge the adjacent pair whose boundary ratio is
    highest while it exceeds ``threshold``. The LP of Section IV rewards splitting
    (``sum sqrt(A)`` grows with every cut), and its D2 term cannot tell a cup's
    body from patches of it; this pass removes the cuts no person would make.

    Parameters
    ----------
    groups : (s, k) bool
        Selected segments as unions of base segments (an exact cover).
    base_cost, base_length : (k, k) float64
        Boundary cost and length between base segments.
    threshold : float
        Boundaries with ratio above it are removed (1 or more disables).

    Returns
    -------
    groups : (s', k) bool
        A coarser exact cover, rows in order of their first base segment.
    """
    groups = np.asarray(groups, dtype=bool)
    while len(groups) > 1:
        g = groups.astype(np.float64)
        cost = g @ base_cost @ g.T
        length = g @ base_length @ g.T
        np.fill_diagonal(length, 0.0)
        ratio = np.where(length > 0, cost / np.where(length > 0, length, 1.0), -np.inf)
        a, b = np.unravel_index(np.argmax(ratio), ratio.shape)
        if ratio[a, b] <= threshold:
            break
        merged = groups[a] | groups[b]
        keep = np.ones(len(groups), dtype=bool)
        keep[[a, b]] = False
        groups = np.vstack([groups[keep], merged[None]])
    return groups[np.argsort(np.argmax(groups, axis=1), kind="stable")]
