"""Argument checks shared by every entry point of segxfer.

One rule per kind of argument, so two functions never disagree about what a seed
or a point array is (the idea of scikit-learn's ``utils/validation.py``). Each
check returns the converted value or raises
:class:`~segxfer.errors.ParameterError` whose message names the argument and the
reason.

Seeds
-----
A seed is a non-negative integer (``bool`` is refused, numpy integers are
accepted) or, where randomness is drawn in place, a :class:`numpy.random.Generator`.
``None`` is refused: every result of segxfer is a function of its inputs and its
seed; pass ``numpy.random.default_rng()`` for fresh entropy.

* :func:`check_seed` -> :class:`numpy.random.Generator`, for functions that draw
  random numbers themselves (``int`` seeds go through ``default_rng``).
* :func:`check_int_seed` -> ``int``, for functions that derive several streams
  from one seed (``SeedSequence``, hashed tags), where a Generator cannot serve.

Arrays
------
* :func:`as_points` -> ``(n, 3) float64`` (or ``(b, k, 3)``).
* :func:`vector3` -> ``(3,) float64``.
* :func:`frozen` -> a read-only view, for arrays stored on immutable objects.
"""

from __future__ import annotations

from numbers import Integral
from typing import Any

import numpy as np

from segxfer.errors import ParameterError

__all__ = ["as_points", "check_int_seed", "check_seed", "frozen", "vector3"]


def _is_seed_int(value: Any) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool) and value >= 0


def check_int_seed(seed: Any, name: str = "seed") -> int:
    """Check an integer seed.

    Parameters
    ----------
    seed : int
        A non-negative integer (numpy integers accepted, ``bool`` refused).
    name : str
        The argument's name, used in the message.

    Returns
    -------
    int

    Raises
    ------
    ParameterError
        ``seed`` is not a non-negative integer.
    """
    if not _is_seed_int(seed):
        raise ParameterError(f"{name} must be a non-negative integer, got {seed!r}")
    return int(seed)


def check_seed(seed: Any, name: str = "seed") -> np.random.Generator:
    """Turn a seed into a random generator.

    Parameters
    ----------
    seed : int or numpy.random.Generator
        A non-negative integer (numpy integers accepted, ``bool`` refused), seeding
        ``numpy.random.default_rng``, or a Generator, returned as is (its state
        advances as the caller draws from it).
    name : str
        The argument's name, used in the message.

    Returns
    -------
    numpy.random.Generator

    Raises
    ------
    ParameterError
        ``seed`` is neither a non-negative integer nor a Generator (``None`` included).
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if not _is_seed_int(seed):
        raise ParameterError(
            f"{name} must be a non-negative integer or a numpy.random.Generator, got {seed!r}"
        )
    return np.random.default_rng(int(seed))


def _float_array(value: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name} must be an array of numbers: {exc}") from None


def as_points(
    points: Any,
    name: str,
    *,
    n: int | None = None,
    single: bool = False,
    batch: bool = False,
    finite: bool = True,
) -> np.ndarray:
    """Check and convert an array of 3-D points.

    Parameters
    ----------
    points : (n, 3) float-like
        The points (``(b, k, 3)`` with ``batch=True``; a single ``(3,)`` point with
        ``single=True``).
    name : str
        The argument's name, used in messages.
    n : int, optional
        The number of points required (default: any).
    single : bool
        Accept one ``(3,)`` point and return it as ``(1, 3)``.
    batch : bool
        Require a batch of point sets, ``(b, k, 3)``.
    finite : bool
        Refuse NaN and infinite coordinates (default). Off where NaN rows carry
        meaning or the caller's inputs are already checked.

    Returns
    -------
    (n, 3) float64, or (b, k, 3) float64 with ``batch=True``
        ``points`` itself when it already is a float64 array, else a converted copy.

    Raises
    ------
    ParameterError
        Not numbers, wrong shape, or non-finite coordinates.
    """
    p = _float_array(points, name)
    if single and p.shape == (3,):
        p = p[None]
    if batch:
        if p.ndim != 3 or p.shape[-1] != 3:
            raise ParameterError(f"{name} must have shape (b, k, 3), got {p.shape}")
    elif n is not None:
        if p.shape != (n, 3):
            raise ParameterError(f"{name} must have shape ({n}, 3), got {p.shape}")
    elif p.ndim != 2 or p.shape[1] != 3:
        raise ParameterError(f"{name} must have shape (n, 3), got {p.shape}")
    if finite and not np.isfinite(p).all():
        raise ParameterError(f"{name} must be finite (found NaN or inf)")
    return p


def vector3(value: Any, name: str) -> np.ndarray:
    """Check and convert one finite 3-vector.

    Parameters
    ----------
    value : (3,) float-like
    name : str
        The argument's name, used in messages.

    Returns
    -------
    (3,) float64

    Raises
    ------
    ParameterError
        Not numbers, not shape ``(3,)``, or not finite.
    """
    v = _float_array(value, name)
    if v.shape != (3,):
        raise ParameterError(f"{name} must have shape (3,), got {v.shape}")
    if not np.isfinite(v).all():
        raise ParameterError(f"{name} must be finite, got {v.tolist()}")
    return v


def frozen(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array``.

    Parameters
    ----------
    array : numpy.ndarray
        Any array; it stays writeable itself (callers pass arrays they own, so
        nothing else writes through it).

    Returns
    -------
    numpy.ndarray
        A view with the same shape, dtype and data, ``flags.writeable`` False.
    """
    view = array.view()
    view.setflags(write=False)
    return view
