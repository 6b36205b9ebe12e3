"""Tests of segxfer.dual_graph: face adjacency, exterior dihedral angles and Eq. 1."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.dual_graph import (
    build_dual_graph,
    edge_cut_costs,
    exterior_dihedral_angles,
    face_adjacency,
)
from segxfer.errors import ParameterError
from tests import _meshes

TET_VERTICES = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
# outward winding of the regular tetrahedron
TET_FACES = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], dtype=np.int64)


def _eq1(length, theta, alpha=10.0):
    return length * min((theta / np.pi) ** alpha, 1.0)


# ----------------------------------------------------------------- face_adjacency


def test_face_adjacency_of_a_hinge():
    _, faces = _meshes.hinge(0.3, concave=True)
    pairs, edges, unshared = face_adjacency(faces)
    assert pairs.tolist() == [[0, 1]]
    assert edges.tolist() == [[0, 1]]
    assert unshared.tolist() == [[2, 3]]
    assert pairs.dtype == edges.dtype == unshared.dtype == np.int64


def test_face_adjacency_of_a_tetrahedron_lists_every_pair_once():
    pairs, edges, unshared = face_adjacency(TET_FACES)
    assert pairs.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    for (i, j), e, (ui, uj) in zip(pairs, edges, unshared, strict=True):
        fi, fj = set(TET_FACES[i]), set(TET_FACES[j])
        assert set(e) == fi & fj
        assert e[0] < e[1]
        assert {ui} == fi - set(e)
        assert {uj} == fj - set(e)


def test_face_adjacency_skips_boundary_and_non_manifold_edges():
    # Faces 0, 1, 2 all share edge (0, 1): non-manifold, no dual edge.
    # Face 3 shares edge (1, 2) with face 0 only: one dual edge.
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 1, 5]], dtype=np.int64)
    pairs, edges, unshared = face_adjacency(faces)
    assert pairs.tolist() == [[0, 3]]
    assert edges.tolist() == [[1, 2]]
    assert unshared.tolist() == [[0, 5]]


def test_face_adjacency_pairs_are_sorted_and_ordered():
    _, f = _meshes.icosphere(1)
    perm = np.random.default_rng(0).permutation(len(f))
    pairs, edges, _ = face_adjacency(f[perm])
    assert len(pairs) == 3 * len(f) // 2  # closed manifold: every edge shared once
    assert np.all(pairs[:, 0] < pairs[:, 1])
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    assert np.array_equal(order, np.arange(len(pairs)))
    assert len(np.unique(pairs, axis=0)) == len(pairs)
    assert len(np.unique(edges, axis=0)) == len(edges)


# ------------------------------------------------------------- dihedral angles, Eq. 1


@pytest.mark.parametrize("angle", [0.1, 0.5, np.pi / 3, np.pi / 2, 2.0, 2.8])
def test_hinge_concave_and_convex_angles_and_costs(angle):
    for concave in (True, False):
        v, f = _meshes.hinge(angle, concave)
        g = build_dual_graph(v, f)
        expected_theta = np.pi - angle if concave else np.pi + angle
        assert g.theta == pytest.approx([expected_theta], abs=1e-9)
        assert g.lengths == pytest.approx([1.0])
        expected_cost = ((np.pi - angle) / np.pi) ** 10 if concave else 1.0
        assert g.cost == pytest.approx([expected_cost], rel=1e-9)
        assert g.cost[0] == pytest.approx(_eq1(1.0, expected_theta))


def test_flat_hinge_costs_its_length():
    v, f = _meshes.hinge(0.0, concave=True)
    v = v * 2.5  # shared edge length 2.5
    g = build_dual_graph(v, f)
    assert g.theta == pytest.approx([np.pi])
    assert g.cost == pytest.approx([2.5])


def test_concave_cost_is_tiny_and_convex_is_full():
    """A right-angle valley costs (1/2)^10 of its length, a right-angle ridge all of it."""
    v, f = _meshes.hinge(np.pi / 2, concave=True)
    assert build_dual_graph(v, f).cost == pytest.approx([0.5**10])
    v, f = _meshes.hinge(np.pi / 2, concave=False)
    assert build_dual_graph(v, f).cost == pytest.approx([1.0])


def test_flipping_the_orientation_swaps_convex_and_concave():
    v, f = _meshes.hinge(0.7, concave=False)
    assert build_dual_graph(v, f).theta == pytest.approx([np.pi + 0.7])
    assert build_dual_graph(v, f[:, ::-1]).theta == pytest.approx([np.pi - 0.7])


def test_angle_does_not_depend_on_which_face_is_first():
    v, f = _meshes.hinge(0.9, concave=True)
    assert build_dual_graph(v, f[::-1]).theta == pytest.approx([np.pi - 0.9])
    v, f = _meshes.hinge(0.9, concave=False)
    assert build_dual_graph(v, f[::-1]).theta == pytest.approx([np.pi + 0.9])


def test_exterior_dihedral_angles_direct_call():
    v, f = _meshes.hinge(0.4, concave=True)
    pairs, edges, unshared = face_adjacency(f)
    normals = np.array([[0.0, 0.0, 1.0], [0.0, -np.sin(0.4), np.cos(0.4)]])
    theta = exterior_dihedral_angles(v, normals, pairs, edges, unshared)
    assert theta == pytest.approx([np.pi - 0.4])


def test_regular_tetrahedron_edges_are_convex():
    g = build_dual_graph(TET_VERTICES, TET_FACES)
    # interior dihedral arccos(1/3); the normals are pi - arccos(1/3) apart
    assert g.theta == pytest.approx(np.full(6, 2 * np.pi - np.arccos(1 / 3)))
    assert g.cost == pytest.approx(g.lengths)
    assert g.lengths == pytest.approx(np.full(6, np.sqrt(8)))


def test_box_edges_convex_and_diagonals_flat():
    v, f = _meshes.box((2.0, 3.0, 5.0))
    g = build_dual_graph(v, f)
    assert len(g.pairs) == 18
    flat = np.isclose(g.theta, np.pi)
    assert flat.sum() == 6  # one diagonal per side
    assert g.theta[~flat] == pytest.approx(np.full(12, 1.5 * np.pi))
    assert g.cost == pytest.approx(g.lengths)
    assert sorted(np.round(g.lengths[~flat], 9).tolist()) == [2.0] * 4 + [3.0] * 4 + [5.0] * 4
    assert g.face_areas.sum() == pytest.approx(2 * (6 + 10 + 15))


def test_stem_on_base_concave_edges_are_exactly_the_crease_loop(stem_graph):
    g = stem_graph
    concave = g.theta < np.pi - 1e-6
    ends = g.vertices[g.edges[concave]]  # (c, 2, 3)
    assert np.allclose(ends[:, :, 2], _meshes.STEM_CREASE_Z)
    assert np.allclose(np.abs(ends[:, :, :2]).max(axis=2), _meshes.STEM_HALF_WIDTH)
    assert g.lengths[concave].sum() == pytest.approx(4 * 2 * _meshes.STEM_HALF_WIDTH)
    assert g.theta[concave] == pytest.approx(np.full(concave.sum(), np.pi / 2))
    assert g.cost[concave] == pytest.approx(g.lengths[concave] * 0.5**10)
    assert g.cost[~concave] == pytest.approx(g.lengths[~concave])


def test_l_shape_has_one_concave_crease_line():
    v, f = _meshes.l_shape(0.5)
    g = build_dual_graph(v, f)
    concave = g.theta < np.pi - 1e-6
    ends = g.vertices[g.edges[concave]]
    assert np.allclose(ends[:, :, 0], 1.0) and np.allclose(ends[:, :, 2], 1.0)
    assert g.lengths[concave].sum() == pytest.approx(1.0)


@settings(max_examples=25, deadline=None)
@given(
    angle=st.floats(0.0, 3.0),
    length=st.floats(0.01, 100.0),
    alpha=st.floats(0.5, 30.0),
)
def test_edge_cut_costs_formula(angle, length, alpha):
    for theta in (np.pi - angle, np.pi + angle):
        got = edge_cut_costs(np.array([length]), np.array([theta]), alpha)
        assert got[0] == pytest.approx(_eq1(length, theta, alpha), rel=1e-12)
        assert 0.0 <= got[0] <= length * (1 + 1e-12)


def test_edge_cut_costs_alpha_controls_concavity():
    theta = np.array([np.pi / 2])
    assert edge_cut_costs(np.ones(1), theta, 1.0) == pytest.approx([0.5])
    assert edge_cut_costs(np.ones(1), theta, 2.0) == pytest.approx([0.25])
    v, f = _meshes.hinge(np.pi / 2, concave=True)
    assert build_dual_graph(v, f, alpha=3.0).cost == pytest.approx([0.125])


@pytest.mark.parametrize("alpha", [0.0, -1.0, float("nan"), float("inf"), -np.inf])
def test_alpha_validation(alpha):
    with pytest.raises(ParameterError, match="alpha"):
        edge_cut_costs(np.ones(1), np.full(1, np.pi), alpha)
    v, f = _meshes.hinge(0.3, concave=True)
    with pytest.raises(ParameterError, match="alpha"):
        build_dual_graph(v, f, alpha=alpha)


# ------------------------------------------------------------------ DualGraph


def test_dual_graph_fields_and_adjacency_matrix():
    v, f = _meshes.box((1.0, 1.0, 1.0), max_edge=0.5)
    g = build_dual_graph(v, f)
    assert g.n_faces == len(f)
    assert g.face_areas.sum() == pytest.approx(6.0)
    assert np.allclose(g.face_centroids, v[f].mean(axis=1))
    mat = g.adjacency_matrix()
    assert mat.shape == (len(f), len(f))
    assert (mat != mat.T).nnz == 0
    i, j = g.pairs.T
    assert np.allclose(np.asarray(mat[i, j]).ravel(), g.weights)
    assert mat.nnz == 2 * len(g.pairs)
    lengths = g.adjacency_matrix(g.lengths)
    assert np.allclose(np.asarray(lengths[i, j]).ravel(), g.lengths)


def test_weights_are_floored_above_zero_but_keep_costs():
    # A hinge folded almost onto itself: a -> pi, concave cost (1e-3 / pi)^10 ~ 1e-35.
    v, f = _meshes.hinge(np.pi - 1e-3, concave=True)
    g = build_dual_graph(v, f)
    assert g.cost[0] == pytest.approx((1e-3 / np.pi) ** 10)
    assert g.weights[0] > 0.0
    assert g.weights[0] <= 1e-8 * np.median(g.lengths)
