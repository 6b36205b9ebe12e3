"""A :class:`~segxferd.workers.queue.Worker` for every job kind, from the settings.

What ``segxfer worker`` runs, and the in-process worker of ``segxfer serve``; it
imports no API code, so a worker process does not load FastAPI.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxferd.settings import Settings
from segxferd.workers.handlers import make_handlers
from segxferd.workers.queue import Worker

__all__ = ["make_worker"]


def make_worker(factory: sessionmaker[Session], settings: Settings, **kwargs: Any) -> Worker:
    """A worker for every job kind; ``lease_seconds``/``poll_interval`` from ``settings``
    unless given in ``kwargs`` (which go to :class:`Worker`)."""
    kwargs.setdefault("lease_seconds", settings.lease_seconds)
    kwargs.setdefault("poll_interval", settings.poll_seconds)
    return Worker(factory, make_handlers(factory, settings=settings), **kwargs)
