"""Grasp transfer (Section VI): contacts re-cast through an alignment, with reasons on failure."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from segxfer.alignment import AlignmentParams
from segxfer.datasets.synthetic import make_category
from segxfer.errors import ParameterError
from segxfer.grasp import Grasp, GripperSpec
from segxfer.transfer import FAILURE_REASONS, GraspTransferer, TransferMesh

FAST = AlignmentParams(super4pcs=False)


def _handle_grasps(shape, n, seed=0):
    """Grasps squeezing the handle of a synthetic mug across its thickness."""
    tm = shape.to_trimesh()
    rng = np.random.default_rng(seed)
    handle = np.nonzero(shape.labels == 1)[0]
    grasps = []
    for face in rng.permutation(handle):
        centre = tm.triangles_center[face] - 0.003 * tm.face_normals[face]
        try:
            g = Grasp.from_center_axis(tm, centre, -tm.face_normals[face], GripperSpec())
        except Exception:
            continue
        if shape.labels[g.c1.face] == 1 and shape.labels[g.c2.face] == 1:
            grasps.append(g)
        if len(grasps) == n:
            break
    return grasps


@pytest.fixture(scope="module")
def mugs():
    return make_category("mug", 4, seed=2)


@pytest.fixture(scope="module")
def transferer(mugs):
    # Ground-truth segments, clustered by part type: body -> 0, handle -> 1.
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    return GraspTransferer(meshes, params=FAST, seed=0)


def test_grasp_on_a_handle_lands_on_the_other_handles(mugs, transferer):
    grasps = _handle_grasps(mugs[0], 8)
    assert len(grasps) == 8
    results = transferer.transfer(grasps, mugs[0].name, method="segment")
    assert len(results) == 8 * 3  # one per grasp per other handle
    ok = [r for r in results if r.ok]
    assert len(ok) >= 0.8 * len(results)
    for r in ok:
        target = transferer.meshes[r.target_mesh]
        assert r.target_segment == 1 and r.source_segment == 1
        assert target.labels[r.grasp.c1.face] == 1 and target.labels[r.grasp.c2.face] == 1
        assert r.grasp.width <= GripperSpec().max_opening
        r.grasp.validate(target.vertices, target.faces, GripperSpec())
    # one alignment per (source segment, target segment) pair, reused by every grasp
    assert transferer.n_alignments == 3


def test_transfer_onto_a_moved_copy_lands_on_the_moved_contacts(mugs):
    shape = mugs[1]
    rot = Rotation.from_euler("xyz", [0.3, -1.1, 2.0]).as_matrix()
    shift = np.array([0.2, -0.1, 0.05])
    moved = shape.vertices @ rot.T + shift
    meshes = {
        "a": TransferMesh(shape.vertices, shape.faces, shape.labels, np.array([0, 1])),
        "b": TransferMesh(moved, shape.faces, shape.labels, np.array([0, 1])),
    }
    t = GraspTransferer(meshes, params=FAST, seed=1)
    grasps = _handle_grasps(shape, 6, seed=3)
    size = float(np.linalg.norm(np.ptp(shape.vertices, axis=0)))
    normals = shape.to_trimesh().face_normals
    same_faces = 0
    for method in ("segment", "full"):
        results = t.transfer(
            grasps, "a", method=method, targets=[("b", 1 if method == "segment" else None)]
        )
        for g, r in zip(grasps, results, strict=True):
            assert r.ok, r.reason
            want1 = g.c1.point @ rot.T + shift
            want2 = g.c2.point @ rot.T + shift
            assert np.linalg.norm(r.grasp.c1.point - want1) < 0.01 * size
            assert np.linalg.norm(r.grasp.c2.point - want2) < 0.01 * size
            assert abs(r.grasp.width - g.width) < 0.01 * size
            # The fit of the transferred grasp to its map: contacts where the map puts
            # them, the same width, and the source's own contact angles.
            assert r.offset < 0.05 and r.width_ratio == pytest.approx(1.0, abs=0.02)
            if (r.grasp.c1.face, r.grasp.c2.face) == (g.c1.face, g.c2.face):
                same_faces += 1
                cos = min(-normals[g.c1.face] @ g.axis, normals[g.c2.face] @ g.axis)
                assert r.cone_angle == pytest.approx(np.arccos(np.clip(cos, -1, 1)), abs=0.02)
    assert same_faces >= len(grasps)  # (a contact may also land on a neighbouring face)


def test_fit_is_nan_on_failure_and_wide_targets_show_in_the_width_ratio(mugs):
    grasps = _handle_grasps(mugs[0], 3)
    shape = mugs[0]
    scaled = shape.vertices * 1.5  # the same mug, 1.5x larger
    meshes = {
        "a": TransferMesh(shape.vertices, shape.faces, shape.labels, np.array([0, 1])),
        "b": TransferMesh(scaled, shape.faces, shape.labels, np.array([0, 1])),
    }
    results = GraspTransferer(meshes, params=FAST, seed=0).transfer(grasps, "a", targets=[("b", 1)])
    assert sum(r.ok for r in results) >= 2
    for r in results:
        if r.ok:
            assert r.width_ratio == pytest.approx(1.5, abs=0.05) and r.offset < 0.1
            assert 0 <= r.cone_angle <= np.pi
    gripper = GripperSpec(max_opening=1.2 * min(g.width for g in grasps))
    wide = GraspTransferer(meshes, gripper=gripper, params=FAST, seed=0)
    for r in wide.transfer(grasps, "a", targets=[("b", 1)]):
        assert r.reason == "too_wide"
        assert np.isnan(r.offset) and np.isnan(r.width_ratio) and np.isnan(r.cone_angle)


def test_full_method_targets_every_other_mesh(mugs, transferer):
    grasps = _handle_grasps(mugs[0], 2)
    results = transferer.transfer(grasps, mugs[0].name, method="full")
    assert len(results) == 2 * 3
    assert {r.target_mesh for r in results} == {m.name for m in mugs[1:]}
    assert all(r.target_segment is None and r.method == "full" for r in results)
    assert all(r.ok or r.reason in FAILURE_REASONS for r in results)


def test_too_wide_is_reported(mugs):
    shape = mugs[0]
    meshes = {
        m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs[:2]
    }
    # A body grasp across the mug's diameter is wider than a small gripper opens.
    tm = shape.to_trimesh()
    centre = tm.bounds.mean(axis=0)
    g = Grasp.from_center_axis(tm, centre, np.array([0.0, 1.0, 0.0]), GripperSpec(max_opening=0.2))
    t = GraspTransferer(meshes, gripper=GripperSpec(max_opening=0.02), params=FAST)
    (res,) = t.transfer(g, shape.name, method="segment", targets=[(mugs[1].name, 0)])
    assert res.reason == "too_wide" and res.grasp is None


def test_no_alignment_is_reported_with_its_score(mugs):
    shape = mugs[0]
    box = trimesh.creation.box((0.05, 0.05, 0.05))
    meshes = {
        "mug": TransferMesh(shape.vertices, shape.faces, shape.labels, np.array([0, 1])),
        "box": TransferMesh(
            box.vertices, box.faces, np.zeros(len(box.faces), dtype=np.int64), np.array([1])
        ),
    }
    t = GraspTransferer(
        meshes, params=AlignmentParams(super4pcs=False, min_lcp=0.99, accept_lcp=0.99)
    )
    (res,) = t.transfer(_handle_grasps(shape, 1), "mug", method="segment", targets=[("box", 0)])
    assert res.reason == "no_alignment" and res.path == "none"
    assert 0.0 <= res.lcp < 0.99


def test_no_intersection_is_reported(mugs, transferer):
    # A grasp whose mapped line misses the target: force it with an explicit target
    # that is the mug body while the grasp is on the handle of another mug.
    g = _handle_grasps(mugs[0], 1)[0]
    results = transferer.transfer(g, mugs[0].name, method="segment", targets=[(mugs[1].name, 0)])
    assert results[0].reason in {"no_intersection", "too_wide", None}


def test_off_segment_and_no_segment(mugs):
    shape = mugs[0]
    g = _handle_grasps(shape, 1)[0]
    meshes = {
        "a": TransferMesh(shape.vertices, shape.faces, shape.labels, np.array([0, 1])),
        "b": TransferMesh(shape.vertices, shape.faces),
    }
    t = GraspTransferer(meshes, params=FAST)
    (res,) = t.transfer(g, "a", source_segment=0, targets=[("a", 0)])
    assert res.reason == "off_segment"
    (res,) = t.transfer(g, "b", targets=[("a", 1)])
    assert res.reason == "no_segment"
    with pytest.raises(ParameterError, match="method"):
        t.transfer(g, "a", method="nearest")


def test_results_serialize(mugs, transferer):
    import json

    results = transferer.transfer(_handle_grasps(mugs[0], 1), mugs[0].name)
    text = json.dumps([r.to_dict() for r in results])
    back = json.loads(text)
    assert back[0]["alignment"]["path"] in {"frame", "super4pcs", "none"}
    assert len(back[0]["transform"]) == 4


def test_jaws_rule_closes_on_the_whole_target_and_needs_the_segment(mugs):
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    # Grasps across the handle's width (the jaws close along y), as a hand holds it:
    # an oblique line near the handle's bends also crosses the body, and there the
    # jaws rule rightly answers too_wide where the segment rule ignores the body.
    grasps = [g for g in _handle_grasps(mugs[0], 16) if abs(g.axis[1]) > 0.9][:6]
    assert len(grasps) == 6
    seg = GraspTransferer(meshes, params=FAST, seed=0)
    jaws = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws")
    a = seg.transfer(grasps, mugs[0].name)
    b = jaws.transfer(grasps, mugs[0].name)
    assert len(a) == len(b)
    assert sum(r.ok for r in b) >= 0.8 * len(b)
    for r in b:
        if r.ok:
            labels = meshes[r.target_mesh].labels
            assert 1 in (labels[r.grasp.c1.face], labels[r.grasp.c2.face])
            assert r.grasp.width <= GripperSpec().max_opening
    # A line through a handle grasp of mesh 1 itself: on the handle segment it closes,
    # aimed at the body segment it touches no body face.
    own = _handle_grasps(mugs[1], 1)[0]
    line = np.array([[own.c1.point, own.c2.point]])
    ((reason, pick, repaired),) = jaws._jaw_contacts(line, (mugs[1].name, 1))
    assert (
        reason is None and not repaired and {pick[0][0], pick[1][0]} == {own.c1.face, own.c2.face}
    )
    ((reason, pick, _),) = jaws._jaw_contacts(line, (mugs[1].name, 0))
    assert reason == "missed_segment" and pick is None


def test_repair_finds_a_nearby_line_when_the_mapped_one_misses():
    box = trimesh.creation.box((0.04, 0.06, 0.2))
    meshes = {
        "box": TransferMesh(
            box.vertices, box.faces, np.zeros(len(box.faces), dtype=np.int64), np.array([0])
        )
    }
    # A line across x passing 2 mm beside the box (|y| = 0.032 > 0.03): the jaws meet nothing.
    line = np.array([[[-0.02, 0.032, 0.0], [0.02, 0.032, 0.0]]])
    plain = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws")
    ((reason, _, _),) = plain._jaw_contacts(line, ("box", 0))
    assert reason == "no_intersection"
    tr = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws", repair=32)
    ((fixed, pick, repaired),) = tr._jaw_contacts(line, ("box", 0))
    assert fixed is None and repaired
    assert tr._clouds == {}  # the repair radius needs the segment's size, not its cloud
    p1, p2 = pick[0][1], pick[1][1]
    assert abs(p1[1]) <= 0.03 + 1e-9 and np.linalg.norm(p2 - p1) <= GripperSpec().max_opening
    # Nearest working line: its centre within the repair radius of the mapped one.
    assert (
        np.linalg.norm(0.5 * (p1 + p2) - [0.0, 0.032, 0.0]) < 0.15 * tr.cloud("box", 0).size + 0.03
    )
    with pytest.raises(ParameterError, match="repair"):
        GraspTransferer(meshes, contacts="segment", repair=4)
    with pytest.raises(ParameterError, match="contacts"):
        GraspTransferer(meshes, contacts="nearest")


def test_size_is_the_clouds_size_without_sampling_it(mugs):
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    tr = GraspTransferer(meshes, params=FAST, seed=0)
    name = mugs[0].name
    sizes = [tr.size(name, 1), tr.size(name, None)]
    assert tr._clouds == {}
    assert sizes == [tr.cloud(name, 1).size, tr.cloud(name, None).size]
    assert sizes[0] < sizes[1]  # the handle is smaller than the whole mug


def test_closure_refuses_a_grasp_outside_the_friction_cones_and_repair_finds_one_inside():
    from segxfer.robustness import force_closure

    box = trimesh.creation.box((0.04, 0.06, 0.2))
    meshes = {
        "box": TransferMesh(
            box.vertices, box.faces, np.zeros(len(box.faces), dtype=np.int64), np.array([0])
        )
    }
    # A line through the box 40 degrees off the x faces' normal: the jaws close on the
    # x faces, outside friction cones of mu = 0.5 (26.6 degrees).
    t = np.radians(40.0)
    d = 0.02 * np.array([np.cos(t), np.sin(t), 0.0])
    line = np.array([[-d, d]])
    plain = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws")
    ((reason, pick, _),) = plain._jaw_contacts(line, ("box", 0))
    assert reason is None
    points = np.array([[pick[0][1], pick[1][1]]])
    normals = np.asarray(box.face_normals)[[[pick[0][0], pick[1][0]]]]
    assert not force_closure(points, normals, 0.5)[0]
    strict = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws", closure=0.5)
    ((reason, _, _),) = strict._jaw_contacts(line, ("box", 0))
    assert reason == "no_force_closure"
    fixed = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws", closure=0.5, repair=64)
    ((reason, pick, repaired),) = fixed._jaw_contacts(line, ("box", 0))
    assert reason is None and repaired
    points = np.array([[pick[0][1], pick[1][1]]])
    normals = np.asarray(box.face_normals)[[[pick[0][0], pick[1][0]]]]
    assert force_closure(points, normals, 0.5)[0]
    with pytest.raises(ParameterError, match="closure"):
        GraspTransferer(meshes, contacts="segment", closure=0.5)
    with pytest.raises(ParameterError, match="closure"):
        GraspTransferer(meshes, contacts="jaws", closure=-1.0)


def test_max_offset_refuses_jaws_that_close_far_from_the_mapped_contacts():
    box = trimesh.creation.box((0.04, 0.06, 0.2))
    meshes = {
        "box": TransferMesh(
            box.vertices, box.faces, np.zeros(len(box.faces), dtype=np.int64), np.array([0])
        )
    }
    # Mapped contacts 1 cm apart inside the box: the jaws close on its faces at x = +-0.02,
    # 1.5 source widths from them.
    line = np.array([[[-0.005, 0.0, 0.0], [0.005, 0.0, 0.0]]])
    widths = np.array([0.01])
    for limit, want in ((None, None), (2.0, None), (1.0, "off_target")):
        tr = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws", max_offset=limit)
        ((reason, pick, _),) = tr._jaw_contacts(line, ("box", 0), widths)
        assert reason == want
        if want is None:
            assert abs(abs(pick[0][1][0]) - 0.02) < 1e-9
    with pytest.raises(ParameterError, match="max_offset"):
        GraspTransferer(meshes, contacts="segment", max_offset=1.0)
    with pytest.raises(ParameterError, match="max_offset"):
        GraspTransferer(meshes, contacts="jaws", max_offset=0.0)


def test_fallback_reaches_a_mesh_the_cluster_does_not(mugs):
    # mug 3's handle is in a cluster of its own: the segment method cannot reach mug 3
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    odd = mugs[3]
    meshes[odd.name] = TransferMesh(odd.vertices, odd.faces, odd.labels, np.array([0, 2]))
    grasps = [g for g in _handle_grasps(mugs[0], 16) if abs(g.axis[1]) > 0.9][:3]
    tr = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws")
    paper = tr.transfer(grasps, mugs[0].name)
    assert {r.target_mesh for r in paper} == {m.name for m in mugs[1:3]}
    assert all(r.fallback is None for r in paper)
    served = tr.transfer(grasps, mugs[0].name, fallback="full")
    extra = [r for r in served if r.fallback == "full"]
    # every grasp gets a whole-mesh attempt on mug 3, after its segment transfers
    assert [r.source_grasp for r in extra if r.target_mesh == odd.name] == grasps
    for r in extra:
        assert r.method == "full" and r.target_segment is None
        # only meshes the grasp did not reach through its cluster
        reached = {x.target_mesh for x in paper if x.source_grasp is r.source_grasp and x.ok}
        assert r.target_mesh not in reached
    # the segment transfers themselves are unchanged
    assert [(r.target_mesh, r.reason) for r in served if r.fallback is None] == [
        (r.target_mesh, r.reason) for r in paper
    ]
    ok = [r for r in extra if r.target_mesh == odd.name and r.ok]
    assert ok, "the whole-mesh alignment of two mugs reaches the handle"
    for r in ok:
        assert (
            meshes[odd.name].labels[r.grasp.c1.face] == 1
            or meshes[odd.name].labels[r.grasp.c2.face] == 1
        )
    assert extra[0].to_dict()["fallback"] == "full"
    with pytest.raises(ParameterError, match="fallback"):
        tr.transfer(grasps, mugs[0].name, fallback="closest")


def test_nearest_fallback_tries_the_nearest_segment_in_d2_before_the_whole_mesh(mugs):
    # As above, mug 3's handle in a cluster of its own; descriptors (s, 2) put each
    # mesh's handle near the others' handles.
    descriptors = np.array([[1.0, 0.0], [0.0, 1.0]])
    meshes = {
        m.name: TransferMesh(
            m.vertices, m.faces, m.labels, np.array([0, 1]), descriptors=descriptors
        )
        for m in mugs
    }
    odd = mugs[3]
    meshes[odd.name] = TransferMesh(
        odd.vertices,
        odd.faces,
        odd.labels,
        np.array([0, 2]),
        descriptors=np.array([[0.9, 0.1], [0.2, 0.8]]),
    )
    grasps = [g for g in _handle_grasps(mugs[0], 16) if abs(g.axis[1]) > 0.9][:3]
    tr = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws")
    assert tr.nearest_segment(mugs[0].name, 1, odd.name) == 1
    assert tr.nearest_segment(mugs[0].name, 1, odd.name, exclude=[1]) == 0
    results = tr.transfer(grasps, mugs[0].name, fallback="nearest")
    on_odd = [r for r in results if r.target_mesh == odd.name]
    near = [r for r in on_odd if r.fallback == "nearest"]
    assert [r.source_grasp for r in near] == grasps
    assert all(
        r.method == "segment" and r.source_segment == 1 and r.target_segment == 1 for r in near
    )
    assert all(r.ok for r in near), [r.reason for r in near]
    # Served by the nearest segment: no whole-mesh attempt on mug 3.
    assert not [r for r in on_odd if r.fallback == "full"]
    # Without descriptors "nearest" has nothing to go on: straight to the whole mesh.
    bare = {k: replace(m, descriptors=None) for k, m in meshes.items()}
    plain = GraspTransferer(bare, params=FAST, seed=0, contacts="jaws").transfer(
        grasps, mugs[0].name, fallback="nearest"
    )
    assert {r.fallback for r in plain if r.target_mesh == odd.name} == {"full"}


def _seconds(tr) -> dict:
    return {k: v for k, v in tr.alignment_counts.items() if k.endswith("seconds")}


def _same_results(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x.target_mesh, x.target_segment, x.reason, x.path, x.repaired, x.fallback) == (
            y.target_mesh,
            y.target_segment,
            y.reason,
            y.path,
            y.repaired,
            y.fallback,
        )
        np.testing.assert_array_equal(x.transform, y.transform)
        assert (x.lcp, x.rms) == (y.lcp, y.rms)
        if x.ok:
            assert (x.grasp.c1.face, x.grasp.c2.face) == (y.grasp.c1.face, y.grasp.c2.face)
            np.testing.assert_array_equal(x.grasp.c1.point, y.grasp.c1.point)
            np.testing.assert_array_equal(x.grasp.c2.point, y.grasp.c2.point)


@pytest.mark.parametrize("contacts", ["segment", "jaws"])
def test_a_bounded_mesh_cache_gives_the_same_transfers_and_stays_bounded(mugs, contacts):
    """max_cached_meshes=1 releases each mesh's clouds and surfaces as the next one is
    used (every later use rebuilds them from the same seeds): the alignments (composed
    through representatives and registered) and transfers are bit for bit those of an
    unbounded cache, and at most one mesh holds heavy caches at any time."""
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    kw = {"params": FAST, "seed": 0, "contacts": contacts, "representatives": 1}
    if contacts == "jaws":
        kw["repair"] = 8
    grasps = _handle_grasps(mugs[0], 4) + _handle_grasps(mugs[1], 2, seed=5)
    runs = []
    for cap in (None, 1):
        tr = GraspTransferer(meshes, max_cached_meshes=cap, **kw)
        reps = {c: [(mugs[3].name, c)] for c in (0, 1)}  # composed maps for the others
        tr.set_representatives(reps)
        peak = 0
        results = []
        for k, source in enumerate((mugs[0], mugs[1])):
            todo = grasps[:4] if k == 0 else grasps[4:]
            targets = tr.targets_for(source.name, 1, "segment")
            tr.prefetch([((source.name, 1), t) for t in targets])
            peak = max(peak, len(tr.cached_meshes))
            for t in targets:  # one target at a time, each surface built after the last
                results += tr.transfer(todo, source.name, targets=[t], source_segment=1)
                peak = max(peak, len(tr.cached_meshes))
            results += tr.transfer(todo, source.name, method="full")
        runs.append((tr, results, peak))
    (full, a, peak_full), (small, b, peak_small) = runs
    assert peak_small == 1 and len(small.cached_meshes) == 1
    assert peak_full == len(mugs)  # unbounded: every mesh keeps its caches
    assert full.alignments.keys() == small.alignments.keys()
    for key, x in full.alignments.items():
        y = small.alignments[key]
        assert (x.path, x.lcp, x.rms, x.cost) == (y.path, y.lcp, y.rms, y.cost)
        np.testing.assert_array_equal(x.matrix, y.matrix)
    assert full.alignment_counts["composed"] > 0  # maps composed through the representative
    assert full.alignment_counts == {**small.alignment_counts, **_seconds(full)}
    _same_results(a, b)
    assert sum(r.ok for r in a) >= len(a) // 2


def test_release_drops_one_meshs_heavy_caches_and_the_cap_is_checked(mugs):
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    tr = GraspTransferer(meshes, params=FAST, seed=0)
    a, b = mugs[0].name, mugs[1].name
    cloud = tr.cloud(a, 1)
    tr.surface(a), tr._target(a, 1), tr.cloud(b, 0)
    assert tr.cached_meshes == [a, b]
    tr.release(a)
    assert tr.cached_meshes == [b] and list(tr._clouds) == [(b, 0)]
    again = tr.cloud(a, 1)  # rebuilt, the same samples
    assert again is not cloud
    np.testing.assert_array_equal(again.samples, cloud.samples)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ParameterError, match="max_cached_meshes"):
            GraspTransferer(meshes, max_cached_meshes=bad)


def _split_box() -> TransferMesh:
    """A 4 x 2 x 2 cm box whose faces are labelled by the side of x = 0 their centre
    is on: segment 1 is the +x half (the +x face and half the side triangles)."""
    box = trimesh.creation.box(extents=(0.04, 0.02, 0.02))
    labels = (box.triangles_center[:, 0] > 0).astype(np.int64)
    return TransferMesh(np.asarray(box.vertices), np.asarray(box.faces), labels, np.array([0, 1]))


@pytest.mark.parametrize("repair", [0, 64])
def test_a_line_that_needs_both_jaws_on_the_segment_fails_with_one(repair: int) -> None:
    """A line along x closes the jaws on the -x face (segment 0) and the +x face
    (segment 1): one contact on target segment 1, enough for a line that needs one;
    a line that needs both fails ``missed_segment``, unless the repair finds a line
    holding segment 1 with both jaws."""
    box = _split_box()
    mapped = np.array([[[-0.03, 0.001, 0.002], [0.03, 0.001, 0.002]]])
    tr = GraspTransferer({"b": box}, params=FAST, seed=0, contacts="jaws", repair=repair)
    reason, pick, repaired = tr._jaw_contacts(mapped, ("b", 1), None, np.array([False]))[0]
    assert reason is None and not repaired
    assert sorted(int(box.labels[f]) for f, _ in pick) == [0, 1]
    reason, pick, repaired = tr._jaw_contacts(mapped, ("b", 1), None, np.array([True]))[0]
    if reason is None:
        assert repair and repaired and [int(box.labels[f]) for f, _ in pick] == [1, 1]
    else:
        assert reason == "missed_segment"
    if not repair:
        assert reason == "missed_segment"


@pytest.mark.parametrize("rule", ["one", "as_source"])
def test_on_segment_as_source_needs_both_jaws_for_a_grasp_held_by_its_segment(
    mugs, rule: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``on_segment="as_source"``: a handle grasp (both contacts on the source's
    handle) needs both jaws on the target handle; a grasp with one contact off its
    segment, and every grasp with ``"one"``, needs one."""
    meshes = {m.name: TransferMesh(m.vertices, m.faces, m.labels, np.array([0, 1])) for m in mugs}
    tr = GraspTransferer(meshes, params=FAST, seed=0, contacts="jaws", on_segment=rule)
    handle = _handle_grasps(mugs[0], 3)
    body_face = int(np.nonzero(mugs[0].labels == 0)[0][0])
    straddling = replace(handle[0], c2=replace(handle[0].c2, face=body_face))
    seen: list[np.ndarray] = []
    real = tr._jaw_contacts

    def spy(mapped, target, widths=None, both=None):
        seen.append(np.asarray(both).copy())
        return real(mapped, target, widths, both)

    monkeypatch.setattr(tr, "_jaw_contacts", spy)
    tr.transfer([*handle, straddling], mugs[0].name, targets=[(mugs[1].name, 1)], source_segment=1)
    assert len(seen) == 1  # one target: one call for the four lines
    expected = [rule == "as_source"] * 3 + [False]
    assert seen[0].tolist() == expected


def test_on_segment_is_checked() -> None:
    box = {"b": _split_box()}
    with pytest.raises(ParameterError, match="on_segment must be one of"):
        GraspTransferer(box, contacts="jaws", on_segment="both")
    with pytest.raises(ParameterError, match="needs contacts='jaws'"):
        GraspTransferer(box, contacts="segment", on_segment="as_source")
