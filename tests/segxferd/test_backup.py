"""``segxfer backup`` / ``segxfer restore``: round trips with data on SQLite and Postgres,
and every refusal leaving the target as it was.

The Postgres cases use fresh databases on the local server (created and dropped here),
since a dump and a restore work on a whole database; they skip, with the reason, when
the server or its client programs are absent.
"""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from sqlalchemy import make_url, text
from typer.testing import CliRunner

import segxferd.cli as cli
from segxferd.errors import BackupError, BackupToolMissingError, RestoreRefusedError
from segxferd.store import backup as bk
from segxferd.store.db import make_engine, make_sessionmaker, session_scope, upgrade
from segxferd.store.models import Category
from segxferd.store.repo import create_category
from tests.segxferd._db import PG_URL, fresh_pg_databases
from tests.segxferd._populate import populate, row_counts, table_contents

runner = CliRunner()


@dataclass
class Site:
    """One service's storage: a database URL and a data dir."""

    url: str
    data_dir: Path

    def engine(self):
        return make_engine(self.url)


def _files(data_dir: Path) -> dict[str, bytes]:
    return {
        p.relative_to(data_dir).as_posix(): p.read_bytes()
        for p in sorted(data_dir.rglob("*"))
        if p.is_file() and not p.name.startswith("segxfer.db")
    }


def _leftovers(data_dir: Path) -> list[Path]:
    """Staging or set-aside folders a restore left behind."""
    return [p for p in data_dir.glob(bk.STAGING_PREFIX + "*")]


@pytest.fixture(params=["sqlite", "postgresql"])
def sites(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[Site, Site]]:
    """A source and an empty target, both on SQLite files or both fresh Postgres databases."""
    if request.param == "sqlite":
        yield tuple(
            Site(f"sqlite:///{tmp_path / n / 'segxfer.db'}", tmp_path / n) for n in ("a", "b")
        )
        return
    if shutil.which("pg_dump") is None and not list(Path(bk.PG_BIN_ROOT).glob("*/bin/pg_dump")):
        pytest.skip("pg_dump is not installed")
    base = make_url(PG_URL)
    with fresh_pg_databases("segxfer_backup", 2) as (_, names):
        yield tuple(
            Site(base.set(database=name).render_as_string(hide_password=False), tmp_path / name)
            for name in names
        )


@pytest.fixture
def populated(sites: tuple[Site, Site]) -> tuple[Site, Site]:
    source, _ = sites
    engine = source.engine()
    upgrade(engine)
    populate(make_sessionmaker(engine), source.data_dir)
    engine.dispose()
    return sites


def _snapshot(site: Site) -> tuple[dict, dict]:
    engine = site.engine()
    try:
        return table_contents(engine), _files(site.data_dir)
    finally:
        engine.dispose()


def test_round_trip_restores_every_row_and_file(populated, tmp_path: Path) -> None:
    source, target = populated
    before = _snapshot(source)
    archive = tmp_path / "b.tar.gz"
    manifest = bk.backup(source.url, source.data_dir, archive)
    # Every table holds rows, the export's file is there, the manifest says so.
    assert all(n > 0 for n in manifest.tables.values()), manifest.tables
    assert set(manifest.tables) == set(before[0]) - {"alembic_version"}
    assert manifest.tables == {
        t: len(rows) for t, rows in before[0].items() if t in manifest.tables
    }
    assert list(manifest.files) == [p for p in before[1]] and any(
        p.startswith("exports/") for p in manifest.files
    )
    assert bk.read_manifest(archive) == manifest

    restored = bk.restore(archive, target.url, target.data_dir)
    assert restored == manifest
    assert _snapshot(target) == before
    # The restored store works: new rows get fresh ids (sequences restored).
    engine = target.engine()
    with session_scope(make_sessionmaker(engine)) as s:
        new = create_category(s, "after-restore", {})
        assert new.id > max(int(r[0]) for r in before[0]["categories"])
    engine.dispose()


def test_backup_is_one_snapshot_while_a_writer_is_open(sites, tmp_path: Path) -> None:
    source, _ = sites
    engine = source.engine()
    upgrade(engine)
    factory = make_sessionmaker(engine)
    with session_scope(factory) as s:
        create_category(s, "committed", {})
    with factory() as s, s.begin():
        create_category(s, "uncommitted", {})
        s.flush()
        manifest = bk.backup(source.url, source.data_dir, tmp_path / "b.tar.gz")
    assert manifest.tables["categories"] == 1
    engine.dispose()


def test_non_empty_target_is_refused_then_replaced_with_force(populated, tmp_path: Path) -> None:
    source, target = populated
    archive = tmp_path / "b.tar.gz"
    bk.backup(source.url, source.data_dir, archive)
    engine = target.engine()
    upgrade(engine)
    with session_scope(make_sessionmaker(engine)) as s:
        create_category(s, "theirs", {})
    stale = target.data_dir / "exports" / "job-99.jsonl"
    stale.parent.mkdir(parents=True)
    stale.write_text("an export of the old database\n")
    engine.dispose()
    kept = _snapshot(target)

    with pytest.raises(RestoreRefusedError, match=r"not empty \(table categories holds 1 rows"):
        bk.restore(archive, target.url, target.data_dir)
    assert _snapshot(target) == kept

    bk.restore(archive, target.url, target.data_dir, force=True)
    assert _snapshot(target) == _snapshot(source)
    assert not stale.exists()
    assert not _leftovers(target.data_dir)


def _rewrite(archive: Path, dest: Path, edit_manifest=None, edit_member=None) -> Path:
    """A copy of ``archive`` with its manifest (dict → dict) or a member's bytes changed."""
    with tarfile.open(archive) as src, tarfile.open(dest, "w:gz") as out:
        for member in src:
            data = src.extractfile(member).read()
            if member.name == bk.MANIFEST and edit_manifest:
                data = json.dumps(edit_manifest(json.loads(data))).encode()
            elif edit_member and member.name.startswith(bk.FILES):
                data = edit_member(data)
            member.size = len(data)
            out.addfile(member, io.BytesIO(data))
    return dest


@pytest.mark.parametrize(
    ("edit", "error", "match"),
    [
        (
            {"edit_manifest": lambda m: m | {"schema_revision": "9999"}},
            RestoreRefusedError,
            "revision 9999, which this segxfer does not know",
        ),
        (
            {"edit_manifest": lambda m: m | {"format": 2}},
            BackupError,
            r"manifest.json: format: Input should be 1",
        ),
        (
            {"edit_manifest": lambda m: m | {"files": {"../x": m["database"]}}},
            BackupError,
            r"is not a relative path inside the data dir",
        ),
        (
            {"edit_manifest": lambda m: m | {"tables": m["tables"] | {"secrets": 1}}},
            BackupError,
            r"tables: 'secrets' is not a table of the store",
        ),
        (
            {"edit_manifest": lambda m: m | {"files": {".segxfer-restore-x/f": m["database"]}}},
            BackupError,
            r"files: '.segxfer-restore-x/f' would overwrite the database",
        ),
        (
            {"edit_member": lambda b: b[:-1] + b"!"},
            BackupError,
            r"files/exports/job-4.jsonl: size or sha256 differs from the manifest",
        ),
    ],
    ids=[
        "newer-revision",
        "unknown-format",
        "path-escapes",
        "unknown-table",
        "onto-staging",
        "corrupt-file",
    ],
)
def test_bad_archives_are_refused_leaving_the_target_as_it_was(
    populated, tmp_path: Path, edit, error, match
) -> None:
    source, target = populated
    archive = tmp_path / "b.tar.gz"
    bk.backup(source.url, source.data_dir, archive)
    engine = target.engine()
    upgrade(engine)
    engine.dispose()
    kept = _snapshot(target)
    bad = _rewrite(archive, tmp_path / "bad.tar.gz", **edit)
    with pytest.raises(error, match=match):
        bk.restore(bad, target.url, target.data_dir, force=True)
    assert _snapshot(target) == kept
    assert not _leftovers(target.data_dir)


def test_archive_of_the_other_backend_and_non_archives_are_refused(tmp_path: Path) -> None:
    site = Site(f"sqlite:///{tmp_path / 'a' / 'segxfer.db'}", tmp_path / "a")
    upgrade(site.url)
    archive = tmp_path / "b.tar.gz"
    bk.backup(site.url, site.data_dir, archive)
    pg = "postgresql+psycopg://postgres@127.0.0.1:1/none"
    with pytest.raises(
        RestoreRefusedError, match="holds a sqlite database; the target is postgresql"
    ):
        bk.restore(archive, pg, tmp_path / "pg")
    onto_db = _rewrite(
        archive,
        tmp_path / "onto-db.tar.gz",
        edit_manifest=lambda m: m | {"files": {"segxfer.db": m["database"]}},
    )
    with pytest.raises(BackupError, match=r"'segxfer\.db' would overwrite the database"):
        bk.restore(onto_db, site.url, site.data_dir, force=True)
    junk = tmp_path / "junk.tar.gz"
    junk.write_bytes(b"not a tar")
    with pytest.raises(BackupError, match="not a readable backup archive"):
        bk.restore(junk, site.url, site.data_dir)
    with pytest.raises(RestoreRefusedError, match="exists \\(pass --force"):
        bk.backup(site.url, site.data_dir, archive)
    empty = tmp_path / "e" / "segxfer.db"
    with pytest.raises(BackupError, match=f"SQLite database {empty} does not exist"):
        bk.backup(f"sqlite:///{empty}", tmp_path / "e", tmp_path / "e.tar.gz")
    make_engine(f"sqlite:///{empty}").connect().close()  # the file, no schema
    with pytest.raises(BackupError, match="has no schema yet"):
        bk.backup(f"sqlite:///{empty}", tmp_path / "e", tmp_path / "e.tar.gz")
    assert not (tmp_path / "e.tar.gz").exists()


def test_an_older_revision_is_migrated_to_head_after_restore(tmp_path: Path) -> None:
    old = Site(f"sqlite:///{tmp_path / 'old' / 'segxfer.db'}", tmp_path / "old")
    upgrade(old.url, "0005")
    engine = old.engine()
    with engine.begin() as conn:
        conn.execute(
            text("INSERT INTO categories (name, params, status) VALUES ('c', '{}', 'pending')")
        )
    engine.dispose()
    archive = tmp_path / "old.tar.gz"
    assert bk.backup(old.url, old.data_dir, archive).schema_revision == "0005"
    new = Site(f"sqlite:///{tmp_path / 'new' / 'segxfer.db'}", tmp_path / "new")
    bk.restore(archive, new.url, new.data_dir)
    engine = new.engine()
    head = bk._known_revisions()[1]
    with engine.connect() as conn:
        assert conn.execute(text("SELECT version_num FROM alembic_version")).scalar_one() == head
    with make_sessionmaker(engine)() as s:
        assert [c.name for c in s.query(Category)] == ["c"]
    engine.dispose()


def test_missing_postgres_tools_are_named(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setattr(bk.shutil, "which", lambda _name: None)
    monkeypatch.setattr(bk, "PG_BIN_ROOT", str(tmp_path / "no-postgres"))
    with pytest.raises(BackupToolMissingError, match="pg_dump not found on PATH") as caught:
        bk._tool("pg_dump")
    assert caught.value.extensions == {"tool": "pg_dump"}


def test_cli_backup_and_restore(tmp_path: Path, monkeypatch) -> None:
    source = Site(f"sqlite:///{tmp_path / 'a' / 'segxfer.db'}", tmp_path / "a")
    upgrade(source.url)
    engine = source.engine()
    with session_scope(make_sessionmaker(engine)) as s:
        create_category(s, "mugs", {})
    engine.dispose()
    partial = source.data_dir / "exports" / "job-3.jsonl.part"  # an export being written
    partial.parent.mkdir()
    partial.write_text("half an export")
    archive = tmp_path / "b.tar.gz"
    monkeypatch.setenv("SEGXFER_DATA_DIR", str(source.data_dir))
    monkeypatch.setenv("SEGXFER_DATABASE_URL", source.url)
    result = runner.invoke(cli.app, ["backup", str(archive)])
    assert result.exit_code == 0, result.output
    assert "sqlite database at schema revision" in result.output and "1 rows" in result.output
    assert "0 data files" in result.output and bk.read_manifest(archive).files == {}
    # Into the same, non-empty site: refused, exit 1, with the reason.
    result = runner.invoke(cli.app, ["restore", str(archive)])
    assert result.exit_code == 1 and "pass --force" in result.output
    target = tmp_path / "b"
    monkeypatch.setenv("SEGXFER_DATA_DIR", str(target))
    monkeypatch.setenv("SEGXFER_DATABASE_URL", f"sqlite:///{target / 'segxfer.db'}")
    result = runner.invoke(cli.app, ["restore", str(archive)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("restored ")
    assert row_counts(make_engine(f"sqlite:///{target / 'segxfer.db'}"))["categories"] == 1
