"""Exact extrema of a run: the closest approach of two agents and of each obstacle.

The minima of the metrics ``min_agent_distance`` and ``min_obstacle_clearance`` (and
claim C3) are taken over continuous time, not over the stored samples: within every
accepted step the driver hands the step's dense interpolant of the positions to
:class:`ExtremaTracker`, which finds where a distance reaches below the running minimum.

Per step (span ``[t0, t1]``, ``u = (t - t0) / (t1 - t0)``) the positions are polynomials
``x_i(u) = x_i(t0) + Σ_{c=1..q} A_c,i u^c`` (:func:`position_coeffs`: the Dormand-Prince
quartic, the cubic Hermite of RK4, or a fit of a scipy solver's interpolant), so
``|x_i(u) - x_j(u)| >= |r(1)| - (σ_i + σ_j)`` with ``σ_i = Σ_c c |A_c,i|``. Screening:
a pair (or agent-obstacle) is looked at only when its step-end distance minus that bound
is below the running minimum (one pass over pairs per step, cheaper than a right-hand
side), then again with the bound of the relative motion ``Σ_c c |A_c,i - A_c,j|``; the
few left are minimised exactly by :func:`poly_min`. The step-end distances count too.

:func:`poly_min` is written in scalar loops on preallocated buffers so that the compiled
backend (:mod:`formsim.backends.dense`) compiles this very function: both engines run the
same arithmetic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Extrema",
    "ExtremaTracker",
    "MAX_DEGREE",
    "POLY_REL",
    "POLY_SPLITS",
    "poly_min",
    "position_coeffs",
]

#: Highest degree ``q`` in ``u`` of the position interpolants handed to :func:`poly_min`
#: (the squared distance has degree ``2 q``); scipy's LSODA needs 12.
MAX_DEGREE = 12

#: Relative margin of the branch-and-bound prune: an interval whose Bernstein lower
#: bound of ``|r|²`` is within ``POLY_REL`` of the best value cannot beat it by more.
POLY_REL = 1e-13

#: Subdivisions :func:`poly_min` may make per candidate before it keeps its best value
#: so far (counted in :attr:`Extrema.capped`). A minimum needs none: an interval whose
#: derivative has one sign change is solved by bisection.
POLY_SPLITS = 48

#: Bisection steps of the root of ``d|r|²/du`` (the interval halves to below one ulp).
_BISECT = 80


def _bernstein_weights(top: int) -> np.ndarray:
    """``W[N, j, k] = C(j, k) / C(N, k)``: monomial to Bernstein coefficients of degree N."""
    W = np.zeros((top + 1, top + 1, top + 1))
    for N in range(top + 1):
        for j in range(N + 1):
            for k in range(j + 1):
                W[N, j, k] = math.comb(j, k) / math.comb(N, k)
    return W


_BERN_W = _bernstein_weights(2 * MAX_DEGREE)


@dataclass(frozen=True)
class Extrema:
    """Minima over continuous time of the distances of a run (:class:`ExtremaTracker`).

    Attributes
    ----------
    agent_distance : float or None
        ``min_{t, i<j} ||x_i - x_j||`` (m); None for a single agent.
    agent_time : float or None
        Where it is reached (s).
    agent_pair : (int, int) or None
        The pair ``(i, j)``, ``i < j``.
    clearance : tuple of float, length m
        Per obstacle ``k``, ``min_{t, i} δ_ik - r_k`` (m).
    clearance_time : tuple of float
        Where each is reached (s).
    clearance_agent : tuple of int
        The agent that reaches it.
    t_end : float
        The end of the span covered (s): the last accepted step's end, or the event.
    capped : int
        Candidate minimisations that ran out of :data:`POLY_SPLITS` subdivisions (their
        best value so far is kept; 0 in every run measured).
    """

    agent_distance: float | None
    agent_time: float | None
    agent_pair: tuple[int, int] | None
    clearance: tuple[float, ...]
    clearance_time: tuple[float, ...]
    clearance_agent: tuple[int, ...]
    t_end: float
    capped: int = 0


def poly_min(R, q, best, s, bern, stk, lo, hi, left, right):
    """Minimum of ``S(u) = |r(u)|²`` over ``u in [0, 1]`` where it beats ``best``.

    ``r(u) = Σ_{c=0..q} R[c] u^c`` (``R`` of shape ``(>= q+1, d)``). Branch and bound on the
    Bernstein form of ``S`` (degree ``N = 2q``): an interval is dropped when its smallest
    Bernstein coefficient (a lower bound of ``S`` on it) is not below
    ``best (1 - POLY_REL)``, or when the coefficients of ``S'`` show ``S`` monotone on it
    (its ends were evaluated already); when they change sign once, from - to +, the one
    minimum inside is found by bisection on ``S'``; otherwise the interval is halved
    (de Casteljau), at most :data:`POLY_SPLITS` times. Values at points are evaluated on
    ``r`` itself (no cancellation in the expanded ``S``). The ends ``u = 0, 1`` are not
    looked at: the caller counts them. One function without calls, so that numba
    compiles it as it stands (:mod:`formsim.backends.dense`).

    Parameters
    ----------
    R : ndarray, shape (>= q+1, d)
    q : int
    best : float
        The value to beat (m²).
    s, bern, left, right : ndarray, shape (>= 2 MAX_DEGREE + 1,)
        Scratch.
    stk : ndarray, shape (>= POLY_SPLITS + 2, >= 2 MAX_DEGREE + 1)
        Scratch.
    lo, hi : ndarray, shape (>= POLY_SPLITS + 2,)
        Scratch.

    Returns
    -------
    (float, float, bool)
        ``(u, S(u), capped)``; ``u = -1`` when nothing beats ``best``.
    """
    d = R.shape[1]
    N = 2 * q
    for k in range(N + 1):
        s[k] = 0.0
    for a in range(q + 1):
        for b in range(q + 1):
            acc = 0.0
            for c in range(d):
                acc += R[a, c] * R[b, c]
            s[a + b] += acc
    # Bernstein coefficients on [0, 1]: b_j = Σ_{k<=j} C(j, k) / C(N, k) s_k
    for j in range(N + 1):
        acc = 0.0
        for k in range(j + 1):
            acc += _BERN_W[N, j, k] * s[k]
        bern[j] = acc
    for k in range(N + 1):
        stk[0, k] = bern[k]
    lo[0], hi[0] = 0.0, 1.0
    sp = 1
    splits = 0
    capped = False
    best_u = -1.0
    while sp > 0:
        sp -= 1
        a, b = lo[sp], hi[sp]
        bmin = stk[sp, 0]
        for k in range(1, N + 1):
            if stk[sp, k] < bmin:
                bmin = stk[sp, k]
        if bmin >= best * (1.0 - POLY_REL):
            continue
        # sign changes of the Bernstein coefficients of S' (differences), zeros skipped
        changes = 0
        first = 0.0
        last = 0.0
        for k in range(N):
            dk = stk[sp, k + 1] - stk[sp, k]
            if dk == 0.0:
                continue
            if first == 0.0:
                first = dk
            elif (dk > 0.0) != (last > 0.0):
                changes += 1
            last = dk
        if changes == 0:
            continue  # monotone: its minimum is at an end, evaluated already
        if changes == 1:
            if first > 0.0:
                continue  # one maximum inside: the minimum is at an end
            # bisection on S' (Horner), the interval halving to below one ulp
            ua, ub = a, b
            for _ in range(_BISECT):
                um = 0.5 * (ua + ub)
                if not (ua < um < ub):
                    break
                ds = 0.0
                for k in range(N, 0, -1):
                    ds = ds * um + k * s[k]
                if ds < 0.0:
                    ua = um
                else:
                    ub = um
            u = 0.5 * (ua + ub)
            val = 0.0  # |r(u)|², Horner per component
            for c in range(d):
                x = R[q, c]
                for k in range(q - 1, -1, -1):
                    x = x * u + R[k, c]
                val += x * x
            if val < best:
                best, best_u = val, u
            continue
        if splits >= POLY_SPLITS:
            capped = True
            continue
        splits += 1
        # de Casteljau at the midpoint: left half in `left`, right half in `right`
        for k in range(N + 1):
            bern[k] = stk[sp, k]
        for r in range(N + 1):
            left[r] = bern[0]
            right[N - r] = bern[N - r]
            for k in range(N - r):
                bern[k] = 0.5 * (bern[k] + bern[k + 1])
        m = 0.5 * (a + b)
        val = 0.0
        for c in range(d):
            x = R[q, c]
            for k in range(q - 1, -1, -1):
                x = x * m + R[k, c]
            val += x * x
        if val < best:
            best, best_u = val, m
        # right half below the left one on the stack: the left is looked at first
        for k in range(N + 1):
            stk[sp, k] = right[k]
            stk[sp + 1, k] = left[k]
        lo[sp], hi[sp] = m, b
        lo[sp + 1], hi[sp + 1] = a, m
        sp += 2
    return best_u, best, capped


def position_coeffs(dense, t0: float, t1: float, npos: int) -> np.ndarray:
    """``A`` of shape ``(q, npos)``: ``y[:npos](t0 + u (t1 - t0)) = y0 + Σ_c A[c-1] u^c``.

    ``dense`` is the step's interpolant from :meth:`~formsim.integrate.rk.RungeKutta.dense_output`
    (the DP5 quartic or the cubic Hermite, converted exactly) or a scipy ``DenseOutput``
    (fitted at ``q + 1`` Chebyshev points with ``q`` its polynomial degree: exact up to
    rounding for RK23, RK45, DOP853, Radau, BDF and LSODA). ``t1`` may end before the step
    (an event): the span ``[t0, t1]`` is rescaled to ``u in [0, 1]``.
    """
    from .rk import HermiteDense, PolyDense

    if isinstance(dense, PolyDense):
        h = dense.h
        A = h * dense.Q[:npos].T  # (q, npos): y = y0 + h Q θ^p
    elif isinstance(dense, HermiteDense):
        h = dense.h
        dx = dense.y1[:npos] - dense.y0[:npos]
        f0, f1 = h * dense.f0[:npos], h * dense.f1[:npos]
        A = np.stack([f0, 3.0 * dx - 2.0 * f0 - f1, -2.0 * dx + f0 + f1])
    else:
        return _fit(dense, t0, t1, npos)
    scale = ((t1 - t0) / h) ** np.arange(1, A.shape[0] + 1)
    return A * scale[:, None]


#: Polynomial degree of each scipy solver's dense output (an upper bound for BDF and LSODA,
#: whose order varies).
_SCIPY_DEGREE = {
    "RkDenseOutput": None,  # its Q has one column per degree
    "Dop853DenseOutput": 7,
    "RadauDenseOutput": 3,
    "BdfDenseOutput": 5,
    "LsodaDenseOutput": 12,
}


def _fit(dense, t0, t1, npos):
    """Monomial coefficients of a scipy interpolant on ``[t0, t1]`` (Chebyshev-point fit)."""
    name = type(dense).__name__
    q = _SCIPY_DEGREE.get(name, MAX_DEGREE)
    if q is None:
        q = dense.Q.shape[1]
    q = min(q, MAX_DEGREE)
    k = np.arange(q + 1)
    u = 0.5 - 0.5 * np.cos(np.pi * k / q)  # Chebyshev-Lobatto points of [0, 1]
    Y = np.stack([np.asarray(dense(t0 + ui * (t1 - t0)))[:npos] for ui in u])
    V = u[:, None] ** k[None, :]
    coef = np.linalg.solve(V, Y - Y[0])
    return coef[1:]


class ExtremaTracker:
    """Running minima of the pair distances and obstacle clearances over continuous time.

    The numpy twin of the compiled backend's ``_extrema_step``: the same screening and
    the same :func:`poly_min`, pairs in the order ``(0, 1), (0, 2), ..., (1, 2), ...``
    and agents in order, each candidate against the minimum as updated by those before it
    (the screening uses the minimum at the start of the step).

    Parameters
    ----------
    n, d : int
        Agents and dimension; positions are ``y[: n d]`` (:class:`formsim.dynamics.ClosedLoop`).
    centers : ndarray, shape (m, d)
    radii : ndarray, shape (m,)
    """

    def __init__(self, n: int, d: int, centers, radii):
        self.n, self.d = int(n), int(d)
        self.centers = np.asarray(centers, dtype=float).reshape(-1, self.d)
        self.radii = np.asarray(radii, dtype=float).reshape(-1)
        self.iu = np.triu_indices(self.n, 1)
        size = 2 * MAX_DEGREE + 1
        self._s, self._bern = np.empty(size), np.empty(size)
        self._left, self._right = np.empty(size), np.empty(size)
        self._stk = np.empty((POLY_SPLITS + 2, size))
        self._lo, self._hi = np.empty(POLY_SPLITS + 2), np.empty(POLY_SPLITS + 2)
        self._R = np.empty((MAX_DEGREE + 1, self.d))

    def start(self, t0: float, y0: np.ndarray) -> None:
        """The minima at the initial state (the first argmin in pair / agent order)."""
        x = np.asarray(y0[: self.n * self.d]).reshape(self.n, self.d)
        self.capped = 0
        self.t_end = float(t0)
        self.pair_d2 = np.inf
        self.pair_t, self.pair = None, None
        if self.n > 1:
            i, j = self.iu
            d2 = _sq(x[i] - x[j])
            k = int(np.argmin(d2))
            self.pair_d2, self.pair_t, self.pair = float(d2[k]), float(t0), (int(i[k]), int(j[k]))
        m = self.centers.shape[0]
        self.obs_d2 = np.empty(m)
        self.obs_t = np.full(m, float(t0))
        self.obs_agent = np.zeros(m, dtype=int)
        for k in range(m):
            d2 = _sq(x - self.centers[k])
            a = int(np.argmin(d2))
            self.obs_d2[k], self.obs_agent[k] = d2[a], a

    def step(self, t0: float, t1: float, y0: np.ndarray, y1: np.ndarray, A: np.ndarray) -> None:
        """Take in the span ``[t0, t1]``: positions ``y0[:nd] + Σ_c A[c-1] u^c`` ending at
        ``y1[:nd]`` (the step end or the event state); ``A`` of shape ``(q, n d)``."""
        n, d = self.n, self.d
        q = A.shape[0]
        x0 = y0[: n * d].reshape(n, d)
        x1 = y1[: n * d].reshape(n, d)
        Ax = A.reshape(q, n, d)
        coef = np.arange(1, q + 1, dtype=float)
        # σ_i = Σ_c c |A_c,i|: a bound on |dx_i/du| over the span
        sigma = np.zeros(n)
        for c in range(q):
            sigma = sigma + coef[c] * np.sqrt(_sq(Ax[c]))
        R = self._R
        if n > 1:
            i, j = self.iu
            M = math.sqrt(self.pair_d2)
            d2 = _sq(x1[i] - x1[j])
            thr = M + (sigma[i] + sigma[j])
            cand = np.flatnonzero(d2 < thr * thr)
            if cand.size:
                ic, jc = i[cand], j[cand]
                rho = np.zeros(cand.size)
                for c in range(q):
                    rho = rho + coef[c] * np.sqrt(_sq(Ax[c, ic] - Ax[c, jc]))
                keep = np.sqrt(d2[cand]) - rho < M
                for a, b, e2 in zip(ic[keep], jc[keep], d2[cand][keep], strict=True):
                    a, b = int(a), int(b)
                    if e2 < self.pair_d2:
                        self.pair_d2, self.pair_t, self.pair = float(e2), float(t1), (a, b)
                    R[0] = x0[a] - x0[b]
                    R[1 : q + 1] = Ax[:, a] - Ax[:, b]
                    self._search(R, q, t0, t1, a, b)
        for k in range(self.centers.shape[0]):
            M = math.sqrt(self.obs_d2[k])
            d2 = _sq(x1 - self.centers[k])
            thr = M + sigma
            for a in np.flatnonzero(d2 < thr * thr):
                a = int(a)
                if d2[a] < self.obs_d2[k]:
                    self.obs_d2[k], self.obs_t[k], self.obs_agent[k] = d2[a], t1, a
                R[0] = x0[a] - self.centers[k]
                R[1 : q + 1] = Ax[:, a]
                self._search(R, q, t0, t1, a, -1 - k)
        self.t_end = float(t1)

    def _search(self, R, q, t0, t1, a, b) -> None:
        """:func:`poly_min` of one candidate; ``b >= 0`` a pair ``(a, b)``, else obstacle
        ``-1 - b`` and agent ``a``."""
        best = self.pair_d2 if b >= 0 else self.obs_d2[-1 - b]
        u, val, capped = poly_min(
            R[: q + 1], q, best, self._s, self._bern, self._stk, self._lo, self._hi,
            self._left, self._right,
        )  # fmt: skip
        self.capped += int(capped)
        if u < 0.0:
            return
        t = t0 + u * (t1 - t0)
        if b >= 0:
            self.pair_d2, self.pair_t, self.pair = float(val), float(t), (a, b)
        else:
            k = -1 - b
            self.obs_d2[k], self.obs_t[k], self.obs_agent[k] = val, t, a

    def result(self) -> Extrema:
        """The minima so far as an :class:`Extrema`."""
        dist = math.sqrt(self.pair_d2) if self.pair is not None else None
        clear = tuple(float(np.sqrt(d2) - r) for d2, r in zip(self.obs_d2, self.radii, strict=True))
        return Extrema(
            dist,
            self.pair_t,
            self.pair,
            clear,
            tuple(float(t) for t in self.obs_t),
            tuple(int(a) for a in self.obs_agent),
            self.t_end,
            self.capped,
        )


def _sq(a: np.ndarray) -> np.ndarray:
    """``Σ_k a[..., k]²`` in the order ``k = 0, 1, ...`` (as the compiled loops add)."""
    out = a[..., 0] * a[..., 0]
    for k in range(1, a.shape[-1]):
        out = out + a[..., k] * a[..., k]
    return out
