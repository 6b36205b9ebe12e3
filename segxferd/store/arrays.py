"""Column types holding numpy arrays as portable ``.npy`` / ``.npz`` bytes.

Both types store the standard numpy file formats (readable by any numpy, no
pickles: ``allow_pickle=False`` on write and read), over ``LargeBinary``
(``BLOB`` on SQLite, ``BYTEA`` on Postgres). ``None`` passes through as NULL.
"""

from __future__ import annotations

import ast
import io
import math
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from sqlalchemy import LargeBinary
from sqlalchemy.engine import Dialect
from sqlalchemy.types import TypeDecorator

__all__ = [
    "NumpyArchive",
    "NumpyArray",
    "dump_archive",
    "dump_array",
    "load_archive",
    "load_array",
    "load_stacked",
]


def _check_dtype(a: np.ndarray, what: str) -> None:
    if a.dtype.hasobject:
        raise TypeError(
            f"{what}: arrays of dtype {a.dtype} hold Python objects and cannot be stored "
            "without pickling; convert to a numeric, bool or fixed-width string dtype"
        )


def dump_array(value: Any) -> bytes:
    """``.npy`` bytes of ``np.asarray(value)``; raises TypeError for object dtypes."""
    a = np.asarray(value)
    _check_dtype(a, "NumpyArray")
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


_NPY_MAGIC = b"\x93NUMPY"


@lru_cache(maxsize=1024)
def _npy_header(header: bytes) -> tuple[np.dtype, tuple[int, ...], bool] | None:
    """``(dtype, shape, fortran_order)`` of a ``.npy`` header dict, or None if unusual.

    Parsed once per distinct header: rows of one column share a handful of headers,
    and numpy's own header parsing (``ast.literal_eval``) costs ~50 µs per array,
    which dominated reading a page of grasps.
    """
    try:
        d = ast.literal_eval(header.decode("latin1"))
        dtype = np.dtype(d["descr"])
        shape = tuple(int(n) for n in d["shape"])
        fortran = bool(d["fortran_order"])
    except (ValueError, SyntaxError, KeyError, TypeError):
        return None
    if dtype.hasobject or set(d) != {"descr", "shape", "fortran_order"}:
        return None
    return dtype, shape, fortran


def load_array(data: bytes) -> np.ndarray:
    """The array stored by :func:`dump_array` (a writable copy).

    Standard ``.npy`` bytes are decoded directly from the buffer with a cached header
    parse; anything else (another format version, a header this does not recognise)
    goes through :func:`numpy.load` with ``allow_pickle=False``.
    """
    view = memoryview(data)
    if bytes(view[:6]) == _NPY_MAGIC and len(view) >= 10:
        major = view[6]
        if major == 1:
            start, hlen = 10, int.from_bytes(view[8:10], "little")
        elif major in (2, 3):
            start, hlen = 12, int.from_bytes(view[8:12], "little")
        else:
            start, hlen = 0, 0
        parsed = _npy_header(bytes(view[start : start + hlen])) if start else None
        if parsed is not None:
            dtype, shape, fortran = parsed
            count = math.prod(shape)
            if len(view) - start - hlen == count * dtype.itemsize:
                flat = np.frombuffer(view, dtype=dtype, count=count, offset=start + hlen)
                return flat.reshape(shape, order="F" if fortran else "C").copy(order="K")
    return np.load(io.BytesIO(data), allow_pickle=False)


@lru_cache(maxsize=64)
def _npy_prefix(shape: tuple[int, ...], dtype: str) -> bytes:
    """The ``.npy`` header :func:`dump_array` writes for arrays of ``shape``/``dtype``."""
    return dump_array(np.zeros(shape, dtype=dtype))[
        : -math.prod(shape) * np.dtype(dtype).itemsize or None
    ]


def load_stacked(blobs: Sequence[bytes], shape: tuple[int, ...], dtype: str = "<f8") -> np.ndarray:
    """``(len(blobs), *shape)`` array of many stored arrays of one ``shape``/``dtype``.

    When every blob is the standard header followed by its data (what
    :func:`dump_array` writes) the blobs are joined, checked and read as one buffer;
    otherwise each blob is read by :func:`load_array`. Raises ValueError when a blob
    holds another shape.
    """
    shape = tuple(shape)
    prefix = _npy_prefix(shape, dtype)
    n, width = len(blobs), len(prefix) + math.prod(shape) * np.dtype(dtype).itemsize
    joined = b"".join(blobs)
    if len(joined) == n * width:
        table = np.frombuffer(joined, dtype=np.uint8).reshape(n, width)
        if (table[:, : len(prefix)] == np.frombuffer(prefix, dtype=np.uint8)).all():
            return table[:, len(prefix) :].copy().view(dtype).reshape(n, *shape)
    out = np.empty((n, *shape), dtype=dtype)
    for i, b in enumerate(blobs):
        a = load_array(b)
        if a.shape != shape:
            raise ValueError(f"stored array {i} has shape {a.shape}, expected {shape}")
        out[i] = a
    return out


def dump_archive(arrays: Mapping[str, Any]) -> bytes:
    """``.npz`` bytes (uncompressed) of a name → array mapping; no object dtypes."""
    converted = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        _check_dtype(a, f"NumpyArchive[{name!r}]")
        converted[name] = a
    if "allow_pickle" in converted:  # numpy >= 2.1 takes it for savez's own keyword
        raise ValueError("NumpyArchive: 'allow_pickle' cannot name an array")
    buf = io.BytesIO()
    # No allow_pickle=False here: numpy < 2.1 has no such keyword and would store it as
    # an array; _check_dtype has already refused every object array.
    np.savez(buf, **converted)
    return buf.getvalue()


def load_archive(data: bytes) -> dict[str, np.ndarray]:
    """The name → array mapping stored by :func:`dump_archive`."""
    with np.load(io.BytesIO(data), allow_pickle=False) as npz:
        return {name: npz[name] for name in npz.files}


class NumpyArray(TypeDecorator[np.ndarray]):
    """One numpy array (any shape, numeric/bool/fixed-string dtype) as ``.npy`` bytes.

    Dtype and shape round-trip exactly. Object arrays raise ``TypeError`` on bind.
    In-place changes are not tracked by the ORM: assign a new array to update.
    """

    impl = LargeBinary
    cache_ok = True

    def process_bind_param(self, value: Any, dialect: Dialect) -> bytes | None:
        return None if value is None else dump_array(value)

    def process_result_value(self, value: Any, dialect: Dialect) -> np.ndarray | None:
        return None if value is None else load_array(bytes(value))

    def compare_values(self, x: Any, y: Any) -> bool:
        if x is None or y is None:
            return x is y
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype != y.dtype or x.shape != y.shape:
            return False
        return bool(np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"))


class NumpyArchive(TypeDecorator[dict[str, np.ndarray]]):
    """A ``dict[str, ndarray]`` as one uncompressed ``.npz`` archive (no pickles)."""

    impl = LargeBinary
    cache_ok = True

    def process_bind_param(self, value: Any, dialect: Dialect) -> bytes | None:
        return None if value is None else dump_archive(value)

    def process_result_value(self, value: Any, dialect: Dialect) -> dict[str, np.ndarray] | None:
        return None if value is None else load_archive(bytes(value))

    def compare_values(self, x: Any, y: Any) -> bool:
        if x is None or y is None:
            return x is y
        if set(x) != set(y):
            return False
        return all(NumpyArray().compare_values(x[k], y[k]) for k in x)
