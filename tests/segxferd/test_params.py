"""Category parameters (``segxferd.store.params``): parsed once into a frozen
:class:`CategoryParams`, defaults for what is missing, every bad value refused naming
its field, sizes bounded."""

from __future__ import annotations

import dataclasses

import pytest

from segxfer.grasp import GripperSpec
from segxfer.segmentation import SegmentationParams
from segxferd.errors import CategoryParamsError
from segxferd.store.params import (
    BOUNDS,
    CategoryParams,
    category_params,
    segmentation_used,
)


def test_category_params_defaults_and_overrides() -> None:
    p = category_params({})
    assert p.seed == 0 and p.gripper == GripperSpec()
    assert p.transfer == {"contacts": "jaws", "repair": 64, "closure": 0.5} and p.contacts == "jaws"
    p = category_params(
        {
            "seed": 4,
            "gripper": {"max_opening": 0.1},
            "robustness": {"n_samples": 10},
            "transfer": {"contacts": "segment", "alignment": {"super4pcs": False}},
            "replan": {"n_candidates": 4},
            "sampler": {"friction": 0.3},
        }
    )
    assert p.seed == 4 and p.gripper.max_opening == 0.1 and p.robustness.n_samples == 10
    assert p.transfer["contacts"] == "segment" and p.transfer["repair"] == 0
    assert p.transfer["params"].super4pcs is False
    assert p.replan.n_candidates == 4 and p.sampler.friction == 0.3
    tr = p.transferer({})
    assert tr.contacts == "segment" and tr.seed == 4 and tr.gripper.max_opening == 0.1
    assert tr.closure is None and p.fallback == "nearest"
    # closure: the robustness model's mean friction; fallbacks by name, null = none.
    p = category_params(
        {"robustness": {"friction_mean": 0.4}, "transfer": {"closure": True, "fallback": "nearest"}}
    )
    assert p.transferer({}).closure == 0.4 and p.fallback == "nearest"
    assert (
        category_params({"transfer": {"closure": False, "fallback": None}}).transferer({}).closure
        is None
    )
    assert category_params({"transfer": {"fallback": None}}).fallback is None
    assert category_params({"transfer": {"max_offset": 1.5}}).transferer({}).max_offset == 1.5
    assert category_params({}).transferer({}).on_segment == "one"
    as_source = category_params({"transfer": {"on_segment": "as_source"}})
    assert as_source.transferer({}).on_segment == "as_source"


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"seed": -1}, "seed"),
        ({"gripper": {"max_opening": -1}}, "gripper"),
        ({"gripper": "big"}, "gripper"),
        ({"robustness": {"n_samples": 0}}, "robustness.n_samples"),
        ({"robustness": {"samples": 3}}, "robustness.samples"),
        ({"transfer": {"contacts": "magic"}}, "transfer"),
        ({"transfer": {"contacts": "segment", "repair": 4}}, "transfer"),
        ({"transfer": {"n_points": 3}}, "transfer.n_points"),
        ({"transfer": {"alignment": {"delta": -1}}}, "transfer.alignment"),
        ({"transfer": {"closure": 0.5}}, "transfer.closure"),
        ({"transfer": {"contacts": "segment", "closure": True}}, "transfer"),
        ({"transfer": {"fallback": "closest"}}, "transfer.fallback"),
        ({"transfer": {"max_offset": 0}}, "transfer.max_offset"),
        ({"transfer": {"max_offset": "far"}}, "transfer.max_offset"),
        ({"transfer": {"on_segment": "both"}}, "transfer.on_segment"),
        ({"transfer": {"contacts": "segment", "on_segment": "as_source"}}, "transfer"),
        ({"replan": {"radius": -1}}, "replan"),
        ({"sampler": {"friction": 0}}, "sampler"),
    ],
)
def test_bad_params_name_the_field(params, field) -> None:
    with pytest.raises(CategoryParamsError) as info:
        category_params(params)
    assert info.value.field == field and str(info.value).startswith(f"params.{field}: ")


def test_defaults_are_the_dataclass_defaults() -> None:
    assert category_params(None) == category_params({}) == CategoryParams()


def test_params_are_frozen() -> None:
    p = category_params({"clustering": {"n_init": 2}})
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.seed = 3  # type: ignore[misc]
    with pytest.raises(TypeError):
        p.clustering["n_init"] = 7  # type: ignore[index]
    with pytest.raises(TypeError):
        p.transfer["repair"] = 0  # type: ignore[index]


def test_segmentation_clustering_and_size() -> None:
    p = category_params(
        {"segmentation": {"k": 6}, "clustering": {"n_init": 2}, "physical_size": 0.12}
    )
    assert p.segmentation == SegmentationParams(k=6) and dict(p.clustering) == {"n_init": 2}
    assert p.physical_size == 0.12 and p.scale is None
    assert category_params({"scale": 0.001}).scale == 0.001


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"segmentaton": {}}, "segmentaton"),
        ({"segmentation": {"d2_samples": 20_000_000}}, "segmentation.d2_samples"),
        ({"segmentation": {"k": 10**9}}, "segmentation.k"),
        ({"segmentation": {"kk": 3}}, "segmentation.kk"),
        ({"segmentation": {"alpha": float("nan")}}, "segmentation.alpha"),
        ({"clustering": {"n_init": 10**9}}, "clustering.n_init"),
        ({"clustering": {"seed": 3}}, "clustering.seed"),
        ({"robustness": {"n_samples": 10**9}}, "robustness.n_samples"),
        ({"transfer": {"n_points": 10**9}}, "transfer.n_points"),
        ({"transfer": {"alignment": {"icp_points": 10**9}}}, "transfer.alignment.icp_points"),
        ({"transfer": {"repair_radius": float("inf")}}, "transfer.repair_radius"),
        ({"physical_size": 1e308}, "physical_size"),
        ({"physical_size": -1}, "physical_size"),
        ({"scale": 1e-320}, "scale"),
        ({"scale": 1.0, "physical_size": 0.1}, "scale"),
        ({"seed": 2**64}, "seed"),
        ({"seed": True}, "seed"),
    ],
)
def test_unknown_unbounded_and_non_finite_values_name_the_field(params, field) -> None:
    with pytest.raises(CategoryParamsError) as info:
        category_params(params)
    assert info.value.field == field


def test_every_bound_admits_its_default() -> None:
    # The bounds refuse only what no default or paper value comes near.
    defaults = {
        "segmentation.k": SegmentationParams().k,
        "segmentation.d2_samples": SegmentationParams().d2_samples,
        "segmentation.d2_bins": SegmentationParams().d2_bins,
        "transfer.repair": 64,
    }
    for name, value in defaults.items():
        low, high = BOUNDS[name]
        assert low <= value <= high, name


def test_segmentation_used_prefers_what_was_stored() -> None:
    p = category_params({"seed": 5, "segmentation": {"k": 6}})
    assert segmentation_used(None, p) == (SegmentationParams(k=6), 5)
    stored = {"segmentation": {"k": 4}, "seed": 9}
    assert segmentation_used(stored, p) == (SegmentationParams(k=4), 9)
    with pytest.raises(CategoryParamsError, match="as stored"):
        segmentation_used({"segmentation": {"k": "four"}}, p)
