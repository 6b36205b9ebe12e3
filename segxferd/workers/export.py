"""The ``export_category`` job: write a category's export to a file under the data dir.

Queued by ``GET /v1/categories/{id}/export`` for a category with more grasps than
``SEGXFER_EXPORT_SYNC_GRASPS`` (smaller ones are streamed in the request). The file is
``<SEGXFER_DATA_DIR>/exports/job-<id><suffix>``, written to a temporary name and
renamed, so a re-run replaces it whole and a reader never sees half a file;
``GET /v1/exports/{job_id}`` serves it once the job has succeeded.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from segxferd.settings import Settings
from segxferd.store.exports import MEDIA, ExportFormat, load_export, write_export
from segxferd.store.jobs import ExportCategory
from segxferd.workers.queue import JobContext

__all__ = ["export_category", "export_path"]

log = logging.getLogger(__name__)


def export_path(data_dir: Path, job_id: int, fmt: ExportFormat | str) -> Path:
    """Where the ``export_category`` job ``job_id`` writes its file."""
    return Path(data_dir) / "exports" / f"job-{int(job_id)}{MEDIA[ExportFormat(fmt)][1]}"


def export_category(
    ctx: JobContext,
    payload: ExportCategory,
    factory: sessionmaker[Session],
    settings: Settings | None = None,
) -> dict[str, Any]:
    """Export the category ``payload.category_id`` as ``payload.format`` to
    :func:`export_path`.

    Returns ``{"category_id", "format", "file", "bytes", "meshes", "grasps"}`` (``file``
    relative to the data dir).
    """
    settings = settings or Settings()
    with factory() as session:
        export = load_export(session, payload.category_id, settings.max_export_grasps)
    ctx.progress(0.3, f"writing {len(export.grasps)} grasps as {payload.format}")
    path = export_path(settings.data_dir, ctx.job_id, payload.format)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".part")
    write_export(export, payload.format, partial)
    os.replace(partial, path)
    log.info("job %d: exported category %d to %s", ctx.job_id, payload.category_id, path)
    return {
        "category_id": payload.category_id,
        "format": payload.format,
        "file": str(path.relative_to(settings.data_dir)),
        "bytes": path.stat().st_size,
        "meshes": len(export.meshes),
        "grasps": len(export.grasps),
    }
