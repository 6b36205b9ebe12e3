"""Request ids: every response carries ``X-Request-ID``, and the log line of an
unhandled error names it, so a report of a 500 can be found in the server's log.

The id is the client's own ``X-Request-ID`` when it is 1-128 letters, digits or
``._:-`` (anything else could forge log lines or bloat them, and is replaced), else
a new random one (32 hex digits). It is kept in the request's state
(``request.state.request_id``).
"""

from __future__ import annotations

import re
import uuid
from typing import Any

__all__ = ["HEADER", "RequestIdMiddleware", "request_id"]

HEADER = "X-Request-ID"
_HEADER_KEY = HEADER.lower().encode()
_VALID = re.compile(rb"[A-Za-z0-9._:-]{1,128}")


def request_id(scope: dict[str, Any]) -> str:
    """The id of the request of ``scope``; one is made (and kept) if it has none yet."""
    state = scope.setdefault("state", {})
    if "request_id" not in state:
        state["request_id"] = uuid.uuid4().hex
    return str(state["request_id"])


class RequestIdMiddleware:
    """Give each HTTP request its id (:func:`request_id`) and every response the
    ``X-Request-ID`` header.

    The ``500`` of an unhandled error (:mod:`segxferd.api.server_errors`) is sent inside
    this middleware, so it carries the header too.
    """

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers") or []).get(_HEADER_KEY)
        if incoming is not None and _VALID.fullmatch(incoming):
            scope.setdefault("state", {})["request_id"] = incoming.decode("ascii")
        header = (_HEADER_KEY, request_id(scope).encode("ascii"))

        async def send_with_id(message: dict) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", ()), header]}
            await send(message)

        await self.app(scope, receive, send_with_id)
