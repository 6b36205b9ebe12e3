"""Tests of segxfer.candidates and segxfer.selection (Section IV.A-B, Eqs. 2, 7-13)."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.candidates import Candidates, generate_candidates, union_statistics
from segxfer.d2 import d2_distance, d2_distance_matrix, principal_frame, triangle_moments
from segxfer.dual_graph import build_dual_graph
from segxfer.errors import ParameterError, SegxferError
from segxfer.segmentation import SegmentationParams
from segxfer.selection import (
    category_weights,
    concavity_weights,
    distinct_cover_rows,
    merge_flat_boundaries,
    round_selection,
    select_segments,
    solve_cover_lp,
    streamed_median,
)
from tests import _meshes

GAMMA = float(np.log(4.0))


def make_candidates(mesh, k=6, seed=0, beta=0.25, samples=2000, bins=32):
    graph = build_dual_graph(*mesh)
    cands = generate_candidates(
        graph, np.random.default_rng(seed), k=k, beta=beta, d2_samples=samples, d2_bins=bins
    )
    return graph, cands


@pytest.fixture(scope="module")
def category():
    """Candidates of three small meshes: (graphs, candidates)."""
    meshes = [_meshes.stem_on_base(0.5), _meshes.l_shape(0.5), _meshes.box((3, 1, 1), 0.5)]
    out = [make_candidates(m, k=5, seed=i) for i, m in enumerate(meshes)]
    return [g for g, _ in out], [c for _, c in out]


def random_laminar(k: int, rng: np.random.Generator) -> np.ndarray:
    """Singletons then the unions of a random merge sequence down to 2 groups (2k - 2 rows)."""
    member = np.eye(k, dtype=bool)
    rows = [r.copy() for r in member]
    alive = list(range(k))
    while len(alive) > 2:
        a, b = rng.choice(len(alive), 2, replace=False)
        i, j = alive[a], alive[b]
        member[i] |= member[j]
        rows.append(member[i].copy())
        alive.remove(j)
    return np.array(rows, dtype=bool).reshape(-1, k)


def is_exact_cover(selected: np.ndarray, membership: np.ndarray) -> bool:
    return bool(np.all(membership[selected].sum(axis=0) == 1))


def brute_force_best(membership: np.ndarray, weights: np.ndarray) -> float:
    best = -np.inf
    for r in range(1, len(membership) + 1):
        for subset in itertools.combinations(range(len(membership)), r):
            if is_exact_cover(np.array(subset), membership):
                best = max(best, float(weights[list(subset)].sum()))
    return best


def printed_eq8(cut, perim, gamma):
    ratio = cut / perim
    eta = max(gamma * (ratio.mean() - ratio.std()), 1e-3)
    return np.exp(-gamma * ratio / eta**2), eta


# ==================================================================== candidates


@pytest.mark.parametrize("k", [2, 3, 5, 10])
def test_candidates_are_2k_minus_2_laminar_unions(stem_graph, k):
    cands = generate_candidates(
        stem_graph, np.random.default_rng(0), k=k, d2_samples=500, d2_bins=16
    )
    mem = cands.membership
    assert len(cands) == 2 * k - 2
    assert cands.n_base == k
    assert np.array_equal(mem[:k], np.eye(k, dtype=bool))
    assert np.array_equal(np.unique(cands.base_labels), np.arange(k))
    _meshes.assert_valid_labels(stem_graph.pairs, cands.base_labels, stem_graph.n_faces)
    _meshes.assert_valid_labels(stem_graph.pairs, cands.initial_labels, stem_graph.n_faces)
    # laminar: any two candidates are disjoint or nested
    for a, b in itertools.combinations(range(len(mem)), 2):
        inter = mem[a] & mem[b]
        assert not inter.any() or np.array_equal(inter, mem[a]) or np.array_equal(inter, mem[b])
    # the merge rows replay a merge sequence: each is the union of two current clusters
    current = [tuple(r) for r in np.eye(k, dtype=bool)]
    for t in range(k, len(mem)):
        inside = [c for c in current if (np.array(c) <= mem[t]).all()]
        assert len(inside) == 2
        assert np.array_equal(np.logical_or(*map(np.array, inside)), mem[t])
        current = [c for c in current if c not in inside] + [tuple(mem[t])]
    assert len(current) == min(k, 2)
    # each candidate is edge-connected
    for i in range(len(mem)):
        faces = np.nonzero(cands.face_mask(i))[0]
        assert _meshes.n_components(stem_graph.pairs, faces, stem_graph.n_faces) == 1


def test_candidate_statistics_match_direct_computation(stem_graph):
    g = stem_graph
    cands = generate_candidates(g, np.random.default_rng(0), k=6, d2_samples=800, d2_bins=24)
    area_f, first_f, second_f = triangle_moments(g.vertices, g.faces)
    assert cands.mesh_area == pytest.approx(g.face_areas.sum())
    assert cands.d2.shape == (len(cands), 3, 24)
    assert cands.d2.sum(axis=2) == pytest.approx(np.ones((len(cands), 3)))
    for i in range(len(cands)):
        mask = cands.face_mask(i)
        across = mask[g.pairs[:, 0]] != mask[g.pairs[:, 1]]
        assert cands.area[i] == pytest.approx(g.face_areas[mask].sum())
        assert cands.perimeter[i] == pytest.approx(g.lengths[across].sum())
        assert cands.cut_cost[i] == pytest.approx(g.cost[across].sum())  # Eq. 2
        frame = principal_frame(area_f[mask].sum(), first_f[mask].sum(0), second_f[mask].sum(0))
        assert cands.eigenvalues[i] == pytest.approx(frame.eigenvalues, rel=1e-7, abs=1e-12)
        assert cands.centroids[i] == pytest.approx(frame.centroid)
    fm = cands.face_membership()
    assert fm.shape == (g.n_faces, len(cands))
    assert np.array_equal(fm[:, 3], cands.face_mask(3))


def test_union_statistics_of_arbitrary_groups(stem_graph):
    g = stem_graph
    cands = generate_candidates(g, np.random.default_rng(0), k=5, d2_samples=200, d2_bins=8)
    groups = np.array([[1, 0, 1, 0, 1], [0, 1, 1, 1, 1], [1, 1, 1, 1, 1]], dtype=bool)
    stats = cands.union_statistics(groups)
    direct = union_statistics(
        groups,
        cands.base_cost,
        cands.base_length,
        cands.base_area,
        cands.base_first,
        cands.base_second,
    )
    assert np.allclose(stats.area, direct.area)
    for r, row in enumerate(groups):
        mask = row[cands.base_labels]
        across = mask[g.pairs[:, 0]] != mask[g.pairs[:, 1]]
        assert stats.cut_cost[r] == pytest.approx(g.cost[across].sum(), abs=1e-12)
        assert stats.perimeter[r] == pytest.approx(g.lengths[across].sum(), abs=1e-12)
        assert stats.area[r] == pytest.approx(g.face_areas[mask].sum())
    assert stats.cut_cost[2] == pytest.approx(0.0)  # the whole mesh has no boundary


def test_candidates_of_a_mesh_with_fewer_faces_than_k():
    tet = (
        np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float),
        np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]),
    )
    _, cands = make_candidates(tet, k=10, samples=100, bins=8)
    assert cands.n_base == 4
    assert len(cands) == 2 * 4 - 2


def test_candidates_validation_and_beta_zero(stem_graph):
    with pytest.raises(ParameterError, match="k"):
        generate_candidates(stem_graph, np.random.default_rng(0), k=1)
    cands = generate_candidates(
        stem_graph, np.random.default_rng(0), k=4, beta=0.0, d2_samples=100, d2_bins=8
    )
    assert np.array_equal(cands.base_labels, cands.initial_labels)


def test_candidates_deterministic_given_rng(stem_graph):
    a = generate_candidates(stem_graph, np.random.default_rng(3), k=4, d2_samples=300, d2_bins=8)
    b = generate_candidates(stem_graph, np.random.default_rng(3), k=4, d2_samples=300, d2_bins=8)
    assert np.array_equal(a.membership, b.membership)
    assert np.array_equal(a.base_labels, b.base_labels)
    assert np.array_equal(a.d2, b.d2)


def test_refined_candidates_of_the_stem_find_the_post(stem_graph):
    """With k = 2 the two candidates are the post and the slab, split on the crease."""
    g = stem_graph
    cands = generate_candidates(g, np.random.default_rng(0), k=2, d2_samples=200, d2_bins=8)
    stem = _meshes.is_stem_face(g.vertices, g.faces)
    masks = [cands.face_mask(i) for i in range(len(cands))]
    assert any(np.array_equal(m, stem) for m in masks)
    assert cands.cut_cost.max() == pytest.approx(4 * 0.5**10)


# ====================================================================== the LP


LAMINAR3 = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=bool)


def test_lp_prefers_the_parent_when_it_outweighs_its_children():
    rows = distinct_cover_rows(LAMINAR3.T[[0, 0, 1, 2, 2, 2]])
    assert rows.shape == (3, 4)
    x = solve_cover_lp(rows, np.array([1.0, 1.0, 1.0, 3.0]))
    assert x == pytest.approx([0.0, 0.0, 1.0, 1.0], abs=1e-9)


def test_lp_prefers_the_children_when_they_outweigh_their_parent():
    rows = LAMINAR3.T.copy()
    x = solve_cover_lp(rows, np.array([2.0, 2.0, 1.0, 3.0]))
    assert x == pytest.approx([1.0, 1.0, 1.0, 0.0], abs=1e-9)


def test_lp_nested_family_by_hand():
    # bases 0..3; candidates {0},{1},{2},{3},{0,1},{0,1,2}
    mem = np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 1, 0, 0], [1, 1, 1, 0]],
        dtype=bool,
    )
    # {0,1} + {2} (1.5 + 1) beats {0,1,2} (2.4) and the singletons (0.5 * 3 = 1.5 for 0,1,2)
    w = np.array([0.5, 0.5, 1.0, 1.0, 1.5, 2.4])
    x = solve_cover_lp(mem.T, w)
    assert x == pytest.approx([0, 0, 1, 1, 1, 0], abs=1e-9)
    sel = round_selection(x, w, mem)
    assert sorted(sel.tolist()) == [2, 3, 4]
    w[5] = 2.6
    x = solve_cover_lp(mem.T, w)
    assert x == pytest.approx([0, 0, 0, 1, 0, 1], abs=1e-9)


@pytest.mark.parametrize("scale", [1e-10, 1e-25, 1e6])
def test_lp_optimum_does_not_depend_on_the_weight_scale(scale):
    # HiGHS treats objective coefficients below ~1e-7 as zero; Eq. 8 weights of
    # real categories can be ~1e-25 (tiny eta_r), so solve_cover_lp rescales them.
    assert solve_cover_lp(LAMINAR3.T, np.array([1.0, 1.0, 1.0, 3.0]) * scale) == pytest.approx(
        [0.0, 0.0, 1.0, 1.0], abs=1e-9
    )


def test_lp_failure_raises():
    rows = np.array([[1, 0], [0, 0]], dtype=bool)  # second row: 0 = 1
    with pytest.raises(SegxferError, match="LP"):
        solve_cover_lp(rows, np.array([1.0, 1.0]))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 6))
def test_lp_then_rounding_reaches_the_brute_force_optimum(seed, k):
    rng = np.random.default_rng(seed)
    mem = random_laminar(k, rng)
    w = rng.uniform(-0.5, 2.0, len(mem))
    x = solve_cover_lp(mem.T, w)
    best = brute_force_best(mem, w)
    assert float(w @ x) == pytest.approx(best, abs=1e-7)
    assert np.allclose(mem.T.astype(float) @ x, 1.0, atol=1e-7)
    sel = round_selection(x, w, mem)
    assert is_exact_cover(sel, mem)
    # the LP of a laminar family with its singletons is integral: rounding keeps it
    assert float(w[sel].sum()) == pytest.approx(best, abs=1e-7)


# ================================================================= Eq. 13 rounding


def test_rounding_by_hand():
    mem = np.array([[1, 0], [0, 1], [1, 1]], dtype=bool)
    x = np.array([0.5, 0.5, 0.5])
    # equal x: larger weight first
    assert round_selection(x, np.array([1.0, 2.0, 1.5]), mem).tolist() == [1, 0]
    assert round_selection(x, np.array([1.0, 1.0, 3.0]), mem).tolist() == [2]
    # equal x and weight: lower index first
    assert round_selection(x, np.array([1.0, 1.0, 1.0]), mem).tolist() == [0, 1]
    # largest x wins whatever the weights
    assert round_selection(np.array([0.2, 0.3, 0.7]), np.array([9.0, 9.0, 0.0]), mem).tolist() == [
        2
    ]


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 9))
def test_rounding_any_fractional_x_gives_an_exact_cover(seed, k):
    rng = np.random.default_rng(seed)
    mem = random_laminar(k, rng)
    x = rng.random(len(mem))
    x[rng.random(len(mem)) < 0.3] = 0.0
    w = rng.normal(size=len(mem))
    sel = round_selection(x, w, mem)
    assert is_exact_cover(sel, mem)
    assert len(np.unique(sel)) == len(sel)
    # snapped in decreasing x
    assert np.all(np.diff(x[sel]) <= 0)


def test_distinct_cover_rows_collapses_duplicates():
    fm = np.zeros((7, 20), dtype=bool)  # 20 candidates: packbits spans 3 bytes
    fm[[0, 3, 5], 2] = True
    fm[[0, 3, 5], 19] = True
    fm[[1, 2], 10] = True
    fm[[4, 6], 0] = True
    fm[6, 9] = True  # row 6 differs from row 4 only in column 9
    rows = distinct_cover_rows(fm)
    assert rows.tolist() == fm[[0, 1, 4, 6]].tolist()  # first occurrences, in order


def test_distinct_rows_of_real_candidates_are_one_per_base(stem_graph):
    cands = generate_candidates(
        stem_graph, np.random.default_rng(0), k=6, d2_samples=200, d2_bins=8
    )
    rows = distinct_cover_rows(cands.face_membership())
    assert len(rows) == 6
    assert {tuple(r) for r in rows} == {tuple(cands.membership[:, b]) for b in range(6)}


def test_select_segments_returns_an_exact_cover(category):
    _, cands = category
    cw = category_weights(cands)
    for c, w in zip(cands, cw.weights, strict=True):
        sel, x = select_segments(c, w)
        assert is_exact_cover(sel, c.membership)
        assert x.shape == (len(c),)
        assert np.all((x >= 0) & (x <= 1))
        cover = c.membership[sel].sum(axis=0)[c.base_labels]
        assert np.all(cover == 1)  # every face exactly once


# ======================================================================= Eq. 8


def test_concavity_weights_match_eq8():
    rng = np.random.default_rng(0)
    cut = rng.uniform(0.5, 1.0, 30)
    perim = rng.uniform(1.0, 2.0, 30)
    cut[:5] *= 0.1  # a few concave boundaries, still mu_r - sigma_r > 0
    H, eta = concavity_weights(cut, perim, GAMMA)
    ratio = cut / perim
    eta_want = GAMMA * (ratio.mean() - ratio.std())
    assert eta_want > 1e-3
    assert eta == pytest.approx(eta_want)
    assert H == pytest.approx(np.exp(-GAMMA * ratio / eta_want**2))
    assert np.all((H > 0) & (H <= 1))
    # lower perimeter-normalized cut cost -> larger weight
    order = np.argsort(ratio)
    assert np.all(np.diff(H[order]) <= 0)


def test_concavity_weights_floor(caplog):
    cut = np.array([0.0, 0.0, 0.0, 10.0])  # mean 2.5 < std 4.33: eta_r < 0
    perim = np.ones(4)
    with caplog.at_level(logging.INFO, logger="segxfer.selection"):
        H, eta = concavity_weights(cut, perim, 2.0)
    assert eta == pytest.approx(1e-3)
    assert H == pytest.approx(np.exp(-2.0 * cut / 1e-6))
    assert H[:3] == pytest.approx([1.0, 1.0, 1.0])
    assert "floor" in caplog.text
    H, eta = concavity_weights(cut, perim, 2.0, eta_floor=0.5)
    assert eta == 0.5
    assert H == pytest.approx(np.exp(-2.0 * cut / 0.25))


def _limbed_body(n_limbs: int = 4) -> Candidates:
    """Hand-built candidates of a body with a head, limbs and a tiny sharply cut tip.

    Base segments (one face each): 0 the tip (area 0.01), 1 the head (0.19),
    ``2 .. n_limbs + 1`` the limbs (0.1 each), the last the body (0.4). The tip's
    boundary is a sharp crease (cost per length 0.25); neck and limb joints are
    concave but not sharp (0.4), like the PSB teddies' and animals'. Merges run
    body-first up to "everything but the tip", as hierarchical clustering of
    such a mesh does. Every candidate has its own one-bin D2 histograms, so a
    candidate's closest match on an identical mesh is itself (D = 1).
    """
    k = n_limbs + 3
    area = [0.01, 0.19] + [0.1] * n_limbs + [0.4]
    links = [(0, 1, 0.1, 0.25), (1, k - 1, 0.5, 0.4)]
    links += [(i, k - 1, 0.4, 0.4) for i in range(2, 2 + n_limbs)]
    rows = list(np.eye(k, dtype=bool))
    grown = np.eye(k, dtype=bool)[k - 1]
    for i in [*range(2, 2 + n_limbs), 1]:
        grown = grown.copy()
        grown[i] = True
        rows.append(grown)
    c = len(rows)
    d2 = np.zeros((c, 3, c))
    d2[np.arange(c), :, np.arange(c)] = 1.0
    return _hand_built(area, links, rows, d2)


def test_sharp_eq8_collapses_a_limbed_body_to_tip_and_rest():
    """The PSB teddy / four-legged failure in miniature (SegmentationParams.eta_floor).

    With a sharp Eq. 8 (eta_r 0.5, the former default floor) the tip's crease
    makes both the tip and its complement (almost the whole mesh) far heavier
    than any part cut at a merely concave joint, so the LP returns {tip, rest};
    with eta_r 0.8 (the default now) the head, limbs and body are kept.
    """
    cands = [_limbed_body(), _limbed_body()]
    k = cands[0].n_base
    sharp = category_weights(cands, eta_floor=0.5)
    assert sharp.eta_r == 0.5  # the computed eta_r is below both floors
    selected, _ = select_segments(cands[0], sharp.weights[0])
    assert sorted(selected.tolist()) == [0, len(cands[0]) - 1]  # tip and "all but the tip"

    flatter = category_weights(cands, eta_floor=0.8)
    assert flatter.eta_r == 0.8
    selected, _ = select_segments(cands[0], flatter.weights[0])
    assert sorted(selected.tolist()) == list(range(k))  # every part on its own


def test_concavity_weights_zero_perimeter_does_not_divide_by_zero():
    H, _ = concavity_weights(np.array([0.0, 1.0]), np.array([0.0, 1.0]), GAMMA)
    assert np.all(np.isfinite(H))


# ================================================================= Eqs. 7, 9, 10


def test_category_weights_single_mesh_uses_d_equal_one(category):
    _, cands = category
    c = cands[0]
    cw = category_weights([c], lam=0.1, gamma=GAMMA)
    H, eta = printed_eq8(c.cut_cost, c.perimeter, GAMMA)
    assert cw.eta_r == pytest.approx(eta)
    assert cw.concavity[0] == pytest.approx(H)
    assert cw.weights[0] == pytest.approx(H * np.sqrt(c.area / c.mesh_area) * H)
    assert np.isnan(cw.sigma_d)


def test_category_weights_recomputed_directly(category):
    _, cands = category
    lam = 0.1
    cw = category_weights(cands, lam=lam, gamma=GAMMA)
    cut = np.concatenate([c.cut_cost for c in cands])
    perim = np.concatenate([c.perimeter for c in cands])
    H_all, eta = printed_eq8(cut, perim, GAMMA)
    assert cw.eta_r == pytest.approx(eta)
    offsets = np.cumsum([0] + [len(c) for c in cands])
    H = [H_all[offsets[m] : offsets[m + 1]] for m in range(len(cands))]

    # Eq. 10: closest candidate of every other mesh; sigma_d: median of those distances
    closest = {}
    for m, c in enumerate(cands):
        for i in range(len(c)):
            for o, other in enumerate(cands):
                if o == m:
                    continue
                d = [
                    d2_distance(c.d2[i], c.eigenvalues[i], other.d2[j], other.eigenvalues[j], lam)
                    for j in range(len(other))
                ]
                closest[m, i, o] = (int(np.argmin(d)), float(np.min(d)))
    sigma = float(np.median([v[1] for v in closest.values()]))
    assert cw.sigma_d == pytest.approx(sigma, rel=1e-9)

    for m, c in enumerate(cands):
        assert cw.concavity[m] == pytest.approx(H[m])
        for i in range(len(c)):
            total = 0.0
            for o in range(len(cands)):
                if o == m:
                    continue
                j, d = closest[m, i, o]
                total += np.exp(-(d**2) / (2 * sigma**2)) * H[o][j]  # Eq. 9 times H(S_k*)
            want = H[m][i] * np.sqrt(c.area[i] / c.mesh_area) * total  # Eq. 7
            assert cw.weights[m][i] == pytest.approx(want, rel=1e-9, abs=1e-300)


# ====================================================== Eqs. 9-10 in row blocks


@pytest.fixture(scope="module")
def mug_candidates():
    """Candidates of seven synthetic mugs (126 candidates), as segment_category makes them."""
    from segxfer.datasets.synthetic import make_category
    from segxfer.segmentation import mesh_candidates

    params = SegmentationParams(d2_samples=2000, d2_bins=32)
    seeds = np.random.SeedSequence(0).spawn(7)
    mugs = make_category("mug", 7, seed=0, target_faces=800)
    return [
        mesh_candidates(m.vertices, m.faces, params, s)[0] for m, s in zip(mugs, seeds, strict=True)
    ]


def pooled(cands):
    """Concatenated D2 histograms (n, 3, b) and eigenvalues (n, 3) of every candidate."""
    return np.concatenate([c.d2 for c in cands]), np.concatenate([c.eigenvalues for c in cands])


def dense_category_weights(cands, dist, match):
    """Eq. 7 from a whole n x n distance matrix ``dist`` (the computation before row blocks)."""
    sizes = np.array([len(c) for c in cands])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    owner = np.repeat(np.arange(len(cands)), sizes)
    H, _ = concavity_weights(
        np.concatenate([c.cut_cost for c in cands]), np.concatenate([c.perimeter for c in cands])
    )
    best = np.stack(
        [s + np.argmin(dist[:, s : s + z], axis=1) for s, z in zip(starts, sizes, strict=True)],
        axis=1,
    )
    best_d = np.take_along_axis(dist, best, axis=1)
    other = np.arange(len(cands))[None, :] != owner[:, None]
    sigma = float(np.median(best_d[other]))
    if match == "closest":
        term = np.exp(-(best_d**2) / (2 * sigma**2)) * H[best]
    else:
        dh = np.exp(-(dist**2) / (2 * sigma**2)) * H[None, :]
        term = np.maximum.reduceat(dh, starts, axis=1)
    area_frac = np.concatenate([c.area / c.mesh_area for c in cands])
    return H * np.sqrt(area_frac) * np.where(other, term, 0.0).sum(axis=1), sigma


@pytest.mark.parametrize("match", ["closest", "support"])
def test_category_weights_of_a_small_category_are_the_dense_ones(mug_candidates, match):
    """126 candidates fit one default block: bit for bit the whole-matrix computation."""
    hist, eig = pooled(mug_candidates)
    want, sigma = dense_category_weights(
        mug_candidates, d2_distance_matrix(hist, eig, hist, eig, 0.1), match
    )
    cw = category_weights(mug_candidates, lam=0.1, match=match)
    assert cw.sigma_d == sigma
    assert np.array_equal(np.concatenate(cw.weights), want)


@pytest.mark.parametrize("match", ["closest", "support"])
@pytest.mark.parametrize("block_rows", [1, 7, 16, 125, 1000])
def test_category_weights_in_blocks_equal_the_dense_computation(mug_candidates, match, block_rows):
    """Blocks, the streamed median and the per-mesh argmin give exactly the dense Eq. 7 of
    the same distances (a row block is a smaller BLAS product: its last bit may differ
    from the whole matrix's, so the dense reference is built from the same blocks)."""
    hist, eig = pooled(mug_candidates)
    n = len(hist)
    dist = np.vstack(
        [
            d2_distance_matrix(hist[a : a + block_rows], eig[a : a + block_rows], hist, eig, 0.1)
            for a in range(0, n, block_rows)
        ]
    )
    np.testing.assert_allclose(dist, d2_distance_matrix(hist, eig, hist, eig, 0.1), rtol=1e-12)
    want, sigma = dense_category_weights(mug_candidates, dist, match)
    cw = category_weights(mug_candidates, lam=0.1, match=match, block_rows=block_rows)
    assert cw.sigma_d == sigma
    assert np.array_equal(np.concatenate(cw.weights), want)


def test_category_weights_memory_grows_with_rows_not_pairs(mug_candidates, monkeypatch):
    """With small blocks the n x n distances are never held: traced peak far below one matrix."""
    import tracemalloc
    from dataclasses import replace

    from segxfer import selection

    # gather few median values at once, so what is left is the blocks' own memory
    monkeypatch.setattr(selection, "_MEDIAN_GATHER", 10_000)
    rng = np.random.default_rng(0)
    base = mug_candidates[0]
    cands = [replace(base, d2=base.d2 * rng.uniform(0.9, 1.1, base.d2.shape)) for _ in range(200)]
    n = 200 * len(base)  # 3600 candidates: one n x n float64 matrix is 104 MB
    tracemalloc.start()
    try:
        cw = category_weights(cands, block_rows=16, match="support")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert cw.sigma_d > 0
    assert peak < n * n * 8 / 8  # below an eighth of one matrix (the dense path held several)


def test_category_weights_rejects_bad_blocks(category):
    _, cands = category
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ParameterError, match="block_rows"):
            category_weights(cands, block_rows=bad)


@pytest.mark.parametrize("count", [1, 2, 7, 1000, 1001])
@pytest.mark.parametrize("gather", [1, 5, 10**6])
def test_streamed_median_is_np_median(count, gather):
    """Exact for odd and even counts, whatever gather forces (1: every radix level)."""
    rng = np.random.default_rng(count)
    values = np.round(rng.lognormal(-4.0, 0.5, count), 4)  # rounded: ties
    values[: count // 5] = 0.0  # and a run of zeros
    blocks = np.array_split(rng.permutation(values), 3)
    got = streamed_median(lambda: iter(blocks), count, gather)
    assert got == float(np.median(values))


def test_streamed_median_of_equal_values_and_near_ties():
    """Values equal in their first 48 bits resolve through all four 16-bit levels."""
    values = np.full(9, 0.1)
    values[4:] = np.nextafter(0.1, 1.0)  # differ only in the last bit
    assert streamed_median(lambda: [values[:5], values[5:]], 9, 1) == float(np.median(values))
    assert streamed_median(lambda: [values], 9, 1) == np.nextafter(0.1, 1.0)


def test_streamed_median_checks_the_count():
    with pytest.raises(ParameterError, match="held 3 values, not 4"):
        streamed_median(lambda: [np.ones(3)], 4)
    with pytest.raises(ParameterError, match="count >= 1"):
        streamed_median(lambda: [], 0)


def test_category_weights_needs_a_mesh():
    with pytest.raises(ParameterError):
        category_weights([])


def test_identical_meshes_match_each_other_perfectly(category):
    _, cands = category
    c = cands[1]
    cw = category_weights([c, c])
    # every candidate's closest match in the copy is itself: D = 1, sigma_d floored to eps.
    # (Fragile in general: d2_distance_matrix expands ||a - b||^2, so a self-distance can
    # come out ~1e-9 instead of 0, and with sigma_d = eps that gives D = 0; these
    # particular candidates give exact zeros.)
    assert cw.sigma_d > 0
    H = cw.concavity[0]
    assert cw.weights[0] == pytest.approx(H * np.sqrt(c.area / c.mesh_area) * H)
    assert cw.weights[1] == pytest.approx(cw.weights[0])


# =========================================================== merge_flat_boundaries


def chain_matrices(costs: dict, lengths: dict, k: int):
    cost, length = np.zeros((k, k)), np.zeros((k, k))
    for (a, b), c in costs.items():
        cost[a, b] = cost[b, a] = c
    for (a, b), v in lengths.items():
        length[a, b] = length[b, a] = v
    return cost, length


def test_merge_flat_boundaries_merges_only_above_threshold():
    # 0 -(ratio 0.9)- 1 -(ratio 0.1)- 2
    cost, length = chain_matrices({(0, 1): 1.8, (1, 2): 0.1}, {(0, 1): 2.0, (1, 2): 1.0}, 3)
    groups = np.eye(3, dtype=bool)
    out = merge_flat_boundaries(groups, cost, length, 0.8)
    assert out.tolist() == [[True, True, False], [False, False, True]]
    assert merge_flat_boundaries(groups, cost, length, 0.95).tolist() == groups.tolist()
    assert merge_flat_boundaries(groups, cost, length, 1.0).tolist() == groups.tolist()
    assert merge_flat_boundaries(groups, cost, length, 0.05).tolist() == [[True, True, True]]


def test_merge_flat_boundaries_keeps_a_boundary_exactly_at_the_threshold():
    cost, length = chain_matrices({(0, 1): 1.0}, {(0, 1): 2.0}, 2)  # ratio 0.5
    groups = np.eye(2, dtype=bool)
    assert merge_flat_boundaries(groups, cost, length, 0.5).tolist() == groups.tolist()
    assert merge_flat_boundaries(groups, cost, length, 0.499).tolist() == [[True, True]]


def test_merge_flat_boundaries_recomputes_the_merged_boundary():
    # triangle of bases: 0-1 ratio .9 (len 1), 1-2 ratio .85 (len 1), 0-2 ratio .5 (len 3).
    # After merging 0 and 1, {0,1}-{2} has ratio (0.85 + 1.5) / 4 = 0.5875 < 0.8: stop.
    cost, length = chain_matrices(
        {(0, 1): 0.9, (1, 2): 0.85, (0, 2): 1.5}, {(0, 1): 1.0, (1, 2): 1.0, (0, 2): 3.0}, 3
    )
    out = merge_flat_boundaries(np.eye(3, dtype=bool), cost, length, 0.8)
    assert out.tolist() == [[True, True, False], [False, False, True]]


def test_merge_flat_boundaries_on_unions_and_row_order():
    # bases 0..3 in a chain, selected groups {2, 3}, {0}, {1}; only 1-2 is flat
    cost, length = chain_matrices(
        {(0, 1): 0.1, (1, 2): 0.95, (2, 3): 0.0}, {(0, 1): 1.0, (1, 2): 1.0, (2, 3): 1.0}, 4
    )
    groups = np.array([[0, 0, 1, 1], [1, 0, 0, 0], [0, 1, 0, 0]], dtype=bool)
    out = merge_flat_boundaries(groups, cost, length, 0.8)
    assert out.tolist() == [[True, False, False, False], [False, True, True, True]]
    assert np.all(out.sum(axis=0) == 1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), k=st.integers(1, 8), threshold=st.floats(0.0, 1.0))
def test_merge_flat_boundaries_returns_a_coarser_exact_cover(seed, k, threshold):
    rng = np.random.default_rng(seed)
    length = np.triu(rng.uniform(0, 2, (k, k)) * (rng.random((k, k)) < 0.6), 1)
    length = length + length.T
    cost = length * rng.random((k, k))
    cost = np.triu(cost, 1) + np.triu(cost, 1).T
    groups = np.eye(k, dtype=bool)
    out = merge_flat_boundaries(groups, cost, length, threshold)
    assert np.all(out.sum(axis=0) == 1)
    assert np.all(out.any(axis=1))
    first = np.argmax(out, axis=1)
    assert np.all(np.diff(first) > 0)
    # no remaining boundary is above the threshold
    g = out.astype(float)
    c, ln = g @ cost @ g.T, g @ length @ g.T
    np.fill_diagonal(ln, 0.0)
    ratio = np.where(ln > 0, c / np.where(ln > 0, ln, 1.0), -np.inf)
    assert len(out) == 1 or ratio.max() <= threshold


def _hand_built(area, links, rows, d2) -> Candidates:
    """Candidates over one-face base segments from boundary ``links`` ``(a, b, length, ratio)``.

    ``area`` (k,) and ``rows`` (c, k) bool give the base areas and the laminar
    family; ``d2`` (c, 3, b) the candidates' D2 histograms (eigenvalues all 1, so
    only the histograms tell candidates apart). Mesh area 1.
    """
    area = np.asarray(area, dtype=np.float64)
    k = len(area)
    length, ratio = np.zeros((k, k)), np.zeros((k, k))
    for a, b, ell, r in links:
        length[a, b] = length[b, a] = ell
        ratio[a, b] = ratio[b, a] = r
    cost = length * ratio
    member = np.asarray(rows, dtype=bool)
    stats = union_statistics(
        member, cost, length, area, np.zeros((k, 3)), np.tile(np.eye(3), (k, 1, 1))
    )
    c = len(member)
    labels = np.arange(k)
    return Candidates(
        initial_labels=labels, base_labels=labels, membership=member,
        base_cost=cost, base_length=length, base_area=area,
        base_first=np.zeros((k, 3)), base_second=np.tile(np.eye(3), (k, 1, 1)),
        area=stats.area, perimeter=stats.perimeter, cut_cost=stats.cut_cost,
        centroids=stats.centroids, eigenvalues=np.ones((c, 3)), axes=stats.axes,
        d2=np.asarray(d2, dtype=np.float64), mesh_area=1.0,
    )  # fmt: skip


def _mug_pair() -> list[Candidates]:
    """Two hand-built mugs whose D2 matches of "wall" and "wall + floor" cross.

    Base segments: 0 the wall (area 0.8), 1 the inner floor (0.1, behind a
    concave crease, cost per length 0.25), 2 the handle (0.1, behind a sharp
    crease, 0.02); candidate 3 is wall + floor, so the covers are {3, 2} (the
    cup and its handle) or {0, 1, 2}. In D2 space (bin 1 offsets, units eps)
    mesh A's wall sits at 0 and wall + floor at 3, mesh B's at 1.6 and 1.4: each
    mesh's wall is nearest the other's wall + floor and vice versa, by 1.4 to
    1.6, the near-tie the PSB-sized histograms show. Floors and handles match at
    distance 1.5.
    """
    eps = 1e-2
    rows = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]
    links = [(0, 1, 1.0, 0.25), (0, 2, 0.3, 0.02)]

    def hist(wall, cup, floor, handle):
        h = np.zeros((4, 3, 5))
        h[[0, 3], :, 0] = 1.0
        h[0, :, 1], h[3, :, 1] = wall * eps, cup * eps
        h[1, :, 2], h[2, :, 3] = 1.0, 1.0
        h[1, :, 4], h[2, :, 4] = floor * eps, handle * eps
        return h

    area = [0.8, 0.1, 0.1]
    return [
        _hand_built(area, links, rows, hist(0.0, 3.0, 0.0, 0.0)),
        _hand_built(area, links, rows, hist(1.6, 1.4, 1.5, 1.5)),
    ]


@pytest.mark.parametrize("mesh", [0, 1])
def test_support_match_keeps_the_cup_whole_where_the_closest_match_splits_it(mesh):
    """SegmentationParams.match: Eq. 10's argmin over near-ties vs the best support.

    With the default flatter Eq. 8 (eta_r 0.8), the closest match gives the wall
    the other mesh's high-H "wall + floor" and "wall + floor" the low-H wall, so
    the LP cuts the floor off; the best-supporting match gives both the high H
    and the LP keeps the cup and its handle.
    """
    cands = _mug_pair()
    closest = category_weights(cands, eta_floor=0.8, match="closest")
    support = category_weights(cands, eta_floor=0.8, match="support")
    assert closest.eta_r == support.eta_r == 0.8
    assert closest.sigma_d == support.sigma_d == pytest.approx(1.45e-2)
    selected, _ = select_segments(cands[mesh], closest.weights[mesh])
    assert sorted(selected.tolist()) == [0, 1, 2]
    selected, _ = select_segments(cands[mesh], support.weights[mesh])
    assert sorted(selected.tolist()) == [2, 3]


def test_support_match_by_hand():
    """Eq. 7 with match="support": H(S_i) sqrt(A_i) sum_k max_j D(S_i, S_kj) H(S_kj)."""
    cands = _mug_pair()
    cw = category_weights(cands, eta_floor=0.8, match="support")
    H = np.concatenate(cw.concavity)
    d = d2_distance_matrix(cands[0].d2, cands[0].eigenvalues, cands[1].d2, cands[1].eigenvalues)
    D = np.exp(-(d**2) / (2.0 * cw.sigma_d**2))
    expected = H[:4] * np.sqrt(cands[0].area) * (D * H[None, 4:]).max(axis=1)
    np.testing.assert_allclose(cw.weights[0], expected, rtol=1e-12)
    closest = category_weights(cands, eta_floor=0.8, match="closest")
    np.testing.assert_allclose(
        closest.weights[0], H[:4] * np.sqrt(cands[0].area) * (D * H[None, 4:])[
            np.arange(4), np.argmin(d, axis=1)
        ], rtol=1e-12,
    )  # fmt: skip
    # Every term of the maximum is at least the closest candidate's.
    assert np.all(cw.weights[0] >= closest.weights[0] - 1e-15)


def test_match_mode_is_validated():
    cands = _mug_pair()
    with pytest.raises(ParameterError, match="match"):
        category_weights(cands, match="nearest")
    with pytest.raises(ParameterError, match="match"):
        SegmentationParams(match="nearest")
    assert SegmentationParams.paper().match == "closest"
    assert SegmentationParams().match == "support"


def test_default_params_keep_the_limbed_body_apart():
    """The collapse of test_sharp_eq8_collapses_a_limbed_body_to_tip_and_rest is gone by default."""
    p = SegmentationParams()
    cands = [_limbed_body(), _limbed_body()]
    cw = category_weights(cands, p.lam, p.gamma, p.eta_floor, match=p.match)
    selected, _ = select_segments(cands[0], cw.weights[0])
    assert sorted(selected.tolist()) == list(range(cands[0].n_base))
