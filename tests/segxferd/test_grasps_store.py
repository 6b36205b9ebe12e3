"""The write side for grasps (segxferd.store.grasps): specs, rows, params, transfer records.

The spec and parameter checks are pure; the row tests run on SQLite and on a fresh
Postgres schema (the shared ``_db`` fixtures) with synthetic mugs (metres).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from segxfer.datasets.synthetic import make_category
from segxfer.grasp import Grasp as LibraryGrasp
from segxfer.grasp import GripperSpec
from segxferd.errors import GraspInputError
from segxferd.store.db import session_scope
from segxferd.store.grasps import (
    TransferRecord,
    add_grasps,
    delete_job_grasps,
    grasp_from_spec,
    grasp_row_to_library,
    library_to_row_values,
    surface_tolerance,
    write_transfers,
)
from segxferd.store.jobs import SampleGrasps
from segxferd.store.models import Grasp, GraspKind, Job, Mesh, Transfer
from segxferd.store.repo import add_mesh, create_category, mesh_geometry
from segxferd.workers import enqueue

pytest_plugins = ["tests.segxferd._db"]

SM = sessionmaker[Session]
GRIPPER = GripperSpec()


@pytest.fixture(scope="module")
def mug():
    """The first synthetic mug: (shape, vertices (n, 3) float64 m, faces (m, 3) int64)."""
    m = make_category("mug", 3, seed=0, target_faces=1500)[0]
    return m, np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@pytest.fixture(scope="module")
def handle_line(mug) -> dict:
    """A center+axis spec across the mug's handle (ground-truth label 1)."""
    m, v, f = mug
    centres = v[f].mean(axis=1)[m.labels == 1]
    x = centres[:, 0].max() - 0.002
    z = centres[centres[:, 0] > x - 0.004, 2].mean()
    return {"center": [float(x), 0.0, float(z)], "axis": [0.0, 1.0, 0.0]}


def _err(spec, mug, gripper=GRIPPER) -> GraspInputError:
    _, v, f = mug
    with pytest.raises(GraspInputError) as info:
        grasp_from_spec(spec, v, f, gripper)
    return info.value


# --------------------------------------------------------------------------- specs


def test_center_axis_closes_on_the_handle(mug, handle_line) -> None:
    m, v, f = mug
    g = grasp_from_spec(handle_line, v, f, GRIPPER)
    assert m.labels[g.c1.face] == m.labels[g.c2.face] == 1
    np.testing.assert_allclose(g.axis, [0.0, 1.0, 0.0], atol=1e-9)
    assert 0.005 < g.width < 0.03
    g.validate(v, f, GRIPPER)


def test_contact_forms_give_the_same_grasp(mug, handle_line) -> None:
    _, v, f = mug
    g = grasp_from_spec(handle_line, v, f, GRIPPER)
    by_bary = grasp_from_spec(
        {
            "contacts": [
                {"face": c.face, "barycentric": c.barycentric.tolist()} for c in (g.c1, g.c2)
            ]
        },
        v,
        f,
        GRIPPER,
    )
    by_point = grasp_from_spec(
        {"contacts": [{"point": c.point.tolist()} for c in (g.c1, g.c2)]}, v, f, GRIPPER
    )
    for other in (by_bary, by_point):
        np.testing.assert_allclose(other.center, g.center, atol=1e-9)
        np.testing.assert_allclose(other.axis, g.axis, atol=1e-9)
    assert (by_bary.c1.face, by_bary.c2.face) == (g.c1.face, g.c2.face)
    # A point a little off the surface (within the tolerance) is snapped onto it.
    normal = np.cross(*np.diff(v[f[g.c1.face]], axis=0))
    nudged = g.c1.point + 0.5 * surface_tolerance(v) * normal / np.linalg.norm(normal)
    snapped = grasp_from_spec(
        {
            "contacts": [
                {"point": nudged.tolist()},
                {"point": g.c2.point.tolist(), "face": g.c2.face},
            ]
        },
        v,
        f,
        GRIPPER,
    )
    assert snapped.c1.face == g.c1.face
    assert np.linalg.norm(snapped.c1.point - g.c1.point) <= surface_tolerance(v)


def test_axis_must_be_unit(mug, handle_line) -> None:
    e = _err({**handle_line, "axis": [0.0, 0.93, 0.0]}, mug)
    assert e.field == "axis" and e.index is None
    assert str(e) == "axis: not a unit vector (norm 0.93)"


def test_point_off_the_surface(mug, handle_line) -> None:
    _, v, f = mug
    g = grasp_from_spec(handle_line, v, f, GRIPPER)
    away = g.c1.point + np.array([0.0, -0.0031, 0.0])  # 3.1 mm out from the handle's side
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), [away])
    e = _err({"contacts": [{"point": away.tolist()}, {"point": g.c2.point.tolist()}]}, mug)
    assert e.field == "contacts[0].point"
    assert e.reason.startswith(f"{distance[0] * 1e3:.3g} mm off the surface (tolerance ")
    assert str(e).startswith("contacts[0].point: ")


def test_width_over_max_opening(mug) -> None:
    _, v, f = mug
    # The body's outer wall on opposite sides (y = -r and y = +r), ~0.1 m apart.
    tm = trimesh.Trimesh(v, f, process=False)
    origins = np.array([[0.0, -0.2, 0.04], [0.0, 0.2, 0.04]])
    hits, ray, _ = tm.ray.intersects_location(origins, [[0, 1, 0], [0, -1, 0]])
    a, b = (hits[ray == k][np.argmin(np.abs(hits[ray == k, 1] - origins[k, 1]))] for k in (0, 1))
    spec = {"contacts": [{"point": a.tolist()}, {"point": b.tolist()}]}
    width = float(np.linalg.norm(b - a))
    assert width > GRIPPER.max_opening
    e = _err(spec, mug)
    assert e.field == "width" and "exceeds the max_opening 0.085 m" in e.reason
    # A wider gripper takes it.
    assert grasp_from_spec(spec, v, f, GripperSpec(max_opening=0.2)).width == pytest.approx(width)


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        ({"center": [0.0, 0.0, 1.0], "axis": [1.0, 0.0, 0.0]}, "center"),  # closes on nothing
        ({"center": [0.0, 0.0, 0.04]}, "axis"),
        ({"center": [0.0, 0.0], "axis": [1.0, 0.0, 0.0]}, "center"),
        ({"center": "here", "axis": [1.0, 0.0, 0.0]}, "center"),
        ({"contacts": [{"face": 0, "barycentric": [1, 0, 0]}]}, "contacts"),
        (
            {
                "contacts": [
                    {"face": 10**6, "barycentric": [1, 0, 0]},
                    {"face": 1, "barycentric": [1, 0, 0]},
                ]
            },
            "contacts[0].face",
        ),
        (
            {
                "contacts": [
                    {"face": 0, "barycentric": [1, 0, 0]},
                    {"face": 1, "barycentric": [0.5, 0.2, 0.2]},
                ]
            },
            "contacts[1].barycentric",
        ),
        (
            {"contacts": [{"face": 0, "barycentric": [1, 0, 0]}, {"face": 1, "colour": 2}]},
            "contacts[1].colour",
        ),
        ({"contacts": [{"face": 0}, {"face": 1, "barycentric": [1, 0, 0]}]}, "contacts[0]"),
        ({"grip": 1}, "grasp"),
        ({"center": [0, 0, 0], "axis": [1, 0, 0], "width": 0.01}, "width"),
    ],
)
def test_bad_specs_name_the_field(mug, spec, field) -> None:
    assert _err(spec, mug).field == field


# --------------------------------------------------------------------------- rows


def _mesh(factory: SM, mug) -> int:
    m, v, f = mug
    text = trimesh.Trimesh(v, f, process=False).export(file_type="off")
    with session_scope(factory) as s:
        cat = create_category(s, "mugs", {"seed": 0})
        return add_mesh(s, cat, m.name, text.encode(), "off").id


def _count(factory: SM, model) -> int:
    with factory() as s:
        return s.scalar(select(func.count()).select_from(model))


def test_add_grasps_and_row_round_trip(factory: SM, mug, handle_line) -> None:
    mesh_id = _mesh(factory, mug)
    with session_scope(factory) as s:
        mesh = s.get(Mesh, mesh_id)
        rows = add_grasps(s, mesh, [handle_line, handle_line], "human")
        assert [r.kind for r in rows] == [GraspKind.HUMAN] * 2 and all(r.id for r in rows)
        ids = [r.id for r in rows]
    with factory() as s:
        row = s.get(Grasp, ids[0])
        assert row.segment_id is None  # not segmented yet
        assert row.robustness is None and row.parent_id is None and row.root_id is None
        assert row.barycentrics.shape == (2, 3) and row.center.shape == (3,)
        v, f = mesh_geometry(s.get(Mesh, mesh_id))
        g = grasp_from_spec(handle_line, v, f, GRIPPER)
        for back in (grasp_row_to_library(row), grasp_row_to_library(row, v, f)):
            assert isinstance(back, LibraryGrasp)
            np.testing.assert_allclose(back.center, g.center, atol=1e-12)
            np.testing.assert_allclose(back.axis, g.axis, atol=1e-12)
            assert back.width == pytest.approx(g.width, abs=1e-12)
        values = library_to_row_values(g)
        assert set(values) == {"c1_face", "c2_face", "barycentrics", "center", "axis", "width"}
        assert values["c1_face"] == row.c1_face and values["barycentrics"].shape == (2, 3)


def test_a_bad_spec_adds_nothing(factory: SM, mug, handle_line) -> None:
    mesh_id = _mesh(factory, mug)
    bad = {**handle_line, "axis": [0.0, 0.5, 0.0]}
    with session_scope(factory) as s:
        with pytest.raises(GraspInputError) as info:
            add_grasps(s, s.get(Mesh, mesh_id), [handle_line, handle_line, bad], GraspKind.HUMAN)
        assert info.value.index == 2 and info.value.field == "axis"
        assert str(info.value) == "grasps[2].axis: not a unit vector (norm 0.5)"
        with pytest.raises(GraspInputError) as info:
            add_grasps(s, s.get(Mesh, mesh_id), [{"center": [0, 0, 1], "axis": [1, 0, 0]}], "human")
        assert info.value.index == 0 and info.value.field == "center"
        with pytest.raises(ValueError, match="transferred"):
            add_grasps(s, s.get(Mesh, mesh_id), [handle_line], GraspKind.TRANSFERRED)
    assert _count(factory, Grasp) == 0


def test_write_transfers_is_idempotent_and_job_grasps_cascade(
    factory: SM, mug, handle_line
) -> None:
    mesh_id = _mesh(factory, mug)
    with session_scope(factory) as s:
        job_id = enqueue(s, SampleGrasps(mesh_id=mesh_id, n=1)).id
        (src,) = add_grasps(s, s.get(Mesh, mesh_id), [handle_line], "sampled", job_id=job_id)
        v, f = mesh_geometry(s.get(Mesh, mesh_id))
        g = grasp_from_spec(handle_line, v, f, GRIPPER)
        common = {
            "source_grasp_id": src.id,
            "source_root_id": src.id,
            "target_mesh_id": mesh_id,
            "source_segment_id": None,
            "target_segment_id": None,
            "contacts": "jaws",
            "path": "frame",
            "repaired": False,
            "seconds": 0.1,
        }
        ok = TransferRecord(
            **common,
            method="full",
            reason=None,
            transform=np.eye(4),
            lcp=0.9,
            rms=float("nan"),
            grasp=g,
            robustness=0.5,
        )
        failed = TransferRecord(
            **{**common, "path": "none"},
            method="other",
            reason="no_alignment",
            transform=np.full((4, 4), np.nan),
            lcp=float("nan"),
            rms=float("nan"),
        )
        transfers, grasps = write_transfers(s, [ok, failed])
        assert len(transfers) == 2 and len(grasps) == 1
        child = grasps[0]
        assert child.kind == GraspKind.TRANSFERRED and child.parent_id == src.id == child.root_id
        assert child.robustness == 0.5
        t_ok = next(t for t in transfers if t.reason is None)
        assert t_ok.result_grasp_id == child.id and t_ok.rms is None and t_ok.lcp == 0.9
        t_failed = next(t for t in transfers if t.reason is not None)
        assert (
            t_failed.transform is None and t_failed.lcp is None and t_failed.result_grasp_id is None
        )
        assert write_transfers(s, [ok, failed]) == ([], [])
    assert (_count(factory, Grasp), _count(factory, Transfer)) == (2, 2)

    with session_scope(factory) as s:
        assert delete_job_grasps(s, job_id) == 1
    # The sampled grasp went with its transfers and the grasp transferred from it.
    assert (_count(factory, Grasp), _count(factory, Transfer), _count(factory, Job)) == (0, 0, 1)


def test_a_nearly_unit_axis_is_normalised(mug, handle_line) -> None:
    # An axis typed with 4 decimals (norm off by ~2e-4) is meant as a unit vector.
    axis = np.asarray(handle_line["axis"], dtype=np.float64)
    rounded = np.round(axis * (1 + 4e-4), 4).tolist()
    _, v, f = mug
    exact = grasp_from_spec(handle_line, v, f, GRIPPER)
    near = grasp_from_spec({**handle_line, "axis": rounded}, v, f, GRIPPER)
    assert abs(np.linalg.norm(rounded) - 1) > 1e-6
    np.testing.assert_allclose(near.axis, exact.axis, atol=2e-3)
    assert abs(near.width - exact.width) < 1e-3
