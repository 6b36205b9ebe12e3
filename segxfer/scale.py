"""Physical scale of a mesh for grasp experiments.

Benchmark meshes (PSB) are in arbitrary units; a parallel-jaw gripper is not. The
paper's experiment puts every object at a graspable size first: here the longest
extent of its minimum-volume oriented bounding box becomes ``longest`` metres
(0.15 m by default), so that a 0.085 m gripper meets handles, rims and jaws, not
whole bodies, as a person's hand would.

A mesh file's coordinates have no unit. :class:`MeshSize` is how they become metres,
the one rule of the library's command line and of the service: at most one of
``physical_size`` (the longest oriented extent becomes that many metres), ``scale``
(metres per file unit) or ``units`` (``"mm"``, ``"cm"``, ``"m"``, ``"in"``); none
takes the file as metres. :func:`size_warning` flags a scaled object whose longest
bounding-box side (:func:`longest_side`) is over :data:`MAX_PLAUSIBLE_EXTENT` or under
:data:`MIN_PLAUSIBLE_EXTENT`, the sign of a file in other units than declared.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Real
from types import MappingProxyType

import numpy as np
import trimesh

from segxfer.errors import ParameterError

__all__ = [
    "DEFAULT_LONGEST_EXTENT",
    "MAX_PLAUSIBLE_EXTENT",
    "MIN_PLAUSIBLE_EXTENT",
    "UNITS",
    "MeshSize",
    "longest_side",
    "oriented_extents",
    "physical_scale",
    "size_warning",
]

#: Default longest oriented-bounding-box extent, metres.
DEFAULT_LONGEST_EXTENT = 0.15

#: Metres per file unit of each ``units`` name.
UNITS: Mapping[str, float] = MappingProxyType({"mm": 0.001, "cm": 0.01, "m": 1.0, "in": 0.0254})

#: A scaled longest extent above this many metres gets a warning (:func:`size_warning`) …
MAX_PLAUSIBLE_EXTENT = 1.0
#: … and below this many.
MIN_PLAUSIBLE_EXTENT = 0.01


def oriented_extents(vertices: np.ndarray) -> np.ndarray:
    """(3,) float64 extents of the minimum-volume oriented bounding box of ``vertices (n, 3)``, sorted descending."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if (
        vertices.ndim != 2
        or vertices.shape[1] != 3
        or len(vertices) < 4
        or not np.isfinite(vertices).all()
    ):
        raise ParameterError(
            f"vertices must be a finite (n >= 4, 3) array, got shape {vertices.shape}"
        )
    _, extents = trimesh.bounds.oriented_bounds(vertices)
    return np.sort(np.asarray(extents, dtype=np.float64))[::-1]


def physical_scale(
    vertices: np.ndarray, longest: float = DEFAULT_LONGEST_EXTENT
) -> tuple[np.ndarray, float]:
    """Scale ``vertices (n, 3) float64`` about their bounding-box centre so the longest
    oriented-bounding-box extent is ``longest`` (metres).

    Returns
    -------
    scaled : (n, 3) float64
        Centred on the bounding-box centre (the origin).
    factor : float
        The scale applied (``scaled = (vertices - centre) * factor``).
    """
    if not (isinstance(longest, (int, float)) and np.isfinite(longest) and longest > 0):
        raise ParameterError(f"longest must be a positive number of metres, got {longest!r}")
    vertices = np.asarray(vertices, dtype=np.float64)
    extent = float(oriented_extents(vertices)[0])
    if extent <= 0:
        raise ParameterError("vertices span no volume or length: cannot be scaled")
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    factor = longest / extent
    return (vertices - centre) * factor, factor


def _positive(name: str, value: object) -> float:
    real = not isinstance(value, bool) and isinstance(value, Real)
    if not (real and math.isfinite(value) and value > 0):
        raise ParameterError(f"{name} must be a positive number of metres, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class MeshSize:
    """How a mesh file's coordinates become metres: at most one of three settings.

    Parameters
    ----------
    physical_size : float, optional
        Metres of the longest extent of each mesh's oriented bounding box (the mesh is
        scaled to it, whatever its file's units).
    scale : float, optional
        Metres per file unit.
    units : {"mm", "cm", "m", "in"}, optional
        The file's unit (:data:`UNITS`).

    None of them: the file is taken as metres (scale 1).

    Raises
    ------
    ParameterError
        Naming the field: more than one given, a size that is not a positive finite
        number, or an unknown unit.
    """

    physical_size: float | None = None
    scale: float | None = None
    units: str | None = None

    def __post_init__(self) -> None:
        given = [n for n in ("physical_size", "scale", "units") if getattr(self, n) is not None]
        if len(given) > 1:
            raise ParameterError(
                f"{given[1]}: give one of physical_size, scale and units, not {' and '.join(given)}"
            )
        for name in ("physical_size", "scale"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if self.units is not None and self.units not in UNITS:
            raise ParameterError(f"units must be one of {', '.join(UNITS)}, got {self.units!r}")

    @property
    def source(self) -> str | None:
        """``"physical_size"``, ``"scale"``, ``"units"`` or None (files taken as metres)."""
        for name in ("physical_size", "scale", "units"):
            if getattr(self, name) is not None:
                return name
        return None

    @property
    def label(self) -> str:
        """What the file's coordinates are, in a word: the declared unit, ``"m"`` when
        nothing is declared, else ``"scale"`` or ``"physical_size"``."""
        if self.units is not None:
            return self.units
        return self.source or "m"

    @property
    def fixed_factor(self) -> float | None:
        """Metres per file unit when it does not depend on the mesh (``scale``, ``units``
        or nothing set); None with ``physical_size``."""
        if self.physical_size is not None:
            return None
        if self.units is not None:
            return UNITS[self.units]
        return 1.0 if self.scale is None else self.scale

    def factor(self, vertices: np.ndarray) -> float:
        """Metres per file unit for a mesh with ``vertices (n, 3) float64`` (file units;
        read only with ``physical_size``)."""
        fixed = self.fixed_factor
        if fixed is not None:
            return fixed
        extent = float(oriented_extents(vertices)[0])
        if extent <= 0:
            raise ParameterError("vertices span no length: cannot be scaled")
        return self.physical_size / extent

    def describe(self, factor: float) -> str:
        """``factor`` (metres per file unit) and where it came from, for messages."""
        if self.units is not None:
            return f"scale {factor:g}: units {self.units!r}"
        if self.physical_size is not None:
            return f"scale {factor:.6g}: physical_size {self.physical_size:g} m"
        if self.scale is not None:
            return f"scale {factor:g}"
        return f"scale {factor:g}: the file taken as metres"


def longest_side(vertices: np.ndarray) -> float:
    """The longest side of the axis-aligned bounding box of ``vertices (n, 3) float64``:
    what :func:`size_warning` judges (cheap enough for a request, unlike the oriented
    box; within a factor sqrt(3) of the oriented box's longest extent)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    return float(np.ptp(v, axis=0).max()) if len(v) else 0.0


def size_warning(longest: float, describe: str) -> str | None:
    """A warning when a mesh's scaled longest bounding-box side ``longest`` (metres,
    :func:`longest_side`) is above :data:`MAX_PLAUSIBLE_EXTENT` or below
    :data:`MIN_PLAUSIBLE_EXTENT`, else None.

    ``describe`` says where the scale came from (:meth:`MeshSize.describe`).
    """
    if MIN_PLAUSIBLE_EXTENT <= longest <= MAX_PLAUSIBLE_EXTENT:
        return None
    side = (
        f"over {MAX_PLAUSIBLE_EXTENT:g} m"
        if longest > MAX_PLAUSIBLE_EXTENT
        else f"under {MIN_PLAUSIBLE_EXTENT * 100:g} cm"
    )
    return (
        f"longest side {longest:.3g} m ({describe}), {side}: "
        "if the file is not in metres, set physical_size, scale or units"
    )
