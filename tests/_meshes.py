"""Small hand-built meshes and checks shared by the segmentation-core tests.

Imported as ``from tests import _meshes`` (``tests`` is a package, so its folders
``tests/segxfer`` and ``tests/segxferd`` cannot shadow the packages they test);
``conftest.py`` also exposes the common meshes as fixtures.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse import csgraph

# ------------------------------------------------------------------------ meshes


def hinge(angle: float, concave: bool) -> tuple[np.ndarray, np.ndarray]:
    """Two unit-ish triangles sharing the edge (0,0,0)-(1,0,0), folded by ``angle``.

    Face 0 lies in the plane z = 0 with normal +z. Face 1 starts coplanar
    (``angle = 0``) on the other side of the shared edge and is rotated about it
    by ``angle`` so that its free vertex rises above face 0's plane (``concave``:
    a valley seen from the normals' side) or sinks below it (convex: a ridge).
    The angle between the two face normals is ``angle``; the shared edge has
    length 1.
    """
    z = np.sin(angle) if concave else -np.sin(angle)
    vertices = np.array(
        [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.5, -1.0, 0.0],
            [0.5, np.cos(angle), z],
        ]
    )
    faces = np.array([[1, 0, 2], [0, 1, 3]], dtype=np.int64)
    return vertices, faces


def _as_arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.array(mesh.vertices, dtype=np.float64), np.array(mesh.faces, dtype=np.int64)


def _subdivided(mesh: trimesh.Trimesh, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge)
    out = trimesh.Trimesh(v, f, process=True)
    assert out.is_watertight and out.is_winding_consistent and out.volume > 0
    return _as_arrays(out)


#: Stem-on-base solid: a 4 x 4 x 1 slab (z in [0, 1]) with a 1 x 1 x 2 post
#: (|x|, |y| <= 0.5, z in [1, 3]) on top. The only concave edges form the square
#: crease loop at z = 1, |x|, |y| <= 0.5 (total length 4).
STEM_CREASE_Z = 1.0
STEM_HALF_WIDTH = 0.5


@cache
def _stem_on_base(max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    base = trimesh.creation.box(extents=[4.0, 4.0, 1.0])
    base.apply_translation([0.0, 0.0, 0.5])
    post = trimesh.creation.box(extents=[1.0, 1.0, 2.0])
    post.apply_translation([0.0, 0.0, 2.0])
    return _subdivided(base.union(post), max_edge)


def stem_on_base(max_edge: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Watertight union of a slab and a post, subdivided to edges <= ``max_edge``.

    Returns fresh copies (vertices (n, 3) float64, faces (m, 3) int64).
    """
    v, f = _stem_on_base(max_edge)
    return v.copy(), f.copy()


def is_stem_face(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m,) bool: the faces of the post of :func:`stem_on_base` (centroid above the crease)."""
    return vertices[faces].mean(axis=1)[:, 2] > STEM_CREASE_Z + 1e-9


@cache
def _box(extents: tuple[float, float, float], max_edge: float | None):
    box = trimesh.creation.box(extents=list(extents))
    if max_edge is None:
        return _as_arrays(box)
    return _subdivided(box, max_edge)


def box(
    extents: tuple[float, float, float] = (1.0, 1.0, 1.0), max_edge: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A closed box centred at the origin, optionally subdivided."""
    v, f = _box(tuple(float(e) for e in extents), max_edge)
    return v.copy(), f.copy()


@cache
def _l_shape(max_edge: float):
    a = trimesh.creation.box(extents=[3.0, 1.0, 1.0])
    a.apply_translation([1.5, 0.5, 0.5])
    b = trimesh.creation.box(extents=[1.0, 1.0, 3.0])
    b.apply_translation([0.5, 0.5, 1.5])
    return _subdivided(a.union(b), max_edge)


def l_shape(max_edge: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """An L-shaped closed solid (one concave crease edge along y at x = 1, z = 1)."""
    v, f = _l_shape(max_edge)
    return v.copy(), f.copy()


def icosphere(subdivisions: int = 2, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    return _as_arrays(trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius))


def grid(nx: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat open grid of ``nx`` x ``ny`` unit squares in z = 0, two triangles each.

    Square (i, j) (column i, row j) is faces ``2 * (j * nx + i)`` and the next one.
    """
    xs, ys = np.arange(nx + 1.0), np.arange(ny + 1.0)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    faces = []
    for j in range(ny):
        for i in range(nx):
            a, b = j * (nx + 1) + i, j * (nx + 1) + i + 1
            c, d = a + nx + 1, b + nx + 1
            faces += [[a, b, d], [a, d, c]]
    return vertices, np.array(faces, dtype=np.int64)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation matrix (det = +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ------------------------------------------------------------------------ checks


def n_components(pairs: np.ndarray, nodes: np.ndarray, n_nodes: int) -> int:
    """Number of connected components of the subgraph induced by ``nodes``."""
    nodes = np.asarray(nodes, dtype=np.int64)
    keep = np.zeros(n_nodes, dtype=bool)
    keep[nodes] = True
    p = pairs[keep[pairs[:, 0]] & keep[pairs[:, 1]]]
    local = np.full(n_nodes, -1, dtype=np.int64)
    local[nodes] = np.arange(len(nodes))
    mat = sp.coo_matrix(
        (np.ones(len(p)), (local[p[:, 0]], local[p[:, 1]])), shape=(len(nodes), len(nodes))
    )
    return int(csgraph.connected_components(mat, directed=False)[0])


def assert_valid_labels(pairs: np.ndarray, labels: np.ndarray, n_nodes: int) -> None:
    """Labels are ``0..k-1`` with every value used and each label one connected piece."""
    labels = np.asarray(labels)
    assert labels.shape == (n_nodes,)
    assert np.issubdtype(labels.dtype, np.integer)
    k = int(labels.max()) + 1
    assert labels.min() == 0
    assert np.array_equal(np.unique(labels), np.arange(k)), "labels are not contiguous"
    for lab in range(k):
        nodes = np.nonzero(labels == lab)[0]
        assert n_components(pairs, nodes, n_nodes) == 1, f"label {lab} is not connected"


def cut_mask(pairs: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(e,) bool: dual edges whose two faces have different labels."""
    return labels[pairs[:, 0]] != labels[pairs[:, 1]]
