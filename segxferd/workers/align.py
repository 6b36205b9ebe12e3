"""The ``align_category`` job: register the segment pairs of each cluster, once.

Queued by ``segment_category`` when it writes a new segmentation. The rule "one
alignment per (source segment, target segment) pair, cached and reused for every grasp
on it" (docs/ARCHITECTURE.md, data flow step 3), done ahead of time: afterwards a new grasp is propagated without registering
anything (the pair alignments dominated propagation). Pairs already stored with the
same parameters are skipped, so a re-run adds nothing; propagation computes (and
stores) whatever is still missing, so nothing depends on this job having run.

A bulk job that yields: the pairs still missing are registered in chunks of about
:data:`CHUNK_SECONDS` of work each (:func:`chunk_size`, from the time per pair of the
chunk before), each chunk stored in its own transaction; when it starts, after
loading the category, before each chunk, and every :data:`ASK_SECONDS` within one
(after a pair), the job asks whether interactive work is queued (:meth:`~segxferd.workers.queue.JobContext.yield_to_interactive`) and if so
stores the pairs it has and gives its worker back: it is re-queued, the worker runs
the interactive job, then claims this one again, which loads what was stored and
goes on from there. It registers serially, asking as usual, until its fan-out
processes have started (:func:`~segxferd.workers.fanout.warm_fanout`): a resumed job
that waited for them could not ask meanwhile.

Which pairs (``params.transfer.alignment_pairs``, :mod:`segxfer.representatives`):
with ``"representatives"`` (the default) each cluster's representatives are chosen
once (:func:`segxferd.store.alignments.choose_representatives`) and every segment is
registered to and from each of them (linear in the segments); propagation composes
every other pair through them. With ``"all"`` every ordered same-cluster pair on
different meshes (:func:`cluster_pairs`, quadratic; the paper's).
"""

from __future__ import annotations

import logging
import time
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxfer.transfer import TransferMesh
from segxferd.settings import Settings
from segxferd.store.alignments import (
    apply_representatives,
    choose_representatives,
    load_alignments,
    store_alignments,
)
from segxferd.store.db import session_scope
from segxferd.store.jobs import AlignCategory
from segxferd.store.params import params_of
from segxferd.store.repo import get_category
from segxferd.store.segmentations import load_mesh_data, segment_id_map, segments_by_mesh
from segxferd.store.workflows import ensure_ready
from segxferd.workers.fanout import fanout, warm_fanout
from segxferd.workers.queue import JobContext, JobYielded

__all__ = ["CHUNK_SECONDS", "FIRST_CHUNK_PAIRS", "align_category", "chunk_size", "cluster_pairs"]

log = logging.getLogger(__name__)

#: Seconds of registration a chunk aims at: about the longest an interactive job
#: queued meanwhile waits for this job to give the worker back.
CHUNK_SECONDS = 1.0
#: Seconds between two asks for queued interactive work inside a chunk (after a pair):
#: a yield there stores the chunk's pairs done so far and gives the worker back.
ASK_SECONDS = 0.25
#: Pairs in the first chunk, before the time per pair is known.
FIRST_CHUNK_PAIRS = 8
#: Most pairs in one chunk (one transaction's rows), however fast a pair is.
MAX_CHUNK_PAIRS = 500


def cluster_pairs(cluster_of: dict[tuple[int, int], int]) -> list[tuple[tuple, tuple]]:
    """Every ordered pair of segments in one cluster on different meshes.

    ``cluster_of`` maps ``(mesh id, segment index)`` to a cluster id (≥ 0).
    """
    members: dict[int, list[tuple[int, int]]] = {}
    for key, cluster in sorted(cluster_of.items()):
        if cluster >= 0:
            members.setdefault(cluster, []).append(key)
    return [(s, t) for keys in members.values() for s in keys for t in keys if s[0] != t[0]]


def chunk_size(seconds_per_pair: float, n_jobs: int, target: float = CHUNK_SECONDS) -> int:
    """Pairs in the next chunk: ``target`` seconds at ``seconds_per_pair`` (the last
    chunk's wall time over its pairs), at least one pair per fan-out worker
    (``n_jobs``; -1, a Dask cluster of unknown size, counts as 2) and at most
    :data:`MAX_CHUNK_PAIRS`."""
    if seconds_per_pair < 0 or target <= 0:
        raise ValueError(
            f"seconds_per_pair must be >= 0 and target > 0, got {seconds_per_pair}, {target}"
        )
    floor = n_jobs if n_jobs > 0 else 2
    if seconds_per_pair == 0:
        return MAX_CHUNK_PAIRS
    return int(min(MAX_CHUNK_PAIRS, max(floor, target / seconds_per_pair)))


def align_category(
    ctx: JobContext,
    payload: AlignCategory,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """Register the segment pairs of the category ``payload.category_id`` (see the
    module notes) and store the alignments, chunk by chunk, yielding the worker between
    chunks while interactive work is queued (:class:`~segxferd.workers.queue.JobYielded`).

    Returns ``{"pairs", "stored_before", "computed", "stored", "chunks",
    "alignment_pairs", "representatives"}`` of this run (a run resumed after a yield
    counts what the earlier runs stored in ``stored_before``; ``representatives``: how
    many segments are one).
    """
    category_id = payload.category_id
    # Asked before the (re)load too: a job resumed after a yield spends its first
    # second or so loading the category, and interactive work sent meanwhile (the
    # next request after the one it yielded to) would wait for all of it.
    ctx.yield_to_interactive()
    with factory() as session:
        category = get_category(session, category_id)
        ensure_ready(category, "aligning segments")
        params = params_of(category)
        segments = segments_by_mesh(session, category_id)
        meshes, _ = load_mesh_data(session, set(segments), segments)
    ctx.yield_to_interactive()
    transferer = params.transferer(
        {k: TransferMesh(m.vertices, m.faces, m.labels, m.cluster_ids) for k, m in meshes.items()}
    )
    cluster_of = {
        (mesh_id, idx): int(c)
        for mesh_id, m in meshes.items()
        for idx, c in enumerate(m.cluster_ids)
        if m.segment_ids[idx] >= 0
    }
    segment_ids = segment_id_map(meshes)
    representatives = 0
    if transferer.alignment_pairs == "representatives":
        with session_scope(factory) as session:
            reps = choose_representatives(
                session, category_id, transferer.n_representatives, params.seed
            )
        apply_representatives(transferer, reps, segment_ids)
        representatives = sum(len(v) for v in reps.values())
        pairs = transferer.registration_pairs()
    else:
        pairs = cluster_pairs(cluster_of)
    with factory() as session:
        before = load_alignments(session, transferer, pairs, segment_ids)
    ctx.progress(
        0.02 + 0.96 * before / max(len(pairs), 1),
        f"{len(pairs)} segment pairs, {before} stored already",
    )
    cached = transferer.alignments
    todo = [p for p in pairs if p not in cached]
    computed = stored = chunks = 0
    size = FIRST_CHUNK_PAIRS
    asked = time.monotonic()  # when interactive work was last asked for

    def on_alignment(done: int, total: int) -> None:
        nonlocal asked
        ctx.progress(
            0.02 + 0.96 * (before + computed + done) / len(pairs),
            f"alignments {before + computed + done}/{len(pairs)}",
        )
        if time.monotonic() - asked >= ASK_SECONDS:
            asked = time.monotonic()
            ctx.yield_to_interactive()

    with fanout(settings) as n_jobs:
        # Serial, asking as usual, until the fan-out processes have started.
        warm = warm_fanout(settings, n_jobs) if len(todo) > FIRST_CHUNK_PAIRS else None
        while computed < len(todo):
            ctx.yield_to_interactive()
            asked = started = time.monotonic()
            chunk = todo[computed : computed + size]
            workers = n_jobs if warm is None or warm.is_set() else 1
            try:
                transferer.prefetch(chunk, n_jobs=workers, progress=on_alignment)
            except JobYielded:  # keep the pairs of this chunk done so far
                with session_scope(factory) as session:
                    store_alignments(session, transferer, segment_ids, only=chunk)
                raise
            with session_scope(factory) as session:
                stored += store_alignments(session, transferer, segment_ids, only=chunk)
            computed += len(chunk)
            chunks += 1
            size = chunk_size((time.monotonic() - started) / len(chunk), workers)
    result = {
        "pairs": len(pairs),
        "stored_before": before,
        "computed": computed,
        "stored": stored,
        "chunks": chunks,
        "alignment_pairs": transferer.alignment_pairs,
        "representatives": representatives,
    }
    log.info("category %d aligned: %s", category_id, result)
    return result
