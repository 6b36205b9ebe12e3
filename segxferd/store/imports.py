"""Imports: a category from its JSON Lines export, ACRONYM-style grasps onto a mesh.

- :func:`import_jsonl` re-creates a category from :func:`segxferd.store.exports.iter_jsonl`
  output in one transaction: the category (its name, or a new one, and its params), its
  meshes (the files in the export, checked against their sha256 and re-validated), every
  grasp with its kind, contacts, robustness and confidence, the lineage
  (``parent_id``/``root_id`` mapped to the new ids), every transfer (the one that made
  each transferred grasp, and the failed attempts) and the direct task labels, whose
  lineage copies are derived again (:func:`segxferd.store.labels.add_grasp_label`).
  Segment ids are not exported: the new meshes are segmented by the ``segment_category``
  job the import queues, so the transfers' segment ids are NULL. The affordance labels
  on clusters (``cluster_label`` records) travel in that job's payload with every mesh's
  exported segment clusters: when its segmentation reproduces them (the same files and
  parameters do) the job puts each label back on its cluster and gives the grasps their
  segments, so the labels reach them (``cluster_labels_pending``); otherwise, or from a
  file without the mesh records' ``segment_clusters``, they are counted as not restored
  (the job's ``cluster_labels_not_restored``, the import's ``cluster_labels_skipped``).
- :func:`import_acronym` adds the grasps of an ACRONYM-style HDF5 file to a mesh as kind
  ``imported``: each ``grasps/transforms`` pose closes the category's gripper on the
  mesh along its x axis (:meth:`segxfer.grasp.Grasp.from_pose`).

Every function acts in the caller's transaction (flushes, never commits); every error
is an :class:`~segxferd.errors.ImportFormatError` naming the line or key and the reason.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
import logging
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
import trimesh
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from segxfer.errors import MeshError
from segxfer.grasp import Grasp as LibraryGrasp
from segxfer.grasp import GraspError
from segxferd.errors import (
    CategoryExistsError,
    GraspInputError,
    ImportFormatError,
    InvalidMeshError,
    TooLargeError,
    TooManyFacesError,
)
from segxferd.store.exports import FORMAT_VERSION, JSONL_FORMAT
from segxferd.store.grasps import add_grasps, grasp_from_spec, library_to_row_values
from segxferd.store.jobs import (
    MAX_GRASP_IDS,
    ClusterLabelSpec,
    MeshClusters,
    PropagateGrasps,
    SegmentCategory,
    enqueue,
)
from segxferd.store.labels import add_grasp_label
from segxferd.store.meshfiles import ParsedMesh
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Grasp,
    GraspKind,
    Job,
    JobPriority,
    LabelKind,
    Mesh,
    Transfer,
)
from segxferd.store.params import category_params
from segxferd.store.repo import (
    add_mesh,
    add_parsed_mesh,
    create_category,
    get_mesh,
    mesh_geometry,
)
from segxferd.store.text import plain_text, text_problem
from segxferd.store.workflows import ensure_ready, jobs_for_new_meshes

__all__ = [
    "ACRONYM_PANDA_TCP",
    "AcronymImport",
    "CategoryImport",
    "import_acronym",
    "import_jsonl",
    "jsonl_mesh_files",
]

log = logging.getLogger(__name__)

#: Metres from the origin of an ACRONYM ``franka_panda`` grasp transform (the hand's
#: base) along its z axis to the point between the fingertips: the Franka Hand's TCP
#: offset. :func:`import_acronym` moves each transform there before closing the jaws,
#: unless the file says otherwise (segxfer's own exports carry ``tcp_offset = 0``).
ACRONYM_PANDA_TCP = 0.1034

#: The width of ``categories.name``.
MAX_CATEGORY_NAME = 200

_Finite = Annotated[float, Field(allow_inf_nan=False)]
_Vec3 = Annotated[list[_Finite], Field(min_length=3, max_length=3)]


class _Record(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class _Header(_Record):
    format: str
    version: int
    units: Literal["m"]
    category: dict[str, Any]


class _MeshRecord(_Record):
    id: int
    name: plain_text(255)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    format: plain_text(16)
    scale: _Finite = Field(gt=0)
    data_base64: str
    segment_clusters: list[Annotated[int, Field(ge=-1, le=10_000)]] | None = Field(
        default=None, max_length=10_000
    )


class _ClusterLabelRecord(_Record):
    cluster_index: int = Field(ge=0, le=10_000)
    name: plain_text(100)


class _Contact(_Record):
    face: int = Field(ge=0)
    barycentric: _Vec3


class _TransferRecord(_Record):
    source_grasp_id: int
    result_grasp_id: int | None = None
    target_mesh_id: int
    method: plain_text(16)
    contacts: plain_text(16)
    transform: list[list[_Finite]] | None = Field(default=None, max_length=4)
    lcp: _Finite | None = None
    rms: _Finite | None = None
    path: plain_text(16)
    reason: plain_text(32, min_length=0) | None = None
    repaired: bool = False
    fallback: plain_text(16, min_length=0) | None = None
    seconds: _Finite | None = None


class _LabelRecord(_Record):
    name: plain_text(1000, min_length=0)
    kind: LabelKind
    direct: bool


class _GraspRecord(_Record):
    id: int
    mesh_id: int
    kind: GraspKind
    parent_id: int | None = None
    root_id: int | None = None
    contacts: Annotated[list[_Contact], Field(min_length=2, max_length=2)]
    robustness: Annotated[float, Field(ge=0, le=1)] | None = None
    confidence: Annotated[float, Field(ge=0, le=1)] | None = None
    labels: list[_LabelRecord] = Field(default_factory=list, max_length=1000)
    transfer: _TransferRecord | None = None


_MODELS: dict[str, type[_Record]] = {
    "header": _Header,
    "mesh": _MeshRecord,
    "grasp": _GraspRecord,
    "failed_transfer": _TransferRecord,
    "cluster_label": _ClusterLabelRecord,
}


@dataclass
class CategoryImport:
    """What :func:`import_jsonl` created: the category, its meshes (export order), the
    number of grasps, transfers and direct labels; ``id_map`` old grasp id -> new;
    ``cluster_labels_skipped`` and ``transfers_merged`` (a transfer whose key, with the
    segment ids gone, repeats an earlier one's) are counts of what was not restored;
    ``jobs`` the queued segmentation."""

    category: Category
    meshes: list[Mesh]
    grasps: int = 0
    transfers: int = 0
    labels: int = 0
    cluster_labels_skipped: int = 0
    cluster_labels_pending: int = 0
    transfers_merged: int = 0
    id_map: dict[int, int] = field(default_factory=dict)
    jobs: list[Job] = field(default_factory=list)


def _parse(line_no: int, raw: bytes | str) -> tuple[str, Any] | None:
    try:
        text = raw.decode() if isinstance(raw, bytes) else raw
    except UnicodeDecodeError as exc:
        raise ImportFormatError(f"line {line_no}", f"not UTF-8 text: {exc.reason}") from None
    if not text.strip():
        return None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ImportFormatError(f"line {line_no}", f"not JSON: {exc}") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("record"), str):
        raise ImportFormatError(f"line {line_no}", "must be an object with a 'record' name")
    kind = data["record"]
    if kind not in _MODELS:
        raise ImportFormatError(f"line {line_no}.record", f"unknown record type {kind!r}")
    return kind, data


def _validate(line_no: int, kind: str, data: Any) -> Any:
    """A parsed record checked against its model."""
    try:
        return _MODELS[kind].model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ImportFormatError(f"line {line_no}.{where}", first["msg"]) from None


def _transfer_row(
    line_no: int,
    t: _TransferRecord,
    ids: dict[int, int],
    meshes: dict[int, Mesh],
    result_id: int | None,
) -> Transfer:
    if t.source_grasp_id not in ids:
        raise ImportFormatError(
            f"line {line_no}.transfer.source_grasp_id",
            f"grasp {t.source_grasp_id} is not among the grasps before it",
        )
    if t.target_mesh_id not in meshes:
        raise ImportFormatError(
            f"line {line_no}.transfer.target_mesh_id", f"mesh {t.target_mesh_id} is not exported"
        )
    if result_id is None and t.reason is None:
        raise ImportFormatError(f"line {line_no}.reason", "a failed transfer needs a reason")
    transform = None
    if t.transform is not None:
        transform = np.asarray(t.transform, dtype=np.float64)
        if transform.shape != (4, 4):
            raise ImportFormatError(
                f"line {line_no}.transfer.transform", f"must be 4x4, got {transform.shape}"
            )
    return Transfer(
        source_grasp_id=ids[t.source_grasp_id],
        result_grasp_id=result_id,
        target_mesh_id=meshes[t.target_mesh_id].id,
        method=t.method,
        contacts=t.contacts,
        transform=transform,
        lcp=t.lcp,
        rms=t.rms,
        path=t.path,
        reason=t.reason,
        repaired=t.repaired,
        fallback=t.fallback,
        seconds=t.seconds,
    )


def import_jsonl(
    session: Session,
    lines: Iterable[bytes | str],
    *,
    name: str | None = None,
    max_grasps: int,
    max_faces: int,
    max_file_bytes: int,
    parsed_meshes: Mapping[str, ParsedMesh] | None = None,
) -> CategoryImport:
    """Re-create a category from a JSON Lines export (see the module notes).

    Parameters
    ----------
    session : Session
    lines : iterable of bytes or str
        The file's lines; the first record must be the ``header``.
    name : str, optional
        The new category's name (default: the exported one's).
    max_grasps : int
        Most grasp records (``SEGXFER_MAX_IMPORT_GRASPS``).
    max_faces : int
        Most faces per mesh (``SEGXFER_MAX_FACES``).
    max_file_bytes : int
        Most bytes of one mesh file (``SEGXFER_MAX_FILE_BYTES``).
    parsed_meshes : mapping of str to ParsedMesh, optional
        Mesh files already parsed, by sha256 (:func:`jsonl_mesh_files`): stored without
        parsing them here; any other mesh record is parsed in this transaction.

    Raises
    ------
    ImportFormatError
        A line that is not a record of the format, a record out of order (a grasp
        before its mesh or its parent), a mesh whose bytes do not match its sha256,
        a grasp whose contacts do not fit its mesh, more than ``max_grasps`` grasps.
    CategoryExistsError, CategoryParamsError, InvalidMeshError, TooManyFacesError, TooLargeError
        The name is taken; the exported params are refused; a mesh file is invalid, has
        too many faces or too many bytes.
    """
    header: _Header | None = None
    result: CategoryImport | None = None
    meshes: dict[int, Mesh] = {}
    geometry: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    ids: dict[int, int] = {}
    labels: list[tuple[int, str]] = []
    cluster_labels: list[tuple[int, str]] = []
    mesh_records: list[tuple[Mesh, _MeshRecord]] = []
    transfer_keys: set[tuple[int, int, str]] = set()
    gripper = None
    line_no = 0

    def add_transfer(row: Transfer) -> None:
        key = (row.source_grasp_id, row.target_mesh_id, row.method)
        if key in transfer_keys:  # unique once the segment ids are gone
            result.transfers_merged += 1
            return
        transfer_keys.add(key)
        session.add(row)
        result.transfers += 1

    for line_no, raw in enumerate(lines, start=1):
        parsed = _parse(line_no, raw)
        if parsed is None:
            continue
        kind, data = parsed
        if header is None and kind != "header":
            raise ImportFormatError(f"line {line_no}", "the first record must be the header")
        rec = _validate(line_no, kind, data)
        if header is None:
            header = rec
            if (header.format, header.version) != (JSONL_FORMAT, FORMAT_VERSION):
                raise ImportFormatError(
                    "line 1.format",
                    f"{header.format!r} version {header.version}, expected {JSONL_FORMAT!r} "
                    f"version {FORMAT_VERSION}",
                )
            params = header.category.get("params") or {}
            if not isinstance(params, Mapping):
                raise ImportFormatError("line 1.category.params", "must be an object")
            params = dict(params)
            gripper = category_params(params).gripper
            new_name = (name or str(header.category.get("name") or "")).strip()
            if not 1 <= len(new_name) <= MAX_CATEGORY_NAME:
                raise ImportFormatError(
                    "line 1.category.name",
                    f"a category name is 1 to {MAX_CATEGORY_NAME} characters, got {len(new_name)}",
                )
            if text_problem(new_name) is not None:
                raise ImportFormatError("line 1.category.name", text_problem(new_name))
            try:
                with session.begin_nested():
                    category = create_category(session, new_name, params)
            except IntegrityError as exc:
                raise CategoryExistsError(new_name) from exc
            result = CategoryImport(category=category, meshes=[])
            continue
        if kind == "header":
            raise ImportFormatError(f"line {line_no}", "a second header")
        if kind == "mesh":
            data = _mesh_file_bytes(line_no, rec, max_file_bytes)
            ready = (parsed_meshes or {}).get(rec.sha256)
            try:
                if ready is not None:  # parsed by the caller, outside this transaction
                    mesh = add_parsed_mesh(
                        session, result.category, rec.name, data, rec.format, ready
                    )
                else:
                    mesh = add_mesh(session, result.category, rec.name, data, rec.format)
            except MeshError as exc:
                raise InvalidMeshError(f"line {line_no} ({rec.name}): {exc}") from exc
            if mesh.n_faces > max_faces:
                raise TooManyFacesError(
                    f"line {line_no} ({rec.name}): {mesh.n_faces} faces, over the limit of "
                    f"{max_faces} (SEGXFER_MAX_FACES)"
                )
            if rec.id in meshes:
                raise ImportFormatError(f"line {line_no}.id", f"mesh {rec.id} appears twice")
            meshes[rec.id] = mesh
            mesh_records.append((mesh, rec))
            geometry[rec.id] = mesh_geometry(mesh)
            result.meshes.append(mesh)
        elif kind == "cluster_label":
            cluster_labels.append((rec.cluster_index, rec.name))
        elif kind == "grasp":
            if len(ids) >= max_grasps:
                raise ImportFormatError(
                    f"line {line_no}",
                    f"more than {max_grasps} grasps (SEGXFER_MAX_IMPORT_GRASPS)",
                )
            row = _grasp_row(line_no, rec, meshes, geometry, ids, gripper)
            session.add(row)
            session.flush()
            ids[rec.id] = row.id
            if rec.transfer is not None:
                add_transfer(_transfer_row(line_no, rec.transfer, ids, meshes, row.id))
            labels += [
                (row.id, lab.name)
                for lab in rec.labels
                if lab.direct and lab.kind == LabelKind.TASK
            ]
        else:  # failed_transfer
            add_transfer(_transfer_row(line_no, rec, ids, meshes, None))
    if result is None:
        raise ImportFormatError("line 1", "the file is empty: no header record")
    session.flush()
    for grasp_id, label in labels:
        add_grasp_label(session, grasp_id, label)
    result.grasps = len(ids)
    result.labels = len(labels)
    result.id_map = ids
    result.jobs = _segmentation_jobs(session, result, mesh_records, cluster_labels)
    log.info(
        "imported category %d %r: %d meshes, %d grasps, %d transfers, %d labels "
        "(%d cluster labels and %d merged transfers not restored)",
        result.category.id,
        result.category.name,
        len(result.meshes),
        result.grasps,
        result.transfers,
        result.labels,
        result.cluster_labels_skipped,
        result.transfers_merged,
    )
    return result


def _segmentation_jobs(
    session: Session,
    result: CategoryImport,
    mesh_records: list[tuple[Mesh, _MeshRecord]],
    cluster_labels: list[tuple[int, str]],
) -> list[Job]:
    """The new category's ``segment_category`` job. With affordance labels in the file
    and every mesh's exported segment clusters, the job puts them back on their clusters
    if its segmentation reproduces the exported one (same segments in the same clusters;
    the same files and parameters give it); else they are counted as not restored."""
    if not cluster_labels:
        return jobs_for_new_meshes(session, result.category, result.meshes)
    if any(rec.segment_clusters is None for _, rec in mesh_records):
        result.cluster_labels_skipped = len(cluster_labels)
        return jobs_for_new_meshes(session, result.category, result.meshes)
    result.category.status = CategoryStatus.PENDING
    result.cluster_labels_pending = len(cluster_labels)
    payload = SegmentCategory(
        category_id=result.category.id,
        restore_labels=[ClusterLabelSpec(cluster_index=i, name=n) for i, n in cluster_labels],
        expected_clusters=[
            MeshClusters(mesh_id=mesh.id, clusters=list(rec.segment_clusters or []))
            for mesh, rec in mesh_records
        ],
    )
    return [enqueue(session, payload)]


def _mesh_file_bytes(line_no: int, rec: _MeshRecord, max_file_bytes: int) -> bytes:
    """The mesh record's file, decoded, its sha256 checked, within ``max_file_bytes``."""
    data = _mesh_bytes(line_no, rec)
    if len(data) > max_file_bytes:
        raise TooLargeError(
            f"line {line_no} ({rec.name}): {len(data)} bytes, over the limit of "
            f"{max_file_bytes} (SEGXFER_MAX_FILE_BYTES)"
        )
    return data


def jsonl_mesh_files(
    lines: Iterable[bytes | str], max_file_bytes: int
) -> list[tuple[str, bytes, str, str]]:
    """The well-formed mesh files of a JSON Lines export as ``(name, data, format,
    sha256)``, decoded and checked as :func:`import_jsonl` checks them, without a
    database: what a caller parses (in a process pool, outside any transaction) and
    passes to :func:`import_jsonl` as ``parsed_meshes``. A line that is not a valid mesh
    record is skipped here: the import refuses it in file order, naming it."""
    out = []
    for line_no, raw in enumerate(lines, start=1):
        if (b'"mesh"' if isinstance(raw, bytes) else '"mesh"') not in raw:
            continue  # not a mesh record
        try:
            parsed = _parse(line_no, raw)
            if parsed is None or parsed[0] != "mesh":
                continue
            rec = _validate(line_no, "mesh", parsed[1])
            data = _mesh_file_bytes(line_no, rec, max_file_bytes)
        except (ImportFormatError, TooLargeError):
            continue
        out.append((rec.name, data, rec.format, rec.sha256))
    return out


def _mesh_bytes(line_no: int, rec: _MeshRecord) -> bytes:
    try:
        data = base64.b64decode(rec.data_base64, validate=True)
    except (binascii.Error, ValueError):
        raise ImportFormatError(f"line {line_no}.data_base64", "is not base64") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != rec.sha256:
        raise ImportFormatError(
            f"line {line_no}.data_base64",
            f"the file's sha256 is {digest}, the record says {rec.sha256}",
        )
    return data


def _grasp_row(
    line_no: int,
    rec: _GraspRecord,
    meshes: dict[int, Mesh],
    geometry: dict[int, tuple[np.ndarray, np.ndarray]],
    ids: dict[int, int],
    gripper: Any,
) -> Grasp:
    if rec.mesh_id not in meshes:
        raise ImportFormatError(
            f"line {line_no}.mesh_id", f"mesh {rec.mesh_id} has no mesh record before it"
        )
    if rec.id in ids:
        raise ImportFormatError(f"line {line_no}.id", f"grasp {rec.id} appears twice")
    lineage: dict[str, int | None] = {}
    for key in ("parent_id", "root_id"):
        old = getattr(rec, key)
        if old is not None and old not in ids:
            raise ImportFormatError(
                f"line {line_no}.{key}", f"grasp {old} is not among the grasps before it"
            )
        lineage[key] = None if old is None else ids[old]
    if rec.kind == GraspKind.TRANSFERRED and None in lineage.values():
        raise ImportFormatError(f"line {line_no}.parent_id", "a transferred grasp needs a parent")
    vertices, faces = geometry[rec.mesh_id]
    spec = {"contacts": [c.model_dump() for c in rec.contacts]}
    try:
        grasp = grasp_from_spec(spec, vertices, faces, gripper)
    except GraspInputError as exc:
        raise ImportFormatError(f"line {line_no}.{exc.field}", exc.reason) from None
    return Grasp(
        mesh_id=meshes[rec.mesh_id].id,
        segment_id=None,
        kind=rec.kind,
        robustness=rec.robustness,
        confidence=rec.confidence,
        **lineage,
        **library_to_row_values(grasp),
    )


# --------------------------------------------------------------------------- ACRONYM


@dataclass
class AcronymImport:
    """What :func:`import_acronym` did: ``grasps`` the new rows; ``read`` transforms in
    the file, ``unsuccessful`` left out by ``grasps/qualities/flex/object_in_gripper``,
    ``skipped`` per reason field (``"center"``, ``"c1"``, ``"width"``...) the poses
    whose jaws did not close on the mesh; ``jobs`` the propagation, if asked for (one
    job per :data:`~segxferd.store.jobs.MAX_GRASP_IDS` grasps)."""

    grasps: list[Grasp]
    read: int
    unsuccessful: int
    skipped: dict[str, int]
    tcp_offset: float
    scale_factor: float
    jobs: list[Job] = field(default_factory=list)


def _dataset(f: Any, key: str) -> np.ndarray | None:
    if key not in f:
        return None
    try:
        return np.asarray(f[key][()])
    except (TypeError, AttributeError):
        raise ImportFormatError(key, "is not a dataset") from None


def import_acronym(
    session: Session,
    mesh_id: int,
    data: bytes,
    *,
    max_grasps: int,
    tcp_offset: float | None = None,
    successful_only: bool = True,
    propagate: bool = False,
) -> AcronymImport:
    """Add the grasps of an ACRONYM-style HDF5 file to a mesh as kind ``imported``.

    Each ``grasps/transforms`` pose ``T`` (ACRONYM: gripper frame to object frame,
    metres on the object file scaled by ``object/scale``, fingers closing along x,
    approach along z) is moved ``tcp_offset`` along its z axis to the point between
    the fingertips, rescaled to the stored mesh (``mesh.scale / object/scale``: the
    mesh must be the file ``object/file`` names), and the category's gripper closes
    on the mesh along its x axis (:meth:`segxfer.grasp.Grasp.from_pose`). Poses
    whose jaws meet no surface or exceed the opening are skipped and counted.

    Parameters
    ----------
    data : bytes
        The HDF5 file.
    max_grasps : int
        Most transforms in the file (``SEGXFER_MAX_IMPORT_GRASPS``).
    tcp_offset : float, optional
        Metres; default the file's ``tcp_offset`` attribute (0 in segxfer's exports),
        else :data:`ACRONYM_PANDA_TCP`.
    successful_only : bool
        Leave out grasps whose ``grasps/qualities/flex/object_in_gripper`` is 0, when
        the file has it (ACRONYM's simulated failures).
    propagate : bool
        Queue a ``propagate_grasps`` job for the new grasps (the category must be ready).

    Raises
    ------
    MeshNotFoundError, CategoryNotReadyError
    ImportFormatError
        Not an HDF5 file, ``grasps/transforms`` missing or not ``(n, 4, 4)`` finite,
        more than ``max_grasps``, a non-positive ``object/scale`` or ``tcp_offset``
        not finite.
    """
    import h5py

    mesh = get_mesh(session, mesh_id)
    if propagate:
        ensure_ready(mesh.category, f"propagating grasps imported onto mesh {mesh_id}")
    try:
        f = h5py.File(io.BytesIO(data), "r")
    except OSError as exc:
        raise ImportFormatError("file", f"not an HDF5 file ({exc})") from None
    with f:
        transforms = _dataset(f, "grasps/transforms")
        if transforms is None:
            raise ImportFormatError("grasps/transforms", "is missing")
        if transforms.ndim != 3 or transforms.shape[1:] != (4, 4):
            raise ImportFormatError(
                "grasps/transforms", f"must be (n, 4, 4), got {transforms.shape}"
            )
        n = len(transforms)
        if n > max_grasps:
            raise ImportFormatError(
                "grasps/transforms",
                f"{n} grasps, more than {max_grasps} (SEGXFER_MAX_IMPORT_GRASPS)",
            )
        transforms = transforms.astype(np.float64)
        if not np.all(np.isfinite(transforms)):
            raise ImportFormatError("grasps/transforms", "holds non-finite values")
        success = _dataset(f, "grasps/qualities/flex/object_in_gripper")
        if success is not None and success.shape != (n,):
            raise ImportFormatError(
                "grasps/qualities/flex/object_in_gripper", f"must have shape ({n},)"
            )
        scale = _dataset(f, "object/scale")
        file_offset = f.attrs.get("tcp_offset")
    acr_scale = 1.0 if scale is None else float(np.asarray(scale).reshape(-1)[0])
    if not (np.isfinite(acr_scale) and acr_scale > 0):
        raise ImportFormatError("object/scale", f"must be a positive number, got {acr_scale!r}")
    if tcp_offset is None:
        tcp_offset = ACRONYM_PANDA_TCP if file_offset is None else float(file_offset)
    if not np.isfinite(tcp_offset):
        raise ImportFormatError("tcp_offset", f"must be finite, got {tcp_offset!r}")
    factor = float(mesh.scale) / acr_scale
    keep = np.ones(n, dtype=bool)
    if successful_only and success is not None:
        keep = np.asarray(success).astype(np.float64) > 0
    gripper = category_params(mesh.category.params).gripper
    vertices, faces = mesh_geometry(mesh)
    body = trimesh.Trimesh(vertices, faces, process=False)
    specs: list[dict[str, Any]] = []
    skipped: Counter[str] = Counter()
    for T in transforms[keep]:
        pose = T.copy()
        pose[:3, 3] = (T[:3, 3] + tcp_offset * T[:3, 2]) * factor
        try:
            g = LibraryGrasp.from_pose(body, pose, gripper)
        except GraspError as exc:
            skipped[exc.field] += 1
            continue
        specs.append(
            {
                "contacts": [
                    {"face": int(c.face), "barycentric": c.barycentric.tolist()}
                    for c in (g.c1, g.c2)
                ]
            }
        )
    rows = add_grasps(session, mesh, specs, GraspKind.IMPORTED, gripper) if specs else []
    jobs = []
    if propagate:
        ids = [r.id for r in rows]
        jobs = [
            enqueue(
                session,
                PropagateGrasps(grasp_ids=ids[i : i + MAX_GRASP_IDS], category_id=mesh.category_id),
                priority=JobPriority.BULK,  # a whole file's grasps: nobody waits on each
            )
            for i in range(0, len(ids), MAX_GRASP_IDS)
        ]
    log.info(
        "mesh %d: imported %d of %d ACRONYM grasps (%d unsuccessful, skipped %s)",
        mesh_id,
        len(rows),
        n,
        int((~keep).sum()),
        dict(skipped),
    )
    return AcronymImport(
        grasps=rows,
        read=n,
        unsuccessful=int((~keep).sum()),
        skipped=dict(skipped),
        tcp_offset=float(tcp_offset),
        scale_factor=factor,
        jobs=jobs,
    )
