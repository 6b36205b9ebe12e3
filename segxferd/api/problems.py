"""RFC 9457 problem details: every error of the API is ``application/problem+json``.

A body is ``{"type", "title", "status", "detail", "instance"}`` plus extension members
where they help (``errors`` for request validation, ``file`` for a rejected upload).
Raise :class:`Problem` in a route; the handlers below also turn the store's and the
library's typed errors into problems, so a route never formats an error itself.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = ["PROBLEM_TYPE_BASE", "Problem", "install_problem_handlers", "problem_response"]

log = logging.getLogger(__name__)

#: Base of the ``type`` URIs (documented in the README's API section).
PROBLEM_TYPE_BASE = "https://segxfer.dev/problems/"
MEDIA_TYPE = "application/problem+json"


class Problem(Exception):
    """An error answered as problem+json: ``status``, a short ``slug`` naming its type,
    a human ``detail`` and optional extension members."""

    def __init__(self, status: int, slug: str, detail: str, **extensions: Any):
        super().__init__(detail)
        self.status = int(status)
        self.slug = slug
        self.detail = detail
        self.extensions = extensions


def problem_response(
    status: int,
    slug: str,
    detail: str,
    instance: str | None = None,
    headers: dict[str, str] | None = None,
    **extensions: Any,
) -> JSONResponse:
    """The problem+json response for ``status`` with ``detail``."""
    body: dict[str, Any] = {
        "type": PROBLEM_TYPE_BASE + slug,
        "title": HTTPStatus(status).phrase,
        "status": status,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    body.update(extensions)
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for e in exc.errors():
        out.append(
            {
                "loc": [str(p) for p in e.get("loc", ())],
                "msg": e.get("msg", ""),
                "type": e.get("type", ""),
            }
        )
    return out


def install_problem_handlers(app: FastAPI) -> None:
    """Register the exception handlers that answer problem+json."""
    from sqlalchemy.exc import IntegrityError

    from segxfer.errors import MeshError
    from segxferd.store.queries import CursorError

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(
            exc.status, exc.slug, exc.detail, request.url.path, **exc.extensions
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        detail = f"{'.'.join(first['loc'])}: {first['msg']}"
        return problem_response(422, "validation", detail, request.url.path, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        slug = {404: "not-found", 405: "method-not-allowed"}.get(exc.status_code, "http")
        return problem_response(
            exc.status_code,
            slug,
            str(exc.detail),
            request.url.path,
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(LookupError)
    async def _missing(request: Request, exc: LookupError) -> JSONResponse:
        return problem_response(404, "not-found", str(exc), request.url.path)

    @app.exception_handler(MeshError)
    async def _mesh(request: Request, exc: MeshError) -> JSONResponse:
        return problem_response(422, "invalid-mesh", str(exc), request.url.path)

    @app.exception_handler(CursorError)
    async def _cursor(request: Request, exc: CursorError) -> JSONResponse:
        return problem_response(400, "invalid-cursor", str(exc), request.url.path)

    @app.exception_handler(IntegrityError)
    async def _conflict(request: Request, exc: IntegrityError) -> JSONResponse:
        log.info("integrity error on %s: %s", request.url.path, exc.orig)
        return problem_response(
            409, "conflict", "the request conflicts with stored data", request.url.path
        )

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(500, "internal", "internal server error", request.url.path)
