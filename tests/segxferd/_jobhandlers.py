"""Job handlers for tests/segxferd/test_job_limits.py, run in the worker's child
processes (which import this module to find them: it imports little, so a child starts
fast). Each writes its pid to the payload's ``pid_file`` first."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from segxferd.workers.handlers import make_handlers
from segxferd.workers.queue import Handler, JobContext

__all__ = ["test_handlers"]


def _write_pid(ctx: JobContext) -> None:
    Path(ctx.payload["pid_file"]).write_text(str(os.getpid()))


def _sleep(ctx: JobContext) -> dict[str, Any]:
    """Writes its pid, then sleeps without ever reporting progress (stuck geometry)."""
    _write_pid(ctx)
    while True:
        time.sleep(0.05)


def _hog(ctx: JobContext) -> dict[str, Any]:
    """Allocates (and touches) ``mib`` MiB."""
    _write_pid(ctx)
    block = np.ones(ctx.payload["mib"] * 1024 * 1024 // 8)
    return {"sum": float(block.sum())}


def _segv(ctx: JobContext) -> dict[str, Any]:
    _write_pid(ctx)
    os.kill(os.getpid(), signal.SIGSEGV)
    return {}


def _chunked(ctx: JobContext) -> dict[str, Any]:
    """A bulk job of ``n`` chunks of ``seconds`` each, each chunk a line ``"<index> <pid>"``
    appended to the payload's ``log`` (what it stored): a re-run goes on after the last
    line, and it yields between chunks while interactive work is queued."""
    log = Path(ctx.payload["log"])
    n = ctx.payload["n"]
    done = len(log.read_text().splitlines()) if log.exists() else 0
    for index in range(done, n):
        ctx.yield_to_interactive()
        time.sleep(ctx.payload["seconds"])
        with log.open("a") as f:
            f.write(f"{index} {os.getpid()}\n")
    return {"chunks": n}


def _fanout(ctx: JobContext) -> dict[str, Any]:
    """Squares ``n`` numbers on two joblib (loky) worker processes."""
    from joblib import Parallel, delayed

    squares = Parallel(n_jobs=2)(delayed(pow)(i, 2) for i in range(ctx.payload["n"]))
    return {"sum": int(sum(squares))}


def _echo(ctx: JobContext) -> dict[str, Any]:
    ctx.progress(0.5, "half way")
    return {"pid": os.getpid(), "n": ctx.payload["n"]}


def test_handlers(factory: sessionmaker[Session], *, settings: Any = None) -> Mapping[str, Handler]:
    """The real handlers plus the test kinds; ``segment_category`` can be swapped for
    :func:`_sleep` by a payload key ``stall``."""
    real = make_handlers(factory, settings=settings)

    def segment(ctx: JobContext) -> Mapping[str, Any]:
        if "stall" in ctx.payload:
            return _sleep(ctx)
        return real["segment_category"](ctx)

    return {
        **real,
        "segment_category": segment,
        "sleep": _sleep,
        "hog": _hog,
        "segv": _segv,
        "echo": _echo,
        "chunked": _chunked,
        "fanout": _fanout,
    }


test_handlers.__test__ = False  # type: ignore[attr-defined]  # not a test for pytest
