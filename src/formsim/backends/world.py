"""A changing world in the compiled engine (docs/equations.md §11.5-11.7).

The loop (:func:`formsim.backends.dense._run`) carries the world in the fields of its
:class:`~formsim.backends.network.NetState` ``q`` that :func:`world_fields` fills:

* **graph switches** (§11.5): the times ``sw_t`` are breakpoints of the plan, so the
  steps end exactly on them; there :func:`world_breakpoint` loads the next adjacency
  ``sw_adj[k]`` into the compiled parameters (:func:`load_adjacency`) and the loop
  evaluates ``f`` afresh (right-continuous);
* **proximity graphs** (§11.6): the link of a pair changes where its distance crosses
  the range, a root of a polynomial in the step's dense output. After each accepted step
  :func:`proximity_crossing` screens every pair (the distance moves by at most the
  motion bound of the interpolant's coefficients), finds the first crossing of those
  left exactly (:func:`first_crossing`: the real roots of ``|Δ(u)|² - ρ²`` isolated
  between the roots of its derivatives, then bisected to one ulp), and the loop redoes
  the step up to it and flips the link(s) there (:func:`proximity_flip`);
* **moving obstacles** (§11.7) are stateless (their centres are functions of t, in the
  compiled parameters: :func:`obstacles_at`); their waypoint times are breakpoints, so a
  step never spans a change of velocity and the centre is linear in t within a step.

Every change of the graph is logged (time, pair, on/off, or -1 for a switch) for the
series and the diagnostics (:class:`formsim.model.world.GraphLog`). The numpy twins are
:func:`formsim.model.world.proximity_adjacency` and
:meth:`formsim.model.obstacles.Obstacle.center_at`; ``tests/test_world_engine.py`` pins
them together.
"""

from __future__ import annotations

from numba import njit

from ._cache import stamp
from ._shared import _HOT

__all__ = ["LOG_MIN", "SNAP_T", "first_crossing", "load_adjacency", "obstacles_at"]

#: Fewest graph changes a run's log holds (more for many agents); a run that needs more
#: ends with a message (Outcome.GRAPH_LOG).
LOG_MIN = 1 << 16

#: Degree bound of the crossing polynomials: twice the highest position degree (DP5's
#: quartic), plus one slot.
MAX_CROSS_DEGREE = 8

#: Link changes this close (relative to ``max(1, t_final)``) are one event: the rule of
#: :data:`formsim.model.network.SNAP` for breakpoints (a test pins the two).
SNAP_T = 1e-12

#: Bisection steps of a root in [0, 1] (the interval halves to below one ulp).
_BISECT = 64

# q.ptr slots of the world (after the network's four): next switch, log entries,
# pending flips, log overflow flag
P_SW, P_LOG, P_PEND, P_OVER = 4, 5, 6, 7
# q.px slots: range² (turn on), (range + hysteresis)² (turn off), weight
PX_ON2, PX_OFF2, PX_W = 0, 1, 2


@njit(**_HOT)
def obstacles_at(t, kt, kx, kn, tail, C, V):
    """Every obstacle's centre ``C[o]`` and velocity ``V[o]`` at time ``t`` (§11.7).

    Knots ``kt[o, :kn[o]]`` (s), ``kx[o, :kn[o]]`` (m): piecewise linear, held before the
    first; after the last ``kx[o, -1] + tail[o] (t - kt[o, -1])``. The velocity is
    right-continuous at the knots. Mirrors :meth:`Obstacle.center_at`
    (``np.interp``'s arithmetic) and :meth:`Obstacle.velocity_at`.
    """
    m, d = C.shape
    for o in range(m):
        K = kn[o]
        last = kt[o, K - 1]
        if t >= last:
            for c in range(d):
                C[o, c] = kx[o, K - 1, c] + (t - last) * tail[o, c]
                V[o, c] = tail[o, c]
            continue
        if t < kt[o, 0]:
            for c in range(d):
                C[o, c] = kx[o, 0, c]
                V[o, c] = 0.0
            continue
        lo, hi = 0, K  # the largest j with kt[j] <= t
        while lo < hi:
            mid = lo + ((hi - lo) >> 1)
            if t >= kt[o, mid]:
                lo = mid + 1
            else:
                hi = mid
        j = lo - 1
        dtk = kt[o, j + 1] - kt[o, j]
        for c in range(d):
            slope = (kx[o, j + 1, c] - kx[o, j, c]) / dtk
            if kt[o, j] == t:
                C[o, c] = kx[o, j, c]
            else:
                C[o, c] = slope * (t - kt[o, j]) + kx[o, j, c]
            V[o, c] = slope


@njit(**_HOT)
def load_adjacency(A, n, ptr, idx, val, adjacency, weights, awT, c2a, uniform, lap):
    """Write the adjacency ``A`` (n, n) into the compiled parameters' graph arrays in
    place: the CSR rows (``ptr``, ``idx``, ``val``, sized for every pair), ``adjacency``,
    and for pairs = "graph" the formation weights (``weights``, ``awT[j, i] = 2 a a_ij``);
    a linear-consensus Laplacian ``lap`` (n, n) when it has that shape (else zero-size)."""
    c = 0
    for i in range(n):
        ptr[i] = c
        for j in range(n):
            a = A[i, j] if i != j else 0.0
            adjacency[i, j] = A[i, j]
            if a != 0.0:
                idx[c] = j
                val[c] = a
                c += 1
    ptr[n] = c
    if not uniform:
        for i in range(n):
            for j in range(n):
                w = A[i, j] if i != j else 0.0
                weights[i, j] = w
                awT[j, i] = c2a * w
    if lap.shape[0] == n:
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[i, j]
            for j in range(n):
                lap[i, j] = -A[i, j]
            lap[i, i] += s


@njit(**_HOT)
def _poly_eval(P, deg, u):
    acc = P[deg]
    for c in range(deg - 1, -1, -1):
        acc = acc * u + P[c]
    return acc


@njit(**_HOT)
def _bisect(P, deg, a, b, fa):
    """The root of ``P`` in ``[a, b]`` where ``P`` is monotone and changes sign
    (``fa = P(a)``); the end of the bracket that lies past the root (the first ``u``
    with the sign of ``P(b)``)."""
    neg = fa <= 0.0
    for _ in range(_BISECT):
        mid = 0.5 * (a + b)
        if not (a < mid < b):
            break
        fm = _poly_eval(P, deg, mid)
        if (fm <= 0.0) == neg:
            a = mid
        else:
            b = mid
    return b


@njit(**_HOT)
def first_crossing(P, deg, up, W, crit, cnt):
    """The first ``u`` in ``(0, 1]`` where ``P(u)`` crosses 0 upward (``up``: from ``<= 0``
    to ``> 0``) or downward (from ``> 0`` to ``<= 0``), or -1.

    ``P`` (deg + 1,) monomial coefficients. The roots of ``P^(k)`` are isolated from the
    top derivative down: ``P^(k)`` is monotone between consecutive roots of
    ``P^(k+1)``, so each sign change there brackets exactly one root, bisected.
    ``W`` (deg + 1, deg + 1), ``crit`` (2, deg + 2) and ``cnt`` (2,) are scratch.
    """
    while deg > 0 and P[deg] == 0.0:
        deg -= 1
    # W[k] = coefficients of P^(k)
    for c in range(deg + 1):
        W[0, c] = P[c]
    for k in range(1, deg + 1):
        for c in range(deg - k + 1):
            W[k, c] = W[k - 1, c + 1] * (c + 1.0)
    # roots of the derivatives, from P^(deg-1) (linear) down to P' (the critical points)
    cur = 0
    cnt[cur] = 0
    for k in range(deg - 1, 0, -1):
        nxt = 1 - cur
        cnt[nxt] = 0
        a = 0.0
        fa = _poly_eval(W[k], deg - k, a)
        for s in range(cnt[cur] + 1):
            b = crit[cur, s] if s < cnt[cur] else 1.0
            fb = _poly_eval(W[k], deg - k, b)
            if (fa <= 0.0) != (fb <= 0.0):
                crit[nxt, cnt[nxt]] = _bisect(W[k], deg - k, a, b, fa)
                cnt[nxt] += 1
            a, fa = b, fb
        cur = nxt
    # P is monotone between its critical points: the first piece that crosses as asked
    a = 0.0
    fa = _poly_eval(P, deg, a)
    for s in range(cnt[cur] + 1):
        b = crit[cur, s] if s < cnt[cur] else 1.0
        fb = _poly_eval(P, deg, b)
        if up and fa <= 0.0 < fb:
            return _bisect(P, deg, a, b, fa)
        if (not up) and fa > 0.0 >= fb:
            return _bisect(P, deg, a, b, fa)
        a, fa = b, fb
    return -1.0


stamp(globals())
