"""Checking a category's parameters when it is created, not when its first job runs.

A category's ``params`` override library defaults (see the README). A bad value
would otherwise surface only as a failed job minutes later; the API checks them at
``POST /v1/categories`` and answers 422 naming the field.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping
from typing import Any

from segxfer.clustering import cluster_segments
from segxfer.errors import ParameterError
from segxfer.segmentation import SegmentationParams
from segxferd.store.grasps import CategoryParamsError, grasp_params

__all__ = ["KNOWN_PARAMS", "validate_category_params"]

#: Top-level keys of ``Category.params``.
KNOWN_PARAMS = (
    "seed",
    "physical_size",
    "scale",
    "segmentation",
    "clustering",
    "gripper",
    "robustness",
    "transfer",
    "replan",
    "sampler",
)

#: ``cluster_segments`` keywords a category may set (the data and seed come from the job).
_CLUSTERING_KEYS = frozenset(inspect.signature(cluster_segments).parameters) - {
    "X",
    "mesh_index",
    "seed",
}


def _positive(name: str, value: Any) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value <= 0
    ):
        raise CategoryParamsError(name, f"must be a positive number of metres, got {value!r}")


def _mapping(params: Mapping[str, Any], name: str) -> dict[str, Any]:
    value = params.get(name, {})
    if not isinstance(value, Mapping):
        raise CategoryParamsError(name, f"must be an object, got {type(value).__name__}")
    return dict(value)


def validate_category_params(params: Mapping[str, Any]) -> None:
    """Raise :class:`~segxferd.store.grasps.CategoryParamsError` (``field``, ``reason``)
    for an unknown key or a value the jobs would refuse."""
    unknown = sorted(set(params) - set(KNOWN_PARAMS))
    if unknown:
        raise CategoryParamsError(unknown[0], f"unknown key (known: {', '.join(KNOWN_PARAMS)})")
    if "physical_size" in params and "scale" in params:
        raise CategoryParamsError("scale", "give physical_size or scale, not both")
    for name in ("physical_size", "scale"):
        if name in params:
            _positive(name, params[name])
    segmentation = _mapping(params, "segmentation")
    try:
        SegmentationParams(**segmentation)
    except TypeError as exc:
        raise CategoryParamsError("segmentation", str(exc)) from None
    except (ParameterError, ValueError) as exc:
        raise CategoryParamsError("segmentation", str(exc)) from None
    clustering = _mapping(params, "clustering")
    bad = sorted(set(clustering) - _CLUSTERING_KEYS)
    if bad:
        raise CategoryParamsError(
            f"clustering.{bad[0]}", f"unknown key (known: {', '.join(sorted(_CLUSTERING_KEYS))})"
        )
    grasp_params(params)
