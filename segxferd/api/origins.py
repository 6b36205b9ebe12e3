"""Origin checks: a browser page of another site may not change anything here.

A browser sends ``Origin`` on every cross-origin request and on same-origin unsafe
ones. :class:`OriginMiddleware` answers ``403`` (problem+json, type ``cross-origin``)
to a ``POST``, ``PUT``, ``PATCH`` or ``DELETE`` whose ``Origin`` is neither the
service's own (the scheme of the connection and the ``Host`` header, default ports
dropped) nor one of ``SEGXFER_ALLOWED_ORIGINS``. A request without ``Origin`` (curl,
the Python client, the viewer, which is a server-side client of this API) is not a
browser page's and passes; reads pass too — without CORS headers a page of another
site cannot read the answer. Behind a TLS-terminating proxy the service sees
``http``: list the public ``https://…`` origin in ``SEGXFER_ALLOWED_ORIGINS`` (or run
uvicorn with ``--proxy-headers``).
"""

from __future__ import annotations

from collections.abc import Iterable, MutableMapping
from typing import Any

from segxferd.api.auth import Receive, Send, error_response, header_value
from segxferd.errors import CrossOriginError

__all__ = ["SAFE_METHODS", "OriginMiddleware", "normalize_origin"]

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
_DEFAULT_PORTS = {"http": "80", "https": "443"}


def normalize_origin(origin: str) -> str:
    """``scheme://host[:port]`` lower-cased, without a trailing ``/`` or a default port."""
    origin = origin.strip().rstrip("/").lower()
    scheme, sep, rest = origin.partition("://")
    if sep and rest.endswith(":" + _DEFAULT_PORTS.get(scheme, "-")):
        rest = rest.rsplit(":", 1)[0]
    return f"{scheme}{sep}{rest}"


class OriginMiddleware:
    """Refuse unsafe requests from other origins (see the module docstring)."""

    def __init__(self, app: Any, allowed: Iterable[str] = ()) -> None:
        self.app = app
        self.allowed = frozenset(normalize_origin(o) for o in allowed)

    async def __call__(self, scope: MutableMapping[str, Any], receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] not in SAFE_METHODS:
            origin = header_value(scope, b"origin")
            if origin is not None and not self._allowed(origin, scope):
                await error_response(CrossOriginError(origin[:200]), scope)(scope, receive, send)
                return
        await self.app(scope, receive, send)

    def _allowed(self, origin: str, scope: MutableMapping[str, Any]) -> bool:
        origin = normalize_origin(origin)
        if origin in self.allowed:
            return True
        host = header_value(scope, b"host")
        return host is not None and origin == normalize_origin(f"{scope['scheme']}://{host}")
