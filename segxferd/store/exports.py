"""Exports of a category's grasps: JSON Lines, ACRONYM-style HDF5, GLB and GraspNet rows.

:func:`load_export` reads everything an export needs in one session (bounded by
``max_grasps``); the writers then work on that snapshot without the database:

- ``jsonl``: :func:`iter_jsonl`, one JSON object per line — a ``header`` (units, pose
  convention, category with its params, gripper, counts), one ``mesh`` per mesh (the
  uploaded file, base64), the ``cluster_label`` rows, one ``grasp`` per grasp (every
  column, its pose, its labels, the transfer that made it) and one
  ``failed_transfer`` per failed attempt. :mod:`segxferd.store.imports` re-creates a
  category from it.
- ``acronym``: a zip of ``grasps/<mesh>.h5`` (ACRONYM's key names, see
  :func:`write_acronym_h5`) beside the mesh files they name (``meshes/...``);
- ``glb``: a zip of ``glb/<mesh>.glb``, the mesh coloured by cluster plus gripper
  glyphs of its best :data:`MAX_GLYPHS` grasps (:func:`glb_scene`);
- ``graspnet``: a zip of ``graspnet/<mesh>.npy``, ``(n, 17) float64`` rows in
  graspnetAPI's layout (:func:`graspnet_rows`).

Every zip holds a ``manifest.json`` with the units, the pose convention and one entry
per mesh file; the HDF5 files carry the same as attributes, the GLB files in the glTF
``extras``. Every pose is :func:`segxfer.grasp.grasp_poses` of the stored center and
axis (:data:`segxfer.grasp.POSE_CONVENTION`), in metres on the mesh's scaled
coordinates (:func:`segxferd.store.repo.mesh_geometry`).
"""

from __future__ import annotations

import base64
import io
import json
import logging
import re
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from sqlalchemy import func, select
from sqlalchemy.orm import Session, aliased, undefer

from segxfer import __version__
from segxfer.grasp import POSE_CONVENTION, GripperSpec, contact_points, grasp_poses
from segxferd.errors import ExportTooLargeError
from segxferd.store.models import (
    Cluster,
    Grasp,
    GraspKind,
    Label,
    Mesh,
    Segment,
    Segmentation,
    Transfer,
)
from segxferd.store.params import category_params
from segxferd.store.queries import transfer_dict
from segxferd.store.repo import get_category
from segxferd.store.segmentations import segment_clusters

__all__ = [
    "FORMAT_VERSION",
    "GRASPNET_COLUMNS",
    "GRASPNET_FRAME",
    "GRASPNET_HEIGHT",
    "JSONL_FORMAT",
    "MAX_GLYPHS",
    "MEDIA",
    "CategoryExport",
    "ExportFormat",
    "MeshExport",
    "count_category_grasps",
    "glb_scene",
    "graspnet_rows",
    "iter_jsonl",
    "load_export",
    "write_acronym_h5",
    "write_export",
]

log = logging.getLogger(__name__)

#: Version of every export layout below (the JSONL header, the manifests, HDF5 attrs).
FORMAT_VERSION = 1
#: The ``format`` of a JSON Lines export's header record.
JSONL_FORMAT = "segxfer.category.jsonl"
#: Most gripper glyphs in one GLB (the mesh's best grasps by robustness).
MAX_GLYPHS = 50
#: graspnetAPI's ``height`` of a grasp (finger extent along its z axis), metres: its
#: default (``Grasp()`` is built with 0.02); the gripper description has no such length.
GRASPNET_HEIGHT = 0.02
#: The 17 columns of a graspnetAPI ``GraspGroup`` array, in order.
GRASPNET_COLUMNS = (
    ["score", "width", "height", "depth"]
    + [f"rotation_matrix[{i}][{j}]" for i in range(3) for j in range(3)]
    + ["translation[0]", "translation[1]", "translation[2]", "object_id"]
)
#: How the GraspNet rows relate to :data:`POSE_CONVENTION`.
GRASPNET_FRAME = (
    "graspnetAPI gripper frame: x = approach direction, y = the direction the fingers "
    "close along, z = x cross y; translation = the point between the fingers that the "
    "fingertips pass by `depth` along x. From a segxfer pose T (columns x_s, y_s, z_s = "
    "closing axis, z_s cross x_s, approach): rotation_matrix = [z_s, x_s, y_s] as "
    "columns, translation = the grasp center, depth = finger_depth / 2 (segxfer's "
    "pads span z_s in [-finger_depth/2, +finger_depth/2], fingertips at +finger_depth/2), "
    "width = the contact distance, height = 0.02 (graspnetAPI's default), score = "
    "robustness (-1 where not evaluated), object_id = the mesh's index in this manifest. "
    "rotation_matrix is stored row-major (R.reshape(9))."
)

_PALETTE = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [214, 39, 40],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [188, 189, 34],
        [23, 190, 207],
        [127, 127, 127],
    ],
    dtype=np.uint8,
)
_UNCLUSTERED = np.array([200, 200, 200], dtype=np.uint8)


class ExportFormat(StrEnum):
    """The export formats (``?format=`` of ``GET /v1/categories/{id}/export``)."""

    JSONL = "jsonl"
    ACRONYM = "acronym"
    GLB = "glb"
    GRASPNET = "graspnet"


#: What each format is answered as: (media type, file suffix).
MEDIA = {
    ExportFormat.JSONL: ("application/x-ndjson", ".jsonl"),
    ExportFormat.ACRONYM: ("application/zip", ".acronym.zip"),
    ExportFormat.GLB: ("application/zip", ".glb.zip"),
    ExportFormat.GRASPNET: ("application/zip", ".graspnet.zip"),
}


@dataclass(frozen=True)
class MeshExport:
    """One mesh of an export.

    ``vertices`` ``(n, 3) float64`` metres (file coordinates × ``scale``), ``faces``
    ``(m, 3) int64``, ``face_cluster`` ``(m,) int64`` the cluster index of each face's
    segment (-1: not segmented or not clustered); ``data`` the uploaded file.
    """

    id: int
    name: str
    sha256: str
    format: str
    scale: float
    units: str
    data: bytes
    vertices: np.ndarray
    faces: np.ndarray
    face_cluster: np.ndarray
    #: The cluster index of each segment, by segment index (None: not segmented).
    segment_clusters: list[int] | None = None

    @property
    def stem(self) -> str:
        """A file name for this mesh's files: ``<id>_<name>`` without unsafe characters."""
        name = re.sub(r"[^A-Za-z0-9._-]+", "_", self.name).strip("._") or "mesh"
        return f"{self.id}_{name[:80]}"

    @property
    def file_name(self) -> str:
        """The uploaded file's name in an export (``stem`` plus its format's suffix)."""
        suffix = f".{self.format}"
        return self.stem if self.stem.lower().endswith(suffix) else self.stem + suffix


@dataclass(frozen=True)
class CategoryExport:
    """A snapshot of a category for the writers.

    ``grasps``: one dict per grasp in id order (the JSONL record without ``record``);
    the arrays below are the same grasps: ``centers``/``axes`` ``(g, 3) float64``,
    ``widths``/``robustness``/``confidence`` ``(g,) float64`` (NaN for NULL),
    ``mesh_ids`` ``(g,) int64``. ``failed_transfers``: transfer dicts with
    ``reason`` set; ``cluster_labels``: ``{"id", "cluster_index", "name"}``.
    """

    category: dict[str, Any]
    gripper: GripperSpec
    meshes: list[MeshExport]
    grasps: list[dict[str, Any]]
    failed_transfers: list[dict[str, Any]]
    cluster_labels: list[dict[str, Any]]
    centers: np.ndarray = field(repr=False)
    axes: np.ndarray = field(repr=False)
    widths: np.ndarray = field(repr=False)
    robustness: np.ndarray = field(repr=False)
    confidence: np.ndarray = field(repr=False)
    mesh_ids: np.ndarray = field(repr=False)

    def header(self) -> dict[str, Any]:
        """What every export states about itself: format version, units, convention."""
        return {
            "version": FORMAT_VERSION,
            "units": "m",
            "pose_convention": POSE_CONVENTION,
            "frame": "each mesh's own frame: its file's coordinates times its scale, metres",
            "category": self.category,
            "gripper": self.gripper.to_dict(),
            "exported_by": f"segxfer {__version__}",
            "exported_at": datetime.now(UTC).isoformat(),
        }


def count_category_grasps(session: Session, category_id: int) -> int:
    """The number of grasps on a category's meshes (what the export bound counts)."""
    mesh_ids = select(Mesh.id).where(Mesh.category_id == category_id)
    return int(session.scalar(select(func.count(Grasp.id)).where(Grasp.mesh_id.in_(mesh_ids))))


def _nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def _face_clusters(session: Session, per_segment: dict[int, list[int]]) -> dict[int, np.ndarray]:
    """``mesh id -> (m,) int64`` cluster index per face (-1 where none), from each
    segmented mesh's cluster index per segment (``per_segment``) and its face labels."""
    labels = dict(
        session.execute(
            select(Segmentation.mesh_id, Segmentation.labels).where(
                Segmentation.mesh_id.in_(list(per_segment))
            )
        ).all()
    )
    out: dict[int, np.ndarray] = {}
    for mesh_id, clusters in per_segment.items():
        face_labels = np.asarray(labels[mesh_id], dtype=np.int64)
        lut = np.full(max(int(face_labels.max(initial=-1)) + 1, len(clusters)), -1)
        lut[: len(clusters)] = clusters
        out[mesh_id] = lut[face_labels]
    return out


def load_export(session: Session, category_id: int, max_grasps: int) -> CategoryExport:
    """Read a category for export: meshes (file, geometry, face clusters), every grasp
    with its labels and the transfer that made it, failed transfers, cluster labels.

    Raises
    ------
    CategoryNotFoundError
        No such category.
    ExportTooLargeError
        More than ``max_grasps`` grasps (``SEGXFER_MAX_EXPORT_GRASPS``).
    """
    category = get_category(session, category_id)
    n = count_category_grasps(session, category_id)
    if n > max_grasps:
        raise ExportTooLargeError(category_id, n, max_grasps)
    params = category_params(category.params)
    mesh_rows = list(
        session.scalars(
            select(Mesh)
            .where(Mesh.category_id == category_id)
            .options(undefer(Mesh.data), undefer(Mesh.vertices), undefer(Mesh.faces))
            .order_by(Mesh.id)
        )
    )
    per_segment = segment_clusters(session, [m.id for m in mesh_rows])
    clusters = _face_clusters(session, per_segment)
    meshes = [
        MeshExport(
            id=m.id,
            name=m.name,
            sha256=m.sha256,
            format=m.format,
            scale=float(m.scale),
            units=m.units,
            data=bytes(m.data),
            vertices=np.asarray(m.vertices, dtype=np.float64) * float(m.scale),
            faces=np.asarray(m.faces, dtype=np.int64),
            face_cluster=clusters.get(m.id, np.full(len(m.faces), -1, dtype=np.int64)),
            segment_clusters=per_segment.get(m.id),
        )
        for m in mesh_rows
    ]
    mesh_ids = [m.id for m in meshes]
    segment = aliased(Segment)
    rows = session.execute(
        select(Grasp, segment.index, Cluster.index)
        .outerjoin(segment, segment.id == Grasp.segment_id)
        .outerjoin(Cluster, Cluster.id == segment.cluster_id)
        .where(Grasp.mesh_id.in_(mesh_ids))
        .order_by(Grasp.id)
    ).all()
    grasp_ids = [g.id for g, _, _ in rows]

    segment_index = dict(
        session.execute(
            select(Segment.id, Segment.index)
            .join(Segmentation, Segmentation.id == Segment.segmentation_id)
            .where(Segmentation.mesh_id.in_(mesh_ids))
        ).all()
    )
    made_by: dict[int, dict[str, Any]] = {}
    failed: list[dict[str, Any]] = []
    for t in session.scalars(
        select(Transfer).where(Transfer.target_mesh_id.in_(mesh_ids)).order_by(Transfer.id)
    ):
        d = transfer_dict(t)
        d["source_segment_index"] = segment_index.get(t.source_segment_id)
        d["target_segment_index"] = segment_index.get(t.target_segment_id)
        d["created_at"] = t.created_at.isoformat()
        if t.result_grasp_id is None:
            failed.append(d)
        else:
            made_by[t.result_grasp_id] = d

    labels: dict[int, list[dict[str, Any]]] = {i: [] for i in grasp_ids}
    for label in session.scalars(
        select(Label)
        .join(Grasp, Grasp.id == Label.grasp_id)
        .where(Grasp.mesh_id.in_(mesh_ids))
        .order_by(Label.id)
    ):
        labels[label.grasp_id].append(
            {
                "id": label.id,
                "name": label.name,
                "kind": label.kind.value,
                "direct": label.origin_label_id is None,
                "origin_label_id": label.origin_label_id,
            }
        )
    cluster_labels = [
        {"id": label.id, "cluster_index": index, "name": label.name}
        for label, index in session.execute(
            select(Label, Cluster.index)
            .join(Cluster, Cluster.id == Label.cluster_id)
            .where(Cluster.category_id == category_id)
            .order_by(Label.id)
        )
    ]

    g = len(rows)
    centers = np.array([r[0].center for r in rows], dtype=np.float64).reshape(g, 3)
    axes = np.array([r[0].axis for r in rows], dtype=np.float64).reshape(g, 3)
    widths = np.array([r[0].width for r in rows], dtype=np.float64)
    poses = grasp_poses(centers, axes) if g else np.zeros((0, 4, 4))
    points = contact_points(centers, axes, widths) if g else np.zeros((0, 2, 3))
    grasps = []
    for k, (row, seg_index, cluster_index) in enumerate(rows):
        bary = np.asarray(row.barycentrics, dtype=np.float64).reshape(2, 3)
        grasps.append(
            {
                "id": row.id,
                "mesh_id": row.mesh_id,
                "kind": GraspKind(row.kind).value,
                "parent_id": row.parent_id,
                "root_id": row.root_id,
                "segment_id": row.segment_id,
                "segment_index": seg_index,
                "cluster_index": cluster_index,
                "contacts": [
                    {
                        "face": int(face),
                        "barycentric": bary[j].tolist(),
                        "point": points[k, j].tolist(),
                    }
                    for j, face in enumerate((row.c1_face, row.c2_face))
                ],
                "center": centers[k].tolist(),
                "axis": axes[k].tolist(),
                "width": float(row.width),
                "pose": poses[k].tolist(),
                "robustness": row.robustness,
                "confidence": row.confidence,
                "labels": labels[row.id],
                "transfer": made_by.get(row.id),
                "job_id": row.job_id,
                "created_at": row.created_at.isoformat(),
            }
        )
    return CategoryExport(
        category={
            "id": category.id,
            "name": category.name,
            "params": dict(category.params or {}),
            "status": category.status.value,
        },
        gripper=params.gripper,
        meshes=meshes,
        grasps=grasps,
        failed_transfers=failed,
        cluster_labels=cluster_labels,
        centers=centers,
        axes=axes,
        widths=widths,
        robustness=np.array([_nan(r[0].robustness) for r in rows], dtype=np.float64),
        confidence=np.array([_nan(r[0].confidence) for r in rows], dtype=np.float64),
        mesh_ids=np.array([r[0].mesh_id for r in rows], dtype=np.int64),
    )


# --------------------------------------------------------------------------- JSON Lines


def _line(record: dict[str, Any]) -> bytes:
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode() + b"\n"


def iter_jsonl(export: CategoryExport) -> Iterator[bytes]:
    """The JSON Lines export, one ``bytes`` line (``\\n``-terminated) per record.

    Order: ``header``, every ``mesh``, every ``cluster_label``, every ``grasp`` (id
    order, so a grasp's parent comes before it), every ``failed_transfer``. Each record
    has a ``record`` member naming its type; NULL columns are ``null``.
    """
    yield _line(
        {
            "record": "header",
            "format": JSONL_FORMAT,
            **export.header(),
            "counts": {
                "meshes": len(export.meshes),
                "grasps": len(export.grasps),
                "failed_transfers": len(export.failed_transfers),
                "cluster_labels": len(export.cluster_labels),
            },
        }
    )
    for m in export.meshes:
        yield _line(
            {
                "record": "mesh",
                "id": m.id,
                "name": m.name,
                "sha256": m.sha256,
                "format": m.format,
                "scale": m.scale,
                "units": m.units,
                "n_vertices": len(m.vertices),
                "n_faces": len(m.faces),
                "segment_clusters": m.segment_clusters,
                "data_base64": base64.b64encode(m.data).decode(),
            }
        )
    for label in export.cluster_labels:
        yield _line({"record": "cluster_label", **label})
    for grasp in export.grasps:
        yield _line({"record": "grasp", **grasp})
    for t in export.failed_transfers:
        yield _line({"record": "failed_transfer", **t})


# --------------------------------------------------------------------------- per mesh


def _mesh_slices(export: CategoryExport) -> Iterator[tuple[int, MeshExport, np.ndarray]]:
    """``(object index, mesh, indices of its grasps)`` per mesh, in id order."""
    for k, mesh in enumerate(export.meshes):
        yield k, mesh, np.flatnonzero(export.mesh_ids == mesh.id)


def write_acronym_h5(
    target: Any, export: CategoryExport, mesh: MeshExport, idx: np.ndarray, mesh_file: str
) -> None:
    """One mesh's grasps as an ACRONYM-style HDF5 file (``target``: a path or file object).

    ACRONYM's keys: ``grasps/transforms`` ``(n, 4, 4) float64`` (the poses of
    :data:`POSE_CONVENTION`, metres), ``object/file`` (``mesh_file``, relative to the
    export's root), ``object/scale`` (metres per file unit: ACRONYM's loaders scale
    the file by it, giving the coordinates the transforms are in), ``gripper/type``.
    The quality is ``grasps/qualities/segxfer/robustness`` ``(n,) float64`` (NaN: not
    evaluated) beside ``.../confidence`` (NaN for originals): there is no FleX
    simulation result, so ``grasps/qualities/flex/...`` is absent. ``grasps/segxfer/``
    holds ``id``, ``kind``, ``parent_id``/``root_id`` (-1 for none), ``width`` and
    ``contacts`` ``(n, 2, 3)``; ``gripper/`` the opening range and finger depth. Root
    attributes: ``units``, ``pose_convention``, ``format``, ``version``.
    """
    import h5py

    grasps = [export.grasps[i] for i in idx]
    str_dtype = h5py.string_dtype()
    with h5py.File(target, "w") as f:
        f.attrs["format"] = "segxfer ACRONYM-style grasps"
        f.attrs["version"] = FORMAT_VERSION
        f.attrs["units"] = "m"
        f.attrs["pose_convention"] = POSE_CONVENTION
        f.attrs["tcp_offset"] = 0.0
        f.attrs["tcp_note"] = (
            "the transforms' origin is the grasp center (between the contacts); ACRONYM's "
            "own franka_panda transforms put it at the hand's base, behind the fingertips"
        )
        obj = f.create_group("object")
        obj.create_dataset("file", data=mesh_file, dtype=str_dtype)
        obj.create_dataset("scale", data=mesh.scale)
        obj.create_dataset("name", data=mesh.name, dtype=str_dtype)
        obj.create_dataset("sha256", data=mesh.sha256, dtype=str_dtype)
        g = f.create_group("grasps")
        poses = (
            grasp_poses(export.centers[idx], export.axes[idx]) if len(idx) else np.zeros((0, 4, 4))
        )
        g.create_dataset("transforms", data=poses)
        q = g.create_group("qualities/segxfer")
        rob = q.create_dataset("robustness", data=export.robustness[idx])
        rob.attrs["description"] = (
            "probability in [0, 1] that the grasp holds under pose noise "
            "(segxfer.robustness); NaN: not evaluated"
        )
        conf = q.create_dataset("confidence", data=export.confidence[idx])
        conf.attrs["description"] = (
            "predicted probability that a transferred grasp works (segxfer.confidence); "
            "NaN for original grasps"
        )
        s = g.create_group("segxfer")
        s.create_dataset("id", data=np.array([x["id"] for x in grasps], dtype=np.int64))
        s.create_dataset("kind", data=[x["kind"] for x in grasps], dtype=str_dtype)
        for key in ("parent_id", "root_id"):
            values = [-1 if x[key] is None else x[key] for x in grasps]
            s.create_dataset(key, data=np.array(values, dtype=np.int64))
        s.create_dataset("width", data=export.widths[idx])
        s.create_dataset(
            "contacts",
            data=contact_points(export.centers[idx], export.axes[idx], export.widths[idx])
            if len(idx)
            else np.zeros((0, 2, 3)),
        )
        grip = f.create_group("gripper")
        grip.create_dataset("type", data=export.gripper.name, dtype=str_dtype)
        for key in ("max_opening", "min_opening", "finger_depth"):
            grip.create_dataset(key, data=getattr(export.gripper, key))


def graspnet_rows(
    centers: np.ndarray,
    axes: np.ndarray,
    widths: np.ndarray,
    scores: np.ndarray,
    object_id: int,
    finger_depth: float,
) -> np.ndarray:
    """graspnetAPI ``GraspGroup`` rows of grasps (see :data:`GRASPNET_FRAME`).

    ``centers``/``axes`` ``(n, 3) float64`` (metres, unit axes), ``widths`` and
    ``scores`` ``(n,) float64`` (NaN scores become -1); returns ``(n, 17) float64``:
    ``score, width, height, depth, R (9, row-major), t (3), object_id``.
    """
    n = len(centers)
    out = np.zeros((n, 17), dtype=np.float64)
    if n == 0:
        return out
    T = grasp_poses(centers, axes)
    R = np.stack([T[:, :3, 2], T[:, :3, 0], T[:, :3, 1]], axis=2)  # columns z_s, x_s, y_s
    out[:, 0] = np.where(np.isnan(scores), -1.0, scores)
    out[:, 1] = widths
    out[:, 2] = GRASPNET_HEIGHT
    out[:, 3] = finger_depth / 2.0
    out[:, 4:13] = R.reshape(n, 9)
    out[:, 13:16] = T[:, :3, 3]
    out[:, 16] = object_id
    return out


def _glyph(width: float, finger_depth: float, color: np.ndarray) -> trimesh.Trimesh:
    """A gripper glyph in the pose frame: two finger pads at ``x = ±width/2`` spanning
    the pads' ``z``, and a bar joining them behind the pads (at ``z = -finger_depth/2``)."""
    t = 0.002
    pad = (t, t, finger_depth)
    parts = []
    for sign in (-1.0, 1.0):
        box = trimesh.creation.box(extents=pad)
        box.apply_translation([sign * (width / 2 + t / 2), 0.0, 0.0])
        parts.append(box)
    bar = trimesh.creation.box(extents=(width + 2 * t, t, t))
    bar.apply_translation([0.0, 0.0, -finger_depth / 2 - t / 2])
    parts.append(bar)
    glyph = trimesh.util.concatenate(parts)
    glyph.visual.face_colors = np.tile(color, (len(glyph.faces), 1))
    return glyph


def glb_scene(export: CategoryExport, mesh: MeshExport, idx: np.ndarray) -> trimesh.Scene:
    """A scene of one mesh, faces coloured by cluster (grey: none), plus one gripper
    glyph node per grasp for its best :data:`MAX_GLYPHS` grasps by robustness
    (unevaluated last), coloured red (0) to green (1); ``metadata`` carries the units,
    the pose convention and each glyph's grasp id (glTF ``extras``)."""
    scene = trimesh.Scene()
    # glTF colours vertices, not faces: unshared vertices keep each face's colour crisp.
    body = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    body.unmerge_vertices()
    colors = np.where(
        (mesh.face_cluster >= 0)[:, None],
        _PALETTE[np.maximum(mesh.face_cluster, 0) % len(_PALETTE)],
        _UNCLUSTERED,
    )
    body.visual.face_colors = np.hstack([colors, np.full((len(colors), 1), 255, np.uint8)])
    scene.add_geometry(body, node_name="mesh", geom_name="mesh")
    rob = export.robustness[idx]
    order = idx[np.lexsort((-idx, -np.nan_to_num(rob, nan=-1.0)))]  # best, then newest
    best = order[:MAX_GLYPHS]
    poses = grasp_poses(export.centers[best], export.axes[best]) if len(best) else []
    for i, pose in zip(best, poses, strict=True):
        r = export.robustness[i]
        color = (
            np.array([150, 150, 150, 255], np.uint8)
            if np.isnan(r)
            else np.array([255 * (1 - r), 255 * r, 0, 255], dtype=np.uint8)
        )
        grasp_id = export.grasps[i]["id"]
        scene.add_geometry(
            _glyph(float(export.widths[i]), export.gripper.finger_depth, color),
            node_name=f"grasp_{grasp_id}",
            geom_name=f"grasp_{grasp_id}",
            transform=pose,
        )
    scene.metadata.update(
        {
            "segxfer": {
                "version": FORMAT_VERSION,
                "units": "m",
                "pose_convention": POSE_CONVENTION,
                "mesh": {"id": mesh.id, "name": mesh.name, "sha256": mesh.sha256},
                "glyphs": f"best {len(best)} of {len(idx)} grasps by robustness "
                f"(at most {MAX_GLYPHS}); node grasp_<id> is grasp <id>, posed by its 4x4",
                "colors": "mesh faces by cluster index (grey: none); glyphs red (robustness "
                "0) to green (1), grey not evaluated",
            }
        }
    )
    return scene


def _manifest(export: CategoryExport, fmt: ExportFormat, files: list[dict[str, Any]]) -> bytes:
    manifest = {"format": f"segxfer.category.{fmt.value}", **export.header(), "files": files}
    if fmt == ExportFormat.GRASPNET:
        manifest["columns"] = GRASPNET_COLUMNS
        manifest["graspnet_frame"] = GRASPNET_FRAME
    if fmt == ExportFormat.GLB:
        manifest["max_glyphs"] = MAX_GLYPHS
    return json.dumps(manifest, indent=2, allow_nan=False).encode()


def write_export(export: CategoryExport, fmt: ExportFormat | str, path: Path) -> None:
    """Write an export to ``path``: the JSON Lines file, or a zip for the per-mesh
    formats (``manifest.json`` plus one file per mesh; see the module notes)."""
    fmt = ExportFormat(fmt)
    path = Path(path)
    if fmt == ExportFormat.JSONL:
        with path.open("wb") as f:
            for line in iter_jsonl(export):
                f.write(line)
        return
    files: list[dict[str, Any]] = []
    category = re.sub(r"[^A-Za-z0-9._-]+", "_", export.category["name"]) or "category"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for k, mesh, idx in _mesh_slices(export):
            entry: dict[str, Any] = {
                "object_id": k,
                "mesh_id": mesh.id,
                "name": mesh.name,
                "sha256": mesh.sha256,
                "scale": mesh.scale,
                "n_grasps": len(idx),
            }
            if fmt == ExportFormat.ACRONYM:
                mesh_file = f"meshes/{category}/{mesh.file_name}"
                z.writestr(mesh_file, mesh.data)
                buf = io.BytesIO()
                write_acronym_h5(buf, export, mesh, idx, mesh_file)
                entry["path"] = f"grasps/{mesh.stem}.h5"
                entry["object_file"] = mesh_file
                z.writestr(entry["path"], buf.getvalue())
            elif fmt == ExportFormat.GLB:
                entry["path"] = f"glb/{mesh.stem}.glb"
                entry["n_glyphs"] = min(len(idx), MAX_GLYPHS)
                z.writestr(entry["path"], glb_scene(export, mesh, idx).export(file_type="glb"))
            else:
                rows = graspnet_rows(
                    export.centers[idx],
                    export.axes[idx],
                    export.widths[idx],
                    export.robustness[idx],
                    k,
                    export.gripper.finger_depth,
                )
                buf = io.BytesIO()
                np.save(buf, rows, allow_pickle=False)
                entry["path"] = f"graspnet/{mesh.stem}.npy"
                entry["grasp_ids"] = [export.grasps[i]["id"] for i in idx]
                z.writestr(entry["path"], buf.getvalue())
            files.append(entry)
        z.writestr("manifest.json", _manifest(export, fmt, files))
    log.info(
        "category %d: exported %d grasps of %d meshes as %s",
        export.category["id"],
        len(export.grasps),
        len(export.meshes),
        fmt.value,
    )
