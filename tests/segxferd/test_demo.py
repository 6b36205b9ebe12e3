"""The demo category checks itself: two segments per mug, two clusters, one of handles.

The demo's processing runs through the real queue and worker (segmentation and
clustering only); the check compares the stored result with the generator's parts
and names what differs, so a tampered result must be reported, not passed.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from segxferd.demo import DEMO_CATEGORY, check_demo, load_demo, start_demo, watch_demo
from segxferd.store.db import session_scope
from segxferd.store.models import Category, Mesh, Segment
from segxferd.workers import Worker
from segxferd.workers.handlers import make_handlers

pytest_plugins = ["tests.segxferd._db"]


@pytest.fixture
def processed(factory: sessionmaker[Session]) -> int:
    category_id = load_demo(factory)
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=["segment_category"])
    assert worker.run(max_jobs=1) == 1
    return category_id


def test_processed_demo_matches_the_mugs_parts(factory, processed, caplog):
    with factory() as session:
        result = check_demo(session, processed)
        assert result.problems == ()
        segments = session.scalars(select(Segment)).all()
        handle_segments = [s for s in segments if s.cluster_id == result.handle_cluster]
        assert len(handle_segments) == 4 and len(segments) == 8
        assert result.body_cluster not in (None, result.handle_cluster)
        # the handle segments are the small ones: a mug's handle is far less area than its body
        body_areas = [s.area for s in segments if s.cluster_id == result.body_cluster]
        assert max(s.area for s in handle_segments) < min(body_areas)
    with caplog.at_level(logging.INFO, logger="segxferd.demo"):
        assert watch_demo(factory, processed, timeout=5, poll=0.01) == result
    assert f"cluster {result.handle_cluster} holds the handles" in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_a_wrong_result_is_named(factory, processed, caplog):
    # Put mug 1's handle segment into the bodies' cluster and split mug 2's body in two.
    with session_scope(factory) as session:
        truth = check_demo(session, processed)
        meshes = {m.name: m for m in session.scalars(select(Mesh)).all()}
        first = meshes["mug_001.off"].segmentation
        handle = next(s for s in first.segments if s.cluster_id == truth.handle_cluster)
        handle.cluster_id = truth.body_cluster
        second = meshes["mug_002.off"].segmentation
        labels = np.array(second.labels)
        body = next(s for s in second.segments if s.cluster_id == truth.body_cluster)
        faces = np.flatnonzero(labels == body.index)
        labels[faces[: len(faces) // 2]] = 2
        second.labels = labels
        session.add(
            Segment(
                segmentation=second,
                index=2,
                area=body.area / 2,
                perimeter=body.perimeter,
                cut_cost=0.0,
                eigenvalues=body.eigenvalues,
                descriptor=body.descriptor,
                cluster_id=truth.body_cluster,
            )
        )
    with factory() as session:
        problems = check_demo(session, processed).problems
    assert "mug_002.off: 3 segments, expected 2 (body, handle)" in problems
    assert "mug_002.off: more than one body segment" in problems
    assert any("mix bodies and handles" in p for p in problems)
    with caplog.at_level(logging.INFO, logger="segxferd.demo"):
        check = watch_demo(factory, processed, timeout=5, poll=0.01)
    assert check is not None and check.handle_cluster is None
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("mug_002.off: 3 segments" in e for e in errors)
    assert "holds the handles" not in caplog.text


def test_unprocessed_or_failed_demo_is_reported(factory, caplog):
    category_id = load_demo(factory)
    with caplog.at_level(logging.ERROR, logger="segxferd.demo"):
        assert watch_demo(factory, category_id, timeout=0.05, poll=0.01) is None
    assert "not processed after" in caplog.text
    with session_scope(factory) as session:
        category = session.scalars(select(Category).where(Category.name == DEMO_CATEGORY)).one()
        category.status = "failed"
        category.error = "segmentation blew up"
    caplog.clear()
    with caplog.at_level(logging.ERROR, logger="segxferd.demo"):
        assert watch_demo(factory, category_id, timeout=5, poll=0.01) is None
    assert "segmentation blew up" in caplog.text


def test_start_demo_checks_in_the_background_while_the_worker_writes(factory, caplog):
    caplog.set_level(logging.INFO, logger="segxferd.demo")
    category_id = start_demo(factory)  # the watcher polls (reading) from now on
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=["segment_category"])
    assert worker.run(max_jobs=1) == 1
    deadline = time.monotonic() + 20
    while "holds the handles" not in caplog.text and time.monotonic() < deadline:
        time.sleep(0.05)
    with factory() as session:
        handles = check_demo(session, category_id).handle_cluster
    assert f"cluster {handles} holds the handles" in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
