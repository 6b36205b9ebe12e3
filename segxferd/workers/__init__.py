"""Background work: a durable job queue on the ``jobs`` table and the worker loop.

See :mod:`segxferd.workers.queue`. Delivery is at least once, so every handler must be
idempotent. This package uses the store and never imports the API.
"""

from segxferd.workers.queue import (
    JobCancelled,
    JobContext,
    JobInterrupted,
    JobYielded,
    LeaseLost,
    Worker,
    backoff_seconds,
    cancel,
    claim,
    complete,
    enqueue,
    fail,
    heartbeat,
    insert_job,
)

__all__ = [
    "JobCancelled",
    "JobContext",
    "JobInterrupted",
    "JobYielded",
    "LeaseLost",
    "Worker",
    "backoff_seconds",
    "cancel",
    "claim",
    "complete",
    "enqueue",
    "fail",
    "heartbeat",
    "insert_job",
]
