"""The FastAPI application: :func:`create_app`.

The API writes rows and enqueues jobs in one transaction and answers ``202`` with the
job; it never runs geometry in a request. On start it runs the Alembic migrations
(``upgrade head``). The API imports no worker code: a composition root
(:mod:`segxferd.service`) passes ``background`` to run an in-process worker next to it
— what ``segxfer serve`` does on SQLite, so one command is a whole service.
"""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from segxfer import __version__
from segxferd.api.auth import PROTECTED, Authenticator, AuthMiddleware
from segxferd.api.http_limits import BodyTimeoutMiddleware, ConcurrencyLimitMiddleware
from segxferd.api.limits import BodyLimitMiddleware
from segxferd.api.openapi import install_openapi
from segxferd.api.origins import OriginMiddleware
from segxferd.api.parse_pool import ParsePool
from segxferd.api.problems import install_problem_handlers
from segxferd.api.request_id import RequestIdMiddleware
from segxferd.api.routes import (
    categories,
    exports,
    grasps,
    health,
    jobs,
    labels,
    meshes,
    processing,
)
from segxferd.api.security_headers import SecurityHeadersMiddleware
from segxferd.api.server_errors import ServerErrorsMiddleware
from segxferd.settings import Settings
from segxferd.store.db import make_engine, make_read_sessionmaker, make_sessionmaker, upgrade

__all__ = ["create_app"]

log = logging.getLogger(__name__)

DESCRIPTION = """\
segxfer segments categories of similar meshes into functional parts, clusters the
parts across the category and transfers parallel-jaw grasps between matching parts
(CASE 2017), keeping the provenance of every transferred grasp.

Lengths are metres. Long work (segmentation, sampling, propagation) answers
**202 Accepted** with a job: poll `GET /v1/jobs/{id}`. Errors are RFC 9457
`application/problem+json`. Lists are paged with an opaque `cursor`.
"""


def freeze_startup_objects() -> None:
    """Collect the start-up's garbage, then move every object alive (modules, the app,
    schemas: about 200,000) to the garbage collector's permanent generation.

    A full (generation 2) collection walks every tracked object: 80-100 ms in a
    started API process on the 2-core machine, a stall of every request in flight
    that set the grasp query's p99 (BENCHMARKS.md "The hot query on Postgres").
    After the freeze it walks only what was made since. ``SEGXFER_GC_FREEZE=false``
    leaves the collector as it is.
    """
    gc.collect()
    gc.freeze()
    log.debug("froze %d start-up objects out of the garbage collector", gc.get_freeze_count())


def create_app(
    settings: Settings | None = None,
    *,
    engine: Engine | None = None,
    background: Callable[[sessionmaker[Session], Settings, threading.Event], Any] | None = None,
    on_startup: Callable[[sessionmaker[Session], Settings], Any] | None = None,
    migrate: bool = True,
) -> FastAPI:
    """The API v1 application.

    Parameters
    ----------
    settings : Settings, optional
        Default: from the environment (``SEGXFER_*``).
    engine : sqlalchemy.Engine, optional
        Default: :func:`~segxferd.store.db.make_engine` on ``settings.database_url``.
    background : callable, optional
        Called with ``(session factory, settings, stop event)`` after start-up; may
        return a :class:`threading.Thread`, joined (after the event is set) on shutdown.
    on_startup : callable, optional
        Called with ``(session factory, settings)`` after the migrations, e.g. to load
        the demo category.
    migrate : bool
        Run ``alembic upgrade head`` on start (default).
    """
    settings = settings or Settings()
    owned_engine = engine is None
    engine = (
        engine
        if engine is not None
        else make_engine(
            settings.database_url,
            pool_size=settings.threads + 2,
            max_overflow=settings.threads,
            pool_pre_ping=settings.pool_pre_ping,
        )
    )
    factory = make_sessionmaker(engine)
    parse_pool = ParsePool(
        settings.parse_processes, settings.parse_seconds, settings.parse_memory_bytes
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Sync routes run in anyio's thread pool (40 threads by default); with that many
        # Python threads contending for the GIL a 2-core server got slower, not faster.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.threads
        if migrate:
            upgrade(engine)
        app.state.auth.start()  # the bootstrap key, and the access mode's log line
        if on_startup is not None:
            on_startup(factory, settings)
        stop = threading.Event()
        thread = background(factory, settings, stop) if background is not None else None
        if settings.gc_freeze:
            freeze_startup_objects()
        try:
            yield
        finally:
            if settings.gc_freeze:
                gc.unfreeze()  # collectable again (tests start many apps in one process)
            stop.set()
            if thread is not None:
                thread.join(timeout=settings.lease_seconds)
            parse_pool.close()
            if owned_engine:
                engine.dispose()

    # fastapi-offline: the same FastAPI app, with /docs and /redoc served from assets
    # shipped in the package (no CDN), so the docs work on a machine without network.
    app = FastAPIOffline(
        title="segxfer",
        version=__version__,
        summary="A grasp database with part-based grasp transfer",
        description=DESCRIPTION,
        lifespan=lifespan,
        openapi_tags=[
            {"name": "categories", "description": "Categories of similar meshes."},
            {"name": "meshes", "description": "Upload, download, segmentation, segments."},
            {"name": "grasps", "description": "Add, sample, transfer, query, provenance."},
            {"name": "labels", "description": "Task labels on grasps, affordances on clusters."},
            {"name": "jobs", "description": "Background work: progress and cancellation."},
            {"name": "exports", "description": "Exports and imports of categories and grasps."},
            {"name": "health", "description": "Liveness and readiness."},
        ],
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.factory = factory
    app.state.read_factory = make_read_sessionmaker(engine)
    app.state.auth = Authenticator(settings, factory, app.state.read_factory)
    app.state.parse_pool = parse_pool
    app.add_middleware(
        BodyLimitMiddleware,
        max_upload_bytes=settings.max_upload_bytes,
        max_json_bytes=settings.max_json_bytes,
    )
    app.add_middleware(BodyTimeoutMiddleware, idle_seconds=settings.body_timeout_seconds)
    app.add_middleware(AuthMiddleware)  # keys checked before a body is read
    app.add_middleware(OriginMiddleware, allowed=settings.allowed_origins)
    app.add_middleware(ServerErrorsMiddleware)  # a 500 is a normal response: keep-alive survives
    app.add_middleware(
        ConcurrencyLimitMiddleware,
        max_requests=settings.max_concurrent_requests,
        retry_after=settings.retry_after_seconds,
    )
    app.add_middleware(RequestIdMiddleware)  # outside the body limit: its 413 gets an id too
    app.add_middleware(SecurityHeadersMiddleware)
    install_problem_handlers(app)
    for module in (health, exports, categories, processing, meshes, grasps, labels, jobs):
        app.include_router(module.router, **({} if module is health else PROTECTED))
    install_openapi(app)
    return app
