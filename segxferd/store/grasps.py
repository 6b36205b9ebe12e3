"""The write side for grasps: specs checked against their mesh, rows, transfer records.

A grasp arrives as a JSON-friendly *spec* (the API's request models produce exactly
these dicts), in one of three forms, all in metres on the mesh's
:func:`~segxferd.store.repo.mesh_geometry` coordinates:

- ``{"contacts": [{"face": 12, "barycentric": [b0, b1, b2]}, {...}]}`` — each contact
  on a face by its barycentric coordinates;
- ``{"contacts": [{"point": [x, y, z]}, {...}]}`` — each contact a point on the
  surface, within :func:`surface_tolerance` (the face is the closest one; add
  ``"face"`` to name it yourself);
- ``{"center": [x, y, z], "axis": [x, y, z]}`` — the jaws of the gripper closed along
  the unit ``axis`` through ``center`` (:meth:`segxfer.grasp.Grasp.from_center_axis`;
  an axis within :data:`SPEC_AXIS_RTOL` of unit length is normalised).

Contact forms may be mixed within one spec; a key whose value is None counts as
absent. Every error is a :class:`GraspInputError`
naming the grasp of a batch and the field, e.g. ``grasps[2].axis: not a unit vector
(norm 0.93)``; a batch is checked whole before anything is added.

The gripper a spec is checked with is the category's
(:func:`segxferd.store.params.category_params`).

Every function acts in the caller's transaction (flushes, never commits).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from numbers import Integral
from typing import Any

import numpy as np
import trimesh
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from segxfer.grasp import AXIS_ATOL, Contact, GraspError, GripperSpec
from segxfer.grasp import Grasp as LibraryGrasp
from segxfer.scale import UNITS, longest_side
from segxferd.errors import GraspInputError
from segxferd.store.models import Grasp, GraspKind, Mesh, Segment, Segmentation, Transfer
from segxferd.store.params import category_params
from segxferd.store.repo import mesh_geometry

__all__ = [
    "ADDABLE_KINDS",
    "TransferRecord",
    "add_grasps",
    "delete_job_grasps",
    "existing_transfer_keys",
    "grasp_from_spec",
    "grasp_row_to_library",
    "library_to_row_values",
    "mesh_segment_ids",
    "stored_transfers",
    "surface_tolerance",
    "write_transfers",
]

log = logging.getLogger(__name__)

#: Kinds :func:`add_grasps` accepts; ``transferred`` rows come from :func:`write_transfers`.
ADDABLE_KINDS = frozenset({GraspKind.HUMAN, GraspKind.IMPORTED, GraspKind.SAMPLED})

#: A spec's ``axis`` may be this far from unit length (it is then normalised): an axis
#: written with 4 decimals is off by up to ~2e-4, which the library's 1e-6 refuses.
SPEC_AXIS_RTOL = 1e-3
#: A contact point may be this far off the surface, as a fraction of the bbox diagonal …
SURFACE_RTOL = 1e-4
#: … or this many metres, whichever is larger.
SURFACE_ATOL = 1e-5

# --------------------------------------------------------------------------- specs


def surface_tolerance(vertices: np.ndarray) -> float:
    """How far (metres) a contact point may lie off the surface of ``(n, 3) float64`` vertices.

    ``max(SURFACE_RTOL * bbox diagonal, SURFACE_ATOL)``: 1e-4 of the diagonal, at
    least 0.01 mm.
    """
    diagonal = float(np.linalg.norm(np.ptp(vertices, axis=0))) if len(vertices) else 0.0
    return max(SURFACE_RTOL * diagonal, SURFACE_ATOL)


class _Surface:
    """A mesh's arrays plus the lazily built trimesh the spec checks need, and the
    mesh's ``scale`` and ``units`` (:class:`~segxferd.store.models.Mesh`) for the
    message of a grasp too wide for the gripper."""

    def __init__(
        self, vertices: np.ndarray, faces: np.ndarray, scale: float = 1.0, units: str = "m"
    ):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.tolerance = surface_tolerance(self.vertices)
        self.scale = float(scale)
        self.units = units
        self._mesh: trimesh.Trimesh | None = None

    def size_note(self) -> str:
        """The mesh's scaled size and where its scale came from, for a too-wide grasp:
        the 422 a file in the wrong units gives should say so."""
        longest = longest_side(self.vertices)
        if self.units == "m" and self.scale == 1.0:
            source = ": the file taken as metres; set the category's physical_size or units"
        elif self.units in UNITS:
            source = f": units {self.units!r}"
        elif self.units == "scale":
            source = ": the category's scale; or set its physical_size or units"
        elif self.units == "physical_size":
            source = ": physical_size"
        else:
            source = ""
        return f"the mesh is {longest:.3g} m long (scale {self.scale:g}{source})"

    @property
    def mesh(self) -> trimesh.Trimesh:
        if self._mesh is None:
            self._mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return self._mesh


def _vector3(name: str, value: Any) -> np.ndarray:
    if isinstance(value, (str, bytes, Mapping)):
        raise GraspInputError(name, f"must be 3 numbers, got {value!r}")
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise GraspInputError(name, f"must be 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise GraspInputError(name, f"must be 3 finite numbers, got {value!r}")
    return v


def _contact(name: str, spec: Any, surface: _Surface) -> Contact:
    if not isinstance(spec, Mapping):
        raise GraspInputError(name, f"must be an object, got {type(spec).__name__}")
    spec = {k: v for k, v in spec.items() if v is not None}
    keys = set(spec)
    unknown = sorted(keys - {"face", "barycentric", "point"})
    if unknown:
        raise GraspInputError(f"{name}.{unknown[0]}", "is not a contact field")
    n_faces = len(surface.faces)
    face = spec.get("face")
    if face is not None:
        if isinstance(face, bool) or not isinstance(face, Integral):
            raise GraspInputError(f"{name}.face", f"must be an integer, got {face!r}")
        if not 0 <= face < n_faces:
            raise GraspInputError(f"{name}.face", f"{face} is outside 0..{n_faces - 1}")
        face = int(face)
    if "barycentric" in spec:
        if "point" in spec:
            raise GraspInputError(name, "give either 'barycentric' (with 'face') or 'point'")
        if face is None:
            raise GraspInputError(f"{name}.face", "is required with 'barycentric'")
        bary = _vector3(f"{name}.barycentric", spec["barycentric"])
        point = bary @ surface.vertices[surface.faces[face]]
        try:
            return Contact(point=point, face=face, barycentric=bary)
        except GraspError as exc:
            raise GraspInputError(f"{name}.{exc.field}", exc.reason) from None
    if "point" not in spec:
        raise GraspInputError(name, "needs 'face' and 'barycentric', or 'point'")
    point = _vector3(f"{name}.point", spec["point"])
    if face is None:
        closest, distance, triangle = trimesh.proximity.closest_point(surface.mesh, point[None])
        face, closest, dist = int(triangle[0]), closest[0], float(distance[0])
    else:
        tri = surface.vertices[surface.faces[face]]
        closest = trimesh.triangles.closest_point(tri[None], point[None])[0]
        dist = float(np.linalg.norm(point - closest))
    if dist > surface.tolerance:
        what = "the surface" if "face" not in spec else f"face {face}"
        raise GraspInputError(
            f"{name}.point",
            f"{dist * 1e3:.3g} mm off {what} (tolerance {surface.tolerance * 1e3:.3g} mm)",
        )
    try:
        return Contact.on_face(surface.vertices, surface.faces, face, closest)
    except GraspError as exc:
        raise GraspInputError(f"{name}.{exc.field}", exc.reason) from None


def _reason(exc: GraspError, surface: _Surface) -> str:
    """The library's reason, with the mesh's scaled size when the object was too wide."""
    if exc.code == "too_wide":
        return f"{exc.reason}; {surface.size_note()}"
    return exc.reason


def _contacts_field(field_name: str) -> str:
    """A library field (``c1.point``) in spec terms (``contacts[0].point``)."""
    head, _, rest = field_name.partition(".")
    index = {"c1": "contacts[0]", "c2": "contacts[1]"}.get(head)
    if index is None:
        return field_name
    return f"{index}.{rest}" if rest else index


def _from_spec(spec: Any, surface: _Surface, gripper: GripperSpec) -> LibraryGrasp:
    if not isinstance(spec, Mapping):
        raise GraspInputError("grasp", f"must be an object, got {type(spec).__name__}")
    spec = {k: v for k, v in spec.items() if v is not None}  # None = absent (model dumps)
    keys = set(spec)
    if "contacts" in keys:
        unknown = sorted(keys - {"contacts"})
        if unknown:
            raise GraspInputError(unknown[0], "is not allowed with 'contacts'")
        contacts = spec["contacts"]
        if isinstance(contacts, (str, bytes, Mapping)) or not isinstance(contacts, Sequence):
            raise GraspInputError("contacts", "must be a list of two contacts")
        if len(contacts) != 2:
            raise GraspInputError("contacts", f"must hold two contacts, got {len(contacts)}")
        c1, c2 = (_contact(f"contacts[{k}]", c, surface) for k, c in enumerate(contacts))
        try:
            grasp = LibraryGrasp(c1, c2)
            grasp.validate(surface.vertices, surface.faces, gripper)
        except GraspError as exc:
            raise GraspInputError(_contacts_field(exc.field), _reason(exc, surface)) from None
        return grasp
    if keys >= {"center", "axis"}:
        unknown = sorted(keys - {"center", "axis"})
        if unknown:
            raise GraspInputError(unknown[0], "is not allowed with 'center' and 'axis'")
        center = _vector3("center", spec["center"])
        axis = _vector3("axis", spec["axis"])
        norm = float(np.linalg.norm(axis))
        if abs(norm - 1.0) > SPEC_AXIS_RTOL:
            raise GraspInputError("axis", f"not a unit vector (norm {norm:.6g})")
        if abs(norm - 1.0) > AXIS_ATOL:  # typed with a few decimals: meant as unit
            axis = axis / norm
        try:
            grasp = LibraryGrasp.from_center_axis(surface.mesh, center, axis, gripper)
            grasp.validate(surface.vertices, surface.faces, gripper)
        except GraspError as exc:
            raise GraspInputError(exc.field, _reason(exc, surface)) from None
        return grasp
    missing = "axis" if "center" in keys else "center" if "axis" in keys else None
    if missing is not None:
        raise GraspInputError(
            missing, "is required with " + ("'center'" if missing == "axis" else "'axis'")
        )
    raise GraspInputError("grasp", "needs 'contacts', or 'center' and 'axis'")


def grasp_from_spec(
    spec: Mapping[str, Any],
    vertices: np.ndarray,
    faces: np.ndarray,
    gripper: GripperSpec,
    scale: float = 1.0,
    units: str = "m",
) -> LibraryGrasp:
    """The :class:`segxfer.grasp.Grasp` a spec describes on a mesh (see the module notes).

    Parameters
    ----------
    spec : mapping
        One of the three forms of the module docstring.
    vertices : (n, 3) float64
        The mesh in metres (:func:`~segxferd.store.repo.mesh_geometry`).
    faces : (m, 3) int64
    gripper : GripperSpec
        Closes center/axis grasps; every grasp's width must fit its opening range.
    scale, units : float, str
        The mesh's ``scale`` and ``units``: a grasp too wide for the gripper is refused
        naming the longest side of the mesh's scaled bounding box and where its scale came from.

    Returns
    -------
    Grasp
        A grasp that passes :meth:`segxfer.grasp.Grasp.validate` with ``gripper``.

    Raises
    ------
    GraspInputError
        With ``index`` None and ``field`` naming the offending field: malformed
        values, a face out of range, barycentrics not summing to 1, a point more than
        :func:`surface_tolerance` off the surface, an axis that is not unit (within
        1e-6), jaws that close on nothing (``center``, ``c1``, ``c2``), a jaw that
        starts inside the object or a width outside the gripper's range (``c1``,
        ``c2``, ``width``, naming the max and, when too wide, the mesh's size).
    """
    return _from_spec(spec, _Surface(vertices, faces, scale, units), gripper)


# --------------------------------------------------------------------------- rows


def library_to_row_values(grasp: LibraryGrasp) -> dict[str, Any]:
    """The :class:`~segxferd.store.models.Grasp` column values of a library grasp.

    ``c1_face``/``c2_face`` int, ``barycentrics`` ``(2, 3) float64``, ``center`` and
    ``axis`` ``(3,) float64``, ``width`` float (metres).
    """
    return {
        "c1_face": int(grasp.c1.face),
        "c2_face": int(grasp.c2.face),
        "barycentrics": np.stack([grasp.c1.barycentric, grasp.c2.barycentric]).astype(np.float64),
        "center": np.asarray(grasp.center, dtype=np.float64).copy(),
        "axis": np.asarray(grasp.axis, dtype=np.float64).copy(),
        "width": float(grasp.width),
    }


def grasp_row_to_library(
    row: Grasp, vertices: np.ndarray | None = None, faces: np.ndarray | None = None
) -> LibraryGrasp:
    """The library grasp of a row.

    With the mesh's ``vertices (n, 3) float64`` (metres) and ``faces (m, 3) int64``,
    the contact points are the stored barycentrics re-applied to the faces (exact);
    without, they are ``center -+ width / 2 * axis`` from the row.
    """
    bary = np.asarray(row.barycentrics, dtype=np.float64).reshape(2, 3)
    face_ids = (int(row.c1_face), int(row.c2_face))
    if vertices is not None and faces is not None:
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        points = [bary[k] @ v[f[face_ids[k]]] for k in range(2)]
    else:
        center = np.asarray(row.center, dtype=np.float64)
        half = 0.5 * float(row.width) * np.asarray(row.axis, dtype=np.float64)
        points = [center - half, center + half]
    return LibraryGrasp(
        Contact(points[0], face_ids[0], bary[0]), Contact(points[1], face_ids[1], bary[1])
    )


def mesh_segment_ids(session: Session, mesh_id: int) -> tuple[np.ndarray, np.ndarray] | None:
    """``(labels (m,) int64, segment_ids (s,) int64)`` of a mesh's stored segmentation.

    ``segment_ids[j]`` is the row id of segment index ``j`` (-1 for an index with no
    row); None when the mesh is not segmented.
    """
    seg = session.scalars(select(Segmentation).where(Segmentation.mesh_id == mesh_id)).one_or_none()
    if seg is None:
        return None
    labels = np.asarray(seg.labels, dtype=np.int64)
    rows = session.execute(
        select(Segment.index, Segment.id).where(Segment.segmentation_id == seg.id)
    ).all()
    n = max([int(labels.max()) + 1 if len(labels) else 0, *[i + 1 for i, _ in rows]])
    ids = np.full(n, -1, dtype=np.int64)
    for index, segment_id in rows:
        ids[index] = segment_id
    return labels, ids


def _segment_of(grasp: LibraryGrasp, segments: tuple[np.ndarray, np.ndarray] | None) -> int | None:
    """The segment row of a grasp: that of ``c1``'s face (see :func:`add_grasps`)."""
    if segments is None:
        return None
    labels, ids = segments
    segment_id = int(ids[labels[grasp.c1.face]])
    return segment_id if segment_id >= 0 else None


def add_grasps(
    session: Session,
    mesh: Mesh,
    specs: Sequence[Mapping[str, Any]],
    kind: GraspKind | str,
    gripper: GripperSpec | None = None,
    job_id: int | None = None,
) -> list[Grasp]:
    """Check every spec against ``mesh``, then add them as original grasps and flush.

    All specs are checked first: on any error nothing is added. Each row gets
    ``segment_id`` from the mesh's stored segmentation — the segment of ``c1``'s face,
    which is the segment of both contacts when they agree; a grasp straddling a
    boundary belongs to ``c1``'s side, the rule :meth:`GraspTransferer.segment_of
    <segxfer.transfer.GraspTransferer.segment_of>` transfers it by — or NULL when the
    mesh is not segmented yet (the propagation assigns it later). ``robustness`` is
    NULL (the propagate job computes it); ``parent_id``/``root_id`` NULL.

    Parameters
    ----------
    session : Session
    mesh : Mesh
        The mesh the specs refer to (its vertices are loaded if deferred).
    specs : sequence of mapping
        See :func:`grasp_from_spec`.
    kind : GraspKind or str
        ``human``, ``imported`` or ``sampled``.
    gripper : GripperSpec, optional
        Default: the category's (:func:`~segxferd.store.params.category_params`).
    job_id : int, optional
        The job that creates them (sampled grasps), so a re-run can replace them.

    Returns
    -------
    list of Grasp rows
        In spec order, ids set.

    Raises
    ------
    GraspInputError
        The first invalid spec, with its ``index``.
    CategoryParamsError
        No ``gripper`` given and the category's is invalid.
    ValueError
        ``kind`` is ``transferred`` or unknown.
    """
    kind = GraspKind(kind)
    if kind not in ADDABLE_KINDS:
        raise ValueError(
            f"kind {kind.value!r} cannot be added directly (one of "
            f"{', '.join(sorted(k.value for k in ADDABLE_KINDS))})"
        )
    if isinstance(specs, (str, bytes, Mapping)) or not isinstance(specs, Sequence):
        raise TypeError(f"specs must be a sequence of mappings, got {type(specs).__name__}")
    if gripper is None:
        gripper = category_params(mesh.category.params).gripper
    vertices, faces = mesh_geometry(mesh)
    surface = _Surface(vertices, faces, mesh.scale, mesh.units)
    grasps = []
    for i, spec in enumerate(specs):
        try:
            grasps.append(_from_spec(spec, surface, gripper))
        except GraspInputError as exc:
            raise exc.at(i) from None
    segments = mesh_segment_ids(session, mesh.id)
    rows = [
        Grasp(
            mesh_id=mesh.id,
            segment_id=_segment_of(g, segments),
            kind=kind,
            robustness=None,
            job_id=job_id,
            **library_to_row_values(g),
        )
        for g in grasps
    ]
    session.add_all(rows)
    session.flush()
    log.info("mesh %d: added %d %s grasps", mesh.id, len(rows), kind.value)
    return rows


def delete_job_grasps(session: Session, job_id: int) -> int:
    """Delete the grasps a job created, with everything that depends on them.

    The schema cascades (``ON DELETE CASCADE``): their transfers (as source or as
    result), the grasps transferred from them (``parent_id``/``root_id``) with those
    grasps' own transfers, and their labels. Returns the number of grasps deleted
    (the job's own, not counting the cascade).
    """
    n = session.scalar(select(func.count()).select_from(Grasp).where(Grasp.job_id == job_id))
    if n:
        session.execute(
            delete(Grasp).where(Grasp.job_id == job_id),
            execution_options={"synchronize_session": False},
        )
        session.expire_all()
    return int(n or 0)


# --------------------------------------------------------------------------- transfers


@dataclass(frozen=True, eq=False)
class TransferRecord:
    """One attempted transfer to store: a ``transfers`` row and, on success, a grasp.

    Attributes
    ----------
    source_grasp_id, source_root_id : int
        The source grasp and the original of its lineage (the source itself when it
        is an original).
    target_mesh_id : int
    source_segment_id, target_segment_id : int or None
    method, contacts, path : str
    reason : str or None
        None on success (then ``grasp`` is set).
    transform : (4, 4) float64 or None
        None (or all NaN) when there was no alignment.
    lcp, rms : float or None
        NaN is stored as NULL.
    repaired : bool
    seconds : float
    grasp : segxfer.grasp.Grasp or None
        The transferred grasp on the target mesh.
    robustness : float or None
    fallback : str or None
        What served a mesh the source's cluster did not reach (``"full"``), else None.
    grasp_segment_id : int or None
        The segment the transferred grasp lies on when ``target_segment_id`` is None
        (a whole-mesh transfer): that of its first contact.
    confidence : float or None
        Of a success: :mod:`segxfer.confidence`'s score, stored on the grasp.
    """

    source_grasp_id: int
    source_root_id: int
    target_mesh_id: int
    source_segment_id: int | None
    target_segment_id: int | None
    method: str
    contacts: str
    reason: str | None
    transform: np.ndarray | None
    lcp: float | None
    rms: float | None
    path: str
    repaired: bool
    seconds: float
    grasp: LibraryGrasp | None = None
    robustness: float | None = None
    fallback: str | None = None
    grasp_segment_id: int | None = None
    confidence: float | None = None

    @property
    def key(self) -> tuple[int, int, int | None, str]:
        """The unique key of a ``transfers`` row."""
        return (self.source_grasp_id, self.target_mesh_id, self.target_segment_id, self.method)


def _finite_or_none(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def stored_transfers(
    session: Session, source_grasp_ids: Sequence[int]
) -> dict[tuple[int, int, int | None, str], bool]:
    """``{(source_grasp_id, target_mesh_id, target_segment_id, method): succeeded}`` of
    the stored transfers of these sources."""
    out: dict[tuple[int, int, int | None, str], bool] = {}
    ids = sorted(set(int(i) for i in source_grasp_ids))
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        out.update(
            ((int(a), int(b), None if c is None else int(c), str(d)), reason is None)
            for a, b, c, d, reason in session.execute(
                select(
                    Transfer.source_grasp_id,
                    Transfer.target_mesh_id,
                    Transfer.target_segment_id,
                    Transfer.method,
                    Transfer.reason,
                ).where(Transfer.source_grasp_id.in_(chunk))
            )
        )
    return out


def existing_transfer_keys(
    session: Session, source_grasp_ids: Sequence[int]
) -> set[tuple[int, int, int | None, str]]:
    """``(source_grasp_id, target_mesh_id, target_segment_id, method)`` already stored."""
    return set(stored_transfers(session, source_grasp_ids))


def write_transfers(
    session: Session, records: Sequence[TransferRecord]
) -> tuple[list[Transfer], list[Grasp]]:
    """Store transfer attempts: a ``transfers`` row each, a ``transferred`` grasp per success.

    Attempts whose key (source grasp, target mesh, target segment, method) is already
    stored are skipped, so a re-run adds nothing. Result grasps get ``parent_id`` =
    the source, ``root_id`` = the source's root, ``segment_id`` = the target segment,
    the record's ``robustness``. Flushes; returns the new transfers and grasps.
    """
    # Serialise concurrent writers of the same sources (Postgres); then re-check.
    source_ids = sorted({r.source_grasp_id for r in records})
    if source_ids and session.get_bind().dialect.name == "postgresql":
        session.execute(
            select(Grasp.id).where(Grasp.id.in_(source_ids)).order_by(Grasp.id).with_for_update()
        ).all()
    existing = existing_transfer_keys(session, source_ids)
    todo: list[TransferRecord] = []
    seen: set[tuple[int, int, int | None, str]] = set()
    for r in records:
        if r.key in existing or r.key in seen:
            continue
        if (r.reason is None) != (r.grasp is not None):
            raise ValueError(f"transfer record {r.key}: a success needs a grasp, a failure none")
        seen.add(r.key)
        todo.append(r)
    grasps: dict[int, Grasp] = {}
    for k, r in enumerate(todo):
        if r.grasp is not None:
            grasps[k] = Grasp(
                mesh_id=r.target_mesh_id,
                segment_id=(
                    r.target_segment_id if r.target_segment_id is not None else r.grasp_segment_id
                ),
                kind=GraspKind.TRANSFERRED,
                parent_id=r.source_grasp_id,
                root_id=r.source_root_id,
                robustness=_finite_or_none(r.robustness),
                confidence=_finite_or_none(r.confidence),
                **library_to_row_values(r.grasp),
            )
    session.add_all(grasps.values())
    session.flush()
    transfers = []
    for k, r in enumerate(todo):
        transform = None
        if r.transform is not None:
            t = np.asarray(r.transform, dtype=np.float64).reshape(4, 4)
            transform = t if np.all(np.isfinite(t)) else None
        transfers.append(
            Transfer(
                source_grasp_id=r.source_grasp_id,
                result_grasp_id=grasps[k].id if k in grasps else None,
                target_mesh_id=r.target_mesh_id,
                source_segment_id=r.source_segment_id,
                target_segment_id=r.target_segment_id,
                method=r.method,
                contacts=r.contacts,
                transform=transform,
                lcp=_finite_or_none(r.lcp),
                rms=_finite_or_none(r.rms),
                path=r.path,
                reason=r.reason,
                repaired=bool(r.repaired),
                fallback=r.fallback,
                seconds=_finite_or_none(r.seconds),
            )
        )
    session.add_all(transfers)
    session.flush()
    return transfers, list(grasps.values())
