"""Exports and imports: a category as JSON Lines, ACRONYM HDF5, GLB or GraspNet rows;
a category from its JSON Lines export; ACRONYM-style grasps onto a mesh.

A category with up to ``SEGXFER_EXPORT_SYNC_GRASPS`` grasps is exported in the
request (JSON Lines streamed line by line, the zips written to a temporary file and
streamed); a larger one (up to ``SEGXFER_MAX_EXPORT_GRASPS``, else 413) is answered
``202`` with an ``export_category`` job whose file ``GET /v1/exports/{job_id}`` serves.
"""

from __future__ import annotations

import os
import re
import tempfile
from typing import Annotated

from fastapi import APIRouter, File, Query, UploadFile, status
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.background import BackgroundTask

from segxferd.api.convert import category_out, job_out
from segxferd.api.deps import ParsePoolDep, ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.disposition import content_disposition
from segxferd.api.export_schemas import CategoryImported, GraspsImported
from segxferd.api.ids import CategoryId, JobId, MeshId
from segxferd.api.schemas import CategoryName, JobOut
from segxferd.errors import (
    ExportNotReadyError,
    ExportTooLargeError,
    JobNotFoundError,
    NotAnExportError,
)
from segxferd.store.exports import (
    MEDIA,
    ExportFormat,
    count_category_grasps,
    iter_jsonl,
    load_export,
    write_export,
)
from segxferd.store.imports import import_acronym, import_jsonl, jsonl_mesh_files
from segxferd.store.jobs import ExportCategory, JobKind, enqueue
from segxferd.store.models import Job, JobStatus
from segxferd.store.queries import category_counts
from segxferd.store.repo import get_category

router = APIRouter(tags=["exports"])


def _filename(name: str, fmt: ExportFormat) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "category"
    return safe[:100] + MEDIA[fmt][1]


@router.get(
    "/v1/categories/{category_id}/export",
    summary="Export a category's grasps (JSON Lines, ACRONYM HDF5, GLB, GraspNet rows)",
    response_class=Response,
    responses={
        200: {
            "description": "the export: JSON Lines, or a zip with manifest.json and one "
            "file per mesh",
            "content": {"application/x-ndjson": {}, "application/zip": {}},
        },
        202: {"description": "a large category: an export_category job", "model": JobOut},
        404: {"description": "no such category"},
        413: {"description": "more grasps than SEGXFER_MAX_EXPORT_GRASPS"},
    },
)
def export(
    category_id: CategoryId,
    db: SessionFactoryDep,
    settings: SettingsDep,
    format: Annotated[ExportFormat, Query(description="jsonl, acronym, glb or graspnet")] = (
        ExportFormat.JSONL
    ),
):
    with db() as session:
        with session.begin():
            category = get_category(session, category_id)
            n = count_category_grasps(session, category_id)
            if n > settings.max_export_grasps:
                raise ExportTooLargeError(category_id, n, settings.max_export_grasps)
            if n > settings.export_sync_grasps:
                job = enqueue(session, ExportCategory(category_id=category_id, format=format))
                out = job_out(job)
            else:
                out = None
        if out is not None:
            return JSONResponse(out.model_dump(mode="json"), status_code=status.HTTP_202_ACCEPTED)
        snapshot = load_export(session, category_id, settings.max_export_grasps)
        name = category.name
    media, _ = MEDIA[format]
    exact = name.replace("/", "_")[:100] + MEDIA[format][1]
    headers = {"content-disposition": content_disposition(exact, fallback=_filename(name, format))}
    if format == ExportFormat.JSONL:
        return StreamingResponse(iter_jsonl(snapshot), media_type=media, headers=headers)
    fd, path = tempfile.mkstemp(suffix=MEDIA[format][1])
    os.close(fd)
    try:
        write_export(snapshot, format, path)
    except BaseException:
        os.unlink(path)
        raise
    return FileResponse(
        path, media_type=media, headers=headers, background=BackgroundTask(os.unlink, path)
    )


@router.get(
    "/v1/exports/{job_id}",
    summary="The file of a finished export_category job",
    response_class=Response,
    responses={
        200: {
            "description": "the export the job wrote (as the export route answers it)",
            "content": {"application/x-ndjson": {}, "application/zip": {}},
        },
        404: {"description": "no such job, or not an export job"},
        409: {"description": "the job has not succeeded"},
    },
)
def export_file(job_id: JobId, db: ReadSessionFactoryDep, settings: SettingsDep) -> FileResponse:
    with db() as session:
        job = session.get(Job, job_id)
        if job is None:
            raise JobNotFoundError(job_id)
        if job.kind != JobKind.EXPORT_CATEGORY:
            raise NotAnExportError(job_id, job.kind)
        if job.status != JobStatus.SUCCEEDED:
            raise ExportNotReadyError(job_id, JobStatus(job.status).value)
        fmt = ExportFormat(job.payload["format"])
        path = settings.data_dir / job.result["file"]
        category_id = job.payload["category_id"]
    if not path.is_file():
        raise ExportNotReadyError(job_id, "succeeded but its file is gone")
    return FileResponse(
        path,
        media_type=MEDIA[fmt][0],
        headers={
            "content-disposition": content_disposition(f"category-{category_id}{MEDIA[fmt][1]}")
        },
    )


@router.post(
    "/v1/categories/import",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=CategoryImported,
    summary="Re-create a category from its JSON Lines export",
    responses={
        409: {"description": "a category with that name exists"},
        413: {"description": "the body, a mesh or the grasp count over its limit"},
        422: {"description": "a line that cannot be imported (the line and field named)"},
    },
)
def import_category(
    db: SessionFactoryDep,
    settings: SettingsDep,
    pool: ParsePoolDep,
    file: Annotated[UploadFile, File(description="a JSON Lines export")],
    name: Annotated[CategoryName | None, Query(description="default: the exported name")] = None,
) -> CategoryImported:
    lines = file.file.read().splitlines()
    # The mesh files are parsed first, in the parse pool, with no transaction open;
    # the import then stores them in one short transaction.
    files = {
        sha: (n, d, fmt) for n, d, fmt, sha in jsonl_mesh_files(lines, settings.max_file_bytes)
    }
    parsed = dict(zip(files, pool.parse(list(files.values())), strict=True))
    with db() as session:
        with session.begin():
            result = import_jsonl(
                session,
                lines,
                name=name,
                max_grasps=settings.max_import_grasps,
                max_faces=settings.max_faces,
                max_file_bytes=settings.max_file_bytes,
                parsed_meshes=parsed,
            )
            return CategoryImported(
                category=category_out(
                    result.category, category_counts(session, result.category.id)
                ),
                mesh_ids=[m.id for m in result.meshes],
                grasps=result.grasps,
                transfers=result.transfers,
                labels=result.labels,
                cluster_labels_skipped=result.cluster_labels_skipped,
                cluster_labels_pending=result.cluster_labels_pending,
                transfers_merged=result.transfers_merged,
                jobs=[job_out(j) for j in result.jobs],
            )


@router.post(
    "/v1/meshes/{mesh_id}/grasps/import",
    status_code=status.HTTP_201_CREATED,
    response_model=GraspsImported,
    summary="Import ACRONYM-style grasps (HDF5) onto a mesh as kind 'imported'",
    responses={
        404: {"description": "no such mesh"},
        409: {"description": "propagate asked for and the category is not ready"},
        422: {"description": "not an ACRONYM-style HDF5 file (the key named)"},
    },
)
def import_grasps(
    mesh_id: MeshId,
    db: SessionFactoryDep,
    settings: SettingsDep,
    file: Annotated[UploadFile, File(description="an ACRONYM-style .h5 grasp file")],
    format: Annotated[str, Query(pattern="^acronym$", description="acronym")] = "acronym",
    tcp_offset: Annotated[
        float | None,
        Query(
            ge=-1.0,
            le=1.0,
            description="metres from each transform's origin along its z axis to the point "
            "between the fingertips; default the file's tcp_offset attribute, else 0.1034 "
            "(ACRONYM's franka_panda)",
        ),
    ] = None,
    successful_only: Annotated[
        bool, Query(description="leave out grasps with flex/object_in_gripper = 0")
    ] = True,
    propagate: Annotated[bool, Query(description="queue their propagation")] = False,
) -> GraspsImported:
    data = file.file.read()
    with db() as session:
        with session.begin():
            result = import_acronym(
                session,
                mesh_id,
                data,
                max_grasps=settings.max_import_grasps,
                tcp_offset=tcp_offset,
                successful_only=successful_only,
                propagate=propagate,
            )
            return GraspsImported(
                mesh_id=mesh_id,
                grasp_ids=[g.id for g in result.grasps],
                read=result.read,
                unsuccessful=result.unsuccessful,
                skipped=result.skipped,
                tcp_offset=result.tcp_offset,
                scale_factor=result.scale_factor,
                jobs=[job_out(j) for j in result.jobs],
            )
