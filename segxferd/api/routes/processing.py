"""A category's segmentation by hand: ``POST /v1/categories/{id}/process`` re-queues it
(after a failed or cancelled one, or ``force``-d on a ready category)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status
from fastapi.responses import JSONResponse

from segxferd.api.convert import job_out
from segxferd.api.deps import SessionFactoryDep
from segxferd.api.ids import CategoryId
from segxferd.api.schemas import JobOut
from segxferd.store.workflows import queue_segmentation

router = APIRouter(prefix="/v1/categories", tags=["categories"])


@router.post(
    "/{category_id}/process",
    response_model=JobOut,
    status_code=status.HTTP_202_ACCEPTED,
    summary="Queue the category's segmentation again (a job)",
    responses={
        404: {"description": "no such category"},
        409: {
            "description": "its segmentation is already queued or running, it has no "
            "meshes, or it is ready and force was not given"
        },
    },
)
def process(
    category_id: CategoryId,
    db: SessionFactoryDep,
    force: Annotated[
        bool,
        Query(
            description="re-segment a ready category (deletes its transferred grasps, "
            "whose transfers went with the old segments)"
        ),
    ] = False,
) -> JSONResponse:
    with db() as session:
        with session.begin():
            out = job_out(queue_segmentation(session, category_id, force=force))
    return JSONResponse(out.model_dump(mode="json"), status_code=status.HTTP_202_ACCEPTED)
