"""A durable job queue on the ``jobs`` table: enqueue, claim under a lease, heartbeat,
complete, fail with retry and backoff, cancel; and a :class:`Worker` loop.

Delivery is **at least once**: a job whose worker dies (its lease expires without a
heartbeat) is claimed again by another worker, so a handler may run more than once
for the same job, possibly concurrently with a stalled earlier run. Handlers must be
idempotent (re-running a job must give the same rows, not more rows; see
docs/ARCHITECTURE.md, "Jobs").

Transactions:

- :func:`enqueue` and :func:`cancel` take a :class:`~sqlalchemy.orm.Session` and act
  in the caller's transaction (they flush, never commit), so an API can write its rows
  and enqueue or cancel atomically.
- :func:`claim`, :func:`heartbeat`, :func:`complete` and :func:`fail` take a
  :class:`~sqlalchemy.orm.sessionmaker` and run (and commit) their own short
  transactions. Every state change after a claim is a compare-and-set on
  ``(id, lease_owner, status = running)``: a worker that lost its lease (another worker
  re-claimed the job) or whose job was cancelled changes nothing and gets ``False``.

Times are taken from the caller's clock (:func:`~segxferd.store.models.utcnow`, or
``now=`` where a function accepts it — tests use explicit times); workers on several
machines need synchronised clocks (NTP), with leases much longer than the skew.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import String, and_, cast, literal, or_, select, update
from sqlalchemy.orm import Session, aliased, sessionmaker

from segxferd.store.jobs import cancel, enqueue, insert_job
from segxferd.store.models import Job, JobPriority, JobStatus, aware_or_now, utcnow

__all__ = [
    "BACKOFF_BASE_SECONDS",
    "BACKOFF_CAP_SECONDS",
    "Handler",
    "JobCancelled",
    "JobContext",
    "JobInterrupted",
    "JobYielded",
    "LeaseLost",
    "PermanentJobError",
    "Worker",
    "backoff_seconds",
    "cancel",
    "claim",
    "complete",
    "enqueue",
    "fail",
    "fail_unknown_kind",
    "heartbeat",
    "insert_job",
    "interactive_waiting",
    "release",
]

log = logging.getLogger(__name__)

#: Default retry backoff: the n-th retry waits ``base * 2**(n-1)`` seconds, at most the cap.
BACKOFF_BASE_SECONDS = 5.0
BACKOFF_CAP_SECONDS = 600.0

_KIND_MAX = 64  # jobs.kind is VARCHAR(64)
_OWNER_MAX = 128  # jobs.lease_owner is VARCHAR(128)


# --------------------------------------------------------------------------- helpers


def _check_worker_id(worker_id: str) -> None:
    if not worker_id or len(worker_id) > _OWNER_MAX:
        raise ValueError(f"worker_id must be 1..{_OWNER_MAX} characters, got {worker_id!r}")


def _owned(job_id: int, worker_id: str) -> Any:
    """The compare-and-set condition: the job is running under ``worker_id``'s lease."""
    return and_(Job.id == job_id, Job.lease_owner == worker_id, Job.status == JobStatus.RUNNING)


def backoff_seconds(
    attempts: int, base: float = BACKOFF_BASE_SECONDS, cap: float = BACKOFF_CAP_SECONDS
) -> float:
    """The delay before the retry that follows attempt ``attempts`` (1-based).

    ``min(cap, base * 2**(attempts - 1))``: with the defaults 5 s, 10 s, 20 s, … 600 s.
    """
    if base < 0 or cap < 0:
        raise ValueError("backoff base and cap must be >= 0")
    exponent = max(attempts - 1, 0)
    if base == 0:
        return 0.0
    if exponent > 60:  # 2**60 * base overflows any sane cap; avoid float overflow
        return float(cap)
    return float(min(cap, base * 2.0**exponent))


# --------------------------------------------------------------------------- worker side


def claim(
    factory: sessionmaker[Session],
    worker_id: str,
    kinds: Sequence[str] | None = None,
    lease_seconds: float = 30,
    *,
    now: datetime | None = None,
) -> Job | None:
    """Take the most urgent runnable job, lease it to ``worker_id`` and commit; or ``None``.

    Runnable: ``queued`` with ``run_after <= now``, or ``running`` with an expired lease
    (the redelivery of a job whose worker died), of one of ``kinds`` (default any).
    Lowest ``priority`` first (:class:`~segxferd.store.models.JobPriority`: interactive
    before bulk), then oldest ``created_at`` (FIFO within a class). The job comes back ``running`` with ``lease_owner =
    worker_id``, ``lease_expires_at = now + lease_seconds`` and ``attempts`` incremented.

    Before claiming, in the same transaction, every running job whose lease expired on
    its last allowed attempt (``attempts >= max_attempts``) is marked ``failed`` with an
    error saying so, instead of being delivered again.

    The claim is one statement, ``UPDATE jobs SET … WHERE id = (SELECT id … ORDER BY
    priority, created_at, id LIMIT 1) AND <runnable> RETURNING …`` (the index
    ``(status, priority, created_at)`` serves the order):

    - On Postgres the subquery is ``FOR UPDATE SKIP LOCKED``: concurrent claimers lock
      different rows and never wait on each other (or get the same job).
    - On SQLite (no ``SKIP LOCKED``) it is a compare-and-set: a writing statement takes
      the database's write lock *before* it reads (waiting up to ``busy_timeout``), so
      the subquery and the update run serialised, and the runnable condition repeated
      in the outer ``WHERE`` guarantees a row already taken is not matched (zero rows
      come back). ``BEGIN IMMEDIATE`` was not used: the store's engine emits its own
      ``BEGIN`` for every transaction, and a ``SELECT`` then ``UPDATE`` in a deferred
      transaction could fail at once with ``SQLITE_BUSY`` instead of waiting; one
      writing statement needs neither.
    """
    _check_worker_id(worker_id)
    if lease_seconds <= 0:
        raise ValueError(f"lease_seconds must be > 0, got {lease_seconds}")
    kinds = list(kinds) if kinds is not None else None
    if kinds is not None and not kinds:
        return None
    now = aware_or_now(now)
    with factory() as session, session.begin():
        _expire_exhausted(session, now)
        cand = aliased(Job, name="candidate")
        runnable = _runnable(Job, now, kinds)
        pick = (
            select(cand.id)
            .where(_runnable(cand, now, kinds))
            .order_by(cand.priority, cand.created_at, cand.id)
            .limit(1)
            .with_for_update(skip_locked=True)  # Postgres; SQLite renders no FOR UPDATE
            .scalar_subquery()
        )
        job = session.scalars(
            update(Job)
            .where(Job.id == pick, runnable)
            .values(
                status=JobStatus.RUNNING,
                lease_owner=worker_id,
                lease_expires_at=now + timedelta(seconds=lease_seconds),
                attempts=Job.attempts + 1,
                started_at=now,
                finished_at=None,
                updated_at=now,
            )
            .returning(Job),
            execution_options={"synchronize_session": False},
        ).one_or_none()
    if job is not None:
        log.info(
            "worker %s claimed job %d (%s), attempt %d of %d",
            worker_id,
            job.id,
            job.kind,
            job.attempts,
            job.max_attempts,
        )
    return job


def _runnable(j: Any, now: datetime, kinds: list[str] | None) -> Any:
    cond = or_(
        and_(j.status == JobStatus.QUEUED, j.run_after <= now),
        and_(
            j.status == JobStatus.RUNNING,
            j.lease_expires_at <= now,
            j.attempts < j.max_attempts,
        ),
    )
    if kinds is not None:
        cond = and_(cond, j.kind.in_(kinds))
    return cond


def interactive_waiting(
    factory: sessionmaker[Session],
    priority: int,
    kinds: Sequence[str] | None = None,
    *,
    now: datetime | None = None,
) -> bool:
    """Whether a job more urgent than ``priority`` (a lower value) is runnable now, of
    one of ``kinds`` (default any): what a running bulk job asks between its chunks
    (:meth:`JobContext.yield_to_interactive`). One indexed ``SELECT … LIMIT 1``."""
    kinds = list(kinds) if kinds is not None else None
    if kinds is not None and not kinds:
        return False
    now = aware_or_now(now)
    with factory() as session:
        found = session.scalar(
            select(Job.id).where(Job.priority < int(priority), _runnable(Job, now, kinds)).limit(1)
        )
    return found is not None


def _expire_exhausted(session: Session, now: datetime) -> None:
    """Fail running jobs whose lease expired on their last attempt (SKIP LOCKED on PG)."""
    cand = aliased(Job, name="candidate")

    def exhausted(j: Any) -> Any:
        return and_(
            j.status == JobStatus.RUNNING,
            j.lease_expires_at <= now,
            j.attempts >= j.max_attempts,
        )

    ids = select(cand.id).where(exhausted(cand)).with_for_update(skip_locked=True)
    error = (
        literal("lease expired on attempt ", String)
        + cast(Job.attempts, String)
        + literal(" of ", String)
        + cast(Job.max_attempts, String)
        + literal(" (worker ", String)
        + Job.lease_owner
        + literal(" presumed dead); not retried", String)
    )
    rows = session.execute(
        update(Job)
        .where(Job.id.in_(ids), exhausted(Job))
        .values(
            status=JobStatus.FAILED,
            error=error,
            lease_expires_at=None,
            finished_at=now,
            updated_at=now,
        )
        .returning(Job.id, Job.lease_owner),
        execution_options={"synchronize_session": False},
    ).all()
    for job_id, owner in rows:
        log.warning("job %d failed: lease of worker %s expired on its last attempt", job_id, owner)


def heartbeat(
    factory: sessionmaker[Session],
    job_id: int,
    worker_id: str,
    lease_seconds: float = 30,
    progress: float | None = None,
    message: str | None = None,
    *,
    now: datetime | None = None,
) -> bool:
    """Extend ``worker_id``'s lease to ``now + lease_seconds``; store progress/message.

    Commits its own transaction. Acts only while the job is ``running`` under this
    worker's lease (a lease that expired but was not re-claimed yet is still extended);
    returns ``False`` when the lease was lost to another worker, the job was cancelled
    or finished — the handler must then stop. ``progress`` is a fraction in [0, 1]
    (``None`` leaves it, and ``message``, unchanged).
    """
    if progress is not None and not 0.0 <= progress <= 1.0:
        raise ValueError(f"progress must be in [0, 1], got {progress}")
    if lease_seconds <= 0:
        raise ValueError(f"lease_seconds must be > 0, got {lease_seconds}")
    now = aware_or_now(now)
    values: dict[str, Any] = {
        "lease_expires_at": now + timedelta(seconds=lease_seconds),
        "updated_at": now,
    }
    if progress is not None:
        values["progress"] = float(progress)
    if message is not None:
        values["progress_message"] = message
    with factory() as session, session.begin():
        res = session.execute(
            update(Job).where(_owned(job_id, worker_id)).values(**values),
            execution_options={"synchronize_session": False},
        )
        return res.rowcount == 1


def complete(
    factory: sessionmaker[Session], job_id: int, worker_id: str, result: Mapping[str, Any]
) -> bool:
    """Mark the job ``succeeded`` with ``result`` (JSON), if ``worker_id`` still owns it.

    Commits its own transaction; ``False`` (and nothing changed) when the lease was lost
    or the job cancelled. ``lease_owner`` is kept as the record of who finished it.
    """
    with factory() as session, session.begin():
        res = session.execute(
            update(Job)
            .where(_owned(job_id, worker_id))
            .values(
                status=JobStatus.SUCCEEDED,
                result=dict(result),
                error=None,
                progress=1.0,
                lease_expires_at=None,
                finished_at=utcnow(),
                updated_at=utcnow(),
            ),
            execution_options={"synchronize_session": False},
        )
        ok = res.rowcount == 1
    if ok:
        log.info("worker %s completed job %d", worker_id, job_id)
    return ok


def fail(
    factory: sessionmaker[Session],
    job_id: int,
    worker_id: str,
    error: str,
    *,
    retry: bool = True,
    backoff_base: float = BACKOFF_BASE_SECONDS,
    backoff_cap: float = BACKOFF_CAP_SECONDS,
    now: datetime | None = None,
) -> bool:
    """Record a failed attempt, if ``worker_id`` still owns the job.

    With ``retry`` and ``attempts < max_attempts`` the job goes back to ``queued`` with
    ``run_after = now + min(cap, base * 2**(attempts - 1))`` (see
    :func:`backoff_seconds`) and the lease cleared; otherwise it ends ``failed``.
    ``error`` is stored either way (the last attempt's error). Returns ``False`` (and
    changes nothing) when the lease was lost or the job cancelled.

    Two short transactions: a read of ``attempts``, then an update that compare-and-sets
    on it as well as on the lease (on SQLite a read followed by a write in one deferred
    transaction could fail with ``SQLITE_BUSY`` rather than wait).
    """
    now = aware_or_now(now)
    with factory() as session:
        with session.begin():
            row = session.execute(
                select(Job.attempts, Job.max_attempts).where(_owned(job_id, worker_id))
            ).one_or_none()
        if row is None:
            return False
        attempts, max_attempts = row
        requeue = retry and attempts < max_attempts
        values: dict[str, Any] = {"error": error, "lease_expires_at": None, "updated_at": now}
        if requeue:
            delay = backoff_seconds(attempts, backoff_base, backoff_cap)
            values.update(
                status=JobStatus.QUEUED,
                lease_owner=None,
                run_after=now + timedelta(seconds=delay),
            )
        else:
            values["status"] = JobStatus.FAILED
            values["finished_at"] = now
        with session.begin():
            res = session.execute(
                update(Job)
                .where(_owned(job_id, worker_id), Job.attempts == attempts)
                .values(**values),
                execution_options={"synchronize_session": False},
            )
            ok = res.rowcount == 1
    if ok and requeue:
        log.info(
            "job %d attempt %d of %d failed, retrying in %.3g s: %s",
            job_id,
            attempts,
            max_attempts,
            delay,
            error,
        )
    elif ok:
        log.warning(
            "job %d failed after attempt %d of %d: %s", job_id, attempts, max_attempts, error
        )
    return ok


def release(factory: sessionmaker[Session], job_id: int, worker_id: str) -> bool:
    """Give a running job back to the queue (``queued``, runnable now, lease cleared,
    this attempt not counted), if ``worker_id`` still owns it.

    For a worker that stops before its job finished (a shutdown): another worker
    claims it at once instead of waiting for the lease to lapse; and for a bulk job
    that yielded to interactive work (:class:`JobYielded`): its ``progress`` and
    ``progress_message`` are kept, and it is claimed again once the more urgent jobs
    are taken. Commits its own transaction; ``False`` when the lease was lost or the
    job cancelled.
    """
    now = utcnow()
    with factory() as session, session.begin():
        res = session.execute(
            update(Job)
            .where(_owned(job_id, worker_id))
            .values(
                status=JobStatus.QUEUED,
                lease_owner=None,
                lease_expires_at=None,
                run_after=now,
                attempts=Job.attempts - 1,
                updated_at=now,
            ),
            execution_options={"synchronize_session": False},
        )
        ok = res.rowcount == 1
    if ok:
        log.info("worker %s gave job %d back to the queue", worker_id, job_id)
    return ok


# --------------------------------------------------------------------------- Worker


class PermanentJobError(Exception):
    """Raised by a handler for an error that retrying cannot fix (bad payload, missing
    row): the worker fails the job at once, without retries, with this message."""


class JobInterrupted(BaseException):
    """The handler must stop: raised by :meth:`JobContext.progress` / :meth:`JobContext.check`.

    A :class:`BaseException` (like :class:`asyncio.CancelledError`), so that a
    handler's ``except Exception`` does not swallow it; let it propagate.
    """


class JobCancelled(JobInterrupted):
    """The job was cancelled while running; the worker leaves it ``cancelled``."""


class LeaseLost(JobInterrupted):
    """The lease expired and the job was re-claimed (or finished) by someone else."""


class JobYielded(JobInterrupted):
    """The job gave its worker back to queued interactive work: the worker re-queues it
    (:func:`release`, the attempt not counted) and it resumes from what it stored."""


@dataclass
class JobContext:
    """What a handler gets: the job's identity and payload, and a progress callback."""

    job_id: int
    kind: str
    payload: dict[str, Any]
    attempt: int
    max_attempts: int
    worker_id: str
    _worker: Worker = field(repr=False)
    _interrupted: type[JobInterrupted] | None = field(default=None, repr=False)
    #: The job's class (``jobs.priority``); see :meth:`yield_to_interactive`.
    priority: int = int(JobPriority.BULK)

    def progress(self, fraction: float, message: str | None = None) -> None:
        """Report progress (``fraction`` in [0, 1]) and extend the lease.

        Raises :class:`JobCancelled` or :class:`LeaseLost` when the worker must stop.
        """
        self.check()
        ok = heartbeat(
            self._worker.factory,
            self.job_id,
            self.worker_id,
            self._worker.lease_seconds,
            progress=fraction,
            message=message,
        )
        if not ok:
            self._interrupted = self._worker._why_lost(self.job_id)
            self.check()

    def check(self) -> None:
        """Raise if the background heartbeat found the job cancelled or the lease lost."""
        if self._interrupted is not None:
            raise self._interrupted(f"job {self.job_id}: {self._interrupted.__doc__}")

    def yield_to_interactive(self) -> None:
        """Between two chunks of a long job: raise :class:`JobYielded` when a more
        urgent job this worker could run is queued (:func:`interactive_waiting`).

        Call it only where everything done so far is stored, so that the re-run
        (the job is re-queued, its attempt not counted) skips it. A job of the most
        urgent class never yields.
        """
        self.check()
        if self.priority <= min(JobPriority):
            return
        if interactive_waiting(self._worker.factory, self.priority, self._worker.kinds):
            raise JobYielded(f"job {self.job_id}: yields its worker to interactive work")


#: A job handler: takes the context, returns the job's result (a JSON-able dict).
Handler = Callable[[JobContext], Mapping[str, Any] | None]


def fail_unknown_kind(
    factory: sessionmaker[Session], job: Job, worker_id: str, handlers: Mapping[str, Any]
) -> None:
    """Fail a claimed ``job`` for good: no handler of ``handlers`` runs its kind."""
    fail(
        factory,
        job.id,
        worker_id,
        f"unknown job kind {job.kind!r} (this worker handles: "
        f"{', '.join(sorted(handlers)) or 'nothing'})",
        retry=False,
    )


class Worker:
    """Claims jobs and runs their handlers, one at a time.

    ``handlers`` maps a job kind to its handler. ``kinds`` restricts what is claimed
    (default: every kind, so a job whose kind nobody handles fails loudly instead of
    waiting forever; pass ``kinds=list(handlers)`` when several worker pools share the
    table). While a handler runs, a background thread heartbeats every
    ``lease_seconds / 3`` so long handlers keep their lease; :meth:`JobContext.progress`
    heartbeats too and is where a handler learns that it must stop.

    Outcome of a claimed job: handler returns → ``complete``; unknown kind → ``fail``
    without retry; handler raises → ``fail`` with retry (``"<Type>: <message>"``, the
    traceback logged); :class:`JobYielded` → :func:`release` (re-queued, the attempt
    not counted); :class:`JobCancelled`/:class:`LeaseLost` → left as it is
    (cancelled, or someone else's).
    """

    def __init__(
        self,
        factory: sessionmaker[Session],
        handlers: Mapping[str, Handler],
        worker_id: str | None = None,
        lease_seconds: float = 30,
        poll_interval: float = 0.5,
        *,
        kinds: Sequence[str] | None = None,
        backoff_base: float = BACKOFF_BASE_SECONDS,
        backoff_cap: float = BACKOFF_CAP_SECONDS,
    ) -> None:
        if lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be > 0, got {lease_seconds}")
        self.factory = factory
        self.handlers = dict(handlers)
        self.worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        _check_worker_id(self.worker_id)
        self.lease_seconds = float(lease_seconds)
        self.poll_interval = float(poll_interval)
        self.kinds = list(kinds) if kinds is not None else None
        self.backoff_base = backoff_base
        self.backoff_cap = backoff_cap
        #: Set while :meth:`run` is asked to stop (a subclass may stop a running job).
        self.stopping = threading.Event()

    def _why_lost(self, job_id: int) -> type[JobInterrupted]:
        with self.factory() as session:
            status = session.scalar(select(Job.status).where(Job.id == job_id))
        return JobCancelled if status == JobStatus.CANCELLED else LeaseLost

    def _heartbeats(self, ctx: JobContext, stop: threading.Event) -> None:
        interval = self.lease_seconds / 3
        while not stop.wait(interval):
            try:
                ok = heartbeat(self.factory, ctx.job_id, self.worker_id, self.lease_seconds)
            except Exception:
                log.exception("heartbeat for job %d failed; will retry", ctx.job_id)
                continue
            if not ok:
                ctx._interrupted = self._why_lost(ctx.job_id)
                log.warning("job %d: %s", ctx.job_id, ctx._interrupted.__doc__)
                return

    def run_once(self) -> bool:
        """Claim one job and run it to its outcome; ``False`` if there was none."""
        job = claim(self.factory, self.worker_id, self.kinds, self.lease_seconds)
        if job is None:
            return False
        handler = self.handlers.get(job.kind)
        if handler is None:
            fail_unknown_kind(self.factory, job, self.worker_id, self.handlers)
            return True
        ctx = JobContext(
            job_id=job.id,
            kind=job.kind,
            payload=dict(job.payload or {}),
            attempt=job.attempts,
            max_attempts=job.max_attempts,
            worker_id=self.worker_id,
            _worker=self,
            priority=job.priority,
        )
        stop = threading.Event()
        beater = threading.Thread(
            target=self._heartbeats, args=(ctx, stop), name=f"heartbeat-{job.id}", daemon=True
        )
        beater.start()
        try:
            result = handler(ctx)
            if result is None:
                result = {}
            if not isinstance(result, Mapping):
                raise TypeError(f"handler returned {type(result).__name__}, expected a dict")
        except JobYielded as exc:
            log.info("job %d re-queued: %s", job.id, exc)
            release(self.factory, job.id, self.worker_id)
            return True
        except JobInterrupted as exc:
            log.info("job %d stopped: %s", job.id, exc)
            return True
        except Exception as exc:
            permanent = isinstance(exc, PermanentJobError)
            if permanent:
                log.warning("job %d (%s) failed for good: %s", job.id, job.kind, exc)
            else:
                log.exception("job %d (%s) attempt %d raised", job.id, job.kind, job.attempts)
            fail(
                self.factory,
                job.id,
                self.worker_id,
                f"{type(exc).__name__}: {exc}",
                retry=not permanent,
                backoff_base=self.backoff_base,
                backoff_cap=self.backoff_cap,
            )
            return True
        finally:
            stop.set()
            beater.join()
        if not complete(self.factory, job.id, self.worker_id, result):
            log.warning(
                "job %d finished but its result was discarded: %s",
                job.id,
                self._why_lost(job.id).__doc__,
            )
        return True

    def run(self, stop_event: threading.Event | None = None, max_jobs: int | None = None) -> int:
        """Process jobs until ``stop_event`` is set or ``max_jobs`` were processed.

        Sleeps ``poll_interval`` (woken early by ``stop_event``) when the queue is empty
        or the database is unreachable (logged). Returns the number of jobs processed.
        """
        stop_event = stop_event or threading.Event()
        self.stopping = stop_event
        done = 0
        while not stop_event.is_set() and (max_jobs is None or done < max_jobs):
            try:
                worked = self.run_once()
            except Exception:
                log.exception("worker %s: claiming a job failed", self.worker_id)
                worked = False
            if worked:
                done += 1
            else:
                stop_event.wait(self.poll_interval)
        return done
