"""Tests of segmenting one new mesh against a segmented category (Section IV, Eqs. 7-13).

``segxfer.selection.reference_weights`` / ``CategoryReference`` and
``segxfer.segmentation.segment_mesh_against``. Small synthetic mugs (~800 faces) and
cheap D2 descriptors keep the whole module to a couple of seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from segxfer.datasets.synthetic import make_category
from segxfer.dual_graph import build_dual_graph
from segxfer.errors import ParameterError
from segxfer.evaluate import compare_segmentations
from segxfer.segmentation import (
    CategorySegmentation,
    SegmentationParams,
    segment_category,
    segment_mesh_against,
)
from segxfer.selection import (
    REFERENCE_ARRAYS,
    CategoryReference,
    category_weights,
    concavity_of,
    concavity_weights,
    reference_weights,
)
from tests import _meshes

PARAMS = SegmentationParams(d2_samples=2000, d2_bins=32)


@pytest.fixture(scope="module")
def mugs():
    """Five synthetic mugs: the first three form the category, the others are added."""
    return make_category("mug", 5, seed=0, target_faces=800)


@pytest.fixture(scope="module")
def category(mugs) -> CategorySegmentation:
    return segment_category([(m.vertices, m.faces) for m in mugs[:3]], PARAMS, seed=0)


def sub_reference(ref: CategoryReference, keep: list[int]) -> CategoryReference:
    """The reference of meshes ``keep`` only, with the full category's eta_r and sigma_d."""
    return CategoryReference.from_mesh_arrays(
        [ref.mesh_arrays(k) for k in keep], ref.eta_r, ref.sigma_d
    )


# ================================================================= Eq. 7 exactness
@pytest.mark.parametrize("match", ["support", "closest"])
def test_reference_weights_equal_category_weights(category, match) -> None:
    """Mesh i against the other meshes (full category's eta_r, sigma_d) = its joint weights."""
    ref = category.reference()
    cands = [m.candidates for m in category.meshes]
    cw = category_weights(cands, PARAMS.lam, PARAMS.gamma, PARAMS.eta_floor, match=match)
    assert cw.eta_r == category.eta_r and cw.sigma_d == category.sigma_d
    for i in range(len(cands)):
        others = sub_reference(ref, [k for k in range(len(cands)) if k != i])
        w = reference_weights(cands[i], others, PARAMS.lam, PARAMS.gamma, match=match)
        assert w.shape == (len(cands[i]),) and w.dtype == np.float64
        np.testing.assert_allclose(w, cw.weights[i], rtol=1e-12, atol=0)
        if match == PARAMS.match:
            np.testing.assert_allclose(w, category.meshes[i].weights, rtol=1e-12, atol=0)


def test_mesh_against_the_others_reproduces_its_joint_segmentation(mugs, category) -> None:
    """Same seeds as segment_category's first mesh: the same segmentation of mesh 0."""
    others = sub_reference(category.reference(), [1, 2])
    seg = segment_mesh_against((mugs[0].vertices, mugs[0].faces), others, PARAMS, seed=0)
    joint = category.meshes[0]
    np.testing.assert_array_equal(seg.labels, joint.labels)
    np.testing.assert_allclose(seg.weights, joint.weights, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(seg.concavity, joint.concavity)


def test_concavity_with_a_given_eta_is_eq8(category) -> None:
    cands = [m.candidates for m in category.meshes]
    cut = np.concatenate([c.cut_cost for c in cands])
    perim = np.concatenate([c.perimeter for c in cands])
    H, eta = concavity_weights(cut, perim, PARAMS.gamma, 1e-3)
    np.testing.assert_array_equal(concavity_of(cut, perim, PARAMS.gamma, eta), H)
    np.testing.assert_allclose(H, np.exp(-PARAMS.gamma * (cut / perim) / eta**2))


def test_one_mesh_reference_uses_the_one_mesh_rule(mugs) -> None:
    one = segment_category([(mugs[0].vertices, mugs[0].faces)], PARAMS, seed=0)
    ref = one.reference()
    assert ref.n_meshes == 1 and np.isnan(ref.sigma_d)
    new = segment_mesh_against(mugs[3], ref, PARAMS, seed=0)
    c = new.candidates
    H = concavity_of(c.cut_cost, c.perimeter, PARAMS.gamma, ref.eta_r)
    np.testing.assert_allclose(new.weights, H**2 * np.sqrt(c.area / c.mesh_area))
    # The one-mesh rule is what category_weights gives a category of one mesh.
    np.testing.assert_allclose(
        reference_weights(
            one.meshes[0].candidates, ref, PARAMS.lam, PARAMS.gamma, match=PARAMS.match
        ),
        one.meshes[0].weights,
    )
    assert np.isfinite(new.weights).all() and new.n_segments >= 1


# ======================================================================= new mesh
@pytest.mark.parametrize("index", [3, 4])
def test_new_mug_gets_a_valid_plausible_segmentation(mugs, category, index) -> None:
    mug = mugs[index]
    seg = segment_mesh_against(mug, category.reference(), PARAMS, seed=0)
    m = len(mug.faces)
    _meshes.assert_valid_labels(build_dual_graph(mug.vertices, mug.faces).pairs, seg.labels, m)
    covered = np.concatenate([s.faces for s in seg.segments])
    assert np.array_equal(np.sort(covered), np.arange(m))  # every face exactly once
    assert 2 <= seg.n_segments <= 4  # body and handle, like the category's mugs
    scores = compare_segmentations(mug.vertices, mug.faces, seg.labels, mug.labels)
    assert scores.rand_index_error <= 0.1, mug.name
    c = len(seg.candidates)
    assert seg.weights.shape == seg.lp_solution.shape == seg.concavity.shape == (c,)
    assert all(s.d2.shape == (3, PARAMS.d2_bins) for s in seg.segments)


def test_deterministic_for_a_seed(mugs, category) -> None:
    ref = category.reference()
    a = segment_mesh_against(mugs[3], ref, PARAMS, seed=7)
    b = segment_mesh_against(mugs[3], ref, PARAMS, seed=7)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.candidates.d2, b.candidates.d2)
    c = segment_mesh_against(mugs[3], ref, PARAMS, seed=8)
    assert not np.array_equal(a.candidates.d2, c.candidates.d2)  # the seed drives the D2 sampling


def test_reference_segmentations_do_not_change(mugs, category) -> None:
    before = [m.labels.copy() for m in category.meshes]
    ref = category.reference()
    segment_mesh_against(mugs[4], ref, PARAMS, seed=0)
    for b, m in zip(before, category.meshes, strict=True):
        np.testing.assert_array_equal(b, m.labels)


# ============================================================ CategoryReference
def test_reference_shapes_and_round_trip(category) -> None:
    ref = category.reference()
    assert ref.n_meshes == 3 and ref.n_bins == PARAMS.d2_bins
    assert ref.eta_r == category.eta_r and ref.sigma_d == category.sigma_d
    for k, mesh in enumerate(category.meshes):
        arrays = ref.mesh_arrays(k)
        assert set(arrays) == set(REFERENCE_ARRAYS)
        c = len(mesh.candidates)
        assert arrays["d2"].shape == (c, 3, PARAMS.d2_bins)
        assert arrays["eigenvalues"].shape == (c, 3)
        assert arrays["concavity"].shape == (c,)
        assert all(a.dtype == np.float64 for a in arrays.values())
        np.testing.assert_array_equal(arrays["concavity"], mesh.concavity)
    back = CategoryReference.from_mesh_arrays(
        [ref.mesh_arrays(k) for k in range(3)], ref.eta_r, ref.sigma_d
    )
    for k in range(3):
        for name in REFERENCE_ARRAYS:
            np.testing.assert_array_equal(back.mesh_arrays(k)[name], ref.mesh_arrays(k)[name])


def _arrays(c: int = 4, bins: int = 8) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "d2": rng.random((c, 3, bins)),
        "eigenvalues": rng.random((c, 3)),
        "concavity": rng.random(c),
    }


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"d2": np.zeros((4, 2, 8))}, "d2"),
        ({"d2": np.zeros((4, 3))}, "d2"),
        ({"eigenvalues": np.zeros((3, 3))}, "eigenvalues"),
        ({"eigenvalues": np.zeros((4, 2))}, "eigenvalues"),
        ({"concavity": np.zeros(5)}, "concavity"),
        ({"concavity": np.full(4, np.nan)}, "concavity"),
        ({"d2": np.zeros((0, 3, 8)), "eigenvalues": np.zeros((0, 3))}, "d2"),
    ],
)
def test_reference_validation_names_the_field(change, field) -> None:
    with pytest.raises(ParameterError, match=field):
        CategoryReference.from_mesh_arrays([_arrays(), {**_arrays(), **change}], 0.5, 0.1)


def test_reference_validation_of_meshes_and_scalars() -> None:
    with pytest.raises(ParameterError, match="d2"):
        CategoryReference.from_mesh_arrays([_arrays(bins=8), _arrays(bins=16)], 0.5, 0.1)
    with pytest.raises(ParameterError, match="at least one mesh"):
        CategoryReference.from_mesh_arrays([], 0.5, 0.1)
    with pytest.raises(ParameterError, match="concavity"):
        CategoryReference.from_mesh_arrays(
            [{k: v for k, v in _arrays().items() if k != "concavity"}], 0.5, 0.1
        )
    with pytest.raises(ParameterError, match="eigenvalues"):
        CategoryReference([np.zeros((2, 3, 8))], [], [np.zeros(2)], 0.5, 0.1)
    for eta in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ParameterError, match="eta_r"):
            CategoryReference.from_mesh_arrays([_arrays()], eta, 0.1)
    for sigma in (0.0, -1.0, np.inf):
        with pytest.raises(ParameterError, match="sigma_d"):
            CategoryReference.from_mesh_arrays([_arrays()], 0.5, sigma)
    ok = CategoryReference.from_mesh_arrays([_arrays()], 0.5, np.nan)
    assert np.isnan(ok.sigma_d)
    # Lists and float32 are accepted and stored as float64.
    lists = {k: v.astype(np.float32).tolist() for k, v in _arrays().items()}
    ref = CategoryReference.from_mesh_arrays([lists], 0.5, 0.1)
    assert all(a.dtype == np.float64 for a in ref.mesh_arrays(0).values())


def test_mismatched_bins_are_rejected(mugs, category) -> None:
    ref = category.reference()
    with pytest.raises(ParameterError, match="d2_bins"):
        segment_mesh_against(mugs[3], ref, SegmentationParams(d2_samples=500, d2_bins=16))
    with pytest.raises(ParameterError, match=r"candidates\.d2"):
        reference_weights(
            category.meshes[0].candidates,
            CategoryReference.from_mesh_arrays([_arrays(bins=16)], 0.5, 0.1),
        )


def test_reference_needs_concavity(category) -> None:
    meshes = [dataclasses.replace(m, concavity=None) for m in category.meshes]
    hand_built = dataclasses.replace(category, meshes=meshes)
    with pytest.raises(ParameterError, match="concavity"):
        hand_built.reference()
