"""Security headers on every response.

- ``X-Content-Type-Options: nosniff``: a browser never runs a downloaded mesh or a JSON
  answer as something else;
- ``X-Frame-Options: DENY`` and CSP ``frame-ancestors 'none'``: no page frames the API;
- ``Referrer-Policy: no-referrer``;
- ``Content-Security-Policy``: only the service's own scripts, styles and images (the
  Swagger UI and ReDoc assets are served by the app itself, ``fastapi-offline``), plus
  the inline script that starts each docs page, ReDoc's web worker (``blob:``) and its
  inline styles; no plugin, no form posting elsewhere;
- ``Cache-Control: no-store`` on JSON and problem+json answers (they describe changing
  state, and may be private), unless a route set its own.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CONTENT_SECURITY_POLICY", "SecurityHeadersMiddleware"]

CONTENT_SECURITY_POLICY = (
    "default-src 'self'; "
    "script-src 'self' 'unsafe-inline'; "
    "style-src 'self' 'unsafe-inline'; "
    "img-src 'self' data:; "
    "font-src 'self' data:; "
    "worker-src 'self' blob:; "
    "connect-src 'self'; "
    "object-src 'none'; "
    "base-uri 'self'; "
    "form-action 'self'; "
    "frame-ancestors 'none'"
)

_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
]
_JSON_TYPES = (b"application/json", b"application/problem+json")


class SecurityHeadersMiddleware:
    """Add the security headers (and ``no-store`` on JSON) to every HTTP response."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", ()))
                names = {name.lower() for name, _ in headers}
                extra = [h for h in _HEADERS if h[0] not in names]
                content_type = next((v for n, v in headers if n.lower() == b"content-type"), b"")
                if b"cache-control" not in names and content_type.startswith(_JSON_TYPES):
                    extra.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers + extra}
            await send(message)

        await self.app(scope, receive, send_with_headers)
