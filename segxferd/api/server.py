"""The HTTP server's transport limits: how ``segxfer serve`` runs uvicorn.

uvicorn bounds an idle keep-alive connection (``timeout_keep_alive``) and the number of
connections (``limit_concurrency``, answered with a plain 503), but it has no deadline
for a request's head: a client sending its headers a byte at a time held a connection
for as long as it liked, and a thousand such clients held a thousand. The protocol made
here (:func:`bounded_protocol`, uvicorn's httptools protocol) closes a connection whose
request line and headers are not complete ``header_timeout_seconds`` after it opened or
after its previous response, and answers ``431`` to a head larger than
``max_header_bytes``. Body reads are bounded by the app
(:class:`segxferd.api.http_limits.BodyTimeoutMiddleware`).
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from segxferd.settings import Settings

__all__ = ["bounded_protocol", "uvicorn_config"]

log = logging.getLogger(__name__)


def bounded_protocol(header_timeout: float, max_header_bytes: int) -> type[asyncio.Protocol]:
    """uvicorn's httptools protocol with a request-head deadline and size cap."""

    class BoundedHttpToolsProtocol(HttpToolsProtocol):
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            self._head_timer: asyncio.TimerHandle | None = None
            self._head_bytes = 0
            self._head_too_large = False
            super().connection_made(transport)
            self._arm_head_timer()

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(header_timeout, self._head_timed_out)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if not self.transport.is_closing():
                log.info(
                    "closing a connection from %s: request head not complete in %g s",
                    self.client,
                    header_timeout,
                )
                self.transport.close()

        def on_message_begin(self) -> None:
            self._head_bytes = 0
            super().on_message_begin()

        def on_url(self, url: bytes) -> None:
            self._count_head(len(url))
            super().on_url(url)

        def on_header(self, name: bytes, value: bytes) -> None:
            self._count_head(len(name) + len(value) + 4)
            super().on_header(name, value)

        def _count_head(self, n: int) -> None:
            self._head_bytes += n
            if self._head_bytes > max_header_bytes:
                self._head_too_large = True
                raise ValueError("request head too large")  # parser → send_400_response

        def send_400_response(self, msg: str) -> None:
            if not self._head_too_large:
                super().send_400_response(msg)
                return
            body = (
                f"request line and headers over {max_header_bytes} bytes (SEGXFER_MAX_HEADER_BYTES)"
            ).encode()
            self.transport.write(
                b"HTTP/1.1 431 Request Header Fields Too Large\r\n"
                b"content-type: text/plain; charset=utf-8\r\n"
                b"content-length: " + str(len(body)).encode() + b"\r\n"
                b"connection: close\r\n\r\n" + body
            )
            self.transport.close()

        def on_headers_complete(self) -> None:
            self._cancel_head_timer()
            super().on_headers_complete()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and not self.pipeline:
                self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            super().connection_lost(exc)

    return BoundedHttpToolsProtocol


def uvicorn_config(app: Any, settings: Settings, **kwargs: Any) -> uvicorn.Config:
    """The uvicorn configuration of ``app`` with the transport limits of ``settings``
    (``SEGXFER_HEADER_TIMEOUT_SECONDS``, ``SEGXFER_MAX_HEADER_BYTES``,
    ``SEGXFER_KEEP_ALIVE_SECONDS``, ``SEGXFER_MAX_CONNECTIONS``); ``kwargs`` (host, port,
    log_level …) go to :class:`uvicorn.Config`."""
    return uvicorn.Config(
        app,
        http=bounded_protocol(settings.header_timeout_seconds, settings.max_header_bytes),
        timeout_keep_alive=settings.keep_alive_seconds,
        limit_concurrency=settings.max_connections,
        **kwargs,
    )
