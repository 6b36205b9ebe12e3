"""Stored segment-pair alignments: the library's array form, the align_category job and
their reuse by propagation, representatives (registrations to them only, composed maps
stored with their route, a mesh added later) (SQLite and Postgres)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.alignment import Alignment
from segxfer.datasets.synthetic import make_category
from segxfer.representatives import representative_pairs
from segxfer.transfer import TransferMesh
from segxferd.store.alignments import alignment_key, load_alignments, load_representatives
from segxferd.store.db import session_scope
from segxferd.store.grasps import add_grasps
from segxferd.store.jobs import PAYLOADS, JobKind
from segxferd.store.models import (
    Category,
    Grasp,
    GraspKind,
    Job,
    JobPriority,
    JobStatus,
    Mesh,
    Segment,
    SegmentAlignment,
    Segmentation,
    Transfer,
)
from segxferd.store.params import category_params
from segxferd.store.repo import add_mesh, create_category
from segxferd.store.segmentations import load_mesh_data, segment_id_map, segments_by_mesh
from segxferd.workers import JobContext, Worker, enqueue, insert_job
from segxferd.workers.align import MAX_CHUNK_PAIRS, chunk_size, cluster_pairs
from segxferd.workers.handlers import make_handlers

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


def _run(factory: SM, kind: str, payload: dict | None) -> Job:
    """Enqueue ``payload`` (None: use the oldest queued job of ``kind``) and run it."""
    with session_scope(factory) as s:
        if payload is None:
            job_id = s.scalars(
                select(Job.id)
                .where(Job.kind == kind, Job.status == JobStatus.QUEUED)
                .order_by(Job.id)
            ).first()
        else:
            job_id = enqueue(s, PAYLOADS[JobKind(kind)](**payload)).id
    assert Worker(factory, make_handlers(factory), kinds=[kind]).run(max_jobs=1) == 1
    with factory() as s:
        return s.get(Job, job_id)


@pytest.fixture(scope="module")
def mugs():
    return make_category("mug", 3, seed=0, target_faces=1200)


@pytest.fixture
def category(factory: SM, mugs) -> int:
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", {"seed": 0, "robustness": {"n_samples": 10}})
        for m in mugs:
            text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
            add_mesh(s, cat, m.name, text.encode(), "off")
        cat_id = cat.id
    assert _run(factory, "segment_category", {"category_id": cat_id}).status == JobStatus.SUCCEEDED
    with factory() as s:  # segment_category queued the alignment of its pairs
        queued = s.scalars(select(Job).where(Job.kind == "align_category")).all()
        assert [j.payload["category_id"] for j in queued] == [cat_id]
    return cat_id


def _loaded(factory: SM, cat_id: int):
    with factory() as s:
        params = category_params(s.get(Category, cat_id).params)
        segments = segments_by_mesh(s, cat_id)
        meshes, _ = load_mesh_data(s, set(segments), segments)
    transferer = params.transferer(
        {k: TransferMesh(m.vertices, m.faces, m.labels, m.cluster_ids) for k, m in meshes.items()}
    )
    cluster_of = {(k, i): int(c) for k, m in meshes.items() for i, c in enumerate(m.cluster_ids)}
    return transferer, cluster_pairs(cluster_of), segment_id_map(meshes)


def test_alignment_arrays_round_trip(factory: SM, category: int) -> None:
    transferer, pairs, _ = _loaded(factory, category)
    a = transferer.alignment(*pairs[0])
    b = Alignment.from_arrays(a.to_arrays())
    points = np.random.default_rng(0).normal(size=(20, 3))
    assert np.array_equal(b.matrix, a.matrix) and np.allclose(
        b.map_points(points), a.map_points(points)
    )
    assert (b.lcp, b.rms, b.path, b.super4pcs_ran) == (a.lcp, a.rms, a.path, a.super4pcs_ran)
    assert np.allclose(b.source.apply(points), a.source.apply(points))
    with pytest.raises(ValueError, match="matrix"):
        Alignment.from_arrays({**a.to_arrays(), "matrix": np.eye(3)})


def test_align_job_stores_every_pair_once_and_propagation_reuses_them(
    factory: SM, category: int
) -> None:
    transferer, pairs, segment_ids = _loaded(factory, category)
    # 3 mugs, body and handle clusters: each segment pairs with its 2 counterparts.
    assert len(pairs) == 2 * 3 * 2
    job = _run(factory, "align_category", None)  # the one segment_category queued
    assert job.status == JobStatus.SUCCEEDED, job.error
    # chunks: FIRST_CHUNK_PAIRS (8) first, the other 4 in one or more (sized by time)
    assert job.result.pop("chunks") >= 2
    # Three meshes, three representatives per cluster: every segment is one.
    modes = {"alignment_pairs": "representatives", "representatives": 6}
    assert job.result == {"pairs": 12, "stored_before": 0, "computed": 12, "stored": 12, **modes}
    again = _run(factory, "align_category", {"category_id": category})
    assert again.result == {
        "pairs": 12,
        "stored_before": 12,
        "computed": 0,
        "stored": 0,
        "chunks": 0,
        **modes,
    }
    with factory() as s:
        assert s.scalar(select(func.count(SegmentAlignment.id))) == 12
        keys = set(s.scalars(select(SegmentAlignment.params_key)))
        assert keys == {alignment_key(transferer)}
    # What was stored is what a serial computation gives.
    fresh, _, _ = _loaded(factory, category)
    with factory() as s:
        assert load_alignments(s, fresh, pairs, segment_ids) == 12
    for pair in pairs[:4]:
        assert np.allclose(fresh.alignments[pair].matrix, transferer.alignment(*pair).matrix)

    # A new grasp on the first mug: propagated with no registration at all.
    shape = make_category("mug", 1, seed=0, target_faces=1200)[0]
    faces = np.nonzero(shape.labels == 1)[0]
    tm = shape.to_trimesh()
    with session_scope(factory) as s:
        mesh = s.scalars(select(Mesh).where(Mesh.category_id == category).order_by(Mesh.id)).first()
        specs = [
            {
                "center": (tm.triangles_center[f] - 0.004 * tm.face_normals[f]).tolist(),
                "axis": (-tm.face_normals[f]).tolist(),
            }
            for f in faces[::60][:6]
        ]
        rows = []
        for spec in specs:  # keep the lines that close on this mesh
            try:
                rows += add_grasps(s, mesh, [spec], GraspKind.HUMAN)
            except ValueError:
                continue
        assert rows
        ids = [r.id for r in rows]
    job = _run(factory, "propagate_grasps", {"grasp_ids": ids})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["alignments_computed"] == 0
    assert job.result["alignments_reused"] >= 2
    with factory() as s:
        assert s.scalar(select(func.count(SegmentAlignment.id))) == 12  # nothing added


def test_chunk_size_aims_at_the_target_seconds_within_bounds() -> None:
    assert chunk_size(0.1, 2, target=1.0) == 10  # 1 s of 0.1 s pairs
    assert chunk_size(0.05, 2, target=0.5) == 10
    assert chunk_size(2.0, 2, target=1.0) == 2  # slow pairs: one per fan-out worker
    assert chunk_size(2.0, -1, target=1.0) == 2  # a Dask cluster of unknown size
    assert chunk_size(2.0, 1, target=1.0) == 1
    assert chunk_size(1e-6, 2) == MAX_CHUNK_PAIRS
    assert chunk_size(0.0, 2) == MAX_CHUNK_PAIRS
    with pytest.raises(ValueError, match="seconds_per_pair"):
        chunk_size(-1.0, 2)


@pytest.mark.parametrize(
    ("ask_seconds", "queued_at_ask", "stored_at_yield"),
    [
        (1e9, 1, 0),  # queued as the job starts: it yields before loading anything
        (1e9, 2, 0),  # queued while it loads the category: it yields once loaded
        (1e9, 4, 8),  # asked between chunks only (after the start, the load and the
        # first chunk's ask): the first chunk (8 pairs) stored
        (0.0, 5, 2),  # asked after every pair: queued after the second pair
    ],
    ids=["at-the-start", "after-loading", "between-chunks", "within-a-chunk"],
)
def test_align_job_yields_to_interactive_work_and_resumes_with_the_same_alignments(
    factory: SM, category: int, monkeypatch, ask_seconds, queued_at_ask, stored_at_yield
) -> None:
    """An interactive job queued while the alignment runs: the alignment job stores
    the pairs it has and gives the worker back (re-queued, the attempt not counted),
    the interactive job runs, the alignment resumes from what was stored and ends
    with every pair stored once, as a run without a yield computes them."""
    import segxferd.workers.align as align

    monkeypatch.setattr(align, "ASK_SECONDS", ask_seconds)
    real_yield = JobContext.yield_to_interactive
    asked: list[int] = []

    def queue_then_ask(ctx: JobContext) -> None:
        asked.append(ctx.job_id)
        if len(asked) == queued_at_ask:
            with session_scope(factory) as s:
                insert_job(s, "note", {}, priority=JobPriority.INTERACTIVE)
        real_yield(ctx)

    monkeypatch.setattr(JobContext, "yield_to_interactive", queue_then_ask)
    ran: list[str] = []
    handlers = {**make_handlers(factory), "note": lambda ctx: ran.append("note") or {}}
    worker = Worker(factory, handlers, worker_id="w")
    with factory() as s:
        align_id = s.scalars(select(Job.id).where(Job.kind == "align_category")).one()

    assert worker.run_once()  # up to the yield
    with factory() as s:
        yielded = s.get(Job, align_id)
        assert (yielded.status, yielded.attempts) == (JobStatus.QUEUED, 0)
        assert s.scalar(select(func.count(SegmentAlignment.id))) == stored_at_yield
    assert worker.run_once() and ran == ["note"]  # the interactive job next
    assert worker.run_once()  # the alignment again, from where it was
    with factory() as s:
        job = s.get(Job, align_id)
        assert (job.status, job.attempts) == (JobStatus.SUCCEEDED, 1)
        assert s.scalar(select(func.count(SegmentAlignment.id))) == 12
    assert job.result["stored_before"] == stored_at_yield
    assert job.result["computed"] == 12 - stored_at_yield
    assert not worker.run_once()
    transferer, pairs, segment_ids = _loaded(factory, category)
    fresh, _, _ = _loaded(factory, category)
    with factory() as s:
        assert load_alignments(s, fresh, pairs, segment_ids) == 12
    for pair in pairs:
        assert np.allclose(fresh.alignments[pair].matrix, transferer.alignment(*pair).matrix)


# --------------------------------------------------------------------------- representatives


@pytest.fixture(scope="module")
def six_mugs():
    return make_category("mug", 6, seed=0, target_faces=1200)


def _segmented(factory: SM, shapes, transfer: dict) -> int:
    """A category of ``shapes`` with ``transfer`` parameters, segmented and clustered."""
    with session_scope(factory) as s:
        cat = create_category(
            s, "many mugs", {"seed": 0, "robustness": {"n_samples": 10}, "transfer": transfer}
        )
        for m in shapes:
            text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
            add_mesh(s, cat, m.name, text.encode(), "off")
        cat_id = cat.id
    assert _run(factory, "segment_category", {"category_id": cat_id}).status == JobStatus.SUCCEEDED
    return cat_id


def _members(factory: SM, cat_id: int) -> dict[int, list[tuple[int, int]]]:
    """cluster id -> [(mesh id, segment id)] of the category's clustered segments."""
    with factory() as s:
        rows = s.execute(
            select(Segment.cluster_id, Segmentation.mesh_id, Segment.id)
            .join(Segmentation, Segmentation.id == Segment.segmentation_id)
            .join(Mesh, Mesh.id == Segmentation.mesh_id)
            .where(Mesh.category_id == cat_id, Segment.cluster_id.is_not(None))
            .order_by(Segment.id)
        ).all()
    out: dict[int, list[tuple[int, int]]] = {}
    for c, m, sid in rows:
        out.setdefault(int(c), []).append((int(m), int(sid)))
    return out


def _expected_pairs(members: dict, reps: dict, only_mesh: int | None = None) -> set:
    """Segment-id pairs registered: each member (of ``only_mesh``) to and from each
    representative of its cluster on another mesh."""
    out = set()
    for c, segs in members.items():
        mesh_of = dict((sid, m) for m, sid in segs)
        keys = [(m, sid) for m, sid in segs if only_mesh is None or m == only_mesh]
        rep_keys = [(mesh_of[r], r) for r in reps.get(c, [])]
        out |= {(s[1], t[1]) for s, t in representative_pairs(keys, rep_keys)}
    return out


def _stored_pairs(factory: SM) -> dict[tuple[int, int], tuple[str, int | None]]:
    with factory() as s:
        rows = s.execute(
            select(
                SegmentAlignment.source_segment_id,
                SegmentAlignment.target_segment_id,
                SegmentAlignment.path,
                SegmentAlignment.via_segment_id,
            )
        ).all()
    return {(a, b): (path, via) for a, b, path, via in rows}


def _handle_grasps(factory: SM, mesh_id: int, shape) -> list[int]:
    tm = shape.to_trimesh()
    faces = np.nonzero(shape.labels == 1)[0]
    ids = []
    with session_scope(factory) as s:
        mesh = s.get(Mesh, mesh_id)
        for f in faces[::40][:8]:
            spec = {
                "center": (tm.triangles_center[f] - 0.004 * tm.face_normals[f]).tolist(),
                "axis": (-tm.face_normals[f]).tolist(),
            }
            try:
                ids += [r.id for r in add_grasps(s, mesh, [spec], GraspKind.HUMAN)]
            except ValueError:
                continue
    assert ids
    return ids


def test_align_job_registers_to_representatives_and_propagation_composes(
    factory: SM, six_mugs
) -> None:
    shapes = six_mugs[:5]
    # No fallback: every pair propagation adds is one of the cluster's.
    cat_id = _segmented(factory, shapes, {"representatives": 2, "fallback": None})
    job = _run(factory, "align_category", None)
    assert job.status == JobStatus.SUCCEEDED, job.error
    with factory() as s:
        reps = load_representatives(s, cat_id)
    members = _members(factory, cat_id)
    assert set(reps) == set(members)
    for c, ids in reps.items():  # two per cluster, on distinct meshes
        mesh_of = dict((sid, m) for m, sid in members[c])
        assert len(ids) == min(2, len({m for m, _ in members[c]}))
        assert len({mesh_of[r] for r in ids}) == len(ids)
    expected = _expected_pairs(members, reps)
    stored = _stored_pairs(factory)
    assert set(stored) == expected
    assert all(path != "composed" and via is None for path, via in stored.values())
    every = sum(
        len({m for m, _ in segs}) * (len({m for m, _ in segs}) - 1) for segs in members.values()
    )
    assert len(expected) < every  # fewer than all ordered pairs
    assert job.result["pairs"] == job.result["computed"] == job.result["stored"] == len(expected)
    assert job.result["representatives"] == sum(len(v) for v in reps.values())

    # Grasps on a mesh holding no representative, propagated: the pairs between two
    # segments that are not representatives are composed (or registered when low).
    rep_ids = {r for ids in reps.values() for r in ids}
    with factory() as s:
        mesh_ids = list(
            s.scalars(select(Mesh.id).where(Mesh.category_id == cat_id).order_by(Mesh.id))
        )
    rep_meshes = {m for segs in members.values() for m, sid in segs if sid in rep_ids}
    source = next(i for i, m in enumerate(mesh_ids) if m not in rep_meshes)
    ids = _handle_grasps(factory, mesh_ids[source], shapes[source])
    job = _run(factory, "propagate_grasps", {"grasp_ids": ids})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["succeeded"] > 0
    after = _stored_pairs(factory)
    added = {p: v for p, v in after.items() if p not in stored}
    # Composed through a representative (which the row names), or a flip of the
    # pair's own frames that beat the composed maps (no representative).
    composed = {p: v for p, v in added.items() if v[0] in ("composed", "flip")}
    assert composed, added
    assert all(p[0] not in rep_ids and p[1] not in rep_ids for p in composed)
    assert all((via in rep_ids) == (path == "composed") for path, via in composed.values())
    # Registered during propagation: only pairs whose composed map scored low (kept
    # when the registration is better), never a pair with a representative again.
    direct = [p for p, v in added.items() if v[0] not in ("composed", "flip")]
    assert all(p[0] not in rep_ids and p[1] not in rep_ids for p in direct)
    assert len(direct) <= job.result["alignments_computed"] <= len(added)
    with factory() as s:
        paths = set(s.scalars(select(Transfer.path).where(Transfer.method == "segment")))
    assert paths & {"composed", "flip"}
    # Read back by a later propagation: nothing registered again.
    more = _handle_grasps(factory, mesh_ids[source], shapes[source])
    again = _run(factory, "propagate_grasps", {"grasp_ids": [i for i in more if i not in ids]})
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["alignments_computed"] == 0


def test_a_grasp_propagated_before_the_alignment_registers_its_pairs_directly(
    factory: SM, six_mugs
) -> None:
    """A propagation that comes before the category's ``align_category`` job (a grasp
    added right after an upload) registers each of its pairs directly, one
    registration a target, not the legs the alignment job will register; the stored
    pairs serve the next grasp, and after the alignment nothing is registered again."""
    shapes = six_mugs[:5]
    cat_id = _segmented(factory, shapes, {"representatives": 2, "fallback": None})
    members = _members(factory, cat_id)
    with factory() as s:
        mesh_ids = list(
            s.scalars(select(Mesh.id).where(Mesh.category_id == cat_id).order_by(Mesh.id))
        )
    ids = _handle_grasps(factory, mesh_ids[0], shapes[0])
    job = _run(factory, "propagate_grasps", {"grasp_ids": ids})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["succeeded"] > 0
    with factory() as s:
        reps = load_representatives(s, cat_id)  # chosen by the propagation
        sources = set(s.scalars(select(Grasp.segment_id).where(Grasp.id.in_(ids))))
    stored = _stored_pairs(factory)
    assert stored and job.result["alignments_computed"] == len(stored)
    # Every stored pair starts at a grasp's segment: no representative's legs, and
    # one pair per target segment of the cluster (the representatives' included).
    assert {a for a, _ in stored} == sources
    cluster = next(c for c, segs in members.items() if any(sid in sources for _, sid in segs))
    targets = {sid for m, sid in members[cluster] if m != mesh_ids[0]}
    assert {b for _, b in stored} == targets
    assert all(path != "composed" for path, _ in stored.values())
    assert set(reps[cluster]) & targets  # the representatives were targets like any other

    more = [i for i in _handle_grasps(factory, mesh_ids[0], shapes[0]) if i not in ids]
    again = _run(factory, "propagate_grasps", {"grasp_ids": more})
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["alignments_computed"] == 0  # the direct pairs read back
    assert _run(factory, "align_category", None).status == JobStatus.SUCCEEDED
    assert set(_expected_pairs(members, reps)) <= set(_stored_pairs(factory))


def test_an_added_mesh_is_registered_to_the_representatives_only(factory: SM, six_mugs) -> None:
    cat_id = _segmented(factory, six_mugs[:5], {"representatives": 2})
    assert _run(factory, "align_category", None).status == JobStatus.SUCCEEDED
    with factory() as s:
        reps = load_representatives(s, cat_id)
    before = _stored_pairs(factory)
    new = six_mugs[5]
    with session_scope(factory) as s:
        text = trimesh.Trimesh(new.vertices, new.faces, process=False).export(file_type="off")
        new_id = add_mesh(s, s.get(Category, cat_id), new.name, text.encode(), "off").id
    job = _run(factory, "add_mesh", {"mesh_id": new_id, "category_id": cat_id})
    assert job.status == JobStatus.SUCCEEDED, job.error
    with factory() as s:
        assert load_representatives(s, cat_id) == reps  # chosen once, kept
    added = set(_stored_pairs(factory)) - set(before)
    expected = _expected_pairs(_members(factory, cat_id), reps, only_mesh=new_id)
    assert added == expected and len(expected) > 0
    assert job.result["registered"] == len(expected)
    assert job.result["propagation"] is None  # no grasps yet


def test_all_pairs_mode_registers_every_pair_and_ignores_composed_rows(
    factory: SM, six_mugs
) -> None:
    cat_id = _segmented(factory, six_mugs[:4], {"alignment_pairs": "all"})
    job = _run(factory, "align_category", None)
    assert job.status == JobStatus.SUCCEEDED, job.error
    members = _members(factory, cat_id)
    every = {(s, t) for segs in members.values() for ms, s in segs for mt, t in segs if ms != mt}
    assert set(_stored_pairs(factory)) == every
    assert job.result["alignment_pairs"] == "all" and job.result["representatives"] == 0
    with factory() as s:
        assert load_representatives(s, cat_id) == {}
