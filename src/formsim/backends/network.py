"""The network of docs/equations.md §11.1-11.4 in the compiled engine: its state and events.

:func:`net_state` turns a :class:`formsim.model.network.NetworkPlan` (every draw and
breakpoint of a run, made beforehand from ``[network] seed``) into :class:`NetState`,
the arrays the compiled loop (:func:`formsim.backends.dense._run`) reads and updates:

* mode 1, continuous links with delays: a bounded ring buffer of the accepted steps'
  dense output (:func:`hist_push` here, ``dense._hist_eval`` reads it): agent ``j``'s
  state at ``t - τ`` comes from the step that covered that time, and before ``t = 0``
  from the initial state held still (§11.1);
* mode 2, sampled links: the held packets ``held[i, j]`` (what receiver ``i`` holds of
  sender ``j``), updated at each arrival by :func:`net_breakpoint` from the broadcast
  states ``sent[k]`` recorded at ``t_k`` (§11.2-11.4);
* the actuator disturbance's hold index (§11.4), in every mode.

The right-hand side with known states is ``dense._net_fun``; the loop steps exactly
onto every breakpoint of the plan and calls :func:`net_breakpoint` there.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ._cache import stamp
from ._shared import _HOT

__all__ = ["NetState", "net_state", "HISTORY_MIN"]

#: Fewest steps the delay history ring holds (mode 1); it holds more when the delays
#: span many steps (:func:`net_state`). A run that needs more fails with a message.
HISTORY_MIN = 4096

# ring metadata slots: first entry, entries, overflow flag (1: an entry still needed was
# dropped, or a time before the oldest kept one was asked for)
H_START, H_COUNT, H_OVERFLOW = 0, 1, 2
# pointer slots: next breakpoint, next arrival, next broadcast, current actuator period
P_BP, P_ARR, P_SEND, P_ACT = 0, 1, 2, 3


class NetState(NamedTuple):
    """What the compiled loop knows of the network of one run (§11.1-11.4).

    Configuration (from the plan): ``mode`` (0 actuator noise only, 1 continuous delay,
    2 sampled links), ``lags`` (L,) and ``lag_of`` (n, n) as in
    :class:`~formsim.model.network.NetworkPlan`, ``tau_min`` / ``tau_max`` the smallest
    and largest positive delay (s; inf / 0 without), ``t0`` and ``y0`` the start,
    ``send``, ``arr_t``, ``arr_k``, ``arr_m``, ``lost``, ``noise``, ``act_t``,
    ``act_noise`` and the ``breakpoints`` ``bp``.

    State: ``hist_t`` (C,), ``hist_h`` (C,), ``hist_y`` (C, 5, m) the ring of steps (start,
    length, ``[y0, Q0..Q3]`` for DP5 or ``[y0, y1, f0, f1, -]`` for RK4's Hermite),
    ``hist_meta`` (first, count, overflow); ``sent`` (P, m) the broadcast states;
    ``held`` (n, n, 2 d); ``ptr`` (next breakpoint, arrival, broadcast; actuator period).

    Scratch: ``seen`` (m,) one receiver's view of the state, ``dly`` (L, m) the delayed
    states, ``outv`` (m,) the law on a view. Record: ``rec_dly`` (T, L, m), the delayed
    states at each output sample (mode 1), for the series.

    The changing world (§11.5-11.6; :mod:`formsim.backends.world`): the switch times
    ``sw_t`` (S,) and their adjacencies ``sw_adj`` (S, n, n); a proximity graph's
    ``px`` (range², (range + hysteresis)², weight; zero-size without one), its link
    state ``px_on`` (n, n) and adjacency ``px_adj`` (n, n), the pairs changing at the
    located crossing ``px_pend`` (pairs, 2) and the crossing's scratch ``px_A``,
    ``px_P``, ``px_W``, ``px_crit``, ``px_cnt``; the log of graph changes ``log_t`` (C,),
    ``log_e`` (C, 3) (i, j, on; i = -1 for a switch to ``sw_adj[j]``). ``ptr`` holds the
    world's slots after the network's (``world.P_SW`` ...).
    """

    mode: int
    lags: np.ndarray
    lag_of: np.ndarray
    tau_min: float
    tau_max: float
    t0: float
    y0: np.ndarray
    send: np.ndarray
    arr_t: np.ndarray
    arr_k: np.ndarray
    arr_m: np.ndarray
    lost: np.ndarray
    noise: np.ndarray
    act_t: np.ndarray
    act_noise: np.ndarray
    bp: np.ndarray
    hist_t: np.ndarray
    hist_h: np.ndarray
    hist_y: np.ndarray
    hist_meta: np.ndarray
    sent: np.ndarray
    held: np.ndarray
    ptr: np.ndarray
    seen: np.ndarray
    dly: np.ndarray
    outv: np.ndarray
    rec_dly: np.ndarray
    sw_t: np.ndarray
    sw_adj: np.ndarray
    px: np.ndarray
    px_on: np.ndarray
    px_adj: np.ndarray
    px_pend: np.ndarray
    px_A: np.ndarray
    px_P: np.ndarray
    px_W: np.ndarray
    px_crit: np.ndarray
    px_cnt: np.ndarray
    log_t: np.ndarray
    log_e: np.ndarray


#: Most floats the delay history ring holds (``steps x 5 x 2 n d``), 256 MiB.
HISTORY_FLOATS = 1 << 25


def history_capacity(plan, max_steps: int, m: int) -> int:
    """Steps the delay ring holds: :data:`HISTORY_MIN`, or 64 per ratio of the longest
    to the shortest delay when that is more, bounded by ``max_steps`` and by
    :data:`HISTORY_FLOATS` (a run that needs more fails, saying so)."""
    if plan.mode != 1:
        return 1
    ratio = float(plan.lags.max() / plan.lags.min())
    want = max(HISTORY_MIN, 64 * min(int(np.ceil(ratio)), 1 << 40) + 64)
    cap = max(HISTORY_MIN, HISTORY_FLOATS // (5 * m))
    return int(min(want, cap, max(max_steps, 1) + 1))


def net_state(
    plan,
    t0: float,
    y0: np.ndarray,
    n: int,
    d: int,
    max_steps: int,
    samples: int,
    switches=(),
    proximity=None,
) -> NetState:
    """A fresh :class:`NetState` for one run of ``plan`` from ``(t0, y0)``.

    Every receiver holds the initial state until its first packet arrives (§11.2).
    ``switches``: the effective graph changes ``(t, adjacency)`` of
    :func:`formsim.model.world.graph_changes` (their times among the plan's
    breakpoints); ``proximity``: a :class:`~formsim.model.world.Proximity` or None.
    """
    m = y0.size
    nd = n * d
    C = history_capacity(plan, max_steps, m)
    L = plan.lags.size if plan.mode == 1 else 0
    pos = plan.lags[plan.lags > 0]
    held = np.empty((n, n, 2 * d))
    x0, v0 = y0[:nd].reshape(n, d), y0[nd:].reshape(n, d)
    held[:, :, :d] = x0[None, :, :]
    held[:, :, d:] = v0[None, :, :]
    P = plan.send.size
    return NetState(
        int(plan.mode),
        np.ascontiguousarray(plan.lags, dtype=np.float64),
        np.ascontiguousarray(plan.lag_of, dtype=np.int64),
        float(pos.min()) if pos.size else np.inf,
        float(pos.max()) if pos.size else 0.0,
        float(t0),
        np.array(y0, dtype=np.float64, copy=True),
        np.ascontiguousarray(plan.send, dtype=np.float64),
        np.ascontiguousarray(plan.arr_t, dtype=np.float64),
        np.ascontiguousarray(plan.arr_k, dtype=np.int64),
        np.ascontiguousarray(plan.arr_m, dtype=np.int64),
        np.ascontiguousarray(plan.lost, dtype=np.bool_),
        np.ascontiguousarray(plan.noise, dtype=np.float64),
        np.ascontiguousarray(plan.act_t, dtype=np.float64),
        np.ascontiguousarray(plan.act_noise, dtype=np.float64),
        np.ascontiguousarray(plan.breakpoints, dtype=np.float64),
        np.zeros(C),
        np.zeros(C),
        np.zeros((C if plan.mode == 1 else 0, 5, m)),
        np.zeros(4, dtype=np.int64),
        np.zeros((P, m)),
        held,
        np.zeros(8, dtype=np.int64),
        np.empty(m),
        np.empty((L, m)),
        np.empty(m),
        np.zeros((samples if L else 0, L, m)),
        *_world_fields(n, d, switches, proximity),
    )


def _world_fields(n: int, d: int, switches, proximity) -> tuple:
    """The world's fields of :class:`NetState` (zero-size where unused)."""
    from .world import LOG_MIN, MAX_CROSS_DEGREE

    S = len(switches)
    sw_t = np.array([float(t) for t, _ in switches], dtype=np.float64)
    sw_adj = np.zeros((S, n, n))
    for k, (_, a) in enumerate(switches):
        sw_adj[k] = a
    deg = MAX_CROSS_DEGREE
    if proximity is not None:
        r, hy = float(proximity.range), float(proximity.hysteresis)
        px = np.array([r * r, (r + hy) * (r + hy), float(proximity.weight)])
        on, adj = np.zeros((n, n), dtype=np.bool_), np.zeros((n, n))
        pend = np.zeros((max(n * (n - 1) // 2, 1), 2), dtype=np.int64)
        A = np.zeros((4, n * d))
    else:
        px = np.zeros(0)
        on, adj = np.zeros((0, 0), dtype=np.bool_), np.zeros((0, 0))
        pend, A = np.zeros((0, 2), dtype=np.int64), np.zeros((0, 0))
    cap = max(LOG_MIN, 4 * n * n) if (S or proximity is not None) else 0
    cap = max(cap, S)
    return (
        sw_t,
        sw_adj,
        px,
        on,
        adj,
        pend,
        A,
        np.zeros(deg + 1),
        np.zeros((deg + 1, deg + 1)),
        np.zeros((2, deg + 2)),
        np.zeros(2, dtype=np.int64),
        np.zeros(cap),
        np.zeros((cap, 3), dtype=np.int64),
    )


@njit(**_HOT)
def hist_push(q, kind, t0, h, y0, y1, f0, f1, Q):
    """Keep the accepted step ``[t0, t0 + h]`` in the ring (mode 1), dropping the steps
    that ended before ``t0 - tau_max`` (the samples of this step and the stages of the
    next look back to ``t0 - τ`` at the earliest), with a margin for rounding."""
    C = q.hist_t.size
    meta = q.hist_meta
    horizon = t0 - q.tau_max
    horizon -= 1e-9 * max(1.0, abs(horizon))
    while meta[H_COUNT] > 0:
        e = meta[H_START]
        if q.hist_t[e] + q.hist_h[e] < horizon:
            meta[H_START] = (e + 1) % C
            meta[H_COUNT] -= 1
        else:
            break
    if meta[H_COUNT] == C:  # full of steps still needed: drop the oldest, and say so
        meta[H_OVERFLOW] = 1
        meta[H_START] = (meta[H_START] + 1) % C
        meta[H_COUNT] -= 1
    e = (meta[H_START] + meta[H_COUNT]) % C
    q.hist_t[e] = t0
    q.hist_h[e] = h
    Y = q.hist_y[e]
    m = y0.size
    for j in range(m):
        Y[0, j] = y0[j]
    if kind == 1:  # DP5: y0 + h Q [θ, θ², θ³, θ⁴]
        for c in range(4):
            for j in range(m):
                Y[1 + c, j] = Q[c, j]
    else:  # RK4: the cubic Hermite of y0, y1, f0, f1
        for j in range(m):
            Y[1, j] = y1[j]
            Y[2, j] = f0[j]
            Y[3, j] = f1[j]
    meta[H_COUNT] += 1


@njit(**_HOT)
def hist_find(q, tq):
    """The ring slot of the step that covers ``tq`` (the last that starts at or before
    it), or -1 when ``tq`` is older than every kept step (the overflow flag is set)."""
    C = q.hist_t.size
    meta = q.hist_meta
    lo, hi = 0, meta[H_COUNT]
    while lo < hi:  # the number of kept steps that start at or before tq
        mid = (lo + hi) >> 1
        if q.hist_t[(meta[H_START] + mid) % C] <= tq:
            lo = mid + 1
        else:
            hi = mid
    if lo == 0:
        meta[H_OVERFLOW] = 1
        return -1
    return (meta[H_START] + lo - 1) % C


@njit(**_HOT)
def net_breakpoint(q, t, y, n, d):
    """At a breakpoint ``t`` (the loop stands exactly on it, state ``y``): record the
    broadcasts of ``t``, deliver the arrivals of ``t`` (unless lost, with their noise),
    and move the actuator's hold period on. Returns whether the right-hand side jumped
    (an arrival or a new actuator period), so that the loop evaluates ``f`` afresh."""
    nd = n * d
    ptr = q.ptr
    jumped = False
    while ptr[P_SEND] < q.send.size and q.send[ptr[P_SEND]] <= t:
        k = ptr[P_SEND]
        for j in range(y.size):
            q.sent[k, j] = y[j]
        ptr[P_SEND] += 1
    while ptr[P_ARR] < q.arr_t.size and q.arr_t[ptr[P_ARR]] <= t:
        e = ptr[P_ARR]
        k, lag = q.arr_k[e], q.arr_m[e]
        S = q.sent[k]
        for i in range(n):
            for j in range(n):
                if i == j or q.lag_of[i, j] != lag or q.lost[i, j, k]:
                    continue
                for c in range(d):
                    q.held[i, j, c] = S[j * d + c] + q.noise[i, j, k, c]
                    q.held[i, j, d + c] = S[nd + j * d + c] + q.noise[i, j, k, d + c]
        jumped = True
        ptr[P_ARR] += 1
    while ptr[P_ACT] + 1 < q.act_t.size and q.act_t[ptr[P_ACT] + 1] <= t:
        ptr[P_ACT] += 1
        jumped = True
    while ptr[P_BP] < q.bp.size and q.bp[ptr[P_BP]] <= t:
        ptr[P_BP] += 1
    return jumped


stamp(globals())
