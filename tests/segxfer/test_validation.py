"""The argument checks every segxfer entry point shares (segxfer._validation)."""

from __future__ import annotations

import numpy as np
import pytest

from segxfer._validation import as_points, check_int_seed, check_seed, frozen, vector3
from segxfer.errors import ParameterError

BAD_SEEDS = [-1, True, False, 1.5, "3", None, [1, 2], np.random.SeedSequence(0)]


@pytest.mark.parametrize("seed", [0, 7, np.int64(7), np.uint32(7), 2**64])
def test_int_seed_draws_the_default_rng_stream(seed):
    rng = check_seed(seed)
    assert isinstance(rng, np.random.Generator)
    assert rng.random() == np.random.default_rng(int(seed)).random()


def test_generator_is_returned_as_is():
    gen = np.random.default_rng(3)
    assert check_seed(gen) is gen


@pytest.mark.parametrize("seed", BAD_SEEDS)
def test_bad_seed_names_the_argument(seed):
    with pytest.raises(ParameterError, match=r"^rng must be a non-negative integer or a numpy"):
        check_seed(seed, "rng")


@pytest.mark.parametrize("seed", [0, 5, np.int32(5)])
def test_int_seed_is_a_plain_int(seed):
    out = check_int_seed(seed)
    assert type(out) is int and out == seed


@pytest.mark.parametrize("seed", [*BAD_SEEDS, np.random.default_rng(0)])
def test_int_seed_refuses_everything_else(seed):
    with pytest.raises(ParameterError, match=r"^Config\.seed must be a non-negative integer"):
        check_int_seed(seed, "Config.seed")


def test_parameter_error_is_a_value_error():
    with pytest.raises(ValueError):
        check_seed(-1)


def test_as_points_converts_and_keeps_float64_arrays():
    p = np.zeros((4, 3))
    assert as_points(p, "p") is p
    out = as_points([[0, 1, 2]], "p")
    assert out.dtype == np.float64 and out.shape == (1, 3)
    assert as_points(np.zeros((0, 3)), "p").shape == (0, 3)


@pytest.mark.parametrize(
    ("value", "kwargs", "match"),
    [
        (np.zeros((4, 2)), {}, r"p must have shape \(n, 3\), got \(4, 2\)"),
        (np.zeros(3), {}, r"p must have shape \(n, 3\), got \(3,\)"),
        (np.zeros((4, 3)), {"n": 5}, r"p must have shape \(5, 3\), got \(4, 3\)"),
        (np.zeros((4, 3)), {"batch": True}, r"p must have shape \(b, k, 3\), got \(4, 3\)"),
        ([[np.nan, 0, 0]], {}, r"p must be finite \(found NaN or inf\)"),
        ([[0, np.inf, 0]], {"single": True}, "p must be finite"),
        ([["a", "b", "c"]], {}, "p must be an array of numbers"),
        ({"x": 1}, {}, "p must be an array of numbers"),
    ],
)
def test_as_points_refuses(value, kwargs, match):
    with pytest.raises(ParameterError, match=match):
        as_points(value, "p", **kwargs)


def test_as_points_options():
    assert as_points([1.0, 2.0, 3.0], "p", single=True).shape == (1, 3)
    assert as_points(np.zeros((2, 5, 3)), "p", batch=True).shape == (2, 5, 3)
    assert np.isnan(as_points([[np.nan, 0, 0]], "p", finite=False)).any()


def test_vector3():
    v = vector3([1, 2, 3], "axis")
    assert v.dtype == np.float64 and v.tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(ParameterError, match=r"axis must have shape \(3,\), got \(2,\)"):
        vector3([1, 2], "axis")
    with pytest.raises(ParameterError, match=r"axis must be finite, got \[1.0, nan, 3.0\]"):
        vector3([1, np.nan, 3], "axis")
    with pytest.raises(ParameterError, match="axis must be an array of numbers"):
        vector3("xyz", "axis")


def test_frozen_is_a_read_only_view_leaving_the_original_writeable():
    a = np.arange(6.0).reshape(2, 3)
    f = frozen(a)
    assert not f.flags.writeable and a.flags.writeable
    assert np.shares_memory(a, f) and f.shape == a.shape and f.dtype == a.dtype
    with pytest.raises(ValueError):
        f[0, 0] = 1.0


# ----------------------------------------------------------------- every entry point


def _entry_points():
    """(name, call with a given seed) for each public function that takes a seed."""
    import trimesh

    from segxfer.clustering import cluster_segments
    from segxfer.datasets.synthetic import make_category, make_mesh
    from segxfer.evaluate import kmeans_centroid_baseline
    from segxfer.experiment import ExperimentConfig
    from segxfer.grasp import Grasp, GripperSpec
    from segxfer.replan import replan_grasp
    from segxfer.robustness import robustness
    from segxfer.sampling import sample_antipodal_grasps
    from segxfer.segmentation import segment_category
    from segxfer.super4pcs import super4pcs
    from segxfer.transfer import GraspTransferer

    box = trimesh.creation.box((0.04, 0.06, 0.2))
    gripper = GripperSpec()
    grasp = Grasp.from_center_axis(box, np.zeros(3), np.array([1.0, 0.0, 0.0]), gripper)
    cloud = np.random.default_rng(0).normal(size=(50, 3))
    X = np.random.default_rng(0).random((6, 4))
    return {
        "sample_antipodal_grasps": lambda s: sample_antipodal_grasps(box, 1, gripper, seed=s),
        "robustness": lambda s: robustness(box, np.zeros((1, 3)), [[1, 0, 0]], gripper, seed=s),
        "replan_grasp": lambda s: replan_grasp(box, grasp, gripper, seed=s),
        "kmeans_centroid_baseline": lambda s: kmeans_centroid_baseline(
            box.vertices, box.faces, 2, seed=s
        ),
        "super4pcs": lambda s: super4pcs(cloud, cloud, rng=s),
        "make_mesh": lambda s: make_mesh("mug", s),
        "make_category": lambda s: make_category("mug", 1, seed=s),
        "cluster_segments": lambda s: cluster_segments(X, 2, seed=s),
        "segment_category": lambda s: segment_category([(box.vertices, box.faces)], seed=s),
        "ExperimentConfig": lambda s: ExperimentConfig(seed=s),
        "GraspTransferer": lambda s: GraspTransferer({}, seed=s),
    }


ENTRY_POINTS = _entry_points()


@pytest.mark.parametrize("name", sorted(ENTRY_POINTS))
@pytest.mark.parametrize("seed", [-1, True, 1.5])
def test_every_entry_point_refuses_a_bad_seed_alike(name, seed):
    with pytest.raises(ParameterError, match="must be a non-negative integer"):
        ENTRY_POINTS[name](seed)
