"""The demo category: four synthetic mugs, so a fresh service has something to show.

:func:`load_demo` stores them (idempotent: skipped when the category exists) and
queues their processing: ``segment_category``, then ``sample_grasps`` on the first mug
with propagation, which runs once the category is ready (it retries until then).

:func:`check_demo` compares what the service made of them with the mugs' own
parts (the generator's per-face labels): every mug in two segments, a body and a
handle, and two clusters, one holding the four handles.  :func:`start_demo` (what
``segxfer serve --demo`` runs) loads the demo and checks it in the background
once the category is processed, logging an error that names every difference —
a dependency that changes the meshes or the segmentation shows up there, instead
of as a tour that labels the wrong cluster.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np
import trimesh
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from segxfer.datasets.synthetic import SyntheticMesh, make_category
from segxferd.settings import Settings
from segxferd.store.db import make_read_sessionmaker, session_scope
from segxferd.store.jobs import SampleGrasps, SegmentCategory, enqueue
from segxferd.store.models import Category, CategoryStatus
from segxferd.store.repo import add_mesh, create_category

__all__ = [
    "DEMO_CATEGORY",
    "DemoCheck",
    "check_demo",
    "demo_files",
    "load_demo",
    "start_demo",
    "watch_demo",
]

log = logging.getLogger(__name__)

DEMO_CATEGORY = "demo-mugs"
_DEMO_MUGS, _DEMO_SEED, _DEMO_FACES = 4, 0, 1500  # make_category("mug", ...) arguments
_HANDLE = 1  # the mug generator's part label of the handle


def _demo_mugs(n: int = _DEMO_MUGS) -> list[SyntheticMesh]:
    return make_category("mug", n, seed=_DEMO_SEED, target_faces=_DEMO_FACES)


def demo_files(n: int = _DEMO_MUGS) -> list[tuple[str, bytes]]:
    """``(file name, OFF bytes)`` of the first ``n`` demo mugs (metres)."""
    out = []
    for m in _demo_mugs(n):
        text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        out.append((f"{m.name}.off", text.encode() if isinstance(text, str) else text))
    return out


@dataclass(frozen=True)
class DemoCheck:
    """What :func:`check_demo` found.

    ``problems`` names every difference from the expected result (empty when it
    holds); ``handle_cluster`` / ``body_cluster`` are the cluster ids that hold the
    four handles / bodies, or None when no cluster does.
    """

    problems: tuple[str, ...]
    handle_cluster: int | None
    body_cluster: int | None


def check_demo(session: Session, category_id: int) -> DemoCheck:
    """Compare the processed demo category with the mugs' ground-truth parts.

    Each mug must be in two segments, one mostly (over half of its faces)
    handle and one mostly body; the category must have two clusters, one with
    every handle segment and the other with every body segment.
    """
    category = session.get(Category, category_id)
    if category is None:
        return DemoCheck((f"category {category_id} does not exist",), None, None)
    truth = {f"{m.name}.off": m.labels for m in _demo_mugs()}
    problems: list[str] = []
    handles: dict[str, int | None] = {}
    bodies: dict[str, int | None] = {}
    for mesh in sorted(category.meshes, key=lambda m: m.name):
        if mesh.name not in truth:
            problems.append(f"{mesh.name}: not a demo mug")
            continue
        if mesh.segmentation is None:
            problems.append(f"{mesh.name}: not segmented")
            continue
        labels = np.asarray(mesh.segmentation.labels)
        is_handle = truth[mesh.name][np.asarray(mesh.input_face_index)] == _HANDLE
        segments = sorted(mesh.segmentation.segments, key=lambda s: s.index)
        if len(segments) != 2:
            problems.append(f"{mesh.name}: {len(segments)} segments, expected 2 (body, handle)")
        for segment in segments:
            share = float(is_handle[labels == segment.index].mean())
            role = handles if share > 0.5 else bodies
            if mesh.name in role:
                kind = "handle" if role is handles else "body"
                problems.append(f"{mesh.name}: more than one {kind} segment")
            role[mesh.name] = segment.cluster_id
    n_clusters = len(category.clusters)
    if n_clusters != 2:
        problems.append(f"{n_clusters} clusters, expected 2 (bodies, handles)")
    handle_ids = set(handles.values())
    body_ids = set(bodies.values())
    for name in sorted(truth):
        if name not in handles:
            problems.append(f"{name}: no handle segment")
    if len(handle_ids) > 1:
        problems.append(f"the handles are in clusters {sorted(handle_ids, key=str)}, expected one")
    if len(body_ids) > 1:
        problems.append(f"the bodies are in clusters {sorted(body_ids, key=str)}, expected one")
    if handle_ids & body_ids:
        problems.append(
            f"cluster(s) {sorted(handle_ids & body_ids, key=str)} mix bodies and handles"
        )
    handle = next(iter(handle_ids)) if len(handle_ids) == 1 and not handle_ids & body_ids else None
    body = next(iter(body_ids)) if len(body_ids) == 1 and not handle_ids & body_ids else None
    return DemoCheck(tuple(problems), handle, body)


def watch_demo(
    factory: sessionmaker[Session],
    category_id: int,
    *,
    timeout: float = 900.0,
    poll: float = 1.0,
    stop: threading.Event | None = None,
) -> DemoCheck | None:
    """Wait until the demo category is processed, check it and log the outcome.

    Logs an error per difference (or that processing failed or took longer than
    ``timeout`` seconds), else which clusters hold the handles and the bodies.
    Returns the check, or None when there was nothing to check.
    """
    stop = stop or threading.Event()
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        try:
            with factory() as session:
                category = session.get(Category, category_id)
                status = category.status if category is not None else None
                if status == CategoryStatus.READY:
                    result = check_demo(session, category_id)
                    break
                if status in (CategoryStatus.FAILED, None):
                    error = category.error if category is not None else "category deleted"
                    log.error("demo category %r was not processed: %s", DEMO_CATEGORY, error)
                    return None
        except OperationalError as exc:  # the database busy or briefly away: poll again
            log.warning("demo check: database not readable yet (%s)", exc.orig)
        if time.monotonic() > deadline:
            log.error("demo category %r not processed after %.0f s", DEMO_CATEGORY, timeout)
            return None
        stop.wait(poll)
    else:
        return None
    if result.problems:
        for problem in result.problems:
            log.error("demo category %r is not as expected: %s", DEMO_CATEGORY, problem)
    else:
        log.info(
            "demo category %r checked: each mug in a body and a handle segment; "
            "cluster %d holds the handles, cluster %d the bodies",
            DEMO_CATEGORY,
            result.handle_cluster,
            result.body_cluster,
        )
    return result


def start_demo(factory: sessionmaker[Session], settings: Settings | None = None) -> int:
    """:func:`load_demo`, then :func:`watch_demo` in a daemon thread; returns the id.

    The watcher reads through a read-only session factory on the same engine, so its
    polls never take SQLite's write lock from the worker.
    """
    category_id = load_demo(factory, settings)
    bind = factory.kw["bind"]
    reader = make_read_sessionmaker(bind.execution_options(sqlite_begin_immediate=False))
    threading.Thread(
        target=watch_demo, args=(reader, category_id), name="segxfer-demo-check", daemon=True
    ).start()
    return category_id


def load_demo(factory: sessionmaker[Session], settings: Settings | None = None) -> int:
    """Store the demo category and queue its jobs; returns its id (existing or new)."""
    with session_scope(factory) as session:
        existing = session.scalars(select(Category).where(Category.name == DEMO_CATEGORY)).first()
        if existing is not None:
            return existing.id
        category = create_category(
            session,
            DEMO_CATEGORY,
            {"seed": 0, "robustness": {"n_samples": 20}},
        )
        meshes = [add_mesh(session, category, name, data, "off") for name, data in demo_files()]
        enqueue(session, SegmentCategory(category_id=category.id))
        enqueue(
            session,
            SampleGrasps(
                mesh_id=meshes[0].id,
                n=10,
                seed=0,
                propagate=True,
                replan=False,
                category_id=category.id,
            ),
            max_attempts=6,
        )
        log.info("demo category %r loaded with %d meshes", DEMO_CATEGORY, len(meshes))
        return category.id
