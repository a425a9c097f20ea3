"""Terminal events: scalar functions ``g(t, y)`` that are positive while all is well."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["Event", "EventRecord"]


@dataclass(frozen=True)
class Event:
    """A terminal event, located where ``g(t, y)`` crosses zero from above.

    Parameters
    ----------
    name
        Identifier, e.g. ``"obstacle"``.
    g
        ``g(t, y) -> float``, continuous, ``> 0`` before the event.
    describe
        ``describe(t, y) -> str``: a sentence for the result's message.
    rate
        Optional ``rate(t, y) -> float``, a bound on ``|dg/dt|`` near ``(t, y)``
        (for a distance, the largest speed). With it the driver proves that ``g``
        stays positive between its checks, or subdivides until it finds the crossing,
        so a brief contact inside a long step is not missed.
    """

    name: str
    g: Callable[[float, np.ndarray], float]
    describe: Callable[[float, np.ndarray], str]
    rate: Callable[[float, np.ndarray], float] | None = None


@dataclass(frozen=True)
class EventRecord:
    """Where and when an event fired."""

    name: str
    t: float
    y: np.ndarray
    message: str
