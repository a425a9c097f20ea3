"""Terminal events: scalar functions ``g(t, y)`` that are positive while all is well."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Event",
    "EventRecord",
    "SCREEN_MARGIN",
    "motion_bound",
    "pair_screen",
    "obstacle_screen",
]

#: Relative margin of the step screen (:func:`pair_screen`, :func:`obstacle_screen`): a
#: step is proven free of a crossing only when its lower bound on the distance clears the
#: threshold by ``SCREEN_MARGIN (1 + X)`` (``X``: the largest position coordinate plus
#: the largest motion bound), far above the rounding of the probes' dense values.
SCREEN_MARGIN = 1e-9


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
    screen
        Optional ``screen(dense, t0, t1, y1, g1) -> bool``: True proves ``g > 0`` on the
        whole step's interpolant from ``g1 = g(t1, y1) > 0`` and a bound on the motion
        (:func:`pair_screen`, :func:`obstacle_screen`); the driver then skips the step's
        probes and scan (they could find nothing). The compiled loop screens alike.
    """

    name: str
    g: Callable[[float, np.ndarray], float]
    describe: Callable[[float, np.ndarray], str]
    rate: Callable[[float, np.ndarray], float] | None = None
    screen: Callable | None = None


@dataclass(frozen=True)
class EventRecord:
    """Where and when an event fired."""

    name: str
    t: float
    y: np.ndarray
    message: str


def motion_bound(dense, t0: float, t1: float, n: int, d: int):
    """Bounds on each agent's motion over the step ``[t0, t1]``, as ``(tau, margin)``.

    ``tau_i = Σ_c ||A_c,i||`` (``A``: :func:`~formsim.integrate.extrema.position_coeffs`,
    ``x_i(u) = x_i(t0) + Σ_c A_c,i u^c``) bounds ``||x_i(u) - x_i(t1)||`` for ``u`` in
    ``[0, 1]`` (``|1 - u^c| <= 1``); ``margin`` is ``SCREEN_MARGIN (1 + X)``. None for an
    interpolant other than formsim's own (a scipy solver's is fitted, not exact).
    """
    from .extrema import position_coeffs
    from .rk import HermiteDense, PolyDense

    if not isinstance(dense, PolyDense | HermiteDense):
        return None
    A = position_coeffs(dense, t0, t1, n * d).reshape(-1, n, d)
    tau = np.zeros(n)
    for c in range(A.shape[0]):
        tau = tau + np.sqrt(_sq(A[c]))
    top = float(tau.max())
    scale = float(np.abs(dense.y0[: n * d]).max()) if n else 0.0
    return tau, top, SCREEN_MARGIN * (1.0 + scale + top)


def pair_screen(n: int, d: int, dmin: float, squared: bool):
    """The ``screen`` of the pair events: ``g = min_{i<j} ||x_i - x_j|| - d_min`` or, with
    ``squared``, ``min ||x_i - x_j||²`` (coincidence, ``d_min = 0``).

    Proven: ``sqrt(g1 [+ d_min]) - 2 max_i tau_i > margin`` (the closest pair at the end
    moves apart by at most that), else every pair has ``||r_ij(t1)|| > d_min + margin +
    tau_i + tau_j``. The compiled twin is ``formsim.backends.dense._screen``.
    """
    iu = np.triu_indices(n, 1)

    def screen(dense, t0, t1, y1, g1):
        bound = motion_bound(dense, t0, t1, n, d)
        if bound is None:
            return False
        tau, top, margin = bound
        lead = math.sqrt(g1) if squared else g1
        if lead - 2.0 * top > margin:
            return True
        x = y1[: n * d].reshape(n, d)
        d2 = _sq(x[iu[0]] - x[iu[1]])
        thr = (dmin + margin) + (tau[iu[0]] + tau[iu[1]])
        return bool((d2 > thr * thr).all())

    return screen


def obstacle_screen(n: int, d: int, centers, radii):
    """The ``screen`` of the obstacle event ``g = min_{i,k} ||x_i - O_k|| - r_k``: proven
    when ``g1 - max_i tau_i > margin``, else when every ``||x_i(t1) - O_k|| > r_k +
    margin + tau_i``. The compiled twin is ``formsim.backends.dense._screen``."""
    C = np.asarray(centers, dtype=float).reshape(-1, d)
    R = np.asarray(radii, dtype=float).reshape(-1)

    def screen(dense, t0, t1, y1, g1):
        bound = motion_bound(dense, t0, t1, n, d)
        if bound is None:
            return False
        tau, top, margin = bound
        if g1 - top > margin:
            return True
        x = y1[: n * d].reshape(n, d)
        for k in range(C.shape[0]):
            thr = (R[k] + margin) + tau
            if not (_sq(x - C[k]) > thr * thr).all():
                return False
        return True

    return screen


def _sq(a: np.ndarray) -> np.ndarray:
    """``Σ_k a[..., k]²`` in the order ``k = 0, 1, ...`` (as the compiled loops add)."""
    out = a[..., 0] * a[..., 0]
    for k in range(1, a.shape[-1]):
        out = out + a[..., k] * a[..., k]
    return out
