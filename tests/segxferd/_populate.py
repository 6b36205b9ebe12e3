"""A populated store for the data-safety tests (backups, migrations): every table holds rows.

Three synthetic mugs segmented and aligned by the real jobs, a labelled human grasp
propagated by the real ``propagate_grasps`` job (transferred grasps, transfers, label
copies; the third mug's handle taken out of its cluster, so a whole-mesh fallback
alignment is stored too), a sampled grasp, an affordance label on a cluster, and an ``export_category``
job whose file lands under the data dir.
"""

from __future__ import annotations

from pathlib import Path

import trimesh
from sqlalchemy import Engine, func, inspect, select, text
from sqlalchemy.orm import Session, sessionmaker

from segxfer.datasets.synthetic import make_category
from segxferd.store.db import session_scope
from segxferd.store.grasps import add_grasps
from segxferd.store.keys import create_key, revoke_key
from segxferd.store.labels import add_cluster_label, add_grasp_label
from segxferd.store.models import Cluster, GraspKind, Segment, Segmentation, metadata
from segxferd.store.repo import add_mesh, create_category, load_category_meshes
from segxferd.workers import Worker, insert_job
from segxferd.workers.handlers import make_handlers
from tests.segxferd._apihelpers import make_settings
from tests.segxferd._grasphelpers import handle_spec

__all__ = ["populate", "row_counts", "table_contents"]

PARAMS = {"seed": 0, "robustness": {"n_samples": 10}, "transfer": {"fallback": "full"}}


def _off(m) -> tuple[str, bytes]:
    text_ = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
    return f"{m.name}.off", text_.encode() if isinstance(text_, str) else text_


def _run_all(factory: sessionmaker[Session], data_dir: Path) -> None:
    settings = make_settings(data_dir)
    worker = Worker(factory, make_handlers(factory, settings=settings), lease_seconds=60)
    while worker.run_once():
        pass


def populate(factory: sessionmaker[Session], data_dir: Path, name: str = "mugs") -> int:
    """Fill the store at ``factory`` (files under ``data_dir``); the category's id."""
    with session_scope(factory) as s:
        cat = create_category(s, name, PARAMS)
        for mesh_name, data in map(_off, make_category("mug", 3, seed=0, target_faces=600)):
            add_mesh(s, cat, mesh_name, data, "off")
        cat_id = cat.id
        insert_job(s, "segment_category", {"category_id": cat_id})
    _run_all(factory, data_dir)  # segment_category, then align_category
    with session_scope(factory) as s:
        first, second, third = load_category_meshes(s, cat_id)
        (handle,) = add_grasps(s, first, [handle_spec(s, first.id)], GraspKind.HUMAN)
        add_grasp_label(s, handle.id, "hand-over")
        add_grasps(s, second, [handle_spec(s, second.id)], GraspKind.SAMPLED)
        cluster = s.scalars(select(Cluster).where(Cluster.category_id == cat_id)).first()
        add_cluster_label(s, cluster.id, "contain")
        # The third mug's handle out of its cluster: the propagation falls back to the
        # whole mesh there (a transfers row with fallback "full", a mesh_alignments row).
        s.flush()
        third_handle = s.scalars(
            select(Segment)
            .join(Segmentation, Segment.segmentation_id == Segmentation.id)
            .where(
                Segmentation.mesh_id == third.id,
                Segment.cluster_id == s.get(Segment, handle.segment_id).cluster_id,
            )
        ).one()
        third_handle.cluster_id = None
        insert_job(s, "propagate_grasps", {"grasp_ids": [handle.id]})
    _run_all(factory, data_dir)
    with session_scope(factory) as s:
        insert_job(s, "export_category", {"category_id": cat_id, "format": "jsonl"})
        create_key(s, "lab robot", "write")
        revoked, _ = create_key(s, "old laptop", "read")
        revoke_key(s, revoked.key_id)
    _run_all(factory, data_dir)
    return cat_id


def table_contents(engine: Engine) -> dict[str, list[tuple]]:
    """Every row of every store table (and ``alembic_version``), by table, sorted, each
    value as ``repr`` (so bytes, arrays' blobs, floats and timestamps compare exactly)."""
    present = set(inspect(engine).get_table_names())
    out: dict[str, list[tuple]] = {}
    with engine.connect() as conn:
        for table in metadata.sorted_tables:
            if table.name not in present:
                continue
            cols = [c["name"] for c in inspect(conn).get_columns(table.name)]
            quoted = ", ".join(f'"{c}"' for c in cols)
            rows = conn.execute(text(f'SELECT {quoted} FROM "{table.name}"')).all()
            out[table.name] = sorted(tuple(repr(v) for v in r) for r in rows)
        out["alembic_version"] = [
            (conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one(),)
        ]
    return out


def row_counts(engine: Engine) -> dict[str, int]:
    """Rows per store table present in the database."""
    present = set(inspect(engine).get_table_names())
    with engine.connect() as conn:
        return {
            t.name: conn.execute(select(func.count()).select_from(t)).scalar_one()
            for t in metadata.sorted_tables
            if t.name in present
        }
