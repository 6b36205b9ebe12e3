"""The typed job contract (``segxferd.store.jobs``): kinds, payload models, enqueue,
and the worker's validation of stored payloads before a handler runs."""

from __future__ import annotations

import pytest
from sqlalchemy.orm import Session, sessionmaker

from segxferd.store.db import session_scope
from segxferd.store.jobs import (
    MAX_SAMPLES,
    PAYLOADS,
    AddMesh,
    AlignCategory,
    InvalidJobPayload,
    JobKind,
    PropagateGrasps,
    SampleGrasps,
    SegmentCategory,
    enqueue,
    insert_job,
    parse_payload,
)
from segxferd.store.models import Job, JobStatus
from segxferd.workers import Worker
from segxferd.workers.handlers import JOBS, make_handlers

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


def test_every_kind_has_a_payload_model_and_a_job() -> None:
    assert set(PAYLOADS) == set(JobKind) == set(JOBS)
    for kind, model in PAYLOADS.items():
        assert model.kind == kind


@pytest.mark.parametrize(
    "payload",
    [
        SegmentCategory(category_id=3, force=True),
        AlignCategory(category_id=3),
        AddMesh(mesh_id=5, category_id=3, replan=True),
        SampleGrasps(mesh_id=5, n=7, seed=11, propagate=True),
        SampleGrasps(mesh_id=5, n=1),
        PropagateGrasps(grasp_ids=[1, 2, 3], category_id=3),
    ],
)
def test_enqueue_stores_what_the_worker_parses_back(factory: SM, payload) -> None:
    with session_scope(factory) as s:
        job_id = enqueue(s, payload, max_attempts=2).id
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.kind == payload.kind and job.status == JobStatus.QUEUED
        assert job.max_attempts == 2
        assert parse_payload(job.kind, job.payload) == payload
        assert job.category_id == getattr(payload, "category_id", None)


@pytest.mark.parametrize(
    ("payload", "category_id"),
    [
        ({"category_id": 4}, 4),
        ({}, None),
        ({"category_id": "4"}, None),
        ({"category_id": True}, None),
    ],
)
def test_insert_job_copies_only_an_integer_category(factory: SM, payload, category_id) -> None:
    """The column a category's jobs are found by holds the payload's integer
    ``category_id`` only; an untyped row with anything else there belongs to none."""
    with session_scope(factory) as s:
        job_id = insert_job(s, "x", payload).id
    with factory() as s:
        assert s.get(Job, job_id).category_id == category_id


def test_enqueue_refuses_a_plain_dict(factory: SM) -> None:
    with factory() as s, pytest.raises(TypeError, match="JobPayload"):
        enqueue(s, {"category_id": 1})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kind", "data", "field"),
    [
        ("segment_category", {}, "'category_id'"),
        ("segment_category", {"category_id": "7"}, "'category_id'"),
        ("segment_category", {"category_id": True}, "'category_id'"),
        ("segment_category", {"category_id": 0}, "'category_id'"),
        ("segment_category", {"category_id": 1, "forse": True}, "'forse'"),
        ("sample_grasps", {"mesh_id": 1, "n": 0}, "'n'"),
        ("sample_grasps", {"mesh_id": 1, "n": MAX_SAMPLES + 1}, "'n'"),
        ("sample_grasps", {"mesh_id": 1, "n": 2, "seed": -1}, "'seed'"),
        ("propagate_grasps", {"grasp_ids": []}, "'grasp_ids'"),
        ("propagate_grasps", {"grasp_ids": [1, "2"]}, "'grasp_ids.1'"),
        ("propagate_grasps", {"grasp_ids": [1], "replan": "yes"}, "'replan'"),
        ("add_mesh", {"mesh_id": 2, "category_id": 1.5}, "'category_id'"),
    ],
)
def test_a_bad_payload_is_refused_naming_the_field(kind: str, data: dict, field: str) -> None:
    with pytest.raises(InvalidJobPayload, match=field) as info:
        parse_payload(kind, data)
    assert str(info.value).startswith(f"{kind} payload field")


def test_an_unknown_kind_is_refused() -> None:
    with pytest.raises(InvalidJobPayload, match="unknown job kind 'reticulate'"):
        parse_payload("reticulate", {})


def test_the_worker_fails_an_invalid_stored_payload_before_the_handler(factory: SM) -> None:
    # A row no producer could build (e.g. written by an older version): failed at once,
    # not retried, the field named; the job's function never ran (no category touched).
    with session_scope(factory) as s:
        job_id = insert_job(s, "align_category", {"category_id": "3"}, max_attempts=3).id
    assert Worker(factory, make_handlers(factory)).run(max_jobs=1) == 1
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.status == JobStatus.FAILED and job.attempts == 1
        assert "align_category payload field 'category_id'" in job.error
