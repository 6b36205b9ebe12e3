"""Tests for the procedural synthetic categories (segxfer.datasets.synthetic)."""

from __future__ import annotations

import functools
import hashlib
import platform

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.datasets.synthetic import (
    CATEGORIES,
    PARAMETER_RANGES,
    PART_TYPES,
    SyntheticMesh,
    make_category,
    make_mesh,
)
from segxfer.errors import ParameterError

KINDS = ("mug", "pliers", "table")
SEEDS = (0, 1, 2)
EXPECTED_PART_TYPES = {
    "mug": ("body", "handle"),
    "pliers": ("jaw", "jaw", "handle", "handle", "hinge"),
    "table": ("top", "leg", "leg", "leg", "leg"),
}


@functools.cache
def cached(kind: str, seed: int, target_faces: int = 3000) -> SyntheticMesh:
    return make_mesh(kind, seed, target_faces=target_faces)


def min_angles_deg(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = vertices[faces]
    out = np.full(len(faces), 180.0)
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", e1, e2) / (
            np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        )
        out = np.minimum(out, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return out


def assert_valid(mesh: SyntheticMesh, kind: str) -> None:
    """Every structural promise of a generated mesh."""
    v, f, labels = mesh.vertices, mesh.faces, mesh.labels
    assert v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3
    assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3
    assert labels.dtype == np.int64 and labels.shape == (len(f),)
    assert np.isfinite(v).all()
    assert f.min() == 0 and f.max() == len(v) - 1  # no unreferenced vertices
    assert mesh.part_types == EXPECTED_PART_TYPES[kind] == PART_TYPES[kind]
    assert all(isinstance(value, float) for value in mesh.params.values())
    assert set(mesh.params) == set(PARAMETER_RANGES[kind])

    tm = mesh.to_trimesh()
    assert len(tm.faces) == len(f)
    assert tm.is_watertight
    assert tm.is_winding_consistent
    assert tm.volume > 0
    components = trimesh.graph.connected_components(tm.face_adjacency, nodes=np.arange(len(f)))
    assert len(components) == 1
    assert (tm.area_faces > 0).all()
    assert min_angles_deg(v, f).min() > 1.0  # no degenerate or needle faces

    # labels: every face labelled 0..P-1, every part present and edge-connected
    n_parts = len(mesh.part_types)
    assert labels.min() == 0 and labels.max() == n_parts - 1
    assert set(np.unique(labels)) == set(range(n_parts))
    adjacency = tm.face_adjacency
    same = labels[adjacency[:, 0]] == labels[adjacency[:, 1]]
    for part in range(n_parts):
        members = np.flatnonzero(labels == part)
        pairs = adjacency[same & (labels[adjacency[:, 0]] == part)]
        parts = trimesh.graph.connected_components(pairs, nodes=members)
        assert len(parts) == 1, f"{mesh.name}: part {part} has {len(parts)} pieces"


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", KINDS)
def test_meshes_are_valid(kind: str, seed: int) -> None:
    mesh = cached(kind, seed)
    assert mesh.name == f"{kind}_{seed:03d}"
    assert_valid(mesh, kind)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", KINDS)
def test_face_count_near_target(kind: str, seed: int) -> None:
    assert 0.5 * 3000 <= len(cached(kind, seed).faces) <= 1.5 * 3000


@pytest.mark.parametrize("kind", KINDS)
def test_target_faces_scales_the_mesh(kind: str) -> None:
    small = make_mesh(kind, 5, target_faces=1500)
    large = make_mesh(kind, 5, target_faces=6000)
    assert_valid(small, kind)
    assert_valid(large, kind)
    assert len(small.faces) < len(large.faces)
    assert 0.5 * 6000 <= len(large.faces) <= 1.5 * 6000
    assert small.params == large.params  # only the resolution changes


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", KINDS)
def test_triangles_are_well_shaped(kind: str, seed: int) -> None:
    angles = min_angles_deg(cached(kind, seed).vertices, cached(kind, seed).faces)
    assert angles.min() > 3.0
    assert np.percentile(angles, 1) > 12.0
    assert np.median(angles) > 35.0


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("kind", KINDS)
def test_part_junctions_are_concave_creases(kind: str, seed: int) -> None:
    mesh = cached(kind, seed)
    tm = mesh.to_trimesh()
    adjacency = tm.face_adjacency
    boundary = mesh.labels[adjacency[:, 0]] != mesh.labels[adjacency[:, 1]]
    assert boundary.any()
    concave = ~tm.face_adjacency_convex[boundary]
    angles = np.degrees(tm.face_adjacency_angles[boundary])
    assert concave.mean() > 0.95
    assert np.median(angles) > 45.0


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_gives_identical_arrays(kind: str) -> None:
    a = make_mesh(kind, 7)
    b = make_mesh(kind, np.random.default_rng(7), name=f"{kind}_007")
    assert a.name == b.name
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.labels, b.labels)
    assert a.params == b.params
    assert a.part_types == b.part_types


@pytest.mark.parametrize("kind", KINDS)
def test_different_seeds_vary(kind: str) -> None:
    meshes = [cached(kind, seed) for seed in SEEDS]
    extents = [np.ptp(m.vertices, axis=0) for m in meshes]
    for i in range(len(meshes)):
        for j in range(i + 1, len(meshes)):
            assert meshes[i].params != meshes[j].params
            assert not np.allclose(extents[i], extents[j], rtol=1e-3)
            for key in PARAMETER_RANGES[kind]:
                assert meshes[i].params[key] != meshes[j].params[key]


@pytest.mark.parametrize("kind", KINDS)
def test_params_are_in_range_and_rebuild_the_mesh(kind: str) -> None:
    mesh = cached(kind, 1)
    for key, (lo, hi) in PARAMETER_RANGES[kind].items():
        assert lo <= mesh.params[key] <= hi
    rebuilt = make_mesh(kind, 999, **mesh.params)
    assert np.array_equal(rebuilt.vertices, mesh.vertices)
    assert np.array_equal(rebuilt.faces, mesh.faces)
    assert np.array_equal(rebuilt.labels, mesh.labels)


def test_make_category_is_seeded_and_named() -> None:
    first = make_category("pliers", 3, seed=4, target_faces=1500)
    again = make_category("pliers", 3, seed=4, target_faces=1500)
    shorter = make_category("pliers", 2, seed=4, target_faces=1500)
    other = make_category("pliers", 2, seed=5, target_faces=1500)
    assert [m.name for m in first] == ["pliers_000", "pliers_001", "pliers_002"]
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(a.vertices, b.vertices)
        assert np.array_equal(a.faces, b.faces)
        assert np.array_equal(a.labels, b.labels)
    for a, b in zip(first[:2], shorter, strict=True):  # mesh i does not depend on n
        assert np.array_equal(a.vertices, b.vertices)
    assert first[0].params != first[1].params
    assert first[0].params != other[0].params
    for mesh in first:
        assert_valid(mesh, "pliers")
    assert make_category("mug", 0) == []


def test_override_changes_only_that_parameter() -> None:
    base = cached("pliers", 0)
    narrow = make_mesh("pliers", 0, opening_deg=5.0)
    wide = make_mesh("pliers", 0, opening_deg=40.0)
    assert narrow.params["opening_deg"] == 5.0
    assert wide.params["opening_deg"] == 40.0
    for key, value in base.params.items():
        if key != "opening_deg":
            assert narrow.params[key] == value == wide.params[key]
    assert_valid(narrow, "pliers")
    assert_valid(wide, "pliers")

    def jaw_direction_deg(mesh: SyntheticMesh, label: int) -> float:
        c = mesh.vertices[mesh.faces[mesh.labels == label]].mean(axis=(0, 1))
        return float(np.degrees(np.arctan2(c[1], c[0])))

    def opening(mesh: SyntheticMesh) -> float:
        return jaw_direction_deg(mesh, 0) - jaw_direction_deg(mesh, 1)

    assert opening(wide) > opening(narrow) + 20.0


def test_pliers_layout_matches_documentation() -> None:
    mesh = cached("pliers", 1)
    centroid = {
        part: mesh.vertices[mesh.faces[mesh.labels == part]].mean(axis=(0, 1)) for part in range(5)
    }
    assert centroid[0][0] > 0 and centroid[0][1] > 0  # upper jaw
    assert centroid[1][0] > 0 and centroid[1][1] < 0  # lower jaw
    assert centroid[2][0] < 0 and centroid[2][1] < 0  # lower handle, arm of jaw 0
    assert centroid[3][0] < 0 and centroid[3][1] > 0  # upper handle, arm of jaw 1
    assert np.linalg.norm(centroid[4][:2]) < 0.01  # hinge at the pivot
    # jaws are shorter than handles
    assert np.linalg.norm(centroid[0]) < np.linalg.norm(centroid[2])
    # the hinge stands proud of the arms
    hinge_z = np.ptp(mesh.vertices[mesh.faces[mesh.labels == 4]][..., 2])
    jaw_z = np.ptp(mesh.vertices[mesh.faces[mesh.labels == 0]][..., 2])
    assert hinge_z > 1.2 * jaw_z


def test_table_layout_matches_documentation() -> None:
    mesh = cached("table", 2)
    centroid = {
        part: mesh.vertices[mesh.faces[mesh.labels == part]].mean(axis=(0, 1)) for part in range(5)
    }
    signs = [(1, 1), (-1, 1), (-1, -1), (1, -1)]
    for leg, (sx, sy) in enumerate(signs, start=1):
        assert np.sign(centroid[leg][0]) == sx and np.sign(centroid[leg][1]) == sy
        assert centroid[leg][2] < centroid[0][2]
    assert abs(mesh.vertices[:, 2].min()) < 0.01  # feet on the floor
    assert abs(mesh.vertices[:, 2].max() - mesh.params["height"]) < 1e-9


def test_mug_is_hollow_with_handle_outside() -> None:
    mesh = cached("mug", 0)
    p = mesh.params
    r_top = p["body_radius"] * p["taper"]
    solid = (
        np.pi * p["body_height"] * (p["body_radius"] ** 2 + p["body_radius"] * r_top + r_top**2) / 3
    )
    assert mesh.to_trimesh().volume < 0.6 * solid
    handle = mesh.vertices[mesh.faces[mesh.labels == 1]].reshape(-1, 3)
    body = mesh.vertices[mesh.faces[mesh.labels == 0]].reshape(-1, 3)
    assert handle[:, 0].max() > body[:, 0].max() + 0.01  # handle sticks out along +x
    assert abs(mesh.vertices[:, 2].min()) < 1e-12
    assert abs(mesh.vertices[:, 2].max() - p["body_height"]) < 1e-9


def test_arrays_are_read_only_and_to_trimesh_copies() -> None:
    mesh = cached("mug", 1)
    with pytest.raises(ValueError):
        mesh.vertices[0, 0] = 1.0
    with pytest.raises(ValueError):
        mesh.labels[0] = 1
    tm = mesh.to_trimesh()
    tm.vertices[0] += 1.0
    assert not np.array_equal(tm.vertices[0], mesh.vertices[0])
    assert np.array_equal(tm.faces, mesh.faces)
    assert mesh.n_parts == 2


#: sha256 (first 16 hex digits) of ``make_category(kind, 3, seed=0)``: vertices rounded
#: to 1e-9 m, faces and labels, mesh after mesh. The same with manifold3d 3.1 to 4.x
#: (checked with 3.1.0, 3.5.5 and 4.0.0); 3.0 ignores the input face ids the union relies
#: on and gives other meshes. Mugs and tables were byte-identical on 3.5.5 and 4.0.0 for
#: seeds 0, 1 and 7 (20 meshes each); pliers in 54 of 60: where a bar face meets the
#: hinge wall exactly, the two majors' symbolic perturbation can cut differently (a few
#: faces apart; see _pliers_primitives). The digests also hold the last bits of libm's
#: sin/cos, so they are checked on the reference platform (Linux x86_64) only. A change
#: here changes the synthetic figures in BENCHMARKS.md.
CATEGORY_DIGESTS = {
    "mug": "4793e54d3de32144",
    "pliers": "afffa099cb0b0a7e",
    "table": "5895b70548eedac0",
}


@pytest.mark.skipif(
    (platform.system(), platform.machine()) != ("Linux", "x86_64"),
    reason="the stored digests are of Linux x86_64's libm",
)
@pytest.mark.parametrize("kind", KINDS)
def test_meshes_do_not_depend_on_the_manifold3d_version(kind: str) -> None:
    digest = hashlib.sha256()
    for mesh in make_category(kind, 3, seed=0):
        digest.update(np.round(mesh.vertices, 9).tobytes())
        digest.update(mesh.faces.tobytes())
        digest.update(mesh.labels.tobytes())
    assert digest.hexdigest()[:16] == CATEGORY_DIGESTS[kind], (
        f"{kind} meshes differ from the stored ones with manifold3d {manifold3d_version()}"
    )


def manifold3d_version() -> str:
    from importlib.metadata import version

    return version("manifold3d")


def test_categories_registry() -> None:
    assert set(CATEGORIES) == set(KINDS)
    mesh = CATEGORIES["table"](np.random.default_rng(3), target_faces=1500)
    assert mesh.name == "table"
    assert_valid(mesh, "table")


def test_unknown_kind_lists_known_kinds() -> None:
    with pytest.raises(ParameterError, match=r"mug.*pliers.*table"):
        make_mesh("teapot", 0)
    with pytest.raises(ParameterError, match="known kinds"):
        make_category("teapot", 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"handle_lenght": 0.1}, "unknown pliers parameter"),
        ({"opening_deg": 90.0}, "outside its range"),
        ({"opening_deg": "wide"}, "must be a number"),
        ({"target_faces": 10}, "target_faces"),
        ({"target_faces": 3000.5}, "target_faces"),
    ],
)
def test_bad_arguments_raise_parameter_error(kwargs: dict, match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        make_mesh("pliers", 0, **kwargs)


def test_bad_seeds_raise_parameter_error() -> None:
    with pytest.raises(ParameterError):
        make_mesh("mug", -1)
    with pytest.raises(ParameterError):
        make_mesh("mug", 1.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError):
        make_category("mug", -1)
    with pytest.raises(ParameterError):
        make_category("mug", 2, seed=-3)
    with pytest.raises(ParameterError):
        make_category("mug", 2, target_faces=0)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**32 - 1))
def test_mug_valid_for_any_seed(seed: int) -> None:
    mesh = make_mesh("mug", seed, target_faces=2000)
    assert_valid(mesh, "mug")
    assert 0.5 * 2000 <= len(mesh.faces) <= 1.5 * 2000
