"""Repository functions: the store's operations on categories and meshes.

Every function takes a :class:`~sqlalchemy.orm.Session` and acts in the caller's
transaction (it may flush, never commits), so an API can write rows and enqueue a job
atomically. No FastAPI, no worker imports.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, undefer

from segxfer.errors import ParameterError
from segxfer.scale import MeshSize, longest_side, size_warning
from segxfer.selection import CategoryReference
from segxferd.errors import (
    CategoryNotFoundError,
    CategoryParamsError,
    GraspNotFoundError,
    MeshNotFoundError,
    ReferenceMismatchError,
    ReferenceNotFoundError,
    UploadSizeError,
)
from segxferd.store.meshfiles import ParsedMesh, parse_mesh_file, sha256_of
from segxferd.store.models import Category, Grasp, Mesh, Segmentation
from segxferd.store.params import size_params

__all__ = [
    "add_mesh",
    "add_parsed_mesh",
    "category_mesh_ids",
    "check_mesh",
    "create_category",
    "find_mesh",
    "get_category",
    "get_grasp",
    "get_mesh",
    "get_mesh_file",
    "load_category_meshes",
    "load_category_reference",
    "mesh_geometry",
    "mesh_scale",
    "mesh_size_warning",
    "mesh_size_warnings",
    "stored_sha256s",
    "upload_size",
]

log = logging.getLogger(__name__)


def mesh_scale(vertices: np.ndarray, params: Mapping[str, Any] | MeshSize | None) -> float:
    """Metres per file unit of a mesh of a category with ``params`` (or a
    :class:`~segxfer.scale.MeshSize` already parsed).

    ``physical_size`` (metres): scale every mesh so the longest extent of its oriented
    bounding box is that long (the paper's experiment uses 0.15 m); else ``scale``
    (metres per unit), else ``units`` (``"mm"`` → 0.001, ``"cm"``, ``"m"``, ``"in"`` →
    0.0254); none: the files are in metres (1). Checked by
    :func:`segxferd.store.params.size_params`. ``vertices`` ``(n, 3) float64`` in file
    units.
    """
    size = params if isinstance(params, MeshSize) else size_params(params)
    try:
        return size.factor(vertices)
    except ParameterError as exc:  # a mesh of no extent under physical_size
        raise UploadSizeError("physical_size", str(exc)) from None


def upload_size(category: Category, fields: Mapping[str, Any] | None) -> MeshSize:
    """The size rule for the meshes of one upload: the category's, or the upload's own
    ``physical_size``, ``scale`` or ``units`` (form fields, at most one).

    The upload's is taken only where it does not conflict: when the category declares
    none of the three (each mesh then records its own ``scale`` and ``units``), or
    declares the same setting. A different setting raises :class:`UploadSizeError`
    naming the field and the category's setting; an invalid value raises it too.
    """
    ours = size_params(category.params)
    try:
        given = size_params(fields)
    except CategoryParamsError as exc:
        raise UploadSizeError(exc.field, exc.reason) from None
    if given.source is None or given == ours:
        return ours
    if ours.source is None:
        return given
    raise UploadSizeError(
        given.source,
        f"{getattr(given, given.source)!r} conflicts with category {category.id}'s "
        f"{ours.source} {getattr(ours, ours.source)!r}; leave it out, or upload to a "
        "category without a size",
    )


def mesh_size_warning(mesh: Mesh, size: MeshSize | None = None) -> str | None:
    """The warning of :func:`segxfer.scale.size_warning` for a stored mesh (the longest
    side of its bounding box, times its scale, over 1 m or under 1 cm), naming the
    mesh; None when plausible. Reads only the stored ``bbox_min``/``bbox_max``.

    ``size``: the rule it was stored with, to say where the scale came from (default:
    read from ``mesh.units``).
    """
    if size is None:
        size = _size_of_units(mesh.units, mesh.scale)
    box = np.stack([np.asarray(mesh.bbox_min, float), np.asarray(mesh.bbox_max, float)])
    longest = longest_side(box) * float(mesh.scale)
    warning = size_warning(longest, size.describe(float(mesh.scale)))
    return None if warning is None else f"mesh {mesh.id} ({mesh.name}): {warning}"


def mesh_size_warnings(meshes: Sequence[Mesh]) -> list[str]:
    """The :func:`mesh_size_warning` of each of ``meshes`` that has one, each logged
    (what the ``segment_category`` and ``add_mesh`` jobs put in their result)."""
    out = []
    for mesh in meshes:
        warning = mesh_size_warning(mesh)
        if warning is not None:
            log.warning("%s", warning)
            out.append(warning)
    return out


def _size_of_units(units: str, scale: float) -> MeshSize:
    """The size rule a stored mesh's ``units`` records (``mesh.units``)."""
    if units in ("mm", "cm", "in"):
        return MeshSize(units=units)
    if units in ("scale", "physical_size"):  # a physical_size is not stored: say the scale
        return MeshSize(scale=float(scale))
    return MeshSize() if float(scale) == 1.0 else MeshSize(scale=float(scale))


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


def get_mesh_file(session: Session, mesh_id: int) -> Mesh:
    """The mesh with its uploaded file (``data``) loaded; raises :class:`MeshNotFoundError`."""
    mesh = session.scalars(
        select(Mesh).where(Mesh.id == mesh_id).options(undefer(Mesh.data))
    ).one_or_none()
    if mesh is None:
        raise MeshNotFoundError(mesh_id)
    return mesh


def get_grasp(session: Session, grasp_id: int) -> Grasp:
    """The grasp with ``grasp_id``; raises :class:`GraspNotFoundError`."""
    grasp = session.get(Grasp, grasp_id)
    if grasp is None:
        raise GraspNotFoundError(grasp_id)
    return grasp


def category_mesh_ids(session: Session, category_id: int) -> set[int]:
    """The ids of the category's meshes."""
    return set(session.scalars(select(Mesh.id).where(Mesh.category_id == category_id)))


def check_mesh(session: Session, mesh_id: int) -> None:
    """Raise :class:`MeshNotFoundError` unless the mesh exists (reads only its id)."""
    if session.scalar(select(Mesh.id).where(Mesh.id == mesh_id)) is None:
        raise MeshNotFoundError(mesh_id)


def find_mesh(session: Session, category_id: int, sha256: str) -> Mesh | None:
    """The category's mesh whose file has ``sha256``, or None."""
    return session.scalars(
        select(Mesh).where(Mesh.category_id == category_id, Mesh.sha256 == sha256)
    ).one_or_none()


def add_mesh(
    session: Session,
    category: Category,
    name: str,
    data: bytes,
    file_type: str,
    size: MeshSize | None = None,
) -> Mesh:
    """Validate a mesh file and store it in ``category``; idempotent per content.

    A file already in the category (same sha256) is returned without parsing it again;
    otherwise the bytes are parsed and validated with :func:`segxfer.io.load_mesh`
    (a :class:`segxfer.errors.MeshError` propagates unchanged and nothing is added)
    and stored by :func:`add_parsed_mesh`. The API parses in a process pool before its
    transaction and calls :func:`add_parsed_mesh` itself.
    """
    data = bytes(data)
    sha256 = sha256_of(data)
    existing = find_mesh(session, category.id, sha256)
    if existing is not None:
        return existing
    parsed = parse_mesh_file(data, file_type, name)  # MeshError: nothing stored
    return add_parsed_mesh(session, category, name, data, file_type, parsed, size, sha256)


def add_parsed_mesh(
    session: Session,
    category: Category,
    name: str,
    data: bytes,
    file_type: str,
    parsed: ParsedMesh,
    size: MeshSize | None = None,
    sha256: str | None = None,
) -> Mesh:
    """Store an already parsed mesh file in ``category``; idempotent per content.

    The mesh is content-addressed by the sha256 of ``data``: the same bytes in the
    same category again return the existing row (also when a concurrent upload wins
    the race: the insert runs in a SAVEPOINT and the unique constraint decides).

    Stored: the original bytes and ``format``; the cleaned ``vertices`` and ``faces``
    of ``parsed`` that segmentation labels refer to; counts and bounding box of the
    cleaned vertices (file units). ``scale`` (metres per file unit) from ``size``
    (default: the category's parameters; see :func:`upload_size` and
    :func:`mesh_scale`); ``units`` what the rule declared
    (:attr:`segxfer.scale.MeshSize.label`: ``"mm"``, ``"cm"``, ``"m"``, ``"in"``,
    ``"scale"`` or ``"physical_size"``; ``"m"`` when nothing is declared). A file
    already in the category keeps the scale it was stored with.
    """
    if size is None:
        size = size_params(category.params)
    sha256 = sha256 or sha256_of(data)
    existing = find_mesh(session, category.id, sha256)
    if existing is not None:
        return existing
    vertices = parsed.vertices
    faces = parsed.faces
    row = Mesh(
        category_id=category.id,
        name=name,
        sha256=sha256,
        format=file_type.lower().lstrip("."),
        n_vertices=len(vertices),
        n_faces=len(faces),
        bbox_min=vertices.min(axis=0),
        bbox_max=vertices.max(axis=0),
        scale=mesh_scale(vertices, size),
        units=size.label,
        data=bytes(data),
        vertices=vertices,
        faces=faces,
        n_input_faces=int(parsed.n_input_faces),
        input_face_index=parsed.input_face_index,
    )
    try:
        with session.begin_nested():
            session.add(row)
    except IntegrityError:
        existing = find_mesh(session, category.id, sha256)
        if existing is None:
            raise
        return existing
    return row


def stored_sha256s(session: Session, category_id: int, sha256s: Sequence[str]) -> set[str]:
    """Which of ``sha256s`` are already files of the category (reads only the hashes)."""
    if not sha256s:
        return set()
    return set(
        session.scalars(
            select(Mesh.sha256).where(
                Mesh.category_id == category_id, Mesh.sha256.in_(sorted(set(sha256s)))
            )
        )
    )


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


def _same_value(a: float, b: float) -> bool:
    return a == b or (np.isnan(a) and np.isnan(b))


def load_category_reference(
    session: Session, category_id: int, exclude_mesh_id: int | None = None
) -> tuple[CategoryReference, list[int]]:
    """The stored candidates of a category's segmentations, to segment a new mesh against.

    Every segmentation of the category's meshes with stored ``candidates``
    (written by the ``segment_category`` job; rows from before migration 0003 have
    none and are skipped), in mesh id order, except ``exclude_mesh_id``'s (e.g. the
    mesh being re-segmented). ``eta_r`` and ``sigma_d`` are the rows' (one value per
    category; a NULL ``sigma_d`` reads as NaN, the one-mesh category).

    Returns
    -------
    reference : segxfer.selection.CategoryReference
        Reference mesh ``k`` is ``mesh_ids[k]``.
    mesh_ids : list of int

    Raises
    ------
    CategoryNotFoundError
        No category has ``category_id``.
    ReferenceNotFoundError
        No segmentation of the category (other than the excluded mesh's) has candidates.
    ReferenceMismatchError
        The rows disagree on ``eta_r`` or ``sigma_d``, or one lacks ``eta_r``.
    segxfer.errors.ParameterError
        The stored arrays are malformed (the message names the array).
    """
    get_category(session, category_id)
    query = (
        select(
            Segmentation.mesh_id, Segmentation.candidates, Segmentation.eta_r, Segmentation.sigma_d
        )
        .join(Mesh, Mesh.id == Segmentation.mesh_id)
        .where(Mesh.category_id == category_id, Segmentation.candidates.is_not(None))
        .order_by(Mesh.id)
    )
    if exclude_mesh_id is not None:
        query = query.where(Mesh.id != exclude_mesh_id)
    rows = session.execute(query).all()
    if not rows:
        raise ReferenceNotFoundError(category_id, exclude_mesh_id)
    if any(r.eta_r is None for r in rows):
        bad = [r.mesh_id for r in rows if r.eta_r is None]
        raise ReferenceMismatchError(
            f"category {category_id}: segmentations of meshes {bad} have candidates but no eta_r"
        )
    eta_r = float(rows[0].eta_r)
    sigma_d = float("nan") if rows[0].sigma_d is None else float(rows[0].sigma_d)
    for r in rows[1:]:
        sigma = float("nan") if r.sigma_d is None else float(r.sigma_d)
        if not (_same_value(float(r.eta_r), eta_r) and _same_value(sigma, sigma_d)):
            raise ReferenceMismatchError(
                f"category {category_id}: mesh {r.mesh_id}'s segmentation has eta_r={r.eta_r!r}, "
                f"sigma_d={r.sigma_d!r}, mesh {rows[0].mesh_id}'s eta_r={eta_r!r}, "
                f"sigma_d={sigma_d!r}; run the segment_category job again"
            )
    reference = CategoryReference.from_mesh_arrays(
        [r.candidates for r in rows], eta_r=eta_r, sigma_d=sigma_d
    )
    return reference, [int(r.mesh_id) for r in rows]
