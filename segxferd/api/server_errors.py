"""The ``500`` as an ordinary response, so a keep-alive connection survives it.

Starlette's outermost ``ServerErrorMiddleware`` sends the error handler's response and
then re-raises the exception to the server; uvicorn then drops the connection without
``Connection: close``, and a client reusing it failed its next requests. This
middleware, inside it, answers the problem (:func:`~segxferd.api.problems.
internal_error_response`) and returns normally. An exception after the response has
started is re-raised: that response is cut short, and the server must close the
connection.
"""

from __future__ import annotations

from typing import Any

from segxferd.api.problems import internal_error_response

__all__ = ["ServerErrorsMiddleware"]


class ServerErrorsMiddleware:
    """Answer an exception that escaped the app with the 500 problem, not a re-raise."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracked_send(message: dict) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked_send)
        except Exception as exc:
            if started:
                raise
            response = internal_error_response(scope, exc)
            await response(scope, receive, send)
