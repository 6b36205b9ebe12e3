"""The producer side of the job queue: enqueue and cancel, in the caller's transaction.

The API and any other producer use these; the worker side (claim, heartbeat,
complete, fail and the :class:`~segxferd.workers.queue.Worker` loop) lives in
:mod:`segxferd.workers.queue`, which re-exports both.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session

from segxferd.store.models import Job, JobStatus, utcnow

__all__ = ["cancel", "enqueue"]

_KIND_MAX = 64  # jobs.kind is VARCHAR(64)


def _now(now: datetime | None) -> datetime:
    if now is None:
        return utcnow()
    if now.tzinfo is None:
        raise ValueError(f"expected a timezone-aware datetime, got {now!r}")
    return now


def enqueue(
    session: Session,
    kind: str,
    payload: Mapping[str, Any],
    *,
    max_attempts: int = 3,
    run_after: datetime | None = None,
) -> Job:
    """Add a queued job in the caller's transaction and flush it (so ``job.id`` is set).

    Nothing is committed: the job becomes visible to workers when the caller commits,
    together with whatever else the transaction wrote (and disappears on rollback).
    ``payload`` must be JSON-serialisable; ``run_after`` (timezone-aware, default now)
    delays the first claim.
    """
    if not kind or len(kind) > _KIND_MAX:
        raise ValueError(f"kind must be 1..{_KIND_MAX} characters, got {kind!r}")
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
    now = utcnow()
    job = Job(
        kind=kind,
        payload=dict(payload),
        status=JobStatus.QUEUED,
        attempts=0,
        max_attempts=max_attempts,
        run_after=_now(run_after) if run_after is not None else now,
        progress=0.0,
        created_at=now,
        updated_at=now,
    )
    session.add(job)
    session.flush()
    return job


def cancel(session: Session, job_id: int) -> bool:
    """Cancel a job in the caller's transaction (flushed, not committed).

    A queued job is cancelled at once and will never be claimed. A running job is
    marked cancelled; its worker finds out at its next heartbeat (``heartbeat`` returns
    ``False``, :meth:`JobContext.progress` raises :class:`JobCancelled`) and stops, and
    its ``complete``/``fail`` change nothing. Returns ``False`` for a job that is
    already finished (succeeded, failed, cancelled) or does not exist.
    """
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.status.in_([JobStatus.QUEUED, JobStatus.RUNNING]))
        .values(status=JobStatus.CANCELLED, lease_expires_at=None, finished_at=utcnow()),
        execution_options={"synchronize_session": "fetch"},
    )
    return res.rowcount == 1
