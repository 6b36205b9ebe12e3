"""Uploaded mesh files parsed in a pool of processes, each parse bounded.

The API parses outside any database transaction and outside its own process: a
file that makes the parser spin or allocate without end costs one pool process, not
the server. Each process runs with an address-space limit (``RLIMIT_AS``,
``SEGXFER_PARSE_MEMORY_BYTES``: an allocation past it is a ``MemoryError`` there),
and each parse with a CPU-time limit (``RLIMIT_CPU``, ``SEGXFER_PARSE_SECONDS``: the
kernel kills the process past it). A killed process breaks the pool; the pool is
started again and every file whose parse was in flight is tried once more, so only
the file that breaks it twice is refused (422 naming it and the limit).

Processes come from a ``forkserver`` that has imported the parser once, so a new
pool starts in milliseconds and no process is forked from the threaded server. As
with any ``multiprocessing`` start method but ``fork``, the forkserver imports the
main module: a script that serves the app in-process (``TestClient``,
``uvicorn.run``) must do so under ``if __name__ == "__main__":`` (the ``segxfer``
command, ``uvicorn`` and pytest do).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import resource
import threading
from collections.abc import Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from segxfer.errors import MeshError
from segxferd.errors import InvalidMeshError, ParserUnavailableError
from segxferd.store.meshfiles import ParsedMesh, parse_mesh_file

__all__ = ["ParsePool"]

log = logging.getLogger(__name__)

#: Imported once by the forkserver; ``__main__`` too, so a new process does not import
#: the main script again (multiprocessing's preparation skips a main already loaded).
_PRELOAD = ["__main__", "segxferd.store.meshfiles"]

#: Pools started for one request whose submissions met a pool already broken.
_MAX_STARTS = 3


def _limit_memory(memory_bytes: int) -> None:
    """Pool process initializer: cap the address space."""
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = memory_bytes if hard == resource.RLIM_INFINITY else min(memory_bytes, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _parse_bounded(data: bytes, file_type: str, name: str, seconds: float) -> tuple[str, Any]:
    """Parse in a pool process under a CPU-time limit of ``seconds`` from now.

    Returns ``("ok", ParsedMesh)``, ``("mesh", reason)`` for a
    :class:`~segxfer.errors.MeshError` or ``("memory", "")``; errors travel as text
    (a ``MeshError`` does not survive pickling).
    """
    used = resource.getrusage(resource.RUSAGE_SELF)
    spent = used.ru_utime + used.ru_stime
    _, hard = resource.getrlimit(resource.RLIMIT_CPU)
    soft = math.ceil(spent + seconds)
    if hard != resource.RLIM_INFINITY:
        soft = min(soft, hard)
    resource.setrlimit(resource.RLIMIT_CPU, (soft, hard))
    try:
        return "ok", parse_mesh_file(data, file_type, name)
    except MeshError as exc:
        return "mesh", exc.reason
    except MemoryError:
        return "memory", ""
    finally:
        resource.setrlimit(resource.RLIMIT_CPU, (hard, hard))


#: Seconds without a parse in flight after which the pool's processes are stopped.
IDLE_SECONDS = 30.0


class ParsePool:
    """A bounded pool of parser processes (see the module docstring).

    ``processes`` pool size; ``seconds`` CPU seconds per parse; ``memory_bytes`` the
    address space of each process. Started on first use, thread-safe. When no parse
    has been in flight for ``idle_seconds`` (default :data:`IDLE_SECONDS`; None:
    never) the processes are stopped, so the memory of an upload's parses (about
    170 MB of resident pages a process after a 1,000-file upload, most of them the
    imported library) is not held while the category is processed; the next upload
    starts them again from the forkserver, in milliseconds.
    """

    def __init__(
        self,
        processes: int,
        seconds: float,
        memory_bytes: int,
        idle_seconds: float | None = IDLE_SECONDS,
    ) -> None:
        self.processes = int(processes)
        self.seconds = float(seconds)
        self.memory_bytes = int(memory_bytes)
        self.idle_seconds = None if idle_seconds is None else float(idle_seconds)
        self._lock = threading.Lock()
        self._executor: ProcessPoolExecutor | None = None
        self._busy = 0  # parse() calls in flight
        self._idle: threading.Timer | None = None

    def _pool(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                context = multiprocessing.get_context("forkserver")
                context.set_forkserver_preload(_PRELOAD)
                self._executor = ProcessPoolExecutor(
                    max_workers=self.processes,
                    mp_context=context,
                    initializer=_limit_memory,
                    initargs=(self.memory_bytes,),
                )
            return self._executor

    def _restart(self, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if self._executor is broken:
                log.warning("a mesh parser process died; starting the parse pool again")
                self._executor = None
        broken.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        """Stop the pool's processes (the app's shutdown)."""
        with self._lock:
            executor, self._executor = self._executor, None
            if self._idle is not None:
                self._idle.cancel()
                self._idle = None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    @property
    def running(self) -> bool:
        """Whether the pool's processes are started (not stopped as idle or closed)."""
        with self._lock:
            return self._executor is not None

    def _stop_if_idle(self) -> None:
        """The idle timer: stop the processes unless a parse started meanwhile."""
        with self._lock:
            if self._busy or self._executor is None:
                return
            executor, self._executor, self._idle = self._executor, None, None
        log.debug("mesh parse pool idle for %.0f s: stopping its processes", self.idle_seconds)
        executor.shutdown(wait=False)

    def parse(self, files: Sequence[tuple[str, bytes, str]]) -> list[ParsedMesh]:
        """Parse ``(name, data, file_type)`` files, in order; all or nothing.

        Raises :class:`~segxferd.errors.InvalidMeshError` naming the first file that
        is not a valid mesh, needs more memory than the limit, or whose parse kills
        its process twice (the CPU limit, or the kernel's out-of-memory killer).
        """
        with self._lock:
            self._busy += 1
            if self._idle is not None:
                self._idle.cancel()
                self._idle = None
        try:
            return self._parse(files)
        finally:
            with self._lock:
                self._busy -= 1
                if self._busy == 0 and self.idle_seconds is not None:
                    self._idle = threading.Timer(self.idle_seconds, self._stop_if_idle)
                    self._idle.daemon = True
                    self._idle.start()

    def _parse(self, files: Sequence[tuple[str, bytes, str]]) -> list[ParsedMesh]:
        results: list[ParsedMesh | None] = [None] * len(files)
        pending = list(range(len(files)))
        broke: set[int] = set()
        starts = 0
        while pending:
            executor = self._pool()
            try:
                futures: list[tuple[int, Future]] = [
                    (
                        i,
                        executor.submit(
                            _parse_bounded, files[i][1], files[i][2], files[i][0], self.seconds
                        ),
                    )
                    for i in pending
                ]
            except (BrokenProcessPool, RuntimeError):  # another request's parse broke it
                self._restart(executor)
                starts += 1
                if starts > _MAX_STARTS:
                    raise ParserUnavailableError(
                        f"the mesh parser processes keep failing to start ({starts} tries)"
                    ) from None
                continue
            retry: list[int] = []
            for i, future in futures:
                try:
                    kind, value = future.result()
                except BrokenProcessPool:
                    retry.append(i)
                    continue
                if kind != "ok":
                    for _, other in futures:
                        other.cancel()
                    raise self._refusal(files[i][0], kind, value)
                results[i] = value
            if retry:
                self._restart(executor)
                twice = [i for i in retry if i in broke]
                if twice:
                    raise self._refusal(files[twice[0]][0], "killed", "")
                broke.update(retry)
            pending = retry
        return [r for r in results if r is not None]

    def _refusal(self, name: str, kind: str, reason: str) -> InvalidMeshError:
        if kind == "mesh":
            return InvalidMeshError(f"{name}: {reason}", file=name)
        if kind == "memory":
            why = (
                f"parsing it needs more than {self.memory_bytes} bytes (SEGXFER_PARSE_MEMORY_BYTES)"
            )
        else:
            why = (
                f"parsing it was stopped: over {self.seconds:g} CPU seconds "
                f"(SEGXFER_PARSE_SECONDS) or over {self.memory_bytes} bytes of memory "
                "(SEGXFER_PARSE_MEMORY_BYTES)"
            )
        return InvalidMeshError(f"{name}: {why}", file=name)
