"""A small, explicit parallel-jaw grasp model.

A grasp is two contacts on a triangle mesh (CASE 2017 paper, Sections III.C and VI):
each :class:`Contact` stores its point, the index of the face it lies on and its
barycentric coordinates on that face, so the contact can be re-applied to the same
triangle after the mesh is moved, scaled or warped (:meth:`Contact.position`). The
paper's parameterisation ``g = (x, v)`` is derived from the contacts:

* ``center = (c1 + c2) / 2``,
* ``axis = (c2 - c1) / |c2 - c1|`` (unit, from c1 to c2),
* ``width = |c2 - c1|``.

Units are metres. The gripper is always an explicit :class:`GripperSpec` argument.

Closing the jaws
----------------
:meth:`Grasp.from_center_axis` closes the jaws the way Dex-Net does. With
``h = gripper.max_opening / 2`` the jaws start at ``s1 = center - h * axis`` and
``s2 = center + h * axis`` and each moves along the axis towards ``center``; the
first surface point each one meets, at most ``h`` (plus the tolerance) from its
start, is its contact. The rule, in the order it is checked:

1. ``axis`` must be a unit vector (``||axis| - 1| <= AXIS_ATOL``), else
   :class:`GraspError` naming ``"axis"``; it is never normalised silently.
2. If the mesh is watertight (``mesh.is_watertight``) and a jaw start lies inside the
   solid, the object is wider than ``max_opening`` along that line and
   :class:`GraspError` names that jaw (``"c1"`` or ``"c2"``); ``mesh.contains``
   decides, and a start exactly on the surface may go either way. On open meshes
   this check is skipped and a jaw that starts inside material contacts the first
   surface it meets.
3. If neither jaw meets the surface before the center (the line misses the mesh
   within ``h`` of the center) the error names ``"center"``; if only one misses,
   it names that jaw.
4. Orientation of faces is ignored: front and back faces are both contacts.
5. The two contacts must be distinct (else ``"width"``), and the grasp must pass
   :meth:`Grasp.validate` with the gripper (``width >= min_opening``).

Both contacts lie on the line, so the grasp's axis equals the given ``axis``; its
center is the midpoint of the contacts, which equals the given ``center`` only when
the surface is symmetric about it. Rays are cast with ``mesh.ray.intersects_id``
(embreex when available; trimesh's fallback intersector needs ``rtree``); hit points
are recomputed in float64 on the hit face's plane.

Tolerances
----------
Distances are compared with ``rtol * d``, where ``d`` is the bounding-box diagonal
of the ``vertices`` passed (``rtol`` defaults to :data:`DEFAULT_RTOL`), so results do
not depend on the unit or size of the mesh. Barycentric coordinates must sum to 1
within :data:`BARYCENTRIC_ATOL` and be ``>= -BARYCENTRIC_ATOL``; an axis is unit if
its norm is within :data:`AXIS_ATOL` of 1.

Errors
------
Invalid grasp data raises :class:`GraspError`, whose ``field`` attribute names the
offending field (``"c1.point"``, ``"width"``, ``"axis"``, ``"pose"`` ...) and whose
``reason`` says what is wrong. Malformed arrays (wrong shape, non-finite, indices
out of range in the batch helpers) and invalid :class:`GripperSpec` values raise
:class:`~segxfer.errors.ParameterError`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np
import trimesh

from segxfer._validation import as_points, frozen, vector3
from segxfer.conventions import POSE_CONVENTION
from segxfer.errors import ParameterError, SegxferError
from segxfer.jaws import first_hits

__all__ = [
    "AXIS_ATOL",
    "BARYCENTRIC_ATOL",
    "DEFAULT_RTOL",
    "POSE_CONVENTION",
    "Contact",
    "Grasp",
    "GraspError",
    "GripperSpec",
    "barycentric_of",
    "contact_points",
    "contacts_from_barycentric",
    "grasp_poses",
]

#: Default distance tolerance, as a fraction of the mesh's bounding-box diagonal.
DEFAULT_RTOL = 1e-6
#: Absolute tolerance on the sum (== 1) and sign (>= 0) of barycentric coordinates.
BARYCENTRIC_ATOL = 1e-6
#: Absolute tolerance on the norm of a unit axis.
AXIS_ATOL = 1e-6
# Below this norm the default approach direction falls back to world y.
_FALLBACK_NORM = 1e-6


class GraspError(SegxferError, ValueError):
    """A grasp is invalid or could not be formed; the message names the field.

    Parameters
    ----------
    field : str
        The offending field, e.g. ``"c1.point"``, ``"width"``, ``"axis"``.
    reason : str
        What is wrong, in words a user can act on.
    code : str, optional
        A machine-readable kind where one is known: ``"too_wide"`` when the object is
        wider than the gripper's ``max_opening`` (a jaw starts inside it, or the width
        exceeds it) — the error a mesh in the wrong units gives.
    """

    def __init__(self, field: str, reason: str, code: str | None = None):
        self.field = str(field)
        self.reason = reason
        self.code = code
        super().__init__(f"{self.field}: {reason}")


# ----------------------------------------------------------------------- gripper


def _positive_real(name: str, value: Any, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ParameterError(f"{name} must be a real number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be {bound}, got {value!r}")
    return value


@dataclass(frozen=True)
class GripperSpec:
    """Geometry of a parallel-jaw gripper.

    Parameters
    ----------
    max_opening : float
        Largest distance between the finger pads, metres. Default 0.085
        (Robotiq 2F-85 stroke).
    min_opening : float
        Smallest distance between the pads when closed on an object, metres,
        ``0 <= min_opening < max_opening``.
    finger_depth : float
        Length of the finger pads along the approach direction (the z axis of
        :data:`POSE_CONVENTION`), metres: how far the pads reach from the
        fingertips back towards the palm. Object material can sit between the
        jaws up to this depth. In the pose frame the pads are centred on the grasp
        center and span ``z`` in ``[-finger_depth / 2, +finger_depth / 2]``. Not used
        when closing jaws along a line; kept so exporters and collision checks
        share one gripper description.
    name : str
        Identifier of the gripper model, stored with exports.

    Raises
    ------
    ParameterError
        A value is not a finite number, a length is not positive, or
        ``min_opening >= max_opening``.
    """

    max_opening: float = 0.085
    min_opening: float = 0.0
    finger_depth: float = 0.02
    name: str = "robotiq-2f85"

    def __post_init__(self) -> None:
        max_opening = _positive_real("max_opening", self.max_opening)
        min_opening = _positive_real("min_opening", self.min_opening, allow_zero=True)
        finger_depth = _positive_real("finger_depth", self.finger_depth)
        if min_opening >= max_opening:
            raise ParameterError(
                f"min_opening must be < max_opening, got {min_opening!r} >= {max_opening!r}"
            )
        if not isinstance(self.name, str) or not self.name:
            raise ParameterError(f"name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "max_opening", max_opening)
        object.__setattr__(self, "min_opening", min_opening)
        object.__setattr__(self, "finger_depth", finger_depth)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict of the four fields."""
        return {
            "name": self.name,
            "max_opening": self.max_opening,
            "min_opening": self.min_opening,
            "finger_depth": self.finger_depth,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GripperSpec:
        """Inverse of :meth:`to_dict`; missing keys take the defaults."""
        if not isinstance(data, Mapping):
            raise ParameterError(f"gripper must be a mapping, got {type(data).__name__}")
        unknown = set(data) - {"name", "max_opening", "min_opening", "finger_depth"}
        if unknown:
            raise ParameterError(f"gripper has unknown keys {sorted(unknown)}")
        return cls(**data)


# ------------------------------------------------------------------ array helpers


def _mesh_arrays(vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    """Check and convert ``(n, 3) float64`` vertices and ``(m, 3) int64`` faces."""
    v = as_points(vertices, "vertices")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ParameterError(f"faces must have shape (m, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ParameterError(f"faces must have an integer dtype, got {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ParameterError(f"faces index vertices outside 0..{len(v) - 1}")
    return v, f


def _scale(vertices: np.ndarray) -> float:
    """Bounding-box diagonal of ``(n, 3) float64`` vertices (0 when empty)."""
    if len(vertices) == 0:
        return 0.0
    return float(np.linalg.norm(np.ptp(vertices, axis=0)))


def _face_ids(face_ids: Any, n_faces: int) -> np.ndarray:
    ids = np.asarray(face_ids)
    if ids.ndim != 1:
        raise ParameterError(f"face_ids must have shape (n,), got {ids.shape}")
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise ParameterError(f"face_ids must have an integer dtype, got {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    if ids.size and (ids.min() < 0 or ids.max() >= n_faces):
        raise ParameterError(f"face_ids must lie in 0..{n_faces - 1}")
    return ids


def _barycentric(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentrics of the projections of ``points`` onto the triangles' planes.

    ``triangles`` is ``(n, 3, 3) float64``, ``points`` is ``(n, 3) float64``; returns
    ``(n, 3) float64`` (NaN rows for degenerate triangles).
    """
    a = triangles[:, 0]
    e0 = triangles[:, 1] - a
    e1 = triangles[:, 2] - a
    r = points - a
    d00 = np.einsum("ij,ij->i", e0, e0)
    d01 = np.einsum("ij,ij->i", e0, e1)
    d11 = np.einsum("ij,ij->i", e1, e1)
    d20 = np.einsum("ij,ij->i", r, e0)
    d21 = np.einsum("ij,ij->i", r, e1)
    denom = d00 * d11 - d01 * d01
    # |e0 x e1|^2 == denom; zero (to rounding) for degenerate triangles
    degenerate = denom <= 1e-24 * d00 * d11
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = (d11 * d20 - d01 * d21) / denom
        b2 = (d00 * d21 - d01 * d20) / denom
    out = np.column_stack([1.0 - b1 - b2, b1, b2])
    out[degenerate] = np.nan
    return out


def barycentric_of(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, points: np.ndarray
) -> np.ndarray:
    """Barycentric coordinates of points on (the planes of) given faces.

    Each point is projected orthogonally onto the plane of its face first, so the
    result reproduces the projection, not the point, when the point is off the
    plane. Coordinates are not clipped: a point outside its triangle gets a
    negative coordinate.

    Parameters
    ----------
    vertices : (v, 3) float64
        Vertex positions.
    faces : (m, 3) int64
        Vertex indices of each triangle.
    face_ids : (n,) int64
        Face of each point, in ``0..m-1``.
    points : (n, 3) float64
        Points, one per face id.

    Returns
    -------
    barycentric : (n, 3) float64
        Coordinates with respect to the face's vertices in ``faces`` order; rows
        sum to 1.

    Raises
    ------
    ParameterError
        Bad shapes or dtypes, face ids out of range, or a degenerate (zero-area)
        face, on which barycentric coordinates are undefined.
    """
    v, f = _mesh_arrays(vertices, faces)
    ids = _face_ids(face_ids, len(f))
    p = as_points(points, "points", n=len(ids))
    bary = _barycentric(v[f[ids]], p)
    bad = np.isnan(bary).any(axis=1)
    if np.any(bad):
        raise ParameterError(
            f"faces {np.unique(ids[bad])[:10].tolist()} are degenerate (zero area); "
            "barycentric coordinates are undefined on them"
        )
    return bary


def contacts_from_barycentric(
    vertices: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, bary: np.ndarray
) -> np.ndarray:
    """Points given by barycentric coordinates on faces (re-applied barycentrics).

    Parameters
    ----------
    vertices : (v, 3) float64
        Vertex positions, e.g. after a transform of the mesh the coordinates were
        computed on.
    faces : (m, 3) int64
        Vertex indices of each triangle.
    face_ids : (n,) int64
        Face of each point, in ``0..m-1``.
    bary : (n, 3) float64
        Barycentric coordinates, one row per face id (not checked for sum or sign).

    Returns
    -------
    points : (n, 3) float64
        ``sum_k bary[i, k] * vertices[faces[face_ids[i], k]]``.
    """
    v, f = _mesh_arrays(vertices, faces)
    ids = _face_ids(face_ids, len(f))
    b = as_points(bary, "bary", n=len(ids))
    return np.einsum("nk,nkj->nj", b, v[f[ids]])


def _closest_on_triangles(triangles: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(n, 3) float64`` closest points on ``(n, 3, 3)`` triangles to ``(n, 3)`` points."""
    return np.asarray(trimesh.triangles.closest_point(triangles, points), dtype=np.float64)


# ----------------------------------------------------------------------- contact


@dataclass(frozen=True, eq=False)
class Contact:
    """A contact point on a face of a triangle mesh.

    Parameters
    ----------
    point : (3,) float64
        Position of the contact, metres.
    face : int
        Index into the mesh's faces of the triangle the point lies on.
    barycentric : (3,) float64
        Coordinates of ``point`` with respect to the face's three vertices (in the
        order of ``faces[face]``): they sum to 1 and are non-negative, both within
        :data:`BARYCENTRIC_ATOL`.

    Notes
    -----
    The constructor checks shapes, finiteness and the barycentric constraints but
    not that ``point`` matches ``face`` and ``barycentric`` (that needs the mesh:
    see :meth:`Grasp.validate`). Arrays are stored as read-only float64 copies.
    Contacts compare equal when all three fields are exactly equal.

    Raises
    ------
    GraspError
        Naming ``"point"``, ``"face"`` or ``"barycentric"``.
    """

    point: np.ndarray
    face: int
    barycentric: np.ndarray

    def __post_init__(self) -> None:
        point = np.array(self.point, dtype=np.float64)
        if point.shape != (3,) or not np.all(np.isfinite(point)):
            raise GraspError("point", f"must be 3 finite numbers, got {point.tolist()}")
        face = self.face
        if isinstance(face, bool) or not isinstance(face, Integral):
            raise GraspError("face", f"must be an integer, got {face!r}")
        if face < 0:
            raise GraspError("face", f"must be >= 0, got {face}")
        bary = np.array(self.barycentric, dtype=np.float64)
        if bary.shape != (3,) or not np.all(np.isfinite(bary)):
            raise GraspError("barycentric", f"must be 3 finite numbers, got {bary.tolist()}")
        _check_barycentric("barycentric", bary)
        object.__setattr__(self, "point", frozen(point))
        object.__setattr__(self, "face", int(face))
        object.__setattr__(self, "barycentric", frozen(bary))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Contact):
            return NotImplemented
        return (
            self.face == other.face
            and np.array_equal(self.point, other.point)
            and np.array_equal(self.barycentric, other.barycentric)
        )

    def __hash__(self) -> int:
        return hash((tuple(self.point.tolist()), self.face, tuple(self.barycentric.tolist())))

    @classmethod
    def on_face(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        face: int,
        point: np.ndarray,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> Contact:
        """Contact at ``point`` on triangle ``face``.

        The point is replaced by the closest point of the triangle (its projection
        onto the triangle's plane when that falls inside the triangle), the
        barycentric coordinates of that point are computed, tiny negative values
        are clipped to 0 and renormalised, and the stored point is recomputed from
        them, so ``contact.position(vertices, faces)`` reproduces it.

        Parameters
        ----------
        vertices : (v, 3) float64
            Vertex positions.
        faces : (m, 3) int64
            Vertex indices of each triangle.
        face : int
            Index of the triangle, ``0..m-1``.
        point : (3,) float64
            A point on (or within tolerance of) the triangle.
        rtol : float
            The point may be at most ``rtol * d`` from the triangle, ``d`` being the
            bounding-box diagonal of ``vertices``.

        Raises
        ------
        GraspError
            ``"face"`` out of range or degenerate, or ``"point"`` farther than the
            tolerance from the triangle.
        """
        v, f = _mesh_arrays(vertices, faces)
        p = vector3(point, "point")
        if isinstance(face, bool) or not isinstance(face, Integral):
            raise GraspError("face", f"must be an integer, got {face!r}")
        if not 0 <= face < len(f):
            raise GraspError("face", f"{face} is outside 0..{len(f) - 1}")
        tri = v[f[face]]
        closest = _closest_on_triangles(tri[None], p[None])[0]
        distance = float(np.linalg.norm(p - closest))
        tol = rtol * _scale(v)
        if distance > tol:
            raise GraspError(
                "point",
                f"is {distance:.3g} m from face {face}, more than the tolerance {tol:.3g} m",
            )
        bary = _barycentric(tri[None], closest[None])[0]
        if np.isnan(bary).any():
            raise GraspError("face", f"face {face} is degenerate (zero area)")
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum()
        return cls(point=bary @ tri, face=int(face), barycentric=bary)

    def position(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Re-apply the barycentric coordinates to the (possibly moved) face.

        Parameters
        ----------
        vertices : (v, 3) float64
            Vertex positions, e.g. the mesh after a rigid or affine transform;
            ``faces`` must be the same faces the contact was computed on.
        faces : (m, 3) int64
            Vertex indices of each triangle.

        Returns
        -------
        point : (3,) float64
            ``barycentric @ vertices[faces[face]]``.

        Raises
        ------
        GraspError
            ``"face"`` is out of range for ``faces``.
        """
        v, f = _mesh_arrays(vertices, faces)
        if self.face >= len(f):
            raise GraspError("face", f"{self.face} is outside 0..{len(f) - 1}")
        return self.barycentric @ v[f[self.face]]

    def reapplied(self, vertices: np.ndarray, faces: np.ndarray) -> Contact:
        """Contact with the same face and barycentrics, point re-applied to ``vertices``.

        See :meth:`position` for the parameters.
        """
        return Contact(self.position(vertices, faces), self.face, self.barycentric)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict: ``point`` and ``barycentric`` lists, ``face`` int."""
        return {
            "point": self.point.tolist(),
            "face": self.face,
            "barycentric": self.barycentric.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Contact:
        """Inverse of :meth:`to_dict` (exact: floats round-trip through JSON)."""
        if not isinstance(data, Mapping):
            raise GraspError("contact", f"must be a mapping, got {type(data).__name__}")
        keys = {"point", "face", "barycentric"}
        missing = keys - set(data)
        if missing:
            raise GraspError(sorted(missing)[0], "is missing")
        unknown = set(data) - keys
        if unknown:
            raise GraspError(sorted(unknown)[0], "is not a contact field")
        return cls(point=data["point"], face=data["face"], barycentric=data["barycentric"])


def _check_barycentric(field: str, bary: np.ndarray) -> None:
    total = float(bary.sum())
    if abs(total - 1.0) > BARYCENTRIC_ATOL:
        raise GraspError(field, f"must sum to 1, sums to {total!r}")
    low = float(bary.min())
    if low < -BARYCENTRIC_ATOL:
        raise GraspError(field, f"must be non-negative, has {low!r}")


def _prefixed(prefix: str, error: GraspError) -> GraspError:
    return GraspError(f"{prefix}.{error.field}", error.reason)


# ------------------------------------------------------------------------- grasp


@dataclass(frozen=True)
class Grasp:
    """A parallel-jaw grasp given by its two contacts.

    Parameters
    ----------
    c1, c2 : Contact
        The contacts of the two jaws. The axis points from ``c1`` to ``c2``.

    Raises
    ------
    GraspError
        ``"c1"``/``"c2"`` is not a :class:`Contact`, or ``"width"``: the contacts
        coincide, so the axis is undefined.

    Notes
    -----
    The constructor does not check the contacts against a mesh or a gripper; use
    :meth:`validate`. The approach direction is not part of a grasp (the paper's
    ``g = (x, v)``); pass it to :meth:`pose`.
    """

    c1: Contact
    c2: Contact

    def __post_init__(self) -> None:
        for name in ("c1", "c2"):
            if not isinstance(getattr(self, name), Contact):
                raise GraspError(name, f"must be a Contact, got {type(getattr(self, name))}")
        if np.array_equal(self.c1.point, self.c2.point):
            raise GraspError("width", "c1 and c2 coincide, so the grasp axis is undefined")

    # ------------------------------------------------------------- derived values

    @property
    def center(self) -> np.ndarray:
        """(3,) float64: midpoint of the contacts, ``(c1 + c2) / 2``."""
        return 0.5 * (self.c1.point + self.c2.point)

    @property
    def axis(self) -> np.ndarray:
        """(3,) float64: unit vector from ``c1`` to ``c2``."""
        d = self.c2.point - self.c1.point
        return d / np.linalg.norm(d)

    @property
    def width(self) -> float:
        """float: distance between the contacts, ``|c2 - c1|``, metres."""
        return float(np.linalg.norm(self.c2.point - self.c1.point))

    def center_axis(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The paper's parameters plus the width.

        Returns
        -------
        center : (3,) float64
            Midpoint of the contacts.
        axis : (3,) float64
            Unit vector from ``c1`` to ``c2``.
        width : float
            ``|c2 - c1|``.
        """
        return self.center, self.axis, self.width

    # -------------------------------------------------------------- constructors

    @classmethod
    def from_contacts(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray,
        p1: np.ndarray,
        face1: int,
        p2: np.ndarray,
        face2: int,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> Grasp:
        """Grasp from two points and the faces they lie on.

        Parameters
        ----------
        vertices : (v, 3) float64
            Vertex positions.
        faces : (m, 3) int64
            Vertex indices of each triangle.
        p1, p2 : (3,) float64
            Contact points of jaw 1 and jaw 2.
        face1, face2 : int
            Faces of ``p1`` and ``p2``.
        rtol : float
            Tolerance of :meth:`Contact.on_face`.

        Raises
        ------
        GraspError
            As :meth:`Contact.on_face`, with the field prefixed by ``"c1."`` or
            ``"c2."``, or ``"width"`` when the contacts coincide.
        """
        contacts = []
        for name, p, face in (("c1", p1, face1), ("c2", p2, face2)):
            try:
                contacts.append(Contact.on_face(vertices, faces, face, p, rtol=rtol))
            except GraspError as error:
                raise _prefixed(name, error) from None
        return cls(contacts[0], contacts[1])

    @classmethod
    def from_center_axis(
        cls,
        mesh: trimesh.Trimesh,
        center: np.ndarray,
        axis: np.ndarray,
        gripper: GripperSpec,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> Grasp:
        """Close the jaws on ``mesh`` along the line through ``center`` along ``axis``.

        The jaws start ``gripper.max_opening / 2`` either side of ``center`` and
        move towards it; see *Closing the jaws* in the module docstring for the
        exact rule and errors.

        Parameters
        ----------
        mesh : trimesh.Trimesh
            The object. Contact faces index ``mesh.faces``; build it with
            ``process=False`` from other arrays to keep their face order.
        center : (3,) float64
            Point midway between the jaws' start positions, metres.
        axis : (3,) float64
            Unit closing direction; jaw 1 (``c1``) starts on the ``-axis`` side.
        gripper : GripperSpec
            Gives ``max_opening`` (start positions) and ``min_opening`` (checked).
        rtol : float
            Distance tolerance as a fraction of the mesh's bounding-box diagonal.

        Returns
        -------
        grasp : Grasp
            A grasp that passes :meth:`validate` with ``gripper``, whose axis is
            ``axis``.

        Raises
        ------
        GraspError
            ``"axis"`` not a unit vector, ``"c1"``/``"c2"`` a jaw starts inside the
            solid or meets no surface before the center, ``"center"`` neither jaw
            meets the surface, ``"width"`` contacts coincide or the width is below
            ``min_opening``.
        ParameterError
            ``mesh`` is not a Trimesh, ``gripper`` not a GripperSpec, ``center`` or
            ``axis`` not 3 finite numbers.
        """
        if not isinstance(mesh, trimesh.Trimesh):
            raise ParameterError(f"mesh must be a trimesh.Trimesh, got {type(mesh).__name__}")
        _check_gripper(gripper)
        center = vector3(center, "center")
        axis = vector3(axis, "axis")
        norm = float(np.linalg.norm(axis))
        if abs(norm - 1.0) > AXIS_ATOL:
            raise GraspError("axis", f"must be a unit vector, has norm {norm!r}")
        axis = axis / norm
        vertices, faces = _mesh_arrays(mesh.vertices, mesh.faces)
        half = 0.5 * gripper.max_opening
        tol = rtol * _scale(vertices)
        starts = np.stack([center - half * axis, center + half * axis])
        directions = np.stack([axis, -axis])

        if mesh.is_watertight:
            inside = np.asarray(mesh.contains(starts), dtype=bool)
            if inside.any():
                k = int(np.argmax(inside))
                raise GraspError(
                    f"c{k + 1}",
                    f"jaw {k + 1} starts inside the object at {starts[k].tolist()}: the "
                    f"object is wider than max_opening={gripper.max_opening!r} along the "
                    "axis there",
                    code="too_wide",
                )

        tri, location = _first_hits(mesh, starts, directions, half + tol)
        missed = tri < 0
        if missed.all():
            raise GraspError(
                "center",
                f"the line through {center.tolist()} along {axis.tolist()} meets no "
                f"surface within max_opening/2={half!r} of the center",
            )
        if missed.any():
            k = int(np.argmax(missed))
            raise GraspError(
                f"c{k + 1}",
                f"jaw {k + 1} meets no surface between its start {starts[k].tolist()} "
                "and the center",
            )
        grasp = cls.from_contacts(
            vertices, faces, location[0], int(tri[0]), location[1], int(tri[1]), rtol=rtol
        )
        grasp.validate(vertices, faces, gripper, rtol=rtol)
        return grasp

    @classmethod
    def from_pose(
        cls,
        mesh: trimesh.Trimesh,
        pose: np.ndarray,
        gripper: GripperSpec,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> Grasp:
        """Close the jaws along the x axis of a gripper pose (see :data:`POSE_CONVENTION`).

        Equivalent to ``from_center_axis(mesh, pose[:3, 3], pose[:3, 0], gripper)``
        after checking the pose. The pose's y and z axes (the approach) do not
        affect the contacts.

        Parameters
        ----------
        mesh : trimesh.Trimesh
            The object.
        pose : (4, 4) float64
            Rigid transform: orthonormal rotation with det +1 (within 1e-6) and last
            row ``[0, 0, 0, 1]``.
        gripper : GripperSpec
            The gripper.
        rtol : float
            As in :meth:`from_center_axis`.

        Raises
        ------
        GraspError
            ``"pose"`` is not a rigid transform, or as :meth:`from_center_axis`.
        """
        T = np.asarray(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise GraspError("pose", f"must be a finite (4, 4) array, got shape {T.shape}")
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], rtol=0.0, atol=1e-6):
            raise GraspError("pose", f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), rtol=0.0, atol=1e-6) or np.linalg.det(R) < 0:
            raise GraspError("pose", "rotation part must be orthonormal with det +1")
        return cls.from_center_axis(mesh, T[:3, 3], T[:3, 0], gripper, rtol=rtol)

    # ---------------------------------------------------------------------- pose

    def pose(self, approach: np.ndarray | None = None) -> np.ndarray:
        """4x4 gripper pose of this grasp, in the frame of :data:`POSE_CONVENTION`.

        Origin at :attr:`center`; x = :attr:`axis` (c1 -> c2, the jaws close along
        +-x); z = approach direction (the direction the gripper moves towards the
        object); y = z x x, so the frame is right-handed with det +1.

        Parameters
        ----------
        approach : (3,) float64 or None
            Approach direction; its component orthogonal to the axis is used,
            normalised. ``None`` takes the component of world ``-z`` (a top-down
            approach) orthogonal to the axis, or of world ``+y`` when the axis is
            vertical (component of ``-z`` shorter than 1e-6).

        Returns
        -------
        pose : (4, 4) float64
            Columns ``x, y, z`` of the rotation and the translation ``center``.

        Raises
        ------
        GraspError
            ``"approach"`` is zero or parallel to the axis.
        ParameterError
            ``approach`` is not 3 finite numbers.
        """
        x = self.axis
        if approach is None:
            return grasp_poses(self.center[None], x[None])[0]
        a = vector3(approach, "approach")
        z = _orthogonal_part(a, x)
        if not np.linalg.norm(z) > 1e-6 * np.linalg.norm(a):
            raise GraspError("approach", "is zero or parallel to the grasp axis")
        z = z / np.linalg.norm(z)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, 0] = x
        T[:3, 1] = y
        T[:3, 2] = z
        T[:3, 3] = self.center
        return T

    # ---------------------------------------------------------------- validation

    def validate(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        gripper: GripperSpec,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> None:
        """Check the grasp against a mesh and a gripper.

        Checks, in this order, for ``c1`` then ``c2``: the face index is in range
        (``"c1.face"``); the barycentric coordinates sum to 1 and are non-negative
        within :data:`BARYCENTRIC_ATOL` (``"c1.barycentric"``); the point is within
        ``tol = rtol * d`` of its triangle (``"c1.point"``, ``d`` the bounding-box
        diagonal of ``vertices``); the barycentric coordinates reproduce the point
        within ``tol`` (``"c1.barycentric"``). Then the axis is a unit vector
        within :data:`AXIS_ATOL` (``"axis"``), and the width lies in
        ``[min_opening - tol, max_opening + tol]`` (``"width"``).

        Parameters
        ----------
        vertices : (v, 3) float64
            Vertex positions of the mesh the contacts refer to.
        faces : (m, 3) int64
            Vertex indices of each triangle.
        gripper : GripperSpec
            The gripper whose opening range the width must fit.
        rtol : float
            Distance tolerance as a fraction of the bounding-box diagonal.

        Raises
        ------
        GraspError
            The first failed check, naming the field and the reason.
        ParameterError
            Malformed ``vertices``/``faces`` or ``gripper`` not a GripperSpec.
        """
        _check_gripper(gripper)
        v, f = _mesh_arrays(vertices, faces)
        tol = rtol * _scale(v)
        contacts = (("c1", self.c1), ("c2", self.c2))
        for name, c in contacts:
            if c.face >= len(f):
                raise GraspError(f"{name}.face", f"{c.face} is outside 0..{len(f) - 1}")
            try:
                _check_barycentric("barycentric", c.barycentric)
            except GraspError as error:
                raise _prefixed(name, error) from None
        ids = np.array([self.c1.face, self.c2.face], dtype=np.int64)
        points = np.stack([self.c1.point, self.c2.point])
        triangles = v[f[ids]]
        off_face = np.linalg.norm(points - _closest_on_triangles(triangles, points), axis=1)
        bary = np.stack([self.c1.barycentric, self.c2.barycentric])
        mismatch = np.linalg.norm(np.einsum("nk,nkj->nj", bary, triangles) - points, axis=1)
        for k, (name, c) in enumerate(contacts):
            if off_face[k] > tol:
                raise GraspError(
                    f"{name}.point",
                    f"is {off_face[k]:.3g} m from its face {c.face}, more than the "
                    f"tolerance {tol:.3g} m",
                )
            if mismatch[k] > tol:
                raise GraspError(
                    f"{name}.barycentric",
                    f"re-applied to face {c.face} gives a point {mismatch[k]:.3g} m from "
                    f"the stored point, more than the tolerance {tol:.3g} m",
                )
        norm = float(np.linalg.norm(self.axis))
        if not abs(norm - 1.0) <= AXIS_ATOL:
            raise GraspError("axis", f"must be a unit vector, has norm {norm!r}")
        width = self.width
        if width > gripper.max_opening + tol:
            raise GraspError(
                "width",
                f"{width:.6g} m exceeds the max_opening {gripper.max_opening:.6g} m of "
                f"gripper {gripper.name!r}",
                code="too_wide",
            )
        if width < gripper.min_opening - tol:
            raise GraspError(
                "width",
                f"{width:.6g} m is below the min_opening {gripper.min_opening:.6g} m of "
                f"gripper {gripper.name!r}",
            )

    def is_valid(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        gripper: GripperSpec,
        *,
        rtol: float = DEFAULT_RTOL,
    ) -> bool:
        """``True`` if :meth:`validate` passes, ``False`` if it raises GraspError.

        Malformed arguments still raise :class:`~segxfer.errors.ParameterError`.
        """
        try:
            self.validate(vertices, faces, gripper, rtol=rtol)
        except GraspError:
            return False
        return True

    # ------------------------------------------------------------- other helpers

    def reapplied(self, vertices: np.ndarray, faces: np.ndarray) -> Grasp:
        """Grasp with both contacts re-applied to moved vertices (same faces).

        Parameters
        ----------
        vertices : (v, 3) float64
            New vertex positions of the same mesh.
        faces : (m, 3) int64
            The faces the contacts refer to.
        """
        return Grasp(self.c1.reapplied(vertices, faces), self.c2.reapplied(vertices, faces))

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict ``{"c1": contact, "c2": contact}`` (see Contact.to_dict).

        Only the contacts are stored; center, axis and width are derived.
        :meth:`from_dict` restores an equal grasp, also after ``json.dumps`` /
        ``json.loads``.
        """
        return {"c1": self.c1.to_dict(), "c2": self.c2.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Grasp:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        GraspError
            Missing or unknown keys or invalid values, naming the field
            (e.g. ``"c2.barycentric"``).
        """
        if not isinstance(data, Mapping):
            raise GraspError("grasp", f"must be a mapping, got {type(data).__name__}")
        for name in ("c1", "c2"):
            if name not in data:
                raise GraspError(name, "is missing")
        unknown = set(data) - {"c1", "c2"}
        if unknown:
            raise GraspError(sorted(unknown)[0], "is not a grasp field")
        contacts = []
        for name in ("c1", "c2"):
            try:
                contacts.append(Contact.from_dict(data[name]))
            except GraspError as error:
                field = name if error.field == "contact" else f"{name}.{error.field}"
                raise GraspError(field, error.reason) from None
        return cls(contacts[0], contacts[1])


# ------------------------------------------------------------------ internals


def _check_gripper(gripper: Any) -> None:
    if not isinstance(gripper, GripperSpec):
        raise ParameterError(f"gripper must be a GripperSpec, got {type(gripper).__name__}")


def grasp_poses(centers: Any, axes: Any) -> np.ndarray:
    """4x4 gripper poses of many grasps with the default approach of
    :data:`POSE_CONVENTION` (what :meth:`Grasp.pose` gives without ``approach``).

    Parameters
    ----------
    centers : (n, 3) float64
        Grasp centers, metres, mesh frame.
    axes : (n, 3) float64
        Unit grasp axes (c1 -> c2).

    Returns
    -------
    poses : (n, 4, 4) float64
        Columns ``x, y, z`` of each rotation and the translation ``center``.
    """
    c = as_points(centers, "centers")
    x = as_points(axes, "axes", n=len(c))
    down = np.array([0.0, 0.0, -1.0])
    z = down - (x @ down)[:, None] * x
    vertical = np.linalg.norm(z, axis=1) < _FALLBACK_NORM
    if vertical.any():  # the axis is vertical: approach along the orthogonal part of +y
        up = np.array([0.0, 1.0, 0.0])
        xv = x[vertical]
        z[vertical] = up - (xv @ up)[:, None] * xv
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    T = np.zeros((len(c), 4, 4))
    T[:, :3, 0] = x
    T[:, :3, 1] = np.cross(z, x)
    T[:, :3, 2] = z
    T[:, :3, 3] = c
    T[:, 3, 3] = 1.0
    return T


def contact_points(centers: Any, axes: Any, widths: Any) -> np.ndarray:
    """Both contact points of many grasps from their center, unit axis and width:
    ``c1 = center - width/2 * axis``, ``c2 = center + width/2 * axis``.

    ``centers``, ``axes`` ``(n, 3) float64``, ``widths`` ``(n,) float64`` (metres);
    returns ``(n, 2, 3) float64``.
    """
    c = as_points(centers, "centers")
    x = as_points(axes, "axes", n=len(c))
    w = np.asarray(widths, dtype=np.float64).reshape(-1)
    if w.shape != (len(c),):
        raise ParameterError(f"widths must have shape ({len(c)},), got {w.shape}")
    half = (w / 2.0)[:, None] * x
    return np.stack([c - half, c + half], axis=1)


def _orthogonal_part(a: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """Component of ``(3,) float64`` ``a`` orthogonal to the unit vector ``unit``."""
    return a - (a @ unit) * unit


def _first_hits(
    mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray, max_distance: float
) -> tuple[np.ndarray, np.ndarray]:
    """First surface hit of each ray within ``max_distance`` of its origin.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Mesh to cast against (``mesh.ray``: embreex when available).
    origins : (n, 3) float64
        Ray origins.
    directions : (n, 3) float64
        Unit ray directions.
    max_distance : float
        Hits farther along the ray are ignored.

    Returns
    -------
    face : (n,) int64
        Index of the face hit first, -1 where nothing is hit within range.
    location : (n, 3) float64
        Hit point (on the hit face's plane, float64), NaN where nothing is hit.
    """
    face, location = first_hits(mesh, origins, directions)
    t = np.einsum("ij,ij->i", location - origins, directions)
    far = (face >= 0) & ~(t <= max_distance)
    face[far] = -1
    location[far] = np.nan
    return face, location
