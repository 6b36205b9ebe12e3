"""Antipodal grasp sampling for parallel-jaw grippers on a triangle mesh.

The paper samples grasps on each object (and on each segment) the way Dex-Net 1.0
does (Mahler et al., ICRA 2016): a grasp is *antipodal* when the line between its
two contacts lies inside the Coulomb friction cone of both contacts. The sampler
here works in rounds, every step vectorized over the candidates of a round:

1. Draw surface points area-weighted (optionally only on a subset of faces, e.g.
   one segment), keeping the face of each point.
2. For each point draw a direction uniformly from the friction cone of half-angle
   ``atan(mu)`` around the *inward* normal (``-`` the outward face normal).
3. Cast a ray from the point (a tiny step inside) along that direction to the
   opposite surface, put the gripper center at the midpoint of the two points and
   close the jaws along the direction with :func:`segxfer.jaws.close_jaws`, so
   the final contacts follow the jaw-closing rule of
   :meth:`segxfer.grasp.Grasp.from_center_axis` (the jaws start ``max_opening / 2``
   either side of the center).
4. Keep a candidate when the jaws closed, both contacts see the other inside
   their friction cone (:func:`in_friction_cone` of ``c1 -> c2`` with ``-n1`` and
   of ``c2 -> c1`` with ``-n2``), the width fits the gripper, the contacts are at
   least ``min_contact_distance`` apart and, with a face subset, both contacts lie
   on it.
5. Drop near-duplicates greedily: a grasp whose center is closer than
   ``prune_distance`` to a kept grasp's center while the axes (``v`` and ``-v``
   alike) differ by at most ``prune_angle``.

Rounds repeat until ``n`` grasps are kept or ``max_rounds`` is reached. Randomness
comes only from the ``seed`` argument (never global state), so results are
deterministic for a seed. Units are metres; faces must be wound outwards.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np
import trimesh

from segxfer._validation import check_seed
from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GraspError, GripperSpec
from segxfer.jaws import close_jaws, first_hits

__all__ = ["SampleResult", "SamplerParams", "in_friction_cone", "sample_antipodal_grasps"]

logger = logging.getLogger(__name__)

# Ray origins step this fraction of the bounding-box diagonal inside the surface.
_RAY_EPS = 1e-5
# Slack on the cosine comparison of in_friction_cone (rounding of unit vectors).
_COS_ATOL = 1e-12


# --------------------------------------------------------------------- parameters


def _real(name: str, value: Any, low: float, high: float = math.inf, *, open_low: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ParameterError(f"SamplerParams.{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"SamplerParams.{name} must be finite, got {value!r}")
    if value < low or (open_low and value == low) or value > high:
        bound = f"> {low:g}" if open_low else f">= {low:g}"
        if math.isfinite(high):
            bound += f" and <= {high:g}"
        raise ParameterError(f"SamplerParams.{name} must be {bound}, got {value!r}")
    return value


def _count(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ParameterError(f"{name} must be an integer, got {value!r}")
    if value < low:
        raise ParameterError(f"{name} must be >= {low}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class SamplerParams:
    """Settings of :func:`sample_antipodal_grasps`.

    Parameters
    ----------
    friction : float
        Coulomb friction coefficient ``mu > 0``; the friction cone's half-angle is
        ``atan(mu)``.
    min_contact_distance : float
        Contacts closer than this (metres, ``>= 0``) are rejected.
    candidates_per_grasp : int
        Surface points drawn per requested grasp in each round (``>= 1``).
    max_rounds : int
        Most sampling rounds (``>= 1``).
    prune_distance : float
        Two grasps whose centers are closer than this (metres, ``>= 0``) ...
    prune_angle : float
        ... and whose axes differ by at most this angle (radians, ``0..pi/2``;
        ``v`` and ``-v`` count as the same axis) are near-duplicates.

    Raises
    ------
    ParameterError
        A value of the wrong type or out of range; the message names the field.
    """

    friction: float = 0.5
    min_contact_distance: float = 0.005
    candidates_per_grasp: int = 8
    max_rounds: int = 10
    prune_distance: float = 0.01
    prune_angle: float = math.radians(15.0)

    def __post_init__(self) -> None:
        _real("friction", self.friction, 0.0, open_low=True)
        _real("min_contact_distance", self.min_contact_distance, 0.0, open_low=False)
        _count("SamplerParams.candidates_per_grasp", self.candidates_per_grasp, 1)
        _count("SamplerParams.max_rounds", self.max_rounds, 1)
        _real("prune_distance", self.prune_distance, 0.0, open_low=False)
        _real("prune_angle", self.prune_angle, 0.0, math.pi / 2, open_low=False)

    @property
    def cone_half_angle(self) -> float:
        """float: ``atan(friction)``, radians."""
        return math.atan(self.friction)


@dataclass(frozen=True)
class SampleResult:
    """Outcome of :func:`sample_antipodal_grasps`.

    Attributes
    ----------
    grasps : list[Grasp]
        The accepted grasps, at most ``requested``, in the order they were found.
    requested : int
        The ``n`` asked for.
    found : int
        ``len(grasps)``.
    candidates : int
        Surface points tried, over all rounds.
    rounds : int
        Rounds run.
    """

    grasps: list[Grasp]
    requested: int
    found: int
    candidates: int
    rounds: int

    @property
    def shortfall(self) -> int:
        """int: ``requested - found`` (0 when every requested grasp was found)."""
        return self.requested - self.found


# ------------------------------------------------------------------ vector helpers


def _unit_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``(n, 3)`` ``v`` normalised, and a ``(n,)`` mask of non-zero finite rows."""
    norm = np.linalg.norm(v, axis=1)
    good = np.isfinite(norm) & (norm > 1e-300)
    return v / np.where(good, norm, 1.0)[:, None], good


def in_friction_cone(axis: np.ndarray, inward_normal: np.ndarray, mu: float) -> np.ndarray:
    """Whether each line of force lies inside its Coulomb friction cone.

    True where the angle between ``axis[i]`` and ``inward_normal[i]`` is at most
    ``atan(mu)`` (boundary included up to rounding). Neither input needs to be unit
    length; zero or non-finite rows give ``False``.

    Parameters
    ----------
    axis : (n, 3) float64
        Directions of the force applied at each contact (for jaw 1 of a grasp:
        ``c2 - c1``). A single ``(3,)`` row is broadcast.
    inward_normal : (n, 3) float64
        Inward surface normals at the contacts (``-`` outward face normal). A
        single ``(3,)`` row is broadcast.
    mu : float
        Friction coefficient, ``>= 0``.

    Returns
    -------
    inside : (n,) bool

    Raises
    ------
    ParameterError
        Shapes that do not broadcast to ``(n, 3)``, or ``mu`` negative or not finite.
    """
    if isinstance(mu, bool) or not isinstance(mu, Real) or not math.isfinite(mu) or mu < 0:
        raise ParameterError(f"mu must be a finite number >= 0, got {mu!r}")
    a = np.asarray(axis, dtype=np.float64)
    b = np.asarray(inward_normal, dtype=np.float64)
    a = a.reshape(1, 3) if a.shape == (3,) else a
    b = b.reshape(1, 3) if b.shape == (3,) else b
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != 3 or b.shape[1] != 3:
        raise ParameterError(f"axis and inward_normal must be (n, 3), got {a.shape}, {b.shape}")
    if len(a) != len(b) and 1 not in (len(a), len(b)):
        raise ParameterError(f"axis and inward_normal differ in length: {len(a)} vs {len(b)}")
    a, b = np.broadcast_arrays(a, b)
    ua, good_a = _unit_rows(a)
    ub, good_b = _unit_rows(b)
    cos = np.einsum("ij,ij->i", ua, ub)
    return good_a & good_b & (cos >= 1.0 / math.sqrt(1.0 + float(mu) ** 2) - _COS_ATOL)


def _cone_directions(center: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """``(n, 3)`` unit directions uniform on the caps of half-angle ``half_angle`` around the
    ``(n, 3)`` unit rows of ``center``."""
    n = len(center)
    helper = np.where((np.abs(center[:, 0]) < 0.9)[:, None], [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(center, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(center, u)
    # Uniform on a spherical cap: cos(theta) uniform in [cos(half_angle), 1].
    cos_t = 1.0 - rng.random(n) * (1.0 - math.cos(half_angle))
    sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, None))
    phi = rng.random(n) * (2.0 * math.pi)
    d = (
        cos_t[:, None] * center
        + (sin_t * np.cos(phi))[:, None] * u
        + (sin_t * np.sin(phi))[:, None] * v
    )
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _sample_points(
    triangles: np.ndarray, cdf: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` area-weighted points on ``(k, 3, 3)`` triangles with cumulative areas ``cdf``.

    Returns the ``(n,) int64`` local triangle index and the ``(n, 3) float64`` point.
    """
    pick = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    pick = np.minimum(pick, len(cdf) - 1).astype(np.int64)
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1.0
    r1, r2 = np.where(flip, 1.0 - r1, r1), np.where(flip, 1.0 - r2, r2)
    tri = triangles[pick]
    points = (
        tri[:, 0] + r1[:, None] * (tri[:, 1] - tri[:, 0]) + r2[:, None] * (tri[:, 2] - tri[:, 0])
    )
    return pick, points


def _axis_angle_close(
    centers: np.ndarray,
    axes: np.ndarray,
    center: np.ndarray,
    axis: np.ndarray,
    distance: float,
    cos_angle: float,
) -> bool:
    """Whether a grasp ``(center, axis)`` duplicates any of the kept ``(k, 3)`` rows."""
    if len(centers) == 0:
        return False
    near = np.linalg.norm(centers - center, axis=1) < distance
    aligned = np.abs(axes @ axis) >= cos_angle - _COS_ATOL
    return bool(np.any(near & aligned))


# ------------------------------------------------------------------------ sampler


def _check_inputs(
    mesh: Any, n: Any, gripper: Any, params: Any, seed: Any, faces: Any
) -> tuple[int, SamplerParams, np.random.Generator, np.ndarray]:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ParameterError(f"mesh must be a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
    n = _count("n", n, 0)
    if not isinstance(gripper, GripperSpec):
        raise ParameterError(f"gripper must be a GripperSpec, got {type(gripper).__name__}")
    params = SamplerParams() if params is None else params
    if not isinstance(params, SamplerParams):
        raise ParameterError(f"params must be a SamplerParams, got {type(params).__name__}")
    rng = check_seed(seed)
    m = len(mesh.faces)
    if faces is None:
        subset = np.arange(m, dtype=np.int64)
    else:
        ids = np.asarray(faces)
        if ids.dtype == bool:
            if ids.shape != (m,):
                raise ParameterError(f"faces as a mask must have shape ({m},), got {ids.shape}")
            ids = np.flatnonzero(ids)
        if ids.ndim != 1 or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise ParameterError(
                f"faces must be a 1-D integer array of face indices, got {ids.shape} {ids.dtype}"
            )
        if ids.size == 0:
            raise ParameterError("faces is empty: no surface to sample")
        if ids.min() < 0 or ids.max() >= m:
            raise ParameterError(f"faces must index 0..{m - 1}")
        subset = np.unique(ids.astype(np.int64))
    return n, params, rng, subset


def sample_antipodal_grasps(
    mesh: trimesh.Trimesh,
    n: int,
    gripper: GripperSpec,
    params: SamplerParams | None = None,
    seed: int | np.random.Generator = 0,
    faces: np.ndarray | None = None,
) -> SampleResult:
    """Sample up to ``n`` distinct antipodal parallel-jaw grasps on ``mesh``.

    See the module docstring for the method. Each round draws
    ``params.candidates_per_grasp * n`` surface points; rounds stop as soon as
    ``n`` grasps are kept or after ``params.max_rounds``. A warning is logged when
    fewer than ``n`` are found (never an exception).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The object, metres, faces wound outwards.
    n : int
        Number of grasps wanted, ``>= 0``.
    gripper : GripperSpec
        Its ``max_opening`` / ``min_opening`` bound the width and start the jaws.
    params : SamplerParams or None
        Sampler settings (default ``SamplerParams()``).
    seed : int or numpy.random.Generator
        Source of all randomness; the same seed gives the same grasps.
    faces : (k,) int64 or (m,) bool, optional
        Sample only on these faces (indices or a mask), e.g. one segment; both
        contacts of every returned grasp then lie on them.

    Returns
    -------
    SampleResult
        ``min(n, found)`` grasps, each with ``c1`` on the sampled side, and counts.

    Raises
    ------
    ParameterError
        Bad ``mesh``, ``n``, ``gripper``, ``params``, ``seed`` or ``faces``, or the
        sampled faces have zero total area.
    """
    n, params, rng, subset = _check_inputs(mesh, n, gripper, params, seed, faces)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    mesh_faces = np.asarray(mesh.faces, dtype=np.int64)
    in_subset = np.zeros(len(mesh_faces), dtype=bool)
    in_subset[subset] = True
    area = np.asarray(mesh.area_faces, dtype=np.float64)[subset]
    cdf = np.cumsum(area)
    if not (len(cdf) and cdf[-1] > 0):
        raise ParameterError("faces have zero total area: no surface to sample")
    triangles = vertices[mesh_faces[subset]]
    face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
    mu = params.friction
    half_angle = params.cone_half_angle
    eps = _RAY_EPS * float(np.linalg.norm(mesh.extents))
    cos_prune = math.cos(params.prune_angle)

    grasps: list[Grasp] = []
    kept_centers = np.empty((0, 3))
    kept_axes = np.empty((0, 3))
    candidates = 0
    rounds = 0

    def acceptable(c1, c2, n1, n2) -> np.ndarray:
        """(k,) bool: the antipodal, width and distance checks on (k, 3) contacts/normals."""
        with np.errstate(invalid="ignore", divide="ignore"):
            d = c2 - c1
            width = np.linalg.norm(d, axis=1)
            return (
                in_friction_cone(d, -n1, mu)
                & in_friction_cone(-d, -n2, mu)
                & (width <= gripper.max_opening)
                & (width >= gripper.min_opening)
                & (width >= params.min_contact_distance)
            )

    while len(grasps) < n and rounds < params.max_rounds:
        rounds += 1
        k = params.candidates_per_grasp * n
        candidates += k
        local, points = _sample_points(triangles, cdf, k, rng)
        axes = _cone_directions(-face_normals[subset[local]], half_angle, rng)
        face, opposite = first_hits(mesh, points + eps * axes, axes)
        hit = face >= 0
        if not hit.any():
            continue
        points, axes, opposite = points[hit], axes[hit], opposite[hit]
        jaws = close_jaws(
            mesh, 0.5 * (points + opposite), axes, gripper.max_opening, gripper.min_opening
        )
        f = jaws.faces
        good = jaws.ok & (f >= 0).all(axis=1)
        good[good] &= in_subset[f[good]].all(axis=1)
        idx = np.flatnonzero(good)
        c1, c2 = jaws.points[idx, 0], jaws.points[idx, 1]
        idx = idx[acceptable(c1, c2, jaws.normals[idx, 0], jaws.normals[idx, 1])]
        if len(idx) == 0:
            continue
        c1, c2 = jaws.points[idx, 0], jaws.points[idx, 1]
        centers = 0.5 * (c1 + c2)
        grasp_axes = (c2 - c1) / np.linalg.norm(c2 - c1, axis=1, keepdims=True)
        # Greedy pruning: a loop over the accepted candidates only.
        for j, i in enumerate(idx):
            if len(grasps) == n:
                break
            if _axis_angle_close(
                kept_centers, kept_axes, centers[j], grasp_axes[j], params.prune_distance, cos_prune
            ):
                continue
            try:
                g = Grasp.from_contacts(
                    vertices, mesh_faces, c1[j], int(f[i, 0]), c2[j], int(f[i, 1])
                )
            except GraspError:
                continue
            # The contacts were snapped onto their triangles: re-check exactly what is returned.
            ids = [g.c1.face, g.c2.face]
            if not acceptable(
                g.c1.point[None], g.c2.point[None], face_normals[ids[:1]], face_normals[ids[1:]]
            )[0]:
                continue
            if _axis_angle_close(
                kept_centers, kept_axes, g.center, g.axis, params.prune_distance, cos_prune
            ):
                continue
            grasps.append(g)
            kept_centers = np.vstack([kept_centers, g.center])
            kept_axes = np.vstack([kept_axes, g.axis])

    if len(grasps) < n:
        logger.warning(
            "sample_antipodal_grasps: found %d of %d requested grasps after %d rounds "
            "(%d candidates); the object may be too wide for the gripper (max_opening %.4g m) "
            "or the friction cone (mu = %.3g) too narrow",
            len(grasps),
            n,
            rounds,
            candidates,
            gripper.max_opening,
            mu,
        )
    return SampleResult(
        grasps=grasps, requested=n, found=len(grasps), candidates=candidates, rounds=rounds
    )
