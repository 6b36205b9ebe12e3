"""The composition root: the API and, when asked, an in-process worker in one process.

:mod:`segxferd.api` and :mod:`segxferd.workers` never import each other; this module
wires them (``segxfer serve`` calls :func:`create_service`).
"""

from __future__ import annotations

import logging
import threading

from fastapi import FastAPI
from sqlalchemy.orm import Session, sessionmaker

from segxferd.api.app import create_app
from segxferd.settings import Settings
from segxferd.workers.runner import make_worker

__all__ = ["create_service", "make_worker", "start_worker_thread"]

log = logging.getLogger(__name__)


def start_worker_thread(
    factory: sessionmaker[Session], settings: Settings, stop: threading.Event
) -> threading.Thread:
    """Run :func:`make_worker`'s loop in a daemon thread until ``stop`` is set."""
    worker = make_worker(factory, settings)
    thread = threading.Thread(
        target=worker.run, kwargs={"stop_event": stop}, name="segxfer-worker", daemon=True
    )
    thread.start()
    log.info("in-process worker %s started", worker.worker_id)
    return thread


def create_service(
    settings: Settings | None = None, *, worker: bool | None = None, demo: bool = False
) -> FastAPI:
    """The API app; with ``worker`` (default: on SQLite) an in-process worker thread;
    with ``demo`` the synthetic demo category is loaded on start and checked once
    processed (see :func:`segxferd.demo.start_demo`)."""
    settings = settings or Settings()
    if worker is None:
        worker = settings.database_url.startswith("sqlite")
    on_startup = None
    if demo:
        from segxferd.demo import start_demo

        on_startup = start_demo
    return create_app(
        settings,
        background=start_worker_thread if worker else None,
        on_startup=on_startup,
    )
