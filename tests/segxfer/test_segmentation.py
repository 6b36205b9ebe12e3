"""End-to-end tests of segxfer.segmentation (Section IV) on small and synthetic meshes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from segxfer.dual_graph import build_dual_graph
from segxfer.errors import ParameterError
from segxfer.mesh import mesh_from_arrays
from segxfer.segmentation import SegmentationParams, segment_category
from tests import _meshes

TET = (
    np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float),
    np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]),
)

#: Small meshes for the property tests (faces: 1600, 770, 688, 320, 24, 4).
POOL = {
    "stem": lambda: _meshes.stem_on_base(0.5),
    "l_shape": lambda: _meshes.l_shape(0.5),
    "bar": lambda: _meshes.box((3.0, 1.0, 1.0), 0.5),
    "sphere": lambda: _meshes.icosphere(2),
    "grid": lambda: _meshes.grid(4, 3),
    "tet": lambda: (TET[0].copy(), TET[1].copy()),
}

FAST = {"d2_samples": 500, "d2_bins": 32}


def assert_valid_result(meshes, result, params):
    assert len(result.meshes) == len(meshes)
    assert result.params == params
    for (v, f), seg in zip(meshes, result.meshes, strict=True):
        m = len(f)
        graph = build_dual_graph(v, f)
        labels = seg.labels
        # labels 0..s-1, every face exactly once, each segment edge-connected
        _meshes.assert_valid_labels(graph.pairs, labels, m)
        assert seg.n_segments == int(labels.max()) + 1 == len(seg.segments)
        covered = np.concatenate([s.faces for s in seg.segments])
        assert np.array_equal(np.sort(covered), np.arange(m))
        for i, s in enumerate(seg.segments):
            assert np.array_equal(s.faces, np.nonzero(labels == i)[0])
            mask = labels == i
            across = mask[graph.pairs[:, 0]] != mask[graph.pairs[:, 1]]
            assert s.area == pytest.approx(graph.face_areas[mask].sum())
            assert s.perimeter == pytest.approx(graph.lengths[across].sum(), abs=1e-9)
            assert s.cut_cost == pytest.approx(graph.cost[across].sum(), abs=1e-9)
            assert s.d2.shape == (3, params.d2_bins)
            assert s.d2.sum(axis=1) == pytest.approx(np.ones(3))
            assert s.descriptor.shape == (3 * params.d2_bins,)
            assert s.eigenvalues.shape == (3,) and np.all(np.diff(s.eigenvalues) <= 1e-12)
            if s.candidate >= 0:
                assert np.array_equal(seg.candidates.face_mask(s.candidate), mask)
        # segments numbered by their lowest face
        firsts = [int(s.faces[0]) for s in seg.segments]
        assert firsts == sorted(firsts)
        assert len(seg.candidates) == 2 * min(params.k, m) - 2
        assert seg.weights.shape == seg.lp_solution.shape == (len(seg.candidates),)
        assert np.all((seg.lp_solution >= -1e-12) & (seg.lp_solution <= 1 + 1e-12))
        if params.flat_merge is None:
            # the paper's Section IV: each segment is a selected candidate
            for s in seg.segments:
                assert s.candidate >= 0
                assert s.weight == pytest.approx(seg.weights[s.candidate])


# ------------------------------------------------------------------ properties


@settings(
    max_examples=12,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    names=st.lists(st.sampled_from(sorted(POOL)), min_size=1, max_size=3),
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(2, 8),
    beta=st.sampled_from([0.0, 0.25, 0.4]),
    flat_merge=st.sampled_from([None, 0.5, 0.8]),
)
def test_every_output_is_a_valid_segmentation(names, seed, k, beta, flat_merge):
    meshes = [POOL[n]() for n in names]
    params = SegmentationParams(k=k, beta=beta, flat_merge=flat_merge, **FAST)
    result = segment_category(meshes, params, seed=seed)
    assert_valid_result(meshes, result, params)
    assert result.mean_segments == pytest.approx(np.mean([m.n_segments for m in result.meshes]))
    assert set(result.timings) == {"candidates", "selection"}


def test_fewer_faces_than_k():
    params = SegmentationParams(k=10, **FAST)
    result = segment_category([POOL["tet"]()], params, seed=0)
    assert len(result.meshes[0].candidates) == 2 * 4 - 2
    assert_valid_result([POOL["tet"]()], result, params)


# --------------------------------------------------------------- determinism


def _same(a, b):
    for ma, mb in zip(a.meshes, b.meshes, strict=True):
        assert np.array_equal(ma.labels, mb.labels)
        assert np.array_equal(ma.weights, mb.weights)
        assert np.array_equal(ma.lp_solution, mb.lp_solution)
        assert np.array_equal(ma.candidates.d2, mb.candidates.d2)
        for sa, sb in zip(ma.segments, mb.segments, strict=True):
            assert np.array_equal(sa.d2, sb.d2)
    assert a.eta_r == b.eta_r
    assert a.sigma_d == b.sigma_d or (math.isnan(a.sigma_d) and math.isnan(b.sigma_d))


@pytest.fixture(scope="module")
def small_category():
    return [POOL["stem"](), POOL["l_shape"](), POOL["bar"]()]


def test_deterministic_for_a_seed(small_category):
    params = SegmentationParams(k=6, **FAST)
    a = segment_category(small_category, params, seed=5)
    b = segment_category(small_category, params, seed=5)
    _same(a, b)
    c = segment_category(small_category, params, seed=6)
    assert not np.array_equal(a.meshes[0].candidates.d2, c.meshes[0].candidates.d2)


def test_independent_of_n_jobs(small_category):
    params = SegmentationParams(k=6, flat_merge=0.5, **FAST)
    calls = []
    a = segment_category(small_category, params, seed=3, n_jobs=1, progress=calls.append)
    b = segment_category(small_category, params, seed=3, n_jobs=2, progress=calls.append)
    _same(a, b)
    assert calls == [1] * (2 * len(small_category))


def test_accepts_tuples_mesh_objects_and_attribute_objects():
    v, f = POOL["bar"]()
    mesh = mesh_from_arrays(v, f, name="bar")

    @dataclasses.dataclass
    class Plain:
        vertices: np.ndarray
        faces: np.ndarray

    params = SegmentationParams(k=4, **FAST)
    results = [
        segment_category([item], params, seed=1)
        for item in [(v, f), mesh, Plain(v.tolist(), f.tolist())]
    ]
    assert np.array_equal(mesh.faces, f)  # validation kept the arrays as given
    for r in results[1:]:
        _same(results[0], r)


def test_empty_category_raises():
    with pytest.raises(ParameterError):
        segment_category([])


# ---------------------------------------------------------------- geometry


def test_stem_on_base_splits_on_the_crease():
    v, f = POOL["stem"]()
    result = segment_category([(v, f)], SegmentationParams(d2_samples=2000), seed=0)
    labels = result.meshes[0].labels
    stem = _meshes.is_stem_face(v, f)
    assert result.meshes[0].n_segments == 2
    assert len(np.unique(labels[stem])) == 1 and len(np.unique(labels[~stem])) == 1
    assert labels[stem][0] != labels[~stem][0]


def test_paper_variant_has_no_merged_segments(small_category):
    params = SegmentationParams.paper(k=6, **FAST)
    result = segment_category(small_category, params, seed=0)
    assert_valid_result(small_category, result, params)
    assert all(s.candidate >= 0 for m in result.meshes for s in m.segments)


# ---------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("k", 1),
        ("k", 0),
        ("k", 3.5),
        ("k", True),
        ("alpha", 0.0),
        ("alpha", float("nan")),
        ("alpha", float("inf")),
        ("beta", -0.1),
        ("beta", 1.5),
        ("beta", float("nan")),
        ("lam", -1.0),
        ("lam", float("inf")),
        ("gamma", 0.0),
        ("gamma", float("nan")),
        ("d2_samples", 0),
        ("d2_samples", 100.5),
        ("d2_bins", 0),
        ("d2_bins", 16.5),
        ("d2_max_distance", 0.0),
        ("d2_max_distance", float("nan")),
        ("d2_max_distance", float("inf")),
        ("flat_merge", float("nan")),
        ("flat_merge", float("inf")),
    ],
)
def test_params_validation_names_the_bad_field(field, value):
    with pytest.raises(ParameterError, match=rf"\b{field}="):
        SegmentationParams(**{field: value})
    with pytest.raises(ParameterError, match=rf"\b{field}="):
        SegmentationParams.paper(**{field: value})


def test_params_accept_numpy_integers():
    params = SegmentationParams(k=np.int64(4), d2_samples=np.int32(100), d2_bins=np.int64(8))
    assert params.k == 4


def test_params_validation_names_every_bad_field():
    with pytest.raises(ParameterError) as info:
        SegmentationParams(k=1, beta=2.0)
    assert "k=1" in str(info.value) and "beta=2.0" in str(info.value)
    assert "alpha" not in str(info.value)


def test_paper_params():
    paper = SegmentationParams.paper()
    assert paper.flat_merge is None
    assert (paper.k, paper.alpha, paper.beta, paper.lam) == (10, 10.0, 0.25, 0.1)
    assert paper.gamma == pytest.approx(math.log(4.0))
    assert (paper.d2_samples, paper.d2_bins) == (10_000, 128)
    assert SegmentationParams.paper(k=5).flat_merge is None
    assert SegmentationParams.paper(k=5).k == 5
    assert SegmentationParams().flat_merge == 0.8
    assert paper.eta_floor == 1e-3 and SegmentationParams().eta_floor == 0.8
    assert paper.match == "closest" and SegmentationParams().match == "support"
    d = paper.as_dict()
    assert d["flat_merge"] is None and d["k"] == 10
    assert SegmentationParams(**d) == paper


# ------------------------------------------------------------ synthetic data


def _synthetic():
    return pytest.importorskip("segxfer.datasets.synthetic")


def test_synthetic_mugs_split_into_body_and_handle():
    synthetic = _synthetic()
    from segxfer.evaluate import compare_segmentations

    mugs = synthetic.make_category("mug", 4, seed=0)  # ~3000 faces each
    result = segment_category([(m.vertices, m.faces) for m in mugs], seed=0)
    for mug, seg in zip(mugs, result.meshes, strict=True):
        scores = compare_segmentations(mug.vertices, mug.faces, seg.labels, mug.labels)
        assert scores.rand_index_error <= 0.1, mug.name
        # the handle is recovered as one segment (IoU >= 0.9)
        handle = mug.labels == mug.part_types.index("handle")
        ious = [
            np.sum(handle & (seg.labels == i)) / np.sum(handle | (seg.labels == i))
            for i in range(seg.n_segments)
        ]
        assert max(ious) >= 0.9, mug.name


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["mug", "pliers"]), seed=st.integers(0, 10_000))
def test_synthetic_categories_give_valid_segmentations(kind, seed):
    synthetic = _synthetic()
    meshes = synthetic.make_category(kind, 2, seed=seed, target_faces=600)
    arrays = [(m.vertices, m.faces) for m in meshes]
    params = SegmentationParams(k=6, **FAST)
    result = segment_category(arrays, params, seed=seed)
    assert_valid_result(arrays, result, params)


def test_describe_segments_matches_the_segments_of_a_segmentation():
    from segxfer.candidates import describe_segments
    from segxfer.datasets.synthetic import make_mesh
    from segxfer.dual_graph import build_dual_graph

    mug = make_mesh("mug", 4)
    result = segment_category([(mug.vertices, mug.faces)], seed=0)
    seg = result.meshes[0]
    graph = build_dual_graph(mug.vertices, mug.faces)
    stats, d2 = describe_segments(graph, seg.labels, np.random.default_rng(0))
    assert len(stats.area) == seg.n_segments == len(d2)
    for i, s in enumerate(seg.segments):
        assert stats.area[i] == pytest.approx(s.area)
        assert stats.perimeter[i] == pytest.approx(s.perimeter)
        assert stats.cut_cost[i] == pytest.approx(s.cut_cost)
        np.testing.assert_allclose(stats.eigenvalues[i], s.eigenvalues, rtol=1e-9)
        # independent D2 samples of the same segment: close (L1 sampling noise of
        # 10,000 pairs is ~0.1 per histogram), and closer than to another segment
        assert np.abs(d2[i] - s.d2).sum(axis=1).max() < 0.15
        other = seg.segments[(i + 1) % seg.n_segments]
        assert np.abs(d2[i] - s.d2).sum() < np.abs(d2[i] - other.d2).sum()
    with pytest.raises(ParameterError):
        describe_segments(graph, seg.labels[:-1], np.random.default_rng(0))
