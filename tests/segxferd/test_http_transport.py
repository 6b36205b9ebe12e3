"""HTTP transport behaviour on a real uvicorn server (``tests/segxferd/_server.py``,
configured as ``segxfer serve`` configures it): a 500 keeps the connection usable;
the health routes answer while the request threads are all busy; the data-route
concurrency limit answers 503 problem+json with ``Retry-After``; a request head that
trickles is cut off, one that is too large is 431; a stalled body is 408.

Every wait is bounded by a socket or client timeout that only a failure reaches.
"""

from __future__ import annotations

import http.client
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from fastapi import FastAPI

from segxferd.api.app import create_app
from tests.segxferd._apihelpers import make_settings
from tests.segxferd._server import free_port, serving

PROBLEM = "application/problem+json"
#: Failure bound of every wait below: nothing should take near this long.
BOUND = 20.0


def _app(tmp_path: Path, **overrides) -> tuple[FastAPI, dict]:
    settings = make_settings(tmp_path, **overrides)
    app = create_app(settings)
    held = {"entered": threading.Semaphore(0), "release": threading.Event()}

    @app.get("/v1/test/boom")
    def boom() -> None:
        raise RuntimeError("a bug")

    @app.get("/v1/test/slow")
    def slow() -> dict:
        held["entered"].release()
        held["release"].wait(BOUND)
        return {"ok": True}

    return app, held


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, dict]]:
    app, held = _app(
        tmp_path,
        threads=2,
        max_concurrent_requests=2,
        header_timeout_seconds=1.0,
        body_timeout_seconds=1.0,
        max_header_bytes=4096,
    )
    with serving(app, app.state.settings) as url:
        try:
            yield url, held
        finally:
            held["release"].set()


def _hostport(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    return parts.hostname, parts.port


def test_a_500_keeps_the_connection_usable(server) -> None:
    url, _ = server
    conn = http.client.HTTPConnection(*_hostport(url), timeout=BOUND)
    conn.request("GET", "/v1/test/boom")
    resp = conn.getresponse()
    body = resp.read()
    assert resp.status == 500 and resp.getheader("content-type") == PROBLEM, body
    assert resp.getheader("x-request-id") and b"a bug" not in body
    sock = conn.sock
    kept = resp.getheader("connection", "").lower() != "close"
    assert kept, "the 500 closes the connection"
    for _ in range(20):  # the same socket answers every following request
        conn.request("GET", "/healthz")
        ok = conn.getresponse()
        assert ok.status == 200 and ok.read() == b'{"status":"ok"}'
        assert conn.sock is sock
    conn.close()


def test_health_answers_while_the_request_threads_are_busy(server) -> None:
    url, held = server
    slow = [
        threading.Thread(target=httpx.get, args=(url + "/v1/test/slow",), kwargs={"timeout": BOUND})
        for _ in range(2)
    ]
    for t in slow:
        t.start()
    try:
        for _ in slow:  # both request threads (SEGXFER_THREADS=2) are held in the route
            assert held["entered"].acquire(timeout=BOUND)
        with httpx.Client(base_url=url, timeout=BOUND) as client:
            assert client.get("/healthz").json() == {"status": "ok"}
            ready = client.get("/readyz")
            assert ready.status_code == 200 and ready.json()["status"] == "ready"
            busy = client.get("/v1/categories")  # a third data request: over the limit of 2
            assert busy.status_code == 503, busy.text
            assert busy.headers["content-type"] == PROBLEM
            assert busy.headers["retry-after"] == "5"
            assert busy.json()["type"].endswith("/busy")
    finally:
        held["release"].set()
        for t in slow:
            t.join(BOUND)
    with httpx.Client(base_url=url, timeout=BOUND) as client:
        assert client.get("/v1/categories").status_code == 200


def _read_all(sock: socket.socket) -> bytes:
    out = b""
    while chunk := sock.recv(65536):
        out += chunk
    return out


def test_trickling_request_heads_are_cut_off(server) -> None:
    url, _ = server
    socks = [socket.create_connection(_hostport(url), timeout=BOUND) for _ in range(50)]
    try:
        for s in socks:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # the head never ends
        for s in socks:
            assert _read_all(s) == b""  # closed by the server, before the socket timeout
    finally:
        for s in socks:
            s.close()
    # a connection that opens and sends nothing is closed too
    with socket.create_connection(_hostport(url), timeout=BOUND) as s:
        assert _read_all(s) == b""


def test_an_oversized_request_head_is_431(server) -> None:
    url, _ = server
    with socket.create_connection(_hostport(url), timeout=BOUND) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 8000 + b"\r\n\r\n")
        answer = _read_all(s)
    assert answer.startswith(b"HTTP/1.1 431 "), answer[:200]
    assert b"SEGXFER_MAX_HEADER_BYTES" in answer


def test_a_stalled_body_is_408(server) -> None:
    url, _ = server
    with socket.create_connection(_hostport(url), timeout=BOUND) as s:
        s.sendall(
            b"POST /v1/categories HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b'Content-Length: 100\r\n\r\n{"name": '
        )
        answer = _read_all(s)
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408 "), answer[:300]
    assert b"content-type: application/problem+json" in head.lower()
    assert b"connection: close" in head.lower()
    assert b"SEGXFER_BODY_TIMEOUT_SECONDS" in body


def test_a_keep_alive_connection_then_idle_is_closed(tmp_path: Path) -> None:
    app, _ = _app(tmp_path, keep_alive_seconds=1)
    with serving(app, app.state.settings) as url:
        conn = http.client.HTTPConnection(*_hostport(url), timeout=BOUND)
        conn.request("GET", "/healthz")
        assert conn.getresponse().read() == b'{"status":"ok"}'
        assert conn.sock.recv(1) == b""  # closed by the server once idle
        conn.close()


def test_segxfer_serve_applies_the_transport_limits(tmp_path: Path) -> None:
    """The command itself (not only this module's server) cuts off a trickling head."""
    port = free_port()
    env = {
        **os.environ,
        "SEGXFER_DATABASE_URL": f"sqlite:///{tmp_path / 'serve.db'}",
        "SEGXFER_DATA_DIR": str(tmp_path),
        "SEGXFER_HEADER_TIMEOUT_SECONDS": "1",
    }
    argv = [sys.executable, "-m", "segxferd.cli", "serve", "--port", str(port), "--no-worker"]
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=BOUND) as client:
            for _ in range(int(BOUND * 10)):
                try:
                    if client.get("/healthz").status_code == 200:
                        break
                except httpx.TransportError:
                    threading.Event().wait(0.1)
            else:
                raise AssertionError((tmp_path / "serve.log").read_text())
            assert client.get("/healthz").headers["x-content-type-options"] == "nosniff"
        with socket.create_connection(("127.0.0.1", port), timeout=BOUND) as s:
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            assert _read_all(s) == b""
    finally:
        proc.terminate()
        proc.wait(BOUND)
        log.close()


@pytest.mark.parametrize("freeze", [True, False])
def test_start_up_objects_are_frozen_out_of_the_collector_while_serving(
    tmp_path: Path, freeze: bool
) -> None:
    """SEGXFER_GC_FREEZE: a full collection does not walk the start-up's objects while
    the app serves (a stall of every request in flight otherwise); they are
    collectable again after shutdown."""
    import gc

    from fastapi.testclient import TestClient

    before = gc.get_freeze_count()  # another app of this process may be serving
    app = create_app(make_settings(tmp_path, gc_freeze=freeze))
    with TestClient(app) as client:
        assert client.get("/healthz").status_code == 200
        frozen = gc.get_freeze_count()
    if freeze:
        assert frozen > max(before, 10_000)
        assert gc.get_freeze_count() == 0
    else:
        assert frozen == before
