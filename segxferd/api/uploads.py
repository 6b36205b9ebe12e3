"""Mesh uploads: the files of a multipart request (zips expanded), checked against the
limits as they stream, before anything is parsed or stored.

A zip is read from the request's spooled file, never whole into memory: its entry
count is read from the end-of-central-directory record before the directory is
parsed, each member is inflated in chunks and refused the moment it passes the
per-file limit (``SEGXFER_MAX_FILE_BYTES``), the upload's unzipped total
(``SEGXFER_MAX_UNZIPPED_BYTES``) or the compression ratio (``SEGXFER_MAX_ZIP_RATIO``),
so a zip bomb costs at most those bytes. Every file is hashed (sha256) as it is read:
the route dedupes on it before parsing.
"""

from __future__ import annotations

import hashlib
import lzma
import posixpath
import struct
import zipfile
import zlib
from dataclasses import dataclass
from typing import BinaryIO

from fastapi import UploadFile

from segxfer.io import SUPPORTED_FILE_TYPES
from segxferd.errors import (
    EmptyUploadError,
    InvalidArchiveError,
    InvalidFileNameError,
    TooLargeError,
    TooManyFilesError,
    UnsafeArchiveError,
    UnsupportedFileTypeError,
)
from segxferd.settings import Settings
from segxferd.store.text import text_problem

__all__ = ["MAX_NAME_LENGTH", "MeshFile", "collect_mesh_files", "file_type_of"]

#: Longest stored file name (``meshes.name``), a zip member's ``archive.zip/member`` included.
MAX_NAME_LENGTH = 255

#: Bytes read (and inflated) at a time.
_CHUNK = 1024 * 1024

#: A member this small is never refused for its ratio (tiny files compress well and
#: cannot make a bomb within the file count limit).
_RATIO_FLOOR = 1024 * 1024

#: Errors the zip and decompressor modules raise on corrupt data.
_ARCHIVE_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    lzma.LZMAError,
    EOFError,
    OSError,
    RuntimeError,
    NotImplementedError,
    ValueError,
    struct.error,
)

_EOCD = b"PK\x05\x06"


@dataclass(frozen=True)
class MeshFile:
    """One mesh file of an upload: its name (a zip member as ``archive.zip/member``),
    the bytes, the file type (``"off"``, ``"obj"``, ...) and the bytes' sha256."""

    name: str
    data: bytes
    file_type: str
    sha256: str


def file_type_of(name: str) -> str | None:
    """The mesh file type of a file name by its suffix, or ``None`` when unsupported."""
    suffix = posixpath.splitext(name.lower())[1].lstrip(".")
    return suffix if suffix in SUPPORTED_FILE_TYPES else None


def _check_name(name: str) -> None:
    if len(name) > MAX_NAME_LENGTH:
        raise InvalidFileNameError(
            f"{name[:64]}...: a file name of {len(name)} characters; at most "
            f"{MAX_NAME_LENGTH} (a zip member's 'archive.zip/member' included)",
            file=name,
        )
    problem = text_problem(name)
    if problem is not None:
        raise InvalidFileNameError(f"{name!r}: the file name {problem}", file=name)


class _Budget:
    """The upload's unzipped bytes so far against ``SEGXFER_MAX_UNZIPPED_BYTES``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.used = 0

    def take(self, n: int, label: str) -> None:
        self.used += n
        if self.used > self.limit:
            raise TooLargeError(
                f"{label}: the upload's files add up to more than {self.limit} bytes "
                "unzipped (SEGXFER_MAX_UNZIPPED_BYTES)",
                file=label,
            )


def _read_plain(upload: UploadFile, name: str, settings: Settings, budget: _Budget) -> MeshFile:
    file_type = file_type_of(name)
    if file_type is None:
        raise UnsupportedFileTypeError(
            f"{name}: not a mesh file or zip (supported: {', '.join(SUPPORTED_FILE_TYPES)}, zip)",
            file=name,
        )
    upload.file.seek(0)
    data = upload.file.read(settings.max_file_bytes + 1)
    if len(data) > settings.max_file_bytes:
        raise TooLargeError(
            f"{name}: larger than the limit of {settings.max_file_bytes} bytes per file "
            "(SEGXFER_MAX_FILE_BYTES)",
            file=name,
        )
    budget.take(len(data), name)
    return MeshFile(name, data, file_type, hashlib.sha256(data).hexdigest())


def _safe_member(archive: str, member: str) -> str:
    """The normalised member path, or a 400 for a path that could leave the archive."""
    if "\\" in member or member.startswith("/") or (len(member) > 1 and member[1] == ":"):
        raise UnsafeArchiveError(
            f"{archive}: member {member!r} has an absolute or non-POSIX path",
            file=f"{archive}/{member}",
        )
    parts = member.split("/")
    if ".." in parts:
        raise UnsafeArchiveError(
            f"{archive}: member {member!r} points outside the archive ('..')",
            file=f"{archive}/{member}",
        )
    return posixpath.normpath(member)


def _entry_count(fh: BinaryIO, name: str) -> int:
    """The entry count of the zip's end-of-central-directory record (read before the
    directory itself, whose entries would all be held in memory)."""
    fh.seek(0, 2)
    size = fh.tell()
    tail_start = max(0, size - (22 + 65535))
    fh.seek(tail_start)
    tail = fh.read()
    at = tail.rfind(_EOCD)
    if at < 0 or len(tail) - at < 22:
        raise InvalidArchiveError(f"{name}: not a readable zip archive", file=name)
    (entries,) = struct.unpack("<H", tail[at + 10 : at + 12])
    fh.seek(0)
    return entries


def _read_member(
    archive: zipfile.ZipFile,
    info: zipfile.ZipInfo,
    label: str,
    settings: Settings,
    budget: _Budget,
) -> tuple[bytes, str]:
    """A member's bytes and sha256, inflated chunk by chunk under every limit."""
    cap = settings.max_file_bytes
    ratio_cap = max(settings.max_zip_ratio * max(info.compress_size, 1), _RATIO_FLOOR)
    if info.file_size > cap:
        raise TooLargeError(
            f"{label}: {info.file_size} bytes unpacked, over the limit of {cap} bytes per "
            "file (SEGXFER_MAX_FILE_BYTES)",
            file=label,
        )
    if info.file_size > ratio_cap:
        raise _ratio_error(label, info, settings)
    chunks: list[bytes] = []
    digest = hashlib.sha256()
    read = 0
    with archive.open(info) as fh:
        while True:
            chunk = fh.read(_CHUNK)
            if not chunk:
                break
            read += len(chunk)
            if read > cap:
                raise TooLargeError(
                    f"{label}: over the limit of {cap} bytes per file (SEGXFER_MAX_FILE_BYTES)",
                    file=label,
                )
            if read > ratio_cap:
                raise _ratio_error(label, info, settings)
            budget.take(len(chunk), label)
            digest.update(chunk)
            chunks.append(chunk)
    return b"".join(chunks), digest.hexdigest()


def _ratio_error(label: str, info: zipfile.ZipInfo, settings: Settings) -> TooLargeError:
    return TooLargeError(
        f"{label}: unpacks to more than {settings.max_zip_ratio:g} times its "
        f"{info.compress_size} packed bytes (SEGXFER_MAX_ZIP_RATIO): refused as a zip bomb",
        file=label,
    )


def _expand_zip(
    upload: UploadFile, name: str, settings: Settings, budget: _Budget, room: int
) -> list[MeshFile]:
    fh = upload.file
    try:
        entries = _entry_count(fh, name)
    except _ARCHIVE_ERRORS as exc:
        raise InvalidArchiveError(f"{name}: not a readable zip archive", file=name) from exc
    if entries == 0xFFFF or entries > 4 * settings.max_files:
        raise TooManyFilesError(
            f"{name}: {entries} entries; at most {4 * settings.max_files} per zip "
            "(SEGXFER_MAX_FILES mesh files, with folders and hidden files)",
        )
    try:
        archive = zipfile.ZipFile(fh)
    except _ARCHIVE_ERRORS as exc:
        raise InvalidArchiveError(f"{name}: not a readable zip archive", file=name) from exc
    out: list[MeshFile] = []
    with archive:
        for info in archive.infolist():
            member = _safe_member(name, info.filename)
            if (
                info.is_dir()
                or member.startswith("__MACOSX/")
                or posixpath.basename(member).startswith(".")
            ):
                continue
            label = f"{name}/{member}"
            _check_name(label)
            file_type = file_type_of(member)
            if file_type is None:
                raise UnsupportedFileTypeError(
                    f"{label}: not a mesh file (supported: {', '.join(SUPPORTED_FILE_TYPES)})",
                    file=label,
                )
            if len(out) >= room:
                raise TooManyFilesError(
                    f"more than {settings.max_files} mesh files in one upload (SEGXFER_MAX_FILES)",
                )
            try:
                content, sha256 = _read_member(archive, info, label, settings, budget)
            except _ARCHIVE_ERRORS as exc:
                raise InvalidArchiveError(
                    f"{label}: cannot be unpacked ({type(exc).__name__.lower()}: corrupt data)",
                    file=label,
                ) from exc
            out.append(MeshFile(label, content, file_type, sha256))
    return out


def collect_mesh_files(uploads: list[UploadFile], settings: Settings) -> list[MeshFile]:
    """Every mesh file of an upload, in order; a zip contributes its members.

    Each upload's spooled file is closed once read (the request's own copy of the
    bytes, freed before parsing rather than after the response).

    Raises a :class:`~segxferd.errors.ServiceError` (nothing read is kept): 400 an
    unsafe zip member path, 413 a file, the unzipped total, a compression ratio or the
    count over its limit, 415 a file that is not a mesh or zip, 422 an unreadable or
    corrupt zip, a file name too long or with control characters, an empty upload.
    """
    files: list[MeshFile] = []
    budget = _Budget(settings.max_unzipped_bytes)
    for upload in uploads:
        name = upload.filename or "upload"
        _check_name(name)
        try:
            if name.lower().endswith(".zip"):
                files.extend(
                    _expand_zip(upload, name, settings, budget, settings.max_files - len(files))
                )
            else:
                files.append(_read_plain(upload, name, settings, budget))
        finally:
            # Read: its spooled copy (in memory up to 1 MB a file, so a 1,000-file
            # request's whole body) is released now, not when the response is sent.
            upload.file.close()
        if len(files) > settings.max_files:
            raise TooManyFilesError(
                f"more than {settings.max_files} mesh files in one upload (SEGXFER_MAX_FILES)",
            )
    if not files:
        raise EmptyUploadError("the upload holds no mesh files")
    return files
