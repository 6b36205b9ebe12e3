"""Slow clients against a real ``segxfer serve``: ``--clients`` connections (default
1,000) each trickling its request head one byte a second, never finishing it, while
a probe asks ``/healthz`` once a second. Prints, each second, how many of the slow
connections the server still holds and the probe's latency; the run ends when the
server has closed all of them or after ``--seconds`` (default 30).

Before issue 14 every such connection was held as long as the client liked (60 s and
more); with ``SEGXFER_HEADER_TIMEOUT_SECONDS`` (default 10) each is closed that long
after it opened.

    python benchmarks/slow_clients.py --clients 1000
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import socket
import subprocess
import sys
import tempfile
import time

import httpx

log = logging.getLogger("slow_clients")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _trickle(port: int, open_set: set[int], i: int, stop: asyncio.Event) -> None:
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    except OSError:
        return
    open_set.add(i)
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 100
    try:
        for byte in head:
            if stop.is_set():
                break
            writer.write(bytes([byte]))
            await writer.drain()
            try:
                if await asyncio.wait_for(reader.read(1), timeout=1.0) == b"":
                    break  # closed by the server
            except TimeoutError:
                pass
    except OSError:
        pass
    finally:
        open_set.discard(i)
        writer.close()


async def _run(port: int, clients: int, seconds: float) -> None:
    open_set: set[int] = set()
    stop = asyncio.Event()
    tasks = [asyncio.create_task(_trickle(port, open_set, i, stop)) for i in range(clients)]
    start = time.perf_counter()
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=10) as probe:
        while time.perf_counter() - start < seconds:
            await asyncio.sleep(1.0)
            t0 = time.perf_counter()
            try:
                status = (await probe.get("/healthz")).status_code
            except httpx.HTTPError as exc:
                status = type(exc).__name__
            ms = (time.perf_counter() - t0) * 1000
            log.info(
                "t=%4.1f s: %4d slow connections held; /healthz %s in %.1f ms",
                time.perf_counter() - start,
                len(open_set),
                status,
                ms,
            )
            if not open_set:
                break
    stop.set()
    await asyncio.gather(*tasks, return_exceptions=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--clients", type=int, default=1000)
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = {
            **os.environ,
            "SEGXFER_DATABASE_URL": f"sqlite:///{tmp}/slow.db",
            "SEGXFER_DATA_DIR": tmp,
            "SEGXFER_MAX_CONNECTIONS": str(args.clients + 100),
        }
        argv_serve = [sys.executable, "-m", "segxferd.cli", "serve", "--port", str(port)]
        server = subprocess.Popen(
            [*argv_serve, "--log-level", "warning"],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            for _ in range(300):
                try:
                    if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            asyncio.run(_run(port, args.clients, args.seconds))
        finally:
            server.terminate()
            server.wait(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
