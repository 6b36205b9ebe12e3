"""CPU and wall time per grasp query of the whole ASGI app, without HTTP.

The app (every middleware, FastAPI, the route, the store) is driven in-process, one
request after another, so the figure is the service's own cost per request, apart
from uvicorn and from any load generator: what ``benchmarks/api.py``'s open-loop
latency is made of. Use a store populated by ``benchmarks/api.py --reuse-store DIR``.

    python benchmarks/query_cpu.py --url sqlite:////tmp/stores/bench_100000.db
    python benchmarks/query_cpu.py --url postgresql+psycopg://postgres@127.0.0.1/segxfer_bench_100000
    python benchmarks/query_cpu.py --url ... --path /healthz --query ""
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import tempfile
import time


async def _one(app, path: str, query: str, headers: list) -> tuple[int, bytes]:
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": query.encode(),
        "root_path": "",
        "headers": headers,
        "client": ("127.0.0.1", 1),
        "server": ("127.0.0.1", 80),
    }
    status, body = 0, []

    async def receive() -> dict:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]
        else:
            body.append(message.get("body", b""))

    await app(scope, receive, send)
    return status, b"".join(body)


async def measure(args) -> dict:
    from segxferd.service import create_service

    app = create_service(worker=False)
    rng = random.Random(0)
    headers = [(b"host", b"127.0.0.1")]
    async with app.router.lifespan_context(app):
        for _ in range(200):  # warm up: connections, prepared statements, caches
            status, body = await _one(
                app, args.path.format(m=rng.randint(1, 20)), args.query, headers
            )
            if status != 200:
                raise RuntimeError(f"{args.path}: {status} {body[:200]!r}")
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.requests):
            await _one(app, args.path.format(m=rng.randint(1, 20)), args.query, headers)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "wall_ms": wall * 1e3 / args.requests,
        "cpu_ms": cpu * 1e3 / args.requests,
        "bytes": len(body),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", required=True, help="a store populated by benchmarks/api.py")
    p.add_argument("--requests", type=int, default=3000)
    p.add_argument("--path", default="/v1/meshes/{m}/grasps", help="{m}: a random mesh id 1-20")
    p.add_argument("--query", default="label=pour&limit=50")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["SEGXFER_DATABASE_URL"] = args.url
        os.environ.setdefault("SEGXFER_DATA_DIR", tmp)
        r = asyncio.run(measure(args))
    print(
        f"{args.path}?{args.query}: {r['cpu_ms']:.3f} ms CPU, {r['wall_ms']:.3f} ms wall "
        f"per request ({args.requests} requests, {r['bytes']} bytes each)"
    )


if __name__ == "__main__":
    main()
