"""Each job in a child process of its own: a time limit, a memory limit, and a process
that cancel and shutdown can kill.

:class:`ChildProcessWorker` is a :class:`~segxferd.workers.queue.Worker` whose
``run_once`` claims a job in the worker process (the parent) and runs the job's
handler in a new child process. The child opens its own engine on the same database
(:func:`~segxferd.store.db.reopen_args`: the URL and connection arguments, never an
inherited connection), builds the handlers with ``make_handlers`` and runs the job; its
:meth:`~segxferd.workers.queue.JobContext.progress` writes progress under the parent's
lease. The parent meanwhile:

- heartbeats the lease every ``lease_seconds / 3`` (a child stuck in C code keeps it);
- reads the job's row every ``poll_interval`` and kills the child when the job was
  cancelled or its lease lost;
- kills the child at ``SEGXFER_JOB_TIME_LIMIT`` seconds: the job fails for good,
  ``"killed: exceeded the time limit of 600 s (SEGXFER_JOB_TIME_LIMIT)"``;
- on shutdown (:attr:`Worker.stopping` set) lets the job run ``SEGXFER_JOB_SHUTDOWN_GRACE``
  seconds more, then kills it and gives it back to the queue
  (:func:`~segxferd.workers.queue.release`, the attempt not counted).

A bulk job that yields to interactive work
(:meth:`~segxferd.workers.queue.JobContext.yield_to_interactive` in the child) ends its
child with the outcome ``yielded``; the parent gives the job back to the queue the same
way, and its next claim takes the interactive job first.

Killing is ``SIGTERM`` to the child's process group (the child makes one of its own, so
its joblib/loky fan-out processes go with it), ``SIGKILL`` two seconds later. A child
whose parent dies (a worker ``SIGKILL``-ed) kills its own group when the pipe it holds
from the parent reports end of file, so the lease lapses and the job is redelivered.

The memory limit, ``SEGXFER_JOB_MEMORY_LIMIT`` bytes, is the child's ``RLIMIT_DATA``,
inherited by each of its fan-out processes (a limit per process, not for their sum).
``RLIMIT_DATA`` counts the writable private memory a process maps (heap, numpy
arrays), not the address space reserved for thread stacks and malloc arenas, which
``RLIMIT_AS`` counts and OpenBLAS threads inflate; with either, the imports of a job
need about 600 MiB here, and allocating past the limit raises :class:`MemoryError`
(numpy's "Unable to allocate …"), which fails the job for good with
``"exceeded the memory limit of … (SEGXFER_JOB_MEMORY_LIMIT)"``. An allocation in C
code that aborts the process instead, or the kernel's OOM killer, ends the child with
a signal: that attempt fails naming the signal and is retried like any failure (up to
``max_attempts``). With ``SEGXFER_DASK_SCHEDULER`` set the child is a Dask client: the
limits and the kill apply to the child, and the cluster's own workers are bounded by
Dask's ``--memory-limit`` (a task already running there finishes; the scheduler
forgets the killed client's other tasks).

Start method: ``forkserver`` (a fork of a clean, single-threaded server process that
has imported the job modules once, never of the worker with its threads and pooled
connections), with the caller's ``sys.path``. A job's handlers are named by a
picklable ``make_handlers`` (a module-level function ``(factory, *, settings) ->
{kind: handler}``; by default :func:`segxferd.workers.handlers.make_handlers`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import resource
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from segxferd.settings import Settings
from segxferd.store.db import make_engine, make_read_sessionmaker, make_sessionmaker, reopen_args
from segxferd.store.models import Job, JobStatus
from segxferd.workers.queue import (
    Handler,
    JobContext,
    JobInterrupted,
    JobYielded,
    PermanentJobError,
    Worker,
    claim,
    complete,
    fail,
    fail_unknown_kind,
    heartbeat,
    release,
)

__all__ = ["ChildProcessWorker", "JobLimits", "MakeHandlers"]

log = logging.getLogger(__name__)

#: Builds a job's handlers in the child: ``make_handlers(factory, settings=settings)``.
MakeHandlers = Callable[..., Mapping[str, Handler]]

#: Seconds between ``SIGTERM`` and ``SIGKILL`` when a child is killed.
TERM_GRACE_SECONDS = 2.0

#: Seconds a child may take to exit after it sent its outcome, then it is killed (the
#: outcome is recorded either way; the worker is not free for its next job until then).
EXIT_GRACE_SECONDS = 5.0

#: The modules the fork server imports once, so that each child starts warm.
_PRELOAD = ["segxferd.workers.isolation", "segxferd.workers.handlers"]


@dataclass(frozen=True)
class JobLimits:
    """What a job's child process may use: ``time_limit`` seconds of wall time,
    ``memory_limit`` bytes (``RLIMIT_DATA``), and ``shutdown_grace`` seconds to finish
    once the worker is asked to stop."""

    time_limit: float
    memory_limit: int
    shutdown_grace: float

    @classmethod
    def from_settings(cls, settings: Settings) -> JobLimits:
        """``SEGXFER_JOB_TIME_LIMIT``, ``SEGXFER_JOB_MEMORY_LIMIT``, ``SEGXFER_JOB_SHUTDOWN_GRACE``."""
        return cls(
            time_limit=float(settings.job_time_limit),
            memory_limit=int(settings.job_memory_limit),
            shutdown_grace=float(settings.job_shutdown_grace),
        )


@dataclass(frozen=True)
class _ChildJob:
    """Everything the child is sent (pickled): where the database is, how to build the
    handlers, and the claimed job."""

    url: str
    connect_args: dict[str, Any]
    make_handlers: MakeHandlers
    settings: Settings | None
    job_id: int
    kind: str
    payload: dict[str, Any]
    attempt: int
    max_attempts: int
    worker_id: str
    lease_seconds: float
    memory_limit: int
    log_level: int = logging.INFO
    priority: int = 10
    kinds: tuple[str, ...] | None = None


def _human_bytes(n: int) -> str:
    for unit, size in (("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{n} B"


def _memory_error(limit: int, message: str) -> str:
    return (
        f"failed: exceeded the memory limit of {_human_bytes(limit)} ({limit} bytes, "
        f"SEGXFER_JOB_MEMORY_LIMIT): MemoryError: {message}"
    )


# --------------------------------------------------------------------------- the child


def _die_with_parent(alive: Connection) -> None:
    """Block until the parent's end of ``alive`` closes, then kill this process group."""
    try:
        alive.recv()
    except (EOFError, OSError):
        pass
    os.killpg(os.getpgid(0), signal.SIGKILL)


def _stop_local_fanout() -> None:
    """Stop the joblib (loky) worker processes this child started, if any.

    Without it the child does not exit when its job is done: ``multiprocessing`` joins
    its child processes at exit, and loky's idle workers only leave after their idle
    timeout (300 s), so every job that fanned out held the worker until the parent
    killed it, :data:`EXIT_GRACE_SECONDS` later (30 s before issue 15), each time.
    """
    module = sys.modules.get("joblib.externals.loky.reusable_executor")
    executor = getattr(module, "_executor", None) if module is not None else None
    if executor is None:
        return
    try:
        executor.shutdown(wait=True, kill_workers=True)
    except Exception:  # the parent kills the group after the grace anyway
        log.exception("stopping the fan-out processes failed")


def _child_main(job: _ChildJob, result: Connection, alive: Connection) -> None:
    """Run one job in this (child) process and send its outcome to the parent."""
    os.setpgid(0, 0)  # a group of its own: the parent kills it with its fan-out processes
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the worker decides, not a terminal's ^C
    resource.setrlimit(resource.RLIMIT_DATA, (job.memory_limit, job.memory_limit))
    threading.Thread(target=_die_with_parent, args=(alive,), daemon=True).start()
    logging.basicConfig(
        level=job.log_level,
        format=f"%(asctime)s %(levelname)s %(name)s [job {job.job_id}]: %(message)s",
    )
    engine = make_engine(job.url, connect_args=job.connect_args)
    try:
        factory = make_sessionmaker(engine)
        handlers = job.make_handlers(factory, settings=job.settings)
        ctx = JobContext(
            job_id=job.job_id,
            kind=job.kind,
            payload=job.payload,
            attempt=job.attempt,
            max_attempts=job.max_attempts,
            worker_id=job.worker_id,
            _worker=Worker(
                factory,
                {},
                worker_id=job.worker_id,
                lease_seconds=job.lease_seconds,
                kinds=job.kinds,
            ),
            priority=job.priority,
        )
        outcome: tuple[Any, ...]
        try:
            value = handlers[job.kind](ctx)
            value = {} if value is None else value
            if not isinstance(value, Mapping):
                raise TypeError(f"handler returned {type(value).__name__}, expected a dict")
            outcome = ("ok", dict(value))
        except JobYielded as exc:
            outcome = ("yielded", str(exc))
        except JobInterrupted as exc:
            outcome = ("interrupted", str(exc))
        except MemoryError as exc:
            outcome = ("memory", str(exc) or "out of memory")
        except Exception as exc:
            outcome = (
                "error",
                type(exc).__name__,
                str(exc),
                isinstance(exc, PermanentJobError),
                traceback.format_exc(),
            )
        try:
            result.send(outcome)
        except Exception as exc:  # an unpicklable result
            result.send(("error", type(exc).__name__, str(exc), False, traceback.format_exc()))
    finally:
        engine.dispose()
        _stop_local_fanout()


# --------------------------------------------------------------------------- the parent


def _kill_group(proc: multiprocessing.process.BaseProcess) -> None:
    """SIGTERM the child's process group, SIGKILL it after :data:`TERM_GRACE_SECONDS`."""
    for sig, grace in ((signal.SIGTERM, TERM_GRACE_SECONDS), (signal.SIGKILL, 10.0)):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            # not yet a group of its own (it had not reached setpgid): the process alone
            if proc.is_alive():
                os.kill(proc.pid, sig)
        proc.join(grace)
        if not proc.is_alive():
            break
    try:  # its fan-out processes, if any outlived it
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


class ChildProcessWorker(Worker):
    """A :class:`Worker` that runs each job in a child process under :class:`JobLimits`.

    ``make_handlers`` builds the handlers in the child (a picklable module-level
    function); the parent builds them too, only to know which kinds it handles.
    ``after_job(session, job_id)``, when given, is called in one transaction after a
    job ended failed or cancelled (the category of a segmentation made actionable).
    Other keywords are :class:`Worker`'s.
    """

    def __init__(
        self,
        factory: sessionmaker[Session],
        limits: JobLimits,
        *,
        make_handlers: MakeHandlers,
        settings: Settings | None = None,
        after_job: Callable[[Session, int], None] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(factory, make_handlers(factory, settings=settings), **kwargs)
        self.limits = limits
        self.make_handlers = make_handlers
        self.settings = settings
        self.after_job = after_job
        # row reads for a cancel: deferred on SQLite, never waiting for the write lock
        self._read = make_read_sessionmaker(
            factory.kw["bind"].execution_options(sqlite_begin_immediate=False)
        )
        self._mp = multiprocessing.get_context("forkserver")
        self._mp.set_forkserver_preload(_PRELOAD)

    def run_once(self) -> bool:
        """Claim one job and run it in a child process to its outcome; ``False`` if
        there was none."""
        job = claim(self.factory, self.worker_id, self.kinds, self.lease_seconds)
        if job is None:
            return False
        if job.kind not in self.handlers:
            fail_unknown_kind(self.factory, job, self.worker_id, self.handlers)
            return True
        if not self._supervise(job) and self.after_job is not None:
            try:
                with self.factory() as session, session.begin():
                    self.after_job(session, job.id)
            except Exception:
                log.exception("job %d: settling after its end failed", job.id)
        return True

    def _child_job(self, job: Job) -> _ChildJob:
        url, connect_args = reopen_args(self.factory.kw["bind"])
        return _ChildJob(
            url=url,
            connect_args=connect_args,
            make_handlers=self.make_handlers,
            settings=self.settings,
            job_id=job.id,
            kind=job.kind,
            payload=dict(job.payload or {}),
            attempt=job.attempts,
            max_attempts=job.max_attempts,
            worker_id=self.worker_id,
            lease_seconds=self.lease_seconds,
            memory_limit=self.limits.memory_limit,
            log_level=logging.getLogger().getEffectiveLevel(),
            priority=job.priority,
            kinds=tuple(self.kinds) if self.kinds is not None else None,
        )

    def _still_ours(self, job_id: int) -> bool:
        with self._read() as session:
            row = session.execute(
                select(Job.status, Job.lease_owner).where(Job.id == job_id)
            ).one_or_none()
        return row is not None and row[0] == JobStatus.RUNNING and row[1] == self.worker_id

    def _supervise(self, job: Job) -> bool:
        """Start the job's child, watch it, and record the job's outcome; ``True`` when
        it succeeded."""
        result_r, result_w = self._mp.Pipe(duplex=False)
        alive_r, alive_w = self._mp.Pipe(duplex=False)
        proc = self._mp.Process(
            target=_child_main,
            args=(self._child_job(job), result_w, alive_r),
            name=f"segxfer-job-{job.id}",
        )
        outcome: tuple[Any, ...] | None = None
        stopped: str | None = None  # why the parent ended the child
        proc.start()
        result_w.close()
        alive_r.close()
        log.info("job %d (%s) runs in process %d", job.id, job.kind, proc.pid)
        try:
            outcome, stopped = self._watch(job, proc, result_r)
        except BaseException:  # a second signal (SystemExit) or ^C: kill, give it back
            _kill_group(proc)
            release(self.factory, job.id, self.worker_id)
            raise
        finally:
            if proc.is_alive():
                _kill_group(proc)
            proc.join()
            if outcome is None and result_r.poll():
                try:
                    outcome = result_r.recv()
                except (EOFError, OSError):
                    pass
            result_r.close()
            alive_w.close()
        return self._record(job, proc.exitcode, outcome, stopped)

    def _watch(
        self, job: Job, proc: multiprocessing.process.BaseProcess, result_r: Connection
    ) -> tuple[tuple[Any, ...] | None, str | None]:
        """Wait for the child's outcome; kill it on cancel, lost lease, the time limit or
        the end of the shutdown grace. Returns ``(outcome or None, why it was stopped)``."""
        started = time.monotonic()
        deadline = started + self.limits.time_limit
        beat_every = self.lease_seconds / 3
        next_beat = started + beat_every
        shutdown_at: float | None = None
        outcome: tuple[Any, ...] | None = None
        sent_at: float | None = None
        while True:
            ready = wait([proc.sentinel, result_r], timeout=self.poll_interval)
            if result_r in ready and outcome is None:
                try:
                    outcome = result_r.recv()
                except (EOFError, OSError):
                    pass
            if proc.sentinel in ready:
                return outcome, None
            now = time.monotonic()
            if outcome is not None:  # sent; the child is closing its engine and exiting
                sent_at = sent_at if sent_at is not None else now
                if now - sent_at > EXIT_GRACE_SECONDS:
                    log.warning(
                        "job %d: its process had not exited %g s after its outcome; killed",
                        job.id,
                        EXIT_GRACE_SECONDS,
                    )
                    _kill_group(proc)
                    return outcome, None
                continue
            if now >= deadline:
                _kill_group(proc)
                return None, "time"
            if self.stopping.is_set():
                if shutdown_at is None:
                    shutdown_at = now + self.limits.shutdown_grace
                    log.info(
                        "job %d: worker stopping, %.3g s for it to finish",
                        job.id,
                        self.limits.shutdown_grace,
                    )
                if now >= shutdown_at:
                    _kill_group(proc)
                    return None, "shutdown"
            try:
                if now >= next_beat:
                    next_beat = now + beat_every
                    ours = heartbeat(self.factory, job.id, self.worker_id, self.lease_seconds)
                else:
                    ours = self._still_ours(job.id)
            except Exception:
                log.exception("job %d: reading its row failed; will retry", job.id)
                continue
            if not ours:
                _kill_group(proc)
                return None, "lost"

    def _record(
        self,
        job: Job,
        exitcode: int | None,
        outcome: tuple[Any, ...] | None,
        stopped: str | None,
    ) -> bool:
        """Turn what the child said (or how it ended) into the job's outcome; ``True``
        when it succeeded."""
        jid, me = job.id, self.worker_id
        if outcome is not None:
            what = outcome[0]
            if what == "ok":
                if complete(self.factory, jid, me, outcome[1]):
                    return True
                else:
                    log.warning(
                        "job %d finished but its result was discarded: %s",
                        jid,
                        self._why_lost(jid).__doc__,
                    )
            elif what == "yielded":
                log.info("job %d re-queued: %s", jid, outcome[1])
                release(self.factory, jid, me)
            elif what == "interrupted":
                log.info("job %d stopped: %s", jid, outcome[1])
            elif what == "memory":
                error = _memory_error(self.limits.memory_limit, outcome[1])
                log.warning("job %d (%s) %s", jid, job.kind, error)
                fail(self.factory, jid, me, error, retry=False)
            else:
                _, name, message, permanent, tb = outcome
                if permanent:
                    log.warning("job %d (%s) failed for good: %s", jid, job.kind, message)
                else:
                    log.error("job %d (%s) attempt %d raised:\n%s", jid, job.kind, job.attempts, tb)
                fail(
                    self.factory,
                    jid,
                    me,
                    f"{name}: {message}",
                    retry=not permanent,
                    backoff_base=self.backoff_base,
                    backoff_cap=self.backoff_cap,
                )
            return False
        if stopped == "time":
            error = (
                f"killed: exceeded the time limit of {self.limits.time_limit:g} s "
                "(SEGXFER_JOB_TIME_LIMIT)"
            )
            log.warning("job %d (%s) %s", jid, job.kind, error)
            fail(self.factory, jid, me, error, retry=False)
        elif stopped == "shutdown":
            log.warning("job %d (%s) killed: the worker is stopping", jid, job.kind)
            release(self.factory, jid, me)
        elif stopped == "lost":
            log.info("job %d: killed its process: %s", jid, self._why_lost(jid).__doc__)
        else:  # died without a result: failed for this attempt, retried as usual
            if exitcode is not None and exitcode < 0:
                error = f"the job's process died of {signal.Signals(-exitcode).name}"
                if -exitcode == signal.SIGKILL:
                    error += " (the kernel's OOM killer, or someone else, killed it)"
            else:
                error = f"the job's process exited with code {exitcode} without a result"
            log.warning("job %d (%s) attempt %d: %s", jid, job.kind, job.attempts, error)
            fail(
                self.factory,
                jid,
                me,
                error,
                backoff_base=self.backoff_base,
                backoff_cap=self.backoff_cap,
            )
        return False
