"""Input checks shared by the public constructors (private).

Numbers are numbers: ``bool`` (an ``int`` subclass in Python, and a TOML boolean in a
file) and strings are never read as numbers, integers beyond the float range are refused
by name instead of raising ``OverflowError``, and nested lists deeper than the shape asked
for are refused before anything recurses into them.
"""

from __future__ import annotations

import numbers
import sys

import numpy as np

from .errors import FormsimError

__all__ = [
    "real_array",
    "real_scalar",
    "integer",
    "square_matrix",
    "describe",
    "bounded",
    "MAX_NESTING",
    "COORDINATE_LIMIT",
]

#: Deepest nesting :func:`real_array` reads when no ``ndim`` is asked for (numpy's limit).
MAX_NESTING = 32
# The largest integer that converts to a finite float (float(10**309) raises).
_FLOAT_MAX_INT = int(sys.float_info.max)
# Leaf types read without further checks: the common case, kept fast for big arrays.
_PLAIN = (float, int)


def describe(value) -> str:
    """A short, bounded description of ``value`` for an error message.

    A 400-digit integer is "an integer of 400 digits", not its digits; a long string or
    list is cut, so that every message stays on one line of reasonable length.
    """
    if isinstance(value, bool | np.bool_):
        return repr(bool(value))
    if isinstance(value, int) and not -_FLOAT_MAX_INT <= value <= _FLOAT_MAX_INT:
        return f"an integer of {len(str(abs(value)))} digits"
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list | tuple):
        return f"an array of {len(value)} {'entry' if len(value) == 1 else 'entries'}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _index(idx: tuple[int, ...]) -> str:
    return "".join(f"[{i}]" for i in idx)


def _dims(shape: tuple[int, ...]) -> str:
    return " x ".join(str(k) for k in shape) or "a number"


def _leaf(field: str, x, idx: tuple[int, ...]) -> None:
    """Raise unless ``x`` is a real number (not a bool) that fits in a float."""
    if isinstance(x, bool | np.bool_) or not isinstance(x, numbers.Real):
        where = f"entry {_index(idx)} is " if idx else "got "
        hint = ""
        if isinstance(x, str):
            hint = " (write numbers without quotes)"
        elif isinstance(x, bool | np.bool_):
            hint = " (a boolean is not a number; write 1 or 0)"
        raise FormsimError(field, f"{where}{describe(x)}; expected a number{hint}")
    if isinstance(x, numbers.Integral) and not -_FLOAT_MAX_INT <= int(x) <= _FLOAT_MAX_INT:
        where = f"entry {_index(idx)} is " if idx else "got "
        raise FormsimError(
            field, f"{where}{describe(int(x))}, beyond the float range (about ±1.8e308)"
        )


def _shape(field: str, value, limit: int, idx: tuple[int, ...], want: str) -> tuple[int, ...]:
    """The shape of nested lists ``value``, checking every leaf and the nesting depth."""
    if not isinstance(value, list | tuple):
        _leaf(field, value, idx)
        return ()
    if limit <= 0:
        where = f"entry {_index(idx)} " if idx else ""
        raise FormsimError(field, f"{where}is nested too deeply; expected {want}")
    if len(value) == 0:
        return (0,)
    if isinstance(value[0], list | tuple):
        inner = None
        for i, item in enumerate(value):
            if not isinstance(item, list | tuple):
                raise FormsimError(
                    field, f"entry {_index(idx + (i,))} is {describe(item)}; expected {want}"
                )
            sub = _shape(field, item, limit - 1, idx + (i,), want)
            if inner is None:
                inner = sub
            elif sub != inner:
                raise FormsimError(
                    field,
                    "expected a (nested) list of numbers with equal-length rows; entry "
                    f"{_index(idx + (i,))} has shape {_dims(sub)}, unlike the {_dims(inner)} "
                    f"of entry {_index(idx + (0,))}",
                )
        return (len(value), *inner)
    for i, x in enumerate(value):
        if type(x) in _PLAIN:
            if type(x) is int and not -_FLOAT_MAX_INT <= x <= _FLOAT_MAX_INT:
                _leaf(field, x, idx + (i,))
            continue
        if isinstance(x, list | tuple):
            raise FormsimError(
                field, f"entry {_index(idx + (i,))} is {describe(x)}; expected {want}"
            )
        _leaf(field, x, idx + (i,))
    return (len(value),)


def real_array(field: str, value, ndim: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 array, or raise naming ``field`` and the entry.

    Lists are read strictly: every entry must be a real number (not a bool, not a string)
    that fits in a float, rows must have equal lengths, and the nesting may not go deeper
    than ``ndim`` (or :data:`MAX_NESTING`). numpy arrays must have a numeric dtype.
    """
    want = {
        0: "a number",
        1: "a list of numbers",
        2: "a list of equal-length rows of numbers",
        3: "a list of equal-shape (n, d) blocks",
    }.get(ndim, "nested lists of numbers")
    if isinstance(value, str | bytes):
        raise FormsimError(field, f"expected numbers, got {describe(value)}")
    if isinstance(value, np.ndarray) and value.dtype.kind == "O":
        value = value.tolist()  # entries of any type: read them as a list's
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise FormsimError(
                field, f"expected numbers, got an array of dtype {value.dtype} ({want})"
            )
        arr = np.array(value, dtype=float)
    else:
        if not isinstance(value, list | tuple | numbers.Real | np.bool_):
            raise FormsimError(field, f"expected {want}, got {describe(value)}")
        shape = _shape(field, value, MAX_NESTING, (), want)
        if ndim is not None and len(shape) != ndim:
            raise FormsimError(field, f"expected {want}, got shape {shape}")
        arr = np.array(value, dtype=float)  # cannot fail: _shape checked every entry
    if ndim is not None and arr.ndim != ndim:
        raise FormsimError(field, f"expected {want}, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = "" if arr.ndim == 0 else _index(idx) + " "
        raise FormsimError(field, f"entry {where}is {arr[idx]}; every value must be finite")
    return arr


def real_scalar(field: str, value, *, positive=False, nonnegative=False) -> float:
    """Return ``value`` as a finite float; optionally require > 0 or >= 0."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise FormsimError(field, f"expected a number, got {describe(value)}")
    if isinstance(value, numbers.Integral) and not -_FLOAT_MAX_INT <= int(value) <= _FLOAT_MAX_INT:
        raise FormsimError(
            field, f"got {describe(int(value))}, beyond the float range (about ±1.8e308)"
        )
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
        raise FormsimError(field, f"expected an integer, got {describe(value)}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise FormsimError(field, f"({describe(value)}) must be >= {minimum}")
    return value


def square_matrix(field: str, value, n: int | None = None) -> np.ndarray:
    """Return a finite square float matrix, optionally of size ``n``."""
    arr = real_array(field, value, ndim=2)
    if arr.shape[0] != arr.shape[1]:
        raise FormsimError(field, f"must be square, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise FormsimError(field, f"must be {n} x {n} for {n} agents, got {arr.shape}")
    return arr


#: The largest magnitude of a coordinate, speed or length, m (or m/s): squared distances of
#: such values (``(2e150)^2 d``) stay far inside the float range, so no law's ``||x||^2``
#: overflows at the start.
COORDINATE_LIMIT = 1e150


def bounded(field: str, arr: np.ndarray, limit: float | None = None) -> np.ndarray:
    """Return ``arr`` if every entry has magnitude ``<= limit``, else raise naming the entry.

    ``limit`` defaults to :data:`COORDINATE_LIMIT`, read at call time.
    """
    limit = COORDINATE_LIMIT if limit is None else limit
    big = np.abs(arr) > limit
    if big.any():
        idx = tuple(int(i) for i in np.argwhere(big)[0])
        where = f"entry {_index(idx)} " if idx else ""
        raise FormsimError(
            field,
            f"{where}({arr[idx]:g}) is beyond ±{limit:g}, where squared distances overflow; "
            "use a smaller unit or bring it closer",
        )
    return arr
