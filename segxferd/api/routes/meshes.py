"""Meshes: upload (one, many, or a zip) into a category, get, download, segmentation."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, File, Form, Query, Response, UploadFile, status
from fastapi.responses import JSONResponse

from segxfer.scale import MeshSize
from segxferd.api.convert import job_out, mesh_out
from segxferd.api.deps import (
    ParsePoolDep,
    ReadSessionFactoryDep,
    SessionFactoryDep,
    SettingsDep,
)
from segxferd.api.disposition import content_disposition
from segxferd.api.ids import CategoryId, MeshId, PageSize
from segxferd.api.schemas import (
    MeshOut,
    Page,
    SegmentationOut,
    SegmentOut,
    UploadedMesh,
    UploadOut,
)
from segxferd.api.uploads import MeshFile, collect_mesh_files
from segxferd.errors import TooManyFacesError
from segxferd.store.models import Mesh
from segxferd.store.queries import decode_id_cursor, mesh_rows
from segxferd.store.repo import (
    add_parsed_mesh,
    category_mesh_ids,
    find_mesh,
    get_category,
    get_mesh,
    get_mesh_file,
    mesh_size_warning,
    stored_sha256s,
    upload_size,
)
from segxferd.store.segmentations import (
    get_segmentation,
    input_face_labels,
    segment_rows,
    segmented_mesh_ids,
)
from segxferd.store.workflows import jobs_for_new_meshes

router = APIRouter(tags=["meshes"])

_MEDIA_TYPES = {
    "off": "text/plain",
    "obj": "text/plain",
    "ply": "application/octet-stream",
    "stl": "model/stl",
    "glb": "model/gltf-binary",
}


@router.post(
    "/v1/categories/{category_id}/meshes",
    response_model=UploadOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Upload meshes (OFF, OBJ, STL, PLY, GLB, or a zip of them)",
    responses={
        200: {
            "description": "every file was already in the category: nothing to do",
            "model": UploadOut,
        },
        400: {"description": "an unsafe path in a zip"},
        404: {"description": "no such category"},
        413: {"description": "a file, the body or the face count over its limit"},
        415: {"description": "not a mesh file"},
        503: {"description": "the mesh parser processes cannot start; retry"},
        422: {
            "description": "a file that is not a valid mesh (the file and reason named), or "
            "a physical_size, scale or units that is invalid or conflicts with the category's"
        },
    },
)
def upload(
    category_id: CategoryId,
    db: SessionFactoryDep,
    settings: SettingsDep,
    pool: ParsePoolDep,
    files: Annotated[list[UploadFile], File(description="mesh files or zips")],
    units: Annotated[
        str | None,
        Form(
            description="the files' unit: mm, cm, m or in (at most one of units, scale and "
            "physical_size; only where the category declares none, or the same)"
        ),
    ] = None,
    scale: Annotated[float | None, Form(description="metres per file unit")] = None,
    physical_size: Annotated[
        float | None,
        Form(description="metres of each mesh's longest oriented-bounding-box extent"),
    ] = None,
) -> JSONResponse:
    mesh_files = collect_mesh_files(files, settings)  # streamed, capped, hashed
    asked = {"units": units, "scale": scale, "physical_size": physical_size}
    with db() as session:  # reads only: no write lock is held while parsing
        category = get_category(session, category_id)
        upload_size(category, asked)  # a bad size is refused before any parsing
        stored = stored_sha256s(session, category_id, [f.sha256 for f in mesh_files])
    unique: dict[str, MeshFile] = {}
    for f in mesh_files:
        if f.sha256 not in stored:
            unique.setdefault(f.sha256, f)  # identical files are parsed once
    to_parse = list(unique.values())
    parsed = dict(
        zip(
            [f.sha256 for f in to_parse],
            pool.parse([(f.name, f.data, f.file_type) for f in to_parse]),
            strict=True,
        )
    )
    for f in to_parse:
        n_faces = len(parsed[f.sha256].faces)
        if n_faces > settings.max_faces:
            raise TooManyFacesError(
                f"{f.name}: {n_faces} faces, over the limit of {settings.max_faces} "
                "(SEGXFER_MAX_FACES)",
                file=f.name,
            )
    uploaded: list[UploadedMesh] = []
    with db() as session, session.begin():  # one short transaction: all or nothing
        category = get_category(session, category_id)
        size = upload_size(category, asked)
        known = category_mesh_ids(session, category_id)
        new: list[Mesh] = []
        rows: list[Mesh] = []
        for f in mesh_files:
            if f.sha256 in parsed:
                row = add_parsed_mesh(
                    session, category, f.name, f.data, f.file_type, parsed[f.sha256], size, f.sha256
                )
            else:
                row = find_mesh(session, category_id, f.sha256)
                if row is None:  # meshes are never deleted: a stored file stays stored
                    raise RuntimeError(f"mesh {f.sha256} of category {category_id} vanished")
            rows.append(row)
            if row.id not in known and all(row.id != m.id for m in new):
                new.append(row)
        jobs = jobs_for_new_meshes(session, category, new)
        segmented = segmented_mesh_ids(session, [r.id for r in rows])
        new_ids = {m.id for m in new}
        seen: set[int] = set()
        for row in rows:
            created = row.id in new_ids and row.id not in seen
            seen.add(row.id)
            warnings = _warnings(row, size if created else None, asked, created)
            uploaded.append(
                mesh_out(row, row.id in segmented, UploadedMesh, created=created, warnings=warnings)
            )
        out = UploadOut(meshes=uploaded, jobs=[job_out(j) for j in jobs])
    code = status.HTTP_202_ACCEPTED if out.jobs else status.HTTP_200_OK
    return JSONResponse(out.model_dump(mode="json"), status_code=code)


def _warnings(row: Mesh, size: MeshSize | None, asked: dict[str, Any], created: bool) -> list[str]:
    """An uploaded mesh's warnings: its scaled size implausible (over 1 m, under 1 cm),
    or a size asked for that an already stored copy of the file does not have."""
    out = []
    warning = mesh_size_warning(row, size)
    if warning is not None:
        out.append(warning)
    if not created and any(v is not None for v in asked.values()):
        out.append(
            f"mesh {row.id} ({row.name}): already in the category with scale {row.scale:g} "
            f"(units {row.units!r}); this upload's size was not applied"
        )
    return out


@router.get(
    "/v1/categories/{category_id}/meshes",
    response_model=Page[MeshOut],
    summary="List the meshes of a category",
)
def list_meshes(
    category_id: CategoryId,
    db: ReadSessionFactoryDep,
    settings: SettingsDep,
    limit: Annotated[PageSize, Query()] = 100,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[MeshOut]:
    after_id = decode_id_cursor(cursor)
    with db() as session:
        get_category(session, category_id)
        rows, after = mesh_rows(
            session, category_id, limit=min(limit, settings.page_limit), after_id=after_id
        )
        seg = segmented_mesh_ids(session, [m.id for m in rows])
        return Page(
            items=[mesh_out(m, m.id in seg) for m in rows],
            next_cursor=str(after) if after is not None else None,
        )


@router.get("/v1/meshes/{mesh_id}", response_model=MeshOut, summary="Get a mesh")
def get(mesh_id: MeshId, db: ReadSessionFactoryDep) -> MeshOut:
    with db() as session:
        mesh = get_mesh(session, mesh_id)
        return mesh_out(mesh, bool(segmented_mesh_ids(session, [mesh_id])))


@router.get(
    "/v1/meshes/{mesh_id}/file",
    summary="Download the uploaded file, byte for byte",
    response_class=Response,
    responses={200: {"content": {media: {} for media in sorted(set(_MEDIA_TYPES.values()))}}},
)
def download(mesh_id: MeshId, db: ReadSessionFactoryDep) -> Response:
    with db() as session:
        mesh = get_mesh_file(session, mesh_id)
        filename = mesh.name.rsplit("/", 1)[-1]
        if not filename.lower().endswith("." + mesh.format):
            filename = f"{filename}.{mesh.format}"
        return Response(
            mesh.data,
            media_type=_MEDIA_TYPES.get(mesh.format, "application/octet-stream"),
            headers={
                "Content-Disposition": content_disposition(filename),
                "ETag": f'"{mesh.sha256}"',
            },
        )


@router.get(
    "/v1/meshes/{mesh_id}/segmentation",
    response_model=SegmentationOut,
    summary="Per-face segment labels (stored faces and the file's own faces)",
    responses={409: {"description": "not segmented yet"}},
)
def segmentation(mesh_id: MeshId, db: ReadSessionFactoryDep) -> SegmentationOut:
    with db() as session:
        seg = get_segmentation(session, mesh_id)
        labels = np.asarray(seg.labels, dtype=np.int64)
        per_input = input_face_labels(session, mesh_id, labels)
        return SegmentationOut(
            mesh_id=mesh_id,
            n_segments=int(labels.max()) + 1 if len(labels) else 0,
            labels=labels.tolist(),
            input_labels=per_input.tolist() if per_input is not None else None,
        )


@router.get(
    "/v1/meshes/{mesh_id}/segments",
    response_model=list[SegmentOut],
    summary="Segments of a mesh with their cluster",
    responses={409: {"description": "not segmented yet"}},
)
def segments(mesh_id: MeshId, db: ReadSessionFactoryDep) -> list[SegmentOut]:
    with db() as session:
        seg = get_segmentation(session, mesh_id)
        counts = np.bincount(np.asarray(seg.labels, dtype=np.int64))
        rows = segment_rows(session, seg)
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
