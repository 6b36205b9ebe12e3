"""Helpers for the API tests (plain functions; the fixtures are in ``_api``)."""

from __future__ import annotations

from pathlib import Path

import trimesh
from fastapi.testclient import TestClient

from segxfer.datasets.synthetic import make_category
from segxferd.service import make_worker
from segxferd.settings import Settings

__all__ = ["make_settings", "mug_off", "record_parses", "run_jobs"]


def mug_off(n: int = 3, target_faces: int = 1200, seed: int = 0) -> list[tuple[str, bytes]]:
    """``(name.off, bytes)`` of ``n`` synthetic mugs (metres)."""
    out = []
    for m in make_category("mug", n, seed=seed, target_faces=target_faces):
        text = trimesh.Trimesh(m.vertices, m.faces, process=False).export(file_type="off")
        out.append((f"{m.name}.off", text.encode() if isinstance(text, str) else text))
    return out


def make_settings(tmp_path: Path, **overrides) -> Settings:
    """Settings on ``tmp_path``; open (``auth="open"``) unless ``auth`` is given: the
    key checks are tested in ``test_auth.py``."""
    overrides.setdefault("auth", "open")
    return Settings(
        data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'unused.db'}", **overrides
    )


def run_jobs(client: TestClient, max_jobs: int = 50) -> int:
    """Run queued jobs in this thread with a real Worker until none is left."""
    app = client.app
    worker = make_worker(app.state.factory, app.state.settings, poll_interval=0.01)
    done = 0
    while done < max_jobs and worker.run_once():
        done += 1
    return done


def record_parses(api: TestClient) -> list[list[str]]:
    """Wrap ``api``'s (a TestClient's) parse pool: record the file names of each call,
    and fail a parse that runs while a database connection is checked out."""
    pool, engine = api.app.state.parse_pool, api.app.state.engine
    calls: list[list[str]] = []
    original = pool.parse

    def parse(files):
        assert engine.pool.checkedout() == 0, "a connection is held while parsing"
        calls.append([name for name, _, _ in files])
        return original(files)

    pool.parse = parse
    return calls
