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
from segxferd.store.models import Category, Mesh

__all__ = [
    "CategoryNotFoundError",
    "add_mesh",
    "create_category",
    "get_category",
    "load_category_meshes",
]


class CategoryNotFoundError(LookupError):
    """No category has the given id; the message names it."""

    def __init__(self, category_id: int):
        self.category_id = category_id
        super().__init__(f"category {category_id} not found")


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
    bounding box of the cleaned vertices. Units ``"m"``, scale 1.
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
        scale=1.0,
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
