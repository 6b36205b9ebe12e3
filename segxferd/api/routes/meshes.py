"""Meshes: upload (one, many, or a zip) into a category, get, download, segmentation."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, File, Query, Response, UploadFile, status
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.orm import Session, undefer

from segxfer.errors import MeshError
from segxferd.api.convert import job_out, mesh_out
from segxferd.api.deps import ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.schemas import (
    MeshOut,
    Page,
    SegmentationOut,
    SegmentOut,
    UploadedMesh,
    UploadOut,
)
from segxferd.api.uploads import collect_mesh_files
from segxferd.errors import InvalidMeshError, NotSegmentedError, TooManyFacesError
from segxferd.store.jobs import AddMesh, JobKind, SegmentCategory, enqueue
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Job,
    JobStatus,
    Mesh,
    Segment,
    Segmentation,
)
from segxferd.store.queries import decode_id_cursor
from segxferd.store.repo import add_mesh, get_category, get_mesh

router = APIRouter(tags=["meshes"])

_MEDIA_TYPES = {
    "off": "text/plain",
    "obj": "text/plain",
    "ply": "application/octet-stream",
    "stl": "model/stl",
    "glb": "model/gltf-binary",
}


def _segmented_ids(session: Session, mesh_ids: list[int]) -> set[int]:
    if not mesh_ids:
        return set()
    return set(
        session.scalars(select(Segmentation.mesh_id).where(Segmentation.mesh_id.in_(mesh_ids)))
    )


def _pending_segment_job(session: Session, category_id: int) -> Job | None:
    return session.scalars(
        select(Job)
        .where(
            Job.kind == JobKind.SEGMENT_CATEGORY,
            # A running job notices the new meshes when it writes and reruns itself.
            Job.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]),
            Job.payload["category_id"].as_integer() == category_id,
        )
        .order_by(Job.id)
    ).first()


def _jobs_for(session: Session, category: Category, new: list[Mesh]) -> list[Job]:
    """What processes newly stored meshes: per-mesh ``add_mesh`` jobs in a processed
    category, else one ``segment_category`` job (reusing a queued one)."""
    if not new:
        return []
    if category.status == CategoryStatus.READY:
        return [
            enqueue(session, AddMesh(mesh_id=m.id, category_id=category.id)) for m in new
        ]
    queued = _pending_segment_job(session, category.id)
    if queued is not None:
        return [queued]
    category.status = CategoryStatus.PENDING
    return [enqueue(session, SegmentCategory(category_id=category.id))]


@router.post(
    "/v1/categories/{category_id}/meshes",
    response_model=UploadOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Upload meshes (OFF, OBJ, STL, PLY, GLB, or a zip of them)",
    responses={
        200: {"description": "every file was already in the category: nothing to do"},
        400: {"description": "an unsafe path in a zip"},
        404: {"description": "no such category"},
        413: {"description": "a file, the body or the face count over its limit"},
        415: {"description": "not a mesh file"},
        422: {"description": "a file that is not a valid mesh (the file and reason named)"},
    },
)
def upload(
    category_id: int,
    db: SessionFactoryDep,
    settings: SettingsDep,
    files: Annotated[list[UploadFile], File(description="mesh files or zips")],
) -> JSONResponse:
    with db() as session:
        mesh_files = collect_mesh_files(files, settings)
        uploaded: list[UploadedMesh] = []
        with session.begin():  # all or nothing: any bad file rolls every row back
            category = get_category(session, category_id)
            known = set(session.scalars(select(Mesh.id).where(Mesh.category_id == category_id)))
            new: list[Mesh] = []
            rows: list[Mesh] = []
            for f in mesh_files:
                try:
                    row = add_mesh(session, category, f.name, f.data, f.file_type)
                except MeshError as exc:  # the client's file, named: the library says why
                    raise InvalidMeshError(f"{f.name}: {exc}", file=f.name) from exc
                if row.n_faces > settings.max_faces:
                    raise TooManyFacesError(
                        f"{f.name}: {row.n_faces} faces, over the limit of {settings.max_faces} "
                        "(SEGXFER_MAX_FACES)",
                        file=f.name,
                    )
                rows.append(row)
                if row.id not in known and all(row.id != m.id for m in new):
                    new.append(row)
            jobs = _jobs_for(session, category, new)
            segmented = _segmented_ids(session, [r.id for r in rows])
            new_ids = {m.id for m in new}
            seen: set[int] = set()
            for row in rows:
                created = row.id in new_ids and row.id not in seen
                seen.add(row.id)
                uploaded.append(mesh_out(row, row.id in segmented, UploadedMesh, created=created))
            out = UploadOut(meshes=uploaded, jobs=[job_out(j) for j in jobs])
        code = status.HTTP_202_ACCEPTED if out.jobs else status.HTTP_200_OK
        return JSONResponse(out.model_dump(mode="json"), status_code=code)


@router.get(
    "/v1/categories/{category_id}/meshes",
    response_model=Page[MeshOut],
    summary="List the meshes of a category",
)
def list_meshes(
    category_id: int,
    db: ReadSessionFactoryDep,
    settings: SettingsDep,
    limit: Annotated[int, Query(ge=1)] = 100,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[MeshOut]:
    after_id = decode_id_cursor(cursor)
    with db() as session:
        get_category(session, category_id)
        q = select(Mesh).where(Mesh.category_id == category_id).order_by(Mesh.id)
        if after_id is not None:
            q = q.where(Mesh.id > after_id)
        limit = min(limit, settings.page_limit)
        rows = list(session.scalars(q.limit(limit + 1)))
        more = len(rows) > limit
        rows = rows[:limit]
        seg = _segmented_ids(session, [m.id for m in rows])
        return Page(
            items=[mesh_out(m, m.id in seg) for m in rows],
            next_cursor=str(rows[-1].id) if more else None,
        )


@router.get("/v1/meshes/{mesh_id}", response_model=MeshOut, summary="Get a mesh")
def get(mesh_id: int, db: ReadSessionFactoryDep) -> MeshOut:
    with db() as session:
        mesh = get_mesh(session, mesh_id)
        return mesh_out(mesh, bool(_segmented_ids(session, [mesh_id])))


@router.get(
    "/v1/meshes/{mesh_id}/file",
    summary="Download the uploaded file, byte for byte",
    response_class=Response,
    responses={200: {"content": {"application/octet-stream": {}}}},
)
def download(mesh_id: int, db: ReadSessionFactoryDep) -> Response:
    with db() as session:
        mesh = session.scalars(
            select(Mesh).where(Mesh.id == mesh_id).options(undefer(Mesh.data))
        ).one_or_none()
        if mesh is None:
            get_mesh(session, mesh_id)  # raises the 404
        filename = mesh.name.rsplit("/", 1)[-1]
        if not filename.lower().endswith("." + mesh.format):
            filename = f"{filename}.{mesh.format}"
        return Response(
            mesh.data,
            media_type=_MEDIA_TYPES.get(mesh.format, "application/octet-stream"),
            headers={
                "Content-Disposition": f'attachment; filename="{filename}"',
                "ETag": f'"{mesh.sha256}"',
            },
        )


def _segmentation(session: Session, mesh_id: int) -> Segmentation:
    get_mesh(session, mesh_id)
    seg = session.scalars(select(Segmentation).where(Segmentation.mesh_id == mesh_id)).one_or_none()
    if seg is None:
        raise NotSegmentedError(mesh_id)
    return seg


@router.get(
    "/v1/meshes/{mesh_id}/segmentation",
    response_model=SegmentationOut,
    summary="Per-face segment labels (stored faces and the file's own faces)",
    responses={409: {"description": "not segmented yet"}},
)
def segmentation(mesh_id: int, db: ReadSessionFactoryDep) -> SegmentationOut:
    with db() as session:
        seg = _segmentation(session, mesh_id)
        mesh = session.scalars(
            select(Mesh).where(Mesh.id == mesh_id).options(undefer(Mesh.input_face_index))
        ).one()
        labels = np.asarray(seg.labels, dtype=np.int64)
        input_labels = None
        if mesh.input_face_index is not None and mesh.n_input_faces is not None:
            per_input = np.full(mesh.n_input_faces, -1, dtype=np.int64)
            per_input[np.asarray(mesh.input_face_index, dtype=np.int64)] = labels
            input_labels = per_input.tolist()
        return SegmentationOut(
            mesh_id=mesh_id,
            n_segments=int(labels.max()) + 1 if len(labels) else 0,
            labels=labels.tolist(),
            input_labels=input_labels,
        )


@router.get(
    "/v1/meshes/{mesh_id}/segments",
    response_model=list[SegmentOut],
    summary="Segments of a mesh with their cluster",
    responses={409: {"description": "not segmented yet"}},
)
def segments(mesh_id: int, db: ReadSessionFactoryDep) -> list[SegmentOut]:
    with db() as session:
        seg = _segmentation(session, mesh_id)
        counts = np.bincount(np.asarray(seg.labels, dtype=np.int64))
        rows = session.scalars(
            select(Segment).where(Segment.segmentation_id == seg.id).order_by(Segment.index)
        )
        return [
            SegmentOut(
                id=s.id,
                mesh_id=mesh_id,
                index=s.index,
                n_faces=int(counts[s.index]) if s.index < len(counts) else 0,
                area=s.area,
                perimeter=s.perimeter,
                cut_cost=s.cut_cost,
                eigenvalues=[float(x) for x in s.eigenvalues],
                cluster_id=s.cluster_id,
            )
            for s in rows
        ]
