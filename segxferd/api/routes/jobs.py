"""Jobs: get one (progress, result or error), list, cancel."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from segxferd.api.convert import job_out
from segxferd.api.deps import ReadSessionFactoryDep, SessionFactoryDep, SettingsDep
from segxferd.api.ids import FilterId, JobId, PageSize
from segxferd.api.schemas import JobKindText, JobOut, Page
from segxferd.errors import JobFinishedError, JobNotFoundError
from segxferd.store.models import Job, JobStatus
from segxferd.store.queries import decode_id_cursor, job_rows
from segxferd.store.workflows import cancel_job

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


@router.get("", response_model=Page[JobOut], summary="List jobs, newest first")
def list_jobs(
    db: ReadSessionFactoryDep,
    settings: SettingsDep,
    status: Annotated[
        Literal["queued", "running", "succeeded", "failed", "cancelled"] | None, Query()
    ] = None,
    kind: Annotated[JobKindText | None, Query()] = None,
    category: Annotated[FilterId | None, Query(description="jobs of this category")] = None,
    limit: Annotated[PageSize, Query()] = 50,
    cursor: Annotated[str | None, Query(description="next_cursor of the previous page")] = None,
) -> Page[JobOut]:
    after_id = decode_id_cursor(cursor)
    with db() as session:
        rows, before = job_rows(
            session,
            limit=min(limit, settings.page_limit),
            before_id=after_id,
            status=JobStatus(status) if status is not None else None,
            kind=kind,
            category_id=category,
        )
        return Page(
            items=[job_out(j) for j in rows],
            next_cursor=str(before) if before is not None else None,
        )


@router.get("/{job_id}", response_model=JobOut, summary="Get a job")
def get(job_id: JobId, db: ReadSessionFactoryDep) -> JobOut:
    with db() as session:
        job = session.get(Job, job_id)
        if job is None:
            raise JobNotFoundError(job_id)
        return job_out(job)


@router.post(
    "/{job_id}/cancel",
    response_model=JobOut,
    summary="Cancel a queued or running job (its process is killed)",
    description="A running job's process is killed within about a second "
    "(SEGXFER_POLL_SECONDS). A cancelled segmentation leaves its category `failed`, "
    "saying so; `POST /v1/categories/{id}/process` queues it again.",
    responses={409: {"description": "the job already finished"}},
)
def cancel(job_id: JobId, db: SessionFactoryDep) -> JobOut:
    with db() as session:
        with session.begin():
            job = session.get(Job, job_id)
            if job is None:
                raise JobNotFoundError(job_id)
            if not cancel_job(session, job_id):
                raise JobFinishedError(job_id, job.status.value)
            session.refresh(job)
            return job_out(job)
