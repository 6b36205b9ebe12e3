"""``/healthz`` (the process is alive) and ``/readyz`` (the database answers, schema at head)."""

from __future__ import annotations

from typing import Any

from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import text

from segxferd.api.schemas import HealthOut, ReadyOut
from segxferd.errors import DatabaseNotReadyError
from segxferd.store.db import alembic_config

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthOut, summary="Liveness: the process answers")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get(
    "/readyz",
    response_model=ReadyOut,
    summary="Readiness: the database is reachable and migrated",
    responses={503: {"description": "database unreachable or not migrated"}},
)
def readyz(request: Request) -> Any:
    engine = request.app.state.engine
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
