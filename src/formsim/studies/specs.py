"""Numbers in the text specs of study options (``--grid a=0.5:5:10``, ``--init box:-1:1``).

A token that looks like a whole number is an ``int``; any other is a finite ``float``.
Errors name the option the token came from.
"""

from __future__ import annotations

import math
import re

from ..errors import FormsimError

__all__ = ["parse_number", "parse_count"]

_INT = re.compile(r"[+-]?\d+\Z")


def parse_number(tok: str, label: str) -> int | float:
    """One number of a spec: ``int`` if ``tok`` is a whole number, else a finite float."""
    tok = tok.strip()
    if not tok:
        raise FormsimError(
            label, "has an empty value; write numbers separated by commas, e.g. 1,5,15"
        )
    if _INT.match(tok):
        return int(tok)
    try:
        val = float(tok)
    except ValueError:
        raise FormsimError(
            label,
            f"{tok!r} is not a number; grid values must be numbers (use --set for other values)",
        ) from None
    if not math.isfinite(val):
        raise FormsimError(label, f"{tok!r} is not finite; grid values must be finite")
    return val


def parse_count(tok: str, label: str) -> int:
    """The COUNT of a range spec: a whole number >= 1."""
    tok = tok.strip()
    if not _INT.match(tok):
        raise FormsimError(label, f"count {tok!r} must be a whole number >= 1")
    n = int(tok)
    if n < 1:
        raise FormsimError(label, f"count ({n}) must be >= 1; the range is empty")
    return n
