"""Stored segment-pair alignments: read them into a transferer, write new ones.

A :class:`~segxfer.transfer.GraspTransferer` keys a pair by ``((mesh id, segment
index), (mesh id, segment index))``; the table by segment ids and ``params_key``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterable, Mapping
from typing import Any

from sqlalchemy import select, tuple_
from sqlalchemy.orm import Session

from segxfer.alignment import Alignment
from segxfer.transfer import GraspTransferer
from segxferd.store.models import SegmentAlignment

__all__ = ["alignment_key", "load_alignments", "store_alignments"]

#: ``((mesh id, segment index), (mesh id, segment index))``, a transferer's pair key.
Pair = tuple[tuple[int, int], tuple[int, int]]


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
    found = 0
    ids = list(wanted)
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        rows = session.execute(
            select(
                SegmentAlignment.source_segment_id,
                SegmentAlignment.target_segment_id,
                SegmentAlignment.arrays,
            ).where(
                SegmentAlignment.params_key == key,
                tuple_(SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id).in_(
                    chunk
                ),
            )
        )
        for src_id, tgt_id, arrays in rows:
            source, target = wanted[(src_id, tgt_id)]
            transferer.set_alignment(source, target, Alignment.from_arrays(arrays))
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
        if s in segment_ids and t in segment_ids:
            items[(segment_ids[s], segment_ids[t])] = cached[(s, t)]
    if not items:
        return 0
    existing: set[tuple[int, int]] = set()
    ids = list(items)
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        existing.update(
            (int(a), int(b))
            for a, b in session.execute(
                select(
                    SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id
                ).where(
                    SegmentAlignment.params_key == key,
                    tuple_(
                        SegmentAlignment.source_segment_id, SegmentAlignment.target_segment_id
                    ).in_(chunk),
                )
            )
        )
    rows = [
        SegmentAlignment(
            source_segment_id=s,
            target_segment_id=t,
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
