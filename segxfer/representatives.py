"""Alignment work that grows linearly: register each segment to a few representatives
of its cluster and compose every other pair's map through them.

The paper registers every ordered pair of segments of a cluster (Section VI): for a
cluster of n segments that is n(n - 1) registrations, 1,168 for the 20 PSB cups and
about three million for a thousand meshes. Not in the paper: choose ``count``
representatives per cluster (medoids in D2 descriptor, :func:`medoids`), register
every segment ``s`` of the cluster to each representative ``r`` on another mesh and
each representative to it (``s -> r`` and ``r -> s``, :func:`representative_pairs`:
at most ``2 * count * n`` registrations), and give any other pair the composed map

    A_{s->t} = A_{r->t} ∘ A_{s->r}                                      (composition)

(the maps are affine 4 x 4 matrices, :attr:`segxfer.alignment.Alignment.matrix`, so
the composition is the matrix product :func:`compose`). Each leg is taken from its
registration and from the inverse of the registration the other way,
``A_{s->r} ≈ A_{r->s}^-1`` (both are registered): so each representative on neither
mesh gives up to four candidates (:func:`route_maps`), and the four sign flips of the
pair's own principal frames (a registration's first starts) four more; they are ranked as a registration
ranks its candidates, the best of each kind refined by the same ICP
(:func:`segxfer.alignment.refine_map`, when ``AlignmentParams.refine``) and scored by
the same LCP score (:func:`segxfer.alignment.score_map`), the others too only when
the winner scores low (:func:`composed_alignment`). When the winner's LCP is below ``min_lcp`` the pair is
registered directly instead (:class:`segxfer.transfer.GraspTransferer` does that and
keeps the better of the two maps).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Hashable, Sequence

import numpy as np

from segxfer.alignment import (
    Alignment,
    AlignmentParams,
    SegmentCloud,
    _whitened_maps,
    frame_rotations,
    refine_map,
    score_map,
)
from segxfer.errors import ParameterError

__all__ = [
    "ALIGNMENT_PAIRS",
    "DEFAULT_COMPOSE_MIN_LCP",
    "DEFAULT_REPRESENTATIVES",
    "MAX_CANDIDATES",
    "compose",
    "composed_alignment",
    "descriptor_distances",
    "medoids",
    "representative_pairs",
    "route_maps",
]

log = logging.getLogger(__name__)

#: Which segment pairs are registered (``GraspTransferer(alignment_pairs=...)``):
#: ``"all"`` every pair a transfer needs (the paper's), ``"representatives"`` only
#: pairs with a representative of the cluster, the others composed through them.
ALIGNMENT_PAIRS = ("all", "representatives")

#: Representatives per cluster. Three: a pair whose segments sit on two of the
#: representatives' meshes still has one on a third mesh to compose through.
DEFAULT_REPRESENTATIVES = 3

#: A composed map scoring an LCP below this is replaced by a direct registration:
#: :attr:`segxfer.alignment.AlignmentParams.min_lcp`'s default, the score below which a
#: registration itself reports no alignment. Composed and direct maps of the same
#: PSB pairs score alike (mean LCP 0.648 vs 0.653 on 24 cup pairs, 0.679 vs 0.675 on
#: 24 airplane pairs, composed through the routes alone), and a pair composing
#: between 0.3 and 0.5 is mostly one whose registration scores as low; at 0.3, 91 of
#: the ~8,100 maps the nine-category experiment composed were registered again
#: (BENCHMARKS.md, "Linear alignment through representatives").
DEFAULT_COMPOSE_MIN_LCP = 0.3

#: Medoid candidates drawn per cluster at most (:func:`medoids`): the distance matrix
#: is (n, candidates), linear in the cluster's size.
MAX_CANDIDATES = 256


def descriptor_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between descriptor rows.

    Parameters
    ----------
    a : (n, d) float64
    b : (m, d) float64

    Returns
    -------
    (n, m) float64
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    sq = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(sq, 0.0))


def medoids(
    descriptors: np.ndarray,
    count: int,
    rng: np.random.Generator,
    mesh_index: np.ndarray | None = None,
    max_candidates: int = MAX_CANDIDATES,
) -> np.ndarray:
    """``count`` medoids of a cluster's segments in descriptor space, on distinct meshes.

    k-medoids: the greedy BUILD step (first the segment nearest all others in sum of
    distances, then each time the one lowering that sum the most), then alternating
    assignment and re-centring until the medoids stop changing (at most 20 rounds).
    Medoids are drawn from at most ``max_candidates`` segments (chosen with ``rng``
    when the cluster is larger), so the work is linear in the cluster's size; ties go
    to the lowest index.

    Parameters
    ----------
    descriptors : (n, d) float64
        D2 descriptors (:mod:`segxfer.d2`) of the cluster's segments; rows with a
        non-finite value are never chosen.
    count : int
        Medoids wanted (fewer come back when fewer meshes or segments are available).
    rng : numpy.random.Generator
        Draws the candidates of a large cluster.
    mesh_index : (n,) int64, optional
        Mesh of each segment: at most one medoid per mesh (default: all distinct).
    max_candidates : int

    Returns
    -------
    (k,) int64
        Row indices of the medoids, k <= count, in the order chosen.
    """
    if not (isinstance(count, (int, np.integer)) and count >= 1):
        raise ParameterError(f"count must be an integer >= 1, got {count!r}")
    if not (isinstance(max_candidates, (int, np.integer)) and max_candidates >= 1):
        raise ParameterError(f"max_candidates must be an integer >= 1, got {max_candidates!r}")
    X = np.asarray(descriptors, dtype=np.float64)
    if X.ndim != 2:
        raise ParameterError(f"descriptors must be an (n, d) array, got shape {X.shape}")
    n = len(X)
    meshes = np.arange(n) if mesh_index is None else np.asarray(mesh_index, dtype=np.int64)
    if meshes.shape != (n,):
        raise ParameterError(f"mesh_index must have shape ({n},), got {meshes.shape}")
    good = np.flatnonzero(np.isfinite(X).all(axis=1))
    if len(good) == 0:
        return np.zeros(0, dtype=np.int64)
    cand = good if len(good) <= max_candidates else np.sort(rng.choice(good, max_candidates, False))
    D = descriptor_distances(X[good], X[cand])  # (g, c)
    chosen = _build(D, meshes[cand], count)
    for _ in range(20):
        new = _recentre(D, meshes[cand], chosen)
        if new == chosen:
            break
        chosen = new
    return cand[np.asarray(chosen, dtype=np.int64)]


def _build(D: np.ndarray, cand_mesh: np.ndarray, count: int) -> list[int]:
    """BUILD of k-medoids on distances ``D (g, c)`` to the candidates; one per mesh."""
    chosen: list[int] = []
    nearest = np.full(D.shape[0], np.inf)
    for _ in range(count):
        allowed = ~np.isin(cand_mesh, cand_mesh[chosen]) if chosen else np.ones(D.shape[1], bool)
        if not allowed.any():
            break
        total = np.minimum(nearest[:, None], D).sum(axis=0)
        total[~allowed] = np.inf
        j = int(np.argmin(total))
        chosen.append(j)
        nearest = np.minimum(nearest, D[:, j])
    return chosen


def _recentre(D: np.ndarray, cand_mesh: np.ndarray, chosen: list[int]) -> list[int]:
    """One alternating round: assign every segment to its nearest medoid, then move each
    medoid to the candidate of its group with the least sum of distances to the group
    (on a mesh no other medoid holds)."""
    assign = np.argmin(D[:, chosen], axis=1)
    out = list(chosen)
    for k in range(len(chosen)):
        members = assign == k
        others = [out[i] for i in range(len(out)) if i != k]
        allowed = ~np.isin(cand_mesh, cand_mesh[others]) if others else np.ones(D.shape[1], bool)
        cost = D[members].sum(axis=0)
        cost[~allowed] = np.inf
        best = int(np.argmin(cost))
        # Keep the current medoid on ties, so the rounds terminate.
        if cost[best] < cost[out[k]]:
            out[k] = best
    return out


def representative_pairs(
    members: Sequence[tuple[Hashable, int]], representatives: Sequence[tuple[Hashable, int]]
) -> list[tuple[tuple, tuple]]:
    """The registrations of a cluster: every member to and from each representative
    on another mesh.

    Parameters
    ----------
    members : sequence of (mesh, segment)
        The cluster's segments (representatives included).
    representatives : sequence of (mesh, segment)

    Returns
    -------
    list of ((mesh, segment), (mesh, segment))
        ``(s, r)`` and ``(r, s)`` for each member ``s`` and representative ``r`` with
        ``s[0] != r[0]``, without repeats (two representatives give their pair once
        per direction): at most ``2 * len(representatives) * len(members)``.
    """
    out = []
    for r in representatives:
        for s in members:
            if s[0] != r[0]:
                out += [(s, r), (r, s)]
    return list(dict.fromkeys(out))


def compose(first: Alignment, second: Alignment) -> np.ndarray:
    """(4, 4) float64 ``second.matrix @ first.matrix``: the map of ``first`` (s -> r)
    followed by ``second`` (r -> t), i.e. ``A_{s->t} = A_{r->t} ∘ A_{s->r}``."""
    return np.asarray(second.matrix, dtype=np.float64) @ np.asarray(first.matrix, dtype=np.float64)


def route_maps(route: Sequence) -> list[tuple[np.ndarray, np.ndarray]]:
    """The composed candidates of one route: ``[(matrix (4, 4), rotation (3, 3)), ...]``.

    A route is ``(via, A_{s->r}, A_{r->t})`` or ``(via, A_{s->r}, A_{r->t}, A_{r->s},
    A_{t->r})``. Each leg ``s -> r`` and ``r -> t`` is taken from its own registration
    and, when given, from the inverse of the registration the other way
    (``A_{r->s}^-1``, ``A_{t->r}^-1``): up to four products, each from legs with
    ``ok`` alignments. The two registrations of a pair are not inverses of each
    other: an LCP counts the source's samples that land on the target, so a segment
    with more material than the representative can be fitted better by the
    representative registered into it than by itself registered onto the
    representative (a PSB teddy segment: LCP 0.55 onto a representative, 0.68 the
    other way; its composed maps 0.50-0.59 from the forward legs alone against
    0.57-0.73 for the pair's own registrations).
    """
    _, a, b, *reverse = route
    rs, tr_ = reverse if reverse else (None, None)
    firsts = [(np.asarray(a.matrix, dtype=np.float64), np.asarray(a.rotation))] if a.ok else []
    if rs is not None and rs.ok:
        firsts.append(_inverse(rs))
    seconds = [(np.asarray(b.matrix, dtype=np.float64), np.asarray(b.rotation))] if b.ok else []
    if tr_ is not None and tr_.ok:
        seconds.append(_inverse(tr_))
    return [(m2 @ m1, r2 @ r1) for m1, r1 in firsts for m2, r2 in seconds]


def _inverse(a: Alignment) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) inverse of an alignment's affine map and (3, 3) inverse of its rotation."""
    rotation = np.asarray(a.rotation, dtype=np.float64)
    return np.linalg.inv(np.asarray(a.matrix, dtype=np.float64)), rotation.T


def composed_alignment(
    src: SegmentCloud,
    tgt: SegmentCloud,
    routes: Sequence[tuple],
    params: AlignmentParams | None = None,
    min_lcp: float = 0.0,
) -> Alignment | None:
    """The best map of ``src`` onto ``tgt`` composed through a representative.

    Candidates: each route's composed maps (:func:`route_maps`: each leg from its
    registration, and from the inverse of the registration the other way when the
    route gives it) and, as a registration's frame path starts
    (:func:`segxfer.alignment.align_clouds`), the four sign flips of the pair's own
    principal frames (whitened maps, no search). They are ranked by their cost on
    ``params.score_points`` source samples, a composed map's cost counted
    ``1 + params.frame_preference`` times as a registration counts a start other
    than the flips; the best of each kind is refined by the same ICP as a
    registration's candidates (:func:`segxfer.alignment.refine_map`, when
    ``params.refine``), scored by the same LCP (:func:`segxfer.alignment.score_map`)
    and ranked again the same way. Only when the winner scores an LCP below
    ``min_lcp`` are the other candidates refined and scored too.

    Parameters
    ----------
    src, tgt : SegmentCloud
        The two segments' clouds (:meth:`segxfer.transfer.GraspTransferer.cloud`).
    routes : sequence of (via, A_{s->r}, A_{r->t}) or (via, A_{s->r}, A_{r->t}, A_{r->s}, A_{t->r})
        One per representative ``via``; legs with a failed alignment
        (``path == "none"``) are skipped.
    params : AlignmentParams, optional
        ``score_points``, ``frame_preference``, ``refine``, ``delta`` (the LCP inlier
        distance) and ``min_lcp`` (below it the result's path is ``"none"``).
    min_lcp : float
        The LCP the winner must reach for the other candidates to be skipped (the
        caller's threshold for registering the pair directly).

    Returns
    -------
    Alignment or None
        ``path="composed"`` and ``via`` the representative when a route wins,
        ``path="flip"`` (``via`` None) when a flip of the pair's frames does; scored
        like a direct registration. None when no route is usable.
    """
    params = params or AlignmentParams()
    start = time.perf_counter()
    composed = [(route[0], m, r) for route in routes for m, r in route_maps(route)]
    if not composed:
        return None
    flips = frame_rotations()
    maps = [m for _, m, _ in composed] + list(_whitened_maps(src, tgt, flips))
    rotations = [r for _, _, r in composed] + list(flips)
    vias = [via for via, _, _ in composed] + [None] * len(flips)
    weight = np.array([1.0 + params.frame_preference] * len(composed) + [1.0] * len(flips))
    quick = np.array([score_map(src, tgt, m, params.delta, params.score_points)[2] for m in maps])
    order = np.argsort(quick * weight, kind="stable").tolist()
    # The best composed map and the best flip first, then the rest if they score low.
    first = [
        next(k for k in order if vias[k] is not None),
        next(k for k in order if vias[k] is None),
    ]
    queue = first + [k for k in order if k not in first]
    best = None
    for n, k in enumerate(queue):
        matrix = refine_map(src, tgt, maps[k], params) if params.refine else maps[k]
        score = score_map(src, tgt, matrix, params.delta)
        rank = score[2] * weight[k]
        if best is None or rank < best[0]:
            best = (rank, k, score, matrix)
        if n >= 1 and best[2][0] >= min_lcp:
            break
    _, k, (lcp, rms, cost), matrix = best
    path = "composed" if vias[k] is not None else "flip"
    return Alignment(
        matrix=matrix,
        rotation=np.asarray(rotations[k], dtype=np.float64),
        source=src.whitening,
        target=tgt.whitening,
        lcp=lcp,
        rms=rms,
        cost=cost,
        path=path if lcp >= params.min_lcp else "none",
        seconds=time.perf_counter() - start,
        via=vias[k],
    )
