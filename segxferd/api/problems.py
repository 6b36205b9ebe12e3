"""RFC 9457 problem details: every error of the API is ``application/problem+json``.

A body is ``{"type", "title", "status", "detail", "instance"}`` plus extension members
where they help (``errors`` for request validation, ``file`` for a rejected upload).
A route or the store raises a :class:`segxferd.errors.ServiceError`; one handler here
answers every one with its status and type, so a route never formats an error itself.
A database that cannot answer (down, unreachable, locked) is ``503`` with
``Retry-After``, as is every 503 service error. Anything else that escapes a route is a
bug: ``500``, logged with the request id (:mod:`segxferd.api.request_id`), which the
body names as ``request_id``; it is sent as an ordinary response
(:mod:`segxferd.api.server_errors`), so the connection stays usable.
"""

from __future__ import annotations

import logging
from http import HTTPStatus
from typing import Any

import psycopg
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy import exc as sa_exc
from starlette.exceptions import HTTPException as StarletteHTTPException

from segxferd.api.request_id import request_id
from segxferd.errors import DatabaseNotReadyError, ServiceError

__all__ = [
    "DATABASE_UNAVAILABLE",
    "PROBLEM_TYPE_BASE",
    "install_problem_handlers",
    "internal_error_response",
    "problem_response",
    "retry_after_seconds",
]

log = logging.getLogger(__name__)

#: Base of the ``type`` URIs (documented in the README's API section).
PROBLEM_TYPE_BASE = "https://segxfer.dev/problems/"
MEDIA_TYPE = "application/problem+json"
DEFAULT_RETRY_AFTER = 5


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


def _message(error: dict[str, Any]) -> str:
    """A validation error's message in the field's terms: pydantic's own wording, or
    the reason our validator gave without Python's exception name (``Value error,``,
    ``Assertion failed,``)."""
    kind = error.get("type", "")
    msg = str(error.get("msg", ""))
    if kind == "value_error":
        return msg.removeprefix("Value error, ")
    if kind == "assertion_error":
        return "is invalid"
    return msg


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for e in exc.errors():
        out.append(
            {
                "loc": [str(p) for p in e.get("loc", ())],
                "msg": _message(e),
                "type": e.get("type", ""),
            }
        )
    return out


def install_problem_handlers(app: FastAPI) -> None:
    """Register the exception handlers that answer problem+json.

    The library's errors (:class:`segxfer.errors.MeshError` ...) and the database's
    (:class:`sqlalchemy.exc.IntegrityError`) have no handler: a route converts the
    ones it expects into a :class:`ServiceError` where it knows what they mean (the
    uploaded file a mesh error names, the unique category name), and one it did not
    expect — a stored mesh that no longer loads, a constraint a bug broke — is a 500.
    """

    @app.exception_handler(ServiceError)
    async def _service(request: Request, exc: ServiceError) -> JSONResponse:
        headers = dict(getattr(exc, "headers", None) or {})  # a 401's WWW-Authenticate
        if exc.status == 503:
            headers["Retry-After"] = str(retry_after_seconds(request))
        return problem_response(
            exc.status,
            exc.slug,
            exc.detail,
            request.url.path,
            headers=headers,
            **exc.extensions,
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

    for cls in DATABASE_UNAVAILABLE:
        app.add_exception_handler(cls, _database_unavailable)


#: Driver and pool errors that mean the database cannot answer now (down, restarting,
#: unreachable, locked, pool exhausted): a ``503`` with ``Retry-After``, not a 500.
DATABASE_UNAVAILABLE: tuple[type[Exception], ...] = (
    sa_exc.OperationalError,
    sa_exc.InterfaceError,
    sa_exc.DisconnectionError,
    sa_exc.TimeoutError,
    psycopg.OperationalError,
    psycopg.InterfaceError,
)


def retry_after_seconds(request: Request) -> int:
    """The ``Retry-After`` of a 503 (``SEGXFER_RETRY_AFTER_SECONDS``, default 5)."""
    settings = getattr(request.app.state, "settings", None)
    return int(getattr(settings, "retry_after_seconds", DEFAULT_RETRY_AFTER))


async def _database_unavailable(request: Request, exc: Exception) -> JSONResponse:
    log.warning(
        "database unavailable on %s %s: %s",
        request.method,
        request.url.path,
        type(exc).__name__,
        exc_info=exc,
    )
    return problem_response(
        503,
        DatabaseNotReadyError.slug,
        f"database unavailable ({type(exc).__name__}); retry later",
        request.url.path,
        headers={"Retry-After": str(retry_after_seconds(request))},
    )


def internal_error_response(scope: dict[str, Any], exc: BaseException) -> JSONResponse:
    """The ``500`` problem for ``exc`` that escaped a route, logged with the request id.

    Sent by :class:`segxferd.api.server_errors.ServerErrorsMiddleware` as an ordinary
    response, so the server keeps the connection usable; it passes through
    :class:`~segxferd.api.request_id.RequestIdMiddleware`, which adds the header.
    """
    rid = request_id(scope)
    path = scope.get("path", "")
    log.error(
        "unhandled error on %s %s (request %s)",
        scope.get("method", ""),
        path,
        rid,
        exc_info=exc,
        extra={"request_id": rid},
    )
    return problem_response(
        500,
        "internal",
        "internal server error",
        path,
        request_id=rid,
    )
