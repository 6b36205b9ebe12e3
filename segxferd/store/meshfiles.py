"""A mesh file parsed and validated apart from any database work: :func:`parse_mesh_file`
turns the bytes into a picklable :class:`ParsedMesh` (run in a process pool by the API,
outside any transaction), and :func:`segxferd.store.repo.add_parsed_mesh` stores it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from segxfer.io import load_mesh

__all__ = ["ParsedMesh", "parse_mesh_file", "sha256_of"]


@dataclass(frozen=True)
class ParsedMesh:
    """What a stored mesh row needs from its file.

    ``vertices`` ``(n, 3) float64`` (duplicates merged) and ``faces`` ``(m, 3) int64``
    (degenerate triangles dropped, polygons fanned), in file units;
    ``input_face_index`` ``(m,) int64`` the file's face of each triangle and
    ``n_input_faces`` the file's face count.
    """

    vertices: np.ndarray
    faces: np.ndarray
    n_input_faces: int
    input_face_index: np.ndarray


def sha256_of(data: bytes) -> str:
    """The hex sha256 a mesh is content-addressed by."""
    return hashlib.sha256(data).hexdigest()


def parse_mesh_file(data: bytes, file_type: str, name: str) -> ParsedMesh:
    """Parse and validate one mesh file with :func:`segxfer.io.load_mesh`.

    Raises :class:`segxfer.errors.MeshError` (naming ``name``) for anything the file
    gets wrong; touches no database, so it can run in another process.
    """
    mesh = load_mesh(data, file_type=file_type, name=name)
    return ParsedMesh(
        vertices=np.array(mesh.vertices, dtype=np.float64),
        faces=np.array(mesh.faces, dtype=np.int64),
        n_input_faces=int(mesh.n_input_faces),
        input_face_index=np.asarray(mesh.input_face_index, dtype=np.int64),
    )
