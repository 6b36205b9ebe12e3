"""Procedural, seedable categories of part-labelled triangle meshes.

Each generated mesh is a single edge-connected, watertight, consistently wound,
outward-oriented triangle surface together with a ground-truth part label per
face.  The parts are built as separate closed primitives (surfaces of
revolution, swept tubes, tapered boxes) that overlap, and are merged with a
boolean union (``manifold3d``), so every junction between two parts is a
concave crease; every other edge of a part is convex or nearly flat, apart from
the naturally curved inside of a mug and of its handle's bend.  The label of a
face is the primitive its triangle came from, which manifold3d records exactly
(no geometric guessing).  Boolean unions leave slivers where the intersection
curve cuts through triangles; those are removed afterwards by local edge flips,
edge collapses, splits and in-plane relaxation that never move a part boundary
or a sharp edge, so triangles stay reasonably well shaped: at the default face
count the smallest angle of a mesh is typically 10 to 20 degrees and 99% of
faces have all angles above 15 degrees; no angle is ever below 1 degree.

Face counts: the edge length is tuned so that a mesh has about
``target_faces`` faces (within about 15% at the default 3000).  Thin parts
keep a minimum number of segments around (8 for table legs, 10 for the mug
handle, 16 for bodies and hinges), so at small targets (below about 1500) a
mesh can have several times the target: a table with the thinnest legs needs
about 3000 faces whatever the target.  ``target_faces`` must lie in
[500, 200000].

Units are metres, at roughly real object sizes:

``mug``
    Axis along +z, base on the plane z = 0, handle on the +x side.  Body: a
    hollow, optionally tapered cylinder with a flat base, an inner wall with a
    rounded inner bottom, and a flat rim; 0.075 to 0.12 m high, 0.06 to 0.115 m
    across.  Handle: a bent tube of elliptic cross section whose ends are buried
    in the wall.  Parts ``("body", "handle")``.
``pliers``
    In the xy-plane, pivot at the origin, jaws towards +x, thickness along z;
    0.11 to 0.22 m long.  Two arms cross at the pivot: arm 1 is the upper jaw
    (label 0) and the lower handle (label 2), arm 2 the lower jaw (label 1) and
    the upper handle (label 3).  The hinge (label 4) is a short cylinder along z
    that is taller than the arms and swallows their roots, so each jaw and
    handle meets only the hinge, at a concave crease.  Parts
    ``("jaw", "jaw", "handle", "handle", "hinge")``.
``table``
    Top centred above the origin, leg feet centred on z = 0; 0.4 to 0.75 m high,
    top 0.5 to 0.9 m long.
    A rectangular slab with four round, tapered, optionally splayed legs whose
    upper ends are buried in the slab.  Parts
    ``("top", "leg", "leg", "leg", "leg")``, legs in the order
    (+x, +y), (-x, +y), (-x, -y), (+x, -y).

Use :func:`make_mesh` for one mesh and :func:`make_category` for a seeded set.
The sampled shape parameters and their ranges are in :data:`PARAMETER_RANGES`;
every parameter can be fixed through keyword overrides, and the parameters a
mesh was made with are in :attr:`SyntheticMesh.params`, so
``make_mesh(kind, 0, target_faces=t, **mesh.params)`` rebuilds the same mesh.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import manifold3d
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from segxfer._validation import check_int_seed, check_seed, frozen
from segxfer.errors import ParameterError

__all__ = [
    "CATEGORIES",
    "PARAMETER_RANGES",
    "PART_TYPES",
    "SyntheticMesh",
    "make_category",
    "make_mesh",
    "make_mug",
    "make_pliers",
    "make_table",
]

logger = logging.getLogger(__name__)

_TAU = 2.0 * math.pi
_MIN_TARGET_FACES = 500
_MAX_TARGET_FACES = 200_000
_RETRIES = 4  # unions tried with slightly different edge lengths before giving up
_GOOD_MIN_ANGLE = 5.0  # degrees; a smallest angle below this triggers a retry


# --------------------------------------------------------------------------------------
# The result type
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SyntheticMesh:
    """One generated mesh with its ground-truth part segmentation.

    Attributes
    ----------
    name : str
        E.g. ``"mug_003"``.
    vertices : numpy.ndarray
        ``(n, 3)`` float64 vertex positions in metres (read-only).
    faces : numpy.ndarray
        ``(m, 3)`` int64 vertex indices, counter-clockwise seen from outside
        (read-only).
    labels : numpy.ndarray
        ``(m,)`` int64 part instance id per face, ``0 .. P-1``; the faces of each
        part form one edge-connected set (read-only).
    part_types : tuple of str
        ``part_types[label]`` is the type of that part, e.g. ``("body", "handle")``.
    params : dict
        The shape parameters (floats) the mesh was generated from.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    part_types: tuple[str, ...]
    params: dict

    def __post_init__(self) -> None:
        vertices = np.array(self.vertices, dtype=np.float64)
        faces = np.array(self.faces, dtype=np.int64)
        labels = np.array(self.labels, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ParameterError(f"{self.name}: vertices must be (n, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ParameterError(f"{self.name}: faces must be (m, 3), got {faces.shape}")
        if labels.shape != (len(faces),):
            raise ParameterError(f"{self.name}: labels must be ({len(faces)},), got {labels.shape}")
        object.__setattr__(self, "vertices", frozen(vertices))
        object.__setattr__(self, "faces", frozen(faces))
        object.__setattr__(self, "labels", frozen(labels))
        object.__setattr__(self, "part_types", tuple(str(t) for t in self.part_types))
        object.__setattr__(self, "params", dict(self.params))

    @property
    def n_parts(self) -> int:
        """Number of parts (``len(part_types)``)."""
        return len(self.part_types)

    def to_trimesh(self) -> trimesh.Trimesh:
        """A new :class:`trimesh.Trimesh` with the same vertices and faces, in order.

        The mesh is built with ``process=False`` so face ``i`` of the result is
        face ``i`` here and ``labels`` index it directly.
        """
        return trimesh.Trimesh(
            vertices=self.vertices.copy(),
            faces=self.faces.copy(),
            process=False,
            metadata={"name": self.name, "part_types": self.part_types},
        )


# --------------------------------------------------------------------------------------
# Primitive surfaces (closed, outward oriented, near-equilateral triangles)
# --------------------------------------------------------------------------------------


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if _signed_volume(vertices, faces) < 0:
        faces = faces[:, ::-1].copy()
    return vertices, faces


def _resample_polyline(points: np.ndarray, h: float) -> np.ndarray:
    """Split every segment of a polyline into pieces of length about ``h`` (keeps corners)."""
    points = np.asarray(points, dtype=np.float64)
    out = [points[:1]]
    for a, b in itertools.pairwise(points):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / h - 0.25))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _stitch(ia: np.ndarray, aa: np.ndarray, ib: np.ndarray, ab: np.ndarray) -> np.ndarray:
    """Triangulate the band between two closed rings of vertices.

    ``ia``/``ib`` are vertex indices and ``aa``/``ab`` their (increasing) angles
    around the ring; a ring of one vertex is a pole and gives a fan.
    """
    na, nb = len(ia), len(ib)
    if na == 1:
        j = np.arange(nb)
        return np.column_stack([np.full(nb, ia[0]), ib[(j + 1) % nb], ib[j]])
    if nb == 1:
        i = np.arange(na)
        return np.column_stack([ia[i], ia[(i + 1) % na], np.full(na, ib[0])])
    a = np.append(aa, aa[0] + _TAU)
    d = (ab - aa[0] + math.pi) % _TAU - math.pi
    j0 = int(np.argmin(np.abs(d)))
    order = (j0 + np.arange(nb + 1)) % nb
    b = aa[0] + d[j0] + (ab[order] - ab[j0]) % _TAU
    b[-1] = b[0] + _TAU
    tris = []
    i = t = 0
    while i < na or t < nb:
        if t == nb or (i < na and a[i + 1] <= b[t + 1]):
            tris.append((ia[i % na], ia[(i + 1) % na], ib[order[t]]))
            i += 1
        else:
            tris.append((ia[i % na], ib[order[t + 1]], ib[order[t]]))
            t += 1
    return np.array(tris, dtype=np.int64)


def _ring_stack(rings: list[np.ndarray], angles: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface through a sequence of rings; the first and last must be poles."""
    vertices = np.concatenate(rings)
    starts = np.cumsum([0] + [len(r) for r in rings])
    bands = []
    for k in range(len(rings) - 1):
        ia = np.arange(starts[k], starts[k + 1])
        ib = np.arange(starts[k + 1], starts[k + 2])
        bands.append(_stitch(ia, angles[k], ib, angles[k + 1]))
    return _orient_outward(vertices, np.concatenate(bands))


def _revolve(
    profile: list[tuple[float, float]],
    h: float,
    min_segments: int = 12,
    max_aspect: float = 1.0,
    wall_angles: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z of an (r, z) polyline that starts and ends on the axis.

    Rings get as many vertices as their circumference needs for edges of about
    ``h`` (at least ``min_segments`` on the widest ring).  Rings are not
    staggered: where neighbouring rings have the same vertex count they bound
    planar quads, so the faceted wall has no spurious concave edges (staggered
    rings would make every ring edge a shallow valley).  When ``min_segments``
    forces a finer angular step than ``h``, the spacing along the profile may
    stay up to ``max_aspect`` times that step (thin parts then get fewer,
    slightly elongated triangles).  With ``wall_angles``, the rings at the
    largest radius have a vertex at each of those angles (so a vertical plane
    through such a vertex column cuts the wall along mesh edges).
    """
    profile_arr = np.asarray(profile, dtype=np.float64)
    r_max = float(profile_arr[:, 0].max())
    h_profile = min(h, max_aspect * _TAU * r_max / min_segments)
    h = min(h, _TAU * r_max / min_segments)
    samples = _resample_polyline(profile_arr, h_profile)
    rings: list[np.ndarray] = []
    angles: list[np.ndarray] = []
    for r, z in samples:
        if r <= 1e-12 * r_max:
            rings.append(np.array([[0.0, 0.0, z]]))
            angles.append(np.zeros(1))
            continue
        if wall_angles is not None and r >= r_max * (1.0 - 1e-12):
            ang = _fixed_ring_angles(wall_angles, r, h)
        else:
            n = max(3, round(_TAU * r / h))
            ang = np.arange(n) * (_TAU / n)
        rings.append(np.column_stack([r * np.cos(ang), r * np.sin(ang), np.full(len(ang), z)]))
        angles.append(ang)
    return _ring_stack(rings, angles)


def _fixed_ring_angles(required: np.ndarray, r: float, h: float) -> np.ndarray:
    """Increasing angles in [0, 2 pi) that include ``required`` and are about ``h / r`` apart."""
    req = np.unique(np.mod(np.asarray(required, dtype=np.float64), _TAU))
    gaps = np.diff(np.append(req, req[0] + _TAU))
    out = []
    for start, gap in zip(req, gaps, strict=True):
        n = max(1, round(gap * r / h))
        out.append(start + gap * np.arange(n) / n)
    ang = np.mod(np.concatenate(out), _TAU)
    return np.sort(ang)


def _tube(
    path: np.ndarray,
    half_thickness: float,
    half_width: float,
    h: float,
    binormal: tuple[float, float, float] = (0.0, 1.0, 0.0),
    min_segments: int = 10,
    max_aspect: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Closed tube swept along a planar path, with flat end caps.

    The elliptic cross-section has semi-axis ``half_thickness`` in the plane of
    the path and ``half_width`` along ``binormal`` (the normal of that plane).
    """
    path = np.asarray(path, dtype=np.float64)
    bvec = np.asarray(binormal, dtype=np.float64)
    a, b = half_thickness, half_width
    perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))
    n = max(min_segments, round(perimeter / h))
    step = min(h, max_aspect * perimeter / n)
    arclength = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    m = max(2, math.ceil(arclength[-1] / step))
    s = np.linspace(0.0, arclength[-1], m + 1)
    centres = np.column_stack([np.interp(s, arclength, path[:, d]) for d in range(3)])
    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    rings: list[np.ndarray] = [centres[:1]]
    angles: list[np.ndarray] = [np.zeros(1)]
    for centre, tangent in zip(centres, tangents, strict=True):
        nvec = np.cross(bvec, tangent)
        nvec /= np.linalg.norm(nvec)
        ang = np.arange(n) * (_TAU / n)
        rings.append(centre + np.outer(a * np.cos(ang), nvec) + np.outer(b * np.sin(ang), bvec))
        angles.append(ang)
    rings.append(centres[-1:])
    angles.append(np.zeros(1))
    return _ring_stack(rings, angles)


def _hexahedron(corners: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface of a (possibly tapered) hexahedron, gridded with spacing about ``h``.

    ``corners[i, j, k]`` is the corner at parameter ``(u, v, w) = (i, j, k)``; the
    surface is the trilinear image of the unit cube's boundary.
    """
    c = np.asarray(corners, dtype=np.float64).reshape(2, 2, 2, 3)
    lengths = (
        max(np.linalg.norm(c[1, j, k] - c[0, j, k]) for j in (0, 1) for k in (0, 1)),
        max(np.linalg.norm(c[i, 1, k] - c[i, 0, k]) for i in (0, 1) for k in (0, 1)),
        max(np.linalg.norm(c[i, j, 1] - c[i, j, 0]) for i in (0, 1) for j in (0, 1)),
    )
    ns = [max(1, math.ceil(float(length) / h - 0.25)) for length in lengths]
    index: dict[tuple[int, int, int], int] = {}
    keys: list[tuple[int, int, int]] = []

    def vid(key: tuple[int, int, int]) -> int:
        found = index.get(key)
        if found is None:
            found = index[key] = len(keys)
            keys.append(key)
        return found

    quads = []
    for axis in range(3):
        a1, a2 = (d for d in range(3) if d != axis)
        for side in (0, 1):
            flip = (side == 1) != ((a2 - a1) % 3 == 1)
            for p in range(ns[a1]):
                for q in range(ns[a2]):
                    quad = []
                    for dp, dq in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        key = [0, 0, 0]
                        key[axis] = side * ns[axis]
                        key[a1] = p + dp
                        key[a2] = q + dq
                        quad.append(vid((key[0], key[1], key[2])))
                    quads.append(quad[::-1] if flip else quad)
    uvw = np.array(keys, dtype=np.float64) / np.array(ns, dtype=np.float64)
    u, v, w = uvw[:, 0:1], uvw[:, 1:2], uvw[:, 2:3]
    vertices = (
        c[0, 0, 0] * (1 - u) * (1 - v) * (1 - w)
        + c[1, 0, 0] * u * (1 - v) * (1 - w)
        + c[0, 1, 0] * (1 - u) * v * (1 - w)
        + c[1, 1, 0] * u * v * (1 - w)
        + c[0, 0, 1] * (1 - u) * (1 - v) * w
        + c[1, 0, 1] * u * (1 - v) * w
        + c[0, 1, 1] * (1 - u) * v * w
        + c[1, 1, 1] * u * v * w
    )
    qa = np.array(quads, dtype=np.int64)
    diag02 = np.linalg.norm(vertices[qa[:, 0]] - vertices[qa[:, 2]], axis=1)
    diag13 = np.linalg.norm(vertices[qa[:, 1]] - vertices[qa[:, 3]], axis=1)
    use02 = (diag02 <= diag13)[:, None]
    first = np.where(use02, qa[:, [0, 1, 2]], qa[:, [0, 1, 3]])
    second = np.where(use02, qa[:, [0, 2, 3]], qa[:, [1, 2, 3]])
    return _orient_outward(vertices, np.concatenate([first, second]))


# --------------------------------------------------------------------------------------
# Triangle clean-up after the boolean union
# --------------------------------------------------------------------------------------


def _sub(p, q):
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _norm(u):
    return math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])


def _tri_normal(p, q, r):
    return _cross(_sub(q, p), _sub(r, p))


def _min_angle(p, q, r) -> float:
    """Smallest interior angle of a triangle, in radians (0 if degenerate)."""
    a2 = (q[0] - r[0]) ** 2 + (q[1] - r[1]) ** 2 + (q[2] - r[2]) ** 2
    b2 = (r[0] - p[0]) ** 2 + (r[1] - p[1]) ** 2 + (r[2] - p[2]) ** 2
    c2 = (p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 + (p[2] - q[2]) ** 2
    # the smallest angle is opposite the shortest edge
    if a2 <= b2 and a2 <= c2:
        short, x2, y2 = a2, b2, c2
    elif b2 <= c2:
        short, x2, y2 = b2, a2, c2
    else:
        short, x2, y2 = c2, a2, b2
    denom = 2.0 * math.sqrt(x2 * y2)
    if denom == 0.0:
        return 0.0
    return math.acos(max(-1.0, min(1.0, (x2 + y2 - short) / denom)))


def _min_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smallest interior angle of every face, in degrees."""
    tri = vertices[faces]
    out = np.full(len(faces), 180.0)
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        denom = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        cos = np.einsum("ij,ij->i", e1, e2) / np.where(denom > 0, denom, 1.0)
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        out = np.minimum(out, np.where(denom > 0, ang, 0.0))
    return out


class _Cleaner:
    """Local edge flips, collapses and planar relaxation that remove slivers.

    An edge is a *feature* if its two faces have different labels or meet at more
    than ``feature_deg``.  Flips only happen inside one label between faces that
    are nearly coplanar; a collapse only moves a vertex that is off every
    feature, or slides a feature vertex along its feature curve, except across
    edges shorter than a tenth of ``edge_length``, which may go regardless; a
    vertex is only relaxed (moved towards the centroid of its neighbours) when
    all its faces are coplanar, within their plane.  Every operation must not
    lower the smallest angle among the faces it touches.  Part boundaries and
    sharp edges therefore stay where the union put them.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        labels: np.ndarray,
        edge_length: float,
        feature_deg: float = 50.0,
        flip_deg: float = 40.0,
        normal_deg: float = 40.0,
    ):
        self.tiny2 = (0.1 * edge_length) ** 2
        self.long2 = (0.5 * edge_length) ** 2
        self.split_budget = len(faces) // 5
        self.P = [tuple(p) for p in np.asarray(vertices, dtype=np.float64).tolist()]
        self.F = [list(f) for f in np.asarray(faces).tolist()]
        self.L = list(np.asarray(labels).tolist())
        self.alive = [True] * len(self.F)
        self.he: dict[tuple[int, int], int] = {}
        self.vf: list[set[int]] = [set() for _ in self.P]
        for fi, (a, b, c) in enumerate(self.F):
            self.he[(a, b)] = fi
            self.he[(b, c)] = fi
            self.he[(c, a)] = fi
            self.vf[a].add(fi)
            self.vf[b].add(fi)
            self.vf[c].add(fi)
        self.cos_feature = math.cos(math.radians(feature_deg))
        self.cos_flip = math.cos(math.radians(flip_deg))
        self.cos_normal = math.cos(math.radians(normal_deg))
        self.touched: set[int] = set()

    def _pts(self, f):
        a, b, c = self.F[f]
        return self.P[a], self.P[b], self.P[c]

    def _face_min_angle(self, f) -> float:
        return _min_angle(*self._pts(f))

    def _unit_normal(self, f):
        n = _tri_normal(*self._pts(f))
        ln = _norm(n)
        return (n[0] / ln, n[1] / ln, n[2] / ln) if ln > 0 else (0.0, 0.0, 0.0)

    def _cos_dihedral(self, a, b) -> float:
        return _dot(self._unit_normal(self.he[(a, b)]), self._unit_normal(self.he[(b, a)]))

    def _is_feature(self, a, b) -> bool:
        f1, f2 = self.he[(a, b)], self.he[(b, a)]
        return self.L[f1] != self.L[f2] or self._cos_dihedral(a, b) < self.cos_feature

    def _neighbours(self, v) -> set[int]:
        out: set[int] = set()
        for f in self.vf[v]:
            out.update(self.F[f])
        out.discard(v)
        return out

    def _vclass(self, v) -> int:
        """0: smooth vertex, 1: on a feature curve, 2: feature corner."""
        k = sum(1 for u in self._neighbours(v) if self._is_feature(v, u))
        return 0 if k == 0 else (1 if k == 2 else 2)

    @staticmethod
    def _opposite(face, a, b) -> int:
        for x in face:
            if x != a and x != b:
                return x
        raise AssertionError("degenerate face")

    def _set_face(self, f, verts) -> None:
        self.F[f] = list(verts)
        x, y, z = verts
        self.he[(x, y)] = f
        self.he[(y, z)] = f
        self.he[(z, x)] = f

    def _drop_face_edges(self, f) -> None:
        x, y, z = self.F[f]
        del self.he[(x, y)], self.he[(y, z)], self.he[(z, x)]

    def try_flip(self, a, b) -> bool:
        f1, f2 = self.he.get((a, b)), self.he.get((b, a))
        if f1 is None or f2 is None or self.L[f1] != self.L[f2]:
            return False
        if self._cos_dihedral(a, b) < self.cos_flip:
            return False
        c = self._opposite(self.F[f1], a, b)
        d = self._opposite(self.F[f2], a, b)
        if c == d or (c, d) in self.he or (d, c) in self.he:
            return False
        P = self.P
        old = min(_min_angle(P[a], P[b], P[c]), _min_angle(P[b], P[a], P[d]))
        new = min(_min_angle(P[a], P[d], P[c]), _min_angle(P[d], P[b], P[c]))
        if new <= old + 1e-9:
            return False
        n1 = _tri_normal(P[a], P[b], P[c])
        n2 = _tri_normal(P[b], P[a], P[d])
        navg = (n1[0] + n2[0], n1[1] + n2[1], n1[2] + n2[2])
        for tri in ((a, d, c), (d, b, c)):
            n = _tri_normal(P[tri[0]], P[tri[1]], P[tri[2]])
            if _dot(n, navg) <= 0.3 * _norm(n) * _norm(navg):
                return False
        self._drop_face_edges(f1)
        self._drop_face_edges(f2)
        self._set_face(f1, (a, d, c))
        self._set_face(f2, (d, b, c))
        self.vf[a].discard(f2)
        self.vf[b].discard(f1)
        self.vf[c].add(f2)
        self.vf[d].add(f1)
        self.touched.update((f1, f2))
        return True

    def try_collapse(self, b, a) -> bool:
        """Merge vertex ``b`` into vertex ``a``; the two faces on edge (a, b) disappear.

        Refused unless the smallest angle among the affected faces does not drop.
        """
        fa, fb = self.he.get((a, b)), self.he.get((b, a))
        if fa is None or fb is None:
            return False
        c = self._opposite(self.F[fa], a, b)
        d = self._opposite(self.F[fb], a, b)
        if self._neighbours(a) & self._neighbours(b) != {c, d}:
            return False  # link condition: the collapse would pinch the surface
        P = self.P
        if _dot(_sub(P[a], P[b]), _sub(P[a], P[b])) > self.tiny2:
            # moving b by more than a tenth of the edge length: only off features,
            # or along the feature curve it lies on
            cls_b = self._vclass(b)
            if cls_b == 2 or (cls_b == 1 and not (self._is_feature(a, b) and self._vclass(a) >= 1)):
                return False
        moved = [f for f in self.vf[b] if f != fa and f != fb]
        min_ok = min(self._face_min_angle(f) for f in self.vf[b])
        for f in moved:
            tri = [P[a] if x == b else P[x] for x in self.F[f]]
            n_old = _tri_normal(*self._pts(f))
            n_new = _tri_normal(*tri)
            ln_new = _norm(n_new)
            if ln_new <= 0.0 or _dot(n_old, n_new) < self.cos_normal * _norm(n_old) * ln_new:
                return False
            if _min_angle(*tri) < min_ok:
                return False
        for f in (fa, fb):
            self._drop_face_edges(f)
            for v in self.F[f]:
                self.vf[v].discard(f)
            self.alive[f] = False
        for f in moved:
            self._drop_face_edges(f)
            self._set_face(f, [a if v == b else v for v in self.F[f]])
            self.vf[a].add(f)
        self.vf[b] = set()
        self.touched.update(moved)
        return True

    def try_relax(self, v) -> bool:
        """Slide a smooth vertex whose faces are all coplanar towards its neighbours' centroid."""
        faces = list(self.vf[v])
        if not faces or self._vclass(v) != 0:
            return False
        n0 = self._unit_normal(faces[0])
        if any(_dot(self._unit_normal(f), n0) < 1.0 - 1e-9 for f in faces[1:]):
            return False
        nbrs = self._neighbours(v)
        p = self.P[v]
        centre = [sum(self.P[u][k] for u in nbrs) / len(nbrs) for k in range(3)]
        d = _sub(centre, p)
        off = _dot(d, n0)
        d = (d[0] - off * n0[0], d[1] - off * n0[1], d[2] - off * n0[2])
        old = min(self._face_min_angle(f) for f in faces)
        for frac in (1.0, 0.5, 0.25):
            q = (p[0] + frac * d[0], p[1] + frac * d[1], p[2] + frac * d[2])
            worst = math.pi
            for f in faces:
                tri = [q if x == v else self.P[x] for x in self.F[f]]
                n = _tri_normal(*tri)
                if _dot(n, n0) <= 0.0:
                    worst = -1.0
                    break
                worst = min(worst, _min_angle(*tri))
            if worst > old + 1e-6:
                self.P[v] = q
                self.touched.update(faces)
                return True
        return False

    def fix_face(self, f) -> bool:
        P = self.P
        a, b, c = self.F[f]
        edges = sorted(
            ((a, b, c), (b, c, a), (c, a, b)), key=lambda e: _norm(_sub(P[e[0]], P[e[1]]))
        )
        (s0, s1, _), (m0, m1, _), (l0, l1, apex) = edges
        if self.try_flip(l0, l1):
            return True
        for x, y in ((s0, s1), (s1, s0)):
            if self.try_collapse(x, y):
                return True
        for y in sorted((l0, l1), key=lambda v: _norm(_sub(P[v], P[apex]))):
            if self.try_collapse(apex, y):
                return True
        if self.try_flip(m0, m1) or self.try_flip(s0, s1):
            return True
        if any([self.try_relax(v) for v in (a, b, c)]):
            return True
        return self.try_split(l0, l1)

    def try_split(self, a, b) -> bool:
        """Split a long edge inside a planar region at its midpoint."""
        P = self.P
        if self.split_budget <= 0 or _dot(_sub(P[a], P[b]), _sub(P[a], P[b])) < self.long2:
            return False
        f1, f2 = self.he.get((a, b)), self.he.get((b, a))
        if f1 is None or f2 is None or self.L[f1] != self.L[f2]:
            return False
        if self._cos_dihedral(a, b) < 1.0 - 1e-9:
            return False  # only inside planar regions, where relaxation can follow
        c = self._opposite(self.F[f1], a, b)
        d = self._opposite(self.F[f2], a, b)
        m = len(P)
        P.append(tuple(0.5 * (P[a][k] + P[b][k]) for k in range(3)))
        self.vf.append(set())
        self._drop_face_edges(f1)
        self._drop_face_edges(f2)
        g1, g2 = len(self.F), len(self.F) + 1
        self.F.extend([[], []])
        self.L.extend([self.L[f1], self.L[f2]])
        self.alive.extend([True, True])
        self._set_face(f1, (a, m, c))
        self._set_face(g1, (m, b, c))
        self._set_face(f2, (b, m, d))
        self._set_face(g2, (m, a, d))
        self.vf[a].discard(f2)
        self.vf[a].add(g2)
        self.vf[b].discard(f1)
        self.vf[b].add(g1)
        self.vf[c].add(g1)
        self.vf[d].add(g2)
        self.vf[m] = {f1, g1, f2, g2}
        self.touched.update((f1, f2, g1, g2))
        self.split_budget -= 1
        return True

    def run(self, bad_deg: float = 20.0, passes: int = 10) -> tuple[np.ndarray, ...]:
        bad = math.radians(bad_deg)
        angles = _min_angles(np.asarray(self.P), np.asarray(self.F, dtype=np.int64))
        candidates = [int(f) for f in np.flatnonzero(angles < bad_deg)]
        for _ in range(passes):
            scored = sorted((self._face_min_angle(f), f) for f in candidates if self.alive[f])
            scored = [(ang, f) for ang, f in scored if ang < bad]
            if not scored:
                break
            self.touched = set()
            changed = False
            for _, f in scored:
                if self.alive[f] and self._face_min_angle(f) < bad and self.fix_face(f):
                    changed = True
            if not changed:
                break
            candidates = sorted(self.touched | {f for _, f in scored})
        return self.result()

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        keep = [f for f in range(len(self.F)) if self.alive[f]]
        faces = np.array([self.F[f] for f in keep], dtype=np.int64)
        labels = np.array([self.L[f] for f in keep], dtype=np.int64)
        used = np.unique(faces)
        remap = np.full(len(self.P), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        vertices = np.array(self.P, dtype=np.float64)[used]
        return vertices, remap[faces], labels


# --------------------------------------------------------------------------------------
# Union, labels, validation
# --------------------------------------------------------------------------------------

_Primitive = tuple[np.ndarray, np.ndarray, int]  # vertices, faces, part label


class _GenerationError(RuntimeError):
    """A generated mesh failed its own checks (a bug in this module, not a user error)."""


def _union(name: str, primitives: list[_Primitive]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boolean union of closed primitives; each result face keeps its primitive's label.

    Every input triangle is given its own ``face_id`` and every primitive a
    reserved original id in the mesh itself (not through ``as_original``, which
    recomputes coplanar faces).  A boolean never merges triangles of different
    faces, so the union keeps the primitives' own tessellation away from the
    intersection curves on every manifold3d version: 3.x merged nothing by
    default, 4.x collapses edges inside each coplanar face of its result (which
    had turned the flat sides of the pliers into a handful of long triangles).
    """
    manifolds = []
    label_of_id: dict[int, int] = {}
    first_id = int(manifold3d.Manifold.reserve_ids(len(primitives)))
    for index, (vertices, faces, label) in enumerate(primitives):
        n_faces = len(faces)
        original = first_id + index
        mesh = manifold3d.Mesh64(
            vert_properties=np.ascontiguousarray(vertices, dtype=np.float64),
            tri_verts=np.ascontiguousarray(faces, dtype=np.uint64),
            run_index=np.array([0, 3 * n_faces], dtype=np.uint64),
            run_original_id=np.array([original], dtype=np.uint32),
            face_id=np.arange(n_faces, dtype=np.uint64),
        )
        try:
            solid = manifold3d.Manifold(mesh)
        except RuntimeError as exc:  # manifold3d 4 raises ManifoldError (a RuntimeError)
            raise _GenerationError(f"{name}: primitive {label} is not manifold: {exc}") from exc
        if solid.status() != manifold3d.Error.NoError:
            raise _GenerationError(f"{name}: primitive {label} is not manifold: {solid.status()}")
        label_of_id[original] = label
        manifolds.append(solid)
    result = manifold3d.Manifold.batch_boolean(manifolds, manifold3d.OpType.Add)
    if result.status() != manifold3d.Error.NoError:
        raise _GenerationError(f"{name}: union failed: {result.status()}")
    out = result.to_mesh64()
    vertices = np.array(out.vert_properties, dtype=np.float64)[:, :3]
    faces = np.array(out.tri_verts, dtype=np.int64).reshape(-1, 3)
    run_index = np.array(out.run_index, dtype=np.int64)
    run_ids = np.array(out.run_original_id, dtype=np.int64)
    if len(run_index) and run_index[-1] == 3 * len(faces):
        run_index = run_index // 3  # older and newer manifold3d count indices, not triangles
    labels = np.full(len(faces), -1, dtype=np.int64)
    for start, stop, original in zip(run_index[:-1], run_index[1:], run_ids, strict=True):
        labels[start:stop] = label_of_id[int(original)]
    if (labels < 0).any():
        raise _GenerationError(f"{name}: union lost the provenance of some faces")
    face_ids = np.array(out.face_id, dtype=np.int64)
    if face_ids.shape != (len(faces),):
        raise _GenerationError(f"{name}: union lost the face ids of its triangles")
    return _canonical_mesh(vertices, faces, labels, face_ids)


#: Vertex coordinates of a union are rounded to this grid (metres, 2**-40): the
#: intersection points of two manifold3d versions differ in the last bits.
_VERTEX_GRID = 2.0**-40


def _canonical_mesh(
    vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, face_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The union's mesh in a form that does not depend on how manifold3d built it.

    The polygons a boolean cuts out of an input triangle are triangulated
    differently by different manifold3d versions, and the order of vertices and
    faces is its own.  Here coordinates are rounded to :data:`_VERTEX_GRID`,
    vertices sorted lexicographically, every cut polygon (the triangles sharing
    a label and an input ``face_id``, all in one plane) re-triangulated to its
    constrained Delaunay triangulation by edge flips (:func:`_delaunay_flips`),
    and faces sorted; each face starts at its smallest vertex index, keeping
    its winding.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
    labels : (m,) int64
        Part label per face.
    face_ids : (m,) int64
        The input triangle each face was cut from (unique within a label).
    """
    rounded = np.round(vertices / _VERTEX_GRID) * _VERTEX_GRID + 0.0  # + 0.0: no -0.0
    order = np.lexsort(rounded.T[::-1])
    if len(np.unique(rounded, axis=0)) != len(rounded):
        raise _GenerationError("union vertices closer than the rounding grid")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    vertices = rounded[order]
    faces = rank[faces]
    group = labels * (int(face_ids.max(initial=0)) + 1) + face_ids
    faces = _delaunay_flips(vertices, faces, group)
    start = np.argmin(faces, axis=1)
    faces = faces[np.arange(len(faces))[:, None], (start[:, None] + np.arange(3)) % 3]
    face_order = np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0], labels))
    return vertices, faces[face_order], labels[face_order]


def _opposite_angle_sum(vertices: np.ndarray, p: int, q: int, r: int, s: int) -> float:
    """Angles at ``r`` and ``s`` opposite the edge ``p``–``q``, in radians."""
    total = 0.0
    for apex in (r, s):
        u = vertices[p] - vertices[apex]
        v = vertices[q] - vertices[apex]
        total += math.atan2(float(np.linalg.norm(np.cross(u, v))), float(np.dot(u, v)))
    return total


def _delaunay_flips(vertices: np.ndarray, faces: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Lawson flips inside each group of coplanar faces until every edge is Delaunay.

    Only edges whose two faces share a group are flipped, so each group's outer
    boundary (and every part boundary) stays.  An edge is flipped when its
    opposite angles add up to more than pi; in a cocircular quad (a sum within
    1e-9 of pi, as on the cut of a cylinder) the diagonal that avoids the quad's
    smallest vertex index is kept, the rule of a symbolic perturbation, so the
    result is the same from any starting triangulation of the same polygons.

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64
        Consistently wound; a modified copy is returned.
    group : (m,) int64
        Faces of one group lie in one plane.
    """
    faces = faces.copy()
    _, group_index = np.unique(group, return_inverse=True)
    candidates = np.flatnonzero(np.bincount(group_index)[group_index] > 1)
    edge_face: dict[tuple[int, int], int] = {}  # directed edge -> the face that has it
    for f in candidates:
        a, b, c = (int(x) for x in faces[f])
        edge_face[(a, b)] = edge_face[(b, c)] = edge_face[(c, a)] = int(f)
    stack = sorted({(min(a, b), max(a, b)) for a, b in edge_face}, reverse=True)
    tolerance = 1e-9
    while stack:
        a, b = stack.pop()
        f, g = edge_face.get((a, b)), edge_face.get((b, a))
        if f is None or g is None or group[f] != group[g]:
            continue
        if _rotate_to(faces[f], a)[1] != b:
            a, b, f, g = b, a, g, f  # make f the face with the directed edge a -> b
        r = _rotate_to(faces[f], a)[2]  # f = (a, b, r)
        s = _rotate_to(faces[g], b)[2]  # g = (b, a, s)
        angle_sum = _opposite_angle_sum(vertices, a, b, r, s)
        if angle_sum < math.pi - tolerance:
            continue
        if angle_sum <= math.pi + tolerance and min(a, b, r, s) not in (a, b):
            continue  # cocircular: the diagonal already avoids the smallest vertex
        for edge in ((a, b), (b, r), (r, a), (b, a), (a, s), (s, b)):
            del edge_face[edge]
        faces[f] = (r, s, b)  # the quad a, s, b, r keeps its winding
        faces[g] = (s, r, a)
        edge_face[(r, s)] = edge_face[(s, b)] = edge_face[(b, r)] = f
        edge_face[(s, r)] = edge_face[(r, a)] = edge_face[(a, s)] = g
        stack.extend((min(x, y), max(x, y)) for x, y in ((a, s), (s, b), (b, r), (r, a)))
    return faces


def _rotate_to(face: np.ndarray, first: int) -> tuple[int, int, int]:
    a, b, c = (int(x) for x in face)
    if a == first:
        return a, b, c
    if b == first:
        return b, c, a
    return c, a, b


def _connect_parts(name: str, faces: np.ndarray, labels: np.ndarray, n_parts: int) -> np.ndarray:
    """Make every part one edge-connected patch by giving stray islands to a neighbour."""
    labels = labels.copy()
    adjacency = trimesh.graph.face_adjacency(faces=faces)
    n = len(faces)
    for _ in range(20):
        same = labels[adjacency[:, 0]] == labels[adjacency[:, 1]]
        pairs = adjacency[same]
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, comp = connected_components(graph, directed=False)
        sizes = np.bincount(comp)
        keep = np.zeros(sizes.shape, dtype=bool)
        for part in range(n_parts):
            members = np.flatnonzero(labels == part)
            if len(members) == 0:
                raise _GenerationError(f"{name}: part {part} has no faces")
            comps = np.unique(comp[members])
            keep[comps[np.argmax(sizes[comps])]] = True
        stray = ~keep[comp]
        if not stray.any():
            return labels
        # give each stray island the label it shares most edges with
        a, b = adjacency[:, 0], adjacency[:, 1]
        cross = comp[a] != comp[b]
        new_labels = labels.copy()
        for island in np.unique(comp[stray]):
            sides = cross & ((comp[a] == island) | (comp[b] == island))
            other = np.where(comp[a[sides]] == island, labels[b[sides]], labels[a[sides]])
            other = other[other != labels[comp == island][0]]
            if len(other):
                new_labels[comp == island] = np.bincount(other).argmax()
        labels = new_labels
    raise _GenerationError(f"{name}: could not make the parts edge-connected")


def _check(
    name: str, vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, n_parts: int
) -> None:
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    problems = []
    if not mesh.is_watertight:
        problems.append("not watertight")
    if not mesh.is_winding_consistent:
        problems.append("winding not consistent")
    if not mesh.volume > 0:
        problems.append("volume not positive")
    components = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(faces))
    )
    if len(components) != 1:
        problems.append(f"{len(components)} components")
    if _min_angles(vertices, faces).min() < 1.0:
        problems.append("degenerate faces")
    if labels.min() < 0 or labels.max() >= n_parts or len(np.unique(labels)) != n_parts:
        problems.append("labels do not cover 0..P-1")
    if problems:
        raise _GenerationError(f"{name}: generated mesh is invalid: " + ", ".join(problems))


def _build_mesh(
    name: str,
    params: dict[str, float],
    part_types: tuple[str, ...],
    builder: Callable[[dict[str, float], float], list[_Primitive]],
    scale: float,
    target_faces: int,
) -> SyntheticMesh:
    """Pick an edge length that gives about ``target_faces``, union, clean, label."""
    start = time.perf_counter()
    coarse = builder(params, scale / 6.0)
    area = sum(
        float(
            np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        )
        / 2.0
        for v, f, _ in coarse
    )
    h = math.sqrt(area / (0.433 * target_faces))
    for attempt in range(4):
        vertices, faces, labels = _union(name, builder(params, h))
        ratio = len(faces) / target_faces
        if abs(ratio - 1.0) < 0.15 or attempt == 3:
            break
        h *= ratio ** (0.5 if ratio > 1 else 0.6)
    # Where the union left a sliver the clean-up cannot remove (rare: three
    # features meeting in a tiny spot), a slightly different edge length moves
    # the cuts; the retries are deterministic.
    best = None
    for retry in range(_RETRIES):
        if retry:
            vertices, faces, labels = _union(name, builder(params, h * (1.0 - 0.023 * retry)))
        n_union = len(faces)
        vertices, faces, labels = _Cleaner(vertices, faces, labels, h).run()
        worst = float(_min_angles(vertices, faces).min())
        if best is None or worst > best[0]:
            best = (worst, vertices, faces, labels)
        if worst >= _GOOD_MIN_ANGLE:
            break
        logger.debug("%s: smallest angle %.2f deg after clean-up, retrying", name, worst)
    _, vertices, faces, labels = best
    vertices = vertices + 0.0  # no negative zeros: the same bytes on every platform
    labels = _connect_parts(name, faces, labels, len(part_types))
    _check(name, vertices, faces, labels, len(part_types))
    logger.debug(
        "%s: %d faces (%d after union, edge %.4g m) in %.3f s",
        name,
        len(faces),
        n_union,
        h,
        time.perf_counter() - start,
    )
    return SyntheticMesh(
        name=name,
        vertices=vertices,
        faces=faces,
        labels=labels,
        part_types=part_types,
        params=dict(params),
    )


# --------------------------------------------------------------------------------------
# Categories
# --------------------------------------------------------------------------------------

#: Sampled shape parameters per category: name -> (low, high), sampled uniformly
#: in this order.  Lengths are metres, angles degrees, other values ratios.
PARAMETER_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "mug": {
        "body_radius": (0.030, 0.048),  # outer radius at the base
        "body_height": (0.075, 0.120),
        "taper": (0.90, 1.20),  # top radius / base radius
        "wall_thickness": (0.004, 0.007),
        "bottom_thickness": (0.005, 0.010),
        "inner_fillet": (0.15, 0.45),  # inner bottom rounding / inner radius (or depth)
        "handle_reach": (0.018, 0.035),  # how far the handle stands off the wall
        "handle_thickness": (0.007, 0.012),  # tube thickness in the handle's plane
        "handle_aspect": (1.0, 1.5),  # tube width (along y) / thickness
        "handle_span": (0.55, 1.0),  # share of the usable wall height the handle spans
        "handle_offset": (-1.0, 1.0),  # where in the remaining height it sits
    },
    "pliers": {
        "opening_deg": (5.0, 40.0),  # angle between the two jaws
        "jaw_length": (0.035, 0.065),
        "jaw_width": (0.009, 0.015),  # at the root
        "jaw_tip_ratio": (0.35, 0.70),  # tip width / root width
        "handle_length": (0.080, 0.150),
        "handle_width": (0.009, 0.014),  # at the root
        "handle_end_ratio": (0.80, 1.30),  # end width / root width
        "handle_spread_deg": (0.0, 6.0),  # extra opening of each handle
        "thickness": (0.006, 0.011),  # of the arms
        "gap": (0.002, 0.004),  # between the two jaws (and the two handles) at the pivot
        "hinge_radius_ratio": (1.15, 1.40),  # hinge radius / reach of the arm roots
        "hinge_height_ratio": (1.40, 1.90),  # hinge height / arm thickness
    },
    "table": {
        "top_length": (0.50, 0.90),  # along x
        "top_width_ratio": (0.55, 0.90),  # width (along y) / length
        "top_thickness": (0.025, 0.045),
        "height": (0.40, 0.75),
        "leg_radius": (0.020, 0.035),  # at the top of the leg
        "leg_taper": (0.60, 1.00),  # foot radius / top radius
        "leg_inset": (0.010, 0.060),  # gap between a leg and the nearest top edges
        "leg_splay_deg": (0.0, 8.0),  # outward tilt of the legs
    },
}

#: The part type of each label, per category.
PART_TYPES: dict[str, tuple[str, ...]] = {
    "mug": ("body", "handle"),
    "pliers": ("jaw", "jaw", "handle", "handle", "hinge"),
    "table": ("top", "leg", "leg", "leg", "leg"),
}


def _mug_primitives(p: dict[str, float], h: float) -> list[_Primitive]:
    radius, height = p["body_radius"], p["body_height"]
    top_radius = radius * p["taper"]
    wall, bottom = p["wall_thickness"], p["bottom_thickness"]

    def outer(z: float) -> float:
        return radius + (top_radius - radius) * z / height

    def inner(z: float) -> float:
        return outer(z) - wall

    # The inner bottom edge is rounded (as in a real mug) so that the only concave
    # crease of the body is where the handle joins it.  The fillet circle touches
    # the floor z = bottom and the inner wall r = slope * z + r0.
    slope, r0 = (top_radius - radius) / height, radius - wall
    fillet = p["inner_fillet"] * min(inner(bottom), height - bottom)
    norm = math.hypot(1.0, slope)
    centre_r = slope * (bottom + fillet) + r0 - fillet * norm
    start = math.atan2(-slope, 1.0)
    n_arc = max(3, math.ceil(fillet * (start + 0.5 * math.pi) / h))
    arc = [
        (centre_r + fillet * math.cos(a), bottom + fillet + fillet * math.sin(a))
        for a in np.linspace(start, -0.5 * math.pi, n_arc + 1)
    ]
    body = _revolve(
        [
            (0.0, 0.0),
            (radius, 0.0),
            (top_radius, height),
            (top_radius - wall, height),
            *arc,
            (0.0, bottom),
        ],
        h,
        min_segments=16,
    )

    half_thick = p["handle_thickness"] / 2.0
    half_width = half_thick * p["handle_aspect"]
    z_lo, z_hi = 0.06 * height + half_thick, 0.90 * height - half_thick
    usable = z_hi - z_lo
    span = p["handle_span"] * usable
    z_mid = 0.5 * (z_lo + z_hi) + p["handle_offset"] * 0.5 * (usable - span)
    phi = np.linspace(-0.5 * math.pi, 0.5 * math.pi, 65)
    z = z_mid + 0.5 * span * np.sin(phi)
    x = np.array([outer(zz) for zz in z]) + p["handle_reach"] * np.cos(phi)

    def buried_end(z_end: float) -> float:
        # radius where the flat end cap sits wholly inside the wall
        lo = max(inner(z_end - half_thick), inner(z_end + half_thick)) + 0.25 * wall
        r_out = min(outer(z_end - half_thick), outer(z_end + half_thick)) - 0.15 * wall
        hi = math.sqrt(max(r_out * r_out - half_width * half_width, 0.0))
        return 0.5 * (lo + hi) if hi > lo else lo

    path = np.vstack(
        [
            [buried_end(z[0]), 0.0, z[0]],
            np.column_stack([x, np.zeros_like(x), z]),
            [buried_end(z[-1]), 0.0, z[-1]],
        ]
    )
    handle = _tube(path, half_thick, half_width, h, min_segments=10, max_aspect=1.5)
    return [(*body, 0), (*handle, 1)]


def _pliers_primitives(p: dict[str, float], h: float) -> list[_Primitive]:
    half_open = math.radians(p["opening_deg"]) / 2.0
    spread = math.radians(p["handle_spread_deg"])
    t = p["thickness"]
    g = p["gap"] / 2.0
    jw, hw = p["jaw_width"], p["handle_width"]
    hinge_radius = p["hinge_radius_ratio"] * (g + max(jw, hw))
    half_height = 0.5 * p["hinge_height_ratio"] * t
    cut_angles: list[float] = []  # where the side faces of the bars meet the hinge wall

    def bar(angle: float, side: float, length: float, w0: float, w1: float) -> _Primitive:
        """A tapered bar from the pivot along ``angle``, beside its axis on one ``side``."""
        d = np.array([math.cos(angle), math.sin(angle), 0.0])
        n = np.array([-d[1], d[0], 0.0])
        if n[1] * side < 0:
            n = -n
        corners = np.zeros((2, 2, 2, 3))
        for i, (s, w) in enumerate(((0.0, w0), (length, w1))):
            for j, off in enumerate((g, g + w)):
                for k, zz in enumerate((-t / 2.0, t / 2.0)):
                    corners[i, j, k] = s * d + off * n + (0.0, 0.0, zz)
        # side face j is {s d + (a + k s) n}: solve |.| = hinge_radius for s > 0
        for a, k in ((g, 0.0), (g + w0, (w1 - w0) / length)):
            qa, qb, qc = 1.0 + k * k, 2.0 * a * k, a * a - hinge_radius**2
            s = (-qb + math.sqrt(qb * qb - 4.0 * qa * qc)) / (2.0 * qa)
            q = s * d + (a + k * s) * n
            cut_angles.append(math.atan2(q[1], q[0]))
        return _hexahedron(corners, h)

    jaw = (p["jaw_length"], jw, jw * p["jaw_tip_ratio"])
    handle = (p["handle_length"], hw, hw * p["handle_end_ratio"])
    # arm 1: upper jaw + lower handle; arm 2: lower jaw + upper handle
    jaw1 = bar(half_open, +1.0, *jaw)
    jaw2 = bar(-half_open, -1.0, *jaw)
    handle1 = bar(math.pi + half_open + spread, -1.0, *handle)
    handle2 = bar(math.pi - half_open - spread, +1.0, *handle)
    # The hinge wall has rings at z = -t/2 and t/2 and vertex columns at the angles
    # where the bars' faces cut it, so every crease there runs along mesh edges
    # instead of slicing thin slivers off the wall. Those exact contacts are
    # degenerate for the boolean, which resolves them by symbolic perturbation;
    # manifold3d 3.x and 4.x occasionally resolve one differently (1 pliers mesh in
    # 60 tested differs, by a few faces). Moving the rings and columns off the faces
    # avoids that but leaves slivers no edge length removes (4 of 600 pliers failed
    # at 600 faces), so the contacts stay exact.
    hinge = _revolve(
        [
            (0.0, -half_height),
            (hinge_radius, -half_height),
            (hinge_radius, -t / 2.0),
            (hinge_radius, t / 2.0),
            (hinge_radius, half_height),
            (0.0, half_height),
        ],
        h,
        min_segments=16,
        wall_angles=np.array(cut_angles),
    )
    return [(*jaw1, 0), (*jaw2, 1), (*handle1, 2), (*handle2, 3), (*hinge, 4)]


def _table_primitives(p: dict[str, float], h: float) -> list[_Primitive]:
    length = p["top_length"]
    width = length * p["top_width_ratio"]
    thick, height = p["top_thickness"], p["height"]
    corners = np.zeros((2, 2, 2, 3))
    for i, x in enumerate((-length / 2.0, length / 2.0)):
        for j, y in enumerate((-width / 2.0, width / 2.0)):
            for k, z in enumerate((height - thick, height)):
                corners[i, j, k] = (x, y, z)
    # a slab much coarser than the legs would cut long slivers around their tops
    leg_edge = _TAU * p["leg_radius"] / 8.0
    prims: list[_Primitive] = [(*_hexahedron(corners, min(h, 3.0 * leg_edge)), 0)]

    r_top = p["leg_radius"]
    r_foot = r_top * p["leg_taper"]
    splay = math.radians(p["leg_splay_deg"])
    inset = r_top + p["leg_inset"]
    z_top = height - thick / 2.0
    leg_length = z_top / math.cos(splay)
    leg_v, leg_f = _revolve(
        [(0.0, 0.0), (r_foot, 0.0), (r_top, leg_length), (0.0, leg_length)],
        h,
        min_segments=8,
        max_aspect=2.0,
    )
    for label, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1)), start=1):
        top = np.array([sx * (length / 2.0 - inset), sy * (width / 2.0 - inset), z_top])
        # unit axis from foot to top: up and tilted inwards along the diagonal
        axis = np.array(
            [
                -sx * math.sin(splay) / math.sqrt(2.0),
                -sy * math.sin(splay) / math.sqrt(2.0),
                math.cos(splay),
            ]
        )
        rotation = _rotation_from_z(axis)
        foot = top - leg_length * axis
        prims.append((leg_v @ rotation.T + foot, leg_f, label))
    return prims


def _rotation_from_z(axis: np.ndarray) -> np.ndarray:
    """Rotation matrix taking +z to the unit vector ``axis``."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis)
    s, c = float(np.linalg.norm(v)), float(np.dot(z, axis))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / (s * s))


_BUILDERS: dict[str, tuple[Callable[[dict[str, float], float], list[_Primitive]], str]] = {
    "mug": (_mug_primitives, "body_height"),
    "pliers": (_pliers_primitives, "handle_length"),
    "table": (_table_primitives, "top_length"),
}


def _sample_params(
    kind: str, rng: np.random.Generator, overrides: Mapping[str, Any]
) -> dict[str, float]:
    ranges = PARAMETER_RANGES[kind]
    unknown = sorted(set(overrides) - set(ranges))
    if unknown:
        raise ParameterError(
            f"unknown {kind} parameter(s) {', '.join(unknown)}; "
            f"known: {', '.join(ranges)}, target_faces, name"
        )
    # draw every parameter even when it is overridden, so an override changes only itself
    params = {key: float(rng.uniform(lo, hi)) for key, (lo, hi) in ranges.items()}
    for key, value in overrides.items():
        lo, hi = ranges[key]
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ParameterError(
                f"{kind} parameter {key} must be a number, got {value!r}"
            ) from None
        span = hi - lo
        if not (lo - 1e-9 * span <= value <= hi + 1e-9 * span):
            raise ParameterError(
                f"{kind} parameter {key}={value} is outside its range [{lo}, {hi}]"
            )
        params[key] = min(max(value, lo), hi)
    return params


def _check_target_faces(target_faces: Any) -> int:
    if isinstance(target_faces, bool) or not isinstance(target_faces, (int, np.integer)):
        raise ParameterError(f"target_faces must be an integer, got {target_faces!r}")
    if not _MIN_TARGET_FACES <= target_faces <= _MAX_TARGET_FACES:
        raise ParameterError(
            f"target_faces={target_faces} is outside [{_MIN_TARGET_FACES}, {_MAX_TARGET_FACES}]"
        )
    return int(target_faces)


def _make(
    kind: str,
    rng: np.random.Generator,
    target_faces: int,
    name: str | None,
    overrides: Mapping[str, Any],
) -> SyntheticMesh:
    if not isinstance(rng, np.random.Generator):
        raise ParameterError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    target_faces = _check_target_faces(target_faces)
    params = _sample_params(kind, rng, overrides)
    builder, scale_key = _BUILDERS[kind]
    return _build_mesh(
        name if name is not None else kind,
        params,
        PART_TYPES[kind],
        builder,
        params[scale_key],
        target_faces,
    )


def make_mug(
    rng: np.random.Generator,
    *,
    target_faces: int = 3000,
    name: str | None = None,
    **overrides: float,
) -> SyntheticMesh:
    """A mug: hollow, optionally tapered body with a rim, plus a bent-tube handle.

    Labels: 0 body, 1 handle.  See :data:`PARAMETER_RANGES` ``["mug"]``.
    """
    return _make("mug", rng, target_faces, name, overrides)


def make_pliers(
    rng: np.random.Generator,
    *,
    target_faces: int = 3000,
    name: str | None = None,
    **overrides: float,
) -> SyntheticMesh:
    """Pliers: two crossing arms (jaw + handle each) joined by a hinge cylinder.

    Labels: 0 upper jaw, 1 lower jaw, 2 lower handle (arm of jaw 0), 3 upper
    handle (arm of jaw 1), 4 hinge.  See :data:`PARAMETER_RANGES` ``["pliers"]``.
    """
    return _make("pliers", rng, target_faces, name, overrides)


def make_table(
    rng: np.random.Generator,
    *,
    target_faces: int = 3000,
    name: str | None = None,
    **overrides: float,
) -> SyntheticMesh:
    """A table: rectangular top and four round, tapered, possibly splayed legs.

    Labels: 0 top, 1-4 legs.  See :data:`PARAMETER_RANGES` ``["table"]``.
    """
    return _make("table", rng, target_faces, name, overrides)


#: Category name -> builder ``f(rng: Generator, *, target_faces=3000, name=None,
#: **overrides) -> SyntheticMesh``.
CATEGORIES: dict[str, Callable[..., SyntheticMesh]] = {
    "mug": make_mug,
    "pliers": make_pliers,
    "table": make_table,
}


def _check_kind(kind: Any) -> str:
    if not isinstance(kind, str) or kind not in CATEGORIES:
        raise ParameterError(
            f"unknown synthetic category {kind!r}; known kinds: {', '.join(sorted(CATEGORIES))}"
        )
    return kind


def make_mesh(kind: str, rng: np.random.Generator | int, **overrides: Any) -> SyntheticMesh:
    """Generate one mesh of category ``kind``.

    Parameters
    ----------
    kind : str
        One of :data:`CATEGORIES` (``"mug"``, ``"pliers"``, ``"table"``).
    rng : numpy.random.Generator or int
        The random source, or a seed for ``numpy.random.default_rng``.  The same
        seed always gives the same arrays.
    **overrides
        ``target_faces`` (int, default 3000: the result has about that many
        faces), ``name`` (default ``"{kind}_{seed:03d}"`` for an int seed, else
        ``kind``), and any shape parameter of :data:`PARAMETER_RANGES` ``[kind]``
        to fix it (it must lie in its range); the other parameters are still
        drawn from ``rng`` as if nothing were fixed.

    Raises
    ------
    ParameterError
        Unknown kind, unknown parameter, value out of range, bad seed.
    """
    kind = _check_kind(kind)
    generator = check_seed(rng, "rng")
    if generator is not rng:
        overrides.setdefault("name", f"{kind}_{int(rng):03d}")
    return CATEGORIES[kind](generator, **overrides)


def make_category(
    kind: str, n: int, seed: int = 0, *, target_faces: int = 3000
) -> list[SyntheticMesh]:
    """``n`` meshes of one category, named ``"{kind}_000"``, ``"{kind}_001"``, ...

    Mesh ``i`` uses its own random stream ``SeedSequence(seed, spawn_key=(i,))``,
    so the first meshes do not depend on ``n``.
    """
    kind = _check_kind(kind)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise ParameterError(f"n must be a non-negative integer, got {n!r}")
    seed = check_int_seed(seed)
    target_faces = _check_target_faces(target_faces)
    return [
        CATEGORIES[kind](
            np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,))),
            target_faces=target_faces,
            name=f"{kind}_{i:03d}",
        )
        for i in range(int(n))
    ]
