"""A category's parameters, parsed and bounded once: :class:`CategoryParams`.

``Category.params`` (JSON, every key optional) overrides the library defaults for
every job on the category::

    {"seed": 0,                    # every random step derives its seed from it
     "physical_size": 0.12,        # or "scale": metres per file unit, or "units":
                                   #   "mm", "cm", "m", "in" (at most one of the three)
     "segmentation": {...},        # SegmentationParams
     "clustering": {...},          # cluster_segments keywords
     "gripper": {...},             # GripperSpec
     "robustness": {...},          # RobustnessParams
     "transfer": {...},            # contacts, repair, closure, fallback, max_offset, alignment…
     "replan": {...},              # ReplanParams
     "sampler": {...}}             # SamplerParams

:func:`category_params` parses them into one frozen :class:`CategoryParams` (the
library's parameter objects, checked by their own constructors) and refuses, with a
:class:`CategoryParamsError` naming the field, an unknown key, a wrong type, a
non-finite number or a value outside :data:`BOUNDS` (sizes that drive a job's memory
and time: ``segmentation.d2_samples`` of 10⁹ would take a worker's memory before its
first progress report). The API calls it when a category is created (422 naming the
field); every job calls it when it reads the category (a bad stored value fails the
job for good).
"""

from __future__ import annotations

import dataclasses
import inspect
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from numbers import Integral, Real
from types import MappingProxyType
from typing import Any

import numpy as np

from segxfer._validation import check_int_seed
from segxfer.alignment import AlignmentParams
from segxfer.clustering import COVARIANCE_TYPES, TRANSFORMS, cluster_segments
from segxfer.errors import ParameterError
from segxfer.grasp import GripperSpec
from segxfer.replan import ReplanParams
from segxfer.representatives import ALIGNMENT_PAIRS, DEFAULT_REPRESENTATIVES
from segxfer.robustness import RobustnessParams
from segxfer.sampling import SamplerParams
from segxfer.scale import UNITS, MeshSize
from segxfer.segmentation import SegmentationParams
from segxfer.transfer import FALLBACKS, ON_SEGMENT_RULES, GraspTransferer
from segxferd.errors import CategoryParamsError
from segxferd.store.models import Category

__all__ = [
    "BOUNDS",
    "DEFAULT_CLOSURE",
    "DEFAULT_FALLBACK",
    "DEFAULT_MAX_OFFSET",
    "DEFAULT_TRANSFER",
    "KNOWN_PARAMS",
    "CategoryParams",
    "category_params",
    "params_json_schema",
    "params_of",
    "seeded",
    "segmentation_used",
    "size_params",
    "validate_category_params",
]

#: Top-level keys of ``Category.params``.
KNOWN_PARAMS = (
    "seed",
    "physical_size",
    "scale",
    "units",
    "segmentation",
    "clustering",
    "gripper",
    "robustness",
    "transfer",
    "replan",
    "sampler",
)

#: The transfer setting of the paper's experiment (:class:`segxfer.experiment.ExperimentConfig`).
DEFAULT_TRANSFER = MappingProxyType({"contacts": "jaws", "repair": 64})
#: … and its fallback for the meshes a grasp's cluster does not reach …
DEFAULT_FALLBACK = "nearest"
#: … and whether a transferred grasp must be in force closure (``transfer.closure``).
DEFAULT_CLOSURE = True
#: … and how far (source widths) its contacts may lie from the mapped ones (``transfer.max_offset``).
DEFAULT_MAX_OFFSET: float | None = None

#: Inclusive ``(low, high)`` of the numbers that size a job's work, by dotted field.
#: Generous (well above every default and the paper's values); what they refuse would
#: take a worker's memory or hours of CPU.
BOUNDS: Mapping[str, tuple[float, float]] = MappingProxyType(
    {
        "seed": (0, 2**63 - 1),
        "physical_size": (1e-6, 1e3),
        "scale": (1e-9, 1e9),
        "segmentation.k": (1, 64),
        "segmentation.d2_samples": (100, 200_000),
        "segmentation.d2_bins": (4, 1024),
        "clustering.n_clusters": (1, 256),
        "clustering.n_components": (1, 384),
        "clustering.n_init": (1, 50),
        "clustering.max_iter": (1, 10_000),
        "robustness.n_samples": (1, 1000),
        "replan.n_candidates": (1, 1000),
        "sampler.candidates_per_grasp": (1, 100),
        "sampler.max_rounds": (1, 100),
        "transfer.repair": (0, 1024),
        "transfer.n_points": (10, 20_000),
        "transfer.representatives": (1, 32),
        "transfer.compose_min_lcp": (0, 1),
        "transfer.alignment.score_points": (10, 20_000),
        "transfer.alignment.icp_points": (10, 20_000),
        "transfer.alignment.icp_iterations": (1, 1000),
        "transfer.alignment.refine_top": (1, 100),
        "transfer.alignment.polish_points": (0, 20_000),
        "transfer.alignment.polish_iterations": (0, 10_000),
        "transfer.alignment.s4pcs_samples": (10, 10_000),
        "transfer.alignment.s4pcs_max_bases": (1, 1000),
        "transfer.alignment.s4pcs_max_time": (0, 3600),
    }
)

#: ``cluster_segments`` keywords a category may set (the data and seed come from the job).
_CLUSTERING_KEYS = frozenset(inspect.signature(cluster_segments).parameters) - {
    "X",
    "mesh_index",
    "seed",
}
_CLUSTERING_DEFAULTS = {
    name: p.default
    for name, p in inspect.signature(cluster_segments).parameters.items()
    if p.default is not inspect.Parameter.empty
}
#: ``params["transfer"]`` keys.
_TRANSFER_KEYS = frozenset(
    {
        "contacts",
        "repair",
        "repair_radius",
        "repair_angle",
        "n_points",
        "alignment",
        "fallback",
        "closure",
        "max_offset",
        "on_segment",
        "alignment_pairs",
        "representatives",
        "compose_min_lcp",
    }
)


@dataclass(frozen=True)
class CategoryParams:
    """A category's parameters, parsed and checked (:func:`category_params`).

    Attributes
    ----------
    seed : int
        ``params["seed"]`` (default 0): every random step of the jobs derives its seed
        from it and from row ids (:func:`seeded`), so a re-run gives the same values.
    physical_size, scale, units : float, float, str or None
        Metres of every mesh's longest oriented extent, metres per file unit, or the
        files' unit (``"mm"``, ``"cm"``, ``"m"``, ``"in"``); at most one is set
        (:func:`segxferd.store.repo.mesh_scale`); all None: the files are in metres.
    segmentation : SegmentationParams
        ``params["segmentation"]``.
    clustering : Mapping
        Keyword arguments of :func:`segxfer.clustering.cluster_segments` (read-only).
    gripper : GripperSpec
        ``params["gripper"]`` (:meth:`GripperSpec.from_dict`).
    robustness : RobustnessParams
        ``params["robustness"]``.
    transfer : Mapping
        Keyword arguments of :class:`segxfer.transfer.GraspTransferer` besides the
        meshes, gripper and seed (read-only): ``contacts`` (default ``"jaws"``),
        ``repair`` (default 64 with ``"jaws"``, 0 with ``"segment"``), optional
        ``n_points``, ``repair_radius``, ``repair_angle``, ``params`` (an
        :class:`~segxfer.alignment.AlignmentParams` from ``transfer.alignment``),
        ``closure`` (with ``transfer.closure`` true, the default with jaws: a
        transferred grasp must be in force closure at the robustness model's mean
        friction), ``max_offset`` (its contacts at most that many source widths
        from the mapped ones), ``on_segment`` (``"one"`` by default: at least one
        contact on the target segment; ``"as_source"``: both when the source
        grasp's two are on its segment), and which segment pairs are registered:
        ``alignment_pairs`` (``"representatives"`` by default: each segment to
        ``representatives`` medoids of its cluster, default 3, every other pair's map
        composed through them and registered directly when it scores an LCP below
        ``compose_min_lcp``, default 0.3; ``"all"``: every pair, the paper's;
        :mod:`segxfer.representatives`).
    fallback : {"nearest", "full", None}
        ``transfer.fallback`` (default ``"nearest"``, as the experiment): onto every
        mesh an original grasp's cluster gave no working grasp, first the transfer
        onto that mesh's segment nearest in D2, then the whole mesh; ``"full"`` the
        whole mesh only; ``null`` the paper's segment method alone.
    replan : ReplanParams
        ``params["replan"]``.
    sampler : SamplerParams
        ``params["sampler"]``.
    """

    seed: int = 0
    physical_size: float | None = None
    scale: float | None = None
    units: str | None = None
    segmentation: SegmentationParams = field(default_factory=SegmentationParams)
    clustering: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    gripper: GripperSpec = field(default_factory=GripperSpec)
    robustness: RobustnessParams = field(default_factory=RobustnessParams)
    transfer: Mapping[str, Any] = field(
        default_factory=lambda: MappingProxyType({**DEFAULT_TRANSFER, "closure": 0.5})
    )
    fallback: str | None = DEFAULT_FALLBACK
    replan: ReplanParams = field(default_factory=ReplanParams)
    sampler: SamplerParams = field(default_factory=SamplerParams)

    @property
    def contacts(self) -> str:
        """The transfer's contact rule, ``"jaws"`` or ``"segment"``."""
        return str(self.transfer["contacts"])

    @property
    def alignment_pairs(self) -> str:
        """Which segment pairs are registered, ``"representatives"`` (the transferer's
        default) or ``"all"`` (``transfer.alignment_pairs``)."""
        return str(self.transfer.get("alignment_pairs", "representatives"))

    @property
    def representatives(self) -> int:
        """Representatives per cluster (``transfer.representatives``)."""
        return int(self.transfer.get("representatives", DEFAULT_REPRESENTATIVES))

    def transferer(
        self, meshes: Mapping[Any, Any], max_cached_meshes: int | None = None
    ) -> GraspTransferer:
        """A :class:`~segxfer.transfer.GraspTransferer` over ``meshes`` (id →
        :class:`~segxfer.transfer.TransferMesh`) with these parameters;
        ``max_cached_meshes`` bounds its heavy per-mesh caches (memory only, the
        results are the same: :class:`~segxfer.transfer.GraspTransferer`)."""
        return GraspTransferer(
            dict(meshes),
            gripper=self.gripper,
            seed=self.seed,
            max_cached_meshes=max_cached_meshes,
            **self.transfer,
        )


def seeded(seed: int, *parts: int) -> np.random.Generator:
    """A generator seeded by a category ``seed`` and integer ``parts`` (a step's tag,
    row ids): one independent stream per (step, rows), the same on every re-run."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), *(int(p) for p in parts)]))


# --------------------------------------------------------------------------- parsing


def _section(params: Mapping[str, Any], name: str) -> dict[str, Any]:
    value = params.get(name)
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise CategoryParamsError(name, f"must be an object, got {type(value).__name__}")
    return dict(value)


#: Largest magnitude of a numeric parameter :data:`BOUNDS` does not list (lengths in
#: metres, angles, noise and tolerances are all far below it).
MAX_MAGNITUDE = 1e6


def _check_numbers(prefix: str, values: Mapping[str, Any]) -> None:
    """Finite numbers, within :data:`BOUNDS` where a bound is set and within
    ``±MAX_MAGNITUDE`` otherwise."""
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            continue  # a nested section: checked on its own
        if isinstance(value, bool) or not isinstance(value, Real):
            continue  # not a number: the parameter object's constructor checks the type
        if not math.isfinite(value):
            raise CategoryParamsError(name, f"must be a finite number, got {value!r}")
        if name in BOUNDS:
            low, high = BOUNDS[name]
            if not low <= value <= high:
                raise CategoryParamsError(name, f"must be in [{low:g}, {high:g}], got {value!r}")
        elif abs(value) > MAX_MAGNITUDE:
            raise CategoryParamsError(name, f"must be within +-{MAX_MAGNITUDE:g}, got {value!r}")


def _known(name: str, values: Mapping[str, Any], known: frozenset[str] | set[str]) -> None:
    """Refuse a key not in ``known`` (``name`` the section, ``""`` the top level)."""
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise CategoryParamsError(
            f"{name}.{unknown[0]}" if name else unknown[0],
            f"unknown key (known: {', '.join(sorted(known))})",
        )


def _check_types(prefix: str, values: Mapping[str, Any], defaults: Mapping[str, Any]) -> None:
    """A value whose default is a number must be a number, a bool a bool, a string a
    string: the library's own check may meet a wrong type first as a ``TypeError``
    whose text is Python's, not the field's."""
    for key, value in values.items():
        default = defaults.get(key)
        if default is None or value is None:
            continue
        name = f"{prefix}{key}"
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise CategoryParamsError(name, f"must be true or false, got {value!r}")
        elif isinstance(default, Real):
            if isinstance(value, bool) or not isinstance(value, Real):
                raise CategoryParamsError(name, f"must be a number, got {value!r}")
        elif isinstance(default, str) and not isinstance(value, str):
            raise CategoryParamsError(name, f"must be a string, got {value!r}")


def _field_defaults(cls: type) -> dict[str, Any]:
    return {
        f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING
    }


def _dataclass_params(name: str, cls: type, values: Mapping[str, Any]) -> Any:
    _known(name, values, {f.name for f in dataclasses.fields(cls)})
    _check_types(f"{name}.", values, _field_defaults(cls))
    _check_numbers(f"{name}.", values)
    try:
        return cls(**values)
    except (ParameterError, ValueError) as exc:
        raise CategoryParamsError(name, str(exc)) from None
    except TypeError:
        raise CategoryParamsError(name, "a value of the wrong type") from None


def _integer(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < low:
        raise CategoryParamsError(name, f"must be an integer >= {low}, got {value!r}")
    return int(value)


def size_params(params: Mapping[str, Any] | None) -> MeshSize:
    """The :class:`~segxfer.scale.MeshSize` of a category's (or an upload's)
    ``physical_size``, ``scale`` and ``units``, checked: at most one of them, sizes
    positive, finite and within :data:`BOUNDS`, ``units`` one of ``mm``, ``cm``, ``m``,
    ``in``; :class:`CategoryParamsError` naming the field otherwise. What storing a mesh
    needs, without the rest."""
    params = dict(params or {})
    given = [n for n in ("physical_size", "scale", "units") if params.get(n) is not None]
    if len(given) > 1:
        raise CategoryParamsError(
            given[1], f"give one of physical_size, scale and units, not {' and '.join(given)}"
        )
    for name in ("physical_size", "scale"):
        value = params.get(name)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, Real) or not value > 0:
            raise CategoryParamsError(name, f"must be a positive number of metres, got {value!r}")
        _check_numbers("", {name: value})
    units = params.get("units")
    if units is not None and (not isinstance(units, str) or units not in UNITS):
        raise CategoryParamsError("units", f"must be one of {', '.join(UNITS)}, got {units!r}")
    return MeshSize(
        physical_size=_float_or_none(params.get("physical_size")),
        scale=_float_or_none(params.get("scale")),
        units=units,
    )


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


def _transfer(
    raw: Mapping[str, Any], gripper: GripperSpec, robustness: RobustnessParams, seed: int
) -> tuple[dict[str, Any], str | None]:
    """``transfer`` keyword arguments of the transferer, and the fallback."""
    _known("transfer", raw, _TRANSFER_KEYS)
    _check_numbers("transfer.", raw)
    transfer: dict[str, Any] = {"contacts": raw.get("contacts", DEFAULT_TRANSFER["contacts"])}
    jaws = transfer["contacts"] == "jaws"
    transfer["repair"] = raw.get("repair", DEFAULT_TRANSFER["repair"] if jaws else 0)
    for key in ("repair_radius", "repair_angle", "n_points", "representatives", "compose_min_lcp"):
        if key in raw:
            transfer[key] = raw[key]
    if "n_points" in transfer:
        _integer("transfer.n_points", transfer["n_points"], 10)
    if "representatives" in transfer:
        _integer("transfer.representatives", transfer["representatives"], 1)
    if "compose_min_lcp" in transfer:
        value = transfer["compose_min_lcp"]
        if isinstance(value, bool) or not isinstance(value, Real):
            raise CategoryParamsError(
                "transfer.compose_min_lcp", f"must be a number in [0, 1], got {value!r}"
            )
        transfer["compose_min_lcp"] = float(value)
    # Named choices; unset, the transferer's defaults ("one", "representatives").
    for key, allowed in (("on_segment", ON_SEGMENT_RULES), ("alignment_pairs", ALIGNMENT_PAIRS)):
        if key in raw:
            if raw[key] not in allowed:
                raise CategoryParamsError(
                    f"transfer.{key}", f"must be one of {list(allowed)}, got {raw[key]!r}"
                )
            transfer[key] = raw[key]
    for key in ("repair_radius", "repair_angle"):
        value = transfer.get(key, 0.0)
        if isinstance(value, bool) or not isinstance(value, Real):
            raise CategoryParamsError(f"transfer.{key}", f"must be a finite number, got {value!r}")
    if "alignment" in raw:
        if not isinstance(raw["alignment"], Mapping):
            raise CategoryParamsError("transfer.alignment", "must be an object")
        transfer["params"] = _dataclass_params(
            "transfer.alignment", AlignmentParams, raw["alignment"]
        )
    closure = raw.get("closure", DEFAULT_CLOSURE if jaws else False)
    if not isinstance(closure, bool):
        raise CategoryParamsError("transfer.closure", f"must be true or false, got {closure!r}")
    if closure:
        transfer["closure"] = robustness.friction_mean
    max_offset = raw.get("max_offset", DEFAULT_MAX_OFFSET if jaws else None)
    if max_offset is not None:
        if isinstance(max_offset, bool) or not isinstance(max_offset, Real) or not max_offset > 0:
            raise CategoryParamsError(
                "transfer.max_offset", f"must be a positive number or null, got {max_offset!r}"
            )
        transfer["max_offset"] = float(max_offset)
    fallback = raw.get("fallback", DEFAULT_FALLBACK)
    if fallback not in FALLBACKS:
        raise CategoryParamsError(
            "transfer.fallback", f"must be one of {list(FALLBACKS)} (null: none), got {fallback!r}"
        )
    try:  # the transferer's own checks (contact rule, repair needs jaws, ranges)
        GraspTransferer({}, gripper=gripper, seed=seed, **transfer)
    except ParameterError as exc:
        raise CategoryParamsError("transfer", str(exc)) from None
    except TypeError:
        raise CategoryParamsError("transfer", "a value of the wrong type") from None
    return transfer, fallback


def category_params(params: Mapping[str, Any] | None) -> CategoryParams:
    """Parse a category's parameters (``Category.params``); defaults for what is missing.

    Raises
    ------
    CategoryParamsError
        An unknown key, a value of the wrong type, non-finite, out of :data:`BOUNDS`
        or refused by the library; the field is named (``params.robustness.n_samples: …``).
    """
    params = dict(params or {})
    _known("", params, set(KNOWN_PARAMS))
    try:
        seed = check_int_seed(params.get("seed", 0))
    except ParameterError as exc:
        raise CategoryParamsError("seed", str(exc)) from None
    _check_numbers("", {"seed": seed})
    size = size_params(params)
    segmentation = _dataclass_params(
        "segmentation", SegmentationParams, _section(params, "segmentation")
    )
    clustering = _section(params, "clustering")
    _known("clustering", clustering, _CLUSTERING_KEYS)
    _check_types("clustering.", clustering, _CLUSTERING_DEFAULTS)
    _check_numbers("clustering.", clustering)
    for key, allowed in (("covariance_type", COVARIANCE_TYPES), ("transform", TRANSFORMS)):
        if key in clustering and clustering[key] not in allowed:
            raise CategoryParamsError(
                f"clustering.{key}", f"must be one of {', '.join(allowed)}, got {clustering[key]!r}"
            )
    gripper_values = _section(params, "gripper")
    _check_numbers("gripper.", gripper_values)
    try:
        gripper = GripperSpec.from_dict(gripper_values)
    except ParameterError as exc:
        raise CategoryParamsError("gripper", str(exc)) from None
    except TypeError:
        raise CategoryParamsError("gripper", "a value of the wrong type") from None
    robustness = _dataclass_params("robustness", RobustnessParams, _section(params, "robustness"))
    replan = _dataclass_params("replan", ReplanParams, _section(params, "replan"))
    sampler = _dataclass_params("sampler", SamplerParams, _section(params, "sampler"))
    transfer, fallback = _transfer(_section(params, "transfer"), gripper, robustness, seed)
    return CategoryParams(
        seed=seed,
        physical_size=size.physical_size,
        scale=size.scale,
        units=size.units,
        segmentation=segmentation,
        clustering=MappingProxyType(clustering),
        gripper=gripper,
        robustness=robustness,
        transfer=MappingProxyType(transfer),
        fallback=fallback,
        replan=replan,
        sampler=sampler,
    )


def params_of(category: Category) -> CategoryParams:
    """The parsed parameters of a stored category (:func:`category_params`); a
    :class:`CategoryParamsError` also names the category."""
    try:
        return category_params(category.params)
    except CategoryParamsError as exc:
        raise CategoryParamsError(exc.field, f"{exc.reason} (category {category.id})") from None


def validate_category_params(params: Mapping[str, Any]) -> None:
    """Raise :class:`CategoryParamsError` for parameters the jobs would refuse (the
    API's check at ``POST /v1/categories``)."""
    category_params(params)


def segmentation_used(
    stored: Mapping[str, Any] | None, params: CategoryParams
) -> tuple[SegmentationParams, int]:
    """The segmentation parameters and seed a category's meshes were segmented with:
    those recorded in a stored segmentation's ``params`` (``stored``), else the
    category's (a later mesh is segmented as the others were, even after the
    library's defaults changed).

    Raises
    ------
    CategoryParamsError
        The stored values are refused by the library (``params.segmentation``).
    """
    stored = dict(stored or {})
    if "segmentation" not in stored:
        return params.segmentation, int(stored.get("seed", params.seed))
    values = stored["segmentation"] or {}
    try:
        return SegmentationParams(**dict(values)), int(stored.get("seed", params.seed))
    except (ParameterError, TypeError, ValueError) as exc:
        raise CategoryParamsError("segmentation", f"as stored: {exc}") from None


def params_json_schema() -> dict[str, Any]:
    """The JSON Schema of a category's ``params`` that the OpenAPI document states: the
    top-level keys (no others), their types and :data:`BOUNDS`, at most one of
    ``physical_size``/``scale``/``units``. A section (``segmentation``, ``transfer``, ...)
    is an object whose keys and ranges :func:`category_params` checks (422 naming the
    field); the document does not list them."""
    sizes = ("physical_size", "scale", "units")
    section = {"type": "object", "description": "checked by the service (422 naming the field)"}
    props: dict[str, Any] = {
        "seed": {"type": "integer", "minimum": BOUNDS["seed"][0], "maximum": BOUNDS["seed"][1]},
        "units": {"type": "string", "enum": list(UNITS)},
    }
    for name in ("physical_size", "scale"):
        low, high = BOUNDS[name]
        props[name] = {"type": "number", "minimum": low, "maximum": high}
    for name in KNOWN_PARAMS:
        props.setdefault(name, dict(section))
    pairs = [[a, b] for i, a in enumerate(sizes) for b in sizes[i + 1 :]]
    return {
        "type": "object",
        "properties": props,
        "additionalProperties": False,
        "not": {"anyOf": [{"required": pair} for pair in pairs]},
    }
