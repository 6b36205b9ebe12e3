"""Tests of segxfer.evaluate: the PSB metrics on hand-built meshes."""

from __future__ import annotations

import math
from itertools import combinations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.errors import ParameterError
from segxfer.evaluate import (
    SegmentationScores,
    compare_segmentations,
    human_consistency,
    kmeans_centroid_baseline,
    mean_scores,
    one_segment_baseline,
    score_against_references,
)

FIELDS = [
    "rand_index_error",
    "hamming",
    "hamming_rm",
    "hamming_rf",
    "cut_discrepancy",
    "gce",
    "lce",
]


def grid(xs, ys):
    """A flat triangulated grid with columns at ``xs`` and rows at ``ys`` (z = 0).

    Cell (i, j) (column i, row j) is faces 2 * (j * (len(xs) - 1) + i) and the next one.
    Returns vertices (n, 3) float64 and faces (m, 3) int64.
    """
    xs, ys = np.asarray(xs, float), np.asarray(ys, float)
    nx, ny = len(xs), len(ys)
    gx, gy = np.meshgrid(xs, ys)
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b = j * nx + i, j * nx + i + 1
            c, d = a + nx, b + nx
            faces += [[a, b, d], [a, d, c]]
    return vertices, np.array(faces, dtype=np.int64)


def centroid_x(vertices, faces):
    return vertices[faces].mean(axis=1)[:, 0]


def average_radius(vertices, faces):
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    w = mesh.area_faces
    c = mesh.triangles_center
    center = (w[:, None] * c).sum(axis=0) / w.sum()
    return float((w * np.linalg.norm(c - center, axis=1)).sum() / w.sum())


@pytest.fixture(scope="module")
def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)


def octant_labels(vertices, faces):
    c = vertices[faces].mean(axis=1)
    return (c[:, 0] > 0).astype(int) + 2 * (c[:, 1] > 0.3).astype(int)


def assert_scores_close(s1: SegmentationScores, s2: SegmentationScores):
    for name in FIELDS:
        a, b = getattr(s1, name), getattr(s2, name)
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b), name
        else:
            assert a == pytest.approx(b, abs=1e-12), name


# ----------------------------------------------------------------------------
# Brute-force references, straight from the definitions (O(N^2) / per face).
# ----------------------------------------------------------------------------


def brute_rand_index_error(a, b):
    n = len(a)
    disagree = 0
    for i, j in combinations(range(n), 2):
        disagree += (a[i] == a[j]) != (b[i] == b[j])
    return disagree / (n * (n - 1) / 2)


def brute_consistency(a, b, areas, weighting):
    n = len(a)
    size = (lambda mask: areas[mask].sum()) if weighting != "faces" else (lambda m: m.sum())
    e12 = np.empty(n)
    e21 = np.empty(n)
    for f in range(n):
        r1, r2 = a == a[f], b == b[f]
        inter = size(r1 & r2)
        e12[f] = 1 - inter / size(r1)
        e21[f] = 1 - inter / size(r2)
    if weighting == "area":
        w, norm = areas, areas.sum()
    else:
        w, norm = np.ones(n), n
    return min((w * e12).sum(), (w * e21).sum()) / norm, (w * np.minimum(e12, e21)).sum() / norm


# ----------------------------------------------------------------------------
# General properties
# ----------------------------------------------------------------------------


def test_identical_segmentations_score_zero(sphere):
    v, f = sphere
    labels = octant_labels(v, f)
    scores = compare_segmentations(v, f, labels, labels)
    assert scores.as_dict() == {name: 0.0 for name in FIELDS}


def test_scores_as_dict_and_frozen():
    s = SegmentationScores(0.1, 0.2, 0.3, 0.1, 0.5, 0.6, 0.7)
    assert list(s.as_dict()) == FIELDS
    assert s.as_dict()["cut_discrepancy"] == 0.5
    with pytest.raises(AttributeError):
        s.gce = 0.0  # type: ignore[misc]


def test_label_permutation_and_arbitrary_ids_do_not_matter(sphere):
    v, f = sphere
    a = octant_labels(v, f)
    rng = np.random.default_rng(3)
    b = rng.integers(0, 3, size=len(f))
    base = compare_segmentations(v, f, a, b)
    ids = np.array([17, -3, 1000, 5])
    relabelled = compare_segmentations(v, f, ids[a], np.array([9, 2, -8])[b])
    assert_scores_close(base, relabelled)
    assert base.rand_index_error > 0 and base.hamming > 0 and base.gce > 0


@pytest.mark.parametrize("weighting", ["benchmark", "area", "faces"])
def test_symmetries(sphere, weighting):
    v, f = sphere
    a = octant_labels(v, f)
    b = (v[f].mean(axis=1)[:, 2] > 0.1).astype(int)
    ab = compare_segmentations(v, f, a, b, consistency_weighting=weighting)
    ba = compare_segmentations(v, f, b, a, consistency_weighting=weighting)
    for name in ["rand_index_error", "hamming", "cut_discrepancy", "gce", "lce"]:
        assert getattr(ab, name) == pytest.approx(getattr(ba, name), abs=1e-12), name
    assert ab.hamming_rm == pytest.approx(ba.hamming_rf)
    assert ab.hamming_rf == pytest.approx(ba.hamming_rm)
    assert ab.lce <= ab.gce + 1e-12
    for name in FIELDS:
        value = getattr(ab, name)
        assert 0.0 <= value <= (math.inf if name == "cut_discrepancy" else 1.0), name


# ----------------------------------------------------------------------------
# Rand Index
# ----------------------------------------------------------------------------


def test_rand_index_two_segments_vs_one_by_hand():
    # Two unit squares side by side: 4 triangles, segments {0, 1} and {2, 3}.
    v, f = grid([0, 1, 2], [0, 1])
    two = np.array([0, 0, 1, 1])
    one = one_segment_baseline(4)
    # Pairs: C(4,2) = 6. Same segment in both: (0,1), (2,3). The 4 cross pairs
    # are together in `one` but apart in `two`: 1 - RI = 4/6.
    scores = compare_segmentations(v, f, two, one)
    assert scores.rand_index_error == pytest.approx(4 / 6)
    assert compare_segmentations(v, f, one, two).rand_index_error == pytest.approx(4 / 6)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(0, 3), min_size=8, max_size=8),
    st.lists(st.integers(-2, 2), min_size=8, max_size=8),
)
def test_rand_index_matches_pair_counting(a, b):
    v, f = grid([0, 1, 2.5, 3, 5], [0, 1])  # 8 faces of unequal areas
    a, b = np.array(a), np.array(b)
    scores = compare_segmentations(v, f, a, b)
    assert scores.rand_index_error == pytest.approx(brute_rand_index_error(a, b), abs=1e-12)
    assert scores.rand_index_error == pytest.approx(
        compare_segmentations(v, f, b, a).rand_index_error, abs=1e-12
    )


# ----------------------------------------------------------------------------
# Hamming distance
# ----------------------------------------------------------------------------


def test_hamming_with_known_areas():
    # Three 1-high cells of widths 1, 2, 3 (areas 1, 2, 3; total 6), 2 faces each.
    v, f = grid([0, 1, 3, 6], [0, 1])
    cell = np.repeat([0, 1, 2], 2)
    reference = np.array([0, 0, 1])[cell]  # A = cells 0+1 (area 3), B = cell 2 (area 3)
    labels = np.array([0, 1, 1])[cell]  # X = cell 0 (area 1), Y = cells 1+2 (area 5)
    # Intersections: X∩A = 1, X∩B = 0, Y∩A = 2, Y∩B = 3.
    # Rm = (6 - [max(1,2) + max(0,3)]) / 6 = 1/6 ; Rf = (6 - [max(1,0) + max(2,3)]) / 6 = 2/6.
    s = compare_segmentations(v, f, labels, reference)
    assert s.hamming_rm == pytest.approx(1 / 6)
    assert s.hamming_rf == pytest.approx(2 / 6)
    assert s.hamming == pytest.approx(0.25)


def test_hamming_rm_grows_with_over_rf_with_under_segmentation():
    v, f = grid([0, 1, 3, 6], [0, 1])
    reference = np.repeat([0, 1, 2], 2)  # areas 1, 2, 3
    one = one_segment_baseline(len(f))
    under = compare_segmentations(v, f, one, reference)
    assert under.hamming_rm == 0.0  # each reference part lies whole in the one segment
    assert under.hamming_rf == pytest.approx(1 - 3 / 6)  # all but the largest part is "false"
    every = np.arange(len(f))  # one segment per face (each cell = 2 equal triangles)
    over = compare_segmentations(v, f, every, reference)
    assert over.hamming_rf == 0.0
    assert over.hamming_rm == pytest.approx(0.5)  # half of every reference part is "missing"


# ----------------------------------------------------------------------------
# Consistency errors
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("weighting", ["benchmark", "area", "faces"])
def test_consistency_zero_for_refinement(sphere, weighting):
    v, f = sphere
    fine = octant_labels(v, f)  # 4 segments
    coarse = (fine % 2).astype(int)  # merges them in pairs
    s = compare_segmentations(v, f, fine, coarse, consistency_weighting=weighting)
    assert s.gce == 0.0 and s.lce == 0.0
    assert s.rand_index_error > 0.0  # the other metrics do see a difference
    one = one_segment_baseline(len(f))
    s = compare_segmentations(v, f, one, fine, consistency_weighting=weighting)
    assert s.gce == 0.0 and s.lce == 0.0


def test_lce_zero_but_gce_positive_for_local_refinements():
    # Left half refined by a, right half refined by b: each face is locally in a
    # refinement, so LCE = 0, but neither segmentation refines the other.
    v, f = grid([0, 1, 2, 3, 4], [0, 1])
    cell = np.repeat([0, 1, 2, 3], 2)
    a = np.array([0, 1, 2, 2])[cell]
    b = np.array([0, 0, 1, 2])[cell]
    s = compare_segmentations(v, f, a, b, consistency_weighting="faces")
    assert s.lce == 0.0
    assert s.gce > 0.0


@pytest.mark.parametrize("weighting", ["benchmark", "area", "faces"])
def test_consistency_matches_per_face_definition(weighting):
    v, f = grid([0, 1, 2.5, 3, 5.5], [0, 1, 3])  # 16 faces, unequal areas
    mesh = trimesh.Trimesh(v, f, process=False)
    rng = np.random.default_rng(11)
    for _ in range(10):
        a = rng.integers(0, 4, size=len(f))
        b = rng.integers(0, 3, size=len(f))
        gce, lce = brute_consistency(a, b, mesh.area_faces, weighting)
        s = compare_segmentations(v, f, a, b, consistency_weighting=weighting)
        assert s.gce == pytest.approx(gce, abs=1e-12)
        assert s.lce == pytest.approx(lce, abs=1e-12)


def test_consistency_weightings_by_hand():
    # Cells of widths 1, 2, 3: face areas 0.5, 0.5, 1, 1, 1.5, 1.5 (total 6).
    v, f = grid([0, 1, 3, 6], [0, 1])
    a = np.array([0, 0, 0, 1, 0, 0])  # S1_0: 5 faces, area 5; S1_1: face 3, area 1
    b = np.array([0, 1, 1, 1, 2, 2])  # S2_0: area 0.5; S2_1: 3 faces, area 2.5; S2_2: area 3
    # E21 is the smaller sum in every weighting; it is nonzero on faces 1, 2 (in
    # S1_0 ∩ S2_1) and 3 (S1_1 ∩ S2_1):
    # faces:     sizes in faces: 1 - 2/3 on faces 1, 2 and 1 - 1/3 on face 3 -> (4/3) / 6
    # benchmark: sizes by area:  1 - 1.5/2.5 on faces 1, 2, 1 - 1/2.5 on face 3 -> 1.4 / 6
    # area:      the same errors weighted by face area: 1.5 * 0.4 + 1 * 0.6 -> 1.2 / 6
    expected = {"faces": 2 / 9, "benchmark": 7 / 30, "area": 1 / 5}
    for weighting, gce in expected.items():
        s = compare_segmentations(v, f, a, b, consistency_weighting=weighting)
        assert s.gce == pytest.approx(gce), weighting


def test_unknown_weighting_rejected(sphere):
    v, f = sphere
    labels = octant_labels(v, f)
    with pytest.raises(ParameterError, match="consistency_weighting"):
        compare_segmentations(v, f, labels, labels, consistency_weighting="pixels")


# ----------------------------------------------------------------------------
# Cut discrepancy
# ----------------------------------------------------------------------------


def test_cut_discrepancy_offset_cuts_on_a_strip():
    # A 10 x 3 grid of unit squares; cuts are vertical lines of 4 vertices each.
    v, f = grid(np.arange(11), np.arange(4))
    cx = centroid_x(v, f)
    radius = average_radius(v, f)
    at3 = (cx > 3).astype(int)
    at5 = (cx > 5).astype(int)
    s = compare_segmentations(v, f, at3, at5)
    # Every cut vertex is 2 away (along the row edges) from the other cut.
    assert s.cut_discrepancy == pytest.approx(2 / radius)

    # Pooled over both directions: C1 = {x=3} (4 vertices), C2 = {x=5, x=8} (8).
    # C1 -> C2: 4 * 2 = 8 ; C2 -> C1: 4 * 2 + 4 * 5 = 28 ; (8 + 28) / 12 = 3.
    at5and8 = (cx > 5).astype(int) + (cx > 8).astype(int)
    s = compare_segmentations(v, f, at3, at5and8)
    assert s.cut_discrepancy == pytest.approx(3 / radius)
    assert compare_segmentations(v, f, at5and8, at3).cut_discrepancy == pytest.approx(3 / radius)


def test_cut_discrepancy_zero_for_identical_cuts_with_other_ids():
    v, f = grid(np.arange(6), np.arange(3))
    cx = centroid_x(v, f)
    a = (cx > 2).astype(int)
    b = np.where(cx > 2, 7, -1)
    assert compare_segmentations(v, f, a, b).cut_discrepancy == 0.0


def test_cut_discrepancy_on_a_closed_cylinder():
    # Cuts at two heights of a subdivided cylinder: geodesic offset = height gap
    # (vertical edges join the rings), the caps have no cut.
    mesh = trimesh.creation.cylinder(radius=1.0, height=4.0, sections=24)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces, dtype=np.int64)
    # Subdivide the side into rings at z = -2, -1, 0, 1, 2.
    rings = np.linspace(-2, 2, 5)
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring_v = np.array([[np.cos(t), np.sin(t), z] for z in rings for t in angles])
    faces = []
    for r in range(4):
        for k in range(24):
            a, b = r * 24 + k, r * 24 + (k + 1) % 24
            faces += [[a, b, b + 24], [a, b + 24, a + 24]]
    bottom, top = len(ring_v), len(ring_v) + 1
    for k in range(24):
        faces.append([bottom, (k + 1) % 24, k])
        faces.append([top, 4 * 24 + k, 4 * 24 + (k + 1) % 24])
    v = np.vstack([ring_v, [[0, 0, -2], [0, 0, 2]]])
    f = np.array(faces, dtype=np.int64)
    assert trimesh.Trimesh(v, f, process=False).is_watertight
    cz = v[f].mean(axis=1)[:, 2]
    low = (cz > -1).astype(int)  # cut ring at z = -1
    high = (cz > 1).astype(int)  # cut ring at z = +1
    s = compare_segmentations(v, f, low, high)
    assert s.cut_discrepancy == pytest.approx(2 / average_radius(v, f))


def test_cut_discrepancy_empty_cuts():
    v, f = grid(np.arange(5), np.arange(3))
    one = one_segment_baseline(len(f))
    two = (centroid_x(v, f) > 2).astype(int)
    # Undefined whenever a cut is empty, as in the benchmark's segEval.
    assert math.isnan(compare_segmentations(v, f, one, np.full(len(f), 4)).cut_discrepancy)
    assert math.isnan(compare_segmentations(v, f, one, two).cut_discrepancy)
    assert math.isnan(compare_segmentations(v, f, two, one).cut_discrepancy)
    # Undefined entries are left out of the average.
    three = (centroid_x(v, f) > 3).astype(int)
    mixed = score_against_references(v, f, two, [one, three])
    assert mixed.cut_discrepancy == pytest.approx(
        compare_segmentations(v, f, two, three).cut_discrepancy
    )
    assert math.isnan(score_against_references(v, f, one, [two, three]).cut_discrepancy)


# ----------------------------------------------------------------------------
# Averages, human consistency, baselines, validation
# ----------------------------------------------------------------------------


def test_score_against_references_is_the_mean(sphere):
    v, f = sphere
    labels = octant_labels(v, f)
    rng = np.random.default_rng(5)
    refs = [rng.integers(0, k, size=len(f)) for k in (2, 3, 5)]
    got = score_against_references(v, f, labels, refs)
    each = [compare_segmentations(v, f, labels, r) for r in refs]
    for name in FIELDS:
        assert getattr(got, name) == pytest.approx(np.mean([getattr(s, name) for s in each]))
    assert_scores_close(mean_scores(each), got)


def test_mean_scores():
    a = SegmentationScores(0.2, 0.2, 0.1, 0.3, 1.0, 0.1, 0.0)
    b = SegmentationScores(0.4, 0.4, 0.3, 0.5, math.nan, 0.3, 0.2)
    m = mean_scores([a, b])
    assert m.rand_index_error == pytest.approx(0.3)
    assert m.hamming_rf == pytest.approx(0.4)
    assert m.cut_discrepancy == 1.0
    assert math.isnan(mean_scores([b]).cut_discrepancy)
    with pytest.raises(ParameterError):
        mean_scores([])


def test_human_consistency_averages_all_ordered_pairs(sphere):
    v, f = sphere
    a = octant_labels(v, f)
    b = (v[f].mean(axis=1)[:, 2] > 0.1).astype(int)
    c = (v[f].mean(axis=1)[:, 0] > -0.2).astype(int)
    refs = [a, b, c]
    got = human_consistency(v, f, refs)
    pairs = [compare_segmentations(v, f, x, y) for x in refs for y in refs if x is not y]
    assert_scores_close(got, mean_scores(pairs))
    assert got.hamming_rm == pytest.approx(got.hamming_rf)
    two = human_consistency(v, f, [a, b])
    assert two.rand_index_error == pytest.approx(compare_segmentations(v, f, a, b).rand_index_error)
    with pytest.raises(ParameterError, match="two"):
        human_consistency(v, f, [a])


def test_human_consistency_skips_undefined_cut_discrepancy():
    v, f = grid(np.arange(7), np.arange(3))
    cx = centroid_x(v, f)
    one = one_segment_baseline(len(f))
    a, b = (cx > 2).astype(int), (cx > 4).astype(int)
    got = human_consistency(v, f, [a, one, b])
    # Of the three pairs only (a, b) has two cuts.
    assert got.cut_discrepancy == pytest.approx(compare_segmentations(v, f, a, b).cut_discrepancy)
    pairs = [(a, one), (a, b), (one, b)]
    expected_ri = np.mean([compare_segmentations(v, f, x, y).rand_index_error for x, y in pairs])
    assert got.rand_index_error == pytest.approx(expected_ri)
    same = compare_segmentations(v, f, one, one)
    assert math.isnan(same.cut_discrepancy)
    assert all(value == 0.0 for name, value in same.as_dict().items() if name != "cut_discrepancy")


def test_one_segment_baseline():
    labels = one_segment_baseline(7)
    assert labels.dtype == np.int64 and labels.shape == (7,) and not labels.any()
    with pytest.raises(ParameterError):
        one_segment_baseline(0)


def test_kmeans_centroid_baseline(sphere):
    v, f = sphere
    a = kmeans_centroid_baseline(v, f, 4, seed=0)
    b = kmeans_centroid_baseline(v, f, 4, seed=0)
    assert a.shape == (len(f),) and a.dtype == np.int64
    np.testing.assert_array_equal(a, b)
    assert set(np.unique(a)) <= {0, 1, 2, 3}
    assert len(np.unique(a)) >= 3
    assert not kmeans_centroid_baseline(v, f, 1, seed=1).any()
    with pytest.raises(ParameterError, match="n_segments"):
        kmeans_centroid_baseline(v, f, 0, seed=0)
    with pytest.raises(ParameterError, match="n_segments"):
        kmeans_centroid_baseline(v, f, len(f) + 1, seed=0)


def test_label_length_mismatch_names_argument_and_lengths(sphere):
    v, f = sphere
    m = len(f)
    good = np.zeros(m, dtype=int)
    with pytest.raises(ParameterError) as info:
        compare_segmentations(v, f, good, np.zeros(m - 1, dtype=int))
    assert "reference" in str(info.value)
    assert str(m - 1) in str(info.value) and str(m) in str(info.value)
    with pytest.raises(ParameterError, match="labels"):
        compare_segmentations(v, f, np.zeros(m + 2, dtype=int), good)
    with pytest.raises(ParameterError, match=r"references\[1\]"):
        score_against_references(v, f, good, [good, good[:-1]])
    with pytest.raises(ParameterError, match="at least one"):
        score_against_references(v, f, good, [])


def test_invalid_meshes_and_labels_rejected():
    v, f = grid([0, 1, 2], [0, 1])
    labels = np.zeros(len(f), dtype=int)
    with pytest.raises(ParameterError, match="vertices"):
        compare_segmentations(v[:, :2], f, labels, labels)
    with pytest.raises(ParameterError, match="faces"):
        compare_segmentations(v, f + 100, labels, labels)
    with pytest.raises(ParameterError, match="integer"):
        compare_segmentations(v, f, labels + 0.5, labels)
    flat = v.copy()
    flat[:, 1] = 0.0  # every triangle degenerate
    with pytest.raises(ParameterError, match="area"):
        compare_segmentations(flat, f, labels, labels)


def test_minor_part_of_two_is_the_smaller_part_by_majority():
    from segxfer.evaluate import minor_part_of_two

    areas = np.array([1.0, 1.0, 1.0, 1.0, 0.5, 0.5])
    handle = np.array([0, 0, 0, 0, 1, 1])  # the small part: faces 4, 5 (area 1 of 5)
    wider = np.array([7, 7, 7, 3, 3, 3])  # small part by area: 3, 4, 5 (area 2 of 5)
    three = np.array([0, 1, 2, 0, 1, 2])  # three segments: no vote
    got = minor_part_of_two([handle, wider, handle, three], areas)
    assert got.tolist() == [False, False, False, False, True, True]
    # the part's label value does not matter, its area does
    flipped = np.where(handle == 1, 0, 1)
    assert minor_part_of_two([flipped], areas).tolist() == (handle == 1).tolist()
    assert minor_part_of_two([three], areas) is None
    assert minor_part_of_two([], areas) is None
    with pytest.raises(ParameterError, match="labels"):
        minor_part_of_two([handle[:3]], areas)
