"""Mesh uploads: the files of a multipart request (zips expanded), checked against the
limits before anything is parsed or stored."""

from __future__ import annotations

import io
import posixpath
import zipfile
from dataclasses import dataclass

from fastapi import UploadFile

from segxfer.io import SUPPORTED_FILE_TYPES
from segxferd.errors import (
    EmptyUploadError,
    InvalidArchiveError,
    TooLargeError,
    TooManyFilesError,
    UnsafeArchiveError,
    UnsupportedFileTypeError,
)
from segxferd.settings import Settings

__all__ = ["MeshFile", "collect_mesh_files", "file_type_of"]


@dataclass(frozen=True)
class MeshFile:
    """One mesh file of an upload: its name (a zip member as ``archive.zip/member``),
    the bytes and the file type (``"off"``, ``"obj"``, ...)."""

    name: str
    data: bytes
    file_type: str


def file_type_of(name: str) -> str | None:
    """The mesh file type of a file name by its suffix, or ``None`` when unsupported."""
    suffix = posixpath.splitext(name.lower())[1].lstrip(".")
    return suffix if suffix in SUPPORTED_FILE_TYPES else None


def _read_limited(upload: UploadFile, limit: int) -> bytes:
    data = upload.file.read(limit + 1)
    if len(data) > limit:
        raise TooLargeError(
            f"{upload.filename}: larger than the limit of {limit} bytes per file "
            "(SEGXFER_MAX_FILE_BYTES)",
            file=upload.filename,
        )
    return data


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


def _expand_zip(name: str, data: bytes, settings: Settings) -> list[MeshFile]:
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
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
            file_type = file_type_of(member)
            if file_type is None:
                raise UnsupportedFileTypeError(
                    f"{label}: not a mesh file (supported: {', '.join(SUPPORTED_FILE_TYPES)})",
                    file=label,
                )
            if info.file_size > settings.max_file_bytes:
                raise TooLargeError(
                    f"{label}: {info.file_size} bytes unpacked, over the limit of "
                    f"{settings.max_file_bytes} bytes per file (SEGXFER_MAX_FILE_BYTES)",
                    file=label,
                )
            try:
                with archive.open(info) as fh:
                    content = fh.read(settings.max_file_bytes + 1)
            except (zipfile.BadZipFile, OSError, RuntimeError, NotImplementedError) as exc:
                raise InvalidArchiveError(
                    f"{label}: cannot be unpacked ({exc})", file=label
                ) from exc
            if len(content) > settings.max_file_bytes:
                raise TooLargeError(
                    f"{label}: over the limit of {settings.max_file_bytes} bytes per file",
                    file=label,
                )
            out.append(MeshFile(label, content, file_type))
            if len(out) > settings.max_files:
                break
    return out


def collect_mesh_files(uploads: list[UploadFile], settings: Settings) -> list[MeshFile]:
    """Every mesh file of an upload, in order; a zip contributes its members.

    Raises a :class:`~segxferd.errors.ServiceError` (nothing read is kept): 400 an
    unsafe zip member path, 413 a file or the count over its limit, 415 a file that is
    not a mesh or zip, 422 an unreadable zip or an empty upload.
    """
    files: list[MeshFile] = []
    for upload in uploads:
        name = upload.filename or "upload"
        data = _read_limited(upload, settings.max_upload_bytes)
        if name.lower().endswith(".zip"):
            files.extend(_expand_zip(name, data, settings))
        else:
            file_type = file_type_of(name)
            if file_type is None:
                raise UnsupportedFileTypeError(
                    f"{name}: not a mesh file or zip (supported: "
                    f"{', '.join(SUPPORTED_FILE_TYPES)}, zip)",
                    file=name,
                )
            if len(data) > settings.max_file_bytes:
                raise TooLargeError(
                    f"{name}: {len(data)} bytes, over the limit of {settings.max_file_bytes} "
                    "bytes per file (SEGXFER_MAX_FILE_BYTES)",
                    file=name,
                )
            files.append(MeshFile(name, data, file_type))
        if len(files) > settings.max_files:
            raise TooManyFilesError(
                f"more than {settings.max_files} mesh files in one upload (SEGXFER_MAX_FILES)",
            )
    if not files:
        raise EmptyUploadError("the upload holds no mesh files")
    return files
