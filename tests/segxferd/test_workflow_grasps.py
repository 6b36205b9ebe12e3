"""The grasp workflows: propagate_grasps, sample_grasps and add_mesh through the real Worker.

Each test runs on SQLite and on a fresh Postgres schema (the shared ``_db`` fixtures).
Three synthetic mugs (~1600 faces each, metres) are uploaded as OFF and segmented by
the real ``segment_category`` job (body and handle: two clusters); a fourth mug comes
later for ``add_mesh``.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.datasets.synthetic import make_category
from segxfer.grasp import GripperSpec
from segxfer.transfer import GraspTransferer, TransferMesh
from segxferd.settings import Settings
from segxferd.store.db import session_scope
from segxferd.store.grasps import add_grasps
from segxferd.store.labels import add_grasp_label
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Grasp,
    GraspKind,
    Job,
    JobStatus,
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
from segxferd.workers import propagate as propagate_module
from segxferd.workers.handlers import make_handlers
from tests.segxferd._grasphelpers import handle_spec

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]

#: Category params: few robustness samples keep the tests fast.
PARAMS = {"seed": 0, "robustness": {"n_samples": 10}}


def _off(m) -> tuple[str, bytes]:
    text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
    return m.name, text.encode() if isinstance(text, str) else text


@pytest.fixture(scope="module")
def mugs():
    """Four synthetic mugs (the first three are make_category('mug', 3, ...))."""
    return make_category("mug", 4, seed=0, target_faces=1500)


@pytest.fixture(scope="module")
def mug_files(mugs) -> list[tuple[str, bytes]]:
    return [_off(m) for m in mugs]


def _run(factory: SM, kind: str, payload: dict, settings: Settings | None = None, **kw) -> Job:
    with session_scope(factory) as s:
        job_id = insert_job(s, kind, payload, **kw).id
    return _run_id(factory, job_id, settings)


def _run_id(factory: SM, job_id: int, settings: Settings | None = None) -> Job:
    handlers = make_handlers(factory, settings=settings)
    with factory() as s:
        kind = s.get(Job, job_id).kind  # run only it (segment_category queues an align job)
    assert Worker(factory, handlers, lease_seconds=30, kinds=[kind]).run(max_jobs=1) == 1
    with factory() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _rerun(factory: SM, job_id: int) -> Job:
    """Deliver a finished job again (at-least-once delivery), same id and payload."""
    with session_scope(factory) as s:
        job = s.get(Job, job_id)
        job.status, job.attempts, job.lease_owner = JobStatus.QUEUED, 0, None
    return _run_id(factory, job_id)


def _processed(factory: SM, mug_files) -> tuple[int, list[int]]:
    """Three mugs uploaded and segmented; (category id, mesh ids)."""
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", PARAMS)
        for name, data in mug_files[:3]:
            add_mesh(s, cat, name, data, "off")
        cat_id = cat.id
    job = _run(factory, "segment_category", {"category_id": cat_id})
    assert job.status == JobStatus.SUCCEEDED, job.error
    with factory() as s:
        return cat_id, [m.id for m in load_category_meshes(s, cat_id)]


def _handle_spec(factory: SM, mesh_id: int) -> dict:
    """A center+axis line across the handle of a mug: the jaws squeeze its thickness."""
    with factory() as s:
        return handle_spec(s, mesh_id)


def _add_human(factory: SM, mesh_id: int, label: str | None = None) -> int:
    spec = _handle_spec(factory, mesh_id)
    with session_scope(factory) as s:
        (row,) = add_grasps(s, s.get(Mesh, mesh_id), [spec], GraspKind.HUMAN)
        if label:
            add_grasp_label(s, row.id, label)
        return row.id


def _count(factory: SM, model) -> int:
    with factory() as s:
        return s.scalar(select(func.count()).select_from(model))


def test_propagate_grasps_job(factory: SM, mug_files) -> None:
    _, mesh_ids = _processed(factory, mug_files)
    gid = _add_human(factory, mesh_ids[0], label="hand-over")
    with factory() as s:
        src = s.get(Grasp, gid)
        # The line closes on the handle: both contacts on one segment, a narrow grasp.
        seg = s.scalars(select(Segmentation).where(Segmentation.mesh_id == mesh_ids[0])).one()
        assert seg.labels[src.c1_face] == seg.labels[src.c2_face]
        assert src.segment_id is not None and 0.005 < src.width < 0.03
        assert src.robustness is None
        source_segment = s.get(Segment, src.segment_id)
        cluster_id = source_segment.cluster_id
        targets = s.scalars(
            select(Segment)
            .where(Segment.cluster_id == cluster_id, Segment.id != source_segment.id)
            .order_by(Segment.id)
        ).all()
        target_meshes = {t.segmentation.mesh_id for t in targets}
    assert len(targets) == 2 and target_meshes == set(mesh_ids[1:])

    job = _run(factory, "propagate_grasps", {"grasp_ids": [gid], "replan": True})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["grasps"] == 1 and job.result["transfers"] == 2
    assert job.result["succeeded"] == 2, job.result

    with factory() as s:
        src = s.get(Grasp, gid)
        assert 0.0 <= src.robustness <= 1.0
        transfers = s.scalars(select(Transfer).order_by(Transfer.target_mesh_id)).all()
        assert {t.target_segment_id for t in transfers} == {t.id for t in targets}
        for t in transfers:
            assert t.source_grasp_id == gid and t.source_segment_id == src.segment_id
            assert t.method == "segment" and t.contacts == "jaws" and t.reason is None
            assert (
                t.transform.shape == (4, 4) and 0 < t.lcp <= 1 and t.path in ("frame", "super4pcs")
            )
            res = t.result_grasp
            assert res.kind == GraspKind.TRANSFERRED
            assert res.parent_id == gid and res.root_id == gid
            assert res.mesh_id == t.target_mesh_id and res.segment_id == t.target_segment_id
            assert s.get(Segment, res.segment_id).cluster_id == cluster_id
            assert 0.0 <= res.robustness <= 1.0 and 0.0 < res.confidence < 1.0
            # Its contacts lie on the target mesh (re-applied barycentrics = the points).
            mesh = s.get(Mesh, res.mesh_id)
            v = mesh.vertices * mesh.scale
            p1 = res.barycentrics[0] @ v[mesh.faces[res.c1_face]]
            p2 = res.barycentrics[1] @ v[mesh.faces[res.c2_face]]
            np.testing.assert_allclose((p1 + p2) / 2, res.center, atol=1e-9)
            assert res.width == pytest.approx(np.linalg.norm(p2 - p1))
        # The task label reached the transferred grasps, recording its origin.
        copies = s.scalars(select(Label).where(Label.origin_label_id.is_not(None))).all()
        assert {c.grasp_id for c in copies} == {t.result_grasp_id for t in transfers}
    counts = (_count(factory, Grasp), _count(factory, Transfer), _count(factory, Label))
    assert counts == (3, 2, 3)

    # The same job delivered again, and a new job with the same payload: no new rows.
    again = _rerun(factory, job.id)
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["transfers"] == 0 and again.result["existing"] == 2
    other = _run(factory, "propagate_grasps", {"grasp_ids": [gid], "replan": True})
    assert other.status == JobStatus.SUCCEEDED and other.result["transfers"] == 0
    assert (_count(factory, Grasp), _count(factory, Transfer), _count(factory, Label)) == counts


def _unclustered_handle(factory: SM, source_grasp: int, mesh_id: int) -> int:
    """Take ``mesh_id``'s segment in the source grasp's cluster out of every cluster."""
    with session_scope(factory) as s:
        cluster_id = s.get(Segment, s.get(Grasp, source_grasp).segment_id).cluster_id
        seg = s.scalars(
            select(Segment)
            .join(Segmentation, Segment.segmentation_id == Segmentation.id)
            .where(Segmentation.mesh_id == mesh_id, Segment.cluster_id == cluster_id)
        ).one()
        seg.cluster_id = None
        return seg.id


@pytest.mark.parametrize("fallback", ["full", "nearest", None])
def test_propagate_falls_back_to_the_whole_mesh(factory: SM, mug_files, fallback) -> None:
    """A mesh with no segment in the grasp's cluster gets the whole-mesh transfer
    (or with "nearest", first its segment nearest in D2), recorded as a fallback,
    and it lands on that mesh's handle; ``fallback: null`` (the paper's method)
    leaves the mesh without an attempt."""
    cat_id, mesh_ids = _processed(factory, mug_files)
    with session_scope(factory) as s:
        s.get(Category, cat_id).params = {**PARAMS, "transfer": {"fallback": fallback}}
    gid = _add_human(factory, mesh_ids[0])
    handle = _unclustered_handle(factory, gid, mesh_ids[2])

    job = _run(factory, "propagate_grasps", {"grasp_ids": [gid]})
    assert job.status == JobStatus.SUCCEEDED, job.error
    with factory() as s:
        rows = s.scalars(select(Transfer).order_by(Transfer.target_mesh_id)).all()
        assert [t.target_mesh_id for t in rows] == mesh_ids[1 : 3 if fallback else 2]
        direct = rows[0]
        assert (direct.method, direct.fallback, direct.reason) == ("segment", None, None)
        if fallback is None:
            return
        back = rows[1]
        if fallback == "nearest":
            # The handle is the mesh's segment nearest the source handle in D2.
            assert (back.method, back.fallback, back.reason) == ("segment", "nearest", None)
            assert back.target_segment_id == handle
            # Its alignment is stored like any segment pair's, for the next grasp.
            stored = s.scalars(
                select(SegmentAlignment).where(
                    SegmentAlignment.source_segment_id == back.source_segment_id,
                    SegmentAlignment.target_segment_id == handle,
                )
            ).all()
            assert len(stored) == 1
        else:
            assert (back.method, back.fallback, back.reason) == ("full", "full", None)
            assert back.source_segment_id is None and back.target_segment_id is None
        assert back.transform.shape == (4, 4) and 0 < back.lcp <= 1
        res = back.result_grasp
        assert res.mesh_id == mesh_ids[2] and res.parent_id == gid
        # The whole-mesh alignment put the handle grasp on the target's handle.
        assert res.segment_id == handle
    assert job.result["transfers"] == 2 and job.result["succeeded"] == 2

    again = _rerun(factory, job.id)
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["transfers"] == 0 and again.result["existing"] == 1
    assert _count(factory, Transfer) == 2


def test_a_stored_whole_mesh_alignment_serves_the_next_grasp(factory: SM, mug_files) -> None:
    """The whole-mesh fallback's registration is stored (``mesh_alignments``) with the
    first grasp's results; a second grasp of the same mesh reads it and registers
    nothing, and lands where a fresh registration puts it."""
    cat_id, mesh_ids = _processed(factory, mug_files)
    with session_scope(factory) as s:
        s.get(Category, cat_id).params = {**PARAMS, "transfer": {"fallback": "full"}}
    first = _add_human(factory, mesh_ids[0])
    _unclustered_handle(factory, first, mesh_ids[2])

    job = _run(factory, "propagate_grasps", {"grasp_ids": [first]})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert (job.result["mesh_alignments_computed"], job.result["mesh_alignments_reused"]) == (1, 0)
    with factory() as s:
        (row,) = s.scalars(select(MeshAlignment)).all()
        assert (row.source_mesh_id, row.target_mesh_id) == (mesh_ids[0], mesh_ids[2])
        assert row.arrays["matrix"].shape == (4, 4) and 0 < row.lcp <= 1

    # A second handle grasp, 2 mm along the handle: a new source, the same mesh pair.
    spec = _handle_spec(factory, mesh_ids[0])
    spec["center"][2] += 0.002
    with session_scope(factory) as s:
        (second,) = add_grasps(s, s.get(Mesh, mesh_ids[0]), [spec], GraspKind.HUMAN)
        second = second.id
    again = _run(factory, "propagate_grasps", {"grasp_ids": [second]})
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["mesh_alignments_computed"] == 0
    assert again.result["mesh_alignments_reused"] == 1
    assert _count(factory, MeshAlignment) == 1  # nothing added
    with factory() as s:
        back = s.scalars(
            select(Transfer).where(
                Transfer.source_grasp_id == second, Transfer.target_mesh_id == mesh_ids[2]
            )
        ).one()
        assert (back.method, back.fallback) == ("full", "full")
        # The reused map is the registration the first job computed.
        np.testing.assert_allclose(back.transform, row.arrays["matrix"])


def test_a_stored_nearest_segment_alignment_serves_the_next_grasp(factory: SM, mug_files) -> None:
    """The ``"nearest"`` fallback's segment pair is stored with the first grasp's
    results and read back by the next grasp of the same segment, which registers
    nothing (before, each grasp registered that pair again)."""
    cat_id, mesh_ids = _processed(factory, mug_files)
    with session_scope(factory) as s:
        s.get(Category, cat_id).params = {**PARAMS, "transfer": {"fallback": "nearest"}}
    first = _add_human(factory, mesh_ids[0])
    handle = _unclustered_handle(factory, first, mesh_ids[2])

    job = _run(factory, "propagate_grasps", {"grasp_ids": [first]})
    assert job.status == JobStatus.SUCCEEDED, job.error
    computed = job.result["alignments_computed"]
    assert computed >= 1  # the direct pair (unless the align job ran) and the nearest one

    spec = _handle_spec(factory, mesh_ids[0])
    spec["center"][2] += 0.002
    with session_scope(factory) as s:
        (second,) = add_grasps(s, s.get(Mesh, mesh_ids[0]), [spec], GraspKind.HUMAN)
        second = second.id
    stored = _count(factory, SegmentAlignment)
    again = _run(factory, "propagate_grasps", {"grasp_ids": [second]})
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["alignments_computed"] == 0
    assert again.result["alignments_reused"] == computed
    assert _count(factory, SegmentAlignment) == stored  # nothing added
    with factory() as s:
        rows = {
            t.source_grasp_id: t
            for t in s.scalars(select(Transfer).where(Transfer.target_segment_id == handle))
        }
        assert rows[second].fallback == "nearest"
        # The reused map is the registration the first job computed.
        np.testing.assert_allclose(rows[second].transform, rows[first].transform)


def test_a_grasp_off_its_segment_is_counted_once_however_the_targets_are_split(
    factory: SM, mug_files, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A source grasp that touches no part of the segment it is filed under
    (``off_segment``: no target can be attempted) is seen by every fork's share of the
    targets; the job's summary counts it once, as one process does."""
    monkeypatch.setattr(propagate_module, "FORK_MIN_TARGETS", 2)
    _, mesh_ids = _processed(factory, mug_files)
    gid = _add_human(factory, mesh_ids[0])
    with factory() as s:
        (plan,) = propagate_module._load(s, [gid], None, None)
    (src,) = plan.sources
    mesh = plan.meshes[src.mesh_id]
    # File the handle grasp under another clustered segment of its mesh (the body's).
    other = next(
        i
        for i in range(len(mesh.cluster_ids))
        if i != src.segment_index and mesh.cluster_ids[i] >= 0
    )
    src.segment_index = other
    report = lambda fraction, message: None  # noqa: E731
    one = propagate_module._compute(plan, False, Settings(n_jobs=1), None, report, (0, 1))
    two = Settings(n_jobs=2)
    assert len(propagate_module._shares(plan, two, None)) == 2
    split = propagate_module._compute_shared(plan, False, two, None, report, (0, 1), factory)
    assert one.untransferable == split.untransferable == {("off_segment", gid)}
    # No segment transfer anywhere; the whole-mesh fallback serves the same meshes.
    assert {(r.target_mesh_id, r.fallback) for r in one.records} == {
        (m, "full") for m in mesh_ids[1:]
    }
    assert sorted((r.target_mesh_id, r.fallback) for r in split.records) == sorted(
        (r.target_mesh_id, r.fallback) for r in one.records
    )


def test_transfers_split_between_forks_are_the_serial_ones(
    factory: SM, mug_files, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With local fan-out the target meshes are split between forks of the job's
    process (here from 2 targets): the same attempts, maps, contacts and robustness
    as one process computes, the same alignments to store; and a job so split stores
    exactly those."""
    monkeypatch.setattr(propagate_module, "FORK_MIN_TARGETS", 2)
    _, mesh_ids = _processed(factory, mug_files)
    gid = _add_human(factory, mesh_ids[0])
    _unclustered_handle(factory, gid, mesh_ids[2])  # a fallback there (nearest segment)
    with factory() as s:
        (plan,) = propagate_module._load(s, [gid], None, None)
    two = Settings(n_jobs=2)
    assert propagate_module._shares(plan, two, None) == [
        frozenset({mesh_ids[0], mesh_ids[2]}),
        frozenset({mesh_ids[1]}),
    ]
    assert propagate_module._shares(plan, Settings(n_jobs=1), None) is None
    assert propagate_module._shares(plan, two, mesh_ids[1]) is None  # one target
    report = lambda fraction, message: None  # noqa: E731
    one = propagate_module._compute(plan, False, Settings(n_jobs=1), None, report, (0, 1))
    split = propagate_module._compute_shared(plan, False, two, None, report, (0, 1), factory)

    def key(r):
        return (r.target_mesh_id, r.target_segment_id, r.method, r.fallback)

    assert sorted(map(key, one.records)) == sorted(map(key, split.records))
    assert {key(r)[0] for r in split.records} == set(mesh_ids[1:])
    for a, b in zip(sorted(one.records, key=key), sorted(split.records, key=key), strict=True):
        assert (a.reason, a.path, a.robustness, a.confidence) == (
            b.reason,
            b.path,
            b.robustness,
            b.confidence,
        )
        np.testing.assert_array_equal(a.transform, b.transform)
        if a.grasp is not None:
            np.testing.assert_array_equal(a.grasp.center, b.grasp.center)
            np.testing.assert_array_equal(a.grasp.axis, b.grasp.axis)
    assert one.robustness == split.robustness and one.unattempted == split.unattempted
    assert set(one.aligned[1]) == set(split.aligned[1]) and one.mesh_pairs == split.mesh_pairs
    cached = split.aligned[0].alignments
    for pair in [*one.aligned[1], *one.mesh_pairs]:
        np.testing.assert_array_equal(one.aligned[0].alignments[pair].matrix, cached[pair].matrix)

    job = _run(factory, "propagate_grasps", {"grasp_ids": [gid]}, settings=two)
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["transfers"] == len(one.records)
    with factory() as s:
        rows = s.scalars(select(Transfer)).all()
        assert sorted((t.target_mesh_id, t.method, t.fallback, t.reason) for t in rows) == sorted(
            (r.target_mesh_id, r.method, r.fallback, r.reason) for r in one.records
        )
    assert any(r.fallback == "nearest" for r in one.records)  # on the unclustered handle


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        ({}, "grasp_ids"),
        ({"grasp_ids": []}, "grasp_ids"),
        ({"grasp_ids": ["1"]}, "grasp_ids"),
        ({"grasp_ids": [1], "replan": "yes"}, "replan"),
        ({"grasp_ids": [424242]}, "grasps [424242] not found"),
    ],
)
def test_propagate_bad_payload_fails_without_retries(factory: SM, payload, needle) -> None:
    job = _run(factory, "propagate_grasps", payload, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert needle in job.error


def test_propagating_a_transferred_grasp_fails(factory: SM, mug_files) -> None:
    _, mesh_ids = _processed(factory, mug_files)
    gid = _add_human(factory, mesh_ids[0])
    assert _run(factory, "propagate_grasps", {"grasp_ids": [gid]}).status == JobStatus.SUCCEEDED
    with factory() as s:
        child = s.scalars(select(Grasp.id).where(Grasp.parent_id == gid)).first()
    job = _run(factory, "propagate_grasps", {"grasp_ids": [child]}, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert "transferred themselves" in job.error


def test_sample_grasps_job(factory: SM, mug_files) -> None:
    _, mesh_ids = _processed(factory, mug_files)
    payload = {"mesh_id": mesh_ids[0], "n": 5, "seed": 3, "propagate": True, "replan": False}
    # Two processes for the per-pair alignments (results as serial: see the last test).
    job = _run(factory, "sample_grasps", payload, settings=Settings(n_jobs=2))
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert 1 <= job.result["sampled"] <= 5 and job.result["replaced"] == 0
    with factory() as s:
        rows = s.scalars(select(Grasp).where(Grasp.kind == GraspKind.SAMPLED)).all()
        assert len(rows) == job.result["sampled"]
        assert all(r.job_id == job.id and r.mesh_id == mesh_ids[0] for r in rows)
        assert all(r.segment_id is not None and 0.0 <= r.robustness <= 1.0 for r in rows)
        first = sorted((r.c1_face, r.c2_face, round(r.robustness, 9)) for r in rows)
        transfers = s.scalars(select(Transfer)).all()
        assert len(transfers) == job.result["propagation"]["transfers"] == 2 * len(rows)
        outcome = sorted((t.lcp, t.reason or "", t.target_segment_id) for t in transfers)
    counts = (_count(factory, Grasp), _count(factory, Transfer))

    again = _rerun(factory, job.id)
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["replaced"] == job.result["sampled"]
    assert (_count(factory, Grasp), _count(factory, Transfer)) == counts
    with factory() as s:
        rows = s.scalars(select(Grasp).where(Grasp.kind == GraspKind.SAMPLED)).all()
        assert sorted((r.c1_face, r.c2_face, round(r.robustness, 9)) for r in rows) == first
        # No transfer or transferred grasp of the replaced samples is left behind.
        ids = {r.id for r in rows}
        assert {t.source_grasp_id for t in s.scalars(select(Transfer))} <= ids
        roots = s.scalars(select(Grasp.root_id).where(Grasp.kind == GraspKind.TRANSFERRED))
        assert set(roots) <= ids
        # Serial alignments this time (default settings): the same transfers.
        transfers = s.scalars(select(Transfer)).all()
        assert sorted((t.lcp, t.reason or "", t.target_segment_id) for t in transfers) == outcome


@pytest.mark.parametrize(
    ("payload", "needle"),
    [({"mesh_id": 1, "n": 0}, "'n'"), ({"mesh_id": 1, "n": 1001}, "'n'"), ({"n": 3}, "mesh_id")],
)
def test_sample_bad_payload(factory: SM, payload, needle) -> None:
    job = _run(factory, "sample_grasps", payload, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1 and needle in job.error


def test_add_mesh_job(factory: SM, mug_files) -> None:
    cat_id, mesh_ids = _processed(factory, mug_files)
    gid = _add_human(factory, mesh_ids[0], label="pour")
    assert _run(factory, "propagate_grasps", {"grasp_ids": [gid]}).status == JobStatus.SUCCEEDED
    with session_scope(factory) as s:
        new = add_mesh(s, s.get(Category, cat_id), *mug_files[3], "off")
        new_id = new.id
        n_faces = new.n_faces

    job = _run(factory, "add_mesh", {"mesh_id": new_id, "category_id": cat_id})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result["segmented"] is True and job.result["segments"] == 2
    assert sorted(job.result["clusters"]) == [0, 1]
    with factory() as s:
        seg = s.scalars(select(Segmentation).where(Segmentation.mesh_id == new_id)).one()
        assert seg.labels.shape == (n_faces,)
        assert sorted(np.unique(seg.labels)) == [x.index for x in seg.segments]
        assert all(x.cluster_id is not None and x.descriptor.shape == (384,) for x in seg.segments)
        assert set(seg.candidates) >= {"d2", "eigenvalues", "concavity"}
        assert seg.eta_r is not None
        src = s.get(Grasp, gid)
        cluster_id = s.get(Segment, src.segment_id).cluster_id
        t = s.scalars(select(Transfer).where(Transfer.target_mesh_id == new_id)).one()
        assert t.source_grasp_id == gid
        assert s.get(Segment, t.target_segment_id).cluster_id == cluster_id
        assert t.reason is None, t.reason
        res = t.result_grasp
        assert res.mesh_id == new_id and res.root_id == gid and res.kind == GraspKind.TRANSFERRED
        labels = s.scalars(select(Label.name).where(Label.grasp_id == res.id)).all()
        assert labels == ["pour"]
    counts = (_count(factory, Segmentation), _count(factory, Grasp), _count(factory, Transfer))
    assert counts == (4, 4, 3)

    again = _rerun(factory, job.id)
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result["segmented"] is False
    assert (
        _count(factory, Segmentation),
        _count(factory, Grasp),
        _count(factory, Transfer),
    ) == counts


def test_add_mesh_needs_a_processed_category(factory: SM, mug_files) -> None:
    # One readiness rule for every job (store.workflows.ensure_ready): a pending
    # category is waited for (retried with backoff), a failed one fails the job for good.
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", PARAMS)
        cat_id, mesh_id = cat.id, add_mesh(s, cat, *mug_files[0], "off").id
    job = _run(factory, "add_mesh", {"mesh_id": mesh_id}, max_attempts=3)
    assert job.status == JobStatus.QUEUED and job.attempts == 1
    assert "is pending, not ready" in job.error and "segment_category job must finish" in job.error
    with session_scope(factory) as s:
        failed = s.get(Category, cat_id)
        failed.status, failed.error = CategoryStatus.FAILED, "no meshes"
    job = _run(factory, "add_mesh", {"mesh_id": mesh_id}, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert "is failed, not ready" in job.error and "its last one failed: no meshes" in job.error
    assert _count(factory, Segmentation) == 0


def test_prefetch_matches_serial_alignments(mugs) -> None:
    """GraspTransferer.prefetch fills the cache with what serial calls compute."""
    meshes = {
        m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs[:3]
    }
    pairs = [((mugs[0].name, 1), (m.name, 1)) for m in mugs[1:3]]
    serial = GraspTransferer(meshes, GripperSpec(), seed=0)
    expected = [serial.alignment(*p) for p in pairs]
    parallel = GraspTransferer(meshes, GripperSpec(), seed=0)
    seen = []
    assert parallel.prefetch(pairs, n_jobs=2, progress=lambda d, t: seen.append((d, t))) == 2
    assert seen[-1] == (2, 2) and parallel.prefetch(pairs, n_jobs=2) == 0
    for p, a in zip(pairs, expected, strict=True):
        b = parallel.alignment(*p)
        np.testing.assert_array_equal(a.matrix, b.matrix)
        assert (a.lcp, a.path) == (b.lcp, b.path)


def test_sample_waits_for_segmentation_and_rejects_bad_params(factory: SM, mug_files) -> None:
    with session_scope(factory) as s:
        cat = create_category(s, "pending mugs", PARAMS)
        pending = add_mesh(s, cat, *mug_files[0], "off").id
        bad = create_category(s, "bad mugs", {"robustness": {"n_samples": 0}})
        bad_mesh = add_mesh(s, bad, *mug_files[1], "off").id
    # Propagating needs the segmentation: retried (with backoff), nothing stored meanwhile.
    job = _run(factory, "sample_grasps", {"mesh_id": pending, "n": 2, "propagate": True})
    assert job.status == JobStatus.QUEUED and job.attempts == 1
    assert "not ready" in job.error and "segment_category" in job.error
    # A bad category parameter cannot be fixed by retrying.
    job = _run(factory, "sample_grasps", {"mesh_id": bad_mesh, "n": 2}, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert "params.robustness" in job.error
    assert _count(factory, Grasp) == 0
