"""propagate_grasps streams its targets: a small mesh cache gives the rows a large one does.

The job transfers a chunk of target meshes at a time (``TARGET_CHUNK``) and its
transferer keeps the clouds and surfaces of ``CACHED_MESHES`` meshes only, releasing
the least recently used. Here a category of five synthetic mugs is propagated twice
from the same state, once with a cache of 2 meshes and chunks of 1 (every target's
surface built, used and released in turn, the source's rebuilt), once with room for
every mesh: the transfers, the transferred grasps (contacts, robustness, confidence,
re-planned), the stored alignments and the job's result must be equal, and the small
cache must really have held at most 2 meshes. Runs on SQLite and Postgres (``_db``).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session, sessionmaker

import segxferd.workers.propagate as propagate_module
from segxfer.datasets.synthetic import make_category
from segxfer.transfer import GraspTransferer
from segxferd.store.db import session_scope
from segxferd.store.grasps import add_grasps
from segxferd.store.models import (
    Grasp,
    GraspKind,
    Job,
    Label,
    Mesh,
    MeshAlignment,
    Segment,
    SegmentAlignment,
    Segmentation,
    Transfer,
)
from segxferd.store.repo import add_mesh, create_category, load_category_meshes
from segxferd.workers import Worker, insert_job
from segxferd.workers.handlers import make_handlers
from tests.segxferd._grasphelpers import handle_spec

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]

N_MUGS = 5


@pytest.fixture(scope="module")
def mug_files() -> list[tuple[str, bytes]]:
    out = []
    for m in make_category("mug", N_MUGS, seed=0, target_faces=1500):
        text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        out.append((m.name, text.encode() if isinstance(text, str) else text))
    return out


def _segmented(factory: SM, mug_files, params: dict) -> list[int]:
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", params)
        for name, data in mug_files:
            add_mesh(s, cat, name, data, "off")
        cat_id = cat.id
    with session_scope(factory) as s:
        job_id = insert_job(s, "segment_category", {"category_id": cat_id}).id
    handlers = make_handlers(factory)
    assert Worker(factory, handlers, kinds=["segment_category"]).run(max_jobs=1) == 1
    with factory() as s:
        job = s.get(Job, job_id)
        assert job.status.value == "succeeded", job.error
        return [m.id for m in load_category_meshes(s, cat_id)]


def _unclustered_handle(factory: SM, grasp_id: int, mesh_id: int) -> None:
    """Take ``mesh_id``'s segment in the grasp's cluster out of it: a fallback target."""
    with session_scope(factory) as s:
        cluster_id = s.get(Segment, s.get(Grasp, grasp_id).segment_id).cluster_id
        seg = s.scalars(
            select(Segment)
            .join(Segmentation, Segment.segmentation_id == Segmentation.id)
            .where(Segmentation.mesh_id == mesh_id, Segment.cluster_id == cluster_id)
        ).one()
        seg.cluster_id = None


def _rows(factory: SM) -> dict:
    """Everything a propagation writes, without row ids or timings."""
    with factory() as s:
        transfers = [
            (
                t.source_grasp_id,
                t.target_mesh_id,
                t.source_segment_id,
                t.target_segment_id,
                t.method,
                t.fallback,
                t.reason,
                t.path,
                t.repaired,
                None if t.lcp is None else float(t.lcp),
                None if t.rms is None else float(t.rms),
                None if t.transform is None else np.asarray(t.transform).tobytes(),
                None
                if t.result_grasp is None
                else (
                    t.result_grasp.c1_face,
                    t.result_grasp.c2_face,
                    np.asarray(t.result_grasp.barycentrics).tobytes(),
                    t.result_grasp.robustness,
                    t.result_grasp.confidence,
                    t.result_grasp.segment_id,
                ),
            )
            for t in s.scalars(select(Transfer).order_by(Transfer.id))
        ]
        alignments = sorted(
            (
                a.source_segment_id,
                a.target_segment_id,
                a.path,
                a.via_segment_id,
                np.asarray(a.arrays["matrix"]).tobytes(),
            )
            for a in s.scalars(select(SegmentAlignment))
        )
        mesh_alignments = sorted(
            (a.source_mesh_id, a.target_mesh_id, np.asarray(a.arrays["matrix"]).tobytes())
            for a in s.scalars(select(MeshAlignment))
        )
        sources = sorted(
            (g.id, g.robustness, g.segment_id)
            for g in s.scalars(select(Grasp).where(Grasp.kind == GraspKind.HUMAN))
        )
    return {
        "transfers": transfers,
        "alignments": alignments,
        "mesh_alignments": mesh_alignments,
        "sources": sources,
    }


def _forget(factory: SM, grasp_ids: list[int]) -> None:
    """Back to the state before the propagation: its rows and alignments gone."""
    with session_scope(factory) as s:
        transferred = select(Grasp.id).where(Grasp.kind == GraspKind.TRANSFERRED)
        s.execute(delete(Label).where(Label.grasp_id.in_(transferred)))
        s.execute(delete(Transfer))
        s.execute(delete(Grasp).where(Grasp.kind == GraspKind.TRANSFERRED))
        s.execute(delete(SegmentAlignment))
        s.execute(delete(MeshAlignment))
        s.execute(
            update(Grasp).where(Grasp.id.in_(grasp_ids)).values(robustness=None, segment_id=None)
        )


def _propagate(factory: SM, grasp_ids: list[int], monkeypatch, cached: int, chunk: int):
    """One propagation with ``CACHED_MESHES=cached`` and ``TARGET_CHUNK=chunk``; its
    result and the most meshes the transferer ever held heavy caches for."""
    most = [0]
    touch = GraspTransferer._touch

    def counting(self, mesh) -> None:
        touch(self, mesh)
        most[0] = max(most[0], len(self.cached_meshes))

    with monkeypatch.context() as m:
        m.setattr(propagate_module, "CACHED_MESHES", cached)
        m.setattr(propagate_module, "TARGET_CHUNK", chunk)
        m.setattr(GraspTransferer, "_touch", counting)
        result = propagate_module.propagate(factory, grasp_ids, replan=True)
    return result, most[0]


def test_a_small_mesh_cache_propagates_the_same_rows_as_a_large_one(
    factory: SM, mug_files, monkeypatch
) -> None:
    params = {"seed": 0, "robustness": {"n_samples": 10}, "transfer": {"fallback": "nearest"}}
    mesh_ids = _segmented(factory, mug_files, params)
    grasp_ids = []
    # Two grasps on the first mug's handle (one group: their rows are ordered by grasp,
    # then target, whatever the chunks) and one on the second's (another group).
    for mesh_id, shift in ((mesh_ids[0], 0.0), (mesh_ids[0], 0.002), (mesh_ids[1], 0.0)):
        with factory() as s:
            spec = handle_spec(s, mesh_id)
        spec["center"][2] += shift
        with session_scope(factory) as s:
            (row,) = add_grasps(s, s.get(Mesh, mesh_id), [spec], GraspKind.HUMAN)
            grasp_ids.append(row.id)
    # The last mug's handle leaves the cluster: the nearest-segment fallback serves it.
    _unclustered_handle(factory, grasp_ids[0], mesh_ids[-1])

    small, most_small = _propagate(factory, grasp_ids, monkeypatch, cached=2, chunk=1)
    streamed = _rows(factory)
    _forget(factory, grasp_ids)
    large, most_large = _propagate(factory, grasp_ids, monkeypatch, cached=1000, chunk=1000)
    whole = _rows(factory)

    assert most_small == 2 and most_large == N_MUGS  # the small cache really was small
    assert small == large
    assert small["transfers"] == 3 * (N_MUGS - 1) and small["succeeded"] >= N_MUGS
    assert any(t[5] == "nearest" for t in whole["transfers"])  # the fallback ran
    assert whole["alignments"] and whole["sources"][0][1] is not None
    for name, rows in whole.items():
        assert streamed[name] == rows, name
