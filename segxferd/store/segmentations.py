"""Segmentations in the store: what the jobs read (segmented meshes with their
segments, clusters and descriptors) and the result writers of the segmentation jobs.

Readers return plain values (numpy arrays, dicts of ids); writers act in the caller's
transaction (they flush, never commit) and replace rather than add, so a job that is
delivered again writes the same rows.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, undefer

from segxfer.clustering import SegmentClusters
from segxfer.segmentation import CategorySegmentation, MeshSegmentation
from segxfer.selection import CategoryReference
from segxferd.errors import CategoryNotFoundError, NotSegmentedError
from segxferd.store.labels import add_cluster_label
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Cluster,
    ClusterModel,
    Grasp,
    GraspKind,
    Mesh,
    Segment,
    Segmentation,
    Transfer,
)
from segxferd.store.repo import get_mesh, mesh_geometry

__all__ = [
    "MeshData",
    "delete_transferred_grasps",
    "get_segmentation",
    "input_face_labels",
    "load_mesh_data",
    "replace_category_results",
    "restore_cluster_labels",
    "segment_clusters",
    "segment_id_map",
    "segment_rows",
    "segmented_mesh_ids",
    "segments_by_mesh",
    "stored_counts",
    "write_mesh_segmentation",
]

log = logging.getLogger(__name__)


#: Mesh rows :func:`load_mesh_data` reads at a time.
LOAD_BATCH = 64


@dataclass(eq=False)
class MeshData:
    """A segmented mesh: metres, labels, and per segment index its row and cluster ids."""

    vertices: np.ndarray  # (n, 3) float64, metres
    faces: np.ndarray  # (m, 3) int64
    labels: np.ndarray  # (m,) int64
    segment_ids: np.ndarray  # (s,) int64 row id per segment index (-1: none)
    cluster_ids: np.ndarray  # (s,) int64 cluster row id per segment index (-1: unclustered)
    descriptors: np.ndarray | None = None  # (s, d) float64 D2 descriptor per segment index
    _trimesh: trimesh.Trimesh | None = field(default=None, repr=False)

    @property
    def trimesh(self) -> trimesh.Trimesh:
        if self._trimesh is None:
            self._trimesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return self._trimesh


def segments_by_mesh(session: Session, category_id: int) -> dict[int, list[tuple[int, int, int]]]:
    """Per segmented mesh of the category: ``(segment index, segment id, cluster id or -1)``."""
    out: dict[int, list[tuple[int, int, int]]] = {}
    for mesh_id, index, segment_id, cluster_id in session.execute(
        select(Segmentation.mesh_id, Segment.index, Segment.id, Segment.cluster_id)
        .join(Segment, Segment.segmentation_id == Segmentation.id)
        .join(Mesh, Mesh.id == Segmentation.mesh_id)
        .where(Mesh.category_id == category_id)
    ):
        out.setdefault(int(mesh_id), []).append(
            (int(index), int(segment_id), -1 if cluster_id is None else int(cluster_id))
        )
    return out


def load_mesh_data(
    session: Session,
    mesh_ids: set[int],
    segments: Mapping[int, list[tuple[int, int, int]]],
) -> tuple[dict[int, MeshData], dict[int, tuple[np.ndarray, np.ndarray]]]:
    """The segmented meshes among ``mesh_ids`` (metres, labels, segment and cluster
    ids; ``segments`` from :func:`segments_by_mesh`) and every one's geometry.

    The mesh rows are read in batches of :data:`LOAD_BATCH` and each is dropped once
    its arrays are taken, so a category's rows (their stored bytes and the decoded
    arrays, twice the geometry) are never all held at once."""
    all_labels = dict(
        session.execute(
            select(Segmentation.mesh_id, Segmentation.labels).where(
                Segmentation.mesh_id.in_(mesh_ids)
            )
        ).all()
    )
    descriptors: dict[int, dict[int, np.ndarray]] = {}
    for mesh_id, index, descriptor in session.execute(
        select(Segmentation.mesh_id, Segment.index, Segment.descriptor)
        .join(Segment, Segment.segmentation_id == Segmentation.id)
        .where(Segmentation.mesh_id.in_(mesh_ids))
    ):
        descriptors.setdefault(int(mesh_id), {})[int(index)] = np.asarray(
            descriptor, dtype=np.float64
        )
    meshes: dict[int, MeshData] = {}
    geometry: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    mesh_rows = session.scalars(
        select(Mesh)
        .where(Mesh.id.in_(mesh_ids))
        .options(undefer(Mesh.vertices), undefer(Mesh.faces))
        .order_by(Mesh.id)
        .execution_options(yield_per=LOAD_BATCH)
    )
    for m in mesh_rows:
        vertices, faces = mesh_geometry(m)
        geometry[m.id] = (vertices, faces)
        if m.id not in all_labels or m.id not in segments:
            continue
        labels = np.asarray(all_labels[m.id], dtype=np.int64)
        n = max(int(labels.max()) + 1, max(i for i, _, _ in segments[m.id]) + 1)
        segment_ids = np.full(n, -1, dtype=np.int64)
        cluster_ids = np.full(n, -1, dtype=np.int64)
        for i, s, c in segments[m.id]:
            segment_ids[i], cluster_ids[i] = s, c
        meshes[m.id] = MeshData(
            vertices,
            faces,
            labels,
            segment_ids,
            cluster_ids,
            _descriptor_matrix(descriptors.get(m.id), n),
        )
    return meshes, geometry


def _descriptor_matrix(by_index: Mapping[int, np.ndarray] | None, n: int) -> np.ndarray | None:
    """(n, d) float64 descriptors by segment index (rows of missing segments +inf), or None."""
    if not by_index:
        return None
    d = len(next(iter(by_index.values())))
    out = np.full((n, d), np.inf)
    for i, row in by_index.items():
        if i < n and len(row) == d:
            out[i] = row
    return out


def segment_id_map(meshes: Mapping[int, MeshData]) -> dict[tuple[int, int], int]:
    """``{(mesh id, segment index): segment row id}`` of loaded meshes."""
    return {
        (int(mesh_id), idx): int(sid)
        for mesh_id, m in meshes.items()
        for idx, sid in enumerate(m.segment_ids)
        if sid >= 0
    }


def stored_counts(session: Session, category_id: int, mesh_ids: list[int]) -> dict | None:
    """The stored result's counts when every mesh is segmented and clustered, else None."""
    n_seg = session.scalar(
        select(func.count(Segmentation.id)).where(Segmentation.mesh_id.in_(mesh_ids))
    )
    model = session.scalars(
        select(ClusterModel).where(ClusterModel.category_id == category_id)
    ).one_or_none()
    if n_seg != len(mesh_ids) or model is None:
        return None
    n_segments = session.scalar(
        select(func.count(Segment.id))
        .join(Segmentation, Segmentation.id == Segment.segmentation_id)
        .where(Segmentation.mesh_id.in_(mesh_ids))
    )
    return {"meshes": len(mesh_ids), "segments": int(n_segments), "clusters": model.n_components}


def delete_transferred_grasps(session: Session, mesh_ids: list[int]) -> None:
    """Delete the transferred grasps on these meshes (children first: parent FKs)."""
    while True:
        leaves = select(Grasp.id).where(
            Grasp.mesh_id.in_(mesh_ids),
            Grasp.kind == GraspKind.TRANSFERRED,
            ~Grasp.id.in_(select(Grasp.parent_id).where(Grasp.parent_id.is_not(None))),
        )
        ids = list(session.scalars(leaves))
        if not ids:
            return
        session.execute(delete(Transfer).where(Transfer.result_grasp_id.in_(ids)))
        session.execute(
            delete(Grasp).where(Grasp.id.in_(ids)), execution_options={"synchronize_session": False}
        )


def replace_category_results(
    session: Session,
    category_id: int,
    mesh_ids: list[int],
    seg: CategorySegmentation,
    clusters: SegmentClusters,
    seg_params: dict[str, Any],
    cluster_params: dict[str, Any],
) -> None:
    """Delete the category's previous results and write the new ones (caller's txn).

    Each segmentation row also keeps what a later mesh is segmented against
    (:meth:`segxfer.segmentation.CategorySegmentation.reference`): ``candidates`` =
    ``{"d2": (c, 3, b), "eigenvalues": (c, 3), "concavity": (c,)}`` float64 of its
    mesh, and the category's ``eta_r`` and ``sigma_d``. A NaN ``sigma_d`` (a category
    of one mesh) is stored as NULL on every backend (SQLite cannot hold NaN).
    """
    # Lock the category row (Postgres) so concurrent runs of this job serialise here.
    category = session.scalars(
        select(Category).where(Category.id == category_id).with_for_update()
    ).one_or_none()
    if category is None:
        raise CategoryNotFoundError(category_id)
    current = list(
        session.scalars(select(Mesh.id).where(Mesh.category_id == category_id).order_by(Mesh.id))
    )
    if current != mesh_ids:
        raise ValueError(
            f"category {category_id}: meshes changed while segmenting "
            f"({len(mesh_ids)} then {len(current)}); run the job again"
        )

    # Previous results. Segments go with their segmentations (ON DELETE CASCADE);
    # grasps keep their rows with segment_id NULL (ON DELETE SET NULL).
    no_sync = {"synchronize_session": False}
    session.execute(
        delete(Segmentation).where(Segmentation.mesh_id.in_(mesh_ids)), execution_options=no_sync
    )
    session.execute(
        delete(Cluster).where(Cluster.category_id == category_id), execution_options=no_sync
    )
    session.execute(
        delete(ClusterModel).where(ClusterModel.category_id == category_id),
        execution_options=no_sync,
    )

    reference = seg.reference()
    cluster_rows = [Cluster(category_id=category_id, index=i) for i in range(clusters.n_clusters)]
    session.add_all(cluster_rows)
    row = 0
    for i, (mesh_id, mesh_seg) in enumerate(zip(mesh_ids, seg.meshes, strict=True)):
        n = len(mesh_seg.segments)
        labels = clusters.labels[row : row + n]
        row += n
        session.add(
            _segmentation_row(
                mesh_id,
                mesh_seg,
                [cluster_rows[int(c)] for c in labels],
                reference.mesh_arrays(i),
                reference,
                seg_params,
            )
        )
    session.add(
        ClusterModel(
            category_id=category_id,
            n_components=clusters.n_clusters,
            arrays=clusters.to_arrays(),
            params={
                **cluster_params,
                "covariance_type": clusters.covariance_type,
                "transform": clusters.transform,
                "reg_covar": clusters.reg_covar,
                "converged": clusters.converged,
            },
        )
    )
    category.status = CategoryStatus.READY
    session.flush()


def _segmentation_row(
    mesh_id: int,
    mesh_seg: MeshSegmentation,
    clusters: Sequence[Cluster],
    candidates: Mapping[str, np.ndarray],
    reference: CategoryReference,
    params: Mapping[str, Any],
) -> Segmentation:
    """A mesh's ``Segmentation`` row with its ``Segment`` rows (``clusters[j]`` the
    cluster of segment ``j``). A NaN ``sigma_d`` (a category of one mesh) is stored as
    NULL on every backend (SQLite cannot hold NaN)."""
    segments = [
        Segment(
            index=j,
            area=s.area,
            perimeter=s.perimeter,
            cut_cost=s.cut_cost,
            eigenvalues=np.asarray(s.eigenvalues, dtype=np.float64),
            descriptor=np.asarray(s.descriptor, dtype=np.float64),
            cluster=cluster,
        )
        for j, (s, cluster) in enumerate(zip(mesh_seg.segments, clusters, strict=True))
    ]
    return Segmentation(
        mesh_id=mesh_id,
        labels=np.asarray(mesh_seg.labels, dtype=np.int64),
        params=dict(params),
        segments=segments,
        candidates=dict(candidates),
        eta_r=reference.eta_r,
        sigma_d=reference.sigma_d if np.isfinite(reference.sigma_d) else None,
    )


def write_mesh_segmentation(
    session: Session,
    mesh_id: int,
    category_id: int,
    mseg: MeshSegmentation,
    predicted: np.ndarray,
    candidates: dict[str, np.ndarray],
    reference: CategoryReference,
    params: dict[str, Any],
) -> None:
    """Write one mesh's segmentation (the ``add_mesh`` job's step b), in the caller's
    transaction; nothing if the mesh has one already.

    ``predicted`` (s,) int64 is each segment's cluster index, ``candidates`` the mesh's
    own reference arrays; original grasps already on the mesh get their segment.

    Raises
    ------
    ValueError
        A predicted cluster no longer exists (the category was re-segmented meanwhile;
        retried).
    """
    # Lock the mesh row (Postgres) so concurrent runs serialise, then re-check.
    session.execute(select(Mesh.id).where(Mesh.id == mesh_id).with_for_update()).one_or_none()
    if session.scalar(select(Segmentation.id).where(Segmentation.mesh_id == mesh_id)) is not None:
        log.info("mesh %d was segmented meanwhile; keeping that segmentation", mesh_id)
        return
    clusters = {
        c.index: c
        for c in session.scalars(select(Cluster).where(Cluster.category_id == category_id))
    }
    missing = sorted({int(c) for c in predicted} - set(clusters))
    if missing:
        raise ValueError(
            f"category {category_id}: clusters {missing} vanished while mesh {mesh_id} was "
            "classified (the category was re-segmented); run the job again"
        )
    cluster_of = [clusters[int(c)] for c in predicted]
    row = _segmentation_row(mesh_id, mseg, cluster_of, candidates, reference, params)
    labels = np.asarray(row.labels, dtype=np.int64)
    session.add(row)
    session.flush()
    # Original grasps added before the mesh was segmented get their segment (c1's face).
    ids = [s.id for s in row.segments]
    for grasp in session.scalars(
        select(Grasp).where(
            Grasp.mesh_id == mesh_id,
            Grasp.kind != GraspKind.TRANSFERRED,
            Grasp.segment_id.is_(None),
        )
    ):
        grasp.segment_id = ids[int(labels[grasp.c1_face])]
    session.flush()


def segmented_mesh_ids(session: Session, mesh_ids: Sequence[int]) -> set[int]:
    """Which of ``mesh_ids`` have a segmentation."""
    if not mesh_ids:
        return set()
    return set(
        session.scalars(select(Segmentation.mesh_id).where(Segmentation.mesh_id.in_(mesh_ids)))
    )


def get_segmentation(session: Session, mesh_id: int) -> Segmentation:
    """The segmentation of a mesh.

    Raises
    ------
    MeshNotFoundError, NotSegmentedError
        No such mesh; the mesh is not segmented yet.
    """
    get_mesh(session, mesh_id)
    seg = session.scalars(select(Segmentation).where(Segmentation.mesh_id == mesh_id)).one_or_none()
    if seg is None:
        raise NotSegmentedError(mesh_id)
    return seg


def input_face_labels(session: Session, mesh_id: int, labels: np.ndarray) -> np.ndarray | None:
    """Per face of the uploaded file, the segment label of the stored face it became
    (``-1`` for a face dropped as degenerate): ``(n_input_faces,) int64``; None when
    the file's faces were stored as they were. ``labels`` ``(m,) int64`` per stored face."""
    mesh = session.scalars(
        select(Mesh).where(Mesh.id == mesh_id).options(undefer(Mesh.input_face_index))
    ).one()
    if mesh.input_face_index is None or mesh.n_input_faces is None:
        return None
    per_input = np.full(mesh.n_input_faces, -1, dtype=np.int64)
    per_input[np.asarray(mesh.input_face_index, dtype=np.int64)] = labels
    return per_input


def segment_rows(session: Session, segmentation: Segmentation) -> list[Segment]:
    """The segments of a segmentation in index order."""
    return list(
        session.scalars(
            select(Segment)
            .where(Segment.segmentation_id == segmentation.id)
            .order_by(Segment.index)
        )
    )


def segment_clusters(session: Session, mesh_ids: Sequence[int]) -> dict[int, list[int]]:
    """``{mesh id: [cluster index of each segment, by segment index (-1: none)]}`` for
    the segmented ones of ``mesh_ids``."""
    out: dict[int, dict[int, int]] = {}
    for mesh_id, index, cluster_index in session.execute(
        select(Segmentation.mesh_id, Segment.index, Cluster.index)
        .join(Segment, Segment.segmentation_id == Segmentation.id)
        .outerjoin(Cluster, Cluster.id == Segment.cluster_id)
        .where(Segmentation.mesh_id.in_(mesh_ids))
    ):
        out.setdefault(int(mesh_id), {})[int(index)] = (
            -1 if cluster_index is None else cluster_index
        )
    return {m: [by[i] for i in range(max(by) + 1)] for m, by in out.items() if by}


def restore_cluster_labels(
    session: Session,
    category_id: int,
    expected: Mapping[int, Sequence[int]],
    labels: Sequence[tuple[int, str]],
) -> tuple[int, str | None]:
    """Put affordance ``labels`` (``(cluster index, name)``) back on a re-segmented
    category's clusters, in the caller's transaction, when its segmentation reproduces
    ``expected`` (``{mesh id: cluster index per segment}``) exactly; the category's
    grasps without a segment first get the segment of their first contact's face (as
    an added mesh's grasps do), so the labels reach them.

    Returns ``(labels restored, None)``, or ``(0, why not)`` naming the first mesh whose
    segments or clusters differ.
    """
    mesh_ids = list(
        session.scalars(select(Mesh.id).where(Mesh.category_id == category_id).order_by(Mesh.id))
    )
    got = segment_clusters(session, mesh_ids)
    for mesh_id in mesh_ids:
        if list(expected.get(mesh_id, [])) != got.get(mesh_id, []):
            return 0, (
                f"mesh {mesh_id}: segments in clusters {got.get(mesh_id)}, expected "
                f"{list(expected.get(mesh_id, []))}"
            )
    segments = {
        (int(m), int(i)): int(sid)
        for m, i, sid in session.execute(
            select(Segmentation.mesh_id, Segment.index, Segment.id)
            .join(Segment, Segment.segmentation_id == Segmentation.id)
            .where(Segmentation.mesh_id.in_(mesh_ids))
        )
    }
    face_labels = dict(
        session.execute(
            select(Segmentation.mesh_id, Segmentation.labels).where(
                Segmentation.mesh_id.in_(mesh_ids)
            )
        ).all()
    )
    for grasp in session.scalars(
        select(Grasp).where(Grasp.mesh_id.in_(mesh_ids), Grasp.segment_id.is_(None))
    ):
        index = int(np.asarray(face_labels[grasp.mesh_id])[grasp.c1_face])
        grasp.segment_id = segments[(grasp.mesh_id, index)]
    session.flush()
    cluster_ids = dict(
        session.execute(
            select(Cluster.index, Cluster.id).where(Cluster.category_id == category_id)
        ).all()
    )
    for index, name in labels:
        add_cluster_label(session, cluster_ids[index], name)
    return len(labels), None
