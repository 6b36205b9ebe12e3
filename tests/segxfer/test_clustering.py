"""Tests of segxfer.clustering (Section V): GMM clustering of segment D2 descriptors."""

from __future__ import annotations

import io

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from segxfer.clustering import (
    COVARIANCE_TYPES,
    TRANSFORMS,
    SegmentClusters,
    capped_assignment,
    cluster_segments,
    default_n_clusters,
    segment_vectors,
    typical_counts,
)
from segxfer.datasets.synthetic import make_category
from segxfer.errors import ParameterError
from segxfer.segmentation import segment_category


def part_types(meshes, segmentation) -> np.ndarray:
    """(n,) str: the part type of the majority of each segment's faces, meshes in order."""
    out = []
    for mesh, seg in zip(meshes, segmentation.meshes, strict=True):
        for s in seg.segments:
            names, counts = np.unique(
                np.asarray(mesh.part_types)[mesh.labels[s.faces]], return_counts=True
            )
            out.append(str(names[np.argmax(counts)]))
    return np.asarray(out)


@pytest.fixture(scope="module")
def mugs():
    """Eight synthetic mugs, their joint segmentation and its segment vectors."""
    meshes = make_category("mug", 8, seed=3)
    seg = segment_category(meshes, seed=3)
    X, mesh_index, segment_index = segment_vectors(seg)
    return {
        "meshes": meshes,
        "seg": seg,
        "X": X,
        "mesh_index": mesh_index,
        "segment_index": segment_index,
        "types": part_types(meshes, seg),
    }


@pytest.fixture(scope="module")
def mug_clusters(mugs):
    return cluster_segments(mugs["X"], mesh_index=mugs["mesh_index"], seed=0)


@pytest.fixture(scope="module")
def new_mug():
    """A mug from another seed, segmented alone: (mesh, segmentation, X, types)."""
    meshes = make_category("mug", 1, seed=101)
    seg = segment_category(meshes, seed=7)
    X, _, _ = segment_vectors(seg)
    return meshes[0], seg, X, part_types(meshes, seg)


def blobs(n_per=20, d=12, seed=0):
    """Three well separated non-negative blobs, each row a 'histogram' (sums to 1)."""
    rng = np.random.default_rng(seed)
    centers = rng.dirichlet(np.ones(d), size=3)
    X = np.concatenate([rng.dirichlet(400 * c, size=n_per) for c in centers])
    truth = np.repeat(np.arange(3), n_per)
    return X, truth


# --------------------------------------------------------------------------------------
# segment_vectors
# --------------------------------------------------------------------------------------


def test_segment_vectors_layout(mugs):
    X, mi, si, seg = mugs["X"], mugs["mesh_index"], mugs["segment_index"], mugs["seg"]
    n = sum(m.n_segments for m in seg.meshes)
    assert X.shape == (n, 384) and X.dtype == np.float64
    assert mi.dtype == np.int64 and si.dtype == np.int64
    for r in range(n):
        np.testing.assert_array_equal(X[r], seg.meshes[mi[r]].segments[si[r]].descriptor)
    # three normalized 128-bin histograms per row
    np.testing.assert_allclose(X.reshape(n, 3, 128).sum(axis=2), 1.0, atol=1e-9)


def test_segment_vectors_empty_raises():
    class Empty:
        meshes = ()

    with pytest.raises(ParameterError, match="no segments"):
        segment_vectors(Empty())


# --------------------------------------------------------------------------------------
# Clustering quality on a synthetic category
# --------------------------------------------------------------------------------------


def test_mug_segmentation_is_body_and_handle(mugs):
    """Precondition of the clustering tests: two segments per mug, one of each type."""
    assert mugs["seg"].mean_segments == 2.0
    assert sorted(mugs["types"]) == ["body"] * 8 + ["handle"] * 8


def test_handles_with_handles_bodies_with_bodies(mugs, mug_clusters):
    assert mug_clusters.n_clusters == 2
    assert adjusted_rand_score(mugs["types"], mug_clusters.labels) >= 0.9
    handle_cluster = np.bincount(mug_clusters.labels[mugs["types"] == "handle"]).argmax()
    np.testing.assert_array_equal(
        mug_clusters.members(handle_cluster), np.flatnonzero(mugs["types"] == "handle")
    )


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
@pytest.mark.parametrize(
    ("transform", "n_components"), [("none", None), ("sqrt", 3), ("standardize", 3)]
)
def test_every_model_separates_mugs(mugs, covariance_type, transform, n_components):
    c = cluster_segments(
        mugs["X"],
        2,
        transform=transform,
        n_components=n_components,
        covariance_type=covariance_type,
        reg_covar=1e-2,
        n_init=1,
        seed=0,
    )
    assert adjusted_rand_score(mugs["types"], c.labels) >= 0.9


def test_synthetic_blobs_recovered():
    X, truth = blobs()
    for transform in TRANSFORMS:
        c = cluster_segments(X, 3, transform=transform, seed=1)
        assert adjusted_rand_score(truth, c.labels) == 1.0, transform


# --------------------------------------------------------------------------------------
# g, determinism, labels
# --------------------------------------------------------------------------------------


def test_default_n_clusters_is_mean_segments_per_mesh(mugs, mug_clusters):
    assert mug_clusters.n_clusters == round(mugs["seg"].mean_segments) == 2
    # 7 segments over 2 meshes -> 3.5 -> 4 (half up); 7 over 3 -> 2.33 -> 2
    assert default_n_clusters(np.array([0, 0, 0, 1, 1, 1, 1])) == 4
    assert default_n_clusters(np.array([5, 5, 9, 9, 9, 2, 2])) == 2
    assert default_n_clusters(np.array([0, 1, 2])) == 1
    X, _ = blobs()
    c = cluster_segments(X, mesh_index=np.repeat(np.arange(12), 5))
    assert c.n_clusters == 5


def test_default_n_clusters_clamped_to_n():
    # a single mesh: g = its segment count = n
    X, _ = blobs(n_per=2)
    c = cluster_segments(X, mesh_index=np.zeros(len(X), dtype=np.int64))
    assert c.n_clusters == len(X)
    assert c.cluster_sizes.sum() == len(X)
    one = cluster_segments(X[:1], mesh_index=np.array([4]))
    assert one.n_clusters == 1 and one.labels.tolist() == [0]
    np.testing.assert_array_equal(one.predict(X), np.zeros(len(X), dtype=np.int64))


def test_deterministic_for_a_seed(mugs):
    a = cluster_segments(mugs["X"], 3, mesh_index=mugs["mesh_index"], seed=5)
    b = cluster_segments(mugs["X"], 3, mesh_index=mugs["mesh_index"], seed=5)
    for key, value in a.to_arrays().items():
        np.testing.assert_array_equal(value, b.to_arrays()[key], err_msg=key)


def test_labels_canonical_and_consistent(mugs, mug_clusters):
    X = mugs["X"]
    c = mug_clusters
    assert c.labels.dtype == np.int64 and c.labels.shape == (len(X),)
    np.testing.assert_array_equal(c.predict(X), c.labels)
    # clusters numbered by their lowest member
    firsts = [c.members(k)[0] for k in range(c.n_clusters) if c.cluster_sizes[k]]
    assert firsts == sorted(firsts)
    assert c.labels[0] == 0
    assert c.cluster_sizes.sum() == len(X) and c.cluster_sizes.dtype == np.int64
    proba = c.predict_proba(X)
    assert proba.shape == (len(X), c.n_clusters)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    np.testing.assert_array_equal(proba.argmax(axis=1), c.labels)
    assert np.isfinite(c.score_samples(X)).all()


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
@pytest.mark.parametrize("n_components", [None, 4])
def test_numpy_densities_match_sklearn(covariance_type, n_components):
    """predict/predict_proba/score_samples from the stored arrays equal sklearn's."""
    from sklearn.mixture import GaussianMixture

    X, _ = blobs(d=8)
    c = cluster_segments(
        X,
        3,
        transform="sqrt",
        n_components=n_components,
        covariance_type=covariance_type,
        reg_covar=1e-3,
        seed=2,
    )
    Z = c.project(X)
    gm = GaussianMixture(3, covariance_type=covariance_type)
    gm.weights_, gm.means_ = c.weights, c.means
    gm.covariances_, gm.precisions_cholesky_ = c.covariances, c.precisions_cholesky
    np.testing.assert_allclose(c.score_samples(X), gm.score_samples(Z), rtol=1e-10)
    np.testing.assert_allclose(c.predict_proba(X), gm.predict_proba(Z), atol=1e-12)


# --------------------------------------------------------------------------------------
# New meshes, storage
# --------------------------------------------------------------------------------------


def test_predict_new_mug_segmented_alone(mugs, mug_clusters, new_mug):
    _, _, X_new, types = new_mug
    assert sorted(types) == ["body", "handle"]
    handle_cluster = np.bincount(mug_clusters.labels[mugs["types"] == "handle"]).argmax()
    body_cluster = np.bincount(mug_clusters.labels[mugs["types"] == "body"]).argmax()
    pred = mug_clusters.predict(X_new)
    assert pred.dtype == np.int64 and pred.shape == (2,)
    assert pred[types == "handle"][0] == handle_cluster
    assert pred[types == "body"][0] == body_cluster


def test_predict_new_mug_segmented_with_the_category(mugs, mug_clusters):
    """A mug segmented jointly with the category, but left out of the fit."""
    meshes = [*mugs["meshes"], *make_category("mug", 1, seed=202)]
    seg = segment_category(meshes, seed=3)
    X, mi, _ = segment_vectors(seg)
    types = part_types(meshes, seg)
    fitted = cluster_segments(X[mi < 8], mesh_index=mi[mi < 8], seed=0)
    new = mi == 8
    pred = fitted.predict(X[new])
    handle_cluster = np.bincount(fitted.labels[types[mi < 8] == "handle"]).argmax()
    assert (pred[types[new] == "handle"] == handle_cluster).all()
    assert (pred[types[new] == "body"] != handle_cluster).all()


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
@pytest.mark.parametrize(
    ("transform", "n_components"), [("none", None), ("sqrt-standardize", 2), ("sqrt", 3)]
)
def test_arrays_round_trip(mugs, new_mug, covariance_type, transform, n_components):
    c = cluster_segments(
        mugs["X"],
        2,
        transform=transform,
        n_components=n_components,
        covariance_type=covariance_type,
        reg_covar=1e-2,
        n_init=1,
        seed=0,
    )
    arrays = c.to_arrays()
    assert all(isinstance(v, np.ndarray) for v in arrays.values())
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as stored:
        back = SegmentClusters.from_arrays(stored)
    X_new = new_mug[2]
    for X in (mugs["X"], X_new):
        np.testing.assert_array_equal(back.predict(X), c.predict(X))
        np.testing.assert_array_equal(back.predict_proba(X), c.predict_proba(X))
    np.testing.assert_array_equal(back.labels, c.labels)
    assert (back.n_clusters, back.covariance_type, back.transform) == (
        2,
        covariance_type,
        transform,
    )
    assert back.cluster_sizes.tolist() == c.cluster_sizes.tolist()


def test_from_arrays_rejects_bad_input(mug_clusters):
    arrays = mug_clusters.to_arrays()
    with pytest.raises(ParameterError, match="missing"):
        SegmentClusters.from_arrays({k: v for k, v in arrays.items() if k != "means"})
    with pytest.raises(ParameterError, match="means"):
        SegmentClusters.from_arrays({**arrays, "means": arrays["means"][:, :1]})
    with pytest.raises(ParameterError, match="format_version"):
        SegmentClusters.from_arrays({**arrays, "format_version": np.array(99)})
    with pytest.raises(ParameterError, match="pca_mean and pca_components"):
        SegmentClusters.from_arrays({k: v for k, v in arrays.items() if k != "pca_components"})


# --------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "X",
    [
        np.zeros(10),
        np.zeros((0, 4)),
        np.zeros((3, 0)),
        np.zeros((2, 3, 4)),
        np.array([[0.1, np.nan], [0.2, 0.3]]),
        np.array([["a", "b"]]),
    ],
)
def test_bad_X_raises(X):
    with pytest.raises(ParameterError, match="X"):
        cluster_segments(X, 1)


@pytest.mark.parametrize("n_clusters", [0, -1, 61, 2.5, True, "2"])
def test_bad_n_clusters_raises(n_clusters):
    X, _ = blobs()
    with pytest.raises(ParameterError, match="n_clusters"):
        cluster_segments(X, n_clusters)


def test_missing_g_and_bad_mesh_index_raise():
    X, _ = blobs()
    with pytest.raises(ParameterError, match="n_clusters"):
        cluster_segments(X)
    for bad in (np.zeros(5, dtype=np.int64), np.zeros((60, 2), dtype=np.int64), np.zeros(60)):
        with pytest.raises(ParameterError, match="mesh_index"):
            cluster_segments(X, mesh_index=bad)
    with pytest.raises(ParameterError, match="mesh_index"):
        cluster_segments(X, 3, mesh_index=np.zeros(5, dtype=np.int64))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"covariance_type": "banana"}, "covariance_type"),
        ({"transform": "log"}, "transform"),
        ({"reg_covar": -1.0}, "reg_covar"),
        ({"reg_covar": np.inf}, "reg_covar"),
        ({"n_components": 0}, "n_components"),
        ({"n_components": 2.0}, "n_components"),
        ({"n_init": 0}, "n_init"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": -1.0}, "tol"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_bad_parameters_raise(kwargs, name):
    X, _ = blobs()
    with pytest.raises(ParameterError, match=name):
        cluster_segments(X, 3, **kwargs)


def test_sqrt_needs_non_negative_input():
    X, _ = blobs()
    with pytest.raises(ParameterError, match="non-negative"):
        cluster_segments(X - 0.5, 3, transform="sqrt")
    c = cluster_segments(X, 3, transform="sqrt")
    with pytest.raises(ParameterError, match="non-negative"):
        c.predict(X - 0.5)


def test_predict_and_members_check_input(mug_clusters):
    with pytest.raises(ParameterError, match="384 columns"):
        mug_clusters.predict(np.zeros((2, 10)))
    with pytest.raises(ParameterError, match="X"):
        mug_clusters.predict_proba(np.zeros(384))
    for bad in (-1, 2, 1.0):
        with pytest.raises(ParameterError, match="cluster"):
            mug_clusters.members(bad)


def test_more_principal_axes_than_samples_is_reduced():
    X, _ = blobs(n_per=2, d=12)
    c = cluster_segments(X, 2, n_components=50)
    assert c.pca_components.shape == (len(X), 12)
    assert c.means.shape == (2, len(X))


def test_capped_assignment_moves_the_least_probable_extra_segment():
    # Three segments of one mesh; cluster 0 may hold one: segment 1 (less probable
    # under 0) goes to its next best, cluster 2; segment 2 stays in 1.
    log_resp = np.log(np.array([[0.9, 0.05, 0.05], [0.6, 0.1, 0.3], [0.1, 0.8, 0.1]]))
    assert capped_assignment(log_resp, np.array([1, 1, 1])).tolist() == [0, 2, 1]
    # Room everywhere: the plain argmax.
    assert capped_assignment(log_resp, np.array([3, 3, 3])).tolist() == [0, 0, 1]
    # More segments than all caps together: every segment still gets a cluster.
    many = np.log(np.full((4, 2), 0.5))
    got = capped_assignment(many, np.array([1, 1]))
    assert sorted(np.bincount(got, minlength=2).tolist()) in ([1, 3], [2, 2])


def test_typical_counts_is_the_rounded_up_median_over_meshes_holding_the_cluster():
    labels = np.array([0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 1])
    mesh = np.array([0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2])
    assert typical_counts(labels, mesh, 3).tolist() == [2, 1, 1]


def test_balance_keeps_one_segment_per_mesh_where_the_category_has_one():
    # Six meshes, each a "body" and a "handle" descriptor; on mesh 5 the handle looks
    # like a body (nearer the bodies' blob): the caps put it with the handles.
    rng = np.random.default_rng(0)
    body, handle = np.full(8, 1.0), np.full(8, 5.0)
    rows, mesh = [], []
    for m in range(6):
        rows += [body + 0.1 * rng.standard_normal(8), handle + 0.1 * rng.standard_normal(8)]
        mesh += [m, m]
    rows[-1] = body + 1.6 + 0.1 * rng.standard_normal(8)
    X, mesh = np.abs(np.array(rows)), np.array(mesh)
    paper = cluster_segments(X, mesh_index=mesh, balance=False, transform="none", n_components=None)
    assert paper.per_mesh is None and paper.labels[-1] == paper.labels[-2]
    ours = cluster_segments(X, mesh_index=mesh, transform="none", n_components=None)
    assert ours.per_mesh.tolist() == [1, 1]
    assert ours.labels[-1] != ours.labels[-2] and ours.labels[-1] == ours.labels[1]
    assert (ours.predict(X, mesh) == ours.labels).all()
    # Stored and restored, the caps still apply; a new mesh alone is capped the same way.
    back = SegmentClusters.from_arrays(ours.to_arrays())
    np.testing.assert_array_equal(back.per_mesh, ours.per_mesh)
    assert back.predict(X[-2:], np.zeros(2, dtype=np.int64)).tolist() == ours.labels[-2:].tolist()
    assert back.predict(X[-2:]).tolist() == [ours.labels[0]] * 2  # without mesh_index: argmax
