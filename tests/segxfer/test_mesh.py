"""Tests of segxfer.io (the file readers) and segxfer.mesh (validation, topology) on tiny
hand-built meshes whose answers are known."""

from __future__ import annotations

import dataclasses
import io
import itertools
import logging

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from segxfer.errors import (
    MeshFormatError,
    MeshGeometryError,
    MeshTopologyError,
    ParameterError,
)
from segxfer.io import SUPPORTED_FILE_TYPES, load_mesh
from segxfer.mesh import Mesh, is_watertight, mesh_from_arrays

# ---------------------------------------------------------------------------- fixtures

TET_VERTICES = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
TET_AREA = 1.5 + np.sqrt(3) / 2

# unit cube, outward-facing triangles, two per side
BOX_VERTICES = np.array(
    list(itertools.product([0.0, 1.0], repeat=3)), dtype=np.float64
)  # vertex i = (i>>2 & 1, i>>1 & 1, i & 1)
BOX_FACES = np.array(
    [
        [0, 1, 3], [0, 3, 2],  # x = 0
        [4, 6, 7], [4, 7, 5],  # x = 1
        [0, 4, 5], [0, 5, 1],  # y = 0
        [2, 3, 7], [2, 7, 6],  # y = 1
        [0, 2, 6], [0, 6, 4],  # z = 0
        [1, 5, 7], [1, 7, 3],  # z = 1
    ],
    dtype=np.int64,
)  # fmt: skip
BOX_AREA = 6.0

SHAPES = {
    "tetrahedron": (TET_VERTICES, TET_FACES, TET_AREA),
    "box": (BOX_VERTICES, BOX_FACES, BOX_AREA),
}


def export_bytes(vertices: np.ndarray, faces: np.ndarray, file_type: str) -> bytes:
    data = trimesh.Trimesh(vertices=vertices, faces=faces, process=False).export(
        file_type=file_type
    )
    return data.encode() if isinstance(data, str) else data


def off_text(vertices, polygons) -> bytes:
    lines = ["OFF", f"{len(vertices)} {len(polygons)} 0"]
    lines += [" ".join(repr(float(x)) for x in v) for v in vertices]
    lines += [" ".join(str(int(i)) for i in [len(p), *p]) for p in polygons]
    return ("\n".join(lines) + "\n").encode()


def assert_outward(mesh: Mesh) -> None:
    centre = mesh.vertices.mean(axis=0)
    assert np.all(np.sum(mesh.face_normals * (mesh.face_centroids - centre), axis=1) > 0)


# ---------------------------------------------------------------------------- formats


@pytest.mark.parametrize("file_type", SUPPORTED_FILE_TYPES)
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_round_trip_from_path(tmp_path, shape, file_type):
    vertices, faces, area = SHAPES[shape]
    path = tmp_path / f"{shape}.{file_type}"
    path.write_bytes(export_bytes(vertices, faces, file_type))

    mesh = load_mesh(path)

    assert mesh.source == str(path)
    assert mesh.faces.shape == faces.shape and mesh.faces.dtype == np.int64
    assert mesh.vertices.shape == vertices.shape and mesh.vertices.dtype == np.float64
    assert mesh.n_input_faces == len(faces)
    np.testing.assert_array_equal(mesh.input_face_index, np.arange(len(faces)))
    assert mesh.area == pytest.approx(area)
    np.testing.assert_allclose(mesh.vertices[mesh.faces], vertices[faces])  # order kept
    assert mesh.non_manifold_edges == 0
    assert_outward(mesh)


@pytest.mark.parametrize("file_type", SUPPORTED_FILE_TYPES)
@pytest.mark.parametrize("shape", sorted(SHAPES))
def test_round_trip_from_bytes_and_file_object(shape, file_type):
    vertices, faces, area = SHAPES[shape]
    data = export_bytes(vertices, faces, file_type)

    from_bytes = load_mesh(data, file_type=f".{file_type.upper()}", name=f"mem-{shape}")
    from_file = load_mesh(io.BytesIO(data), file_type=file_type)

    for mesh in (from_bytes, from_file):
        assert len(mesh.faces) == len(faces)
        assert mesh.area == pytest.approx(area)
        np.testing.assert_allclose(mesh.vertices[mesh.faces], vertices[faces])
    assert from_bytes.source == f"mem-{shape}"
    assert from_file.source == "<bytes>"


def test_stl_vertices_are_merged_into_one_component():
    data = export_bytes(BOX_VERTICES, BOX_FACES, "stl")
    raw = trimesh.load(io.BytesIO(data), file_type="stl", process=False, force="mesh")
    assert len(raw.vertices) == 36  # STL stores every corner separately

    mesh = load_mesh(data, file_type="stl")

    assert mesh.vertices.shape == (8, 3)
    assert mesh.faces.shape == (12, 3)
    assert len(mesh.face_adjacency) == 18  # closed: every edge joins two faces


def test_path_with_explicit_type_and_no_suffix(tmp_path):
    path = tmp_path / "mesh_without_suffix"
    path.write_bytes(off_text(TET_VERTICES, TET_FACES))
    assert len(load_mesh(path, file_type="OFF").faces) == 4
    with pytest.raises(MeshFormatError, match="suffix") as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_glb_scene_of_several_geometries_is_concatenated_and_validated():
    halves = [
        trimesh.Trimesh(vertices=BOX_VERTICES, faces=BOX_FACES[:6], process=False),
        trimesh.Trimesh(vertices=BOX_VERTICES, faces=BOX_FACES[6:], process=False),
    ]
    data = trimesh.Scene(halves).export(file_type="glb")
    mesh = load_mesh(data, file_type="glb", name="halves.glb")
    assert mesh.faces.shape == (12, 3) and mesh.vertices.shape == (8, 3)
    assert mesh.area == pytest.approx(BOX_AREA)

    apart = trimesh.Trimesh(vertices=TET_VERTICES + 5.0, faces=TET_FACES, process=False)
    data = trimesh.Scene([halves[0].copy(), halves[1].copy(), apart]).export(file_type="glb")
    with pytest.raises(MeshTopologyError, match="2 connected components") as info:
        load_mesh(data, file_type="glb", name="two-bodies.glb")
    assert "two-bodies.glb" in str(info.value)


# ---------------------------------------------------------------------------- face order


def test_off_face_order_is_preserved(tmp_path):
    order = np.array([7, 2, 11, 0, 5, 9, 1, 10, 3, 6, 8, 4])
    shuffled = BOX_FACES[order]
    path = tmp_path / "shuffled.off"
    path.write_bytes(off_text(BOX_VERTICES, shuffled))

    mesh = load_mesh(path)

    np.testing.assert_array_equal(mesh.input_face_index, np.arange(12))
    np.testing.assert_allclose(mesh.vertices[mesh.faces], BOX_VERTICES[shuffled])
    # a per-face value computed on the mesh comes back in the file's face order
    expected = trimesh.Trimesh(BOX_VERTICES, shuffled, process=False).face_normals
    np.testing.assert_allclose(mesh.to_input_order(mesh.face_normals), expected)
    np.testing.assert_array_equal(mesh.to_input_order(np.arange(12)), np.arange(12))


def test_off_quads_map_to_their_polygon():
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    mesh = load_mesh(off_text(BOX_VERTICES, quads), file_type="off", name="cube-quads.off")

    assert mesh.n_input_faces == 6
    assert mesh.faces.shape == (12, 3)
    np.testing.assert_array_equal(mesh.input_face_index, np.repeat(np.arange(6), 2))
    assert mesh.area == pytest.approx(BOX_AREA)
    assert_outward(mesh)
    # the value of a polygon split into triangles is the value of its first triangle
    np.testing.assert_array_equal(mesh.to_input_order(np.arange(12) * 10), np.arange(6) * 20)
    per_face = np.column_stack((np.arange(12), -np.arange(12)))
    assert mesh.to_input_order(per_face).shape == (6, 2)


def test_off_mixed_polygons_keep_input_order():
    # hexagonal prism: hexagon caps (4 triangles each) between quads, in mixed order
    angles = np.arange(6) * np.pi / 3
    ring = np.column_stack((np.cos(angles), np.sin(angles), np.zeros(6)))
    vertices = np.vstack((ring, ring + np.array([0.0, 0.0, 1.0])))
    sides = [[i, (i + 1) % 6, (i + 1) % 6 + 6, i + 6] for i in range(6)]
    bottom, top = [5, 4, 3, 2, 1, 0], [6, 7, 8, 9, 10, 11]
    polygons = [sides[0], bottom, sides[1], sides[2], top, sides[3], sides[4], sides[5]]
    text = off_text(vertices, polygons).replace(b"OFF\n", b"OFF # a comment\n")

    mesh = load_mesh(text, file_type="off")

    sizes = np.array([len(p) for p in polygons])
    np.testing.assert_array_equal(mesh.input_face_index, np.repeat(np.arange(8), sizes - 2))
    assert mesh.n_input_faces == 8
    cap_area = 1.5 * np.sqrt(3)
    assert mesh.area == pytest.approx(2 * cap_area + 6.0)
    areas = np.bincount(mesh.input_face_index, weights=mesh.face_areas)
    np.testing.assert_allclose(areas, [1, cap_area, 1, 1, cap_area, 1, 1, 1])
    assert_outward(mesh)


def test_off_header_with_counts_on_same_line_and_colours():
    text = (
        b"COFF 4 4 0\n"
        + b"".join(b"%g %g %g 255 0 0 255\n" % tuple(v) for v in TET_VERTICES)
        + b"".join(b"3 %d %d %d 0.5 0.5 0.5\n" % tuple(f) for f in TET_FACES)
    )
    mesh = load_mesh(text, file_type="off")
    np.testing.assert_array_equal(mesh.faces, TET_FACES)


def test_obj_polygons_materials_and_relative_indices_keep_input_order():
    # trimesh reorders faces across usemtl blocks; the OBJ reader must not
    text = b"""# cube
mtllib cube.mtl
v 0 0 0
v 0 0 1
v 0 1 0
v 0 1 1
vt 0 0
vn 1 0 0
usemtl red
f 1/1 2/1 4/1 3/1
v 1 0 0
v 1 0 1
v 1 1 0
v 1 1 1
usemtl blue
f -4//1 -2//1 -1//1
f 5 8 6
usemtl red
f 1 5 6 2
g top
f 3/1/1 4/1/1 8/1/1 7/1/1
f 1 3 7 5
f 2 6 8 4
"""
    mesh = load_mesh(text, file_type="obj", name="cube.obj")
    assert mesh.n_input_faces == 7
    np.testing.assert_array_equal(mesh.input_face_index, [0, 0, 1, 2, 3, 3, 4, 4, 5, 5, 6, 6])
    expected = BOX_VERTICES[[[0, 1, 3], [4, 6, 7], [4, 7, 5], [0, 4, 5]]]
    np.testing.assert_allclose(mesh.vertices[mesh.faces[[0, 2, 3, 4]]], expected)
    assert mesh.area == pytest.approx(BOX_AREA)
    assert_outward(mesh)


def test_ply_polygons_are_refused_rather_than_mis_mapped():
    header = (
        "ply\nformat ascii 1.0\nelement vertex 8\nproperty float x\nproperty float y\n"
        "property float z\nelement face 6\nproperty list uchar int vertex_indices\nend_header\n"
    )
    body = "".join(f"{x:g} {y:g} {z:g}\n" for x, y, z in BOX_VERTICES)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    body += "".join(f"4 {a} {b} {c} {d}\n" for a, b, c, d in quads)
    with pytest.raises(MeshFormatError, match="polygons") as info:
        load_mesh((header + body).encode(), file_type="ply", name="quads.ply")
    assert "quads.ply" in str(info.value)


# ---------------------------------------------------------------------------- cleanup


def test_duplicate_and_near_duplicate_vertices_are_merged():
    vertices = np.vstack((TET_VERTICES, TET_VERTICES[1], TET_VERTICES[2] + 1e-13))
    faces = np.array([[0, 2, 1], [0, 4, 3], [0, 3, 5], [4, 2, 3]])  # uses copies 4 and 5

    mesh = mesh_from_arrays(vertices, faces, name="dups")

    assert mesh.vertices.shape == (4, 3)
    np.testing.assert_array_equal(mesh.faces, TET_FACES)
    np.testing.assert_array_equal(mesh.vertices, TET_VERTICES)  # first occurrence wins


def test_degenerate_faces_are_dropped_and_filled_from_a_neighbour():
    midpoint = [[0.5, 0.0, 0.0]]  # on edge (0, 1), used only by a zero-area face
    far = [[9.0, 9.0, 9.0], [10.0, 9.0, 9.0], [11.0, 9.0, 9.0]]  # collinear, touches nothing
    vertices = np.vstack((TET_VERTICES, midpoint, far))
    faces = np.array(
        [
            [0, 0, 1],  # 0: repeated vertex, shares edge (0, 1) with kept faces 0 and 1
            [0, 2, 1],  # 1 -> kept 0
            [0, 1, 3],  # 2 -> kept 1
            [0, 4, 1],  # 3: zero area, shares edge (0, 1)
            [0, 3, 2],  # 4 -> kept 2
            [2, 2, 2],  # 5: a single vertex, shared only with kept faces 0, 2, 3
            [5, 6, 7],  # 6: zero area, far away: nearest centroid
            [1, 2, 3],  # 7 -> kept 3
        ]
    )
    mesh = mesh_from_arrays(vertices, faces, name="degenerate")

    assert mesh.vertices.shape == (4, 3)  # midpoint and far vertices removed
    np.testing.assert_array_equal(mesh.input_face_index, [1, 2, 4, 7])
    assert mesh.n_input_faces == 8
    np.testing.assert_array_equal(mesh.faces, TET_FACES)
    filled = mesh.to_input_order(np.array([10, 11, 12, 13]))
    np.testing.assert_array_equal(filled, [10, 10, 11, 10, 12, 10, 13, 13])


def test_fill_prefers_an_edge_neighbour_over_a_lower_vertex_neighbour():
    # input face 4 repeats vertex 3 and is dropped
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [3, 1, 3]])
    mesh = mesh_from_arrays(TET_VERTICES, faces)
    # edge (1, 3) belongs to kept faces 1 and 3; vertex 1 also to kept face 0
    assert mesh.to_input_order(np.arange(4))[4] == 1


def test_mesh_is_frozen_and_read_only():
    mesh = mesh_from_arrays(TET_VERTICES, TET_FACES, name="tet")
    with pytest.raises(dataclasses.FrozenInstanceError):
        mesh.source = "other"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        mesh.vertices[0, 0] = 5.0
    assert "tet" in repr(mesh) and "faces=4" in repr(mesh)
    tm = mesh.to_trimesh()
    assert isinstance(tm, trimesh.Trimesh)
    np.testing.assert_array_equal(tm.faces, mesh.faces)
    assert tm.area == pytest.approx(mesh.area)


def test_to_input_order_rejects_wrong_length():
    mesh = mesh_from_arrays(TET_VERTICES, TET_FACES, name="tet")
    with pytest.raises(ParameterError, match="values"):
        mesh.to_input_order(np.arange(3))


# ---------------------------------------------------------------------------- errors


def test_two_disjoint_tetrahedra_are_two_components():
    vertices = np.vstack((TET_VERTICES, TET_VERTICES + np.array([3.0, 0.0, 0.0])))
    faces = np.vstack((TET_FACES, TET_FACES + 4))
    with pytest.raises(MeshTopologyError, match="2 connected components") as info:
        mesh_from_arrays(vertices, faces, name="pair-of-tets")
    assert "pair-of-tets" in str(info.value)
    assert "exactly one" in str(info.value)


def test_tetrahedra_touching_at_a_vertex_are_two_components():
    vertices = np.vstack((TET_VERTICES, TET_VERTICES[1:] + np.array([1.0, 0.0, 0.0])))
    faces = np.vstack((TET_FACES, np.where(TET_FACES == 0, 1, TET_FACES + 3)))
    with pytest.raises(MeshTopologyError, match="2 connected"):
        mesh_from_arrays(vertices, faces, name="bowtie")


def test_nan_coordinate():
    vertices = TET_VERTICES.copy()
    vertices[2, 1] = np.nan
    with pytest.raises(MeshGeometryError, match="1 of 4 vertices") as info:
        mesh_from_arrays(vertices, TET_FACES, name="nan-tet")
    assert "nan-tet" in str(info.value)


def test_nan_coordinate_in_a_file(tmp_path):
    path = tmp_path / "nan.off"
    path.write_bytes(off_text(TET_VERTICES, TET_FACES).replace(b"1.0 0.0 0.0", b"nan 0 inf"))
    with pytest.raises(MeshGeometryError, match="non-finite") as info:
        load_mesh(path)
    assert str(path) in str(info.value)


def test_fewer_than_four_faces():
    with pytest.raises(MeshGeometryError, match="at least 4") as info:
        mesh_from_arrays(TET_VERTICES, TET_FACES[:3], name="open-tet")
    assert "open-tet" in str(info.value)


def test_zero_area_collinear_vertices():
    vertices = np.column_stack((np.arange(5.0), np.zeros(5), np.zeros(5)))
    faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [0, 2, 4], [0, 1, 4]])
    with pytest.raises(MeshGeometryError, match="zero total surface area") as info:
        mesh_from_arrays(vertices, faces, name="needle")
    assert "needle" in str(info.value)


def test_index_out_of_range():
    with pytest.raises(MeshFormatError, match=r"outside 0\.\.3") as info:
        mesh_from_arrays(TET_VERTICES, np.vstack((TET_FACES, [[0, 1, 4]])), name="bad-index")
    assert "bad-index" in str(info.value)
    with pytest.raises(MeshFormatError, match="outside"):
        mesh_from_arrays(TET_VERTICES, np.vstack((TET_FACES, [[0, 1, -1]])))


@pytest.mark.parametrize("file_type", SUPPORTED_FILE_TYPES)
def test_garbage_bytes(file_type):
    garbage = bytes(range(256)) * 4
    with pytest.raises(MeshFormatError) as info:
        load_mesh(garbage, file_type=file_type, name="junk.bin")
    assert "junk.bin" in str(info.value)


@pytest.mark.parametrize("file_type", SUPPORTED_FILE_TYPES)
def test_empty_file(tmp_path, file_type):
    path = tmp_path / f"empty.{file_type}"
    path.write_bytes(b"")
    with pytest.raises(MeshFormatError, match="empty") as info:
        load_mesh(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (b"OFF\n4 4 0\n0 0 0\n1 0 0\n", "data lines"),
        (b"OFF\n4\n", "counts"),
        (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n", "malformed"),
        (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1\n3 0 1 2\n", "fewer than 3 coordinates"),
        (b"OFF\n3 1 0\n0 0 x\n1 0 0\n0 1 0\n3 0 1 2\n", "invalid OFF vertex"),
        (b"OFF BINARY\n", "binary"),
        (b"PLY\n3 1 0\n", "not an OFF file"),
    ],
)
def test_malformed_off(text, reason):
    with pytest.raises(MeshFormatError, match=reason) as info:
        load_mesh(text, file_type="off", name="broken.off")
    assert "broken.off" in str(info.value)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
        (b"v 0 0 0\nv 1 0 0\nf 1 2\n", "fewer than 3 vertices"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "index 0"),
        (b"f 1 2 3\n", "no 'v'"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "outside"),
    ],
)
def test_malformed_obj(text, reason):
    with pytest.raises(MeshFormatError, match=reason) as info:
        load_mesh(text, file_type="obj", name="broken.obj")
    assert "broken.obj" in str(info.value)


def test_unknown_file_type(tmp_path):
    path = tmp_path / "mesh.xyz"
    path.write_bytes(b"1 2 3\n")
    with pytest.raises(MeshFormatError, match=r"'\.xyz'") as info:
        load_mesh(path)
    message = str(info.value)
    assert str(path) in message
    assert all(t in message for t in SUPPORTED_FILE_TYPES)
    with pytest.raises(MeshFormatError, match="'dae'"):
        load_mesh(b"data", file_type="dae", name="scene")


def test_bytes_without_file_type():
    with pytest.raises(MeshFormatError, match="file_type is required") as info:
        load_mesh(export_bytes(TET_VERTICES, TET_FACES, "off"), name="anonymous")
    assert "anonymous" in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / "absent.off"
    with pytest.raises(MeshFormatError, match="cannot read") as info:
        load_mesh(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("vertices", "faces", "reason"),
    [
        (np.zeros((4, 2)), TET_FACES, "shape"),
        (TET_VERTICES, np.zeros((0, 3), dtype=int), "no faces"),
        (TET_VERTICES, np.array([[0, 1, 2, 3]]), "triangles"),
        (TET_VERTICES, TET_FACES + 0.5, "integer"),
        ([["a", "b", "c"]], TET_FACES, "numeric"),
    ],
)
def test_bad_arrays(vertices, faces, reason):
    with pytest.raises(MeshFormatError, match=reason) as info:
        mesh_from_arrays(vertices, faces, name="raw")
    assert "raw" in str(info.value)


def test_integral_float_faces_are_accepted():
    mesh = mesh_from_arrays(TET_VERTICES.tolist(), TET_FACES.astype(float))
    np.testing.assert_array_equal(mesh.faces, TET_FACES)
    assert mesh.source == "<arrays>"


# ---------------------------------------------------------------------------- topology


def test_non_manifold_edge_is_counted_and_logged(caplog):
    # a fin on edge (0, 1) of a closed tetrahedron: that edge has three faces
    vertices = np.vstack((TET_VERTICES, [[0.5, -1.0, 0.0]]))
    faces = np.vstack((TET_FACES, [[0, 1, 4]]))
    with caplog.at_level(logging.WARNING, logger="segxfer.mesh"):
        mesh = mesh_from_arrays(vertices, faces, name="fin")
    assert mesh.non_manifold_edges == 1
    assert any(
        "fin" in r.getMessage() and "1 non-manifold" in r.getMessage() for r in caplog.records
    )
    # faces around the non-manifold edge (0, 1) are not paired through it
    assert len(mesh.face_adjacency) == 5
    assert not np.any(np.all(mesh.face_adjacency_edges == [0, 1], axis=1))


def test_face_adjacency_of_a_tetrahedron():
    mesh = mesh_from_arrays(TET_VERTICES, TET_FACES)
    np.testing.assert_array_equal(mesh.face_adjacency, list(itertools.combinations(range(4), 2)))
    assert mesh.face_adjacency.dtype == np.int64
    for (a, b), edge, (ua, ub) in zip(
        mesh.face_adjacency,
        mesh.face_adjacency_edges,
        mesh.face_adjacency_unshared,
        strict=True,
    ):
        fa, fb = set(mesh.faces[a]), set(mesh.faces[b])
        assert set(edge) == fa & fb and edge[0] < edge[1]
        assert {ua} == fa - fb and {ub} == fb - fa


def test_derived_properties_of_a_tetrahedron():
    mesh = mesh_from_arrays(TET_VERTICES, TET_FACES)
    np.testing.assert_allclose(mesh.face_areas, [0.5, 0.5, 0.5, np.sqrt(3) / 2])
    assert mesh.area == pytest.approx(TET_AREA)
    np.testing.assert_allclose(np.linalg.norm(mesh.face_normals, axis=1), 1.0)
    np.testing.assert_allclose(mesh.face_normals[0], [0, 0, -1])
    np.testing.assert_allclose(mesh.face_centroids[3], [1 / 3, 1 / 3, 1 / 3])
    np.testing.assert_allclose(mesh.face_normals, mesh.to_trimesh().face_normals)


def test_open_surface_is_accepted():
    # a square of four triangles around a centre vertex
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 0]])
    faces = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    mesh = mesh_from_arrays(vertices, faces)
    assert mesh.area == pytest.approx(1.0)
    assert len(mesh.face_adjacency) == 4


# ---------------------------------------------------------------------------- properties


def rotation_matrix(quaternion: np.ndarray) -> np.ndarray:
    w, x, y, z = quaternion / np.linalg.norm(quaternion)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    quaternion=st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 0.1),
    offset=st.tuples(*[st.floats(-100.0, 100.0, allow_nan=False)] * 3),
    scale=st.floats(1e-3, 1e3),
    face_order=st.permutations(range(12)),
    vertex_order=st.permutations(range(8)),
    corner_shift=st.lists(st.integers(0, 2), min_size=12, max_size=12),
    as_off=st.booleans(),
)
def test_rigid_motion_and_permutations_keep_counts_and_inverse_map(
    quaternion, offset, scale, face_order, vertex_order, corner_shift, as_off
):
    rotation = rotation_matrix(np.array(quaternion))
    vertex_order = np.array(vertex_order)
    relabel = np.argsort(vertex_order)  # old vertex id -> new vertex id
    vertices = (scale * BOX_VERTICES @ rotation.T + offset)[vertex_order]
    faces = relabel[BOX_FACES[np.array(face_order)]]
    rows = np.arange(12)[:, None]
    faces = faces[rows, (np.arange(3) + np.array(corner_shift)[:, None]) % 3]

    if as_off:
        mesh = load_mesh(off_text(vertices, faces), file_type="off", name="box.off")
    else:
        mesh = mesh_from_arrays(vertices, faces, name="box")

    assert mesh.vertices.shape == (8, 3) and mesh.faces.shape == (12, 3)
    assert mesh.n_input_faces == 12 and mesh.non_manifold_edges == 0
    assert mesh.area == pytest.approx(6.0 * scale**2, rel=1e-9)
    assert len(mesh.face_adjacency) == 18
    np.testing.assert_allclose(mesh.vertices[mesh.faces], vertices[faces], atol=1e-9 * scale)
    # input order -> kept -> input order is the identity
    np.testing.assert_array_equal(
        mesh.input_face_index[mesh.to_input_order(np.arange(12))], rows[:, 0]
    )
    np.testing.assert_array_equal(mesh.to_input_order(mesh.input_face_index), np.arange(12))
    expected_areas = trimesh.Trimesh(vertices, faces, process=False).area_faces
    np.testing.assert_allclose(mesh.to_input_order(mesh.face_areas), expected_areas, rtol=1e-9)


def test_is_watertight_agrees_with_trimesh():
    """Every edge in exactly two faces, from the faces alone: closed shapes, an open
    one (a face removed), a triple edge, every edge four times, no faces."""
    sphere = trimesh.creation.icosphere(2)
    box, annulus = trimesh.creation.box(), trimesh.creation.annulus(0.5, 1.0, 1.0)
    cases = [
        (sphere.vertices, sphere.faces),
        (box.vertices, box.faces),
        (annulus.vertices, annulus.faces),
        (sphere.vertices, sphere.faces[1:]),
        (sphere.vertices, np.vstack([sphere.faces, sphere.faces[:1]])),
        (sphere.vertices, np.vstack([sphere.faces, sphere.faces])),
    ]
    expected = [trimesh.Trimesh(v, f, process=False).is_watertight for v, f in cases]
    assert expected == [True, True, True, False, False, False]
    assert [is_watertight(f) for _, f in cases] == expected
    assert is_watertight(np.zeros((0, 3), dtype=np.int64)) is False
