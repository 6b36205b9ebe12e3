"""Closing parallel jaws on a mesh, many grasps at once.

The batched form of the rule of :meth:`segxfer.grasp.Grasp.from_center_axis`:
with ``h = max_opening / 2`` the jaws start at ``center -+ h * axis`` and move
along the axis towards the center; the first surface each meets within ``h`` is
its contact. Used by the grasp sampler, the robustness estimate (which re-closes
the jaws on perturbed poses) and the re-planner.

One difference, for speed: on a watertight mesh, whether a jaw *starts inside*
the object (the object is wider than the gripper there) is read from the
orientation of the face its ray meets first, near or far — with outward normals
a ray leaving the solid meets a back face — instead of a point-in-solid query.
That needs consistently outward-wound faces, which :func:`segxfer.io.load_mesh`
and the synthetic meshes guarantee. On open meshes the check is skipped, as in
:meth:`~segxfer.grasp.Grasp.from_center_axis`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from segxfer.errors import ParameterError

__all__ = ["JAW_FAILURES", "JawContacts", "close_jaws", "first_hits", "lines_near"]

#: Codes of :attr:`JawContacts.failure` (0 = closed on the object).
JAW_FAILURES = {
    0: "ok",
    1: "miss",  # neither jaw meets the surface within max_opening / 2
    2: "one_jaw_misses",  # only one jaw meets it
    3: "too_wide",  # a jaw starts inside the object
    4: "too_narrow",  # the contacts coincide or are closer than min_opening
}


@dataclass(frozen=True)
class JawContacts:
    """Where closing jaws touch the mesh.

    Attributes
    ----------
    faces : (n, 2) int64
        Face touched by jaw 1 (``c1``, on the ``-axis`` side) and jaw 2; -1 where none.
    points : (n, 2, 3) float64
        Contact points (NaN where none).
    normals : (n, 2, 3) float64
        Outward unit normals of the touched faces (NaN where none).
    failure : (n,) int8
        0 where the jaws closed on the object, else a key of :data:`JAW_FAILURES`.
    """

    faces: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    failure: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        """(n,) bool, closed on the object."""
        return self.failure == 0

    @property
    def width(self) -> np.ndarray:
        """(n,) float64 distance between the contacts (NaN where not closed)."""
        return np.linalg.norm(self.points[:, 1] - self.points[:, 0], axis=1)


def first_hits(
    mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """First surface hit of each ray (``mesh.ray``: embreex when available).

    Parameters
    ----------
    origins, directions : (n, 3) float64
        Ray origins and unit directions.

    Returns
    -------
    face : (n,) int64
        Face hit first, -1 where none.
    point : (n, 3) float64
        Hit point, recomputed in float64 on the hit face's plane; NaN where none.
    """
    n = len(origins)
    face = np.full(n, -1, dtype=np.int64)
    point = np.full((n, 3), np.nan)
    if n == 0:
        return face, point
    tri, ray, loc = mesh.ray.intersects_id(
        ray_origins=origins, ray_directions=directions, multiple_hits=False, return_locations=True
    )
    tri = np.asarray(tri, dtype=np.int64)
    ray = np.asarray(ray, dtype=np.int64)
    loc = np.asarray(loc, dtype=np.float64).reshape(-1, 3)
    if len(ray) == 0:
        return face, point
    t = np.einsum("ij,ij->i", loc - origins[ray], directions[ray])
    order = np.lexsort((t, ray))
    first = order[np.r_[True, np.diff(ray[order]) != 0]]
    face[ray[first]] = tri[first]
    # Recompute the point in float64 on the hit face's plane (embree reports float32).
    n_f = mesh.face_normals[tri[first]]
    v0 = mesh.vertices[mesh.faces[tri[first], 0]]
    o, d = origins[ray[first]], directions[ray[first]]
    denom = np.einsum("ij,ij->i", d, n_f)
    safe = np.abs(denom) > 1e-12
    s = np.where(safe, np.einsum("ij,ij->i", v0 - o, n_f) / np.where(safe, denom, 1.0), t[first])
    point[ray[first]] = o + s[:, None] * d
    return face, point


def close_jaws(
    mesh: trimesh.Trimesh,
    centers: np.ndarray,
    axes: np.ndarray,
    max_opening: float,
    min_opening: float = 0.0,
    watertight: bool | None = None,
) -> JawContacts:
    """Close the jaws of many grasps on ``mesh``.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Outward-wound faces.
    centers : (n, 3) float64
        Midpoints between the jaws' start positions.
    axes : (n, 3) float64
        Closing directions; normalised here (zero rows fail with ``miss``).
    max_opening, min_opening : float
        Gripper opening range (same units as the mesh).
    watertight : bool, optional
        ``mesh.is_watertight`` when the caller knows it already
        (:func:`segxfer.mesh.is_watertight` of its faces); asked of ``mesh`` when None.

    Returns
    -------
    JawContacts
    """
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    axes = np.asarray(axes, dtype=np.float64).reshape(-1, 3)
    if len(centers) != len(axes):
        raise ParameterError(f"centers and axes differ in length: {len(centers)} vs {len(axes)}")
    if not (np.isfinite(centers).all() and np.isfinite(axes).all()):
        raise ParameterError("centers and axes must be finite")
    if not (0 <= min_opening < max_opening):
        raise ParameterError(
            f"need 0 <= min_opening < max_opening, got {min_opening}, {max_opening}"
        )
    n = len(centers)
    norm = np.linalg.norm(axes, axis=1)
    valid = norm > 1e-12
    unit = np.where(valid[:, None], axes / np.where(valid, norm, 1.0)[:, None], [1.0, 0.0, 0.0])
    half = 0.5 * max_opening
    tol = 1e-6 * float(np.linalg.norm(mesh.extents))
    origins = np.concatenate([centers - half * unit, centers + half * unit])
    directions = np.concatenate([unit, -unit])
    face, point = first_hits(mesh, origins, directions)
    t = np.einsum("ij,ij->i", point - origins, directions)
    # A jaw that starts inside the solid first meets a face from behind, near or far.
    met = face >= 0
    inside = np.zeros(2 * n, dtype=bool)
    if watertight is None:
        watertight = bool(mesh.is_watertight)
    if watertight:  # as Grasp.from_center_axis: only a closed surface has an inside
        inside[met] = np.einsum("ij,ij->i", mesh.face_normals[face[met]], directions[met]) > 0
    hit = met & (t <= half + tol)
    face = np.where(hit, face, -1)
    point[~hit] = np.nan
    normals = np.full((2 * n, 3), np.nan)
    normals[hit] = mesh.face_normals[face[hit]]
    f2, p2, n2 = (
        face.reshape(2, n).T,
        point.reshape(2, n, 3).transpose(1, 0, 2),
        normals.reshape(2, n, 3).transpose(1, 0, 2),
    )
    hits = hit.reshape(2, n).T
    failure = np.zeros(n, dtype=np.int8)
    width = np.linalg.norm(p2[:, 1] - p2[:, 0], axis=1)
    failure[np.nan_to_num(width, nan=np.inf) <= max(min_opening, tol)] = 4
    failure[hits.sum(axis=1) == 1] = 2
    failure[hits.sum(axis=1) == 0] = 1
    failure[inside.reshape(2, n).T.any(axis=1)] = 3
    failure[~valid] = 1
    return JawContacts(f2.copy(), p2.copy(), n2.copy(), failure)


def lines_near(
    center: np.ndarray,
    axis: np.ndarray,
    radius: float,
    max_angle: float,
    n: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` grasp lines near one: centers uniform in the ball of ``radius`` about
    ``center (3,)``, unit axes uniform on the spherical cap of half-angle
    ``max_angle`` (radians) about the unit ``axis (3,)``.

    Returns
    -------
    centers, axes : (n, 3) float64
    """
    d = rng.normal(size=(n, 3))
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
    centers = center + d * (radius * rng.random(n) ** (1.0 / 3.0))[:, None]
    cos_t = 1.0 - rng.random(n) * (1.0 - np.cos(max_angle))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = rng.random(n) * 2 * np.pi
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    axes = cos_t[:, None] * axis + sin_t[:, None] * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w
    )
    return centers, axes
