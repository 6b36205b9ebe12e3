"""Column types holding numpy arrays as portable ``.npy`` / ``.npz`` bytes.

Both types store the standard numpy file formats (readable by any numpy, no
pickles: ``allow_pickle=False`` on write and read), over ``LargeBinary``
(``BLOB`` on SQLite, ``BYTEA`` on Postgres). ``None`` passes through as NULL.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import Any

import numpy as np
from sqlalchemy import LargeBinary
from sqlalchemy.engine import Dialect
from sqlalchemy.types import TypeDecorator

__all__ = ["NumpyArchive", "NumpyArray", "dump_archive", "dump_array", "load_archive", "load_array"]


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


def load_array(data: bytes) -> np.ndarray:
    """The array stored by :func:`dump_array`."""
    return np.load(io.BytesIO(data), allow_pickle=False)


def dump_archive(arrays: Mapping[str, Any]) -> bytes:
    """``.npz`` bytes (uncompressed) of a name → array mapping; no object dtypes."""
    converted = {}
    for name, value in arrays.items():
        a = np.asarray(value)
        _check_dtype(a, f"NumpyArchive[{name!r}]")
        converted[name] = a
    buf = io.BytesIO()
    np.savez(buf, allow_pickle=False, **converted)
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
