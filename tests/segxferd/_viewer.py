"""A real service for the viewer tests: uvicorn serving ``create_service`` (API and
in-process worker) on a SQLite file, with the demo category processed.

``demo_api`` (module scope) yields a :class:`~segxferd.client.Client` of it and the
demo category's id once its jobs are done; the viewer reads it over HTTP like any
client. The service requires API keys (its bootstrap key, :data:`API_KEY`, which the
client sends), so the viewer is tested against a keyed service. ``demo_viewer`` (module scope) is a :class:`~segxferd.viewer.Viewer` of it on a
free port, stopped afterwards (skipped when viser is not installed).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest
import uvicorn

from segxferd.client import Client
from segxferd.demo import DEMO_CATEGORY
from segxferd.service import create_service
from segxferd.settings import Settings

__all__ = ["API_KEY", "demo_api", "demo_viewer"]

#: The admin key the viewer tests' service is started with (SEGXFER_BOOTSTRAP_KEY).
API_KEY = "sgx_0123456789ab_" + "v" * 43

#: Seconds the demo may take to be processed on a loaded machine.
READY_TIMEOUT = 300


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def demo_api(tmp_path_factory) -> Iterator[tuple[Client, int]]:
    tmp = tmp_path_factory.mktemp("viewer-service")
    settings = Settings(
        data_dir=tmp, database_url=f"sqlite:///{tmp}/db.sqlite", auth="keys", bootstrap_key=API_KEY
    )
    app = create_service(settings, worker=True, demo=True)
    port = _free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name="viewer-test-api", daemon=True)
    thread.start()
    api = Client(f"http://127.0.0.1:{port}", api_key=API_KEY)
    try:
        deadline = time.monotonic() + READY_TIMEOUT
        category = None
        while time.monotonic() < deadline:
            if server.started:
                found = [c for c in api.categories() if c.name == DEMO_CATEGORY]
                category = found[0] if found else None
                counts = category.counts if category else None
                if category is not None and category.status == "failed":
                    pytest.fail(f"the demo category failed: {category.error}")
                if (
                    counts is not None
                    and category.status == "ready"
                    and counts.active_jobs == 0
                    and counts.transferred_grasps > 0
                ):
                    break
            time.sleep(0.5)
        else:
            pytest.fail(f"the demo was not processed within {READY_TIMEOUT} s: {category}")
        yield api, category.id
    finally:
        api.close()
        server.should_exit = True
        thread.join(timeout=30)


@pytest.fixture(scope="module")
def demo_viewer(demo_api):
    viewer = pytest.importorskip("segxferd.viewer", reason="viser is not installed")
    api, category_id = demo_api
    view = viewer.Viewer(api, category_id, port=_free_port())
    try:
        yield view
    finally:
        view.stop()
