"""Per-request limits of the app: how many data requests run at once, how long a body
may stall.

- :class:`ConcurrencyLimitMiddleware`: at most ``max_requests`` requests in flight on
  the data routes; one more is answered ``503`` problem+json with ``Retry-After`` at
  once instead of queueing behind them. The health routes (``/healthz``, ``/readyz``)
  are not counted and never refused, so a probe answers while uploads fill the server.
- :class:`BodyTimeoutMiddleware`: a request body that sends nothing for
  ``idle_seconds`` is answered ``408`` with ``Connection: close``; a body that trickles
  is bounded by the concurrency limit it counts against.
"""

from __future__ import annotations

from typing import Any

import anyio

from segxferd.api.problems import problem_response

__all__ = ["HEALTH_PATHS", "BodyTimeoutMiddleware", "ConcurrencyLimitMiddleware"]

#: Paths answered whatever the load (the health routes).
HEALTH_PATHS = frozenset({"/healthz", "/readyz"})


class ConcurrencyLimitMiddleware:
    """Refuse a data request over ``max_requests`` in flight with ``503``."""

    def __init__(self, app: Any, max_requests: int, retry_after: int):
        self.app = app
        self.max_requests = int(max_requests)
        self.retry_after = int(retry_after)
        self.in_flight = 0

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("path") in HEALTH_PATHS:
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.max_requests:
            response = problem_response(
                503,
                "busy",
                f"{self.in_flight} requests in progress, the limit "
                "(SEGXFER_MAX_CONCURRENT_REQUESTS); retry later",
                scope.get("path", ""),
                headers={"Retry-After": str(self.retry_after)},
            )
            await response(scope, receive, send)
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1


class BodyTimeoutMiddleware:
    """Answer ``408`` when a request body stalls for ``idle_seconds``."""

    def __init__(self, app: Any, idle_seconds: float):
        self.app = app
        self.idle_seconds = float(idle_seconds)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        body_done = False
        timed_out = False
        started = False

        async def timed_receive() -> dict:
            nonlocal body_done, timed_out
            if body_done:  # after the body: waiting for a disconnect is not a stall
                return await receive()
            try:
                with anyio.fail_after(self.idle_seconds):
                    message = await receive()
            except TimeoutError:
                timed_out = True
                raise _BodyStalled() from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        def stalled() -> Any:
            return problem_response(
                408,
                "body-timeout",
                f"the request body sent nothing for {self.idle_seconds:g} s "
                "(SEGXFER_BODY_TIMEOUT_SECONDS)",
                scope.get("path", ""),
                headers={"Connection": "close"},
            )

        async def tracked_send(message: dict) -> None:
            # The route's own answer to the aborted read (FastAPI: 400 "error parsing
            # the body") is replaced by the 408.
            nonlocal started
            if timed_out:
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await stalled()(scope, receive, send)
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, timed_receive, tracked_send)
        except Exception:
            if not timed_out or started:
                raise
            started = True
            await stalled()(scope, receive, send)


class _BodyStalled(Exception):
    pass
