"""The first workflow: upload a category's meshes, run the ``segment_category`` job.

Each test runs on SQLite and on a fresh Postgres schema (the shared ``_db`` fixtures).
Three synthetic mugs (~1600 faces each) keep a segmentation run under a second.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload, sessionmaker

from segxfer.clustering import SegmentClusters
from segxfer.datasets.synthetic import make_category
from segxfer.errors import MeshError
from segxfer.segmentation import SegmentationParams, segment_mesh_against
from segxfer.selection import REFERENCE_ARRAYS
from segxferd.store.db import session_scope
from segxferd.store.models import (
    Category,
    CategoryStatus,
    Cluster,
    ClusterModel,
    Job,
    JobStatus,
    Mesh,
    Segment,
    Segmentation,
)
from segxferd.store.repo import (
    CategoryNotFoundError,
    ReferenceMismatchError,
    ReferenceNotFoundError,
    add_mesh,
    create_category,
    load_category_meshes,
    load_category_reference,
)
from segxferd.workers import Worker, insert_job
from segxferd.workers.handlers import make_handlers

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]


@pytest.fixture(scope="module")
def mug_files() -> list[tuple[str, bytes]]:
    """(name, OFF bytes) of three synthetic mugs."""
    out = []
    for m in make_category("mug", 3, seed=0, target_faces=1500):
        text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        out.append((m.name, text.encode() if isinstance(text, str) else text))
    return out


def _upload(factory: SM, files: list[tuple[str, bytes]]) -> int:
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", {"seed": 0})
        for name, data in files:
            add_mesh(s, cat, name, data, "off")
        return cat.id


def _run_job(factory: SM, payload: dict, **kw) -> Job:
    with session_scope(factory) as s:
        job_id = insert_job(s, "segment_category", payload, **kw).id
    # Only this kind: segment_category queues an align_category job behind itself.
    worker = Worker(factory, make_handlers(factory), lease_seconds=30, kinds=["segment_category"])
    assert worker.run(max_jobs=1) == 1
    with factory() as s:
        job = s.get(Job, job_id)
        assert job is not None
        return job


def _counts(factory: SM) -> tuple[int, ...]:
    with factory() as s:
        return tuple(
            s.scalar(select(func.count()).select_from(t))
            for t in (Segmentation, Segment, Cluster, ClusterModel)
        )


def test_add_mesh_validates_and_is_idempotent(factory: SM, mug_files) -> None:
    cat_id = _upload(factory, mug_files)
    with session_scope(factory) as s:
        cat = s.get(Category, cat_id)
        meshes = load_category_meshes(s, cat_id)
        assert [m.name for m in meshes] == [n for n, _ in mug_files]
        first = meshes[0]
        assert first.format == "off" and first.data == mug_files[0][1]
        assert first.vertices.shape == (first.n_vertices, 3) and first.vertices.dtype == np.float64
        assert first.faces.shape == (first.n_faces, 3) and first.faces.dtype == np.int64
        np.testing.assert_array_equal(first.bbox_min, first.vertices.min(axis=0))
        np.testing.assert_array_equal(first.bbox_max, first.vertices.max(axis=0))
        # Triangle files: every stored face is its own input face.
        assert first.n_input_faces == first.n_faces
        np.testing.assert_array_equal(first.input_face_index, np.arange(first.n_faces))

        again = add_mesh(s, cat, "renamed copy", mug_files[0][1], "off")
        assert again.id == first.id and again.name == mug_files[0][0]
        with pytest.raises(MeshError):
            add_mesh(s, cat, "junk.off", b"not a mesh", "off")
    with factory() as s:
        assert s.scalar(select(func.count()).select_from(Mesh)) == 3


def test_add_mesh_race_returns_the_winner(factory: SM, mug_files, monkeypatch) -> None:
    """A concurrent upload of the same bytes: the unique constraint decides, no error."""
    import segxferd.store.repo as repo

    cat_id = _upload(factory, mug_files[:1])
    real = repo.find_mesh
    calls = []

    def miss_first(session, category_id, sha256):
        # add_mesh looks before parsing, add_parsed_mesh before inserting: both miss
        calls.append(sha256)
        return None if len(calls) <= 2 else real(session, category_id, sha256)

    monkeypatch.setattr(repo, "find_mesh", miss_first)
    with session_scope(factory) as s:
        cat = s.get(Category, cat_id)
        row = add_mesh(s, cat, "late copy", mug_files[0][1], "off")  # savepoint rolled back
        assert row.name == mug_files[0][0] and len(calls) == 3
        add_mesh(s, cat, mug_files[1][0], mug_files[1][1], "off")  # outer txn still usable
    with factory() as s:
        assert s.scalar(select(func.count()).select_from(Mesh)) == 2


def test_segment_category_job(factory: SM, mug_files) -> None:
    cat_id = _upload(factory, mug_files)
    job = _run_job(factory, {"category_id": cat_id})
    assert job.status == JobStatus.SUCCEEDED, job.error
    assert job.result == {"meshes": 3, "segments": 6, "clusters": 2, "warnings": []}
    assert job.progress == 1.0

    with factory() as s:
        assert s.get(Category, cat_id).status == CategoryStatus.READY
        segs = s.scalars(
            select(Segmentation)
            .join(Mesh)
            .where(Mesh.category_id == cat_id)
            .options(selectinload(Segmentation.segments).selectinload(Segment.cluster))
            .order_by(Mesh.id)
        ).all()
        assert len(segs) == 3
        descriptors, stored_clusters = [], []
        for seg in segs:
            assert seg.labels.shape == (seg.mesh.n_faces,)
            assert len(seg.segments) == 2  # body + handle
            assert sorted(np.unique(seg.labels)) == [s.index for s in seg.segments]
            for segment in seg.segments:
                assert segment.cluster is not None and segment.cluster.category_id == cat_id
                assert segment.area > 0 and segment.eigenvalues.shape == (3,)
                descriptors.append(segment.descriptor)
                stored_clusters.append(segment.cluster.index)
        assert descriptors[0].shape == (384,)
        # Each mug's body and handle fall in different clusters.
        assert sorted(stored_clusters[:2]) == [0, 1]

        model = s.scalars(select(ClusterModel).where(ClusterModel.category_id == cat_id)).one()
        assert model.n_components == 2
        restored = SegmentClusters.from_arrays(model.arrays)
        assert restored.predict(np.stack(descriptors)).tolist() == stored_clusters

    counts = _counts(factory)
    assert counts == (3, 6, 2, 1)
    with factory() as s:
        segment_ids = sorted(s.scalars(select(Segment.id)))
    # A re-delivered job finds the category done and rewrites nothing (ids stay).
    again = _run_job(factory, {"category_id": cat_id})
    assert again.status == JobStatus.SUCCEEDED, again.error
    assert again.result == {**job.result, "unchanged": True}
    assert _counts(factory) == counts
    with factory() as s:
        assert sorted(s.scalars(select(Segment.id))) == segment_ids
    # ``force`` recomputes and replaces: the same counts, new rows.
    forced = _run_job(factory, {"category_id": cat_id, "force": True})
    assert forced.status == JobStatus.SUCCEEDED, forced.error
    assert forced.result == job.result
    assert _counts(factory) == counts
    with factory() as s:
        assert s.get(Category, cat_id).status == CategoryStatus.READY


def test_a_failed_job_marks_the_category_failed(factory: SM) -> None:
    with session_scope(factory) as s:
        cat_id = create_category(s, "empty", {}).id
    job = _run_job(factory, {"category_id": cat_id})
    assert job.status == JobStatus.FAILED and "no meshes" in job.error
    with factory() as s:
        category = s.get(Category, cat_id)
        assert category.status == CategoryStatus.FAILED and "no meshes" in category.error


def test_stored_candidates_round_trip_into_a_reference(factory: SM, mug_files) -> None:
    cat_id = _upload(factory, mug_files)
    with factory() as s:
        with pytest.raises(ReferenceNotFoundError, match=f"category {cat_id}"):
            load_category_reference(s, cat_id)  # not segmented yet
        with pytest.raises(CategoryNotFoundError):
            load_category_reference(s, 424242)
    assert _run_job(factory, {"category_id": cat_id}).status == JobStatus.SUCCEEDED

    with factory() as s:
        meshes = load_category_meshes(s, cat_id)
        ids = [m.id for m in meshes]
        ref, mesh_ids = load_category_reference(s, cat_id)
        assert mesh_ids == ids and ref.n_meshes == 3
        rows = s.scalars(
            select(Segmentation).where(Segmentation.mesh_id.in_(ids)).order_by(Segmentation.mesh_id)
        ).all()
        for k, row in enumerate(rows):
            assert set(row.candidates) == set(REFERENCE_ARRAYS)
            assert row.eta_r == ref.eta_r > 0 and row.sigma_d == ref.sigma_d > 0
            c = len(row.candidates["concavity"])
            assert ref.mesh_arrays(k)["d2"].shape == (c, 3, 128)
            assert ref.mesh_arrays(k)["eigenvalues"].shape == (c, 3)
        others, other_ids = load_category_reference(s, cat_id, exclude_mesh_id=ids[0])
        assert other_ids == ids[1:] and (others.eta_r, others.sigma_d) == (ref.eta_r, ref.sigma_d)
        first = (meshes[0].vertices, meshes[0].faces)
        stored_labels = rows[0].labels

    # The first mesh segmented against the others' stored candidates, with the job's
    # parameters and seed, reproduces the job's segmentation of it.
    seg = segment_mesh_against(first, others, SegmentationParams(), seed=0)
    np.testing.assert_array_equal(seg.labels, stored_labels)

    with session_scope(factory) as s:
        s.get(Segmentation, rows[1].id).eta_r = 2 * ref.eta_r
    with factory() as s, pytest.raises(ReferenceMismatchError, match="eta_r"):
        load_category_reference(s, cat_id)


def test_one_mesh_category_stores_sigma_d_null(factory: SM, mug_files) -> None:
    """sigma_d is NaN for one mesh: NULL in the row (SQLite has no NaN), NaN read back."""
    cat_id = _upload(factory, mug_files[:1])
    job = _run_job(factory, {"category_id": cat_id})
    assert job.status == JobStatus.SUCCEEDED, job.error
    with factory() as s:
        assert s.scalars(select(Segmentation.sigma_d)).one() is None
        ref, mesh_ids = load_category_reference(s, cat_id)
        assert ref.n_meshes == 1 and np.isnan(ref.sigma_d) and len(mesh_ids) == 1
        with pytest.raises(ReferenceNotFoundError, match=f"other than mesh {mesh_ids[0]}"):
            load_category_reference(s, cat_id, exclude_mesh_id=mesh_ids[0])


def test_failed_rewrite_leaves_previous_results(factory: SM, mug_files, monkeypatch) -> None:
    cat_id = _upload(factory, mug_files)
    assert _run_job(factory, {"category_id": cat_id}).status == JobStatus.SUCCEEDED
    with factory() as s:
        before = sorted(s.scalars(select(Segment.id)))

    def boom(self):
        raise RuntimeError("disk full")

    # Fails inside the write transaction, after the old rows were deleted.
    monkeypatch.setattr(SegmentClusters, "to_arrays", boom)
    job = _run_job(factory, {"category_id": cat_id, "force": True}, max_attempts=1)
    assert job.status == JobStatus.FAILED
    assert job.error == "RuntimeError: disk full"
    with factory() as s:
        assert sorted(s.scalars(select(Segment.id))) == before
    assert _counts(factory) == (3, 6, 2, 1)


def test_missing_category_fails_naming_it_without_retries(factory: SM) -> None:
    # max_attempts 3, yet one run fails it for good: retrying cannot create the row.
    job = _run_job(factory, {"category_id": 424242}, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert "category 424242 not found" in job.error
    assert _counts(factory) == (0, 0, 0, 0)


@pytest.mark.parametrize("payload", [{}, {"category_id": "7"}, {"category_id": True}])
def test_bad_payload_fails_without_retries(factory: SM, payload: dict) -> None:
    job = _run_job(factory, payload, max_attempts=3)
    assert job.status == JobStatus.FAILED and job.attempts == 1
    assert "category_id" in job.error
