"""Tests of segxfer.hierarchical: Eqs. 2-4 greedy agglomeration with a lazy heap."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer import hierarchical
from segxfer.errors import ParameterError
from segxfer.hierarchical import agglomerate, initial_cut_costs, merge_saving
from tests import _meshes

# 2 x 3 grid of nodes      0 - 1 - 2
#                          |   |   |
#                          3 - 4 - 5
GRID_PAIRS = np.array([(0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5)])
GRID_AREAS = np.array([1.0, 2.0, 1.0, 1.0, 2.0, 4.0])
GRID_COSTS = np.array([1.0, 0.2, 1.0, 0.5, 0.1, 1.0, 2.0])


def grid_graph(rows: int, cols: int, rng: np.random.Generator):
    """A rows x cols grid graph with random areas and edge costs."""
    idx = np.arange(rows * cols).reshape(rows, cols)
    pairs = np.concatenate(
        [
            np.column_stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()]),
            np.column_stack([idx[:-1, :].ravel(), idx[1:, :].ravel()]),
        ]
    )
    return rng.uniform(0.2, 3.0, rows * cols), pairs, rng.uniform(0.01, 2.0, len(pairs))


def set_cut(cluster: frozenset, pairs: np.ndarray, costs: np.ndarray) -> float:
    """Eq. 2 from its definition: edges with exactly one end in the cluster."""
    return float(
        sum(
            w
            for (i, j), w in zip(pairs.tolist(), costs, strict=True)
            if (i in cluster) != (j in cluster)
        )
    )


def brute_force_greedy(areas, pairs, costs, n_segments):
    """Eq. 4 greedy on explicit face sets, recomputing Eqs. 2-3 from scratch each step."""
    clusters = [frozenset([i]) for i in range(len(areas))]
    history = []
    while len(clusters) > n_segments:
        best = None
        for a in range(len(clusters)):
            for b in range(a + 1, len(clusters)):
                sa, sb = clusters[a], clusters[b]
                adjacent = any(
                    (i in sa and j in sb) or (i in sb and j in sa) for i, j in pairs.tolist()
                )
                if not adjacent:
                    continue
                union = sa | sb
                saving = (
                    set_cut(sa, pairs, costs) / areas[list(sa)].sum()
                    + set_cut(sb, pairs, costs) / areas[list(sb)].sum()
                    - set_cut(union, pairs, costs) / areas[list(union)].sum()
                )
                if best is None or saving > best[0]:
                    best = (saving, a, b)
        if best is None:
            break
        saving, a, b = best
        merged = clusters[a] | clusters[b]
        history.append((frozenset([clusters[a], clusters[b]]), saving))
        clusters = [c for t, c in enumerate(clusters) if t not in (a, b)] + [merged]
    return history, clusters


def replay(merges: np.ndarray, n: int):
    """The pair of node sets merged at each step, from ``Agglomeration.merges``."""
    clusters = {i: frozenset([i]) for i in range(n)}
    out = []
    for i, j in merges.tolist():
        out.append(frozenset([clusters[i], clusters[j]]))
        clusters[i] = clusters[i] | clusters.pop(j)
    return out, list(clusters.values())


def test_merge_saving_formula():
    # c_bar(S_i) + c_bar(S_j) - c_bar(S_i u S_j), with c(S_i u S_j) = c_i + c_j - 2 c_ij
    assert merge_saving(3.0, 2.0, 1.0, 4.0, 0.5) == pytest.approx(1.5 + 0.25 - 3.0 / 6.0)


def test_initial_cut_costs_sum_incident_edges():
    cut = initial_cut_costs(6, GRID_PAIRS, GRID_COSTS)
    assert cut == pytest.approx([1.1, 2.2, 2.2, 1.1, 2.5, 2.5])
    assert initial_cut_costs(3, np.zeros((0, 2), dtype=np.int64), np.zeros(0)).tolist() == [0] * 3


def test_path_of_three_by_hand():
    # areas 1, 1, 2; costs (0,1) = 1, (1,2) = 0.1; so c = 1, 1.1, 0.1.
    # (0,1): 1/1 + 1.1/1 - (1 + 1.1 - 2)/2 = 2.05
    # (1,2): 1.1/1 + 0.1/2 - (1.1 + 0.1 - 0.2)/3 = 0.81667
    # then {0,1} (c 0.1, A 2) with {2} (c 0.1, A 2): 0.05 + 0.05 - 0 = 0.1
    areas, pairs, costs = (
        np.array([1.0, 1.0, 2.0]),
        np.array([[0, 1], [1, 2]]),
        np.array([1.0, 0.1]),
    )
    two = agglomerate(areas, pairs, costs, 2)
    assert two.labels.tolist() == [0, 0, 1]
    assert sorted(two.merges[0].tolist()) == [0, 1]
    assert two.savings == pytest.approx([2.05])
    one = agglomerate(areas, pairs, costs, 1)
    assert one.labels.tolist() == [0, 0, 0]
    assert one.savings == pytest.approx([2.05, 0.1])


def test_grid_best_first_merge_by_hand():
    # c = [1.1, 2.2, 2.2, 1.1, 2.5, 2.5] (sum of incident costs). Eq. 4 per edge:
    #   (0,1) 1.1 + 1.1 - (3.3 - 2)/3 = 1.7667     (1,2) 1.1 + 2.2 - (4.4 - 0.4)/3 = 1.9667
    #   (3,4) 1.1 + 1.25 - (3.6 - 2)/3 = 1.8167    (4,5) 1.25 + 0.625 - (5 - 1)/6 = 1.2083
    #   (0,3) 1.1 + 1.1 - (2.2 - 0.2)/2 = 1.2      (1,4) 1.1 + 1.25 - (4.7 - 2)/4 = 1.675
    #   (2,5) 2.2 + 0.625 - (4.7 - 4)/5 = 2.685    <- best
    result = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 5)
    assert sorted(result.merges[0].tolist()) == [2, 5]
    assert result.savings[0] == pytest.approx(2.685)
    assert result.labels.tolist() == [0, 1, 2, 3, 4, 2]


def test_grid_full_sequence_matches_brute_force():
    result = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 1)
    history, _ = brute_force_greedy(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 1)
    merged, _ = replay(result.merges, 6)
    assert merged == [h[0] for h in history]
    assert result.savings == pytest.approx([h[1] for h in history])


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    shape=st.sampled_from([(1, 5), (2, 3), (3, 3), (2, 4)]),
    n_segments=st.integers(1, 4),
)
def test_lazy_heap_matches_brute_force_recomputation(seed, shape, n_segments):
    areas, pairs, costs = grid_graph(*shape, np.random.default_rng(seed))
    n = len(areas)
    result = agglomerate(areas, pairs, costs, n_segments)
    history, clusters = brute_force_greedy(areas, pairs, costs, n_segments)
    merged, final = replay(result.merges, n)
    assert merged == [h[0] for h in history]
    assert result.savings == pytest.approx([h[1] for h in history], rel=1e-9, abs=1e-12)
    assert set(final) == set(clusters)
    k = min(n_segments, n)
    assert len(result.merges) == n - k
    _meshes.assert_valid_labels(pairs, result.labels, n)
    assert result.n_clusters == k


@pytest.mark.parametrize("k", [1, 2, 5, 10, 37])
def test_mesh_merge_count_and_labels(stem_graph, k):
    g = stem_graph
    result = agglomerate(g.face_areas, g.pairs, g.cost, k)
    n = g.n_faces
    assert result.merges.shape == (n - k, 2)
    assert result.savings.shape == (n - k,)
    assert result.n_clusters == k
    _meshes.assert_valid_labels(g.pairs, result.labels, n)
    # numbered in order of each cluster's smallest node
    first = [int(np.nonzero(result.labels == lab)[0][0]) for lab in range(k)]
    assert first == sorted(first)
    # every node id is retired at most once; a retired id is never used again
    retired = result.merges[:, 1]
    assert len(np.unique(retired)) == len(retired)
    for t, (i, j) in enumerate(result.merges.tolist()):
        assert i not in retired[:t] and j not in retired[:t]


def test_labels_agree_with_replayed_merges(stem_graph):
    g = stem_graph
    result = agglomerate(g.face_areas, g.pairs, g.cost, 4)
    _, clusters = replay(result.merges, g.n_faces)
    for cluster in clusters:
        members = np.array(sorted(cluster))
        assert len(np.unique(result.labels[members])) == 1
    assert len(clusters) == 4


@pytest.mark.parametrize("graph", ["stem_graph", "fine_stem_graph"])
def test_two_clusters_cut_on_the_crease(graph, request):
    g = request.getfixturevalue(graph)
    labels = agglomerate(g.face_areas, g.pairs, g.cost, 2).labels
    cut = _meshes.cut_mask(g.pairs, labels)
    ends = g.vertices[g.edges[cut]]
    assert np.allclose(ends[:, :, 2], _meshes.STEM_CREASE_Z)
    assert np.allclose(np.abs(ends[:, :, :2]).max(axis=2), _meshes.STEM_HALF_WIDTH)
    assert g.lengths[cut].sum() == pytest.approx(4.0)  # the whole loop
    stem = _meshes.is_stem_face(g.vertices, g.faces)
    assert len(np.unique(labels[stem])) == 1 and len(np.unique(labels[~stem])) == 1


def test_disconnected_graph_stops_at_its_components():
    # two triangles of nodes that never touch: 6 nodes, 2 components
    pairs = np.array([[0, 1], [1, 2], [0, 2], [3, 4], [4, 5], [3, 5]])
    result = agglomerate(np.ones(6), pairs, np.ones(6), 1)
    assert result.n_clusters == 2
    assert result.labels.tolist() == [0, 0, 0, 1, 1, 1]
    assert len(result.merges) == 4


def test_more_segments_than_nodes_merges_nothing():
    result = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 10)
    assert result.labels.tolist() == list(range(6))
    assert result.merges.shape == (0, 2)
    assert result.savings.shape == (0,)


def test_explicit_cut_enters_eq4():
    # Extra cut cost toward something outside the listed graph (e.g. segments that
    # border other segments): Eq. 2 must use the given value, not the incident sum.
    cut = initial_cut_costs(6, GRID_PAIRS, GRID_COSTS)
    same = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 1, cut=cut)
    default = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 1)
    assert np.array_equal(same.merges, default.merges)
    extra = cut + np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0])
    result = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 5, cut=extra)
    savings = {
        (i, j): merge_saving(extra[i], GRID_AREAS[i], extra[j], GRID_AREAS[j], w)
        for (i, j), w in zip(GRID_PAIRS.tolist(), GRID_COSTS, strict=True)
    }
    best = max(savings, key=savings.get)
    assert best == (3, 4)  # not (2, 5), the best merge without the extra cost
    assert sorted(result.merges[0].tolist()) == list(best)
    assert result.savings[0] == pytest.approx(savings[best])


@pytest.mark.parametrize("n_segments", [0, -3])
def test_n_segments_validation(n_segments):
    with pytest.raises(ParameterError, match="n_segments"):
        agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, n_segments)


@pytest.mark.parametrize("bad", [0.0, -1.0])
def test_areas_must_be_positive(bad):
    areas = GRID_AREAS.copy()
    areas[3] = bad
    with pytest.raises(ParameterError, match="area"):
        agglomerate(areas, GRID_PAIRS, GRID_COSTS, 2)


# --- compiled merge loop (segxfer._agglomerate) against the pure-Python reference ---

needs_compiled = pytest.mark.skipif(
    not hierarchical.compiled_available(),
    reason="segxfer._agglomerate is not built (reinstall segxfer with a C compiler)",
)


def random_graph(rng: np.random.Generator, n: int, n_edges: int, levels: int | None):
    """Random pairs (self-loops and repeats included) with areas and costs.

    ``levels``: draw areas and costs from that many integer values, so that many
    Eq. 4 savings tie exactly and the heap's tie order decides; ``None``: uniform.
    """
    pairs = rng.integers(0, n, size=(n_edges, 2))
    if levels is None:
        return rng.uniform(0.1, 3.0, n), pairs, rng.uniform(0.0, 2.0, n_edges)
    return (
        rng.integers(1, levels + 1, n).astype(np.float64),
        pairs,
        rng.integers(0, levels + 1, n_edges).astype(np.float64),
    )


def assert_same_agglomeration(a, b):
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.merges, b.merges)
    # bit for bit: the same operations in the same order
    np.testing.assert_array_equal(a.savings.view(np.int64), b.savings.view(np.int64))


@needs_compiled
@settings(max_examples=200, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 60),
    density=st.floats(0.0, 4.0),
    levels=st.sampled_from([None, 1, 2, 3]),
    n_segments=st.integers(1, 8),
    explicit_cut=st.booleans(),
)
def test_compiled_equals_python_on_random_graphs(
    seed, n, density, levels, n_segments, explicit_cut
):
    rng = np.random.default_rng(seed)
    areas, pairs, costs = random_graph(rng, n, int(density * n), levels)
    cut = None
    if explicit_cut:
        cut = initial_cut_costs(n, pairs, costs) + rng.integers(0, 3, n)
    ref = agglomerate(areas, pairs, costs, n_segments, cut=cut, backend="python")
    got = agglomerate(areas, pairs, costs, n_segments, cut=cut, backend="compiled")
    assert_same_agglomeration(ref, got)


@needs_compiled
def test_compiled_breaks_ties_like_python_on_a_uniform_grid():
    # Every area and cost equal: every first merge ties, and so do most later ones.
    areas, pairs, _ = grid_graph(12, 15, np.random.default_rng(0))
    ones = np.ones(len(pairs))
    for k in (1, 7, 40):
        ref = agglomerate(np.ones(len(areas)), pairs, ones, k, backend="python")
        got = agglomerate(np.ones(len(areas)), pairs, ones, k, backend="compiled")
        assert_same_agglomeration(ref, got)
        assert (ref.savings == ref.savings[0]).sum() > 1  # the test does exercise ties


@needs_compiled
@pytest.mark.parametrize("graph", ["stem_graph", "fine_stem_graph"])
def test_compiled_equals_python_on_meshes(graph, request):
    g = request.getfixturevalue(graph)
    for k in (1, 2, 10):
        ref = agglomerate(g.face_areas, g.pairs, g.cost, k, backend="python")
        assert_same_agglomeration(
            ref, agglomerate(g.face_areas, g.pairs, g.cost, k, backend="compiled")
        )


@needs_compiled
@pytest.mark.parametrize(
    "make",
    [
        # a NaN cost: Python's tuple order is not total there, so the reference runs
        lambda a, p, c: (a, p, np.where(np.arange(len(c)) == 2, np.nan, c)),
        # finite inputs whose Eq. 4 savings overflow to inf
        lambda a, p, c: (a * 1e-300, p, c * 1e300),
        # a negative node id (the reference wraps it around)
        lambda a, p, c: (a, np.where(p == 5, -1, p), c),
    ],
)
def test_compiled_hands_what_it_cannot_reproduce_to_the_reference(make):
    areas, pairs, costs = make(GRID_AREAS, GRID_PAIRS, GRID_COSTS)
    cut = initial_cut_costs(6, GRID_PAIRS, GRID_COSTS)  # bincount refuses negative ids
    with np.errstate(all="ignore"):
        # the compiled loop declines (the C side returns -2 on the overflow)...
        assert hierarchical._merge_loop_compiled(areas, cut, pairs, costs, 2) is None
        # ... and agglomerate then runs the reference
        ref = agglomerate(areas, pairs, costs, 2, cut=cut, backend="python")
        got = agglomerate(areas, pairs, costs, 2, cut=cut, backend="compiled")
    assert_same_agglomeration(ref, got)


def test_auto_falls_back_to_python_and_logs_once(monkeypatch, caplog):
    monkeypatch.setattr(hierarchical, "_agglomerate", None)
    monkeypatch.setattr(hierarchical, "_fallback_logged", False)
    ref = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 2, backend="python")
    with caplog.at_level(logging.INFO, logger="segxfer.hierarchical"):
        first = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 2)
        second = agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 1)
    assert_same_agglomeration(ref, first)
    assert second.n_clusters == 1
    notes = [r for r in caplog.records if "not built" in r.getMessage()]
    assert len(notes) == 1
    with pytest.raises(ParameterError, match="backend='compiled'"):
        agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 2, backend="compiled")


def test_unknown_backend_is_refused():
    with pytest.raises(ParameterError, match="backend must be one of"):
        agglomerate(GRID_AREAS, GRID_PAIRS, GRID_COSTS, 2, backend="numba")
