"""The demo category: four synthetic mugs, so a fresh service has something to show.

:func:`load_demo` stores them (idempotent: skipped when the category exists) and
queues their processing: ``segment_category``, then ``sample_grasps`` on the first mug
with propagation, which runs once the category is ready (it retries until then).
"""

from __future__ import annotations

import logging

import trimesh
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.datasets.synthetic import make_category
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.jobs import enqueue
from segxferd.store.models import Category
from segxferd.store.repo import add_mesh, create_category

__all__ = ["DEMO_CATEGORY", "demo_files", "load_demo"]

log = logging.getLogger(__name__)

DEMO_CATEGORY = "demo-mugs"


def demo_files(n: int = 4, seed: int = 0, target_faces: int = 1500) -> list[tuple[str, bytes]]:
    """``(file name, OFF bytes)`` of ``n`` synthetic mugs (metres)."""
    out = []
    for m in make_category("mug", n, seed=seed, target_faces=target_faces):
        text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        out.append((f"{m.name}.off", text.encode() if isinstance(text, str) else text))
    return out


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
        enqueue(session, "segment_category", {"category_id": category.id})
        enqueue(
            session,
            "sample_grasps",
            {
                "mesh_id": meshes[0].id,
                "n": 10,
                "seed": 0,
                "propagate": True,
                "replan": False,
                "category_id": category.id,
            },
            max_attempts=6,
        )
        log.info("demo category %r loaded with %d meshes", DEMO_CATEGORY, len(meshes))
        return category.id
