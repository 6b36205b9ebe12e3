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


def test_mesh_size_gives_metres_per_file_unit():
    from segxfer.scale import UNITS, MeshSize

    box = trimesh.creation.box((200.0, 50.0, 10.0)).vertices  # a 20 cm box in millimetres
    assert MeshSize().factor(box) == 1.0 and MeshSize().label == "m"
    assert MeshSize().source is None
    mm = MeshSize(units="mm")
    assert (mm.factor(box), mm.label, mm.source) == (0.001, "mm", "units")
    assert UNITS["in"] == 0.0254 and MeshSize(units="in").factor(box) == 0.0254
    assert MeshSize(scale=0.01).factor(box) == 0.01 and MeshSize(scale=0.01).label == "scale"
    fitted = MeshSize(physical_size=0.15)
    assert fitted.factor(box) == pytest.approx(0.15 / 200.0)
    assert fitted.label == "physical_size"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"units": "ft"}, "units must be one of mm, cm, m, in"),
        ({"scale": 0.0}, "scale must be a positive"),
        ({"physical_size": float("inf")}, "physical_size must be a positive"),
        ({"scale": True}, "scale must be a positive"),
        ({"scale": 1.0, "units": "mm"}, "^units: give one of physical_size, scale and units"),
    ],
)
def test_mesh_size_refuses_bad_settings(kwargs, match):
    from segxfer.scale import MeshSize

    with pytest.raises(ParameterError, match=match):
        MeshSize(**kwargs)


def test_size_warning_flags_implausible_objects():
    from segxfer.scale import MeshSize, longest_side, size_warning

    box = trimesh.creation.box((1.66, 0.5, 0.3)).vertices + 7.0
    assert longest_side(box) == pytest.approx(1.66)
    assert size_warning(0.12, "scale 1") is None
    assert size_warning(1.0, "scale 1") is None and size_warning(0.01, "scale 1") is None
    big = size_warning(1.66, MeshSize().describe(1.0))
    assert big == (
        "longest side 1.66 m (scale 1: the file taken as metres), over 1 m: "
        "if the file is not in metres, set physical_size, scale or units"
    )
    small = size_warning(0.004, MeshSize(units="mm").describe(0.001))
    assert "0.004 m (scale 0.001: units 'mm'), under 1 cm" in small
