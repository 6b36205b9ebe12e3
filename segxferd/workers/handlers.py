"""The job registry: which function runs each :class:`~segxferd.store.jobs.JobKind`.

:func:`make_handlers` binds every job to a session factory for
:class:`~segxferd.workers.queue.Worker`. Before a job's function runs, its stored
payload is validated against the kind's model (:func:`segxferd.store.jobs.parse_payload`);
a payload that does not validate fails the job at once (:class:`PermanentJobError`,
the field named), so no job re-checks its own payload. A
:class:`~segxferd.errors.ServiceError` a job raises (a row that is not there, a
category parameter the library refuses) fails it at once too, except a
:class:`~segxferd.errors.CategoryNotReadyError` for a category whose segmentation is
still pending or running, which is retried with backoff.

Every job is idempotent (jobs are delivered at least once): each replaces its own
previous output in one transaction, so a re-run leaves the same rows, not more, and a
failure leaves nothing partial. Geometry runs outside any database transaction; only
the final write holds one. One module per job: :mod:`~segxferd.workers.segment`,
:mod:`~segxferd.workers.align`, :mod:`~segxferd.workers.add_mesh`,
:mod:`~segxferd.workers.sample`, :mod:`~segxferd.workers.propagate`,
:mod:`~segxferd.workers.export`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import partial
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxferd.errors import CategoryNotReadyError, ServiceError
from segxferd.settings import Settings
from segxferd.store.jobs import InvalidJobPayload, JobKind, JobPayload, parse_payload
from segxferd.workers.add_mesh import add_mesh
from segxferd.workers.align import align_category
from segxferd.workers.export import export_category
from segxferd.workers.propagate import propagate_grasps
from segxferd.workers.queue import Handler, JobContext, PermanentJobError
from segxferd.workers.sample import sample_grasps
from segxferd.workers.segment import segment_category

__all__ = ["JOBS", "JobFunction", "make_handlers"]

#: A job's function: ``(ctx, payload, factory, settings) -> result dict``.
JobFunction = Callable[[JobContext, Any, sessionmaker[Session], Settings | None], Mapping[str, Any]]

#: The function of each job kind.
JOBS: dict[JobKind, JobFunction] = {
    JobKind.SEGMENT_CATEGORY: segment_category,
    JobKind.ALIGN_CATEGORY: align_category,
    JobKind.ADD_MESH: add_mesh,
    JobKind.SAMPLE_GRASPS: sample_grasps,
    JobKind.PROPAGATE_GRASPS: propagate_grasps,
    JobKind.EXPORT_CATEGORY: export_category,
}


def make_handlers(
    factory: sessionmaker[Session], *, settings: Settings | None = None
) -> dict[str, Handler]:
    """Every job kind's handler, bound to ``factory`` (and ``settings``, for fan-out;
    default: from the environment, read when a job fans out)."""
    return {
        kind.value: partial(_run, kind=kind, job=job, factory=factory, settings=settings)
        for kind, job in JOBS.items()
    }


def _run(
    ctx: JobContext,
    *,
    kind: JobKind,
    job: JobFunction,
    factory: sessionmaker[Session],
    settings: Settings | None,
) -> Mapping[str, Any]:
    """Validate the stored payload, then run the job's function on its model."""
    try:
        payload: JobPayload = parse_payload(kind, ctx.payload)
    except InvalidJobPayload as exc:
        raise PermanentJobError(str(exc)) from None
    try:
        return job(ctx, payload, factory, settings)
    except CategoryNotReadyError as exc:
        if exc.retryable:
            raise  # retried with backoff: the category's segmentation is still running
        raise PermanentJobError(str(exc)) from exc
    except ServiceError as exc:  # a missing row, invalid stored params: retrying cannot help
        raise PermanentJobError(str(exc)) from exc
