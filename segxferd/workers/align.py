"""The ``align_category`` job: register every pair of segments in one cluster, once.

Queued by ``segment_category`` when it writes a new segmentation. The rule "one
alignment per (source segment, target segment) pair, cached and reused for every grasp
on it" (docs/ARCHITECTURE.md, data flow step 3), done ahead of time: afterwards a new grasp is propagated without registering
anything (the pair alignments dominated propagation). Pairs already stored with the
same parameters are skipped, so a re-run adds nothing; propagation computes (and
stores) whatever is still missing, so nothing depends on this job having run.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxfer.transfer import TransferMesh
from segxferd.settings import Settings
from segxferd.store.alignments import load_alignments, store_alignments
from segxferd.store.db import session_scope
from segxferd.store.jobs import AlignCategory
from segxferd.store.params import params_of
from segxferd.store.repo import get_category
from segxferd.store.segmentations import load_mesh_data, segment_id_map, segments_by_mesh
from segxferd.store.workflows import ensure_ready
from segxferd.workers.fanout import fanout
from segxferd.workers.queue import JobContext

__all__ = ["align_category", "cluster_pairs"]

log = logging.getLogger(__name__)


def cluster_pairs(cluster_of: dict[tuple[int, int], int]) -> list[tuple[tuple, tuple]]:
    """Every ordered pair of segments in one cluster on different meshes.

    ``cluster_of`` maps ``(mesh id, segment index)`` to a cluster id (≥ 0).
    """
    members: dict[int, list[tuple[int, int]]] = {}
    for key, cluster in sorted(cluster_of.items()):
        if cluster >= 0:
            members.setdefault(cluster, []).append(key)
    return [(s, t) for keys in members.values() for s in keys for t in keys if s[0] != t[0]]


def align_category(
    ctx: JobContext,
    payload: AlignCategory,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """Align every same-cluster segment pair of the category ``payload.category_id``
    and store the alignments.

    Returns ``{"pairs", "stored_before", "computed", "stored"}``.
    """
    category_id = payload.category_id
    with factory() as session:
        category = get_category(session, category_id)
        ensure_ready(category, "aligning segments")
        params = params_of(category)
        segments = segments_by_mesh(session, category_id)
        meshes, _ = load_mesh_data(session, set(segments), segments)
    transferer = params.transferer(
        {k: TransferMesh(m.vertices, m.faces, m.labels, m.cluster_ids) for k, m in meshes.items()}
    )
    cluster_of = {
        (mesh_id, idx): int(c)
        for mesh_id, m in meshes.items()
        for idx, c in enumerate(m.cluster_ids)
        if m.segment_ids[idx] >= 0
    }
    pairs = cluster_pairs(cluster_of)
    segment_ids = segment_id_map(meshes)
    with factory() as session:
        before = load_alignments(session, transferer, pairs, segment_ids)
    ctx.progress(0.02, f"{len(pairs)} segment pairs, {before} stored already")

    def on_alignment(done: int, total: int) -> None:
        ctx.progress(0.02 + 0.93 * done / max(total, 1), f"alignments {done}/{total}")

    with fanout(settings) as n_jobs:
        computed = transferer.prefetch(pairs, n_jobs=n_jobs, progress=on_alignment)
    ctx.progress(0.96, "writing alignments")
    with session_scope(factory) as session:
        stored = store_alignments(session, transferer, segment_ids, only=pairs)
    result = {"pairs": len(pairs), "stored_before": before, "computed": computed, "stored": stored}
    log.info("category %d aligned: %s", category_id, result)
    return result
