"""Job queue tests (:mod:`segxferd.workers.queue`), each on SQLite and Postgres.

Leases are short (0.2–0.5 s) and lease expiry is mostly simulated with explicit
``now=`` times rather than sleeps.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import timedelta

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store.db import session_scope
from segxferd.store.jobs import INTERACTIVE_KINDS, JobKind, priority_of
from segxferd.store.models import Job, JobPriority, JobStatus, utcnow
from segxferd.workers import (
    JobCancelled,
    JobContext,
    JobYielded,
    Worker,
    backoff_seconds,
    cancel,
    claim,
    complete,
    fail,
    heartbeat,
    insert_job,
)
from segxferd.workers.queue import interactive_waiting

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


def _enqueue(factory: SM, kind: str = "echo", payload: dict | None = None, **kw) -> int:
    with session_scope(factory) as s:
        return insert_job(s, kind, payload if payload is not None else {}, **kw).id


def _job(factory: SM, job_id: int) -> Job:
    with factory() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _wait_for(cond, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.01)


# --------------------------------------------------------------------------- functions


def test_enqueue_claim_heartbeat_complete(factory: SM) -> None:
    with session_scope(factory) as s:
        job = insert_job(s, "echo", {"x": [1, 2]}, max_attempts=5)
        assert job.id is not None and job.status == JobStatus.QUEUED
        job_id = job.id
    before = utcnow()
    got = claim(factory, "w1", lease_seconds=10)
    assert got is not None and got.id == job_id
    assert (got.status, got.lease_owner, got.attempts, got.max_attempts) == (
        JobStatus.RUNNING,
        "w1",
        1,
        5,
    )
    assert got.payload == {"x": [1, 2]}
    assert before + timedelta(seconds=9) < got.lease_expires_at <= utcnow() + timedelta(seconds=10)
    assert claim(factory, "w2") is None  # nothing else runnable

    assert heartbeat(factory, job_id, "w1", 10, progress=0.5, message="half")
    assert not heartbeat(factory, job_id, "w2", 10)  # not the owner
    job = _job(factory, job_id)
    assert (job.progress, job.progress_message) == (0.5, "half")
    with pytest.raises(ValueError, match="progress"):
        heartbeat(factory, job_id, "w1", progress=1.5)

    assert not complete(factory, job_id, "w2", {"no": 1})
    assert complete(factory, job_id, "w1", {"y": 3})
    job = _job(factory, job_id)
    assert (job.status, job.result, job.progress, job.error) == (
        JobStatus.SUCCEEDED,
        {"y": 3},
        1.0,
        None,
    )
    assert not complete(factory, job_id, "w1", {"y": 4})  # finished: no second completion
    assert not heartbeat(factory, job_id, "w1")
    assert claim(factory, "w1") is None


def test_enqueue_is_in_the_callers_transaction(factory: SM) -> None:
    with pytest.raises(RuntimeError), session_scope(factory) as s:
        insert_job(s, "echo", {})
        raise RuntimeError("roll back")
    assert claim(factory, "w1") is None
    with factory() as s:
        assert s.scalars(select(Job)).all() == []


def test_concurrent_claims_take_each_job_once(factory: SM) -> None:
    n_jobs, n_threads = 40, 6
    with session_scope(factory) as s:
        ids = {insert_job(s, "echo", {"i": i}).id for i in range(n_jobs)}
    claimed: dict[str, list[int]] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(n_threads)

    def take(name: str) -> None:
        mine = claimed.setdefault(name, [])
        try:
            barrier.wait()
            while (job := claim(factory, name, lease_seconds=60)) is not None:
                mine.append(job.id)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=take, args=(f"w{i}",)) for i in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(15)
    assert not errors
    got = [i for mine in claimed.values() for i in mine]
    assert sorted(got) == sorted(ids)  # every job claimed, none twice
    with factory() as s:
        rows = s.scalars(select(Job)).all()
    assert all(j.status == JobStatus.RUNNING and j.attempts == 1 for j in rows)
    owner = {j.id: j.lease_owner for j in rows}
    assert all(owner[i] == name for name, mine in claimed.items() for i in mine)


def test_fifo_and_kinds_filter(factory: SM) -> None:
    now = utcnow()
    a = _enqueue(factory, "x")
    later = _enqueue(factory, "x", run_after=now + timedelta(hours=1))  # older, not runnable
    b = _enqueue(factory, "y")
    c = _enqueue(factory, "x")
    assert claim(factory, "w", kinds=[]) is None
    assert claim(factory, "w", kinds=["y"]).id == b
    assert claim(factory, "w", kinds=["y"]) is None
    assert claim(factory, "w", kinds=["x", "z"]).id == a
    assert claim(factory, "w").id == c
    assert claim(factory, "w") is None
    # two hours on, the delayed job is runnable and the leases (30 s) of the others have
    # expired: all four are redelivered, oldest first
    later_on = now + timedelta(hours=2)
    got = [claim(factory, "w2", now=later_on).id for _ in range(4)]
    assert got == [a, later, b, c]
    assert claim(factory, "w2", now=later_on) is None


def test_priority_of_each_kind() -> None:
    interactive = {JobKind.SAMPLE_GRASPS, JobKind.PROPAGATE_GRASPS}
    assert INTERACTIVE_KINDS == {k.value for k in interactive}
    for kind in JobKind:
        want = JobPriority.INTERACTIVE if kind in interactive else JobPriority.BULK
        assert priority_of(kind) == want, kind
    assert priority_of("echo") == JobPriority.BULK  # a kind the service does not know


def test_interactive_jobs_are_claimed_first_then_fifo(factory: SM) -> None:
    now = utcnow()
    bulk = [_enqueue(factory, "align_category"), _enqueue(factory, "segment_category")]
    fast = [_enqueue(factory, "sample_grasps"), _enqueue(factory, "propagate_grasps")]
    delayed = _enqueue(factory, "sample_grasps", run_after=now + timedelta(hours=1))
    late_bulk = _enqueue(factory, "export_category")
    late_fast = _enqueue(factory, "x", priority=JobPriority.INTERACTIVE)
    with factory() as s:
        stored = {i: p for i, p in s.execute(select(Job.id, Job.priority))}
    assert [stored[i] for i in (*bulk, *fast, late_fast)] == [10, 10, 0, 0, 0]
    got = [claim(factory, "w").id for _ in range(6)]
    assert got == [*fast, late_fast, *bulk, late_bulk]
    assert claim(factory, "w") is None
    # an hour on: the delayed interactive job first, then the redeliveries (expired
    # leases) by class and age
    later = now + timedelta(hours=2)
    got = [claim(factory, "w2", now=later).id for _ in range(7)]
    assert got == [fast[0], fast[1], delayed, late_fast, *bulk, late_bulk]


def test_interactive_waiting_sees_only_runnable_more_urgent_work(factory: SM) -> None:
    now = utcnow()
    assert not interactive_waiting(factory, JobPriority.BULK)
    _enqueue(factory, "align_category")
    assert not interactive_waiting(factory, JobPriority.BULK)  # bulk waits for nobody
    _enqueue(factory, "sample_grasps", run_after=now + timedelta(minutes=5))
    assert not interactive_waiting(factory, JobPriority.BULK)  # not runnable yet
    assert interactive_waiting(factory, JobPriority.BULK, now=now + timedelta(minutes=5))
    fast = _enqueue(factory, "propagate_grasps")
    assert interactive_waiting(factory, JobPriority.BULK)
    assert not interactive_waiting(factory, JobPriority.BULK, kinds=["align_category"])
    assert not interactive_waiting(factory, JobPriority.INTERACTIVE)
    assert claim(factory, "w").id == fast  # taken: nothing runnable waits any more
    assert not interactive_waiting(factory, JobPriority.BULK)


def test_a_bulk_job_yields_to_interactive_work_and_resumes(factory: SM) -> None:
    """A chunked bulk handler (each chunk stored in ``done``) yields when an interactive
    job is queued between its chunks; the worker runs that one, then resumes the bulk
    job, which does each chunk exactly once and ends with the same result."""
    done: list[int] = []
    order: list[str] = []

    def chunked(ctx: JobContext) -> dict:
        order.append(f"bulk attempt {ctx.attempt}")
        for index in range(len(done), 6):
            ctx.yield_to_interactive()
            done.append(index)
            if index == 2 and not fast:
                fast.append(_enqueue(factory, "sample_grasps"))
        return {"chunks": len(done)}

    def interactive(ctx: JobContext) -> dict:
        order.append("interactive")
        ctx.yield_to_interactive()  # the most urgent class never yields
        return {}

    fast: list[int] = []
    bulk = _enqueue(factory, "align_category")
    worker = Worker(
        factory, {"align_category": chunked, "sample_grasps": interactive}, worker_id="w"
    )
    assert worker.run(max_jobs=3) == 3
    assert order == ["bulk attempt 1", "interactive", "bulk attempt 1"]
    assert done == list(range(6))
    job = _job(factory, bulk)
    assert (job.status, job.result, job.attempts) == (JobStatus.SUCCEEDED, {"chunks": 6}, 1)
    assert _job(factory, fast[0]).status == JobStatus.SUCCEEDED


def test_a_yielded_job_keeps_its_progress(factory: SM) -> None:
    job_id = _enqueue(factory, "align_category")
    _enqueue(factory, "sample_grasps", run_after=utcnow() + timedelta(hours=1))

    def chunked(ctx: JobContext) -> dict:
        ctx.progress(0.4, "alignments 40/100")
        raise JobYielded("yield")

    Worker(factory, {"align_category": chunked}, worker_id="w").run_once()
    job = _job(factory, job_id)
    assert (job.status, job.attempts, job.lease_owner) == (JobStatus.QUEUED, 0, None)
    assert (job.progress, job.progress_message) == (0.4, "alignments 40/100")


def test_run_after_delays_a_job(factory: SM) -> None:
    now = utcnow()
    job_id = _enqueue(factory, run_after=now + timedelta(seconds=30))
    assert claim(factory, "w", now=now + timedelta(seconds=29)) is None
    job = claim(factory, "w", now=now + timedelta(seconds=30))
    assert job is not None and job.id == job_id
    with pytest.raises(ValueError, match="timezone"):
        claim(factory, "w", now=now.replace(tzinfo=None))


def test_expired_lease_is_redelivered(factory: SM) -> None:
    job_id = _enqueue(factory)
    t0 = utcnow()
    first = claim(factory, "w1", lease_seconds=0.2, now=t0)
    assert first is not None and first.attempts == 1
    assert claim(factory, "w2", now=t0 + timedelta(seconds=0.1)) is None  # lease still held
    second = claim(factory, "w2", lease_seconds=0.2, now=t0 + timedelta(seconds=0.3))
    assert second is not None and second.id == job_id
    assert (second.attempts, second.lease_owner) == (2, "w2")
    # the original worker has lost the job: nothing it does counts any more
    assert not heartbeat(factory, job_id, "w1")
    assert not complete(factory, job_id, "w1", {"by": "w1"})
    assert not fail(factory, job_id, "w1", "late")
    assert complete(factory, job_id, "w2", {"by": "w2"})
    job = _job(factory, job_id)
    assert (job.status, job.result, job.attempts) == (JobStatus.SUCCEEDED, {"by": "w2"}, 2)


def test_expired_lease_on_last_attempt_fails_the_job(factory: SM) -> None:
    job_id = _enqueue(factory, max_attempts=2)
    t0 = utcnow()
    assert claim(factory, "w1", lease_seconds=0.2, now=t0).attempts == 1
    assert claim(factory, "w2", lease_seconds=0.2, now=t0 + timedelta(seconds=1)).attempts == 2
    assert claim(factory, "w3", now=t0 + timedelta(seconds=2)) is None
    job = _job(factory, job_id)
    assert job.status == JobStatus.FAILED and job.attempts == 2
    assert "lease expired on attempt 2 of 2" in job.error and "w2" in job.error
    assert not complete(factory, job_id, "w2", {})


def test_fail_retries_with_backoff_then_fails(factory: SM) -> None:
    job_id = _enqueue(factory, max_attempts=3)
    t = utcnow()
    kw = {"backoff_base": 10.0, "backoff_cap": 15.0}
    assert claim(factory, "w", now=t).attempts == 1
    assert fail(factory, job_id, "w", "boom 1", now=t, **kw)
    job = _job(factory, job_id)
    assert (job.status, job.error, job.lease_owner) == (JobStatus.QUEUED, "boom 1", None)
    assert job.run_after == t + timedelta(seconds=10)  # base * 2**0
    assert claim(factory, "w", now=t + timedelta(seconds=9.9)) is None
    t += timedelta(seconds=10)
    assert claim(factory, "w", now=t).attempts == 2
    assert fail(factory, job_id, "w", "boom 2", now=t, **kw)
    assert _job(factory, job_id).run_after == t + timedelta(seconds=15)  # 20 s, capped at 15
    t += timedelta(seconds=15)
    assert claim(factory, "w", now=t).attempts == 3
    assert fail(factory, job_id, "w", "boom 3", now=t, **kw)
    job = _job(factory, job_id)
    assert (job.status, job.error, job.attempts) == (JobStatus.FAILED, "boom 3", 3)
    assert claim(factory, "w", now=t + timedelta(days=1)) is None
    assert not fail(factory, job_id, "w", "again")


def test_fail_without_retry_and_backoff_formula(factory: SM) -> None:
    job_id = _enqueue(factory, max_attempts=5)
    claim(factory, "w")
    assert fail(factory, job_id, "w", "fatal", retry=False)
    job = _job(factory, job_id)
    assert (job.status, job.error, job.attempts) == (JobStatus.FAILED, "fatal", 1)
    assert [backoff_seconds(n, 5, 600) for n in (1, 2, 3, 4)] == [5, 10, 20, 40]
    assert backoff_seconds(100, 5, 600) == 600
    assert backoff_seconds(3, 0, 600) == 0


def test_cancel_queued_and_finished(factory: SM) -> None:
    queued = _enqueue(factory)
    done = _enqueue(factory)
    with session_scope(factory) as s:
        assert cancel(s, queued)
    assert _job(factory, queued).status == JobStatus.CANCELLED
    assert claim(factory, "w").id == done  # the cancelled job is never claimed
    assert complete(factory, done, "w", {})
    with session_scope(factory) as s:
        assert not cancel(s, done)
        assert not cancel(s, queued)
        assert not cancel(s, 10_000)
    assert _job(factory, done).status == JobStatus.SUCCEEDED
    with pytest.raises(RuntimeError), session_scope(factory) as s:  # rolled back with caller
        cancel(s, _enqueue(factory, "late"))
        raise RuntimeError
    assert claim(factory, "w").kind == "late"


def test_cancel_running_job_heartbeat_sees_it(factory: SM) -> None:
    job_id = _enqueue(factory)
    claim(factory, "w")
    with session_scope(factory) as s:
        assert cancel(s, job_id)
    assert not heartbeat(factory, job_id, "w")
    assert not complete(factory, job_id, "w", {})
    assert not fail(factory, job_id, "w", "x")
    assert _job(factory, job_id).status == JobStatus.CANCELLED


# --------------------------------------------------------------------------- Worker


def test_worker_runs_handler_to_completion(factory: SM) -> None:
    seen: list[tuple[int, dict, int]] = []

    def echo(ctx: JobContext) -> dict:
        seen.append((ctx.job_id, ctx.payload, ctx.attempt))
        ctx.progress(0.5, "halfway")
        return {"echo": ctx.payload["x"]}

    job_id = _enqueue(factory, payload={"x": 7})
    worker = Worker(factory, {"echo": echo}, worker_id="w", lease_seconds=0.5)
    assert worker.run_once()
    assert not worker.run_once()
    assert seen == [(job_id, {"x": 7}, 1)]
    job = _job(factory, job_id)
    assert (job.status, job.result, job.progress_message) == (
        JobStatus.SUCCEEDED,
        {"echo": 7},
        "halfway",
    )


def test_cancel_running_job_stops_handler(factory: SM) -> None:
    started = threading.Event()
    outcome: list[str] = []

    def slow(ctx: JobContext) -> dict:
        try:
            for i in range(250):
                ctx.progress(i / 250)
                started.set()
                time.sleep(0.02)
        except BaseException as exc:
            outcome.append(type(exc).__name__)
            raise
        outcome.append("finished")
        return {}

    job_id = _enqueue(factory, "slow")
    worker = Worker(factory, {"slow": slow}, lease_seconds=0.5)
    t = threading.Thread(target=worker.run_once)
    t.start()
    assert started.wait(5)
    with session_scope(factory) as s:
        assert cancel(s, job_id)
    t.join(5)
    assert not t.is_alive()
    assert outcome == [JobCancelled.__name__]
    job = _job(factory, job_id)
    assert (job.status, job.error, job.attempts) == (JobStatus.CANCELLED, None, 1)
    assert claim(factory, "other") is None


def test_unknown_kind_fails_without_retry(factory: SM) -> None:
    job_id = _enqueue(factory, "mystery", max_attempts=3)
    worker = Worker(factory, {"echo": lambda ctx: {}})
    assert worker.run_once()
    job = _job(factory, job_id)
    assert (job.status, job.attempts) == (JobStatus.FAILED, 1)
    assert "'mystery'" in job.error
    assert not worker.run_once()


def test_handler_exception_is_retried(factory: SM, caplog: pytest.LogCaptureFixture) -> None:
    calls: list[int] = []

    def flaky(ctx: JobContext) -> dict:
        calls.append(ctx.attempt)
        if ctx.attempt == 1:
            raise ValueError("transient")
        return {"attempt": ctx.attempt}

    job_id = _enqueue(factory, "flaky")
    worker = Worker(factory, {"flaky": flaky}, backoff_base=0.0)
    with caplog.at_level(logging.ERROR, logger="segxferd.workers.queue"):
        assert worker.run_once()
    job = _job(factory, job_id)
    assert (job.status, job.error, job.attempts) == (JobStatus.QUEUED, "ValueError: transient", 1)
    assert any(r.exc_info and r.exc_info[0] is ValueError for r in caplog.records)
    assert worker.run_once()
    job = _job(factory, job_id)
    assert (job.status, job.result, job.attempts) == (JobStatus.SUCCEEDED, {"attempt": 2}, 2)
    assert calls == [1, 2]


def test_handler_that_always_raises_ends_failed(factory: SM) -> None:
    def broken(ctx: JobContext) -> dict:
        raise KeyError("missing")

    job_id = _enqueue(factory, "broken", max_attempts=2)
    worker = Worker(factory, {"broken": broken}, backoff_base=0.0)
    assert worker.run(max_jobs=2) == 2
    job = _job(factory, job_id)
    assert (job.status, job.attempts, job.error) == (JobStatus.FAILED, 2, "KeyError: 'missing'")


def test_worker_run_processes_jobs_end_to_end(factory: SM) -> None:
    ids = [_enqueue(factory, "sq", {"n": n}) for n in range(4)]
    worker = Worker(factory, {"sq": lambda ctx: {"sq": ctx.payload["n"] ** 2}}, poll_interval=0.01)
    assert worker.run(max_jobs=3) == 3
    assert [_job(factory, i).status for i in ids] == [JobStatus.SUCCEEDED] * 3 + [JobStatus.QUEUED]
    stop = threading.Event()
    t = threading.Thread(target=worker.run, args=(stop,))
    t.start()
    _wait_for(lambda: _job(factory, ids[3]).status == JobStatus.SUCCEEDED)
    stop.set()
    t.join(2)
    assert not t.is_alive()
    assert [_job(factory, i).result for i in ids] == [{"sq": n * n} for n in range(4)]


def test_heartbeat_thread_keeps_long_job_alive(factory: SM) -> None:
    lease = 0.3
    stolen: list[int] = []

    def long(ctx: JobContext) -> dict:  # never calls progress: only the thread heartbeats
        deadline = time.monotonic() + 3 * lease
        while time.monotonic() < deadline:
            time.sleep(lease / 4)
            job = claim(factory, "intruder", lease_seconds=lease)
            if job is not None:
                stolen.append(job.id)
        return {"ok": True}

    job_id = _enqueue(factory, "long")
    worker = Worker(factory, {"long": long}, worker_id="w", lease_seconds=lease)
    assert worker.run_once()
    assert stolen == []
    job = _job(factory, job_id)
    assert (job.status, job.attempts, job.lease_owner) == (JobStatus.SUCCEEDED, 1, "w")
