"""The validated triangle mesh: :class:`Mesh`, its validation and its topology.

Files are read by :func:`segxfer.io.load_mesh` (the OFF, OBJ, STL, PLY and GLB
readers live in :mod:`segxfer.io`); arrays are validated by
:func:`mesh_from_arrays`. Both run the validation below.

Everything downstream of this module (segmentation, grasp transfer) may assume a
:class:`Mesh` is a single edge-connected triangle surface with finite coordinates,
merged duplicate vertices, no degenerate faces, at least four faces and positive
area. Every failure raises a typed error from :mod:`segxfer.errors` whose message
names the source (file path or given name) and the reason.

Validation order
----------------
1. Parse failure, unsupported type or empty input -> :class:`MeshFormatError`
   (:mod:`segxfer.io`; for arrays: wrong shape or non-integer face indices).
2. Non-finite coordinates -> :class:`MeshGeometryError` (the message says how many
   vertices); face indices out of range -> :class:`MeshFormatError`.
3. Duplicate vertices are merged and degenerate faces dropped (see *Tolerances*).
4. Fewer than 4 faces left, or zero total area -> :class:`MeshGeometryError`.
5. More than one edge-connected component -> :class:`MeshTopologyError`.
6. Non-manifold edges (shared by more than two faces) are counted, logged as a
   warning and stored in :attr:`Mesh.non_manifold_edges`; they are not an error.

For every triangle :attr:`Mesh.input_face_index` is the index of the input face
(polygon) it came from, and :attr:`Mesh.n_input_faces` is the number of input
faces. :meth:`Mesh.to_input_order` maps per-triangle values back: a polygon split
into several triangles gets the value of its *first kept triangle* (in the
reader's fan order, see :mod:`segxfer.io`); an input face whose triangles were all dropped as degenerate
gets the value of a neighbouring kept face (see :meth:`Mesh.to_input_order`).

Tolerances
----------
Both are relative to ``d``, the bounding-box diagonal of the vertices referenced by
faces, so results do not depend on the unit or size of the mesh:

* vertices closer than ``1e-9 * d`` are merged (exact duplicates included; merging
  is transitive through chains of close vertices, irrelevant at this scale). Each
  merged vertex takes the position of its first occurrence in input order, and the
  merged vertices keep the input order of their first occurrences.
* a face is degenerate if, after merging, it repeats a vertex index or its area is
  at most ``1e-12 * d**2``.

Vertices not used by any kept face are removed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from segxfer._validation import frozen
from segxfer.errors import (
    MeshError,
    MeshFormatError,
    MeshGeometryError,
    MeshTopologyError,
    ParameterError,
)

__all__ = ["Mesh", "is_watertight", "mesh_from_arrays"]

#: Largest absolute vertex coordinate accepted (file units): squared distances of
#: coordinates near 1e154 overflow float64, and no physical object is 1e9 units across
#: in any unit a mesh file uses (1e9 mm is 1000 km).
MAX_COORDINATE = 1e9

logger = logging.getLogger(__name__)

#: Vertices closer than this fraction of the bounding-box diagonal are merged.
MERGE_RTOL = 1e-9
#: Faces with area at most this fraction of the squared diagonal are degenerate.
AREA_RTOL = 1e-12
#: Fewest faces a mesh may have after cleanup.
MIN_FACES = 4


@dataclass(frozen=True, eq=False)
class Mesh:
    """A validated, single edge-connected triangle mesh.

    Build one with :func:`segxfer.io.load_mesh` or :func:`mesh_from_arrays`, which
    run the validation; the constructor itself only converts and freezes the
    arrays. All arrays are read-only.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions, duplicates merged, unused vertices removed.
    faces : (m, 3) int64
        Vertex indices of the kept (non-degenerate) triangles, in input order.
    input_face_index : (m,) int64
        For each kept triangle, the index of the input face (polygon) it comes
        from, in the input file's (or caller's) face order. Non-decreasing.
    n_input_faces : int
        Number of faces in the input's own face order (polygons, not triangles).
    source : str
        File path or name, used in messages.
    non_manifold_edges : int
        Number of edges shared by more than two faces.
    """

    vertices: np.ndarray
    faces: np.ndarray
    input_face_index: np.ndarray
    n_input_faces: int
    source: str
    non_manifold_edges: int = 0
    # (n_input_faces,) int64: kept triangle whose value each input face takes.
    _input_to_kept: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        vertices = frozen(np.array(self.vertices, dtype=np.float64).reshape(-1, 3))
        faces = frozen(np.array(self.faces, dtype=np.int64).reshape(-1, 3))
        index = frozen(np.array(self.input_face_index, dtype=np.int64).reshape(-1))
        if len(index) != len(faces):
            raise MeshError(
                self.source,
                f"input_face_index has {len(index)} entries for {len(faces)} faces",
            )
        if len(index) and (index.min() < 0 or index.max() >= int(self.n_input_faces)):
            raise MeshError(
                self.source, f"input_face_index is outside 0..{int(self.n_input_faces) - 1}"
            )
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "input_face_index", index)
        object.__setattr__(self, "n_input_faces", int(self.n_input_faces))
        object.__setattr__(self, "source", str(self.source))
        object.__setattr__(self, "non_manifold_edges", int(self.non_manifold_edges))
        if self._input_to_kept is None:
            mapping = _first_kept_per_input(index, self.n_input_faces)
            if np.any(mapping < 0):
                raise MeshError(
                    self.source,
                    f"{int(np.sum(mapping < 0))} input faces have no kept face; "
                    "build the mesh with load_mesh or mesh_from_arrays",
                )
        else:
            mapping = np.array(self._input_to_kept, dtype=np.int64).reshape(-1)
            if len(mapping) != self.n_input_faces:
                raise MeshError(
                    self.source,
                    f"_input_to_kept has {len(mapping)} entries for {self.n_input_faces} "
                    "input faces",
                )
            if len(mapping) and (mapping.min() < 0 or mapping.max() >= len(faces)):
                raise MeshError(self.source, f"_input_to_kept is outside 0..{len(faces) - 1}")
        object.__setattr__(self, "_input_to_kept", frozen(mapping))

    def __repr__(self) -> str:
        return (
            f"Mesh(source={self.source!r}, vertices={len(self.vertices)}, "
            f"faces={len(self.faces)}, n_input_faces={self.n_input_faces}, "
            f"non_manifold_edges={self.non_manifold_edges})"
        )

    # ------------------------------------------------------------------ geometry

    @cached_property
    def face_areas(self) -> np.ndarray:
        """(m,) float64: area of each face."""
        return frozen(_triangle_areas(self.vertices, self.faces))

    @cached_property
    def area(self) -> float:
        """float: total surface area."""
        return float(self.face_areas.sum())

    @cached_property
    def face_normals(self) -> np.ndarray:
        """(m, 3) float64: unit normal of each face (right-hand rule on its vertex order)."""
        cross = _triangle_cross(self.vertices, self.faces)
        return frozen(cross / np.linalg.norm(cross, axis=1, keepdims=True))

    @cached_property
    def face_centroids(self) -> np.ndarray:
        """(m, 3) float64: mean of each face's three vertices."""
        return frozen(self.vertices[self.faces].mean(axis=1))

    # ------------------------------------------------------------------ topology

    @cached_property
    def _adjacency(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pairs, edges, unshared = _manifold_face_adjacency(self.faces, len(self.vertices))
        return frozen(pairs), frozen(edges), frozen(unshared)

    @property
    def face_adjacency(self) -> np.ndarray:
        """(e, 2) int64: pairs ``(i, j)``, ``i < j``, of faces sharing an edge.

        Only manifold edges (shared by exactly two faces) pair faces; faces around
        a non-manifold edge are not paired through it. Each pair appears once,
        sorted lexicographically.
        """
        return self._adjacency[0]

    @property
    def face_adjacency_edges(self) -> np.ndarray:
        """(e, 2) int64: vertex ids ``(low, high)`` of the edge each adjacent pair shares."""
        return self._adjacency[1]

    @property
    def face_adjacency_unshared(self) -> np.ndarray:
        """(e, 2) int64: the vertex of face ``i`` / face ``j`` that is not on the shared edge."""
        return self._adjacency[2]

    # ------------------------------------------------------------------ conversion

    def to_trimesh(self) -> trimesh.Trimesh:
        """Return a :class:`trimesh.Trimesh` copy with the same vertices and faces (``process=False``)."""
        return trimesh.Trimesh(
            vertices=self.vertices.copy(), faces=self.faces.copy(), process=False
        )

    def to_input_order(self, values: np.ndarray) -> np.ndarray:
        """Map per-face values to the input's face order.

        Parameters
        ----------
        values : (m, ...) array
            One value (or row) per kept face, any dtype.

        Returns
        -------
        (n_input_faces, ...) array
            One value per input face:

            * an input face kept as one triangle gets that triangle's value;
            * an input polygon split into several triangles gets the value of its
              first kept triangle;
            * an input face whose triangles were all dropped as degenerate gets the
              value of a kept face sharing an edge with it (the lowest-numbered
              one), else of a kept face sharing a vertex with it (lowest-numbered),
              else of the kept face whose centroid is nearest its centroid.

        Raises
        ------
        ParameterError
            If ``values`` does not have one row per kept face.
        """
        values = np.asarray(values)
        if values.ndim == 0 or values.shape[0] != len(self.faces):
            raise ParameterError(
                f"values: expected one row per kept face ({len(self.faces)}) of "
                f"{self.source}, got shape {values.shape}"
            )
        return values[self._input_to_kept]


# =========================================================================== public


def mesh_from_arrays(vertices: np.ndarray, faces: np.ndarray, name: str = "<arrays>") -> Mesh:
    """Validate raw arrays into a :class:`Mesh`.

    Parameters
    ----------
    vertices : (n, 3) float-like
        Vertex positions.
    faces : (m, 3) int-like
        Vertex indices of triangles; integral floats are accepted.
    name : str
        Name used in messages and stored as :attr:`Mesh.source`.

    Returns
    -------
    Mesh
        With ``n_input_faces == m``; ``input_face_index`` refers to rows of ``faces``.

    Raises
    ------
    MeshFormatError, MeshGeometryError, MeshTopologyError
        As :func:`segxfer.io.load_mesh`.
    """
    label = str(name)
    vertices = _as_vertex_array(vertices, label)
    faces = _as_face_array(faces, label)
    return _build_mesh(vertices, faces, np.arange(len(faces), dtype=np.int64), len(faces), label)


# =========================================================================== arrays


def _as_vertex_array(vertices: object, label: str) -> np.ndarray:
    """(n, 3) float64 copy of ``vertices`` or MeshFormatError."""
    try:
        array = np.array(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshFormatError(label, f"vertices are not a numeric array: {exc}") from exc
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshFormatError(label, f"vertices must have shape (n, 3), got {array.shape}")
    if len(array) == 0:
        raise MeshFormatError(label, "the mesh has no vertices")
    return array


def _as_face_array(faces: object, label: str) -> np.ndarray:
    """(m, 3) int64 copy of ``faces`` or MeshFormatError; integral floats are accepted."""
    try:
        array = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise MeshFormatError(label, f"faces are not a rectangular array: {exc}") from exc
    if array.size == 0:
        raise MeshFormatError(label, "the mesh contains no faces")
    if array.ndim != 2 or array.shape[1] != 3:
        raise MeshFormatError(label, f"faces must have shape (m, 3) (triangles), got {array.shape}")
    if array.dtype.kind in "iu":
        return array.astype(np.int64)
    if array.dtype.kind == "f" and np.all(np.isfinite(array)) and np.all(array == np.round(array)):
        return array.astype(np.int64)
    raise MeshFormatError(label, f"faces must hold integer vertex indices, got dtype {array.dtype}")


# =========================================================================== geometry


def _triangle_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float64: ``(b - a) x (c - a)`` for each face ``(a, b, c)``."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    return np.cross(b - a, c - a)


def _triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) float64: area of each face."""
    return 0.5 * np.linalg.norm(_triangle_cross(vertices, faces), axis=1)


def _merge_close_vertices(points: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge points that coincide or lie within ``tol`` of each other.

    Parameters
    ----------
    points : (n, 3) float64
    tol : float
        Absolute merge distance (>= 0).

    Returns
    -------
    labels : (n,) int64
        Merged vertex id of each point; ids are numbered by first occurrence.
    merged : (k, 3) float64
        Position of each merged vertex: that of its first point.
    """
    points = points + 0.0  # turn -0.0 into 0.0 so np.unique treats them as equal
    unique, inverse = np.unique(points, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    group = np.arange(len(unique))
    if tol > 0 and len(unique) > 1:
        pairs = cKDTree(unique).query_pairs(tol, output_type="ndarray")
        if len(pairs):
            graph = coo_matrix(
                (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                shape=(len(unique), len(unique)),
            )
            group = connected_components(graph, directed=False)[1]
    point_group = group[inverse]
    _, first_point, point_group = np.unique(point_group, return_index=True, return_inverse=True)
    order = np.argsort(first_point, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[point_group.reshape(-1)].astype(np.int64), points[first_point[order]]


def _edge_keys(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undirected edges of every face.

    Parameters
    ----------
    faces : (m, 3) int64
    n_vertices : int

    Returns
    -------
    keys : (3m,) int64
        ``low * n_vertices + high`` for the edge ``k`` of face ``f`` at ``3f + k``,
        where edge ``k`` joins corners ``k`` and ``k + 1 (mod 3)``.
    face_id : (3m,) int64
        Face of each edge.
    opposite : (3m,) int64
        Corner of the face not on the edge.
    """
    start = faces.reshape(-1)
    end = np.roll(faces, -1, axis=1).reshape(-1)
    opposite = np.roll(faces, -2, axis=1).reshape(-1)
    keys = np.minimum(start, end) * np.int64(n_vertices) + np.maximum(start, end)
    face_id = np.repeat(np.arange(len(faces), dtype=np.int64), 3)
    return keys, face_id, opposite


def is_watertight(faces: np.ndarray) -> bool:
    """Whether every undirected edge of ``faces (m, 3) int`` is shared by exactly two
    faces: trimesh's ``Trimesh.is_watertight``, from the faces alone (False without
    faces).

    What :func:`segxfer.jaws.close_jaws` asks of a target mesh, in one sort of the
    edge keys instead of trimesh's grouping of edge rows and its cache checks (about
    a third of the time, paid for each mesh in each propagation job).
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return False
    keys = np.sort(_edge_keys(faces, int(faces.max()) + 1)[0])
    # Sorted, every key twice: equal in pairs (0, 1), (2, 3)..., and no pair equal to the next.
    return bool(
        len(keys) % 2 == 0
        and (keys[0::2] == keys[1::2]).all()
        and (keys[1:-1:2] != keys[2::2]).all()
    )


def _edge_connected_components(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray, int]:
    """Components of faces connected through shared edges (manifold or not).

    Returns
    -------
    n_components : int
    labels : (m,) int32
        Component of each face.
    non_manifold : int
        Number of edges shared by more than two faces.
    """
    keys, face_id, _ = _edge_keys(faces, n_vertices)
    order = np.argsort(keys, kind="stable")
    keys, face_id = keys[order], face_id[order]
    starts_group = np.concatenate(([True], keys[1:] != keys[:-1]))
    group_start = np.flatnonzero(starts_group)
    counts = np.diff(np.append(group_start, len(keys)))
    hub = face_id[group_start][np.cumsum(starts_group) - 1]  # first face of each edge
    graph = coo_matrix((np.ones(len(face_id)), (face_id, hub)), shape=(len(faces), len(faces)))
    n_components, labels = connected_components(graph, directed=False)
    return int(n_components), labels, int(np.sum(counts > 2))


def _manifold_face_adjacency(
    faces: np.ndarray, n_vertices: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of faces sharing a manifold edge.

    Returns
    -------
    pairs : (e, 2) int64
        ``(i, j)`` with ``i < j``, each pair once, sorted lexicographically.
    edges : (e, 2) int64
        ``(low, high)`` vertex ids of the shared edge.
    unshared : (e, 2) int64
        Vertex of face ``i`` and of face ``j`` not on the shared edge.
    """
    keys, face_id, opposite = _edge_keys(faces, n_vertices)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    manifold = np.flatnonzero(counts[inverse] == 2)
    # stable sort by edge keeps the two face-edges of an edge adjacent and in face order
    manifold = manifold[np.argsort(inverse[manifold], kind="stable")]
    first, second = manifold[0::2], manifold[1::2]
    pairs = np.column_stack((face_id[first], face_id[second]))
    edge = keys[first]
    edges = np.column_stack((edge // n_vertices, edge % n_vertices))
    unshared = np.column_stack((opposite[first], opposite[second]))
    # two faces on the same three vertices can share several edges: keep one row per pair
    _, keep = np.unique(pairs, axis=0, return_index=True)
    keep = keep[np.lexsort((pairs[keep, 1], pairs[keep, 0]))]
    return (
        pairs[keep].astype(np.int64).reshape(-1, 2),
        edges[keep].astype(np.int64).reshape(-1, 2),
        unshared[keep].astype(np.int64).reshape(-1, 2),
    )


def _first_kept_per_input(triangle_input: np.ndarray, n_input: int) -> np.ndarray:
    """(n_input,) int64: first kept triangle of each input face, -1 where none."""
    mapping = np.full(n_input, -1, dtype=np.int64)
    inputs, first = np.unique(triangle_input, return_index=True)
    mapping[inputs] = first
    return mapping


def _fill_from_neighbours(
    mapping: np.ndarray,
    kept_faces: np.ndarray,
    dropped_faces: np.ndarray,
    dropped_input: np.ndarray,
    vertices: np.ndarray,
) -> np.ndarray:
    """Give input faces without a kept triangle the index of a neighbouring kept face.

    Parameters
    ----------
    mapping : (n_input,) int64
        First kept triangle of each input face, -1 where none (modified copy returned).
    kept_faces : (m, 3) int64
        Kept triangles (merged vertex ids).
    dropped_faces : (d, 3) int64
        Dropped triangles (merged vertex ids) of input faces with no kept triangle.
    dropped_input : (d,) int64
        Input face of each dropped triangle.
    vertices : (n, 3) float64
        Merged vertex positions.

    Returns
    -------
    (n_input,) int64
        ``mapping`` with every -1 replaced by the lowest kept face sharing an edge,
        else the lowest sharing a vertex, else the one with the nearest centroid.
    """
    mapping = mapping.copy()
    missing = np.flatnonzero(mapping < 0)
    if len(missing) == 0:
        return mapping
    n_input, n_kept, n_vertices = len(mapping), len(kept_faces), len(vertices)
    none = np.iinfo(np.int64).max

    # edge neighbours: lowest kept face on each kept edge
    kept_keys, kept_face_id, _ = _edge_keys(kept_faces, n_vertices)
    order = np.lexsort((kept_face_id, kept_keys))
    edge_keys, edge_first = np.unique(kept_keys[order], return_index=True)
    edge_lowest_face = kept_face_id[order][edge_first]
    drop_keys, drop_face_id, _ = _edge_keys(dropped_faces, n_vertices)
    drop_start = dropped_faces.reshape(-1)
    drop_end = np.roll(dropped_faces, -1, axis=1).reshape(-1)
    position = np.clip(np.searchsorted(edge_keys, drop_keys), 0, max(len(edge_keys) - 1, 0))
    hit = (drop_start != drop_end) & (edge_keys[position] == drop_keys)
    by_edge = np.full(n_input, none, dtype=np.int64)
    np.minimum.at(by_edge, dropped_input[drop_face_id[hit]], edge_lowest_face[position[hit]])

    # vertex neighbours: lowest kept face at each vertex
    vertex_lowest_face = np.full(n_vertices, none, dtype=np.int64)
    np.minimum.at(vertex_lowest_face, kept_faces.reshape(-1), np.repeat(np.arange(n_kept), 3))
    by_vertex = np.full(n_input, none, dtype=np.int64)
    np.minimum.at(
        by_vertex, np.repeat(dropped_input, 3), vertex_lowest_face[dropped_faces.reshape(-1)]
    )

    chosen = np.where(by_edge[missing] != none, by_edge[missing], by_vertex[missing])
    isolated = missing[chosen == none]
    mapping[missing] = chosen
    if len(isolated):
        sums = np.zeros((n_input, 3))
        np.add.at(sums, dropped_input, vertices[dropped_faces].mean(axis=1))
        centroid = sums[isolated] / np.bincount(dropped_input, minlength=n_input)[isolated, None]
        kept_centroids = vertices[kept_faces].mean(axis=1)
        mapping[isolated] = cKDTree(kept_centroids).query(centroid)[1]
    return mapping


# =========================================================================== validation


def _build_mesh(
    vertices: np.ndarray,
    triangles: np.ndarray,
    triangle_input: np.ndarray,
    n_input: int,
    label: str,
) -> Mesh:
    """Validate and clean triangles into a :class:`Mesh` (steps 2-6 of the module docstring).

    Parameters
    ----------
    vertices : (n, 3) float64
    triangles : (t, 3) int64
    triangle_input : (t,) int64
        Input face of each triangle, non-decreasing.
    n_input : int
        Number of input faces.
    label : str
        Source used in messages.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise MeshFormatError(label, "the mesh has no vertices")
    if len(triangles) == 0:
        raise MeshFormatError(label, "the mesh contains no faces")

    # 2. finite coordinates, indices in range
    non_finite = np.flatnonzero(~np.isfinite(vertices).all(axis=1))
    if len(non_finite):
        raise MeshGeometryError(
            label,
            f"{len(non_finite)} of {len(vertices)} vertices have non-finite coordinates "
            f"(NaN or infinity); first: vertex {int(non_finite[0])}",
        )
    huge = np.flatnonzero((np.abs(vertices) > MAX_COORDINATE).any(axis=1))
    if len(huge):
        raise MeshGeometryError(
            label,
            f"{len(huge)} of {len(vertices)} vertices have a coordinate beyond "
            f"+-{MAX_COORDINATE:g} file units (distances between them would overflow); "
            f"first: vertex {int(huge[0])}",
        )
    out_of_range = np.flatnonzero(((triangles < 0) | (triangles >= len(vertices))).any(axis=1))
    if len(out_of_range):
        j = int(out_of_range[0])
        raise MeshFormatError(
            label,
            f"{len(out_of_range)} faces reference vertex indices outside 0..{len(vertices) - 1}; "
            f"first: input face {int(triangle_input[j])} with indices {triangles[j].tolist()}",
        )

    # 3. merge duplicate vertices, drop degenerate faces
    used, compact = np.unique(triangles, return_inverse=True)
    points = vertices[used]
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    labels, merged = _merge_close_vertices(points, MERGE_RTOL * diagonal)
    merged_faces = labels[compact.reshape(triangles.shape)]
    area_tol = AREA_RTOL * diagonal**2
    areas = _triangle_areas(merged, merged_faces)
    repeated = (
        (merged_faces[:, 0] == merged_faces[:, 1])
        | (merged_faces[:, 1] == merged_faces[:, 2])
        | (merged_faces[:, 2] == merged_faces[:, 0])
    )
    keep = ~repeated & (areas > area_tol)
    n_merged = len(points) - len(merged)
    n_dropped = int(np.sum(~keep))
    if n_merged or n_dropped:
        logger.info(
            "%s: merged %d duplicate vertices, dropped %d degenerate faces",
            label,
            n_merged,
            n_dropped,
        )

    # 4. enough faces, positive area
    kept_faces = merged_faces[keep]
    if len(kept_faces) < MIN_FACES:
        if float(areas[~repeated].sum()) <= area_tol:
            reason = (
                f"zero total surface area: all {len(triangles)} faces are degenerate "
                "(vertices coincident or collinear)"
            )
        else:
            reason = (
                f"only {len(kept_faces)} faces remain after cleanup ({n_dropped} of "
                f"{len(triangles)} were degenerate: a repeated vertex after merging or area "
                f"<= {area_tol:.3g}); segxfer needs at least {MIN_FACES}"
            )
        raise MeshGeometryError(label, reason)
    if not float(areas[keep].sum()) > 0.0:  # pragma: no cover - kept faces have area > tol >= 0
        raise MeshGeometryError(label, "zero total surface area")

    # input order map, computed on merged ids before unused vertices are removed
    kept_input = np.asarray(triangle_input, dtype=np.int64)[keep]
    mapping = _first_kept_per_input(kept_input, n_input)
    unmapped = mapping[triangle_input] < 0
    mapping = _fill_from_neighbours(
        mapping, kept_faces, merged_faces[unmapped], triangle_input[unmapped], merged
    )

    # remove vertices only degenerate faces used
    still_used, kept_compact = np.unique(kept_faces, return_inverse=True)
    final_vertices = merged[still_used]
    final_faces = kept_compact.reshape(kept_faces.shape).astype(np.int64)

    # 5. one edge-connected component; 6. count non-manifold edges
    n_components, component, non_manifold = _edge_connected_components(
        final_faces, len(final_vertices)
    )
    if n_components != 1:
        sizes = np.sort(np.bincount(component))[::-1]
        shown = ", ".join(str(int(s)) for s in sizes[:5]) + (", ..." if len(sizes) > 5 else "")
        raise MeshTopologyError(
            label,
            f"{n_components} connected components (faces connected through shared edges); "
            f"segxfer needs exactly one (component sizes in faces: {shown})",
        )
    if non_manifold:
        logger.warning(
            "%s: %d non-manifold edges (shared by more than two faces)", label, non_manifold
        )

    return Mesh(
        vertices=final_vertices,
        faces=final_faces,
        input_face_index=kept_input,
        n_input_faces=int(n_input),
        source=label,
        non_manifold_edges=non_manifold,
        _input_to_kept=mapping,
    )
