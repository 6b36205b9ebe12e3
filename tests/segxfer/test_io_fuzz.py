"""The mesh parsers fed mutated real files (bytes flipped, inserted, truncated, numbers
made huge): every outcome is a valid mesh or a typed :class:`segxfer.errors.MeshError`
naming the file — never a ``ValueError``, ``OverflowError`` or other built-in — in
bounded time per example (hypothesis' deadline)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from segxfer.errors import MeshError
from segxfer.io import load_mesh
from segxfer.mesh import Mesh


def _samples() -> dict[str, bytes]:
    """A small closed mesh (an icosphere, 80 faces) written in every supported format."""
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    out = {}
    for file_type in ("off", "obj", "stl", "ply", "glb"):
        data = sphere.export(file_type=file_type)
        out[file_type] = data.encode() if isinstance(data, str) else bytes(data)
    out["ply_ascii"] = sphere.export(file_type="ply", encoding="ascii")
    return out


SAMPLES = _samples()

#: Tokens a mutation may splice in: huge, non-finite, negative and malformed numbers.
_TOKENS = [
    b"1e308",
    b"-1e200",
    b"nan",
    b"inf",
    b"9223372036854775808",
    b"99999999999999999999999",
    b"-1",
    b"0",
    b"\x00",
    b"\xff\xfe",
    b"\n",
    b" ",
    b"f",
    b"v",
    b"3",
    b"element face 4294967295\n",
]


@st.composite
def mutated(draw: st.DrawFn, data: bytes) -> bytes:
    """``data`` with a few random edits: flip, insert a token, delete a span, truncate."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "overwrite"]))
        at = draw(st.integers(0, max(len(buf) - 1, 0)))
        if op == "flip" and buf:
            buf[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            buf[at:at] = draw(st.sampled_from(_TOKENS))
        elif op == "delete":
            del buf[at : at + draw(st.integers(1, 64))]
        elif op == "truncate":
            del buf[at:]
        elif op == "overwrite":
            token = draw(st.sampled_from(_TOKENS))
            buf[at : at + len(token)] = token
    return bytes(buf)


def _load(data: bytes, file_type: str) -> None:
    try:
        mesh = load_mesh(data, file_type=file_type, name=f"fuzz.{file_type}")
    except MeshError as exc:
        assert exc.source == f"fuzz.{file_type}"
        assert exc.reason
        return
    assert isinstance(mesh, Mesh)
    assert np.isfinite(mesh.vertices).all()
    assert len(mesh.faces) >= 4


FUZZ = settings(
    max_examples=60, deadline=2000, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)


@pytest.mark.parametrize("sample", sorted(SAMPLES))
@FUZZ
@given(data=st.data())
def test_mutated_files_raise_only_mesh_errors(sample: str, data: st.DataObject) -> None:
    file_type = sample.split("_")[0]
    _load(data.draw(mutated(SAMPLES[sample])), file_type)


@pytest.mark.parametrize("sample", sorted(SAMPLES))
def test_the_unmutated_samples_load(sample: str) -> None:
    mesh = load_mesh(SAMPLES[sample], file_type=sample.split("_")[0], name="x")
    assert len(mesh.faces) == 80


@pytest.mark.parametrize(
    ("file_type", "data", "reason"),
    [
        (
            "off",
            b"OFF\n4 4 0\n0 0 0\n1e300 0 0\n0 1e300 0\n0 0 1e300\n" + b"3 0 1 2\n" * 4,
            "beyond",
        ),
        ("off", b"OFF\n4 4 0\n0 0 0\n1e200 0 0\n0 1 0\n0 0 1\n" + b"3 0 1 2\n" * 4, "beyond"),
        ("off", b"OFF\n9223372036854775808 4 0\n0 0 0\n", "64-bit"),
        ("obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n", "64-bit"),
        ("off", b"OFF\n4 4 0\n0 0 0\nnan 0 0\n0 1 0\n0 0 1\n" + b"3 0 1 2\n" * 4, "non-finite"),
    ],
)
def test_probe_files_are_typed_errors(file_type: str, data: bytes, reason: str) -> None:
    with pytest.raises(MeshError, match=reason):
        load_mesh(data, file_type=file_type, name="probe")


def test_a_binary_stl_declaring_2_to_the_32_faces_is_a_mesh_error() -> None:
    data = b"\x00" * 80 + struct.pack("<I", 2**32 - 1) + b"\x00" * 100
    with pytest.raises(MeshError):
        load_mesh(data, file_type="stl", name="probe")
