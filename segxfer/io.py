"""Reading mesh files: the OFF, OBJ, STL, PLY and GLB readers and :func:`load_mesh`.

A file is parsed here into vertices and polygons, triangulated, and handed to the
validation of :mod:`segxfer.mesh`, so :func:`load_mesh` returns a validated
:class:`~segxfer.mesh.Mesh` or raises a typed error from :mod:`segxfer.errors`
naming the file and the reason (the order of the checks is listed in
:mod:`segxfer.mesh`).

Readers and face order
----------------------
Per-face data that comes with a mesh (for example the lines of a PSB ``.seg``
file) is aligned with the face order of the *input file*, so the readers keep it:

* ``stl``, ``ply`` and ``glb`` are read through :func:`trimesh.load` with
  ``force="mesh"`` and ``process=False``, which keeps the face order. A GLB scene
  of several geometries is concatenated in scene order; its input face order is
  that concatenation. trimesh triangulates PLY polygons by stacking all triangles
  first, then the first halves of all quads, then the second halves, so the
  polygon of each triangle cannot be recovered from its output: a PLY whose face
  element count differs from the triangle count raises :class:`MeshFormatError`
  instead of silently mis-mapping faces.
* ``off`` and ``obj`` are read by the small polygon readers in this module, not by
  trimesh. trimesh's OFF reader reorders the triangles of any file with polygons
  in the same way as PLY, and its OBJ reader reorders faces across ``usemtl``
  blocks even with ``process=False`` (it pops face chunks from the end), so
  neither preserves the input face order in general (checked with trimesh 5.2).
  The readers here keep the polygon order, ignore everything except vertex
  positions and face vertex indices (colours, normals, texture coordinates,
  materials, groups, ``#`` comments), accept OBJ negative (relative) indices and
  ``v/vt/vn`` references, and triangulate each polygon with ``k`` vertices as a
  fan of ``k - 2`` triangles ``(v0, vi, vi+1)`` (exact for convex polygons).
  Binary OFF is not supported.
"""

from __future__ import annotations

import io
import os
import re
from typing import BinaryIO

import numpy as np
import trimesh

from segxfer.errors import MeshFormatError
from segxfer.mesh import Mesh, _build_mesh  # the validation shared with mesh_from_arrays

__all__ = ["SUPPORTED_FILE_TYPES", "load_mesh"]

#: File types :func:`load_mesh` reads, lower case without the leading dot.
SUPPORTED_FILE_TYPES: tuple[str, ...] = ("off", "obj", "stl", "ply", "glb")

# Longest whitespace-free token accepted by the text readers (guards memory use
# when a binary file is fed to a text reader).
_MAX_TOKEN_BYTES = 256
# lookup table: byte -> is ASCII whitespace (the bytes ``bytes.split()`` splits on)
_IS_SPACE = np.zeros(256, dtype=bool)
_IS_SPACE[np.frombuffer(b" \t\n\r\x0b\x0c", dtype=np.uint8)] = True
_OFF_HEADER = re.compile(rb"(ST)?C?N?OFF")


def load_mesh(
    source: str | os.PathLike[str] | bytes | bytearray | memoryview | BinaryIO,
    file_type: str | None = None,
    name: str | None = None,
) -> Mesh:
    """Load a triangle mesh from a file, bytes or a binary file object and validate it.

    Parameters
    ----------
    source : str, os.PathLike, bytes or binary file object
        A file path, or the file's content (``bytes``, ``bytearray``,
        ``memoryview`` or an object with ``read()``).
    file_type : str, optional
        One of ``"off"``, ``"obj"``, ``"stl"``, ``"ply"``, ``"glb"`` (case-insensitive,
        leading dot allowed). Required for content; for a path it overrides the
        suffix.
    name : str, optional
        Name used in messages and stored as :attr:`Mesh.source`. Defaults to the
        path, the file object's ``name``, or ``"<bytes>"``.

    Returns
    -------
    Mesh

    Raises
    ------
    MeshFormatError
        Unreadable file, unsupported or missing type, parse failure, no faces,
        polygons that cannot be mapped back, face indices out of range.
    MeshGeometryError
        Non-finite coordinates, fewer than 4 faces after cleanup, zero area.
    MeshTopologyError
        More than one edge-connected component.
    """
    data, file_type, label = _read_source(source, file_type, name)
    vertices, triangles, triangle_input, n_input = _parse(data, file_type, label)
    return _build_mesh(vertices, triangles, triangle_input, n_input, label)


# =========================================================================== readers


def _normalize_file_type(file_type: str, label: str) -> str:
    """Lower-case ``file_type`` without a leading dot; raise if unsupported."""
    normalized = str(file_type).strip().lower().lstrip(".")
    if normalized not in SUPPORTED_FILE_TYPES:
        raise MeshFormatError(
            label,
            f"unsupported file type {file_type!r}; supported types are "
            f"{', '.join(SUPPORTED_FILE_TYPES)}",
        )
    return normalized


def _read_source(source: object, file_type: str | None, name: str | None) -> tuple[bytes, str, str]:
    """Return ``(content, normalized file type, label)`` for any accepted source."""
    if isinstance(source, str | os.PathLike):
        path = os.fspath(source)
        label = str(name) if name is not None else str(path)
        if file_type is None:
            suffix = os.path.splitext(str(path))[1]
            if not suffix:
                raise MeshFormatError(
                    label,
                    "cannot tell the file type: the path has no suffix; pass file_type "
                    f"(one of {', '.join(SUPPORTED_FILE_TYPES)})",
                )
            file_type = suffix
        file_type = _normalize_file_type(file_type, label)
        try:
            with open(path, "rb") as handle:
                data = handle.read()
        except OSError as exc:
            raise MeshFormatError(label, f"cannot read file: {exc.strerror or exc}") from exc
    else:
        label = name if name is not None else str(getattr(source, "name", "<bytes>"))
        label = str(label)
        if isinstance(source, bytes | bytearray | memoryview):
            data = bytes(source)
        elif hasattr(source, "read"):
            try:
                data = source.read()
            except (OSError, ValueError) as exc:
                raise MeshFormatError(label, f"cannot read file object: {exc}") from exc
            if isinstance(data, str):
                data = data.encode("utf-8")
            if not isinstance(data, bytes | bytearray):
                raise MeshFormatError(
                    label, f"file object returned {type(data).__name__}, expected bytes"
                )
            data = bytes(data)
        else:
            raise MeshFormatError(
                label,
                f"unsupported source of type {type(source).__name__}; pass a path, "
                "bytes or a binary file object",
            )
        if file_type is None:
            raise MeshFormatError(
                label,
                "file_type is required when loading from bytes or a file object "
                f"(one of {', '.join(SUPPORTED_FILE_TYPES)})",
            )
        file_type = _normalize_file_type(file_type, label)
    if not data.strip():
        raise MeshFormatError(label, f"the {file_type.upper()} data is empty")
    return data, file_type, label


def _parse(
    data: bytes, file_type: str, label: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Parse content into ``(vertices (n,3) float64, triangles (t,3) int64, triangle_input (t,) int64, n_input)``."""
    if file_type == "off":
        vertices, flat, sizes = _parse_off(data, label)
    elif file_type == "obj":
        vertices, flat, sizes = _parse_obj(data, label)
    else:
        vertices, triangles = _parse_with_trimesh(data, file_type, label)
        return vertices, triangles, np.arange(len(triangles), dtype=np.int64), len(triangles)
    if len(sizes) == 0:
        raise MeshFormatError(label, f"the {file_type.upper()} data contains no faces")
    triangles, owner = _fan_triangulate(flat, sizes)
    return vertices, triangles, owner, len(sizes)


def _parse_with_trimesh(data: bytes, file_type: str, label: str) -> tuple[np.ndarray, np.ndarray]:
    """Read STL, PLY or GLB content through trimesh, keeping the face order."""
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on malformed input
        raise MeshFormatError(
            label, f"cannot parse as {file_type.upper()}: {type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshFormatError(
            label,
            f"the {file_type.upper()} data holds no triangle mesh (got {type(loaded).__name__})",
        )
    vertices = np.asarray(loaded.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshFormatError(label, f"the {file_type.upper()} data contains no faces")
    if file_type == "ply":
        declared = _ply_declared_face_count(data)
        if declared is not None and declared != len(faces):
            raise MeshFormatError(
                label,
                f"the PLY file declares {declared} polygons that trimesh triangulated into "
                f"{len(faces)} triangles in an order that cannot be mapped back to the input "
                "faces; triangulate the file beforehand or save it as OFF or OBJ",
            )
    return vertices, faces


def _ply_declared_face_count(data: bytes) -> int | None:
    """Number of elements in the ``face`` element of a PLY header, or None if absent."""
    end = data.find(b"end_header")
    header = data[: end if end >= 0 else 0]
    match = re.search(rb"^\s*element\s+face\s+(\d+)", header, flags=re.MULTILINE)
    return int(match.group(1)) if match else None


def _tokenize(data: bytes, label: str, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Split text into whitespace-separated tokens with the (dense) index of their line.

    Parameters
    ----------
    data : bytes
        Text with ``\\n`` line ends.

    Returns
    -------
    tokens : (k,) bytes array
    line : (k,) int64
        Index of each token's line among the non-empty lines, non-decreasing.
    """
    raw = np.frombuffer(data, dtype=np.uint8)
    is_space = _IS_SPACE[raw]
    previous_space = np.concatenate(([True], is_space[:-1]))
    starts = np.flatnonzero(~is_space & previous_space)
    ends = np.flatnonzero(~is_space & np.concatenate((is_space[1:], [True]))) + 1
    if len(starts) and int((ends - starts).max()) > _MAX_TOKEN_BYTES:
        raise MeshFormatError(
            label, f"not {kind} text: found a token longer than {_MAX_TOKEN_BYTES} bytes"
        )
    tokens = np.array(data.split(), dtype=np.bytes_)
    if len(tokens) != len(starts):  # pragma: no cover - both split on the same bytes
        raise MeshFormatError(label, f"cannot tokenize the {kind} text")
    newlines_before = np.searchsorted(np.flatnonzero(raw == ord("\n")), starts)
    _, line = np.unique(newlines_before, return_inverse=True)
    return tokens, line.reshape(-1).astype(np.int64)


def _line_layout(line: np.ndarray, n_lines: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For tokens with dense line ids ``line`` (k,): first token of each line (n_lines,),
    token count of each line (n_lines,), and each token's position within its line (k,)."""
    first = np.searchsorted(line, np.arange(n_lines))
    counts = np.bincount(line, minlength=n_lines)
    position = np.arange(len(line)) - first[line]
    return first, counts, position


def _to_numbers(tokens: np.ndarray, dtype: type, label: str, what: str) -> np.ndarray:
    """Convert a bytes token array to ``dtype``, raising MeshFormatError on bad tokens."""
    try:
        return tokens.astype(dtype)
    except ValueError as exc:
        raise MeshFormatError(label, f"invalid {what}: {exc}") from exc
    except OverflowError:
        raise MeshFormatError(
            label, f"invalid {what}: a number beyond the 64-bit integer range"
        ) from None


def _strip_comments(data: bytes) -> bytes:
    """Normalize line ends and drop ``#`` comments."""
    data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    return re.sub(rb"#[^\n]*", b"", data)


def _parse_off(data: bytes, label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse ASCII OFF into ``(vertices (n,3) float64, flat polygon indices (s,) int64, sizes (p,) int64)``."""
    tokens, line = _tokenize(_strip_comments(data), label, "OFF")
    if len(tokens) == 0 or not _OFF_HEADER.fullmatch(bytes(tokens[0]).upper()):
        head = bytes(tokens[0][:16]) if len(tokens) else b""
        raise MeshFormatError(label, f"not an OFF file: the header is {head!r}, expected 'OFF'")
    n_lines = int(line[-1]) + 1
    first, counts, position = _line_layout(line, n_lines)
    count_line = int(line[1]) if len(tokens) > 1 else 0
    count_tokens = tokens[(line == count_line) & (np.arange(len(tokens)) >= 1)]
    if len(count_tokens) and count_tokens[0].upper() == b"BINARY":
        raise MeshFormatError(label, "binary OFF is not supported; save the mesh as ASCII OFF")
    if len(count_tokens) < 2:
        raise MeshFormatError(label, "the OFF header lacks the vertex and face counts")
    n_vertices, n_faces = (
        int(x) for x in _to_numbers(count_tokens[:2], np.int64, label, "OFF counts")
    )
    if n_vertices < 0 or n_faces < 0:
        raise MeshFormatError(
            label, f"negative OFF counts ({n_vertices} vertices, {n_faces} faces)"
        )
    available = n_lines - count_line - 1
    if available < n_vertices + n_faces:
        raise MeshFormatError(
            label,
            f"the OFF header declares {n_vertices} vertices and {n_faces} faces but only "
            f"{available} data lines follow",
        )
    vertex_lines = np.arange(count_line + 1, count_line + 1 + n_vertices)
    face_lines = np.arange(count_line + 1 + n_vertices, count_line + 1 + n_vertices + n_faces)

    short = np.flatnonzero(counts[vertex_lines] < 3)
    if len(short):
        raise MeshFormatError(
            label,
            f"{len(short)} OFF vertex lines have fewer than 3 coordinates "
            f"(first: vertex {int(short[0])})",
        )
    in_vertex = (line > count_line) & (line <= count_line + n_vertices)
    vertices = _to_numbers(
        tokens[in_vertex & (position < 3)], np.float64, label, "OFF vertex coordinate"
    ).reshape(-1, 3)

    sizes = _to_numbers(tokens[first[face_lines]], np.int64, label, "OFF face size")
    bad = np.flatnonzero((sizes < 3) | (counts[face_lines] < sizes + 1))
    if len(bad):
        j = int(bad[0])
        raise MeshFormatError(
            label,
            f"{len(bad)} OFF faces are malformed (fewer than 3 vertices or fewer indices than "
            f"declared); first: face {j} declares {int(sizes[j])} vertices and lists "
            f"{int(counts[face_lines[j]]) - 1} values",
        )
    size_of_line = np.zeros(n_lines, dtype=np.int64)
    size_of_line[face_lines] = sizes
    in_face = (position >= 1) & (position <= size_of_line[line])
    flat = _to_numbers(tokens[in_face], np.int64, label, "OFF face index")
    return vertices, flat, sizes


def _parse_obj(data: bytes, label: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse Wavefront OBJ into ``(vertices (n,3) float64, flat polygon indices (s,) int64, sizes (p,) int64)``.

    Only ``v`` and ``f`` statements are used; ``v/vt/vn`` references keep the
    vertex part; negative indices count back from the last vertex defined so far.
    """
    data = _strip_comments(data).replace(b"\\\n", b" ")
    # keep only vertex and face statements, and only the vertex part of "12/4/7"
    data = b"\n".join(re.findall(rb"^[ \t]*[vf][ \t][^\n]*", data, flags=re.MULTILINE))
    data = re.sub(rb"/\S*", b"", data)
    tokens, line = _tokenize(data, label, "OBJ")
    if len(tokens) == 0:
        raise MeshFormatError(label, "not an OBJ file: it has no 'v' or 'f' statements")
    n_lines = int(line[-1]) + 1
    first, counts, position = _line_layout(line, n_lines)
    keyword = tokens[first]
    is_vertex_line = keyword == b"v"
    is_face_line = keyword == b"f"
    if not is_vertex_line.any():
        raise MeshFormatError(label, "not an OBJ file: it has no 'v' vertex lines")
    short = np.flatnonzero(is_vertex_line & (counts < 4))
    if len(short):
        raise MeshFormatError(label, f"{len(short)} OBJ 'v' lines have fewer than 3 coordinates")
    vertices = _to_numbers(
        tokens[is_vertex_line[line] & (position >= 1) & (position <= 3)],
        np.float64,
        label,
        "OBJ vertex coordinate",
    ).reshape(-1, 3)

    sizes = counts[is_face_line] - 1
    if np.any(sizes < 3):
        raise MeshFormatError(
            label, f"{int(np.sum(sizes < 3))} OBJ 'f' lines have fewer than 3 vertices"
        )
    in_face = is_face_line[line] & (position >= 1)
    raw = _to_numbers(tokens[in_face], np.int64, label, "OBJ face index")
    if np.any(raw == 0):
        raise MeshFormatError(label, "OBJ face index 0 is invalid (OBJ indices start at 1)")
    defined_before = np.cumsum(is_vertex_line)[line[in_face]]
    flat = np.where(raw > 0, raw - 1, defined_before + raw)
    return vertices, flat, sizes


def _fan_triangulate(flat: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate polygons as fans.

    Parameters
    ----------
    flat : (sum(sizes),) int64
        Vertex indices of all polygons, concatenated.
    sizes : (p,) int64
        Number of vertices of each polygon, all >= 3.

    Returns
    -------
    triangles : (sum(sizes - 2), 3) int64
        ``(v0, vi, vi+1)`` for ``i = 1 .. k-2`` of each polygon, polygons in order.
    owner : (sum(sizes - 2),) int64
        Polygon index of each triangle.
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    per_polygon = sizes - 2
    owner = np.repeat(np.arange(len(sizes), dtype=np.int64), per_polygon)
    polygon_start = np.cumsum(sizes) - sizes
    triangle_start = np.cumsum(per_polygon) - per_polygon
    step = np.arange(len(owner), dtype=np.int64) - triangle_start[owner] + 1
    base = polygon_start[owner]
    triangles = np.column_stack((flat[base], flat[base + step], flat[base + step + 1]))
    return triangles.astype(np.int64), owner
