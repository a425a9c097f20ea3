"""Input checks shared by the public constructors (private)."""

from __future__ import annotations

import numbers

import numpy as np

from .errors import FormsimError


def real_array(field: str, value, ndim: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 array, or raise naming ``field``."""
    if isinstance(value, str | bytes):
        raise FormsimError(field, f"expected numbers, got the string {value!r}")
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise FormsimError(
            field, "expected a (nested) list of numbers with equal-length rows"
        ) from None
    if ndim is not None and arr.ndim != ndim:
        want = {0: "a number", 1: "a list of numbers", 2: "a list of equal-length rows"}
        raise FormsimError(
            field, f"expected {want.get(ndim, f'{ndim} dimensions')}, got shape {arr.shape}"
        )
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = "" if arr.ndim == 0 else str(list(idx))
        raise FormsimError(field, f"entry {where} is {arr[idx]}; every value must be finite")
    return arr


def real_scalar(field: str, value, *, positive=False, nonnegative=False) -> float:
    """Return ``value`` as a finite float; optionally require > 0 or >= 0."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise FormsimError(field, f"expected a number, got {value!r}")
    x = float(value)
    if not np.isfinite(x):
        raise FormsimError(field, f"({x}) must be finite")
    if positive and not x > 0:
        raise FormsimError(field, f"({x:g}) must be positive")
    if nonnegative and not x >= 0:
        raise FormsimError(field, f"({x:g}) must be non-negative")
    return x


def integer(field: str, value, *, minimum: int | None = None) -> int:
    """Return ``value`` as a Python ``int``, or raise naming ``field``.

    Python and numpy integers pass; ``bool`` (an ``int`` subclass in Python, but never a
    count), floats (even ``2.0``) and strings are refused. With ``minimum``, the value
    must be ``>= minimum``.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Integral):
        raise FormsimError(field, f"expected an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise FormsimError(field, f"({value}) must be >= {minimum}")
    return value


def square_matrix(field: str, value, n: int | None = None) -> np.ndarray:
    """Return a finite square float matrix, optionally of size ``n``."""
    arr = real_array(field, value, ndim=2)
    if arr.shape[0] != arr.shape[1]:
        raise FormsimError(field, f"must be square, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise FormsimError(field, f"must be {n} x {n} for {n} agents, got {arr.shape}")
    return arr
