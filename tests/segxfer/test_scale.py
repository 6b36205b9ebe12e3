"""Physical scaling: the longest oriented extent becomes the requested size."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from segxfer.errors import ParameterError
from segxfer.scale import oriented_extents, physical_scale


def test_rotated_box_gets_its_longest_extent():
    box = trimesh.creation.box((2.0, 0.5, 1.0))
    v = box.vertices @ Rotation.from_rotvec([0.3, 0.7, -0.2]).as_matrix().T + 5.0
    np.testing.assert_allclose(oriented_extents(v), [2.0, 1.0, 0.5], atol=1e-6)
    scaled, factor = physical_scale(v, 0.15)
    assert factor == pytest.approx(0.075)
    np.testing.assert_allclose(oriented_extents(scaled), [0.15, 0.075, 0.0375], atol=1e-7)
    np.testing.assert_allclose(0.5 * (scaled.min(0) + scaled.max(0)), 0.0, atol=1e-12)


def test_bad_input():
    with pytest.raises(ParameterError, match="longest"):
        physical_scale(np.eye(4, 3), 0.0)
    with pytest.raises(ParameterError, match="finite"):
        oriented_extents(np.full((5, 3), np.nan))
