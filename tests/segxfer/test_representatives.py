"""Linear alignment work (segxfer.representatives): medoids, the pairs registered, maps
composed through a representative, and the direct registration when one scores low."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from segxfer.alignment import (
    Alignment,
    AlignmentParams,
    Whitening,
    refine_map,
    score_map,
    segment_cloud,
)
from segxfer.datasets.synthetic import make_category
from segxfer.errors import ParameterError
from segxfer.representatives import (
    compose,
    composed_alignment,
    medoids,
    representative_pairs,
    route_maps,
)
from segxfer.transfer import GraspTransferer, TransferMesh

FAST = AlignmentParams(super4pcs=False)


def _affine(rng: np.random.Generator) -> np.ndarray:
    """A random proper affine map (4, 4): rotation, stretch, translation."""
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix() @ np.diag(rng.uniform(0.7, 1.4, 3))
    m[:3, 3] = rng.normal(size=3)
    return m


def _alignment(matrix: np.ndarray) -> Alignment:
    w = Whitening(np.zeros(3), np.eye(3), np.ones(3))
    return Alignment(matrix, np.eye(3), w, w, 1.0, 0.0, 0.0, "frame", 0.0)


def _rigid(rng: np.random.Generator) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.normal(scale=0.05, size=3)
    return m


def _copies(n: int, seed: int = 0) -> tuple[dict, list[np.ndarray]]:
    """``n`` rigidly moved copies of one synthetic mug (body segment 0 in cluster 0,
    handle 1 in cluster 1) and the motion of each copy (4, 4)."""
    shape = make_category("mug", 1, seed=seed, target_faces=1200)[0]
    rng = np.random.default_rng(seed)
    meshes, motions = {}, []
    for i in range(n):
        m = np.eye(4) if i == 0 else _rigid(rng)
        v = shape.vertices @ m[:3, :3].T + m[:3, 3]
        meshes[i] = TransferMesh(v, shape.faces, shape.labels, np.array([0, 1]))
        motions.append(m)
    return meshes, motions


# --------------------------------------------------------------------------- composition


def test_composing_known_maps_is_their_product_and_maps_points_in_sequence() -> None:
    rng = np.random.default_rng(3)
    a_sr, a_rt = _affine(rng), _affine(rng)
    product = compose(_alignment(a_sr), _alignment(a_rt))
    assert np.allclose(product, a_rt @ a_sr)
    points = rng.normal(size=(50, 3))
    two_steps = _alignment(a_rt).map_points(_alignment(a_sr).map_points(points))
    assert np.allclose(_alignment(product).map_points(points), two_steps)
    # The direct map between the ends of two known motions is what the composition gives.
    m_s, m_t, m_r = _affine(rng), _affine(rng), _affine(rng)
    direct = m_t @ np.linalg.inv(m_s)
    via = compose(_alignment(m_r @ np.linalg.inv(m_s)), _alignment(m_t @ np.linalg.inv(m_r)))
    assert np.allclose(via, direct)


def test_a_composed_map_between_moved_copies_recovers_their_motion() -> None:
    meshes, motions = _copies(5)
    tr = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    tr.set_representatives({0: [(0, 0), (1, 0)], 1: [(0, 1), (1, 1)]})
    source, target = (3, 1), (4, 1)  # two handles, neither a representative
    assert tr.composable(source, target)
    a = tr.alignment(source, target)
    # Composed through a representative, or a flip of the pair's own frames when that
    # fits as well (rigid copies: the flips are exact too, and preferred).
    assert (a.path, a.via in {(0, 1), (1, 1)}) in {("composed", True), ("flip", False)}
    truth = motions[4] @ np.linalg.inv(motions[3])
    handle = meshes[3].vertices[np.unique(meshes[3].faces[meshes[3].labels == 1])]
    err = np.linalg.norm(a.map_points(handle) - (handle @ truth[:3, :3].T + truth[:3, 3]), axis=1)
    size = np.linalg.norm(handle - handle.mean(0), axis=1).max()
    assert err.max() < 0.05 * size
    assert a.lcp > 0.9
    counts = tr.alignment_counts
    # Two routes (through each representative), each leg registered both ways (four
    # registrations a route), one composed map.
    assert (counts["registered"], counts["composed"], counts["direct_after_composed"]) == (8, 1, 0)


def test_the_lowest_ranked_candidate_wins_and_broken_routes_are_skipped() -> None:
    meshes, motions = _copies(4)
    tr = GraspTransferer(meshes, params=FAST, seed=0, alignment_pairs="all")
    s, t, r1, r2 = (2, 1), (3, 1), (0, 1), (1, 1)
    good = (r1, tr.alignment(s, r1), tr.alignment(r1, t))
    wrong = _alignment(np.diag([1.0, -1.0, -1.0, 1.0]))  # turned half a turn: misplaced
    bad = (r2, tr.alignment(s, r2), wrong)
    failed = (r2, tr.alignment(s, r2), replace(tr.alignment(r2, t), path="none"))
    src, tgt = tr.cloud(*s), tr.cloud(*t)
    # Every candidate refined (no LCP reaches 1.01): the winner is the least cost, a
    # composed map's cost counted (1 + frame_preference) times.
    a = composed_alignment(src, tgt, [bad, good], FAST, min_lcp=1.01)
    ranks = {}
    for via, first, second in (bad, good):
        m = refine_map(src, tgt, compose(first, second), FAST)
        ranks[via] = score_map(src, tgt, m, FAST.delta)[2] * (1 + FAST.frame_preference)
    assert a.via != r2  # the misplaced route loses
    if a.path == "composed":
        assert a.cost * (1 + FAST.frame_preference) == pytest.approx(min(ranks.values()))
    truth = motions[3] @ np.linalg.inv(motions[2])
    pts = src.samples
    err = np.linalg.norm(a.map_points(pts) - (pts @ truth[:3, :3].T + truth[:3, 3]), axis=1)
    assert err.max() < 0.05 * src.size and a.lcp > 0.9
    # Stopping at the first good candidate gives the same winner here.
    b = composed_alignment(src, tgt, [bad, good], FAST, min_lcp=0.5)
    assert b.path == a.path and b.lcp > 0.9
    assert composed_alignment(src, tgt, [failed], FAST) is None


def test_a_route_gives_each_leg_from_both_registrations() -> None:
    rng = np.random.default_rng(4)
    m_s, m_r, m_t = _affine(rng), _affine(rng), _affine(rng)
    sr, rt = m_r @ np.linalg.inv(m_s), m_t @ np.linalg.inv(m_r)
    truth = m_t @ np.linalg.inv(m_s)
    a_sr, a_rt = _alignment(sr), _alignment(rt)
    a_rs, a_tr = _alignment(np.linalg.inv(sr)), _alignment(np.linalg.inv(rt))
    # Consistent registrations: all four products are the direct map.
    four = route_maps(("r", a_sr, a_rt, a_rs, a_tr))
    assert len(four) == 4 and all(np.allclose(m, truth) for m, _ in four)
    # Without the reverse registrations: the one product of the forward legs.
    (only,) = route_maps(("r", a_sr, a_rt))
    assert np.allclose(only[0], truth)
    # A failed leg drops the products through it; the inverse of the other way stays.
    failed = replace(a_sr, matrix=np.eye(4), path="none")
    two = route_maps(("r", failed, a_rt, a_rs, a_tr))
    assert len(two) == 2 and all(np.allclose(m, truth) for m, _ in two)
    assert route_maps(("r", failed, a_rt, replace(a_rs, path="none"), a_tr)) == []
    # The rotations compose the same way, an inverted leg's rotation transposed.
    turn = Rotation.from_rotvec([0.0, 0.0, 0.5]).as_matrix()
    a_rs_turned = replace(a_rs, rotation=turn)
    rotations = [r for _, r in route_maps(("r", failed, a_rt, a_rs_turned, None))]
    assert len(rotations) == 1 and np.allclose(rotations[0], turn.T)


def test_the_reverse_registrations_recover_a_partial_target_the_forward_ones_miss() -> None:
    """A target that is part of its representative's segment (a cropped handle): the
    pair's frames do not match, the forward legs are misplaced, and the maps recovered
    from the reverse registrations (r onto s, t onto r) compose to the true motion."""
    meshes, motions = _copies(3, seed=2)
    handle = np.flatnonzero(meshes[0].labels == 1)
    m = meshes[2]
    centres = m.vertices[m.faces[handle]].mean(axis=1)
    height = centres @ motions[2][:3, :3][:, 2]  # the handle's own vertical axis
    cropped = handle[height > np.median(height)]  # its upper half
    rng = np.random.default_rng
    src = segment_cloud(meshes[1].vertices, meshes[1].faces, handle, rng(1), 1500)
    tgt = segment_cloud(m.vertices, m.faces, cropped, rng(2), 1500)
    misplaced = _alignment(np.diag([1.0, -1.0, -1.0, 1.0]))
    exact_rs = _alignment(motions[1] @ np.linalg.inv(motions[0]))  # r (copy 0) onto s
    exact_tr = _alignment(motions[0] @ np.linalg.inv(motions[2]))  # t onto r
    truth = motions[2] @ np.linalg.inv(motions[1])
    # Unrefined, so the candidates' own maps are compared (the ICP is tested elsewhere).
    plain = replace(FAST, refine=False)
    forward = composed_alignment(src, tgt, [("r", misplaced, misplaced)], plain, min_lcp=1.01)
    both = composed_alignment(
        src, tgt, [("r", misplaced, misplaced, exact_rs, exact_tr)], plain, min_lcp=1.01
    )
    # The inverses of the two reverse registrations compose to the true motion, and win.
    assert both.path == "composed" and both.via == "r"
    assert np.allclose(both.matrix, truth)
    assert both.cost < forward.cost
    # Without them: a flip of the pair's frames or the misplaced product, not the motion.
    assert not np.allclose(forward.matrix, truth, atol=0.05)
    assert forward.lcp < both.lcp


def test_a_flip_of_the_frames_wins_over_a_route_as_good() -> None:
    meshes, _ = _copies(4)
    tr = GraspTransferer(meshes, params=FAST, seed=0, alignment_pairs="all")
    s, t, r = (2, 1), (3, 1), (0, 1)
    route = (r, tr.alignment(s, r), tr.alignment(r, t))
    a = composed_alignment(tr.cloud(*s), tr.cloud(*t), [route], FAST, min_lcp=0.5)
    # Rigid copies: a flip fits exactly, and a registration prefers the flips.
    assert a.path == "flip" and a.via is None and a.lcp > 0.9


def test_a_composed_map_below_the_threshold_is_registered_directly() -> None:
    meshes, _ = _copies(4)
    reps = {0: [(0, 0)], 1: [(0, 1)]}
    low = GraspTransferer(meshes, params=FAST, seed=0, representatives=1, compose_min_lcp=0.0)
    low.set_representatives(reps)
    composed = low.alignment((2, 1), (3, 1))
    assert composed.path in ("composed", "flip")
    # No composed map reaches an LCP above 1: the pair is registered, and the better
    # (lower cost) of the two maps is kept.
    strict = GraspTransferer(meshes, params=FAST, seed=0, representatives=1, compose_min_lcp=1.0)
    strict.set_representatives(reps)
    if composed.lcp >= 1.0:
        pytest.skip("the composed map put every sample within delta")
    kept = strict.alignment((2, 1), (3, 1))
    counts = strict.alignment_counts
    assert counts["direct_after_composed"] == 1 and counts["composed"] == 0
    assert counts["registered"] == 5  # the route's four registrations, then the pair itself
    direct = GraspTransferer(meshes, params=FAST, seed=0, alignment_pairs="all")
    registered = direct.alignment((2, 1), (3, 1))
    assert kept.cost == min(registered.cost, composed.cost)
    assert kept.path == (composed.path if composed.cost < registered.cost else registered.path)


def test_prefetch_composes_what_lazy_calls_compose() -> None:
    meshes, _ = _copies(5, seed=1)
    reps = {0: [(0, 0), (1, 0)], 1: [(0, 1), (1, 1)]}
    pairs = [((s, 1), (t, 1)) for s in range(5) for t in range(5) if s != t]
    lazy = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    lazy.set_representatives(reps)
    eager = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    eager.set_representatives(reps)
    computed = eager.prefetch(pairs)
    assert computed == eager.alignment_counts["registered"]
    fanned = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    fanned.set_representatives(reps)
    assert fanned.prefetch(pairs, n_jobs=2) == computed  # registrations in workers
    for pair in pairs:
        a, b, c = lazy.alignment(*pair), eager.alignment(*pair), fanned.alignment(*pair)
        assert a.path == b.path == c.path
        assert np.allclose(a.matrix, b.matrix) and np.allclose(a.matrix, c.matrix)


# --------------------------------------------------------------------------- pairs and medoids


def test_an_unaligned_target_is_registered_directly_and_an_aligned_one_composed() -> None:
    """``prefetch(direct_when_unaligned=True)``: a target with none of its
    registrations to or from the representatives cached gets its pair registered
    directly (one registration, not the route's legs); once they are cached, the
    pair is composed exactly as without the option."""
    meshes, _ = _copies(5, seed=1)
    reps = {0: [(0, 0), (1, 0)], 1: [(0, 1), (1, 1)]}
    pairs = [((2, 1), (t, 1)) for t in (3, 4)]  # neither end a representative
    fresh = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    fresh.set_representatives(reps)
    assert not any(fresh.target_aligned(*p) for p in pairs)
    assert fresh.prefetch(pairs, direct_when_unaligned=True) == 2  # no legs at all
    counts = fresh.alignment_counts
    assert (counts["direct_unaligned"], counts["composed"], counts["registered"]) == (2, 0, 2)
    assert set(fresh.alignments) == set(pairs)
    assert all(fresh.alignments[p].path not in ("composed", "flip") for p in pairs)
    direct = GraspTransferer(meshes, params=FAST, seed=0, alignment_pairs="all")
    for pair in pairs:  # what the every-pair mode registers for the pair
        assert np.allclose(fresh.alignments[pair].matrix, direct.alignment(*pair).matrix)

    # Target 4 aligned (its legs cached, as the category's alignment job stores them):
    # composed, the same map as a transferer that composes every pair gives.
    aligned = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    aligned.set_representatives(reps)
    composing = GraspTransferer(meshes, params=FAST, seed=0, representatives=2)
    composing.set_representatives(reps)
    aligned.prefetch(aligned.registration_pairs([(4, 1)]))
    assert [aligned.target_aligned(*p) for p in pairs] == [False, True]
    before = aligned.alignment_counts["registered"]
    aligned.prefetch(pairs, direct_when_unaligned=True)
    counts = aligned.alignment_counts
    assert counts["direct_unaligned"] == 1  # target 3 only
    # Target 3's pair, and the source's own legs for target 4's composition.
    assert counts["registered"] - before == 1 + len(aligned.registration_pairs([(2, 1)]))
    composing.prefetch(pairs)
    a, b = aligned.alignments[pairs[1]], composing.alignments[pairs[1]]
    assert a.path == b.path and np.allclose(a.matrix, b.matrix)
    assert aligned.target_aligned((0, 1), (1, 1))  # not composable: nothing to wait for


def _boxes(n: int) -> dict:
    """``n`` one-triangle-per-segment meshes, two segments each (clusters 0 and 1),
    descriptors spread along a line: enough to count pairs, nothing is registered."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    return {
        i: TransferMesh(
            v, f, np.array([0, 1]), np.array([0, 1]), descriptors=np.array([[i, 0.0], [i, 1.0]])
        )
        for i in range(n)
    }


@pytest.mark.parametrize("k", [1, 3])
def test_registered_pairs_grow_linearly_with_the_meshes(k: int) -> None:
    counts = {}
    for n in (4, 8, 16, 32):
        tr = GraspTransferer(_boxes(n), seed=0, representatives=k)
        pairs = tr.registration_pairs()
        # Per cluster: each representative to and from the n - 1 segments on other
        # meshes, the pairs between two representatives counted once per direction.
        assert len(pairs) == 2 * (2 * k * (n - 1) - k * (k - 1))
        reps = {c: set(tr.representatives_of(c)) for c in (0, 1)}
        assert all(s in reps[tr.cluster_of(s)] or t in reps[tr.cluster_of(s)] for s, t in pairs)
        assert all(tr.cluster_of(s) == tr.cluster_of(t) and s[0] != t[0] for s, t in pairs)
        counts[n] = len(pairs)
        every = GraspTransferer(_boxes(n), seed=0, alignment_pairs="all").registration_pairs()
        assert len(every) == 2 * n * (n - 1)
    # Linear: doubling the meshes (about) doubles the registrations.
    assert counts[32] - counts[16] == 2 * (counts[16] - counts[8])


def test_pairs_of_given_segments_only_pair_them_with_the_representatives() -> None:
    tr = GraspTransferer(_boxes(8), seed=0, representatives=2)
    new = [(7, 0), (7, 1)]
    pairs = tr.registration_pairs(new)
    reps = set(tr.representatives_of(0)) | set(tr.representatives_of(1))
    assert (7, 0) not in reps  # the medoids sit in the middle of the line
    assert len(pairs) == 2 * 2 * 2
    assert {frozenset(p) for p in pairs} == {
        frozenset((s, r)) for s in new for r in reps if tr.cluster_of(r) == s[1]
    }
    assert representative_pairs(new, []) == []


def test_medoids_are_central_deterministic_and_on_distinct_meshes() -> None:
    X = np.array([[0.0], [1.0], [2.0], [3.0], [4.0], [10.0], [11.0], [12.0]])
    rng = np.random.default_rng
    assert medoids(X, 1, rng(0)).tolist() == [3]  # least sum of distances
    two = medoids(X, 2, rng(0))
    assert sorted(two.tolist()) == [2, 6]  # one per group, each its group's centre
    assert medoids(X, 2, rng(5)).tolist() == two.tolist()
    # Rows 2 and 6 on one mesh: at most one of them.
    mesh = np.array([0, 1, 2, 3, 4, 5, 2, 7])
    picked = medoids(X, 2, rng(0), mesh_index=mesh)
    assert len(set(mesh[picked])) == 2
    # More medoids than meshes: one per mesh; non-finite rows never chosen.
    assert len(medoids(X, 5, rng(0), mesh_index=np.array([0, 0, 0, 1, 1, 1, 1, 1]))) == 2
    bad = X.copy()
    bad[3] = np.inf
    assert 3 not in medoids(bad, 3, rng(0)).tolist()
    # A large cluster: medoids drawn from a seeded sample of candidates.
    big = np.random.default_rng(1).normal(size=(600, 4))
    a, b = medoids(big, 3, rng(7), max_candidates=50), medoids(big, 3, rng(7), max_candidates=50)
    assert a.tolist() == b.tolist() and len(set(a.tolist())) == 3


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"alignment_pairs": "some"}, "alignment_pairs"),
        ({"representatives": 0}, "representatives"),
        ({"representatives": True}, "representatives"),
        ({"compose_min_lcp": 1.5}, "compose_min_lcp"),
    ],
)
def test_bad_settings_are_refused(kwargs: dict, words: str) -> None:
    with pytest.raises(ParameterError, match=words):
        GraspTransferer({}, **kwargs)
    with pytest.raises(ParameterError, match="count"):
        medoids(np.zeros((3, 2)), 0, np.random.default_rng(0))
