"""Grasps: add (→ propagation job), sample (→ job), transfer (→ job), get one with its
provenance up and down, and query per mesh or per category, best first."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

import orjson
from fastapi import APIRouter, Depends, Query, status
from fastapi.responses import JSONResponse, Response
from sqlalchemy.orm import Session

from segxferd.api.convert import job_out
from segxferd.api.deps import ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.ids import CategoryId, FilterId, GraspId, MeshId, PageSize
from segxferd.api.schemas import (
    GraspDetail,
    GraspOut,
    GraspsCreate,
    GraspsCreated,
    JobOut,
    LabelName,
    Page,
    SampleRequest,
    TransferOut,
    TransferRequest,
)
from segxferd.errors import GraspNotFoundError
from segxferd.store.labels import label_names_of
from segxferd.store.models import GraspKind
from segxferd.store.queries import (
    GraspFilter,
    get_grasp_dict,
    lineage_descendants,
    list_grasps,
    provenance_up,
    transfer_dict,
    transfers_from,
)
from segxferd.store.repo import check_mesh, get_category, get_grasp
from segxferd.store.workflows import add_grasps_with_labels, queue_sampling, queue_transfer

router = APIRouter(tags=["grasps"])

Kind = Literal["human", "sampled", "imported", "transferred"]


def _job_response(body: Any) -> JSONResponse:
    return JSONResponse(body.model_dump(mode="json"), status_code=status.HTTP_202_ACCEPTED)


@router.post(
    "/v1/meshes/{mesh_id}/grasps",
    response_model=GraspsCreated,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Add grasps (contacts or center+axis); propagate them with a job",
    responses={
        201: {"description": "stored, no propagation requested", "model": GraspsCreated},
        404: {"description": "no such mesh"},
        409: {"description": "propagation asked for before the category is processed"},
        422: {"description": "an invalid grasp (the index, field and reason named)"},
    },
)
def add(mesh_id: MeshId, body: GraspsCreate, db: SessionFactoryDep) -> JSONResponse:
    with db() as session:
        with session.begin():
            rows, job = add_grasps_with_labels(
                session,
                mesh_id,
                [g.model_dump() for g in body.grasps],
                GraspKind(body.kind),
                body.labels,
                propagate=body.propagate,
                replan=body.replan,
            )
            ids = [r.id for r in rows]
        with session.begin():
            grasps = [
                GraspOut(**d)
                for d in _with_labels(session, [get_grasp_dict(session, i) for i in ids])
            ]
            out = GraspsCreated(grasps=grasps, job=job_out(job) if job is not None else None)
        code = status.HTTP_202_ACCEPTED if job is not None else status.HTTP_201_CREATED
        return JSONResponse(out.model_dump(mode="json"), status_code=code)


@router.post(
    "/v1/meshes/{mesh_id}/grasps/sample",
    response_model=JobOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Sample antipodal grasps on a mesh (a job), then propagate them",
    responses={404: {"description": "no such mesh"}, 409: {"description": "not processed"}},
)
def sample(mesh_id: MeshId, body: SampleRequest, db: SessionFactoryDep) -> JSONResponse:
    with db() as session:
        with session.begin():
            job = queue_sampling(
                session, mesh_id, body.n, body.seed, propagate=body.propagate, replan=body.replan
            )
            out = job_out(job)
        return _job_response(out)


@router.post(
    "/v1/grasps/{grasp_id}/transfer",
    response_model=JobOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="(Re-)transfer an original grasp to every matching segment (a job)",
    responses={
        404: {"description": "no such grasp"},
        409: {"description": "the grasp's category is not processed (or is being re-processed)"},
        422: {"description": "a transferred grasp"},
    },
)
def transfer(grasp_id: GraspId, body: TransferRequest, db: SessionFactoryDep) -> JSONResponse:
    with db() as session:
        with session.begin():
            out = job_out(queue_transfer(session, grasp_id, replan=body.replan))
        return _job_response(out)


def _with_labels(session: Session, items: list[dict[str, Any]]) -> list[dict[str, Any]]:
    names = label_names_of(session, [d["id"] for d in items])
    for d in items:
        d["labels"] = names[d["id"]]
    return items


@router.get(
    "/v1/grasps/{grasp_id}",
    response_model=GraspDetail,
    summary="Get a grasp, with its provenance chain up (to the original) and down",
)
def get(
    grasp_id: GraspId,
    db: ReadSessionFactoryDep,
    provenance: Annotated[bool, Query(description="include the provenance chains")] = True,
) -> GraspDetail:
    with db() as session:
        d = get_grasp_dict(session, grasp_id)
        if d is None:
            raise GraspNotFoundError(grasp_id)
        _with_labels(session, [d])
        if provenance:
            up = provenance_up(session, grasp_id)
            down = lineage_descendants(session, grasp_id)
            _with_labels(session, [s["grasp"] for s in up] + [s["grasp"] for s in down])
            d["provenance"] = {"up": up, "down": down}
        return GraspDetail(**d)


@router.get(
    "/v1/grasps/{grasp_id}/transfers",
    response_model=list[TransferOut],
    summary="Every transfer attempted from this grasp, failures included",
)
def transfers(grasp_id: GraspId, db: ReadSessionFactoryDep) -> list[TransferOut]:
    with db() as session:
        get_grasp(session, grasp_id)
        return [TransferOut(**transfer_dict(t)) for t in transfers_from(session, grasp_id)]


def _page(session: Session, with_labels: bool, **kwargs: Any) -> tuple[Response, bool]:
    """The page as JSON and whether it is empty, serialised directly: the rows are
    built by the store in the response schema's shape (``GraspOut``, checked by the
    tests), and validating 50 pydantic models per request was most of this hot route's
    time."""
    page = list_grasps(session, **kwargs)
    items = _with_labels(session, page.items) if with_labels else page.items
    body = orjson.dumps({"items": items, "next_cursor": page.next_cursor}, option=orjson.OPT_UTC_Z)
    return Response(body, media_type="application/json"), not items


LabelQ = Annotated[
    LabelName | None, Query(description="only grasps carrying this label", examples=["pour"])
]
MinRQ = Annotated[
    float | None,
    Query(
        ge=0.0,
        le=1.0,
        description="robustness at least this (excludes grasps not evaluated yet). R is the "
        "estimated probability of force closure under pose and friction noise, from "
        "n_samples (default 50) samples, standard error sqrt(R (1 - R) / n_samples). Under "
        "the default model 0.3 keeps the best 38 % of sampled grasps on PSB cups and 0.5 "
        "only 6.8 % (BENCHMARKS.md): rank by R, filter at about 0.3",
    ),
]
MinCQ = Annotated[
    float | None,
    Query(
        ge=0.0,
        le=1.0,
        description="transferred grasps with confidence (predicted probability that the "
        "transfer works) at least this; originals pass",
    ),
]
KindQ = Annotated[Kind | None, Query(description="only grasps of this kind")]
ClusterQ = Annotated[FilterId | None, Query(description="only grasps on segments of this cluster")]
LimitQ = Annotated[PageSize, Query(description="page size (capped by SEGXFER_PAGE_LIMIT)")]
CursorQ = Annotated[str | None, Query(description="next_cursor of the previous page")]
LabelsQ = Annotated[bool, Query(description="list each grasp's label names")]


@dataclass(frozen=True)
class ListQuery:
    """The query parameters shared by the grasp lists, parsed and capped."""

    filters: GraspFilter
    limit: int
    cursor: str | None
    labels: bool


async def list_query(
    settings: SettingsDep,
    label: LabelQ = None,
    min_robustness: MinRQ = None,
    kind: KindQ = None,
    cluster: ClusterQ = None,
    min_confidence: MinCQ = None,
    limit: LimitQ = 50,
    cursor: CursorQ = None,
    labels: LabelsQ = False,
) -> ListQuery:
    """(``async``: no I/O, so no thread-pool hop on the hot route.)"""
    filters = GraspFilter(
        label=label,
        min_robustness=min_robustness,
        kind=GraspKind(kind) if kind else None,
        cluster_id=cluster,
        min_confidence=min_confidence,
    )
    return ListQuery(filters, min(limit, settings.page_limit), cursor, labels)


ListQueryDep = Annotated[ListQuery, Depends(list_query)]


@router.get(
    "/v1/meshes/{mesh_id}/grasps",
    response_model=Page[GraspOut],
    summary="Grasps of a mesh, most robust first, with filters",
)
def mesh_grasps(mesh_id: MeshId, db: ReadSessionFactoryDep, q: ListQueryDep) -> Response:
    with db() as session:
        response, empty = _page(
            session, q.labels, mesh_id=mesh_id, filters=q.filters, limit=q.limit, cursor=q.cursor
        )
        if empty:  # only then is an unknown mesh possible: spare the hot path a query
            check_mesh(session, mesh_id)
        return response


@router.get(
    "/v1/categories/{category_id}/grasps",
    response_model=Page[GraspOut],
    summary="Grasps of every mesh of a category, most robust first, with filters",
)
def category_grasps(
    category_id: CategoryId, db: ReadSessionFactoryDep, q: ListQueryDep
) -> Response:
    with db() as session:
        get_category(session, category_id)
        response, _ = _page(
            session,
            q.labels,
            category_id=category_id,
            filters=q.filters,
            limit=q.limit,
            cursor=q.cursor,
        )
        return response
