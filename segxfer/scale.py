"""Physical scale of a mesh for grasp experiments.

Benchmark meshes (PSB) are in arbitrary units; a parallel-jaw gripper is not. The
paper's experiment puts every object at a graspable size first: here the longest
extent of its minimum-volume oriented bounding box becomes ``longest`` metres
(0.15 m by default), so that a 0.085 m gripper meets handles, rims and jaws, not
whole bodies, as a person's hand would.
"""

from __future__ import annotations

import numpy as np
import trimesh

from segxfer.errors import ParameterError

__all__ = ["DEFAULT_LONGEST_EXTENT", "oriented_extents", "physical_scale"]

#: Default longest oriented-bounding-box extent, metres.
DEFAULT_LONGEST_EXTENT = 0.15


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
