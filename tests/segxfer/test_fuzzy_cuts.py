"""Tests of segxfer.fuzzy_cuts: Eqs. 5-6, the s-t min cut and boundary refinement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.dual_graph import build_dual_graph
from segxfer.errors import ParameterError
from segxfer.fuzzy_cuts import (
    boundary_faces,
    enforce_connectivity,
    fuzzy_region,
    min_cut_source_side,
    refine_boundaries,
    refine_pair,
    segment_adjacency,
)
from segxfer.hierarchical import agglomerate
from tests import _meshes


def square_labels(nx: int, ny: int, layout: list[list[int]]) -> np.ndarray:
    """Per-face labels of :func:`_meshes.grid` from a per-square layout (top row first)."""
    labels = np.empty(2 * nx * ny, dtype=np.int64)
    for row, values in enumerate(layout):
        j = ny - 1 - row
        for i, lab in enumerate(values):
            labels[2 * (j * nx + i) : 2 * (j * nx + i) + 2] = lab
    return labels


def cut_value(side: np.ndarray, edges: np.ndarray, capacity: np.ndarray) -> float:
    return float(capacity[side[edges[:, 0]] != side[edges[:, 1]]].sum())


def assert_cut_on_crease(graph, labels):
    cut = _meshes.cut_mask(graph.pairs, labels)
    assert cut.any()
    ends = graph.vertices[graph.edges[cut]]
    assert np.allclose(ends[:, :, 2], _meshes.STEM_CREASE_Z)
    assert np.allclose(np.abs(ends[:, :, :2]).max(axis=2), _meshes.STEM_HALF_WIDTH)
    assert graph.lengths[cut].sum() == pytest.approx(4.0)


# ------------------------------------------------------------------ Eq. 5, adjacency


def test_boundary_faces_eq5():
    v, f = _meshes.grid(3, 1)  # squares 0 | 1 | 2, faces 0-1 | 2-3 | 4-5
    g = build_dual_graph(v, f)
    labels = np.array([0, 0, 1, 1, 2, 2])
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        expected = sorted(
            {int(x) for i, j in g.pairs if {labels[i], labels[j]} == {a, b} for x in (i, j)}
        )
        assert boundary_faces(g.pairs, labels, a, b).tolist() == expected
    assert boundary_faces(g.pairs, labels, 0, 2).tolist() == []
    # the edge x = 1 is the right side of face 0 ([a, b, d]) and the left of face 3 ([a, d, c])
    assert boundary_faces(g.pairs, labels, 0, 1).tolist() == [0, 3]


def test_segment_adjacency_totals():
    v, f = _meshes.grid(3, 2)
    g = build_dual_graph(v, f)
    labels = square_labels(3, 2, [[1, 1, 2], [0, 0, 2]])
    seg_pairs, totals = segment_adjacency(g.pairs, labels, g.lengths)
    assert seg_pairs.tolist() == [[0, 1], [0, 2], [1, 2]]
    assert totals == pytest.approx([2.0, 1.0, 1.0])
    none_pairs, none_totals = segment_adjacency(
        g.pairs, np.zeros(len(f), dtype=np.int64), g.lengths
    )
    assert none_pairs.shape == (0, 2) and none_totals.shape == (0,)


# ------------------------------------------------------------------------- Eq. 6


def path_graph(n: int, weights=None):
    pairs = np.column_stack([np.arange(n - 1), np.arange(1, n)])
    w = np.ones(n - 1) if weights is None else np.asarray(weights, dtype=float)
    return pairs, w


def test_fuzzy_region_on_a_path():
    pairs, w = path_graph(10)  # distances from node 0: 0..9, d_max = 9
    seg = np.arange(10)
    assert fuzzy_region(seg, np.array([0]), pairs, w, 10, 0.5).tolist() == [0, 1, 2, 3, 4]
    assert fuzzy_region(seg, np.array([0]), pairs, w, 10, 1.0).tolist() == list(range(9))
    assert fuzzy_region(seg, np.array([0]), pairs, w, 10, 0.0).tolist() == []
    # two seeds: distances 0 1 2 1 0 1 2 3 4 5 (seeds 0 and 4), d_max = 5, < 2.5
    assert fuzzy_region(seg, np.array([0, 4]), pairs, w, 10, 0.5).tolist() == [0, 1, 2, 3, 4, 5, 6]


def test_fuzzy_region_uses_the_edge_weights_and_stays_in_the_segment():
    # weights 1, 1, 10, 1 along 0-1-2-3-4; segment {1, 2, 3, 4} seeded at 1
    pairs, w = path_graph(5, [1.0, 1.0, 10.0, 1.0])
    seg = np.array([1, 2, 3, 4])
    # distances in the segment: 1:0, 2:1, 3:11, 4:12 -> d_max 12; beta .25 -> < 3
    assert fuzzy_region(seg, np.array([1]), pairs, w, 5, 0.25).tolist() == [1, 2]
    assert fuzzy_region(seg, np.array([1]), pairs, w, 5, 0.95).tolist() == [1, 2, 3]


def test_fuzzy_region_of_seeds_only_is_empty():
    pairs, w = path_graph(4)
    assert fuzzy_region(np.array([2]), np.array([2]), pairs, w, 4, 0.5).tolist() == []


# -------------------------------------------------------------------- s-t min cut


def test_min_cut_chain_with_one_cheap_edge():
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    side = min_cut_source_side(
        5, edges, np.array([5.0, 5.0, 1.0, 5.0]), np.array([0]), np.array([4])
    )
    assert side.tolist() == [True, True, True, False, False]
    side = min_cut_source_side(
        5, edges, np.array([1.0, 5.0, 5.0, 5.0]), np.array([0]), np.array([4])
    )
    assert side.tolist() == [True, False, False, False, False]


@pytest.mark.parametrize("scale", [1e-12, 1e-3, 1.0, 1e6, 1e15])
def test_min_cut_scales_float_capacities(scale):
    # All below 1 (rounding would tie them) or huge (int32 overflow) unless rescaled.
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4]])
    cap = np.array([0.3, 0.25, 0.2, 0.26]) * scale
    side = min_cut_source_side(5, edges, cap, np.array([0]), np.array([4]))
    assert side.tolist() == [True, True, True, False, False]


def test_min_cut_huge_total_capacity():
    # 200 parallel 2-paths, each capacity 1e9: the sum is far beyond int32.
    n_paths = 200
    edges = np.array([[0, 2 + p] for p in range(n_paths)] + [[2 + p, 1] for p in range(n_paths)])
    cap = np.full(len(edges), 1e9)
    cap[n_paths + 7] = 1e3  # one cheap second hop: path 7 is cut there
    side = min_cut_source_side(2 + n_paths, edges, cap, np.array([0]), np.array([1]))
    assert side[0] and not side[1]
    cut = side[edges[:, 0]] != side[edges[:, 1]]
    assert cut.sum() == n_paths
    assert side[2 + 7]  # its middle node stays with the source


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(3, 8), density=st.floats(0.3, 1.0))
def test_min_cut_matches_brute_force(seed, n, density):
    rng = np.random.default_rng(seed)
    all_pairs = np.array(list(itertools.combinations(range(n), 2)))
    keep = rng.random(len(all_pairs)) < density
    keep[rng.integers(len(all_pairs))] = True
    edges = all_pairs[keep]
    cap = rng.uniform(0.0, 10.0, len(edges)) ** 2
    nodes = rng.permutation(n)
    n_src = int(rng.integers(1, n - 1))
    n_snk = int(rng.integers(1, n - n_src + 1))
    src, snk = nodes[:n_src], nodes[n_src : n_src + n_snk]
    free = nodes[n_src + n_snk :]

    side = min_cut_source_side(n, edges, cap, src, snk)
    assert side.shape == (n,) and side.dtype == bool
    assert side[src].all() and not side[snk].any()

    best = np.inf
    for bits in itertools.product([False, True], repeat=len(free)):
        trial = np.zeros(n, dtype=bool)
        trial[src] = True
        trial[free] = bits
        best = min(best, cut_value(trial, edges, cap))
    # integer rounding of capacities scaled to a 2**29 total: tiny relative error
    assert cut_value(side, edges, cap) <= best + 1e-6 * cap.sum() + 1e-12


# ----------------------------------------------------------------- refine_pair


@pytest.mark.parametrize("wrong_z", [1.2, 1.45, 1.7])
@pytest.mark.parametrize("beta", [0.25, 0.4])
def test_refine_pair_moves_a_misplaced_boundary_onto_the_crease(stem_graph, wrong_z, beta):
    g = stem_graph
    c = g.face_centroids
    # wrong boundary: a plane parallel to the crease, up the post
    labels = (c[:, 2] > wrong_z).astype(np.int64)
    # precondition: the crease faces lie in the base segment's fuzzy region
    bnd = boundary_faces(g.pairs, labels, 0, 1)
    seg0 = np.nonzero(labels == 0)[0]
    fuzzy0 = fuzzy_region(seg0, bnd[labels[bnd] == 0], g.pairs, g.weights, g.n_faces, beta)
    crease = np.unique(g.pairs[g.theta < np.pi - 1e-6].ravel())
    assert np.isin(crease, fuzzy0).all()

    before = labels.copy()
    assert refine_pair(g, labels, 0, 1, beta) is True
    assert not np.array_equal(before, labels)
    assert_cut_on_crease(g, labels)
    stem = _meshes.is_stem_face(g.vertices, g.faces)
    assert np.all(labels[stem] == 1) and np.all(labels[~stem] == 0)


def test_refine_pair_moves_a_boundary_on_the_base_side(stem_graph):
    g = stem_graph
    c = g.face_centroids
    # the post plus a square ring (0.3 wide) of the slab's top around it
    ring = (np.abs(c[:, :2]).max(axis=1) < 0.8) & (c[:, 2] > 1.0 - 1e-9)
    labels = ring.astype(np.int64)
    bnd = boundary_faces(g.pairs, labels, 0, 1)
    seg1 = np.nonzero(labels == 1)[0]
    fuzzy1 = fuzzy_region(seg1, bnd[labels[bnd] == 1], g.pairs, g.weights, g.n_faces, 0.25)
    crease = np.unique(g.pairs[g.theta < np.pi - 1e-6].ravel())
    assert np.isin(crease, fuzzy1).all()  # precondition
    assert refine_pair(g, labels, 0, 1, 0.25)
    assert_cut_on_crease(g, labels)


def test_refine_pair_on_the_fine_mesh(fine_stem_graph):
    g = fine_stem_graph
    labels = (g.face_centroids[:, 2] > 1.5).astype(np.int64)
    refine_pair(g, labels, 0, 1, 0.25)
    assert_cut_on_crease(g, labels)


def test_refine_pair_leaves_a_crease_boundary_alone(stem_graph):
    g = stem_graph
    labels = _meshes.is_stem_face(g.vertices, g.faces).astype(np.int64)
    before = labels.copy()
    assert refine_pair(g, labels, 0, 1, 0.25) is False
    assert np.array_equal(labels, before)


def test_refine_pair_without_a_shared_boundary_is_a_no_op():
    v, f = _meshes.grid(3, 1)
    g = build_dual_graph(v, f)
    labels = np.array([0, 0, 1, 1, 2, 2])
    assert refine_pair(g, labels, 0, 2, 0.5) is False
    assert labels.tolist() == [0, 0, 1, 1, 2, 2]


# -------------------------------------------------------------- enforce_connectivity


def test_enforce_connectivity_joins_a_stray_piece_to_its_longest_neighbour():
    v, f = _meshes.grid(5, 3)
    g = build_dual_graph(v, f)
    labels = square_labels(
        5,
        3,
        [
            [2, 2, 2, 2, 2],
            [0, 1, 1, 1, 1],
            [0, 1, 0, 0, 0],
        ],
    )
    # label 0: a stray column of 2 squares (touching label 1 along 2, label 2 along 1)
    # and the main piece of 3 squares
    out = enforce_connectivity(g, labels)
    expected = square_labels(
        5,
        3,
        [
            [2, 2, 2, 2, 2],
            [1, 1, 1, 1, 1],
            [1, 1, 0, 0, 0],
        ],
    )
    assert out.tolist() == expected.tolist()
    assert labels[0] == 0  # input untouched


def test_enforce_connectivity_split_label_in_a_strip():
    v, f = _meshes.grid(6, 1)
    g = build_dual_graph(v, f)
    labels = square_labels(6, 1, [[0, 0, 0, 1, 1, 0]])
    out = enforce_connectivity(g, labels)
    assert out.tolist() == square_labels(6, 1, [[0, 0, 0, 1, 1, 1]]).tolist()


def test_enforce_connectivity_renumbers_keeping_order():
    v, f = _meshes.grid(3, 1)
    g = build_dual_graph(v, f)
    out = enforce_connectivity(g, np.array([3, 3, 7, 7, 5, 5]))
    assert out.tolist() == [0, 0, 2, 2, 1, 1]
    assert out.dtype == np.int64


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_labels=st.integers(1, 6))
def test_enforce_connectivity_random_labels(seed, n_labels):
    v, f = _meshes.grid(5, 4)
    g = build_dual_graph(v, f)
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, n_labels, len(f))
    labels = np.unique(raw, return_inverse=True)[1].ravel().astype(np.int64)
    k = int(labels.max()) + 1
    out = enforce_connectivity(g, labels)
    _meshes.assert_valid_labels(g.pairs, out, len(f))
    assert int(out.max()) + 1 == k  # no label dropped
    # the largest piece of every label keeps it
    for lab in range(k):
        faces = np.nonzero(labels == lab)[0]
        pieces = piece_list(g.pairs, faces, len(f))
        biggest = max(g.face_areas[p].sum() for p in pieces)
        assert any(
            np.isclose(g.face_areas[p].sum(), biggest) and np.all(out[p] == lab) for p in pieces
        )


def piece_list(pairs, faces, n):
    """Connected pieces (arrays of faces) of a face set."""
    import scipy.sparse as sp
    from scipy.sparse import csgraph

    local = np.full(n, -1)
    local[faces] = np.arange(len(faces))
    p = pairs[(local[pairs[:, 0]] >= 0) & (local[pairs[:, 1]] >= 0)]
    mat = sp.coo_matrix(
        (np.ones(len(p)), (local[p[:, 0]], local[p[:, 1]])), shape=(len(faces),) * 2
    )
    _, comp = csgraph.connected_components(mat, directed=False)
    return [faces[comp == c] for c in np.unique(comp)]


# ------------------------------------------------------------- refine_boundaries


@pytest.mark.parametrize("beta", [-0.1, 1.5, float("nan")])
def test_refine_boundaries_validates_beta(stem_graph, beta):
    labels = np.zeros(stem_graph.n_faces, dtype=np.int64)
    with pytest.raises(ParameterError, match="beta"):
        refine_boundaries(stem_graph, labels, beta)


def test_refine_boundaries_beta_zero_is_identity_copy(stem_graph):
    labels = (stem_graph.face_centroids[:, 2] > 1.5).astype(np.int64)
    out = refine_boundaries(stem_graph, labels, 0.0)
    assert np.array_equal(out, labels) and out is not labels


def test_refine_boundaries_three_segments(stem_graph):
    g = stem_graph
    z = g.face_centroids[:, 2]
    # base + lower post | middle of post | top of post; the first boundary misplaced
    labels = np.where(z > 2.3, 2, np.where(z > 1.3, 1, 0)).astype(np.int64)
    out = refine_boundaries(g, labels, 0.25)
    _meshes.assert_valid_labels(g.pairs, out, g.n_faces)
    assert out.max() == 2
    stem = _meshes.is_stem_face(g.vertices, g.faces)
    assert np.all(out[~stem] == 0)
    assert np.all(out[stem] != 0)


@pytest.mark.parametrize("k", [2, 4, 10])
def test_refine_boundaries_keeps_count_and_connectivity(stem_graph, k):
    g = stem_graph
    initial = agglomerate(g.face_areas, g.pairs, g.cost, k).labels
    out = refine_boundaries(g, initial, 0.4)
    _meshes.assert_valid_labels(g.pairs, out, g.n_faces)
    assert int(out.max()) + 1 == k
    if k == 2:
        assert_cut_on_crease(g, out)


def test_refine_boundaries_visits_longer_boundaries_first(monkeypatch):
    import segxfer.fuzzy_cuts as fc

    v, f = _meshes.grid(4, 2)
    g = build_dual_graph(v, f)
    labels = square_labels(4, 2, [[0, 2, 2, 3], [1, 2, 3, 3]])
    seg_pairs, lengths = segment_adjacency(g.pairs, labels, g.lengths)
    assert seg_pairs.tolist() == [[0, 1], [0, 2], [1, 2], [2, 3]]
    assert lengths == pytest.approx([1.0, 1.0, 1.0, 3.0])
    calls = []

    def record(graph, lab, a, b, beta):
        calls.append((a, b))
        return False

    monkeypatch.setattr(fc, "refine_pair", record)
    fc.refine_boundaries(g, labels, 0.3)
    assert calls == [(2, 3), (0, 1), (0, 2), (1, 2)]  # longest first, then by pair
