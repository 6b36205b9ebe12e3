"""A worker for every job kind, from the settings.

What ``segxfer worker`` runs, and the in-process worker of ``segxfer serve``: a
:class:`~segxferd.workers.isolation.ChildProcessWorker`, so every job runs in a child
process under ``SEGXFER_JOB_TIME_LIMIT``/``SEGXFER_JOB_MEMORY_LIMIT`` and is killed on
cancel or shutdown. It imports no API code, so a worker process does not load FastAPI.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxferd.settings import Settings
from segxferd.store.workflows import settle_segmentation
from segxferd.workers.handlers import make_handlers
from segxferd.workers.isolation import ChildProcessWorker, JobLimits

__all__ = ["make_worker"]


def make_worker(
    factory: sessionmaker[Session], settings: Settings, **kwargs: Any
) -> ChildProcessWorker:
    """A worker for every job kind, each job in a child process under the settings'
    :class:`~segxferd.workers.isolation.JobLimits`; ``lease_seconds``/``poll_interval``
    from ``settings`` unless given in ``kwargs`` (which go to
    :class:`~segxferd.workers.isolation.ChildProcessWorker`; ``make_handlers`` and
    ``limits`` may be given too)."""
    kwargs.setdefault("lease_seconds", settings.lease_seconds)
    kwargs.setdefault("poll_interval", settings.poll_seconds)
    kwargs.setdefault("make_handlers", make_handlers)
    limits = kwargs.pop("limits", None) or JobLimits.from_settings(settings)
    return ChildProcessWorker(
        factory, limits, settings=settings, after_job=settle_segmentation, **kwargs
    )
