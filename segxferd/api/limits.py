"""Request body limits enforced before a route reads the body."""

from __future__ import annotations

import json
from typing import Any

from segxferd.api.problems import MEDIA_TYPE, PROBLEM_TYPE_BASE
from segxferd.errors import TooLargeError

__all__ = ["BodyLimitMiddleware"]


class BodyLimitMiddleware:
    """Answer ``413`` problem+json when a request body exceeds ``max_bytes``.

    A declared ``Content-Length`` over the limit is refused before any byte is read;
    a chunked body is counted as it streams and cut off at the limit (nothing of it
    reaches a route, so nothing is stored).
    """

    def __init__(self, app: Any, max_bytes: int):
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(scope, send, int(declared))
            return
        seen = 0
        too_big = False
        response_started = False

        async def counted_receive() -> dict:
            nonlocal seen, too_big
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    too_big = True
                    raise _BodyTooLarge()
            return message

        async def tracked_send(message: dict) -> None:
            # The route's own answer to the cut-off body (FastAPI: 400 "error parsing
            # the body") is replaced by the 413.
            nonlocal response_started
            if too_big:
                if message["type"] == "http.response.start" and not response_started:
                    response_started = True
                    await self._refuse(scope, send, seen)
                return
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except _BodyTooLarge:
            if not response_started:
                await self._refuse(scope, send, seen)
        except Exception:
            if too_big and not response_started:
                await self._refuse(scope, send, seen)
            else:
                raise

    async def _refuse(self, scope: dict, send: Any, size: int) -> None:
        body = json.dumps(
            {
                "type": PROBLEM_TYPE_BASE + TooLargeError.slug,
                "title": "Content Too Large",
                "status": 413,
                "detail": f"request body of {size} bytes or more exceeds the limit of "
                f"{self.max_bytes} bytes (SEGXFER_MAX_UPLOAD_BYTES)",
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
