"""The imperfect network of docs/equations.md §11.1-11.4: what each agent knows of the others.

Three parts, each readable numpy:

* the specification: :class:`Network` (``[network]``) and :class:`GilbertElliott` (the
  two-state loss channel); the actuator's noise lives on
  :class:`formsim.scenario.model.Actuator` (``noise``, ``period``);
* :class:`NetworkPlan`: every random draw of one run, made here, outside the compiled
  loop, from ``[network] seed`` through :class:`numpy.random.SeedSequence` with one stream
  per link (and one per agent for the actuator), and the schedule the integrator steps
  onto: broadcast times ``t_k = k T_s``, arrival times ``t_k + τ_ij``, the propagated
  delay discontinuities ``k τ``, the actuator's hold instants;
* :func:`known_control`: the protocol of §11 with known states, the readable twin of the
  compiled known-state right-hand side (:func:`formsim.backends.dense.network_rhs`).

The law with known states (§11): agent ``i`` evaluates the whole protocol, filter
included, on the state it knows (its own exactly, agent ``j``'s as ``x̂_ij, v̂_ij``) and
applies its own input. For every law whose ``u_i`` depends on ``x_i, v_i`` and on the
others' states only through pair terms (the paper's eq. 16, linear consensus,
Olfati-Saber), this is the formula of §11 word for word. For the centralised CBF filter
it is the choice §11 leaves open (docs/equations.md §11): each agent solves the filter's QP
on its own view and keeps its own row, so that with exact knowledge every agent applies
the centralised filter's input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = [
    "GilbertElliott",
    "Network",
    "NetworkPlan",
    "network_plan",
    "known_control",
    "network_active",
    "MAX_DRAWS",
    "DISCONTINUITY_ORDER",
    "check_network_work",
]

#: Most random numbers (and held-packet slots) one run may draw: ``n (n - 1) P (2 d + 1)``
#: for ``P`` broadcasts, plus the actuator's. 2**26 float64 is 512 MiB.
MAX_DRAWS = 1 << 26

#: For per-link delays, the propagated discontinuities ``Σ_m k_m τ_m`` are stepped onto up
#: to this total order (DP5 is fifth order: a jump in a higher derivative does not limit
#: it); every multiple ``k τ_m`` of each delay is stepped onto whatever its order.
DISCONTINUITY_ORDER = 5

#: Most breakpoints one run may step onto (each costs at least one step).
MAX_BREAKPOINTS = 5_000_000

#: Breakpoints closer than ``SNAP * max(1, t_final)`` seconds are one (rounding apart).
SNAP = 1e-12


@dataclass(frozen=True)
class GilbertElliott:
    """A two-state (Gilbert-Elliott) loss channel per link (§11.3).

    Each link is good (delivers) or bad (loses) at each broadcast; from one broadcast to
    the next a good link turns bad with probability ``p_fail`` and a bad one recovers
    with probability ``p_recover``. The chain starts in its stationary law, so that
    every packet is lost with probability :attr:`loss_rate`.
    """

    p_fail: float
    p_recover: float

    @property
    def loss_rate(self) -> float:
        """The stationary loss probability ``p_fail / (p_fail + p_recover)``."""
        return self.p_fail / (self.p_fail + self.p_recover)


@dataclass(frozen=True, eq=False)
class Network:
    """``[network]`` (§11.1-11.4); every feature off by default.

    Attributes
    ----------
    delay : float or ndarray, shape (n, n)
        ``τ`` (s): one for every link, or ``delay[i, j]`` for what agent ``i`` receives
        from agent ``j`` (the diagonal is not read: an agent knows its own state).
    period : float or None
        ``T_s`` (s): sampled links, every agent broadcasting at ``t_k = k T_s``; None:
        continuous links.
    loss : float or GilbertElliott
        Packet loss probability per link and broadcast, or a two-state channel.
    noise_position, noise_velocity : float
        ``σ_x`` (m), ``σ_v`` (m/s) of the Gaussian error each received packet carries per
        coordinate.
    seed : int
        Entropy of the run's :class:`numpy.random.SeedSequence`.
    """

    delay: float | np.ndarray = 0.0
    period: float | None = None
    loss: float | GilbertElliott = 0.0
    noise_position: float = 0.0
    noise_velocity: float = 0.0
    seed: int = 0

    def delays(self, n: int) -> np.ndarray:
        """``τ_ij`` as an ``(n, n)`` array, 0 on the diagonal."""
        tau = np.broadcast_to(np.asarray(self.delay, dtype=float), (n, n)).copy()
        np.fill_diagonal(tau, 0.0)
        return tau

    @property
    def loss_rate(self) -> float:
        """The probability that a packet is lost (stationary, for a two-state channel)."""
        return self.loss.loss_rate if isinstance(self.loss, GilbertElliott) else float(self.loss)

    @property
    def active(self) -> bool:
        """Whether any link departs from the ideal one: a delay or sampled links."""
        return self.period is not None or bool(np.any(np.asarray(self.delay) > 0))


def network_active(scenario) -> bool:
    """Whether ``scenario`` has a network feature or actuator noise on (§11.1-11.4)."""
    net = getattr(scenario, "network", None)
    act = getattr(scenario, "actuator", None)
    noisy = act is not None and getattr(act, "noise", 0.0) > 0 and act.period is not None
    return bool((net is not None and net.active) or noisy)


class NetworkPlan(NamedTuple):
    """Every draw and breakpoint of one run (§11.1-11.4), made before it starts.

    Links are ordered pairs ``(i, j)``: what receiver ``i`` knows of sender ``j``.

    Attributes
    ----------
    mode : int
        0: no link model (actuator noise only); 1: continuous links with delays (the
        others' states from the run's history); 2: sampled links (held packets).
    tau : ndarray, shape (n, n)
        ``τ_ij`` (s), 0 on the diagonal.
    lags : ndarray, shape (L,)
        The distinct delays (s) in increasing order: mode 1, the positive ones; mode 2,
        all of them (0 included).
    lag_of : ndarray of int64, shape (n, n)
        Index into ``lags`` of link ``(i, j)``; -1 on the diagonal (and, in mode 1, for a
        link without delay: the sender's current state).
    period : float
        ``T_s`` (s); 0 in modes 0 and 1.
    send : ndarray, shape (P,)
        Broadcast times ``t_k = k T_s <= t_final`` (mode 2; else empty).
    lost : ndarray of bool, shape (n, n, P)
        ``lost[i, j, k]``: the packet of broadcast ``k`` from ``j`` to ``i`` is lost.
    noise : ndarray, shape (n, n, P, 2 d)
        Its error: position (``σ_x``), then velocity (``σ_v``) coordinates.
    arr_t, arr_k, arr_m : ndarray, shape (A,)
        The arrivals in time order: at ``arr_t[e] = send[arr_k[e]] + lags[arr_m[e]]``
        every link of lag ``arr_m[e]`` receives broadcast ``arr_k[e]`` (unless lost);
        only those at or before ``t_final``.
    act_period : float
        ``T_u`` (s) of the actuator noise; 0: none.
    act_noise : ndarray, shape (Pu, n, d)
        The actuator disturbance (m/s²) held over ``[k T_u, (k + 1) T_u)``.
    breakpoints : ndarray, shape (B,)
        Every time in ``(0, t_final]`` the integrator steps exactly onto, sorted, unique:
        arrivals and broadcasts (mode 2), the propagated discontinuities (mode 1), the
        actuator's hold instants.
    seed : int
        ``[network] seed``.
    act_t : ndarray, shape (Pu,)
        The start of each actuator hold period, ``k T_u`` (snapped as the breakpoints).
    """

    mode: int
    tau: np.ndarray
    lags: np.ndarray
    lag_of: np.ndarray
    period: float
    send: np.ndarray
    lost: np.ndarray
    noise: np.ndarray
    arr_t: np.ndarray
    arr_k: np.ndarray
    arr_m: np.ndarray
    act_period: float
    act_noise: np.ndarray
    breakpoints: np.ndarray
    seed: int
    act_t: np.ndarray


# spawn keys of the streams: one per link for losses, one per link for packet noise,
# one per agent for the actuator (a stream does not move when another's draws change)
_LOSS, _NOISE, _ACTUATOR = 0, 1, 2


def _stream(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=key)))


def _losses(rng: np.random.Generator, loss, count: int) -> np.ndarray:
    """``count`` loss flags of one link (§11.3): Bernoulli, or the two-state chain."""
    u = rng.random(count)
    if not isinstance(loss, GilbertElliott):
        return u < float(loss)
    lost = np.empty(count, dtype=bool)
    bad = bool(u[0] < loss.loss_rate) if count else False
    for k in range(count):
        if k:
            bad = (u[k] >= loss.p_recover) if bad else (u[k] < loss.p_fail)
        lost[k] = bad
    return lost


def _snap(values: np.ndarray, reps: np.ndarray, tol: float) -> np.ndarray:
    """Each of ``values`` replaced by the representative in ``reps`` (sorted) of its
    cluster: the largest one at or below ``value + tol``."""
    idx = np.searchsorted(reps, values + tol, side="right") - 1
    return np.ascontiguousarray(reps[np.maximum(idx, 0)])


def _multiples(step: float, t_final: float, key: str) -> np.ndarray:
    """``k * step`` for ``k = 1, 2, ...`` up to ``t_final`` (``key`` sets ``step``)."""
    count = int(math.floor(t_final / step))
    if count > MAX_BREAKPOINTS:
        raise _too_many(count, key)
    k = np.arange(1, count + 2, dtype=float)
    times = k * step
    return times[times <= t_final]


def _too_many(count: int, key: str):
    from ..errors import ScenarioError

    return ScenarioError(
        key,
        f"the run would step onto {count:,} breakpoints (broadcasts, arrivals, delay "
        f"multiples or hold instants), more than {MAX_BREAKPOINTS:,}; use a longer {key} "
        "or a shorter time.t_final",
    )


def _propagated(lags: np.ndarray, t_final: float) -> np.ndarray:
    """The delay discontinuities (§11.1): every ``k τ_m``, and the sums ``Σ_m k_m τ_m``
    up to :data:`DISCONTINUITY_ORDER` (for one delay these are its multiples)."""
    parts = [_multiples(tau, t_final, "network.delay") for tau in lags]
    if lags.size > 1:
        level = np.zeros(1)
        for _ in range(DISCONTINUITY_ORDER):
            level = np.unique((level[:, None] + lags[None, :]).ravel())
            level = level[level <= t_final]
            if level.size > MAX_BREAKPOINTS:
                raise _too_many(level.size, "network.delay")
            parts.append(level)
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0)


def network_plan(scenario) -> NetworkPlan:
    """Draw and schedule everything the run's network and actuator noise need.

    Raises
    ------
    ScenarioError
        When the draws would exceed :data:`MAX_DRAWS` numbers or the breakpoints
        :data:`MAX_BREAKPOINTS` (naming the keys that set them).
    """
    from ..errors import ScenarioError

    n, d = scenario.n, scenario.dim
    t_final = float(scenario.time.t_final)
    net = getattr(scenario, "network", None) or Network()
    act = scenario.actuator
    tau = net.delays(n)
    off = ~np.eye(n, dtype=bool)
    parts = []
    send = np.zeros(0)
    P = 0
    lost = np.zeros((n, n, 0), dtype=bool)
    noise = np.zeros((n, n, 0, 2 * d))
    arr_t, arr_k, arr_m = np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64)
    lag_of = np.full((n, n), -1, dtype=np.int64)
    if net.period is not None:
        mode = 2
        T_s = float(net.period)
        P = int(math.floor(t_final / T_s)) + 1
        draws = n * (n - 1) * P * (2 * d + 1)
        if draws > MAX_DRAWS:
            raise ScenarioError(
                "network.period",
                f"{P:,} broadcasts over {n * (n - 1):,} links need {draws:,} random draws, "
                f"more than {MAX_DRAWS:,}; use a longer network.period or fewer agents",
            )
        send = np.arange(P, dtype=float) * T_s
        send = send[send <= t_final]
        P = send.size
        lags = np.unique(tau[off]) if n > 1 else np.zeros(1)
        lag_of[off] = np.searchsorted(lags, tau[off])
        lost = np.zeros((n, n, P), dtype=bool)
        noise = np.zeros((n, n, P, 2 * d))
        sx, sv = float(net.noise_position), float(net.noise_velocity)
        for i in range(n):
            for j in range(n):
                if i == j:
                    continue
                lost[i, j] = _losses(_stream(net.seed, _LOSS, i, j), net.loss, P)
                z = _stream(net.seed, _NOISE, i, j).standard_normal((P, 2 * d))
                noise[i, j, :, :d] = sx * z[:, :d]
                noise[i, j, :, d:] = sv * z[:, d:]
        # arrivals: (time, lag, broadcast), time order; equal times by lag then broadcast
        at = (send[None, :] + lags[:, None]).ravel()
        am = np.repeat(np.arange(lags.size, dtype=np.int64), P)
        ak = np.tile(np.arange(P, dtype=np.int64), lags.size)
        keep = at <= t_final
        order = np.lexsort((ak[keep], am[keep], at[keep]))
        arr_t, arr_k, arr_m = at[keep][order], ak[keep][order], am[keep][order]
        parts += [send, arr_t]
    elif n > 1 and (tau[off] > 0).any():
        mode = 1
        lags = np.unique(tau[off][tau[off] > 0])
        pos = off & (tau > 0)
        lag_of[pos] = np.searchsorted(lags, tau[pos])
        parts.append(_propagated(lags, t_final))
    else:
        mode = 0
        lags = np.zeros(0)
    act_period = 0.0
    act_noise = np.zeros((0, n, d))
    sigma_u = float(getattr(act, "noise", 0.0) or 0.0)
    if sigma_u > 0 and getattr(act, "period", None) is not None:
        act_period = float(act.period)
        Pu = int(math.floor(t_final / act_period)) + 1
        if Pu * n * d > MAX_DRAWS:
            raise ScenarioError(
                "actuator.period",
                f"{Pu:,} hold periods need {Pu * n * d:,} random draws, more than "
                f"{MAX_DRAWS:,}; use a longer actuator.period",
            )
        act_noise = np.empty((Pu, n, d))
        for i in range(n):
            act_noise[:, i, :] = sigma_u * _stream(net.seed, _ACTUATOR, i).standard_normal((Pu, d))
        parts.append(_multiples(act_period, t_final, "actuator.period"))
    # Times that differ by rounding only (k T_s + τ against k' T_s) are one breakpoint:
    # a step between them would be below every step floor. Each is snapped to the first of
    # its cluster, and so are the broadcasts and arrivals, so the loop meets them exactly.
    tol = SNAP * max(1.0, t_final)
    bp = np.unique(np.concatenate([np.zeros(1), *parts]))
    bp = bp[np.concatenate([[True], np.diff(bp) > tol])]
    if mode == 2:
        send, arr_t = _snap(send, bp, tol), _snap(arr_t, bp, tol)
    act_t = _snap(np.arange(act_noise.shape[0], dtype=float) * act_period, bp, tol)
    bp = bp[(bp > 0) & (bp <= t_final)]
    if bp.size > MAX_BREAKPOINTS:
        raise _too_many(bp.size, "network.period" if mode == 2 else "network.delay")
    return NetworkPlan(
        mode,
        tau,
        np.ascontiguousarray(lags, dtype=float),
        lag_of,
        float(net.period) if mode == 2 else 0.0,
        np.ascontiguousarray(send),
        lost,
        noise,
        np.ascontiguousarray(arr_t),
        np.ascontiguousarray(arr_k),
        np.ascontiguousarray(arr_m),
        act_period,
        act_noise,
        np.ascontiguousarray(bp),
        int(net.seed),
        act_t,
    )


#: Most floats a run's delayed-state record may hold (``samples x lags x 2 n d``), 512 MiB.
MAX_RECORD = 1 << 26


def check_network_work(plan: NetworkPlan, scenario, samples: int) -> None:
    """Refuse a network that no run could finish or hold (before it starts).

    Continuous links step at most the smallest delay, so a run needs at least
    ``t_final / τ_min`` steps; sampled links and actuator periods at least one step per
    breakpoint; the delayed states are recorded at every output sample for each distinct
    delay.

    Raises
    ------
    ScenarioError
        Naming the key to change and the limit it meets.
    """
    from ..errors import ScenarioError

    tc = scenario.time
    max_steps = int(tc.max_steps)
    if plan.mode == 1:
        need = float(tc.t_final) / float(plan.lags.min())
        if need > max_steps:
            raise ScenarioError(
                "network.delay",
                f"the smallest delay, {plan.lags.min():g} s, caps every step, so the run "
                f"needs at least {need:,.0f} steps, more than time.max_steps = "
                f"{max_steps:,}; use a longer delay (or 0: no delay) or raise time.max_steps",
            )
        record = samples * plan.lags.size * 2 * scenario.n * scenario.dim
        if record > MAX_RECORD:
            raise ScenarioError(
                "network.delay",
                f"{plan.lags.size:,} distinct delays recorded at {samples:,} samples need "
                f"{record:,} floats, more than {MAX_RECORD:,}; use fewer distinct delays "
                "or a larger time.dt",
            )
    if plan.breakpoints.size > max_steps:
        key = "network.period" if plan.mode == 2 else "actuator.period"
        raise ScenarioError(
            key,
            f"the run must step onto {plan.breakpoints.size:,} broadcasts, arrivals or "
            f"hold instants, more than time.max_steps = {max_steps:,}; use a longer "
            f"{key} or raise time.max_steps",
        )


def held_at(plan: NetworkPlan, sent: np.ndarray, y0: np.ndarray, t: float, n: int, d: int):
    """The held packets at time ``t`` (mode 2, §11.2), from the broadcast states.

    ``sent`` ``(P, 2 n d)`` holds each broadcast's flat state ``[x, v]``; ``y0`` the
    initial one. Returns ``(n, n, 2 d)``: receiver ``i``'s value of sender ``j``
    (positions then velocities), right-continuous in ``t`` (an arrival at ``t`` counts).
    The readable twin of the compiled arrival processing.
    """
    nd = n * d
    held = np.empty((n, n, 2 * d))
    for i in range(n):
        for j in range(n):
            held[i, j, :d] = y0[j * d : (j + 1) * d]
            held[i, j, d:] = y0[nd + j * d : nd + (j + 1) * d]
    for e in range(plan.arr_t.size):
        if plan.arr_t[e] > t:
            break
        k, m = int(plan.arr_k[e]), int(plan.arr_m[e])
        for i in range(n):
            for j in range(n):
                if i == j or plan.lag_of[i, j] != m or plan.lost[i, j, k]:
                    continue
                y = sent[k]
                held[i, j, :d] = y[j * d : (j + 1) * d] + plan.noise[i, j, k, :d]
                held[i, j, d:] = y[nd + j * d : nd + (j + 1) * d] + plan.noise[i, j, k, d:]
    return held


def known_control(protocol, x: np.ndarray, v: np.ndarray, xh, vh, t: float = 0.0):
    """The input of §11 with known states: ``u_i`` of ``protocol`` on agent ``i``'s view.

    Parameters
    ----------
    protocol : formsim.protocols.Protocol
        Any protocol, filters included (``build_protocol(scenario)``).
    x, v : ndarray, shape (n, d)
        The true state (m, m/s): each agent's own is known exactly.
    xh, vh : ndarray, shape (n, n, d)
        ``xh[i, j]``, ``vh[i, j]``: agent ``j``'s state as agent ``i`` knows it (the
        diagonal is not read).
    t : float
        Time (s), for the reference schedule.

    Returns
    -------
    ndarray, shape (n, d)
        Row ``i`` is ``protocol.control(view_i)[i]`` with ``view_i[j] = (xh[i, j],
        vh[i, j])`` for ``j != i`` and ``view_i[i] = (x_i, v_i)`` (m/s²).
    """
    n = x.shape[0]
    u = np.empty_like(x)
    for i in range(n):
        xv, vv = xh[i].copy(), vh[i].copy()
        xv[i], vv[i] = x[i], v[i]
        u[i] = protocol.control(xv, vv, t)[i]
    return u
