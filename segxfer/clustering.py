"""Segment clustering with a Gaussian mixture over D2 descriptors (paper Section V).

Every segment of a category gets one vector, its three normalized 128-bin D2
histograms concatenated (384 values, see :mod:`segxfer.d2`), and a Gaussian
mixture with ``g`` components is fitted to all of them; each segment goes to
its most probable component. As in the paper, ``g`` defaults to the mean
number of segments per mesh (rounded half up, clamped to ``[1, n]``).

Choice of model
---------------
The paper fits a full-covariance mixture to the raw 384-d vectors. With the
25 to 100 segments of a category that is no density model at all: each
384 x 384 covariance is estimated from a handful of points and is singular
without ``reg_covar`` (a relative 1e-14 is enough to make it fit), about 100
of the 384 bins are zero for every segment (distances beyond the histogram
range), and per-bin variances are tiny (about 1e-5: each 128-bin block sums
to 1), so an absolute ``reg_covar`` means something different for every
transform. EM then stops after one or two iterations, next to its k-means
start, and the labels barely depend on the covariance model or on
``reg_covar`` (1e-14 to 0.3): the paper's clustering is in effect k-means
with ``g`` clusters, and
as ``g`` (mean segments per mesh) over-counts part *types* (5 segments but 3
types on pliers, 5 and 2 on tables) it splits jaws, handles and legs into
several clusters. Here, instead:

1. ``transform="sqrt"``: the element-wise square root of the histograms (the
   Hellinger embedding: Euclidean distance between square roots is the
   Hellinger distance between histograms), which evens out the variances of
   heavy and sparse bins.
2. ``n_components=3``: the vectors are centred and projected on their first
   three principal axes (an SVD of the vectors being clustered), which hold
   78 to 89% of the variance on the synthetic categories.
3. ``covariance_type="diag"`` with a *relative* ``reg_covar=0.2``: the value
   added to each covariance's diagonal is ``reg_covar`` times the mean
   per-feature variance of the projected vectors, independent of transform
   and units. This floor is what makes an over-estimated ``g`` harmless: a
   component cannot shrink onto two or three segments, so the components
   that the data do not need end up with no members (of the 5 components of
   a pliers category typically 4 are used, of a table's 3).

Figures from ``python benchmarks/clustering.py --seeds 0,1,2,3,4,5
--gmm-seeds 3`` (12 meshes per category) / ``--meshes 20 --seeds 10,11,12
--gmm-seeds 3``, segmentation with the default ``SegmentationParams`` as of
2026-12-14. Each is the mean over categories and mixture seeds of the
adjusted Rand index (ARI) of the clusters against each segment's part type
(the type of most of its faces; both jaws of a plier are one type, both
handles another), with ``g`` = mean segments per mesh; homogeneity is 1 when
no cluster mixes part types. Each cell reads "12 meshes / 20 meshes":

=========================================  =========  =========  =========  =========  ===========
preprocessing, covariance, reg_covar       mug        pliers     table      mean ARI   homogeneity
=========================================  =========  =========  =========  =========  ===========
paper: raw 384-d, full, 1e-14 (to 0.3)     0.99/0.98  0.53/0.64  0.27/0.29  0.60/0.64  0.93/0.94
sqrt 384-d, full, 0.01                     0.97/1.00  0.56/0.64  0.31/0.36  0.62/0.67  0.93/0.95
standardized 384-d, diag, 0.1              1.00/1.00  0.44/0.51  0.49/0.54  0.64/0.68  0.90/0.89
sqrt + PCA 10, diag, 0.3                   1.00/1.00  0.61/0.69  0.66/0.51  0.76/0.73  0.94/0.95
sqrt + PCA 3, diag, 0.01                   0.97/1.00  0.60/0.58  0.38/0.33  0.65/0.64  0.93/0.94
sqrt + PCA 3, diag, 0.1                    1.00/1.00  0.65/0.71  0.82/0.64  0.82/0.79  0.94/0.95
**sqrt + PCA 3, diag, 0.2 (default)**      1.00/1.00  0.67/0.76  0.93/0.97  0.86/0.91  0.92/0.93
sqrt + PCA 3, tied, 0.2                    1.00/1.00  0.71/0.75  0.97/0.81  0.89/0.85  0.93/0.93
sqrt + PCA 2, full, 0.1                    1.00/1.00  0.68/0.73  0.97/0.95  0.88/0.89  0.92/0.92
raw + PCA 3, diag, 0.3                     1.00/1.00  0.69/0.78  0.96/0.96  0.88/0.91  0.94/0.93
sqrt + PCA 2, full, 0.3                    1.00/1.00  0.36/0.37  0.98/0.99  0.78/0.79  0.80/0.80
=========================================  =========  =========  =========  =========  ===========

Eight settings, all with 2 to 5 principal axes and a relative ``reg_covar``
of 0.1 to 0.3, lie between 0.882 and 0.897 in the mean of the two runs and
within 0.04 of the best in either run; their order changes from run to run,
so they are tied within the noise. The default is one of them that was near
the top in every run (and in a third experiment on an earlier version of
the segmentation), and it has the best worst single run of the eight (ARI
0.52); 3 axes rather than 2 leave room for categories with more part types. Stronger regularization scores higher on
tables but only by merging unlike parts (last row: jaws with handles,
homogeneity 0.80); the paper prefers too many clusters to mixed ones,
because a mixed cluster transfers grasps to the wrong part. When ``g`` is
the true number of part types, the paper's literal setting clusters as well
as the default (mean ARI 0.90/0.92 against 0.89/0.92): the gain is entirely
in coping with an over-estimated ``g``. Pliers are the weak spot either way,
because the segmentation sometimes merges a jaw or handle with the hinge and
because a jaw's D2 histograms lie close to a handle's.

``predict`` / ``predict_proba`` classify the segments of a mesh added later
into the fitted clusters without refitting; :meth:`SegmentClusters.to_arrays`
and :meth:`SegmentClusters.from_arrays` store and restore a fit as plain
arrays (``numpy.savez`` without pickle), and prediction is computed from
those arrays alone.

Example
-------
>>> from segxfer.datasets.synthetic import make_category
>>> from segxfer.segmentation import segment_category
>>> mugs = make_category("mug", 6, seed=0)
>>> seg = segment_category(mugs, seed=0)
>>> X, mesh_index, segment_index = segment_vectors(seg)
>>> clusters = cluster_segments(X, mesh_index=mesh_index, seed=0)
>>> clusters.n_clusters
2
"""

from __future__ import annotations

import logging
import math
import numbers
import warnings
from dataclasses import dataclass, replace

import numpy as np

from segxfer._validation import check_int_seed
from segxfer.errors import ParameterError

__all__ = [
    "COVARIANCE_TYPES",
    "TRANSFORMS",
    "SegmentClusters",
    "capped_assignment",
    "cluster_segments",
    "default_n_clusters",
    "segment_vectors",
    "typical_counts",
]

log = logging.getLogger(__name__)

#: Covariance models of :class:`sklearn.mixture.GaussianMixture`.
COVARIANCE_TYPES = ("full", "tied", "diag", "spherical")

#: Element-wise transforms applied before the optional PCA projection.
#: ``"sqrt"``: square root (Hellinger); ``"standardize"``: zero mean and unit
#: variance per feature (features that never vary are only centred);
#: ``"sqrt-standardize"``: both, in that order; ``"none"``: the raw vectors.
TRANSFORMS = ("none", "sqrt", "standardize", "sqrt-standardize")

_FORMAT_VERSION = 1
_LOG_2PI = math.log(2.0 * math.pi)
#: A feature whose standard deviation is below this fraction of the largest is "constant".
_CONSTANT_FEATURE = 1e-12


# --------------------------------------------------------------------------------------
# Input helpers
# --------------------------------------------------------------------------------------


def segment_vectors(segmentation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The clustering vector of every segment of a category, meshes in order.

    Parameters
    ----------
    segmentation : segxfer.segmentation.CategorySegmentation
        Anything with ``meshes[i].segments[j].descriptor``.

    Returns
    -------
    X : (n, d) float64
        ``X[r]`` is the descriptor of segment ``segment_index[r]`` of mesh
        ``mesh_index[r]`` (``d = 384`` with the default 128-bin histograms).
    mesh_index : (n,) int64
    segment_index : (n,) int64
    """
    meshes = list(segmentation.meshes)
    counts = np.array([len(m.segments) for m in meshes], dtype=np.int64)
    if counts.sum() == 0:
        raise ParameterError("segmentation has no segments to cluster")
    descriptors = [np.asarray(s.descriptor, dtype=np.float64) for m in meshes for s in m.segments]
    lengths = {d.shape for d in descriptors}
    if len(lengths) != 1 or len(next(iter(lengths))) != 1:
        raise ParameterError(
            f"segmentation: segment descriptors must be 1-D and of one length, got shapes {sorted(lengths)}"
        )
    X = np.stack(descriptors)
    mesh_index = np.repeat(np.arange(len(meshes), dtype=np.int64), counts)
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    segment_index = np.arange(len(X), dtype=np.int64) - starts
    return X, mesh_index, segment_index


def default_n_clusters(mesh_index: np.ndarray, n_samples: int | None = None) -> int:
    """The paper's ``g``: mean segments per mesh, rounded half up, clamped to ``[1, n]``.

    Parameters
    ----------
    mesh_index : (n,) int64
        The mesh of each segment (any integer ids; each distinct id is a mesh).
    n_samples : int, optional
        Number of segments; defaults to ``len(mesh_index)``.

    Returns
    -------
    int
    """
    mesh_index = _check_mesh_index(mesh_index, n_samples)
    n = len(mesh_index)
    mean = n / len(np.unique(mesh_index))
    return int(np.clip(math.floor(mean + 0.5), 1, n))


def _check_matrix(X, name: str, n_features: int | None = None) -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise ParameterError(f"{name} must be a non-empty 2-D array (n, d), got shape {X.shape}")
    if n_features is not None and X.shape[1] != n_features:
        raise ParameterError(f"{name} must have {n_features} columns, got shape {X.shape}")
    if not (np.issubdtype(X.dtype, np.floating) or np.issubdtype(X.dtype, np.integer)):
        raise ParameterError(f"{name} must be numeric, got dtype {X.dtype}")
    X = X.astype(np.float64, copy=False)
    if not np.isfinite(X).all():
        raise ParameterError(f"{name} contains NaN or infinite values")
    return X


def _check_mesh_index(mesh_index, n_samples: int | None) -> np.ndarray:
    mesh_index = np.asarray(mesh_index)
    if mesh_index.ndim != 1 or len(mesh_index) == 0:
        raise ParameterError(
            f"mesh_index must be a non-empty 1-D array (n,), got shape {mesh_index.shape}"
        )
    if not np.issubdtype(mesh_index.dtype, np.integer):
        raise ParameterError(f"mesh_index must hold integers, got dtype {mesh_index.dtype}")
    if n_samples is not None and len(mesh_index) != n_samples:
        raise ParameterError(
            f"mesh_index must have one entry per row of X ({n_samples}), got {len(mesh_index)}"
        )
    return mesh_index.astype(np.int64, copy=False)


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


# --------------------------------------------------------------------------------------
# Gaussian log-densities from plain arrays (no sklearn object needed to predict)
# --------------------------------------------------------------------------------------


def _log_gaussian(
    Z: np.ndarray, means: np.ndarray, precisions_cholesky: np.ndarray, covariance_type: str
) -> np.ndarray:
    """(k, g) log N(z | mean_c, cov_c), from the Cholesky factors of the precisions.

    ``precisions_cholesky`` has sklearn's shapes: full (g, p, p), tied (p, p),
    diag (g, p), spherical (g,); ``P P^T`` is the precision matrix.
    """
    p = Z.shape[1]
    P = precisions_cholesky
    if covariance_type == "full":
        y = np.einsum("kp,gpq->kgq", Z, P) - np.einsum("gp,gpq->gq", means, P)[None]
        log_det = np.log(np.diagonal(P, axis1=1, axis2=2)).sum(axis=1)
    elif covariance_type == "tied":
        y = (Z @ P)[:, None, :] - (means @ P)[None]
        log_det = np.full(len(means), np.log(np.diag(P)).sum())
    elif covariance_type == "diag":
        y = (Z[:, None, :] - means[None]) * P[None]
        log_det = np.log(P).sum(axis=1)
    else:  # spherical
        y = (Z[:, None, :] - means[None]) * P[None, :, None]
        log_det = p * np.log(P)
    return -0.5 * (p * _LOG_2PI + np.einsum("kgq,kgq->kg", y, y)) + log_det[None]


# --------------------------------------------------------------------------------------
# The result
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SegmentClusters:
    """A fitted segment clustering: labels, preprocessing and mixture as plain arrays.

    Attributes
    ----------
    labels : (n,) int64
        Cluster of each clustered segment, ``0..n_clusters-1``. Clusters are
        numbered by their lowest member; a component with no member (possible
        when ``g`` over-estimates the parts) comes after all others.
    n_clusters : int
        ``g``, the number of mixture components (empty ones included).
    covariance_type : str
        One of :data:`COVARIANCE_TYPES`.
    transform : str
        One of :data:`TRANSFORMS`.
    reg_covar : float
        Relative regularization as given to :func:`cluster_segments`.
    reg_covar_absolute : float
        The value actually added to the covariance diagonals (in projected units).
    n_features : int
        ``d``, length of the input vectors.
    center : (d,) float64 or None
        Subtracted after the element-wise transform (``"standardize"`` only).
    scale : (d,) float64 or None
        Divided by after centring (``"standardize"`` only; 1 for constant features).
    pca_mean : (d,) float64 or None
        Subtracted before projecting (``None`` without PCA).
    pca_components : (p, d) float64 or None
        Rows are the principal axes, largest variance first; each is signed so
        that its largest-magnitude entry is positive (``None`` without PCA).
    weights : (g,) float64
        Mixture weights.
    means : (g, p) float64
        Component means in projected space (``p = d`` without PCA).
    covariances : ndarray
        sklearn's shapes: full (g, p, p), tied (p, p), diag (g, p), spherical (g,).
    precisions_cholesky : ndarray
        Cholesky factors of the precisions, shapes as ``covariances``.
    converged : bool
    n_iter : int
    lower_bound : float
        Per-sample log-likelihood lower bound of the best EM run.
    per_mesh : (g,) int64 or None
        Not in the paper: the most segments one mesh puts in each cluster (the
        typical count of the fit, see :func:`cluster_segments`'s ``balance``);
        :meth:`predict` with ``mesh_index`` moves a mesh's extra segments to
        their next most probable cluster. None: no cap (the paper).
    """

    labels: np.ndarray
    n_clusters: int
    covariance_type: str
    transform: str
    reg_covar: float
    reg_covar_absolute: float
    n_features: int
    center: np.ndarray | None
    scale: np.ndarray | None
    pca_mean: np.ndarray | None
    pca_components: np.ndarray | None
    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    precisions_cholesky: np.ndarray
    converged: bool
    n_iter: int
    lower_bound: float
    per_mesh: np.ndarray | None = None

    # ---- summaries ---------------------------------------------------------------

    @property
    def cluster_sizes(self) -> np.ndarray:
        """(g,) int64: members of each cluster among the clustered segments."""
        return np.bincount(self.labels, minlength=self.n_clusters).astype(np.int64)

    def members(self, cluster: int) -> np.ndarray:
        """(s,) int64: rows of the clustered ``X`` that belong to ``cluster``, ascending."""
        if not _is_int(cluster) or not 0 <= cluster < self.n_clusters:
            raise ParameterError(
                f"cluster must be an integer in [0, {self.n_clusters - 1}], got {cluster!r}"
            )
        return np.flatnonzero(self.labels == cluster).astype(np.int64)

    # ---- prediction --------------------------------------------------------------

    def project(self, X: np.ndarray) -> np.ndarray:
        """Apply the fitted preprocessing.

        Parameters
        ----------
        X : (k, d) float64
            Descriptors, as returned by :func:`segment_vectors`.

        Returns
        -------
        Z : (k, p) float64
        """
        X = _check_matrix(X, "X", self.n_features)
        return _apply_preprocessing(
            X, self.transform, self.center, self.scale, self.pca_mean, self.pca_components
        )

    def _log_resp_unnormalized(self, X: np.ndarray) -> np.ndarray:
        Z = self.project(X)
        log_prob = _log_gaussian(Z, self.means, self.precisions_cholesky, self.covariance_type)
        with np.errstate(divide="ignore"):
            return log_prob + np.log(self.weights)[None]

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """(k,) float64: log-likelihood of each segment under the mixture (projected space).

        Parameters
        ----------
        X : (k, d) float64
        """
        w = self._log_resp_unnormalized(X)
        top = w.max(axis=1)
        return top + np.log(np.exp(w - top[:, None]).sum(axis=1))

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(k, g) float64: posterior probability of each cluster for each segment.

        Parameters
        ----------
        X : (k, d) float64
            Descriptors of new segments (e.g. of a mesh added after fitting).
        """
        w = self._log_resp_unnormalized(X)
        w = np.exp(w - w.max(axis=1, keepdims=True))
        return w / w.sum(axis=1, keepdims=True)

    def predict(self, X: np.ndarray, mesh_index: np.ndarray | None = None) -> np.ndarray:
        """(k,) int64: most probable cluster of each segment, without refitting.

        Parameters
        ----------
        X : (k, d) float64
            Descriptors of new segments (e.g. of a mesh added after fitting).
        mesh_index : (k,) int64, optional
            The mesh of each segment. With :attr:`per_mesh` set, no mesh puts more
            than ``per_mesh[c]`` segments in cluster ``c``: the most probable ones
            stay, the others go to their next most probable cluster with room
            (:func:`capped_assignment`).
        """
        log_resp = self._log_resp_unnormalized(X)
        if self.per_mesh is None or mesh_index is None:
            return np.argmax(log_resp, axis=1).astype(np.int64)
        mesh_index = _check_mesh_index(mesh_index, len(log_resp))
        labels = np.empty(len(log_resp), dtype=np.int64)
        for m in np.unique(mesh_index):
            rows = np.flatnonzero(mesh_index == m)
            labels[rows] = capped_assignment(log_resp[rows], self.per_mesh)
        return labels

    # ---- portable storage ----------------------------------------------------------

    _ARRAYS = ("labels", "weights", "means", "covariances", "precisions_cholesky")
    _OPTIONAL = ("center", "scale", "pca_mean", "pca_components")
    _OPTIONAL_INT = ("per_mesh",)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every field as a numpy array (0-d for scalars, unicode for strings).

        Safe for ``numpy.savez`` / ``numpy.load(allow_pickle=False)``; unused
        preprocessing arrays are left out. Restore with :meth:`from_arrays`.
        """
        out: dict[str, np.ndarray] = {
            "format_version": np.array(_FORMAT_VERSION, dtype=np.int64),
            "n_clusters": np.array(self.n_clusters, dtype=np.int64),
            "covariance_type": np.array(self.covariance_type),
            "transform": np.array(self.transform),
            "reg_covar": np.array(self.reg_covar, dtype=np.float64),
            "reg_covar_absolute": np.array(self.reg_covar_absolute, dtype=np.float64),
            "n_features": np.array(self.n_features, dtype=np.int64),
            "converged": np.array(self.converged, dtype=bool),
            "n_iter": np.array(self.n_iter, dtype=np.int64),
            "lower_bound": np.array(self.lower_bound, dtype=np.float64),
        }
        for name in self._ARRAYS + self._OPTIONAL + self._OPTIONAL_INT:
            value = getattr(self, name)
            if value is not None:
                out[name] = np.array(value, copy=True)
        return out

    @classmethod
    def from_arrays(cls, arrays) -> SegmentClusters:
        """Rebuild from :meth:`to_arrays` output (any mapping, e.g. an ``NpzFile``).

        Raises
        ------
        ParameterError
            If a required key is missing, the format version is unknown, or
            the arrays' shapes do not fit together.
        """
        required = (
            "format_version",
            "n_clusters",
            "covariance_type",
            "transform",
            "reg_covar",
            "reg_covar_absolute",
            "n_features",
            "converged",
            "n_iter",
            "lower_bound",
            *cls._ARRAYS,
        )
        missing = [k for k in required if k not in arrays]
        if missing:
            raise ParameterError(f"arrays: missing key(s) {missing}")
        version = int(arrays["format_version"])
        if version != _FORMAT_VERSION:
            raise ParameterError(f"arrays: format_version {version} is not {_FORMAT_VERSION}")
        optional = {
            k: (np.asarray(arrays[k], dtype=np.float64) if k in arrays else None)
            for k in cls._OPTIONAL
        }
        optional |= {
            k: (np.asarray(arrays[k], dtype=np.int64) if k in arrays else None)
            for k in cls._OPTIONAL_INT
        }
        result = cls(
            labels=np.asarray(arrays["labels"], dtype=np.int64),
            n_clusters=int(arrays["n_clusters"]),
            covariance_type=str(arrays["covariance_type"]),
            transform=str(arrays["transform"]),
            reg_covar=float(arrays["reg_covar"]),
            reg_covar_absolute=float(arrays["reg_covar_absolute"]),
            n_features=int(arrays["n_features"]),
            weights=np.asarray(arrays["weights"], dtype=np.float64),
            means=np.asarray(arrays["means"], dtype=np.float64),
            covariances=np.asarray(arrays["covariances"], dtype=np.float64),
            precisions_cholesky=np.asarray(arrays["precisions_cholesky"], dtype=np.float64),
            converged=bool(arrays["converged"]),
            n_iter=int(arrays["n_iter"]),
            lower_bound=float(arrays["lower_bound"]),
            **optional,
        )
        result._validate()
        return result

    def _validate(self) -> None:
        g, d = self.n_clusters, self.n_features
        if self.covariance_type not in COVARIANCE_TYPES:
            raise ParameterError(
                f"covariance_type must be one of {COVARIANCE_TYPES}, got {self.covariance_type!r}"
            )
        if self.transform not in TRANSFORMS:
            raise ParameterError(f"transform must be one of {TRANSFORMS}, got {self.transform!r}")
        if (self.pca_mean is None) != (self.pca_components is None):
            raise ParameterError("arrays: pca_mean and pca_components must be given together")
        p = d if self.pca_components is None else self.pca_components.shape[0]
        cov_shape = {"full": (g, p, p), "tied": (p, p), "diag": (g, p), "spherical": (g,)}
        expected = {
            "labels": (len(self.labels),),
            "weights": (g,),
            "means": (g, p),
            "covariances": cov_shape[self.covariance_type],
            "precisions_cholesky": cov_shape[self.covariance_type],
        }
        if "standardize" in self.transform:
            expected |= {"center": (d,), "scale": (d,)}
        if self.pca_components is not None:
            expected |= {"pca_mean": (d,), "pca_components": (p, d)}
        if self.per_mesh is not None:
            expected |= {"per_mesh": (g,)}
            if (self.per_mesh < 1).any():
                raise ParameterError("arrays: per_mesh must be >= 1 for every cluster")
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is None or value.shape != shape:
                got = None if value is None else value.shape
                raise ParameterError(f"arrays: {name} must have shape {shape}, got {got}")
        if self.labels.size and (self.labels.min() < 0 or self.labels.max() >= g):
            raise ParameterError(f"arrays: labels must lie in [0, {g - 1}]")


# --------------------------------------------------------------------------------------
# Fitting
# --------------------------------------------------------------------------------------


def _apply_preprocessing(X, transform, center, scale, pca_mean, pca_components) -> np.ndarray:
    if "sqrt" in transform:
        if (X < 0).any():
            raise ParameterError("X must be non-negative for transform 'sqrt' (D2 histograms are)")
        X = np.sqrt(X)
    if "standardize" in transform:
        X = (X - center) / scale
    if pca_components is not None:
        X = (X - pca_mean) @ pca_components.T
    return X


def _fit_pca(X: np.ndarray, n_components: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean (d,) and sign-fixed principal axes (p, d) of X (n, d)."""
    mean = X.mean(axis=0)
    _, _, vt = np.linalg.svd(X - mean, full_matrices=False)
    vt = vt[:n_components]
    rows = np.arange(len(vt))
    signs = np.sign(vt[rows, np.argmax(np.abs(vt), axis=1)])
    signs[signs == 0] = 1.0
    return mean, vt * signs[:, None]


def _canonical_order(labels: np.ndarray, g: int) -> np.ndarray:
    """Permutation ``order`` such that new cluster ``i`` is old component ``order[i]``."""
    first = np.full(g, len(labels), dtype=np.int64)
    np.minimum.at(first, labels, np.arange(len(labels)))
    return np.argsort(first, kind="stable")


def capped_assignment(log_resp: np.ndarray, caps: np.ndarray) -> np.ndarray:
    """(k,) int64: clusters of one mesh's ``k`` segments with at most ``caps[c]`` in cluster ``c``.

    ``log_resp (k, g) float64`` are the segments' (unnormalized) log posteriors.
    Each segment starts in its most probable cluster; while a cluster holds more
    than its cap, the members least probable under it move to their most probable
    cluster not yet refused to them. A segment with no cluster left stays where it
    was last refused (a mesh with more segments than all caps together).
    """
    log_resp = np.asarray(log_resp, dtype=np.float64)
    k, g = log_resp.shape
    caps = np.asarray(caps, dtype=np.int64)
    labels = np.argmax(log_resp, axis=1).astype(np.int64)
    refused = np.zeros((k, g), dtype=bool)
    for _ in range(g * k + 1):
        counts = np.bincount(labels, minlength=g)
        over = np.flatnonzero(counts > caps)
        if len(over) == 0:
            break
        moved = False
        for c in over:
            members = np.flatnonzero(labels == c)
            order = members[np.argsort(-log_resp[members, c], kind="stable")]
            for i in order[caps[c] :]:
                refused[i, c] = True
                options = np.where(refused[i], -np.inf, log_resp[i])
                if np.isfinite(options.max()):
                    labels[i] = int(np.argmax(options))
                    moved = True
        if not moved:
            break
    return labels


def typical_counts(labels: np.ndarray, mesh_index: np.ndarray, n_clusters: int) -> np.ndarray:
    """(g,) int64: per cluster, the median number of segments a mesh holding any puts
    there, rounded up (1 for an empty cluster)."""
    labels = np.asarray(labels, dtype=np.int64)
    _, mesh = np.unique(np.asarray(mesh_index), return_inverse=True)
    table = np.zeros((mesh.max() + 1, n_clusters), dtype=np.int64)
    np.add.at(table, (mesh, labels), 1)
    out = np.ones(n_clusters, dtype=np.int64)
    for c in range(n_clusters):
        held = table[:, c][table[:, c] > 0]
        if len(held):
            out[c] = int(np.ceil(np.median(held)))
    return out


def _renumbered(result: SegmentClusters, labels: np.ndarray) -> SegmentClusters:
    """``result`` with its components renumbered by the lowest member of ``labels``."""
    order = _canonical_order(labels, result.n_clusters)
    if np.array_equal(order, np.arange(result.n_clusters)):
        return result
    tied = result.covariance_type == "tied"
    return replace(
        result,
        weights=np.ascontiguousarray(result.weights[order]),
        means=np.ascontiguousarray(result.means[order]),
        covariances=result.covariances if tied else np.ascontiguousarray(result.covariances[order]),
        precisions_cholesky=(
            result.precisions_cholesky
            if tied
            else np.ascontiguousarray(result.precisions_cholesky[order])
        ),
        per_mesh=None if result.per_mesh is None else result.per_mesh[order],
    )


def _fit_mixture(
    Z: np.ndarray,
    g: int,
    covariance_type: str,
    reg_abs: float,
    n_init: int,
    max_iter: int,
    tol: float,
    seed: int,
) -> dict:
    """Fit sklearn's GaussianMixture to Z (n, p); its parameters as plain arrays."""
    n, p = Z.shape
    if n == 1:
        # sklearn needs two samples: one component centred on the only one.
        var = reg_abs if reg_abs > 0 else 1.0
        eye = np.eye(p)
        cov, prec_chol = {
            "full": (eye[None] * var, eye[None] / np.sqrt(var)),
            "tied": (eye * var, eye / np.sqrt(var)),
            "diag": (np.full((1, p), var), np.full((1, p), 1.0 / np.sqrt(var))),
            "spherical": (np.full(1, var), np.full(1, 1.0 / np.sqrt(var))),
        }[covariance_type]
        return {
            "weights": np.ones(1),
            "means": Z.copy(),
            "covariances": cov,
            "precisions_cholesky": prec_chol,
            "labels": np.zeros(1, dtype=np.int64),
            "converged": True,
            "n_iter": 0,
            "lower_bound": float("nan"),
        }
    # Imported here, not at the top: scikit-learn (and the scipy.stats it loads) took
    # about 3.5 s of the API's start, and only a clustering job fits a mixture.
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    gm = GaussianMixture(
        n_components=g,
        covariance_type=covariance_type,
        reg_covar=reg_abs,
        n_init=n_init,
        max_iter=max_iter,
        tol=tol,
        init_params="kmeans",
        random_state=seed,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        try:
            gm.fit(Z)
        except ValueError as exc:  # ill-defined (singular) covariances
            raise ParameterError(
                f"reg_covar is too small for these {n} segments ({covariance_type} "
                f"covariance in {p} dimensions): {exc}"
            ) from exc
    if any(issubclass(w.category, ConvergenceWarning) for w in caught):
        log.warning(
            "Gaussian mixture (g=%d, %s) did not converge in %d iterations",
            g,
            covariance_type,
            max_iter,
        )
    return {
        "weights": gm.weights_,
        "means": gm.means_,
        "covariances": gm.covariances_,
        "precisions_cholesky": gm.precisions_cholesky_,
        "labels": gm.predict(Z),
        "converged": bool(gm.converged_),
        "n_iter": int(gm.n_iter_),
        "lower_bound": float(gm.lower_bound_),
    }


def cluster_segments(
    X: np.ndarray,
    n_clusters: int | None = None,
    *,
    mesh_index: np.ndarray | None = None,
    transform: str = "sqrt",
    n_components: int | None = 3,
    covariance_type: str = "diag",
    reg_covar: float = 0.2,
    n_init: int = 5,
    max_iter: int = 500,
    tol: float = 1e-3,
    seed: int = 0,
    balance: bool = True,
) -> SegmentClusters:
    """Cluster segment descriptors with a Gaussian mixture (Section V).

    Parameters
    ----------
    X : (n, d) float64
        One descriptor per segment (from :func:`segment_vectors`); non-negative
        for the ``"sqrt"`` transforms.
    n_clusters : int, optional
        ``g``, in ``[1, n]``. By default the paper's choice,
        :func:`default_n_clusters` of ``mesh_index``.
    mesh_index : (n,) int64, optional
        The mesh of each segment; needed only when ``n_clusters`` is omitted.
    transform : str
        Element-wise preprocessing, one of :data:`TRANSFORMS`.
    n_components : int or None
        Principal axes kept after the transform (reduced to ``min(n, d)`` when
        larger); ``None`` clusters in all ``d`` dimensions (the paper).
    covariance_type : str
        One of :data:`COVARIANCE_TYPES`.
    reg_covar : float
        Non-negative, *relative*: ``reg_covar`` times the mean per-feature
        variance of the preprocessed vectors is added to every covariance's
        diagonal (times 1 when they do not vary at all).
    n_init : int
        EM runs from different k-means initialisations; the one with the
        highest likelihood bound is kept.
    max_iter : int
        EM iterations per run.
    tol : float
        EM convergence threshold on the per-sample lower bound.
    seed : int
        ``random_state`` of the mixture (its k-means initialisations); the
        result depends only on the inputs and ``seed``.
    balance : bool
        Not in the paper (``False`` is). With ``mesh_index``: a mesh holds at most
        the typical number of segments of each cluster (:func:`typical_counts` of
        the mixture's own assignment, kept as :attr:`SegmentClusters.per_mesh`);
        its extra segments — a cup's handle put with the bodies beside its own
        body, a plier's jaws with the handles beside its handles — go to their
        next most probable cluster (:func:`capped_assignment`).

    Returns
    -------
    SegmentClusters

    Raises
    ------
    ParameterError
        On a malformed ``X`` or ``mesh_index``, an ``n_clusters`` outside
        ``[1, n]``, or any other parameter out of range.
    """
    X = _check_matrix(X, "X")
    n, d = X.shape
    if n_clusters is None:
        if mesh_index is None:
            raise ParameterError("n_clusters: give n_clusters or mesh_index (to default it)")
        g = default_n_clusters(mesh_index, n)
    else:
        if mesh_index is not None:
            _check_mesh_index(mesh_index, n)
        if not _is_int(n_clusters) or not 1 <= n_clusters <= n:
            raise ParameterError(f"n_clusters must be an integer in [1, {n}], got {n_clusters!r}")
        g = int(n_clusters)
    if transform not in TRANSFORMS:
        raise ParameterError(f"transform must be one of {TRANSFORMS}, got {transform!r}")
    if covariance_type not in COVARIANCE_TYPES:
        raise ParameterError(
            f"covariance_type must be one of {COVARIANCE_TYPES}, got {covariance_type!r}"
        )
    if n_components is not None and (not _is_int(n_components) or n_components < 1):
        raise ParameterError(f"n_components must be None or an integer >= 1, got {n_components!r}")
    if not isinstance(reg_covar, numbers.Real) or not np.isfinite(reg_covar) or reg_covar < 0:
        raise ParameterError(f"reg_covar must be a finite number >= 0, got {reg_covar!r}")
    for name, value in (("n_init", n_init), ("max_iter", max_iter)):
        if not _is_int(value) or value < 1:
            raise ParameterError(f"{name} must be an integer >= 1, got {value!r}")
    if not isinstance(tol, numbers.Real) or not np.isfinite(tol) or tol < 0:
        raise ParameterError(f"tol must be a finite number >= 0, got {tol!r}")
    seed = check_int_seed(seed)

    # Preprocessing, fitted on X.
    center = scale = pca_mean = pca_components = None
    if "sqrt" in transform and (X < 0).any():
        raise ParameterError("X must be non-negative for transform 'sqrt' (D2 histograms are)")
    T = np.sqrt(X) if "sqrt" in transform else X
    if "standardize" in transform:
        center = T.mean(axis=0)
        scale = T.std(axis=0)
        scale[scale <= _CONSTANT_FEATURE * max(scale.max(), np.finfo(float).tiny)] = 1.0
    if n_components is not None:
        p = min(n_components, n, d)
        pre = T if center is None else (T - center) / scale
        pca_mean, pca_components = _fit_pca(pre, p)
    Z = _apply_preprocessing(X, transform, center, scale, pca_mean, pca_components)

    variance = float(Z.var(axis=0).mean())
    unit = variance if variance > np.finfo(float).tiny else 1.0
    reg_abs = float(reg_covar) * unit

    fit = _fit_mixture(Z, g, covariance_type, reg_abs, n_init, max_iter, tol, seed)
    order = _canonical_order(fit["labels"], g)
    weights = fit["weights"][order]
    means = fit["means"][order]
    if covariance_type == "tied":
        covariances, prec_chol = fit["covariances"], fit["precisions_cholesky"]
    else:
        covariances = fit["covariances"][order]
        prec_chol = fit["precisions_cholesky"][order]
    result = SegmentClusters(
        labels=np.empty(0, dtype=np.int64),
        n_clusters=g,
        covariance_type=covariance_type,
        transform=transform,
        reg_covar=float(reg_covar),
        reg_covar_absolute=reg_abs,
        n_features=d,
        center=center,
        scale=scale,
        pca_mean=pca_mean,
        pca_components=pca_components,
        weights=np.ascontiguousarray(weights, dtype=np.float64),
        means=np.ascontiguousarray(means, dtype=np.float64),
        covariances=np.ascontiguousarray(covariances, dtype=np.float64),
        precisions_cholesky=np.ascontiguousarray(prec_chol, dtype=np.float64),
        converged=fit["converged"],
        n_iter=fit["n_iter"],
        lower_bound=fit["lower_bound"],
    )
    # Labels from the stored arrays themselves, so predict(X) == labels exactly.
    result = replace(result, labels=result.predict(X))
    if balance and mesh_index is not None:
        per_mesh = typical_counts(result.labels, mesh_index, g)
        capped = replace(result, per_mesh=per_mesh)
        labels = capped.predict(X, mesh_index)
        log.info(
            "per-mesh caps moved %d segments to another cluster",
            int((labels != result.labels).sum()),
        )
        result = _renumbered(capped, labels)  # unchanged when the numbering still holds
        result = replace(result, labels=result.predict(X, mesh_index))
    log.info(
        "clustered %d segments into %d of %d clusters (%s, %s, %s axes, reg %.3g): sizes %s",
        n,
        int((result.cluster_sizes > 0).sum()),
        g,
        transform,
        covariance_type,
        "all" if pca_components is None else len(pca_components),
        reg_covar,
        result.cluster_sizes.tolist(),
    )
    return result
