"""Backups of a whole service: its database and the files under its data dir, in one archive.

An archive (``segxfer backup PATH``) is a gzipped tar holding, in this order:

* ``manifest.json`` — :class:`Manifest`: the archive format, the segxfer version, the
  backend, the schema revision (alembic), the row count of every table, and the size
  and sha256 of the database dump and of every data file;
* ``database.sqlite`` (SQLite: a copy made with the online backup API, consistent while
  the service writes) or ``database.pgdump`` (Postgres: ``pg_dump --format=custom``
  taken in the same snapshot as the manifest's counts);
* ``files/<path>`` — every file under ``SEGXFER_DATA_DIR`` (the export job's files)
  except the SQLite database itself and files still being written (``*.part``). Mesh
  files are rows (``meshes.data``), so they are in the dump.

:func:`restore` refuses an archive of another backend or from a schema revision this
segxfer does not know (a newer one), and a target that holds rows or data files unless
``force``. It extracts and checks everything (sizes, hashes, SQLite integrity, row
counts) in a staging folder first, then replaces the database in one step (SQLite:
the backup API copying every page in one transaction; Postgres: the dropped store
tables, ``pg_restore``'s script and a row-count check in one ``psql --single-transaction``)
and moves the files into place; an archive from an older revision is then migrated to
head. The service should be stopped while restoring.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import json
import logging
import os
import secrets
import shutil
import sqlite3
import subprocess
import tarfile
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import IO, Literal

from alembic.script import ScriptDirectory
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    NonNegativeInt,
    ValidationError,
    field_validator,
)
from sqlalchemy import URL, Connection, Engine, create_engine, inspect, text
from sqlalchemy.exc import OperationalError
from sqlalchemy.pool import NullPool

from segxferd.errors import BackupError, BackupToolMissingError, RestoreRefusedError
from segxferd.store.db import alembic_config, make_engine, normalize_url, upgrade
from segxferd.store.models import metadata

__all__ = ["ARCHIVE_FORMAT", "Manifest", "backup", "read_manifest", "restore"]

log = logging.getLogger(__name__)

#: Version of the archive layout; :func:`restore` reads only this one.
ARCHIVE_FORMAT = 1
MANIFEST = "manifest.json"
FILES = "files/"
DUMP_MEMBER = {"sqlite": "database.sqlite", "postgresql": "database.pgdump"}
#: Prefix of the staging and set-aside folders :func:`restore` makes in the data dir.
STAGING_PREFIX = ".segxfer-restore-"
_CHUNK = 1 << 20
#: Where Debian installs each PostgreSQL major's client programs (``<major>/bin``).
PG_BIN_ROOT = "/usr/lib/postgresql"


class FileEntry(BaseModel):
    """One archived file: its size in bytes and sha256 (hex)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    bytes: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")


class Manifest(BaseModel):
    """What an archive holds (``manifest.json``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    format: Literal[1]
    segxfer_version: str = Field(max_length=64)
    backend: Literal["sqlite", "postgresql"]
    schema_revision: str = Field(max_length=64)
    #: Postgres: the schema the store's tables were dumped from (SQLite: ``main``).
    schema_name: str = Field(max_length=63, pattern=r"^[A-Za-z_][A-Za-z0-9_$]*$")
    created_at: dt.datetime
    tables: dict[str, NonNegativeInt]
    database: FileEntry
    files: dict[str, FileEntry]

    @field_validator("files")
    @classmethod
    def _relative_paths(cls, files: dict[str, FileEntry]) -> dict[str, FileEntry]:
        for name in files:
            p = PurePosixPath(name)
            if not name or p.is_absolute() or ".." in p.parts or "\\" in name or "\0" in name:
                raise ValueError(f"file {name!r} is not a relative path inside the data dir")
        return files


# --------------------------------------------------------------------------- helpers


def _sha256_of(path: Path) -> FileEntry:
    h = hashlib.sha256()
    size = 0
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return FileEntry(bytes=size, sha256=h.hexdigest())


def _sqlite_path(url: URL) -> Path:
    if url.database in (None, "", ":memory:") or url.database.startswith("file:"):
        raise BackupError(f"{url}: an in-memory or URI SQLite database cannot be backed up")
    return Path(url.database).resolve()


def _excluded(data_dir: Path, url: URL) -> set[Path]:
    """The SQLite database files under the data dir (they are the dump, not data)."""
    if url.get_backend_name() != "sqlite":
        return set()
    db = _sqlite_path(url)
    return {db, *(db.with_name(db.name + s) for s in ("-wal", "-shm", "-journal"))}


def _data_files(data_dir: Path, url: URL, skip: set[Path] = frozenset()) -> dict[str, Path]:
    """Every regular file under ``data_dir`` that a backup holds, by POSIX relative path."""
    if not data_dir.is_dir():
        return {}
    root = data_dir.resolve()
    excluded = _excluded(root, url) | {p.resolve() for p in skip}
    found: dict[str, Path] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith(STAGING_PREFIX))
        for name in sorted(filenames):
            path = Path(dirpath) / name
            if name.endswith(".part") or path in excluded or path.is_symlink():
                continue
            if path.is_file():
                found[path.relative_to(root).as_posix()] = path
    return found


def _tool(name: str) -> str:
    """The path of a PostgreSQL client program: on PATH, else the newest Debian one."""
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(
        Path(PG_BIN_ROOT).glob(f"*/bin/{name}"),
        key=lambda p: int(p.parts[-3]) if p.parts[-3].isdigit() else 0,
    )
    if candidates:
        return str(candidates[-1])
    raise BackupToolMissingError(name)


def _libpq(url: URL) -> tuple[str, dict[str, str]]:
    """A libpq connection URI for ``url`` and the environment carrying its password
    (so it is not on a command line)."""
    env = dict(os.environ)
    if url.password:
        env["PGPASSWORD"] = str(url.password)
    conninfo = url.set(drivername="postgresql", password=None).render_as_string(hide_password=False)
    return conninfo, env


def _run_tool(args: list[str], env: Mapping[str, str], what: str) -> None:
    log.debug("running %s", " ".join(args[:1]))
    proc = subprocess.run(args, env=dict(env), capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise BackupError(
            f"{what}: {Path(args[0]).name} exited {proc.returncode}: " + " / ".join(tail)
        )


def _counts(conn: Connection, schema: str | None = None) -> dict[str, int]:
    """Rows per store table present in the database (``schema`` for Postgres)."""
    present = set(inspect(conn).get_table_names(schema=schema))
    prefix = f'"{schema}".' if schema else ""
    return {
        t.name: int(conn.execute(text(f'SELECT count(*) FROM {prefix}"{t.name}"')).scalar_one())
        for t in metadata.sorted_tables
        if t.name in present
    }


def _revision(conn: Connection, schema: str | None = None) -> str:
    prefix = f'"{schema}".' if schema else ""
    if "alembic_version" not in inspect(conn).get_table_names(schema=schema):
        raise BackupError("the database has no schema yet (run `segxfer db upgrade`)")
    rows = conn.execute(text(f"SELECT version_num FROM {prefix}alembic_version")).scalars().all()
    if len(rows) != 1:
        raise BackupError(f"the database's alembic_version holds {len(rows)} rows, not one")
    return str(rows[0])


@contextmanager
def _reaching(url: URL) -> Iterator[None]:
    """Database connection failures as a :class:`BackupError` naming the database."""
    try:
        yield
    except OperationalError as exc:
        where = url.render_as_string(hide_password=True)
        raise BackupError(f"cannot use the database {where}: {exc.orig}") from exc


@contextmanager
def _atomic_output(path: Path, force: bool) -> Iterator[Path]:
    """A temporary name beside ``path``, renamed onto it when the block succeeds."""
    if path.exists() and not force:
        raise RestoreRefusedError(f"{path} exists (pass --force to replace it)")
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.{secrets.token_hex(4)}.partial")
    try:
        yield partial
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


# --------------------------------------------------------------------------- backup


def _plain_sqlite(path: Path) -> Engine:
    """An engine on a staged SQLite copy, left in its own journal mode (not the store's
    WAL, which would add files beside it)."""
    return create_engine(f"sqlite:///{path}", poolclass=NullPool)


def _dump_sqlite(url: URL, dest: Path) -> tuple[str, dict[str, int]]:
    """Copy the database with the online backup API; the revision and counts of the copy."""
    path = _sqlite_path(url)
    if not path.is_file():
        raise BackupError(f"SQLite database {path} does not exist")
    src = sqlite3.connect(f"file:{path}?mode=rw", uri=True, timeout=10)
    dst = sqlite3.connect(dest)
    try:
        src.backup(dst)
        dst.isolation_level = None
        dst.execute("PRAGMA journal_mode=DELETE")  # the archived copy is one file
    finally:
        src.close()
        dst.close()
    engine = _plain_sqlite(dest)
    try:
        with engine.connect() as conn:
            return _revision(conn), _counts(conn)
    finally:
        engine.dispose()


def _dump_postgres(url: URL, dest: Path) -> tuple[str, str, dict[str, int]]:
    """``pg_dump --format=custom`` in the snapshot of a transaction that reads the revision
    and the counts; returns (revision, schema, counts)."""
    pg_dump = _tool("pg_dump")
    conninfo, env = _libpq(url)
    engine = make_engine(url, poolclass=NullPool)
    try:
        with (
            _reaching(url),
            engine.connect().execution_options(isolation_level="REPEATABLE READ") as conn,
        ):
            with conn.begin():
                snapshot = conn.execute(text("SELECT pg_export_snapshot()")).scalar_one()
                schema = conn.execute(text("SELECT current_schema()")).scalar_one()
                revision = _revision(conn, schema)
                counts = _counts(conn, schema)
                # The store's tables only (the database may hold others' schemas).
                tables = [f'--table="{schema}"."{t}"' for t in [*counts, "alembic_version"]]
                _run_tool(
                    [
                        pg_dump,
                        "--format=custom",
                        f"--snapshot={snapshot}",
                        "--no-owner",
                        "--no-privileges",
                        *tables,
                        f"--file={dest}",
                        f"--dbname={conninfo}",
                    ],
                    env,
                    "pg_dump",
                )
    finally:
        engine.dispose()
    return revision, schema, counts


def backup(
    database_url: str | URL, data_dir: Path, archive: Path, *, force: bool = False
) -> Manifest:
    """Write ``archive``: the database at ``database_url`` and the files under ``data_dir``.

    Safe while the service runs (the dump is one consistent snapshot; files are read
    once each). ``archive`` is written under a temporary name and renamed when complete;
    an existing one is refused unless ``force``. Returns the manifest written.
    """
    import segxfer

    url = normalize_url(database_url)
    backend = url.get_backend_name()
    if backend not in DUMP_MEMBER:
        raise BackupError(f"cannot back up a {backend} database (SQLite or Postgres only)")
    archive = Path(archive).resolve()
    data_dir = Path(data_dir)
    with tempfile.TemporaryDirectory(prefix="segxfer-backup-") as tmp:
        dump = Path(tmp) / DUMP_MEMBER[backend]
        if backend == "sqlite":
            revision, counts = _dump_sqlite(url, dump)
            schema = "main"
        else:
            revision, schema, counts = _dump_postgres(url, dump)
        partial_glob = f".{archive.name}."
        files = {
            rel: path
            for rel, path in _data_files(data_dir, url, {archive}).items()
            if not (path.parent == archive.parent and path.name.startswith(partial_glob))
        }
        entries = {rel: _sha256_of(path) for rel, path in files.items()}
        manifest = Manifest(
            format=ARCHIVE_FORMAT,
            segxfer_version=segxfer.__version__,
            backend=backend,
            schema_revision=revision,
            schema_name=schema,
            created_at=dt.datetime.now(dt.UTC),
            tables=counts,
            database=_sha256_of(dump),
            files=entries,
        )
        with _atomic_output(archive, force) as partial:
            with tarfile.open(partial, "w:gz", compresslevel=6) as tar:
                body = manifest.model_dump_json(indent=2).encode()
                info = tarfile.TarInfo(MANIFEST)
                info.size = len(body)
                info.mtime = int(manifest.created_at.timestamp())
                tar.addfile(info, io.BytesIO(body))
                tar.add(dump, arcname=DUMP_MEMBER[backend], recursive=False)
                for rel, path in files.items():
                    _add_checked(tar, FILES + rel, path, entries[rel])
    log.info(
        "backup %s: %s revision %s, %d rows, %d files",
        archive,
        backend,
        revision,
        sum(counts.values()),
        len(files),
    )
    return manifest


class _HashingReader(io.RawIOBase):
    """Reads a file while hashing what was read (for :meth:`tarfile.TarFile.addfile`)."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f, self.h, self.n = f, hashlib.sha256(), 0

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        data = self.f.read(size)
        self.h.update(data)
        self.n += len(data)
        return data


def _add_checked(tar: tarfile.TarFile, arcname: str, path: Path, entry: FileEntry) -> None:
    """Add ``path`` as it was hashed; a file changed since is an error naming it."""
    info = tarfile.TarInfo(arcname)
    info.size = entry.bytes
    info.mtime = int(path.stat().st_mtime)
    with path.open("rb") as f:
        reader = _HashingReader(f)
        try:
            tar.addfile(info, reader)
        except OSError as exc:  # tarfile: "unexpected end of data" when it shrank
            raise BackupError(f"{path} changed while it was being backed up ({exc})") from exc
        if reader.n != entry.bytes or reader.h.hexdigest() != entry.sha256 or f.read(1):
            raise BackupError(f"{path} changed while it was being backed up; run the backup again")


# --------------------------------------------------------------------------- restore


def read_manifest(archive: Path) -> Manifest:
    """The manifest of ``archive`` (its first member), validated."""
    try:
        with tarfile.open(archive, "r:*") as tar:
            first = tar.next()
            if first is None or first.name != MANIFEST or not first.isfile():
                raise BackupError(f"{archive}: the first member is not {MANIFEST}")
            raw = tar.extractfile(first).read(1 << 24)  # type: ignore[union-attr]
    except (OSError, tarfile.TarError, EOFError) as exc:
        raise BackupError(f"{archive}: not a readable backup archive ({exc})") from exc
    try:
        return Manifest.model_validate(json.loads(raw))
    except json.JSONDecodeError as exc:
        raise BackupError(f"{archive}/{MANIFEST}: not JSON ({exc})") from exc
    except ValidationError as exc:
        first_error = exc.errors()[0]
        where = ".".join(str(p) for p in first_error["loc"])
        raise BackupError(f"{archive}/{MANIFEST}: {where}: {first_error['msg']}") from exc


def _known_revisions() -> tuple[set[str], str]:
    script = ScriptDirectory.from_config(alembic_config())
    return {r.revision for r in script.walk_revisions()}, str(script.get_current_head())


def _copy_member(src: IO[bytes], dest: Path, entry: FileEntry, name: str) -> None:
    h = hashlib.sha256()
    size = 0
    dest.parent.mkdir(parents=True, exist_ok=True)
    with dest.open("wb") as out:
        while chunk := src.read(_CHUNK):
            size += len(chunk)
            if size > entry.bytes:
                raise BackupError(f"{name}: longer than the {entry.bytes} bytes of the manifest")
            h.update(chunk)
            out.write(chunk)
    if size != entry.bytes or h.hexdigest() != entry.sha256:
        raise BackupError(f"{name}: size or sha256 differs from the manifest (corrupt archive)")


def _extract(archive: Path, manifest: Manifest, staging: Path) -> Path:
    """Every member into ``staging`` (checked against the manifest); the dump's path."""
    dump_name = DUMP_MEMBER[manifest.backend]
    seen: set[str] = set()
    try:
        with tarfile.open(archive, "r:*") as tar:
            for member in tar:
                name = member.name
                if name == MANIFEST:
                    continue
                if not member.isfile():
                    raise BackupError(f"{archive}: member {name!r} is not a regular file")
                if name == dump_name:
                    entry, dest = manifest.database, staging / "db" / dump_name
                elif name.startswith(FILES) and name[len(FILES) :] in manifest.files:
                    rel = name[len(FILES) :]
                    entry, dest = manifest.files[rel], staging / "files" / rel
                else:
                    raise BackupError(f"{archive}: member {name!r} is not in the manifest")
                if name in seen:
                    raise BackupError(f"{archive}: member {name!r} appears twice")
                seen.add(name)
                _copy_member(tar.extractfile(member), dest, entry, f"{archive}/{name}")  # type: ignore[arg-type]
    except (OSError, tarfile.TarError, EOFError) as exc:
        raise BackupError(f"{archive}: cannot read the archive ({exc})") from exc
    missing = ({dump_name} | {FILES + r for r in manifest.files}) - seen
    if missing:
        raise BackupError(f"{archive}: members missing: {', '.join(sorted(missing)[:5])}")
    return staging / "db" / dump_name


def _target_contents(url: URL, data_dir: Path, skip: set[Path]) -> list[str]:
    """What the target holds that a restore would replace (empty list: nothing)."""
    held: list[str] = []
    if url.get_backend_name() == "sqlite" and not _sqlite_path(url).exists():
        pass
    else:
        engine = make_engine(url, poolclass=NullPool)
        try:
            with _reaching(url), engine.connect() as conn:
                schema = None
                if conn.dialect.name == "postgresql":
                    schema = conn.execute(text("SELECT current_schema()")).scalar_one()
                held += [f"table {t} holds {n} rows" for t, n in _counts(conn, schema).items() if n]
        finally:
            engine.dispose()
    files = _data_files(data_dir, url, skip)
    if files:
        held.append(f"the data dir holds {len(files)} files (e.g. {next(iter(files))})")
    return held


def _restore_sqlite(url: URL, dump: Path, manifest: Manifest) -> None:
    engine = _plain_sqlite(dump)
    try:
        with engine.connect() as conn:
            check = conn.exec_driver_sql("PRAGMA integrity_check").scalar_one()
            if check != "ok":
                raise BackupError(f"{DUMP_MEMBER['sqlite']}: integrity check failed: {check}")
            if _revision(conn) != manifest.schema_revision or _counts(conn) != manifest.tables:
                raise BackupError(
                    f"{DUMP_MEMBER['sqlite']}: revision or row counts differ from the manifest"
                )
    finally:
        engine.dispose()
    target = _sqlite_path(url)
    target.parent.mkdir(parents=True, exist_ok=True)
    src = sqlite3.connect(dump)
    dst = sqlite3.connect(target, timeout=10)
    try:
        # Every page in one step: one write transaction on the target, which readers
        # see whole or not at all; its WAL (if any) stays consistent.
        src.backup(dst, pages=-1)
    finally:
        src.close()
        dst.close()


def _restore_postgres(url: URL, dump: Path, manifest: Manifest, work: Path) -> None:
    pg_restore, psql = _tool("pg_restore"), _tool("psql")
    conninfo, env = _libpq(url)
    script = work / "restore.sql"
    _run_tool(
        [
            pg_restore,
            "--clean",
            "--if-exists",
            "--no-owner",
            "--no-privileges",
            f"--file={script}",
            str(dump),
        ],
        env,
        "pg_restore",
    )
    schema = manifest.schema_name
    drops = [f'DROP TABLE IF EXISTS "{schema}"."{t.name}" CASCADE;' for t in metadata.sorted_tables]
    (work / "before.sql").write_text(
        "\n".join([*drops, f'DROP TABLE IF EXISTS "{schema}".alembic_version CASCADE;']) + "\n"
    )
    checks = [
        f'IF (SELECT count(*) FROM "{schema}"."{t}") <> {n} THEN '
        f"RAISE EXCEPTION 'restored table {t} does not hold the {n} rows of the manifest'; END IF;"
        for t, n in manifest.tables.items()
    ]
    (work / "after.sql").write_text("DO $$ BEGIN\n" + "\n".join(checks) + "\nEND $$;\n")
    _run_tool(
        [
            psql,
            "--no-psqlrc",
            "--quiet",
            "--single-transaction",
            "--set=ON_ERROR_STOP=1",
            f"--dbname={conninfo}",
            f"--file={work / 'before.sql'}",
            f"--file={script}",
            f"--file={work / 'after.sql'}",
        ],
        env,
        "psql (restore, rolled back)",
    )


def restore(
    archive: Path, database_url: str | URL, data_dir: Path, *, force: bool = False
) -> Manifest:
    """Replace the database at ``database_url`` and the files under ``data_dir`` with
    ``archive``'s; returns its manifest. See the module docstring for what is refused."""
    archive = Path(archive).resolve()
    manifest = read_manifest(archive)
    url = normalize_url(database_url)
    backend = url.get_backend_name()
    if manifest.backend != backend:
        raise RestoreRefusedError(
            f"{archive} holds a {manifest.backend} database; the target is {backend}"
        )
    known, head = _known_revisions()
    if manifest.schema_revision not in known:
        raise RestoreRefusedError(
            f"{archive} is at schema revision {manifest.schema_revision}, which this segxfer "
            f"does not know (its head is {head}): restore it with a newer segxfer"
        )
    unknown = sorted(set(manifest.tables) - set(metadata.tables))
    if unknown:
        raise BackupError(
            f"{archive}/{MANIFEST}: tables: {unknown[0]!r} is not a table of the store"
        )
    data_dir = Path(data_dir).resolve()
    clash = [r for r in manifest.files if _clashes(data_dir, url, r)]
    if clash:
        raise BackupError(f"{archive}/{MANIFEST}: files: {clash[0]!r} would overwrite the database")
    held = _target_contents(url, data_dir, {archive})
    if held and not force:
        raise RestoreRefusedError(
            "the target is not empty (" + "; ".join(held[:3]) + "): pass --force to replace it"
        )
    data_dir.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(4)
    staging = data_dir / f"{STAGING_PREFIX}{token}"
    aside = data_dir / f"{STAGING_PREFIX}old-{token}"
    try:
        staging.mkdir()
        dump = _extract(archive, manifest, staging)
        if backend == "sqlite":
            _restore_sqlite(url, dump, manifest)
        else:
            _restore_postgres(url, dump, manifest, staging)
        _swap_files(data_dir, url, staging / "files", aside, {archive})
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        shutil.rmtree(aside, ignore_errors=True)
    if manifest.schema_revision != head:
        upgrade(url)
    log.info(
        "restored %s: %s revision %s (now %s), %d rows, %d files",
        archive,
        backend,
        manifest.schema_revision,
        head,
        sum(manifest.tables.values()),
        len(manifest.files),
    )
    return manifest


def _clashes(data_dir: Path, url: URL, rel: str) -> bool:
    """Whether the data file ``rel`` would land on the database or a staging folder."""
    dest = (data_dir / rel).resolve()
    return dest in _excluded(data_dir, url) or rel.split("/")[0].startswith(STAGING_PREFIX)


def _swap_files(data_dir: Path, url: URL, staged: Path, aside: Path, skip: set[Path]) -> None:
    """Move the target's data files aside, the staged ones into place (renames on one
    filesystem), then drop the set-aside ones."""
    aside.mkdir()
    for rel, path in _data_files(data_dir, url, skip).items():
        dest = aside / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
    if staged.is_dir():
        for dirpath, _dirs, filenames in os.walk(staged):
            for name in filenames:
                src = Path(dirpath) / name
                dest = data_dir / src.relative_to(staged)
                dest.parent.mkdir(parents=True, exist_ok=True)
                os.replace(src, dest)
