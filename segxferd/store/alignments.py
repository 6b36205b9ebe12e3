"""Stored segment-pair alignments and cluster representatives: read them into a
transferer, write new ones.

A :class:`~segxfer.transfer.GraspTransferer` keys a pair by ``((mesh id, segment
index), (mesh id, segment index))``; the table by segment ids and ``params_key``.
Whole-mesh pairs (the fallback transfer's ``((mesh id, None), (mesh id, None))``)
are stored in ``mesh_alignments`` by mesh ids and the same ``params_key``
(:func:`load_mesh_alignments`, :func:`store_mesh_alignments`).
A composed map (``path == "composed"``, :mod:`segxfer.representatives`) is stored
like a registration with the representative it went through (``via_segment_id``),
a pair's own frame flip that beat them (``path == "flip"``) without one; a
transferer registering every pair (``alignment_pairs="all"``) reads neither.

Representatives (``Segment.representative``, the rank in the cluster) are chosen once
per cluster, over every segment of the cluster in the store
(:func:`choose_representatives`), so every job composes through the same ones
whichever meshes it loads, and a mesh added later is registered to them only.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from sqlalchemy import select, tuple_, update
from sqlalchemy.orm import Session

from segxfer.alignment import Alignment
from segxfer.representatives import medoids
from segxfer.transfer import GraspTransferer
from segxferd.store.models import (
    Cluster,
    MeshAlignment,
    Segment,
    SegmentAlignment,
    Segmentation,
)

__all__ = [
    "COMPOSED_PATHS",
    "alignment_key",
    "apply_representatives",
    "choose_representatives",
    "load_alignments",
    "load_mesh_alignments",
    "load_representatives",
    "store_alignments",
    "store_mesh_alignments",
]

#: ``((mesh id, segment index), (mesh id, segment index))``, a transferer's pair key.
Pair = tuple[tuple[int, int], tuple[int, int]]


#: Paths of the maps the composition step gives (no registration): skipped in "all" mode.
COMPOSED_PATHS = ("composed", "flip")


def alignment_key(transferer: GraspTransferer) -> str:
    """A short hash of what an alignment depends on besides the two segments: the
    alignment parameters, the cloud size and the seed of ``transferer``."""
    spec = {
        "params": dataclasses.asdict(transferer.params),
        "n_points": transferer.n_points,
        "seed": transferer.seed,
    }
    raw = json.dumps(spec, sort_keys=True, default=repr).encode()
    return hashlib.sha256(raw).hexdigest()[:32]


def load_alignments(
    session: Session,
    transferer: GraspTransferer,
    pairs: Iterable[Pair],
    segment_ids: Mapping[tuple[int, int], int],
) -> int:
    """Put the stored alignments of ``pairs`` into ``transferer``'s cache.

    ``segment_ids`` maps ``(mesh id, segment index)`` to the segment's row id.
    Returns how many were found.
    """
    wanted = {(segment_ids[s], segment_ids[t]): (s, t) for s, t in pairs}
    if not wanted:
        return 0
    key = alignment_key(transferer)
    key_of = {sid: k for k, sid in segment_ids.items()}
    found = 0
    ids = list(wanted)
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        query = select(
            SegmentAlignment.source_segment_id,
            SegmentAlignment.target_segment_id,
            SegmentAlignment.arrays,
            SegmentAlignment.via_segment_id,
        ).where(
            SegmentAlignment.params_key == key,
            tuple_(SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id).in_(
                chunk
            ),
        )
        if transferer.alignment_pairs == "all":  # registrations only: the paper's
            query = query.where(SegmentAlignment.path.not_in(COMPOSED_PATHS))
        for src_id, tgt_id, arrays, via_id in session.execute(query):
            source, target = wanted[(src_id, tgt_id)]
            alignment = Alignment.from_arrays(arrays)
            if via_id is not None:
                alignment = dataclasses.replace(alignment, via=key_of.get(int(via_id)))
            transferer.set_alignment(source, target, alignment)
            found += 1
    return found


def store_alignments(
    session: Session,
    transferer: GraspTransferer,
    segment_ids: Mapping[tuple[int, int], int],
    only: Iterable[Pair] | None = None,
) -> int:
    """Insert ``transferer``'s cached alignments (of ``only``, default all of them)
    that are not stored yet; pairs with a segment missing from ``segment_ids`` are
    skipped. Returns rows added (in the caller's transaction, flushed)."""
    key = alignment_key(transferer)
    cached = transferer.alignments
    pairs = list(cached) if only is None else [p for p in only if p in cached]
    items: dict[tuple[int, int], Any] = {}
    for s, t in pairs:
        a = cached[(s, t)]
        if a.path == "composed" and a.via not in segment_ids:
            continue  # its representative is not a stored segment: nothing to name
        if s in segment_ids and t in segment_ids:
            items[(segment_ids[s], segment_ids[t])] = a
    if not items:
        return 0
    existing = _stored_pairs(
        session,
        (SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id),
        SegmentAlignment.params_key == key,
        list(items),
    )
    rows = [
        SegmentAlignment(
            source_segment_id=s,
            target_segment_id=t,
            params_key=key,
            path=a.path,
            lcp=a.lcp if a.lcp == a.lcp else None,
            arrays=a.to_arrays(),
            via_segment_id=segment_ids.get(a.via) if a.via is not None else None,
        )
        for (s, t), a in items.items()
        if (s, t) not in existing
    ]
    session.add_all(rows)
    session.flush()
    return len(rows)


def _stored_pairs(
    session: Session, columns: tuple[Any, Any], where: Any, ids: list[tuple[int, int]]
) -> set[tuple[int, int]]:
    """Which ``(source id, target id)`` of ``ids`` already have a row: ``columns`` are
    the two id columns, ``where`` the parameter filter; asked 500 pairs at a time (an
    ``IN`` list that every backend takes)."""
    existing: set[tuple[int, int]] = set()
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        existing.update(
            (int(a), int(b))
            for a, b in session.execute(select(*columns).where(where, tuple_(*columns).in_(chunk)))
        )
    return existing


def _mesh_pairs(pairs: Iterable[tuple]) -> list[tuple[int, int]]:
    """The ``(source mesh id, target mesh id)`` of the whole-mesh pairs among ``pairs``."""
    return list(
        dict.fromkeys((int(s[0]), int(t[0])) for s, t in pairs if s[1] is None and t[1] is None)
    )


def load_mesh_alignments(
    session: Session, transferer: GraspTransferer, pairs: Iterable[tuple]
) -> int:
    """Put the stored whole-mesh alignments of ``pairs`` (``((mesh id, None), (mesh id,
    None))``; other pairs are ignored) into ``transferer``'s cache. Returns how many
    were found."""
    wanted = _mesh_pairs(pairs)
    if not wanted:
        return 0
    key = alignment_key(transferer)
    found = 0
    for start in range(0, len(wanted), 500):
        chunk = wanted[start : start + 500]
        query = select(
            MeshAlignment.source_mesh_id, MeshAlignment.target_mesh_id, MeshAlignment.arrays
        ).where(
            MeshAlignment.params_key == key,
            tuple_(MeshAlignment.source_mesh_id, MeshAlignment.target_mesh_id).in_(chunk),
        )
        for src_id, tgt_id, arrays in session.execute(query):
            transferer.set_alignment(
                (int(src_id), None), (int(tgt_id), None), Alignment.from_arrays(arrays)
            )
            found += 1
    return found


def store_mesh_alignments(
    session: Session, transferer: GraspTransferer, pairs: Iterable[tuple]
) -> int:
    """Insert the cached whole-mesh alignments of ``pairs`` that are not stored yet
    (pairs not cached, or not whole-mesh, are skipped). Returns rows added (in the
    caller's transaction, flushed)."""
    key = alignment_key(transferer)
    cached = transferer.alignments
    items = {
        (s, t): cached[((s, None), (t, None))]
        for s, t in _mesh_pairs(pairs)
        if ((s, None), (t, None)) in cached
    }
    if not items:
        return 0
    existing = _stored_pairs(
        session,
        (MeshAlignment.source_mesh_id, MeshAlignment.target_mesh_id),
        MeshAlignment.params_key == key,
        list(items),
    )
    rows = [
        MeshAlignment(
            source_mesh_id=s,
            target_mesh_id=t,
            params_key=key,
            path=a.path,
            lcp=a.lcp if a.lcp == a.lcp else None,
            arrays=a.to_arrays(),
        )
        for (s, t), a in items.items()
        if (s, t) not in existing
    ]
    session.add_all(rows)
    session.flush()
    return len(rows)


def load_representatives(session: Session, category_id: int) -> dict[int, list[int]]:
    """``{cluster id: [segment id, ...]}``, each cluster's representatives by rank."""
    rows = session.execute(
        select(Segment.cluster_id, Segment.id)
        .join(Cluster, Cluster.id == Segment.cluster_id)
        .where(Cluster.category_id == category_id, Segment.representative.is_not(None))
        .order_by(Segment.cluster_id, Segment.representative, Segment.id)
    ).all()
    out: dict[int, list[int]] = {}
    for cluster_id, segment_id in rows:
        out.setdefault(int(cluster_id), []).append(int(segment_id))
    return out


def choose_representatives(
    session: Session,
    category_id: int,
    count: int,
    seed: int,
    clusters: Iterable[int] | None = None,
) -> dict[int, list[int]]:
    """Choose the representatives of the category's clusters that have none (of
    ``clusters``, default all): ``count`` medoids of the cluster's segments in D2
    descriptor, on distinct meshes (:func:`segxfer.representatives.medoids`, seeded by
    ``seed`` and the cluster id), written as ``Segment.representative`` ranks in the
    caller's transaction (flushed). Returns :func:`load_representatives` afterwards.
    """
    have = load_representatives(session, category_id)
    query = (
        select(Segment.cluster_id, Segment.id, Segmentation.mesh_id, Segment.descriptor)
        .join(Segmentation, Segmentation.id == Segment.segmentation_id)
        .join(Cluster, Cluster.id == Segment.cluster_id)
        .where(Cluster.category_id == category_id)
        .order_by(Segment.cluster_id, Segmentation.mesh_id, Segment.index)
    )
    if clusters is not None:
        query = query.where(Segment.cluster_id.in_(sorted({int(c) for c in clusters})))
    members: dict[int, list[tuple[int, int, np.ndarray]]] = {}
    for cluster_id, segment_id, mesh_id, descriptor in session.execute(query):
        if int(cluster_id) not in have:
            members.setdefault(int(cluster_id), []).append(
                (int(segment_id), int(mesh_id), np.asarray(descriptor, dtype=np.float64))
            )
    for cluster_id, rows in members.items():
        lengths = {len(d) for _, _, d in rows}
        width = max(lengths)
        X = np.stack([d if len(d) == width else np.full(width, np.inf) for _, _, d in rows])
        rng = np.random.default_rng([int(seed), int(cluster_id)])
        picked = medoids(X, count, rng, mesh_index=np.array([m for _, m, _ in rows]))
        for rank, i in enumerate(picked.tolist()):
            session.execute(
                update(Segment).where(Segment.id == rows[i][0]).values(representative=rank),
                execution_options={"synchronize_session": False},
            )
    session.flush()
    return load_representatives(session, category_id) if members else have


def apply_representatives(
    transferer: GraspTransferer,
    representatives: Mapping[int, list[int]],
    segment_ids: Mapping[tuple[int, int], int],
) -> None:
    """Give ``transferer`` the stored representatives (``{cluster id: [segment id]}``)
    of its clusters, as ``(mesh id, segment index)`` keys; representatives on meshes
    it does not hold are left out (their pairs then go direct)."""
    key_of = {sid: k for k, sid in segment_ids.items()}
    transferer.set_representatives(
        {c: [key_of[s] for s in ids if s in key_of] for c, ids in representatives.items()}
    )
