"""Alignment of two segments after PCA whitening (paper Section VI).

Each segment is sampled (area-weighted) and *whitened*: centred, rotated onto its
principal axes and scaled so all three principal variances are one. In whitened
space two similar segments differ by about a rotation; the map from source to
target is then ``unwhiten_target(R @ whiten_source(x))``, affine in general (it
stretches a short mug onto a tall one), rigid when the two segments are copies.

The rotation is found in two ways:

* the **frame path**: the rotations that map one whitened principal frame onto
  the other — the four sign flips of the axes (determinant +1) and, where two
  variances are close and the axes in their plane are arbitrary, rotations about
  the third axis every ``sweep_degrees`` (all of the octahedral and icosahedral
  groups when all three are close). Every start is scored at once by its largest
  common point set (LCP) on a subsample, and the best ``refine_top`` are refined;
* **Super4PCS** (:mod:`segxfer.super4pcs`) on the whitened clouds, the paper's
  method, run when the frame path's LCP stays below ``accept_lcp`` (or always,
  with ``AlignmentParams.paper()``); its result is refined the same way and the
  better of the two paths wins.

Scoring and refinement happen in the *target's own coordinates*, not in
whitened space: whitening stretches a thin segment's thickness to the size of
its length, so there a sample's noise or a slight misfit across the thin axis
weighs as much as one along the length, and a small whitened rotation becomes a
large shear once mapped back. The refinement is a rigid ICP (point-to-point by default)
(small_gicp) of the mapped source samples onto the target samples, in target
coordinates normalised by the target's size, composed after the whitened map.
The score is the LCP fraction within ``delta`` target sample spacings and the
RMS of those inlier distances.

Two more steps are available for the best candidate, off by default
(``AlignmentParams(rigid_alternative=True, polish_points=1000)``; on PSB segments
with 1 % vertex noise they raise known-motion recovery from 28 % to 42 %, but cost
2 points with sample noise and about 15 ms more per cross-mesh pair, see
BENCHMARKS.md): ``rigid_alternative`` and the polish, :func:`polish_map`. The
rigid part of its map is refined too and kept
when it fits at least as well — between two copies of a surface whose whitenings
disagree (a rough copy's variances and axes are not the original's) the stretch
of the whitened map is error, not shape — and one fine ICP pass on more samples,
run to convergence, closes the last degrees the candidates' short passes leave.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
import small_gicp
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from segxfer.d2 import principal_frame, sample_surface, triangle_moments
from segxfer.errors import ParameterError

__all__ = [
    "ICP_TYPES",
    "PATHS",
    "Alignment",
    "AlignmentParams",
    "SegmentCloud",
    "Whitening",
    "align_clouds",
    "frame_rotations",
    "polish_map",
    "refine_map",
    "rigid_part",
    "score_map",
    "segment_cloud",
    "start_rotations",
    "whitening_of_surface",
]

log = logging.getLogger(__name__)

#: Values of :attr:`Alignment.path` (``"composed"``: through a representative,
#: ``"flip"``: a sign flip of the pair's principal frames chosen where a composed map
#: was asked for, no search; :mod:`segxfer.representatives`).
PATHS = ("frame", "super4pcs", "composed", "flip", "none")

_EIGEN_FLOOR = 1e-12

#: small_gicp registration types :attr:`AlignmentParams.icp_type` accepts.
ICP_TYPES = ("ICP", "PLANE_ICP", "GICP")


@dataclass(frozen=True)
class Whitening:
    """PCA whitening of a surface: ``y = ((x - centroid) @ axes) / scales``.

    Attributes
    ----------
    centroid : (3,) float64
    axes : (3, 3) float64
        Principal axes as columns, right-handed, largest variance first.
    scales : (3,) float64
        Standard deviations along the axes (square roots of the eigenvalues).
    """

    centroid: np.ndarray
    axes: np.ndarray
    scales: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) float64 original -> whitened coordinates."""
        return ((np.asarray(points, dtype=np.float64) - self.centroid) @ self.axes) / self.scales

    def invert(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) float64 whitened -> original coordinates."""
        return (np.asarray(points, dtype=np.float64) * self.scales) @ self.axes.T + self.centroid

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) float64 affine matrix of :meth:`apply`."""
        m = np.eye(4)
        m[:3, :3] = (self.axes / self.scales).T
        m[:3, 3] = -m[:3, :3] @ self.centroid
        return m

    @property
    def inverse_matrix(self) -> np.ndarray:
        """(4, 4) float64 affine matrix of :meth:`invert`."""
        m = np.eye(4)
        m[:3, :3] = self.axes * self.scales
        m[:3, 3] = self.centroid
        return m

    @property
    def size(self) -> float:
        """RMS distance of the surface from its centroid, ``sqrt(sum of variances)``."""
        return float(np.sqrt(np.sum(self.scales**2)))

    @property
    def variance_ratios(self) -> tuple[float, float]:
        """Ratios of consecutive variances ``(var1 / var0, var2 / var1)``; 1 = indistinguishable axes."""
        var = self.scales**2
        return float(var[1] / var[0]), float(var[2] / var[1])

    @property
    def ambiguity(self) -> float:
        """Largest ratio of consecutive variances (1 = two axes indistinguishable)."""
        return max(self.variance_ratios)


def whitening_of_surface(triangles: np.ndarray) -> Whitening:
    """Whitening from the exact area-weighted moments of triangles ``(m, 3, 3) float64``."""
    flat = triangles.reshape(-1, 3)
    faces = np.arange(len(flat)).reshape(-1, 3)
    area, first, second = triangle_moments(flat, faces)
    frame = principal_frame(float(area.sum()), first.sum(0), second.sum(0))
    lam = np.maximum(frame.eigenvalues, _EIGEN_FLOOR * max(float(frame.eigenvalues[0]), 1e-300))
    return Whitening(frame.centroid, frame.axes, np.sqrt(lam))


@dataclass(eq=False)
class SegmentCloud:
    """A sample of one segment with what registration needs, built once per segment.

    Attributes
    ----------
    whitening : Whitening
        Of the exact segment surface.
    samples : (n, 3) float64
        Area-weighted surface samples in the segment's own coordinates, drawn
        independently, so every prefix is a uniform subsample.
    points : (n, 3) float64
        The same samples whitened (Super4PCS works on them).
    tree : scipy.spatial.cKDTree
        On ``samples``, for LCP scoring.
    spacing : float
        Median distance from a sample to its nearest other sample (original units).
    dense_cloud, dense_tree
        small_gicp point cloud and KD-tree of ``samples`` plus ``refine_factor``
        times as many more drawn with them, normalised to ``(x - centroid) /
        whitening.size``: the target of the ICP refinement, whose accuracy is
        otherwise limited by the spacing of two independent 2,000-point samples
        (known motions of PSB segments: 71 % recovered without, 88 % with
        ``refine_factor=3``; BENCHMARKS.md). Its normals and covariances (from 20
        nearest neighbours), which only the point-to-plane and GICP variants read,
        are estimated when one first asks for them (:meth:`dense_target`): the
        default point-to-point ICP never does, which saves their time (about 30 ms
        for 8,000 points) and memory (1.3 MB, three quarters of the cloud).
    """

    whitening: Whitening
    samples: np.ndarray
    points: np.ndarray
    tree: cKDTree
    spacing: float
    dense_cloud: object = field(repr=False)
    dense_tree: object = field(repr=False)
    _features: bool = field(default=False, repr=False)  # normals and covariances estimated

    def dense_target(self, icp_type: str) -> object:
        """``dense_cloud`` as ICP of ``icp_type`` (:data:`ICP_TYPES`) needs it: with its
        normals and covariances for ``"PLANE_ICP"`` and ``"GICP"`` (estimated once, on
        the first such call), as it is for ``"ICP"``, which reads only the points."""
        if icp_type != "ICP" and not self._features:
            small_gicp.estimate_normals_covariances(self.dense_cloud, self.dense_tree, 20)
            self._features = True
        return self.dense_cloud

    @property
    def size(self) -> float:
        """The segment's RMS radius (:attr:`Whitening.size`)."""
        return self.whitening.size

    def normalize(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) float64 original -> the normalised frame of ``dense_cloud``."""
        return (np.asarray(points, dtype=np.float64) - self.whitening.centroid) / self.size

    @property
    def normalize_matrix(self) -> np.ndarray:
        """(4, 4) float64 matrix of :meth:`normalize`."""
        m = np.eye(4) / self.size
        m[3, 3] = 1.0
        m[:3, 3] = -self.whitening.centroid / self.size
        return m


def segment_cloud(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_ids: np.ndarray | None,
    rng: np.random.Generator,
    n_points: int = 2000,
    refine_factor: int = 3,
) -> SegmentCloud:
    """Sample and whiten a segment (the faces ``face_ids`` of a mesh; all when None).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    face_ids : (f,) int64 or None
    rng : numpy.random.Generator
    n_points : int
        Area-weighted surface samples (scored, and registered by Super4PCS).
    refine_factor : int
        Extra samples per sample for the ICP refinement's target (0 = none).
    """
    if n_points < 10:
        raise ParameterError(f"n_points must be >= 10, got {n_points}")
    tri = np.asarray(vertices, dtype=np.float64)[
        np.asarray(faces)[face_ids if face_ids is not None else slice(None)]
    ]
    if len(tri) == 0:
        raise ParameterError("a segment needs at least one face")
    whitening = whitening_of_surface(tri)
    drawn = sample_surface(tri, n_points * (1 + max(0, refine_factor)), rng)
    samples = drawn[:n_points]
    tree = cKDTree(samples)
    spacing = float(np.median(tree.query(samples, k=2)[0][:, 1]))
    dense = small_gicp.PointCloud((drawn - whitening.centroid) / whitening.size)
    dense_tree = small_gicp.KdTree(dense)
    return SegmentCloud(
        whitening, samples, whitening.apply(samples), tree, spacing, dense, dense_tree
    )


@dataclass(frozen=True)
class AlignmentParams:
    """Parameters of :func:`align_clouds`.

    Attributes
    ----------
    delta : float
        LCP inlier distance, in units of the target cloud's median sample
        spacing. Two independent uniform samples of one surface, perfectly
        aligned, score ``1 - 2 ** -(delta ** 2)``: 0.94 at 2, 0.99 at 2.5.
    accept_lcp : float
        Frame-path LCP below which Super4PCS runs as well.
    min_lcp : float
        Below this no alignment is returned (``path == "none"``).
    ambiguity : float
        Variance ratio above which two principal axes count as indistinguishable:
        the starts then sweep the plane of those axes.
    sweep_degrees : float
        Spacing of the starts about the third axis in that case.
    all_permutations : bool
        Start from all 24 signed axis permutations, not only the 4 sign flips
        (plus the swaps of close axes): between two *different* segments the
        variance order of the axes need not agree.
    refine_top : int
        Frame-path starts refined by ICP (lowest unrefined cost, see :func:`score_map`).
    frame_preference : float
        A start other than the four sign flips of the principal frame (or the
        Super4PCS result) wins only if its refined cost is lower by more than
        this fraction: the principal frame is defined whenever the variances
        differ at all, and a pose as good as it on a near-symmetric segment
        (a cup body turned about its axis) is more likely noise than signal.
        The best sign flip is always refined.
    score_points : int
        Source samples (a prefix of the cloud) used to score the starts.
    icp_points : int
        Source samples used by the ICP refinement.
    max_correspondence : float
        ICP correspondence distance as a fraction of the target's RMS radius.
    icp_iterations : int
        ICP iterations at most, per pass.
    fine_correspondence : float
        Correspondence distance of a second, fine ICP pass, in target sample
        spacings (0 = one coarse pass only).
    icp_type : str
        small_gicp registration type, one of :data:`ICP_TYPES`. Point-to-point
        ``"ICP"`` is the default: on PSB segments with 1 % noise it recovered
        known motions most often (71 % of trials, against 60 % point-to-plane
        and 31 % GICP; see BENCHMARKS.md), the normals and covariances of noisy
        samples being noisy themselves.
    rigid_alternative : bool
        For the best ``polish_top`` candidates, also refine the rigid part of the
        map (:func:`rigid_part`: the polar factor of its linear part) and keep it
        when its cost is at most ``1 + rigid_preference`` times the affine map's.
        The whitened map of two copies of one surface stretches by the error of
        the two whitenings (2 % median, 7 % p90 on PSB segments with 1 % vertex
        noise), which no rigid correction removes; between different segments the
        stretch is shape and the affine map keeps winning.
    rigid_preference : float
        See ``rigid_alternative`` (0 = the lower cost wins).
    rigid_max_stretch : float
        The rigid part is tried only when the map's singular values differ by at
        most this fraction (largest / smallest - 1): beyond it the stretch is the
        segments' shape, not whitening error, and the extra ICP would be wasted.
    polish_points, polish_iterations, polish_epsilon, polish_top
        The final refinement (:func:`polish_map`) of the best ``polish_top``
        candidates: one fine ICP pass on ``polish_points`` source samples (0 =
        none), run until a step moves less than ``polish_epsilon`` (radians and
        normalised units) or for ``polish_iterations``.
    icp_rotation_epsilon, icp_translation_epsilon
        small_gicp's convergence thresholds for the candidates' ICP passes
        (radians; units of the target's RMS radius), its defaults.
    frame_path : bool
        Try the frame rotations (False: Super4PCS only).
    super4pcs : bool
        Allow the Super4PCS path.
    always_super4pcs : bool
        Run Super4PCS on every pair, not only when the frame path scores low.
    refine : bool
        Refine the chosen motions by ICP.
    s4pcs_overlap, s4pcs_delta, s4pcs_samples, s4pcs_max_bases, s4pcs_max_time, s4pcs_refine_iterations
        Super4PCS parameters (see :func:`segxfer.super4pcs.super4pcs`; a
        ``None`` delta derives it from the whitened target's sample spacing;
        ``s4pcs_max_time`` bounds its search in seconds, None = no bound, and
        makes results depend on the machine's speed). The fallback searches one
        base: on 160 PSB cross-mesh pairs it found a better pose as often as an
        unbounded search (30 vs 29 of 160 pairs gaining > 0.05 LCP), in a fraction of the time.
    """

    delta: float = 2.5
    accept_lcp: float = 0.5
    min_lcp: float = 0.3
    ambiguity: float = 0.85
    sweep_degrees: float = 30.0
    all_permutations: bool = True
    refine_top: int = 3
    frame_preference: float = 0.05
    score_points: int = 200
    icp_points: int = 400
    max_correspondence: float = 0.25
    icp_iterations: int = 30
    fine_correspondence: float = 2.5
    icp_type: str = "ICP"
    rigid_alternative: bool = False
    rigid_preference: float = 0.0
    rigid_max_stretch: float = 0.15
    polish_points: int = 0
    polish_iterations: int = 60
    polish_epsilon: float = 1e-5
    polish_top: int = 1
    icp_rotation_epsilon: float = float(np.radians(0.1))
    icp_translation_epsilon: float = 1e-3
    frame_path: bool = True
    super4pcs: bool = True
    always_super4pcs: bool = False
    refine: bool = True
    s4pcs_overlap: float = 0.7
    s4pcs_delta: float | None = None
    s4pcs_samples: int = 100
    s4pcs_max_bases: int = 1
    s4pcs_max_time: float | None = None
    s4pcs_refine_iterations: int = 3

    def __post_init__(self) -> None:
        problems = []
        if not self.delta > 0:
            problems.append(f"delta={self.delta} (needs > 0)")
        if not 0 <= self.min_lcp <= self.accept_lcp <= 1:
            problems.append(
                f"min_lcp={self.min_lcp}, accept_lcp={self.accept_lcp} (needs 0 <= min <= accept <= 1)"
            )
        if not 0 < self.sweep_degrees <= 90:
            problems.append(f"sweep_degrees={self.sweep_degrees} (needs 0 < s <= 90)")
        for name in (
            "refine_top",
            "score_points",
            "icp_points",
            "icp_iterations",
            "s4pcs_samples",
            "s4pcs_max_bases",
        ):
            if getattr(self, name) < 1:
                problems.append(f"{name}={getattr(self, name)} (needs >= 1)")
        if not self.frame_preference >= 0:
            problems.append(f"frame_preference={self.frame_preference} (needs >= 0)")
        if not self.rigid_max_stretch >= 0:
            problems.append(f"rigid_max_stretch={self.rigid_max_stretch} (needs >= 0)")
        if not self.rigid_preference >= 0:
            problems.append(f"rigid_preference={self.rigid_preference} (needs >= 0)")
        if self.polish_points < 0:
            problems.append(f"polish_points={self.polish_points} (needs >= 0)")
        if self.polish_top < 1:
            problems.append(f"polish_top={self.polish_top} (needs >= 1)")
        if self.polish_iterations < 1:
            problems.append(f"polish_iterations={self.polish_iterations} (needs >= 1)")
        if not (self.icp_rotation_epsilon > 0 and self.icp_translation_epsilon > 0):
            problems.append(
                f"icp_rotation_epsilon={self.icp_rotation_epsilon}, icp_translation_epsilon="
                f"{self.icp_translation_epsilon} (need > 0)"
            )
        if not self.max_correspondence > 0:
            problems.append(f"max_correspondence={self.max_correspondence} (needs > 0)")
        if self.icp_type not in ICP_TYPES:
            problems.append(f"icp_type={self.icp_type!r} (needs one of {ICP_TYPES})")
        if not (self.frame_path or self.super4pcs):
            problems.append("frame_path and super4pcs both off (no way to align)")
        if problems:
            raise ParameterError("AlignmentParams: " + "; ".join(problems))

    @classmethod
    def paper(cls, **overrides) -> AlignmentParams:
        """The paper's registration: Super4PCS on the whitened clouds of every pair,
        with its overlap 0.25 and 100 samples, no frame path and no extra ICP (the
        paper's delta of 0.002 whitened units is far below the sample spacing; the
        spacing-derived default is used instead)."""
        base = cls(
            frame_path=False,
            always_super4pcs=True,
            refine=False,
            s4pcs_overlap=0.25,
            s4pcs_samples=100,
            s4pcs_max_bases=40,
            s4pcs_max_time=None,
            s4pcs_refine_iterations=10,
            rigid_alternative=False,
            polish_points=0,
        )
        return replace(base, **overrides)


@dataclass(frozen=True)
class Alignment:
    """How a source segment maps onto a target segment.

    Attributes
    ----------
    matrix : (4, 4) float64
        Affine map from source to target coordinates (last row 0 0 0 1).
    rotation : (3, 3) float64
        The whitened-space rotation the map started from (``y_t = R y_s``).
    source : Whitening
    target : Whitening
    lcp : float
        Fraction of source samples within ``delta`` target sample spacings of a
        target sample after mapping.
    rms : float
        RMS distance of those inliers, as a fraction of the target's RMS radius.
    cost : float
        Truncated least-squares cost of the map (see :func:`score_map`), what
        candidate maps were ranked by.
    path : str
        ``"frame"`` or ``"super4pcs"`` (registered), ``"composed"`` (composed through
        the representative ``via``) or ``"flip"`` (a flip of the pair's principal
        frames that beat the composed maps, :mod:`segxfer.representatives`);
        ``"none"`` when no alignment reached ``min_lcp``.
    seconds : float
    super4pcs_ran : bool
        Whether Super4PCS was run for this pair (whichever path won).
    via : hashable or None
        The representative ``(mesh, segment)`` a composed map went through (not in
        :meth:`to_arrays`: its key is the caller's; a store records it its own way).
    """

    matrix: np.ndarray
    rotation: np.ndarray
    source: Whitening
    target: Whitening
    lcp: float
    rms: float
    cost: float
    path: str
    seconds: float
    super4pcs_ran: bool = False
    via: object = None

    @property
    def ok(self) -> bool:
        return self.path != "none"

    def map_points(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) float64 source coordinates -> target coordinates."""
        return np.asarray(points, dtype=np.float64) @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything as plain arrays (for storage; inverse :meth:`from_arrays`)."""
        return {
            "matrix": np.asarray(self.matrix, dtype=np.float64),
            "rotation": np.asarray(self.rotation, dtype=np.float64),
            "source": _whitening_array(self.source),
            "target": _whitening_array(self.target),
            "scores": np.array([self.lcp, self.rms, self.cost, self.seconds], dtype=np.float64),
            "path": np.array(self.path),
            "super4pcs_ran": np.array(bool(self.super4pcs_ran)),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Alignment:
        """The alignment stored by :meth:`to_arrays`; ParameterError naming a bad field."""
        shapes = {
            "matrix": (4, 4),
            "rotation": (3, 3),
            "source": (5, 3),
            "target": (5, 3),
            "scores": (4,),
        }
        for name, shape in shapes.items():
            if name not in arrays or np.shape(arrays[name]) != shape:
                raise ParameterError(f"Alignment.{name} must be a {shape} array")
        if "path" not in arrays or str(arrays["path"]) not in PATHS:
            raise ParameterError(f"Alignment.path must be one of {PATHS}")
        lcp, rms, cost, seconds = (float(x) for x in arrays["scores"])
        return cls(
            matrix=np.array(arrays["matrix"], dtype=np.float64),
            rotation=np.array(arrays["rotation"], dtype=np.float64),
            source=_whitening_of(arrays["source"]),
            target=_whitening_of(arrays["target"]),
            lcp=lcp,
            rms=rms,
            cost=cost,
            path=str(arrays["path"]),
            seconds=seconds,
            super4pcs_ran=bool(arrays.get("super4pcs_ran", False)),
        )


def _whitening_array(w: Whitening) -> np.ndarray:
    """(5, 3) float64: centroid, the three axes (as rows of axes.T), scales."""
    return np.vstack([w.centroid, np.asarray(w.axes).T, w.scales]).astype(np.float64)


def _whitening_of(a: np.ndarray) -> Whitening:
    a = np.asarray(a, dtype=np.float64)
    return Whitening(centroid=a[0].copy(), axes=a[1:4].T.copy(), scales=a[4].copy())


def frame_rotations(ambiguous_pairs: tuple[tuple[int, int], ...] = ()) -> np.ndarray:
    """Signed permutations mapping one whitened principal frame onto another.

    Parameters
    ----------
    ambiguous_pairs : tuple of (i, j)
        Axis pairs whose variances are close; their swaps are included.

    Returns
    -------
    rotations : (r, 3, 3) float64
        Signed permutation matrices with determinant +1: the 4 sign flips,
        times each allowed permutation (all 24 when both pairs are given).
    """
    perms = [np.eye(3)]
    for i, j in ambiguous_pairs:
        p = np.eye(3)
        p[[i, j]] = p[[j, i]]
        perms.append(p)
    if len(ambiguous_pairs) == 2:  # all three close: every permutation
        perms = [
            np.eye(3)[list(order)]
            for order in ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))
        ]
    out = []
    for p in perms:
        for signs in (
            (1, 1, 1),
            (1, -1, -1),
            (-1, 1, -1),
            (-1, -1, 1),
            (-1, 1, 1),
            (1, -1, 1),
            (1, 1, -1),
            (-1, -1, -1),
        ):
            r = np.diag(signs) @ p
            if np.linalg.det(r) > 0:
                out.append(r)
    return np.array(out)


def start_rotations(
    ambiguous_pairs: tuple[tuple[int, int], ...] = (),
    sweep_degrees: float = 30.0,
    all_permutations: bool = False,
) -> np.ndarray:
    """Whitened-space starts of the frame path.

    Parameters
    ----------
    ambiguous_pairs : tuple of (i, j)
        Axis pairs whose variances are close.
    sweep_degrees : float
        With one ambiguous pair, rotations about the third axis every this many
        degrees, each with and without the flip that reverses that axis.
    all_permutations : bool
        Start from every signed axis permutation (the 24 rotations of the cube),
        not only those the ambiguity allows: two different segments' axes need
        not come in the same variance order.

    Returns
    -------
    rotations : (r, 3, 3) float64
        Proper rotations, no two equal: the 4 sign flips (or the 24 signed
        permutations) and, with one ambiguous pair, 2 x 360 / sweep rotations
        about the third axis; with both pairs, the octahedral and icosahedral
        groups (84).
    """
    base = Rotation.create_group("O").as_matrix() if all_permutations else frame_rotations()
    if len(ambiguous_pairs) >= 2:
        extra = np.concatenate(
            [Rotation.create_group("O").as_matrix(), Rotation.create_group("I").as_matrix()]
        )
    elif ambiguous_pairs:
        i, j = ambiguous_pairs[0]
        k = 3 - i - j
        n = max(1, round(360.0 / sweep_degrees))
        axis = np.zeros(3)
        axis[k] = 1.0
        spin = Rotation.from_rotvec(np.outer(np.arange(n) * (2 * np.pi / n), axis)).as_matrix()
        flip_axis = np.zeros(3)
        flip_axis[i] = np.pi
        flip = Rotation.from_rotvec(flip_axis).as_matrix()
        extra = np.concatenate([spin, spin @ flip])
    else:
        extra = np.zeros((0, 3, 3))
    rots = np.concatenate([base, extra])
    _, keep = np.unique(np.round(rots.reshape(len(rots), 9), 9), axis=0, return_index=True)
    return rots[np.sort(keep)]


def _ambiguous_pairs(w: Whitening, threshold: float) -> tuple[tuple[int, int], ...]:
    r01, r12 = w.variance_ratios
    return tuple(pair for pair, r in (((0, 1), r01), ((1, 2), r12)) if r > threshold)


def _whitened_maps(src: SegmentCloud, tgt: SegmentCloud, rotations: np.ndarray) -> np.ndarray:
    """(r, 4, 4) affine maps ``unwhiten_t @ R @ whiten_s`` for rotations ``(r, 3, 3)``."""
    rigid = np.tile(np.eye(4), (len(rotations), 1, 1))
    rigid[:, :3, :3] = rotations
    return tgt.whitening.inverse_matrix @ rigid @ src.whitening.matrix


def score_map(
    src: SegmentCloud,
    tgt: SegmentCloud,
    matrix: np.ndarray,
    delta: float = 2.5,
    n_points: int | None = None,
) -> tuple[float, float, float]:
    """How well an affine map puts the source samples onto the target surface.

    Parameters
    ----------
    src, tgt : SegmentCloud
    matrix : (4, 4) float64
        Source -> target coordinates.
    delta : float
        Inlier distance in target sample spacings.
    n_points : int, optional
        Score on the first ``n_points`` source samples (default all).

    Returns
    -------
    lcp : float
        Fraction of the source samples within ``delta * tgt.spacing`` of a target sample.
    rms : float
        RMS of those distances over the target's RMS radius (inf without inliers).
    cost : float
        Truncated least-squares cost ``mean(min(d, limit) ** 2) / limit ** 2`` of
        the nearest-sample distances ``d``, ``limit = delta * tgt.spacing``: 0 =
        every sample on a target sample, 1 = no inlier. Poses are ranked by it:
        unlike the LCP fraction it keeps telling poses apart when both put every
        sample within ``delta`` (a near-symmetric segment). (Point-to-plane
        residuals were tried and ranked worse: normals of noisy samples are noisy.)
    """
    pts = src.samples[:n_points] @ matrix[:3, :3].T + matrix[:3, 3]
    limit = delta * tgt.spacing
    d, _ = tgt.tree.query(pts, distance_upper_bound=limit)
    inl = np.isfinite(d)
    rms = float(np.sqrt(np.mean(d[inl] ** 2)) / tgt.size) if inl.any() else float("inf")
    return float(inl.mean()), rms, float(np.mean(np.minimum(d, limit) ** 2) / limit**2)


def _start_costs(
    src: SegmentCloud, tgt: SegmentCloud, maps: np.ndarray, params: AlignmentParams
) -> np.ndarray:
    """(r,) cost (see :func:`score_map`) of each map ``(r, 4, 4)`` on ``score_points``
    source samples, in one tree query."""
    pts = src.samples[: params.score_points]
    moved = pts @ maps[:, :3, :3].transpose(0, 2, 1) + maps[:, None, :3, 3]
    limit = params.delta * tgt.spacing
    d, _ = tgt.tree.query(moved.reshape(-1, 3), distance_upper_bound=limit)
    return (np.minimum(d.reshape(len(maps), -1), limit) ** 2).mean(axis=1) / limit**2


def _icp(
    src: SegmentCloud,
    tgt: SegmentCloud,
    matrix: np.ndarray,
    params: AlignmentParams,
    n_points: int,
    distances: tuple[float, ...],
    iterations: int,
    epsilons: tuple[float, float] | None = None,
) -> np.ndarray:
    """Rigid ICP passes (one per correspondence distance, in the target's normalised
    frame) of the first ``n_points`` source samples mapped by ``matrix`` (4, 4) onto the
    target's dense cloud; returns ``correction @ matrix`` (4, 4) float64."""
    norm = tgt.normalize_matrix
    start = norm @ matrix
    source = small_gicp.PointCloud(src.samples[:n_points] @ start[:3, :3].T + start[:3, 3])
    if params.icp_type == "GICP":
        small_gicp.estimate_covariances(source, small_gicp.KdTree(source), 20)
    eps = epsilons or (params.icp_rotation_epsilon, params.icp_translation_epsilon)
    t = np.eye(4)
    for distance in distances:
        if distance <= 0:
            continue
        result = small_gicp.align(
            tgt.dense_target(params.icp_type),
            source,
            tgt.dense_tree,
            init_T_target_source=t,
            registration_type=params.icp_type,
            max_correspondence_distance=distance,
            num_threads=1,
            max_iterations=iterations,
            rotation_epsilon=eps[0],
            translation_epsilon=eps[1],
        )
        t = np.asarray(result.T_target_source, dtype=np.float64).copy()
    u, _, vt = np.linalg.svd(t[:3, :3])
    t[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    t[3] = (0.0, 0.0, 0.0, 1.0)
    return np.linalg.inv(norm) @ t @ start


def refine_map(
    src: SegmentCloud, tgt: SegmentCloud, matrix: np.ndarray, params: AlignmentParams | None = None
) -> np.ndarray:
    """Rigid ICP correction of an affine source -> target map.

    The first ``icp_points`` source samples are mapped by ``matrix`` into the
    target's normalised frame and registered onto the target cloud there
    (small_gicp ``icp_type``): a coarse pass with correspondences within
    ``max_correspondence``, then a fine one within ``fine_correspondence``
    target sample spacings.

    Parameters
    ----------
    src, tgt : SegmentCloud
    matrix : (4, 4) float64
    params : AlignmentParams, optional

    Returns
    -------
    (4, 4) float64
        ``correction @ matrix``, the correction a proper rigid motion of target coordinates.
    """
    params = params or AlignmentParams()
    # Coarse, then fine: the second pass only matches samples within the LCP
    # distance, so a partial overlap is fitted rather than averaged with the rest.
    distances = (params.max_correspondence, params.fine_correspondence * tgt.spacing / tgt.size)
    return _icp(src, tgt, matrix, params, params.icp_points, distances, params.icp_iterations)


def polish_map(
    src: SegmentCloud, tgt: SegmentCloud, matrix: np.ndarray, params: AlignmentParams | None = None
) -> np.ndarray:
    """The final refinement :func:`align_clouds` gives its winner: one fine ICP pass
    (correspondences within ``fine_correspondence`` target spacings) of the first
    ``polish_points`` source samples, run until it moves less than ``polish_epsilon``
    (radians, and normalised units) or ``polish_iterations``.

    Point-to-point ICP creeps along a smooth surface in steps that shrink with the
    remaining error, so the coarse candidates' loose stopping rule leaves them
    degrees short of the minimum; run on every candidate that convergence would
    cost too much, on the winner it is one pass.

    Parameters
    ----------
    src, tgt : SegmentCloud
    matrix : (4, 4) float64
    params : AlignmentParams, optional

    Returns
    -------
    (4, 4) float64
        ``correction @ matrix`` (``matrix`` itself when ``polish_points`` is 0).
    """
    params = params or AlignmentParams()
    if params.polish_points <= 0:
        return np.array(matrix, dtype=np.float64)
    distance = params.fine_correspondence * tgt.spacing / tgt.size
    if distance <= 0:
        distance = params.max_correspondence
    return _icp(
        src,
        tgt,
        matrix,
        params,
        params.polish_points,
        (distance,),
        params.polish_iterations,
        (params.polish_epsilon, params.polish_epsilon),
    )


def rigid_part(src: SegmentCloud, matrix: np.ndarray) -> np.ndarray:
    """The rigid motion closest to an affine source -> target map (4, 4) float64.

    Its rotation is the polar factor of the linear part, and it maps the source
    centroid where ``matrix`` does: for two copies of one surface the stretch a
    whitened map carries is the error of the two whitenings (a rough or partial
    copy's variances differ from the original's), not a shape difference.
    """
    u, _, vt = np.linalg.svd(matrix[:3, :3])
    rot = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0]) @ vt
    c = src.whitening.centroid
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = matrix[:3, :3] @ c + matrix[:3, 3] - rot @ c
    return out


def align_clouds(
    src: SegmentCloud,
    tgt: SegmentCloud,
    params: AlignmentParams | None = None,
    rng: np.random.Generator | None = None,
) -> Alignment:
    """Align two segment clouds (frame path, then Super4PCS if it scores low).

    Parameters
    ----------
    src, tgt : SegmentCloud
    params : AlignmentParams, optional
    rng : numpy.random.Generator, optional
        For Super4PCS's sampling (default: seeded with 0, so results are repeatable).

    Returns
    -------
    Alignment
        The best map found, its score and the path that found it.
    """
    params = params or AlignmentParams()
    rng = rng if rng is not None else np.random.default_rng(0)
    start = time.perf_counter()
    # (rank, score, matrix, rotation, path name, canonical) of every refined candidate
    candidates: list[
        tuple[float, tuple[float, float, float], np.ndarray, np.ndarray, str, bool]
    ] = []

    def rank_of(score: tuple[float, float, float], canonical: bool) -> float:
        return score[2] * (1.0 if canonical else 1.0 + params.frame_preference)

    def consider(rotation: np.ndarray, matrix: np.ndarray, name: str, canonical: bool) -> None:
        if params.refine:
            matrix = refine_map(src, tgt, matrix, params)
        score = score_map(src, tgt, matrix, params.delta)
        candidates.append((rank_of(score, canonical), score, matrix, rotation, name, canonical))

    def best_lcp() -> float:
        return min(candidates, key=lambda c: c[0])[1][0] if candidates else 0.0

    if params.frame_path:
        ambiguous = tuple(
            sorted(
                set(_ambiguous_pairs(src.whitening, params.ambiguity))
                | set(_ambiguous_pairs(tgt.whitening, params.ambiguity))
            )
        )
        rots = start_rotations(ambiguous, params.sweep_degrees, params.all_permutations)
        maps = _whitened_maps(src, tgt, rots)
        costs = _start_costs(src, tgt, maps, params)
        canonical = np.all(np.isclose(np.abs(np.diagonal(rots, axis1=1, axis2=2)), 1.0), axis=1)
        order = np.argsort(costs, kind="stable")
        chosen = list(order[: params.refine_top])
        best_flip = next(int(k) for k in order if canonical[k])
        if best_flip not in chosen:
            chosen.append(best_flip)
        for k in chosen:
            consider(rots[k], maps[k], "frame", bool(canonical[k]))
    ran = False
    if params.super4pcs and (params.always_super4pcs or best_lcp() < params.accept_lcp):
        from segxfer.super4pcs import super4pcs

        ran = True
        res = super4pcs(
            src.points,
            tgt.points,
            overlap=params.s4pcs_overlap,
            delta=params.s4pcs_delta,
            n_samples=params.s4pcs_samples,
            max_bases=params.s4pcs_max_bases,
            max_time=params.s4pcs_max_time,
            refine_iterations=params.s4pcs_refine_iterations,
            rng=rng,
        )
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = res.R, res.t
        consider(res.R, tgt.whitening.inverse_matrix @ m @ src.whitening.matrix, "super4pcs", False)
    candidates.sort(key=lambda c: c[0])
    # The best few: their rigid part as an alternative, then the polish, then rank again.
    for k, (_, score, matrix, rotation, name, canonical) in enumerate(
        candidates[: params.polish_top]
    ):
        sv = np.linalg.svd(matrix[:3, :3], compute_uv=False)
        if params.rigid_alternative and sv[0] <= (1.0 + params.rigid_max_stretch) * sv[-1]:
            rigid = rigid_part(src, matrix)
            if params.refine:
                rigid = refine_map(src, tgt, rigid, params)
            rigid_score = score_map(src, tgt, rigid, params.delta)
            if rigid_score[2] <= score[2] * (1.0 + params.rigid_preference):
                matrix, score = rigid, rigid_score
        if params.refine and params.polish_points > 0:
            polished = polish_map(src, tgt, matrix, params)
            polished_score = score_map(src, tgt, polished, params.delta)
            if polished_score[2] <= score[2]:
                matrix, score = polished, polished_score
        candidates[k] = (rank_of(score, canonical), score, matrix, rotation, name, canonical)
    candidates.sort(key=lambda c: c[0])
    if candidates:
        _, best_score, best_map, best_rot, path, _ = candidates[0]
    else:
        best_score, best_map, best_rot, path = (0.0, np.inf, np.inf), np.eye(4), np.eye(3), "none"
    if best_score[0] < params.min_lcp:
        path = "none"
    return Alignment(
        matrix=best_map,
        rotation=np.asarray(best_rot, dtype=np.float64).copy(),
        source=src.whitening,
        target=tgt.whitening,
        lcp=best_score[0],
        rms=best_score[1],
        cost=best_score[2],
        path=path,
        seconds=time.perf_counter() - start,
        super4pcs_ran=ran,
    )
