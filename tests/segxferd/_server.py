"""A real uvicorn server on a free loopback port, in a thread of the test process.

:func:`serving` runs an ASGI app the way ``segxfer serve`` does (the same
:func:`segxferd.api.server.uvicorn_config`), so transport behaviour (keep-alive after
errors, timeouts, the concurrency limit) is tested on the real server, not on
Starlette's TestClient.
"""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import uvicorn

from segxferd.api.server import uvicorn_config
from segxferd.settings import Settings

__all__ = ["free_port", "serving"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serving(app: Any, settings: Settings, **overrides: Any) -> Iterator[str]:
    """Serve ``app`` on 127.0.0.1 until the block ends; yields the base URL."""
    port = free_port()
    config = uvicorn_config(app, settings, host="127.0.0.1", port=port, log_level="warning")
    for key, value in overrides.items():
        setattr(config, key, value)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    started = threading.Event()
    for _ in range(600):
        if server.started:
            started.set()
            break
        if not thread.is_alive():
            break
        threading.Event().wait(0.05)
    if not started.is_set():
        server.should_exit = True
        thread.join(10)
        raise RuntimeError(f"uvicorn did not start on port {port}")
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)
