"""The network of docs/equations.md §11.1-11.4 in the JAX engine: the traced twin of
:mod:`formsim.backends.network` and of the compiled loop's network steps
(:func:`formsim.backends.dense._run`).

Every draw and breakpoint comes from the run's :class:`~formsim.model.network.NetworkPlan`
(made in numpy from ``[network] seed``, as for the numba engine), passed in as arrays
(:func:`net_arrays`); the traced state (:func:`start`) is what
:class:`~formsim.backends.network.NetState` updates in place:

* mode 1, continuous links with delays: the ring of the accepted steps' dense output
  (:func:`push`, :func:`history`), agent ``j``'s state at ``t − τ`` read from the step
  that covered that time, and before ``t = 0`` the initial state held still (§11.1);
  the steps are capped at the smallest delay, so that every stage's ``t − τ`` lies in
  the accepted history;
* mode 2, sampled links: the broadcast states ``sent`` and the held packets
  ``held[i, j]`` (what receiver ``i`` holds of sender ``j``), updated at each arrival
  by :func:`breakpoint` unless the plan lost the packet, with its noise (§11.2-11.4);
* the actuator disturbance's hold period (§11.4), in every mode.

The integrator (:func:`formsim.backends.jax_solve.solve`) lands every step on the next
breakpoint (:func:`land`, the rule of ``dense._land``) and calls :func:`breakpoint`
there; where the right-hand side jumped it evaluates ``f`` afresh. tests/test_jax_network.py
pins the runs to the numba engine's.

One departure, in a path that ends the run: the numba ring also fails a run whose
lookup finds a time older than every kept step; here such a lookup reads the initial
state and does not end the run. It cannot happen while the steps are capped at the
smallest delay (the kept steps reach back to the oldest time a stage or sample asks
for), and the run fails on the ring's capacity exactly as numba's (status ``"history"`` of
:data:`formsim.backends.jax_solve.STATUS`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["NetConfig", "net_arrays", "start", "land", "push", "history", "breakpoint", "views"]


class NetConfig(NamedTuple):
    """What is static in a run's network: the mode (0 actuator noise only, 1 continuous
    delays, 2 sampled links), the numbers of distinct lags ``L``, of ring slots ``C``,
    broadcasts ``P``, arrivals ``A``, actuator periods ``Pu`` and breakpoints ``B``, and
    the most broadcasts and arrivals that fall due at one breakpoint (loop bounds)."""

    mode: int
    L: int
    C: int
    P: int
    A: int
    Pu: int
    B: int
    sends_at_once: int
    arrivals_at_once: int


def net_arrays(plan, t0: float, n: int, d: int, max_steps: int) -> tuple[NetConfig, dict]:
    """``(config, arrays)`` of ``plan`` for a run from ``t0``: the plan's arrays as the
    numba engine reads them (:func:`formsim.backends.network.net_state`)."""
    from .network import history_capacity

    m = 2 * n * d
    mode = int(plan.mode)
    pos = plan.lags[plan.lags > 0]
    bp = np.asarray(plan.breakpoints, dtype=float)
    due = np.concatenate([[t0], bp])  # the loop stands on t0, then on every breakpoint

    def at_once(times):
        if not times.size:
            return 0
        counts = np.diff(np.concatenate([[0], np.searchsorted(times, due, side="right")]))
        return int(counts.max())

    cfg = NetConfig(
        mode=mode,
        L=int(plan.lags.size) if mode == 1 else 0,
        C=history_capacity(plan, max_steps, m) if mode == 1 else 0,
        P=int(plan.send.size),
        A=int(plan.arr_t.size),
        Pu=int(plan.act_noise.shape[0]),
        B=int(bp.size),
        sends_at_once=at_once(np.asarray(plan.send, dtype=float)),
        arrivals_at_once=at_once(np.asarray(plan.arr_t, dtype=float)),
    )
    arrays = {
        "lags": np.asarray(plan.lags, dtype=float),
        "lag_of": np.asarray(plan.lag_of, dtype=np.int64),
        "tau_min": float(pos.min()) if pos.size else np.inf,
        "tau_max": float(pos.max()) if pos.size else 0.0,
        "t0": float(t0),
        "send": np.asarray(plan.send, dtype=float),
        "arr_t": np.asarray(plan.arr_t, dtype=float),
        "arr_k": np.asarray(plan.arr_k, dtype=np.int64),
        "arr_m": np.asarray(plan.arr_m, dtype=np.int64),
        "lost": np.asarray(plan.lost, dtype=bool),
        "noise": np.asarray(plan.noise, dtype=float),
        "act_t": np.asarray(plan.act_t, dtype=float),
        "act_noise": np.asarray(plan.act_noise, dtype=float),
        "bp": bp,
        "off": ~np.eye(n, dtype=bool),
    }
    return cfg, arrays


def start(cfg: NetConfig, a: dict, y0, n: int, d: int):
    """The network's state at ``t0``, after the loop's first stop there: broadcast 0
    recorded, the arrivals without delay delivered (``dense._run`` calls
    ``net_breakpoint`` at ``t0`` before ``f(t0, y0)``)."""
    import jax.numpy as jnp

    m = 2 * n * d
    nd = n * d
    x0, v0 = y0[:nd].reshape(n, d), y0[nd:].reshape(n, d)
    st = {
        "bp": jnp.zeros((), jnp.int64),
        "send": jnp.zeros((), jnp.int64),
        "arr": jnp.zeros((), jnp.int64),
        "act": jnp.zeros((), jnp.int64),
    }
    if cfg.mode == 2:
        held = jnp.concatenate([x0, v0], axis=1)
        st["held"] = jnp.broadcast_to(held[None], (n, n, 2 * d))
        st["sent"] = jnp.zeros((cfg.P, m))
    if cfg.mode == 1:
        st["hist_t"] = jnp.zeros((cfg.C,))
        st["hist_h"] = jnp.ones((cfg.C,))
        st["hist_y"] = jnp.zeros((cfg.C, 5, m))
        st["count"] = jnp.zeros((), jnp.int64)
        st["overflow"] = jnp.asarray(False)
        st["y0"] = y0
    st, _ = _deliver(cfg, a, st, a["t0"], y0, n, d)
    return st


def land(cfg: NetConfig, a: dict, st, t_new, min_step):
    """``t_new``, or the next breakpoint where the step would reach, pass or nearly reach
    it (closer than ``min_step``): ``dense._land``."""
    import jax.numpy as jnp

    if cfg.B == 0:
        return t_new
    k = st["bp"]
    tb = a["bp"][jnp.minimum(k, cfg.B - 1)]
    snap = (k < cfg.B) & ((t_new >= tb) | (tb - t_new < min_step))
    return jnp.where(snap, tb, t_new)


def push(cfg: NetConfig, a: dict, st, method: str, t0, h, y0, y1, f0, f1, K, ok=True):
    """Keep the step ``[t0, t0 + h]`` in the ring if ``ok`` (it was accepted; mode 1),
    with the overflow flag of ``network.hist_push``: the ring is full and its oldest step
    ends at or after ``t0 − τ_max`` (it is still needed). The ring is written in place:
    a rejected step rewrites its slot with what it held."""
    import jax
    import jax.numpy as jnp

    if cfg.mode != 1:
        return st
    from ..integrate.rk import DormandPrince

    P = np.asarray(DormandPrince.P, dtype=float)
    C = cfg.C
    count = st["count"]
    horizon = t0 - a["tau_max"]
    horizon = horizon - 1e-9 * jnp.maximum(1.0, jnp.abs(horizon))
    e = count % C
    old_end = st["hist_t"][e] + st["hist_h"][e]
    full = (count >= C) & (old_end >= horizon)
    if method == "dopri5":  # y0 + h Q [θ, θ², θ³, θ⁴]
        Y = jnp.concatenate([y0[None], (K.T @ P).T], axis=0)
    else:  # the cubic Hermite of y0, y1, f0, f1
        Y = jnp.stack([y0, y1, f0, f1, jnp.zeros_like(y0)])
    Y = jnp.where(ok, Y, st["hist_y"][e])
    return dict(
        st,
        hist_t=st["hist_t"].at[e].set(jnp.where(ok, t0, st["hist_t"][e])),
        hist_h=st["hist_h"].at[e].set(jnp.where(ok, h, st["hist_h"][e])),
        hist_y=jax.lax.dynamic_update_slice(st["hist_y"], Y[None], (e, 0, 0)),
        count=count + jnp.where(ok, 1, 0),
        overflow=st["overflow"] | (ok & full),
    )


def history(cfg: NetConfig, a: dict, st, method: str, tq):
    """``y(tq)`` from the run's history (§11.1): the initial state at or before the start,
    else the dense output of the kept step that covers ``tq`` (the last that starts at or
    before it): ``dense._hist_eval``."""
    import jax.numpy as jnp

    C = cfg.C
    count = st["count"]
    first = jnp.maximum(count - C, 0)
    lo, hi = first, count
    for _ in range(int(np.ceil(np.log2(C + 1))) + 1):  # the kept steps starting <= tq
        mid = (lo + hi) >> 1
        go = (lo < hi) & (st["hist_t"][mid % C] <= tq)
        stay = lo < hi
        lo, hi = jnp.where(go, mid + 1, lo), jnp.where(stay & ~go, mid, hi)
    e = jnp.maximum(lo - 1, 0) % C
    Y = st["hist_y"][e]
    t0, h = st["hist_t"][e], st["hist_h"][e]
    if method == "dopri5":
        th = (tq - t0) / h
        val = Y[0] + h * (((Y[1] * th + Y[2] * (th * th)) + Y[3] * th**3) + Y[4] * th**4)
    else:
        s = (tq - t0) / h
        om = 1.0 - s
        h00 = (1.0 + 2.0 * s) * (om * om)
        h10 = s * (om * om)
        h01 = s * s * (3.0 - 2.0 * s)
        h11 = s * s * (s - 1.0)
        val = ((h00 * Y[0] + (h10 * h) * Y[2]) + h01 * Y[1]) + (h11 * h) * Y[3]
    return jnp.where((tq <= a["t0"]) | (lo == first), st["y0"], val)


def delayed(cfg: NetConfig, a: dict, st, method: str, t):
    """The delayed states ``(L, m)``, ``y(t − τ_l)`` for each distinct lag (mode 1)."""
    import jax.numpy as jnp

    return jnp.stack([history(cfg, a, st, method, t - a["lags"][k]) for k in range(cfg.L)])


def views(cfg: NetConfig, a: dict, st, method: str, t, y, n: int, d: int):
    """Each agent's view of the state, ``(n, m)``: row ``i`` holds agent ``i``'s own
    ``x_i, v_i`` from ``y`` and agent ``j``'s as ``x̂_ij, v̂_ij`` (§11): the held packet
    (sampled links), the delayed state of the link's lag (continuous links), else
    ``y`` (``dense._view``)."""
    import jax.numpy as jnp

    nd = n * d
    x, v = y[:nd].reshape(n, d), y[nd:].reshape(n, d)
    own = jnp.eye(n, dtype=bool)[:, :, None]
    if cfg.mode == 2:
        kx, kv = st["held"][:, :, :d], st["held"][:, :, d:]
    else:
        dl = delayed(cfg, a, st, method, t)  # (L, m)
        lag = a["lag_of"]  # (n, n), -1: the current state
        dx = dl[:, :nd].reshape(cfg.L, n, d)
        dv = dl[:, nd:].reshape(cfg.L, n, d)
        j = jnp.arange(n)[None, :]
        li = jnp.maximum(lag, 0)
        kx = jnp.where((lag >= 0)[:, :, None], dx[li, j], x[None])
        kv = jnp.where((lag >= 0)[:, :, None], dv[li, j], v[None])
    kx = jnp.where(own, x[None], kx)
    kv = jnp.where(own, v[None], kv)
    return jnp.concatenate([kx.reshape(n, nd), kv.reshape(n, nd)], axis=1)


def disturbance(cfg: NetConfig, a: dict, st):
    """The actuator disturbance of the current hold period ``(n, d)``, or None."""
    if cfg.Pu == 0:
        return None
    return a["act_noise"][st["act"]]


def _deliver(cfg: NetConfig, a: dict, st, t, y, n: int, d: int):
    """``network.net_breakpoint`` at ``t`` (the loop stands on it, state ``y``): the
    broadcasts of ``t`` recorded, the arrivals of ``t`` delivered unless lost (with their
    noise), the actuator's period moved on. Returns ``(st, jumped)``."""
    import jax
    import jax.numpy as jnp

    nd = n * d
    st = dict(st)
    jumped = jnp.asarray(False)
    if cfg.mode == 2 and cfg.P:
        sent, ps = st["sent"], st["send"]
        for _ in range(cfg.sends_at_once):
            k = jnp.minimum(ps, cfg.P - 1)
            due = (ps < cfg.P) & (a["send"][k] <= t)
            row = jnp.where(due, y, sent[k])
            sent = jax.lax.dynamic_update_slice(sent, row[None], (k, 0))
            ps = ps + jnp.where(due, 1, 0)
        st["sent"], st["send"] = sent, ps
    if cfg.mode == 2 and cfg.A:
        held, pa = st["held"], st["arr"]
        for _ in range(cfg.arrivals_at_once):
            e = jnp.minimum(pa, cfg.A - 1)
            due = (pa < cfg.A) & (a["arr_t"][e] <= t)
            k, lag = a["arr_k"][e], a["arr_m"][e]
            S = st["sent"][k]
            pkt = jnp.concatenate([S[:nd].reshape(n, d), S[nd:].reshape(n, d)], axis=1)
            new = pkt[None] + a["noise"][:, :, k, :]
            take = due & a["off"] & (a["lag_of"] == lag) & ~a["lost"][:, :, k]
            held = jnp.where(take[:, :, None], new, held)
            jumped = jumped | due
            pa = pa + jnp.where(due, 1, 0)
        st["held"], st["arr"] = held, pa
    if cfg.Pu:
        later = jnp.searchsorted(a["act_t"], t, side="right") - 1
        act = jnp.maximum(st["act"], jnp.minimum(later, cfg.Pu - 1))
        jumped = jumped | (act != st["act"])
        st["act"] = act
    if cfg.B:
        st["bp"] = jnp.maximum(st["bp"], jnp.searchsorted(a["bp"], t, side="right"))
    return st, jumped


def breakpoint(cfg: NetConfig, a: dict, st, t, y, n: int, d: int):
    """At the end ``t`` of an accepted step: :func:`_deliver` if the loop stands on (or
    past) the next breakpoint, else nothing. Returns ``(st, jumped)``."""
    import jax
    import jax.numpy as jnp

    if cfg.B == 0:
        return st, jnp.asarray(False)
    k = st["bp"]
    on = (k < cfg.B) & (t >= a["bp"][jnp.minimum(k, cfg.B - 1)])
    return jax.lax.cond(
        on,
        lambda s: _deliver(cfg, a, s, t, y, n, d),
        lambda s: (s, jnp.asarray(False)),
        st,
    )
