"""Repository functions: the store's operations on categories and meshes.

Every function takes a :class:`~sqlalchemy.orm.Session` and acts in the caller's
transaction (it may flush, never commits), so an API can write rows and enqueue a job
atomically. No FastAPI, no worker imports.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, undefer

from segxfer.mesh import load_mesh
from segxfer.scale import oriented_extents
from segxferd.store.models import Category, Mesh

__all__ = [
    "CategoryNotFoundError",
    "MeshNotFoundError",
    "add_mesh",
    "create_category",
    "get_category",
    "get_mesh",
    "load_category_meshes",
    "mesh_geometry",
    "mesh_scale",
]


class CategoryNotFoundError(LookupError):
    """No category has the given id; the message names it."""

    def __init__(self, category_id: int):
        self.category_id = category_id
        super().__init__(f"category {category_id} not found")


class MeshNotFoundError(LookupError):
    """No mesh has the given id; the message names it."""

    def __init__(self, mesh_id: int):
        self.mesh_id = mesh_id
        super().__init__(f"mesh {mesh_id} not found")


def mesh_scale(vertices: np.ndarray, params: Mapping[str, Any]) -> float:
    """Metres per file unit of a mesh of a category with ``params``.

    ``params["physical_size"]`` (metres): scale every mesh so the longest extent of its
    oriented bounding box is that long (the paper's experiment uses 0.15 m); else
    ``params["scale"]`` (metres per unit, default 1: the files are in metres).
    ``vertices`` ``(n, 3) float64`` in file units.
    """
    size = params.get("physical_size")
    if size is not None:
        return float(size) / float(oriented_extents(vertices)[0])
    return float(params.get("scale", 1.0))


def mesh_geometry(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (n, 3) float64 in metres, faces (m, 3) int64)`` of a stored mesh.

    Every grasp, robustness and transfer of the service is computed on these
    coordinates (file coordinates times ``mesh.scale``).
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64) * float(mesh.scale)
    return vertices, np.asarray(mesh.faces, dtype=np.int64)


def create_category(
    session: Session, name: str, params: Mapping[str, Any] | None = None
) -> Category:
    """Add a category (status ``pending``) and flush it, so ``id`` is set.

    ``params`` (JSON) overrides the library defaults for this category, e.g.
    ``{"seed": 0, "segmentation": {"k": 8}, "clustering": {"n_init": 3}}``.
    A duplicate ``name`` raises :class:`sqlalchemy.exc.IntegrityError` on flush.
    """
    category = Category(name=name, params=dict(params or {}))
    session.add(category)
    session.flush()
    return category


def get_category(session: Session, category_id: int) -> Category:
    """The category with ``category_id``; raises :class:`CategoryNotFoundError`."""
    category = session.get(Category, category_id)
    if category is None:
        raise CategoryNotFoundError(category_id)
    return category


def get_mesh(session: Session, mesh_id: int) -> Mesh:
    """The mesh with ``mesh_id``; raises :class:`MeshNotFoundError`."""
    mesh = session.get(Mesh, mesh_id)
    if mesh is None:
        raise MeshNotFoundError(mesh_id)
    return mesh


def _find_mesh(session: Session, category_id: int, sha256: str) -> Mesh | None:
    return session.scalars(
        select(Mesh).where(Mesh.category_id == category_id, Mesh.sha256 == sha256)
    ).one_or_none()


def add_mesh(session: Session, category: Category, name: str, data: bytes, file_type: str) -> Mesh:
    """Validate a mesh file and store it in ``category``; idempotent per content.

    The bytes are parsed and validated with :func:`segxfer.mesh.load_mesh` first; a
    :class:`segxfer.errors.MeshError` propagates unchanged and nothing is added. The
    mesh is content-addressed by the sha256 of ``data``: uploading the same bytes to
    the same category again returns the existing row (also when a concurrent upload
    wins the race: the insert runs in a SAVEPOINT and the unique constraint decides).

    Stored: the original bytes and ``format``; the cleaned ``vertices`` ``(n, 3)
    float64`` (duplicates merged) and ``faces`` ``(m, 3) int64`` (degenerate
    triangles dropped, polygons fanned) that segmentation labels refer to; counts and
    bounding box of the cleaned vertices (file units). ``scale`` (metres per file
    unit) from the category's parameters, see :func:`mesh_scale`; ``units`` ``"m"``.
    """
    data = bytes(data)
    mesh = load_mesh(data, file_type=file_type, name=name)  # MeshError: nothing stored
    sha256 = hashlib.sha256(data).hexdigest()
    existing = _find_mesh(session, category.id, sha256)
    if existing is not None:
        return existing
    vertices = np.array(mesh.vertices, dtype=np.float64)
    faces = np.array(mesh.faces, dtype=np.int64)
    row = Mesh(
        category_id=category.id,
        name=name,
        sha256=sha256,
        format=file_type.lower().lstrip("."),
        n_vertices=len(vertices),
        n_faces=len(faces),
        bbox_min=vertices.min(axis=0),
        bbox_max=vertices.max(axis=0),
        scale=mesh_scale(vertices, category.params or {}),
        units="m",
        data=data,
        vertices=vertices,
        faces=faces,
        n_input_faces=int(mesh.n_input_faces),
        input_face_index=np.asarray(mesh.input_face_index, dtype=np.int64),
    )
    try:
        with session.begin_nested():
            session.add(row)
    except IntegrityError:
        existing = _find_mesh(session, category.id, sha256)
        if existing is None:
            raise
        return existing
    return row


def load_category_meshes(session: Session, category_id: int) -> list[Mesh]:
    """The meshes of a category in id order, with ``vertices`` and ``faces`` loaded.

    (``data``, the original file, stays deferred.) Empty for an unknown category.
    """
    return list(
        session.scalars(
            select(Mesh)
            .where(Mesh.category_id == category_id)
            .options(undefer(Mesh.vertices), undefer(Mesh.faces))
            .order_by(Mesh.id)
        )
    )
