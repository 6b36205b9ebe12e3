"""``/healthz`` (the process is alive), ``/readyz`` (the database answers, schema at head)
and ``/``, a small page for a person who opens the service in a browser: where the
interactive docs are, and how to open the 3D viewer of a category.

The viewer (:mod:`segxferd.viewer`, ``segxfer view``) is its own process, not a route:
viser serves each view on a websocket port of its own and keeps per-tab state in that
process, which would not survive the API running as several processes or replicas,
and the API does not depend on the optional ``viewer`` extra. It is a client of this
API like any other, so the page says how to start one against it.
"""

from __future__ import annotations

from html import escape
from typing import Any

import anyio
import anyio.to_thread
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, JSONResponse
from sqlalchemy import text

from segxfer import __version__
from segxferd.api.schemas import HealthOut, ReadyOut
from segxferd.errors import DatabaseNotReadyError
from segxferd.store.db import alembic_config

router = APIRouter(tags=["health"])


ROOT_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>segxfer {version}</title></head>
<body style="font-family: sans-serif; max-width: 46em; margin: 2em auto">
<h1>segxfer {version}</h1>
<p>A grasp database with part-based grasp transfer. This is its HTTP API.</p>
<ul>
<li><a href="docs">Interactive API docs</a> (<a href="openapi.json">OpenAPI document</a>)</li>
<li><a href="v1/categories">Categories</a>, <a href="v1/jobs">jobs</a>,
<a href="readyz">readiness</a></li>
</ul>
<h2>Viewer</h2>
<p>An interactive 3D view of a category: meshes coloured by cluster, segment boundaries,
grippers coloured by robustness, filters, each grasp's provenance. It is a separate
process reading this API; start it with</p>
<pre>pip install 'segxfer[viewer]'
segxfer view CATEGORY --url {base}</pre>
<p>(CATEGORY: a name or id from <a href="v1/categories">the categories</a>) and open the
address it prints, <code>http://127.0.0.1:8080</code> by default.</p>
</body></html>
"""


@router.get("/", response_class=HTMLResponse, include_in_schema=False)
def root(request: Request) -> HTMLResponse:
    base = str(request.base_url).rstrip("/")
    return HTMLResponse(ROOT_PAGE.format(version=__version__, base=escape(base)))


@router.get("/healthz", response_model=HealthOut, summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    # async: answered on the event loop, never waiting for the request thread pool
    return {"status": "ok"}


@router.get(
    "/readyz",
    response_model=ReadyOut,
    summary="Readiness: the database is reachable and migrated",
    responses={503: {"description": "database unreachable or not migrated"}},
)
async def readyz(request: Request) -> Any:
    # its own one-thread limiter: uploads filling the request thread pool cannot starve it
    state = request.app.state
    if getattr(state, "health_limiter", None) is None:
        state.health_limiter = anyio.CapacityLimiter(1)
    return await anyio.to_thread.run_sync(_ready, state.engine, limiter=state.health_limiter)


def _ready(engine: Any) -> JSONResponse:
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
            current = MigrationContext.configure(conn).get_current_revision()
    except Exception as exc:  # any driver error means not ready
        raise DatabaseNotReadyError(f"database unreachable: {type(exc).__name__}") from exc
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if current != head:
        raise DatabaseNotReadyError(f"database schema at {current}, expected {head}")
    return JSONResponse(
        {"status": "ready", "database": engine.url.get_backend_name(), "schema": head}
    )
