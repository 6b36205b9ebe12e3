"""Request body limits enforced before a route reads the body.

Two caps: a multipart upload to an upload route (mesh files, an import) may be up
to ``SEGXFER_MAX_UPLOAD_BYTES``; every other body — JSON above all, which a route
buffers whole before validating it — up to ``SEGXFER_MAX_JSON_BYTES`` (about 1 MiB).
"""

from __future__ import annotations

import json
import re
from typing import Any

from segxferd.api.problems import MEDIA_TYPE, PROBLEM_TYPE_BASE
from segxferd.errors import TooLargeError

__all__ = ["UPLOAD_ROUTES", "BodyLimitMiddleware"]

#: The ``(method, path)`` patterns whose multipart bodies get the upload cap.
UPLOAD_ROUTES: tuple[tuple[str, re.Pattern[str]], ...] = (
    ("POST", re.compile(r"/v1/categories/[^/]+/meshes")),
    ("POST", re.compile(r"/v1/categories/import")),
    ("POST", re.compile(r"/v1/meshes/[^/]+/grasps/import")),
)


def _is_upload(scope: dict) -> bool:
    content_type = dict(scope.get("headers") or []).get(b"content-type", b"")
    if not content_type.lower().startswith(b"multipart/form-data"):
        return False
    method, path = scope.get("method", ""), scope.get("path", "")
    return any(method == m and pattern.fullmatch(path) for m, pattern in UPLOAD_ROUTES)


class BodyLimitMiddleware:
    """Answer ``413`` problem+json when a request body exceeds its cap.

    ``max_upload_bytes`` for a multipart body to one of :data:`UPLOAD_ROUTES`,
    ``max_json_bytes`` for any other. A declared ``Content-Length`` over the cap is
    refused before any byte is read; a chunked body is counted as it streams and cut
    off at the cap (nothing of it reaches a route, so nothing is stored).
    """

    def __init__(self, app: Any, max_upload_bytes: int, max_json_bytes: int):
        self.app = app
        self.max_upload_bytes = int(max_upload_bytes)
        self.max_json_bytes = int(max_json_bytes)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if _is_upload(scope):
            limit, setting = self.max_upload_bytes, "SEGXFER_MAX_UPLOAD_BYTES"
        else:
            limit, setting = self.max_json_bytes, "SEGXFER_MAX_JSON_BYTES"
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await _refuse(scope, send, int(declared), limit, setting)
            return
        seen = 0
        too_big = False
        refused = False
        started = False  # the app's response began before the body went over

        async def counted_receive() -> dict:
            nonlocal seen, too_big
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    too_big = True
                    raise _BodyTooLarge()
            return message

        async def guarded_send(message: dict) -> None:
            # Once the body is over the cap, whatever the app answers (FastAPI turns a
            # failed body read into a 400) is replaced by the 413.
            nonlocal refused, started
            if too_big and not started:
                if not refused and message["type"] == "http.response.start":
                    refused = True
                    await _refuse(scope, send, seen, limit, setting)
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted_receive, guarded_send)
        except _BodyTooLarge:
            pass
        except Exception:
            if not too_big:
                raise
        if too_big and not refused and not started:
            await _refuse(scope, send, seen, limit, setting)


async def _refuse(scope: dict, send: Any, size: int, limit: int, setting: str) -> None:
    body = json.dumps(
        {
            "type": PROBLEM_TYPE_BASE + TooLargeError.slug,
            "title": "Content Too Large",
            "status": 413,
            "detail": f"request body of {size} bytes or more exceeds the limit of "
            f"{limit} bytes ({setting})",
            "instance": scope.get("path", ""),
        }
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 413,
            "headers": [
                (b"content-type", MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class _BodyTooLarge(Exception):
    pass
