"""The JAX engine's integrator: formsim's driver (:func:`formsim.integrate.solve`) with
its two steppers, under ``lax.while_loop``, and the same run replayed on its accepted
steps under ``lax.scan`` for reverse-mode gradients.

:func:`solve` mirrors, operation for operation, :class:`formsim.integrate.rk.RK4` (fixed
steps on :func:`~formsim.integrate.rk.fixed_step_end`, cubic Hermite dense output) and
:class:`~formsim.integrate.rk.DormandPrince` (the initial step of Hairer, Nørsett &
Wanner, the same controller: safety 0.9, factors 0.2 and 10, no growth after a
rejection, a non-finite error shrinks the step by 0.2; the floor
:func:`~formsim.integrate.rk.step_floor`; Shampine's dense output), and the driver's
output sampling and terminal events: ``g`` checked at ``t0 + (0.25, 0.5, 0.75, 1) h`` of
each accepted step, the first crossing located on the step's dense output, samples kept
strictly before it, the earliest event (obstacle before agents on a tie) winning. So
its runs equal the numpy and numba backends' to rounding (tests/test_jax_engine.py:
1e-9 and below, the event times too).

Departures from the driver, each a rule of the numpy one that matters only off the
usual path: the crossing is located by 64 bisections of the least event function (not
Brent's method on each: both stop at the float resolution of the time; the earliest
event's crossing is the least function's first); the rate-bound scan between probes
(:data:`~formsim.integrate.driver.SCAN_BUDGET`) is not run, so a contact that begins
and ends between two probes of one step is not seen (the numpy and numba backends see
it); a fixed step that turns non-finite ends the run as failed without the numpy
driver's search of its stages for a contact; the continuous-time minima are taken
afterwards from the replayed steps (:func:`replay`), by the numpy tracker.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..integrate.driver import EVENT_PROBES, STALL_WINDOW
from ..integrate.rk import LAST_STEP_SLACK, MAX_FACTOR, MIN_FACTOR, SAFETY, DormandPrince

__all__ = ["Config", "solve", "replay", "STATUS"]

#: Status codes of a run, as the driver's outcomes.
STATUS = {
    0: "running",
    1: "ok",
    2: "event",
    3: "underflow",
    4: "nonfinite",
    5: "max_steps",
    6: "stalled",
    7: "initial_nonfinite",
    8: "history",
}

_DP = DormandPrince
_A = np.asarray(_DP.A, dtype=float)
_B = np.asarray(_DP.B, dtype=float)
_C = np.asarray(_DP.C, dtype=float)
_E = np.asarray(_DP.E, dtype=float)
_P = np.asarray(_DP.P, dtype=float)
_RK4_B = np.array([1, 2, 2, 1], float) / 6.0
BISECTIONS = 64


class Config(NamedTuple):
    """What is static in a compiled run: the method and the events (the tolerances,
    the step and the bounds are inputs, so that one compilation serves a sweep)."""

    method: str  # "rk4" or "dopri5"
    events: tuple[str, ...]


def _strong(jax, jnp, tree):
    """Every leaf a strongly typed array (float64, int64 or bool): the loop's carry."""

    def fix(a):
        a = jnp.asarray(a)
        kind = (
            jnp.bool_
            if a.dtype == jnp.bool_
            else (jnp.int64 if jnp.issubdtype(a.dtype, jnp.integer) else jnp.float64)
        )
        return jax.lax.convert_element_type(a, kind)

    return jax.tree.map(fix, tree)


def _like(jax, new, old):
    """``new`` cast leaf by leaf to the types of ``old`` (the loop's carry)."""
    return jax.tree.map(lambda a, b: jax.lax.convert_element_type(a, b.dtype), new, old)


def _rms(jnp, x):
    return jnp.sqrt(jnp.mean(x * x))


def _g_values(jnp, names, n: int, d: int, y, centers, radius, dmin):
    """The event functions at the flat state ``y``, shape ``(len(names),)``, in the
    driver's order: ``"obstacle"`` (least clearance ``‖x_i − c_k‖ − r_k``), ``"agents"``
    (least pair distance minus ``dmin``), ``"coincide"`` (least squared pair distance,
    for laws that let agents meet without a collision distance)."""
    x = y[: n * d].reshape(n, d)
    out = []
    for name in names:
        if name == "obstacle":
            rel = x[:, None, :] - centers[None]
            out.append(jnp.min(jnp.sqrt((rel * rel).sum(-1)) - radius[None]))
        else:
            iu = np.triu_indices(n, 1)
            dx = x[iu[0]] - x[iu[1]]
            s = (dx * dx).sum(-1)
            out.append(jnp.min(jnp.sqrt(s)) - dmin if name == "agents" else jnp.min(s))
    return jnp.stack(out) if out else jnp.zeros((0,))


def _dp_step(jnp, fun, t, y, f, h):
    """One Dormand-Prince step: ``(y_new, f_new, K)``, ``K`` the 7 stages (FSAL last)."""
    K = [f]
    for s in range(1, 6):
        acc = _A[s, 0] * K[0]
        for j in range(1, s):
            acc = acc + _A[s, j] * K[j]
        K.append(fun(t + _C[s] * h, y + h * acc))
    acc = _B[0] * K[0]
    for j in range(1, 6):
        acc = acc + _B[j] * K[j]
    y_new = y + h * acc
    f_new = fun(t + h, y_new)
    K.append(f_new)
    return y_new, f_new, jnp.stack(K)


def _rk4_step(jnp, fun, t, y, f, h):
    k1 = f
    k2 = fun(t + 0.5 * h, y + h * (0.5 * k1))
    k3 = fun(t + 0.5 * h, y + h * (0.5 * k2))
    k4 = fun(t + h, y + h * k3)
    y_new = y + h * (_RK4_B[0] * k1 + _RK4_B[1] * k2 + _RK4_B[2] * k3 + _RK4_B[3] * k4)
    return y_new, fun(t + h, y_new), jnp.stack([k1, k2, k3, k4])


def _dense(jnp, method, t0, h, y0, y1, f0, f1, K, tt):
    """The step's interpolant at ``tt``: Shampine's quartic (dopri5) or the cubic
    Hermite (rk4), as :class:`~formsim.integrate.rk.PolyDense` and ``HermiteDense``."""
    if method == "dopri5":
        theta = (tt - t0) / h
        Q = K.T @ _P
        return y0 + h * (Q @ jnp.stack([theta, theta**2, theta**3, theta**4]))
    s = (tt - t0) / h
    h00 = (1 + 2 * s) * (1 - s) ** 2
    h10 = s * (1 - s) ** 2
    h01 = s * s * (3 - 2 * s)
    h11 = s * s * (s - 1)
    return h00 * y0 + h10 * h * f0 + h01 * y1 + h11 * h * f1


def _initial_step(jnp, fun, t0, y, f, t_end, rtol, atol, order):
    """:meth:`formsim.integrate.rk.RungeKutta._initial_step`, traced."""
    scale = atol + jnp.abs(y) * rtol
    d0, d1 = _rms(jnp, y / scale), _rms(jnp, f / scale)
    h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / d1)
    span = t_end - t0
    bad = ~((h0 > 0.0) & (span > 0.0))
    h0 = jnp.where(bad, 1.0, jnp.minimum(h0, span))
    f1 = fun(t0 + h0, y + h0 * f)
    d2 = _rms(jnp, (f1 - f) / scale) / h0
    tiny = (d1 <= 1e-15) & (d2 <= 1e-15)
    h1 = jnp.where(
        tiny, jnp.maximum(1e-6, h0 * 1e-3), (0.01 / jnp.maximum(d1, d2)) ** (1.0 / (order + 1))
    )
    h = jnp.minimum(jnp.minimum(100 * h0, h1), span)
    h = jnp.where(jnp.isfinite(d2), h, h0)
    return jnp.where(bad, 0.0, h)


def _networked(fun, net, y0, n: int, d: int):
    """``(F, config, arrays, state)``: the right-hand side as ``F(t, y, state)`` and the
    network's traced state at the start (:func:`formsim.backends.jax_network.start`);
    without a network ``F`` ignores the (empty) state."""
    if net is None:

        def F(t, y, st):
            return fun(t, y)

        return F, None, None, {}
    from .jax_network import start

    ncfg, arrays = net
    return fun, ncfg, arrays, start(ncfg, arrays, y0, n, d)


def solve(
    fun, t_eval, y0, cfg: Config, num: dict, n: int, d: int, centers, radius, room: int, net=None
):
    """Integrate ``dy/dt = fun(t, y)`` on the output grid ``t_eval``, traced.

    ``net``: None, or ``(config, arrays)`` of :func:`formsim.backends.jax_network.net_arrays`
    for a run with a network (docs/equations.md §11.1-11.4); ``fun`` is then
    ``fun(t, y, state)`` on the network's traced state, every step is capped at the
    smallest delay and lands on the plan's next breakpoint, and at each breakpoint the
    broadcasts, arrivals and actuator periods fall due, as in ``dense._run``.

    ``num`` holds ``rtol``, ``atol``, ``dt``, ``max_steps`` and ``dmin`` (the collision
    distance) as arrays; ``centers`` ``(k, d)`` and ``radius`` ``(k,)`` the obstacles.

    The loop runs over the output intervals (``lax.scan``); in each, the trial steps
    that reach its end (``lax.while_loop``), so that the samples leave the loop as the
    scan's outputs and the loop's carry stays the size of one state: under ``vmap`` a
    while loop's carry is selected whole at every iteration.

    Returns a dict: ``y`` ``(T, m)`` (rows from ``n_out`` on are not samples),
    ``n_out``, ``status`` (a :data:`STATUS` code), ``event`` (index into
    ``cfg.events`` or -1), ``t_event``, ``y_event``, ``t``/``y_last`` where the run
    stopped, ``nfev``, ``nsteps``, ``nrejected``, ``floor`` (for an underflow's
    message), ``t_window`` and ``pace`` (for a stall's), ``ends`` ``(T - 1, room)``: the
    ends of the steps accepted in each interval (``inf`` past them; for :func:`replay`),
    and ``crowded``: an interval held more than ``room`` of them. With a network, also
    ``sent`` (the broadcast states, sampled links) and ``rec_dly`` ``(T, L, m)`` (the
    delayed states at each sample, continuous links), for the series.
    """
    import jax
    import jax.numpy as jnp

    from .jax_network import breakpoint as net_breakpoint
    from .jax_network import delayed as net_delayed
    from .jax_network import land as net_land
    from .jax_network import push as net_push

    method, names = cfg.method, cfg.events
    rtol, atol, dt, max_steps = num["rtol"], num["atol"], num["dt"], num["max_steps"]
    adaptive = method == "dopri5"
    t_eval = jnp.asarray(t_eval)
    t0, t_end = t_eval[0], t_eval[-1]
    y0 = jnp.asarray(y0)
    F, ncfg, arrays, st0 = _networked(fun, net, y0, n, d)
    f0 = F(t0, y0, st0)
    step_fn = _dp_step if adaptive else _rk4_step
    n_k = 7 if adaptive else 4
    exponent = -1.0 / (4 + 1)
    inf = jnp.inf

    def g_of(y):
        return _g_values(jnp, names, n, d, y, centers, radius, num["dmin"])

    # with delays the estimate's trial stage must not look ahead of the history
    t_bound = t_end if net is None else jnp.minimum(t_end, t0 + arrays["tau_min"])
    h_init = (
        _initial_step(jnp, lambda t, y: F(t, y, st0), t0, y0, f0, t_bound, rtol, atol, _DP.order)
        if adaptive
        else jnp.asarray(dt, dtype=float)
    )
    init_ok = jnp.isfinite(f0).all()
    carry = dict(
        t=t0,
        y=y0,
        f=f0,
        # the last accepted step, for the samples in it: start, size, state, slope, stages
        ta=t0,
        ha=1.0,
        ya=y0,
        fa=f0,
        fb=f0,  # its end slope (f jumps at a breakpoint after it)
        K=jnp.zeros((n_k, y0.shape[0])),
        h=h_init,
        rejected=False,
        fresh=True,
        nsteps=0,
        nrej=0,
        nfev=2 if adaptive else 1,  # as the numpy stepper counts: f(t0), the estimate
        status=jnp.where(init_ok, 0, 7),
        event=-1,
        t_event=inf,
        y_event=y0,
        g_prev=g_of(y0),
        t_window=t0,
        pace=0.0,
        floor=0.0,
        ends=jnp.full((room,), inf),
        n_ends=0,
        crowded=False,
        kfix=0,  # fixed steps on the grid (a step cut by a breakpoint is not one)
        net=st0,
    )
    carry = _strong(jax, jnp, carry)

    def trial(c):
        """One trial step from ``(t, y)``, the driver's checks before it and its events."""
        t, y, f = c["t"], c["y"], c["f"]
        new = c["fresh"]
        over = new & (c["nsteps"] >= max_steps)
        window = new & adaptive & (c["nsteps"] > 0) & (c["nsteps"] % STALL_WINDOW == 0)
        pace = (t - c["t_window"]) / STALL_WINDOW
        stalled = window & (t_end - t > pace * (max_steps - c["nsteps"]))
        t_window = jnp.where(window & ~stalled, t, c["t_window"])
        if adaptive:
            min_step = 10 * jnp.abs(jnp.nextafter(t, inf) - t)
            tm = jnp.maximum(jnp.abs(t), jnp.abs(t_end))
            floor = 10 * (jnp.nextafter(tm, inf) - tm)
            h = c["h"]
            if net is not None:  # every stage's t - τ within the accepted history (§11.1)
                h = jnp.minimum(h, arrays["tau_min"])
            under = h < floor
            t_new = t + h
            t_new = jnp.where((t_new > t_end) | (t_end - t_new < min_step), t_end, t_new)
            if net is not None:  # land on the next breakpoint
                t_new = net_land(ncfg, arrays, c["net"], t_new, min_step)
            kfix = c["kfix"]
        else:
            floor = 0.0
            under = False
            kfix = c["kfix"] + 1
            t_new = jnp.minimum(t0 + kfix * dt, t_end)
            t_new = jnp.where(t_end - t_new < LAST_STEP_SLACK * dt, t_end, t_new)
            if net is not None:  # a breakpoint first: the grid point next
                t_land = net_land(ncfg, arrays, c["net"], t_new, 0.0)
                kfix = jnp.where(t_land < t_new, kfix - 1, kfix)
                t_new = t_land
        h = t_new - t
        st = c["net"]
        y_new, f_new, K = step_fn(jnp, lambda tt, yy: F(tt, yy, st), t, y, f, h)
        if adaptive:
            scale = atol + jnp.maximum(jnp.abs(y), jnp.abs(y_new)) * rtol
            err = _rms(jnp, h * (_E @ K) / scale)
            finite_err = jnp.isfinite(err)
            ok = finite_err & (err < 1.0)
            grow = jnp.minimum(MAX_FACTOR, SAFETY * err**exponent)
            factor = jnp.where(err == 0, MAX_FACTOR, grow)
            factor = jnp.where(c["rejected"], jnp.minimum(1.0, factor), factor)
            h_acc = h * factor
            shrink = jnp.maximum(MIN_FACTOR, SAFETY * err**exponent)
            h_rej = jnp.where(finite_err, h * shrink, h * MIN_FACTOR)
        else:
            ok = jnp.asarray(True)
            h_acc = h_rej = h
        stop = over | stalled | under
        accept = ok & ~stop
        finite = jnp.isfinite(y_new).all() & jnp.isfinite(f_new).all()
        nonfinite = accept & ~finite
        accept = accept & finite
        history = jnp.asarray(False)
        if net is not None:  # the delayed links read the step from now on
            st = net_push(ncfg, arrays, st, method, t, h, y, y_new, f, f_new, K, accept)
            if ncfg.mode == 1:  # the ring is full of steps still needed: the run fails
                history = accept & st["overflow"]
                accept = accept & ~history

        # events on the accepted step: probes, then the first bracket's crossing
        def dense(tt):
            return _dense(jnp, method, t, h, y, y_new, f, f_new, K, tt)

        n_ev = len(names)
        if n_ev:
            probes = [t + th * h for th in EVENT_PROBES] + [t_new]
            gs = jnp.stack([g_of(dense(tt)) for tt in probes[:-1]] + [g_of(y_new)])  # (4, E)
            ts = jnp.stack(probes)
            ga_all = jnp.concatenate([c["g_prev"][None], gs[:-1]])  # g at each bracket's left
            ta_all = jnp.concatenate([t[None], ts[:-1]])
            # The earliest event is the first crossing of the least g: one bracket (the
            # first probe where some g <= 0) and one bisection for all the events.
            gmin = gs.min(axis=1)
            hit = gmin <= 0.0
            kk = jnp.argmax(hit)
            ta, tb = ta_all[kk], ts[kk]
            ga, gb = ga_all[kk].min(), gmin[kk]

            def locate():
                def bisect(_, ab):
                    lo, hi = ab
                    mid = 0.5 * (lo + hi)
                    below = g_of(dense(mid)).min() <= 0.0
                    return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

                hi = jax.lax.fori_loop(0, BISECTIONS, bisect, (ta, tb))[1]
                root = jnp.where(ga > 0, hi, ta)
                return jnp.where((gb == 0.0) & (tb == t_new), t_new, root)

            has_event = accept & hit.any()
            t_ev = jax.lax.cond(has_event, locate, lambda: inf)
            y_ev = jnp.where(t_ev == t_new, y_new, dense(jnp.where(has_event, t_ev, t_new)))
            # which event: the first (in the driver's order) at or below 0 at the root
            e_first = jnp.argmax(g_of(y_ev) <= jnp.where(has_event, g_of(y_ev).min(), -inf))
            g_new = gs[-1]
        else:
            has_event = jnp.asarray(False)
            e_first, t_ev, y_ev, g_new = 0, inf, y_new, c["g_prev"]
        done = accept & (t_new >= t_end)
        status = jnp.select(
            [over, stalled, under, nonfinite, history, has_event, done], [5, 6, 3, 4, 8, 2, 1], 0
        )
        f_next, jumps = f_new, 0
        if net is not None:
            # broadcasts, arrivals, a new actuator period (§11.2-11.4): f(t, y) jumps
            def reach(s):
                return net_breakpoint(ncfg, arrays, s, t_new, y_new, n, d)

            st, jumped = jax.lax.cond(
                accept & ~has_event, reach, lambda s: (s, jnp.asarray(False)), st
            )
            f_next = jax.lax.cond(jumped, lambda: F(t_new, y_new, st), lambda: f_new)
            jumps = jnp.where(jumped, 1, 0)
        slot = jnp.minimum(c["n_ends"], room - 1)
        value = jnp.where(accept, t_new, c["ends"][slot])
        trying = ~stop
        return dict(
            t=jnp.where(accept, t_new, t),
            y=jnp.where(accept, y_new, y),
            f=jnp.where(accept, f_next, f),
            ta=jnp.where(accept, t, c["ta"]),
            ha=jnp.where(accept, h, c["ha"]),
            ya=jnp.where(accept, y, c["ya"]),
            fa=jnp.where(accept, f, c["fa"]),
            fb=jnp.where(accept, f_new, c["fb"]),
            K=jnp.where(accept, K, c["K"]),
            h=jnp.where(accept, h_acc, jnp.where(trying, h_rej, c["h"])),
            rejected=jnp.where(accept, False, trying & ~ok),
            fresh=accept,
            nsteps=c["nsteps"] + jnp.where(accept | history, 1, 0),  # numba counts that one
            nrej=c["nrej"] + jnp.where(trying & ~ok, 1, 0),
            nfev=c["nfev"] + jnp.where(trying, 6 if adaptive else 4, 0) + jumps,
            status=status,
            event=jnp.where(has_event, e_first, c["event"]),
            t_event=jnp.where(has_event, t_ev, c["t_event"]),
            y_event=jnp.where(has_event, y_ev, c["y_event"]),
            g_prev=jnp.where(accept, g_new, c["g_prev"]),
            t_window=t_window,
            pace=jnp.where(stalled, pace, c["pace"]),
            floor=jnp.where(under, floor, c["floor"]),
            ends=jax.lax.dynamic_update_slice(c["ends"], value[None], (slot,)),
            n_ends=c["n_ends"] + jnp.where(accept, 1, 0),
            crowded=c["crowded"] | (accept & (c["n_ends"] >= room)),
            kfix=jnp.where(accept, kfix, c["kfix"]),
            net=st,
        )

    def interval(c, tk):
        """The steps up to the sample ``tk``, and the sample (valid or not)."""
        c = dict(c, ends=jnp.full((room,), inf), n_ends=jnp.zeros((), jnp.int64))
        c = jax.lax.while_loop(
            lambda c: (c["status"] == 0) & (c["t"] < tk),
            lambda c: _like(jax, trial(c), c),
            c,
        )
        # the driver's rule: samples up to the step's end, before an event strictly earlier
        valid = jnp.where(c["status"] == 2, tk < c["t_event"], tk <= c["t"])
        row = _dense(jnp, method, c["ta"], c["ha"], c["ya"], c["y"], c["fa"], c["fb"], c["K"], tk)
        row = jnp.where(tk == c["t"], c["y"], row)
        rec = ()
        if net is not None and ncfg.mode == 1:  # the delayed states at the sample
            rec = net_delayed(ncfg, arrays, c["net"], method, tk)
        return c, (row, valid, c["ends"], rec)

    c, (rows, valid, ends, rec) = jax.lax.scan(interval, carry, t_eval[1:])
    y = jnp.concatenate([y0[None], jnp.where(valid[:, None], rows, 0.0)])
    kept = ("status", "event", "t_event", "y_event", "t", "nfev", "nsteps", "floor")
    out = {k: c[k] for k in (*kept, "t_window", "pace", "crowded")}
    if net is not None and ncfg.mode == 2:
        out["sent"] = c["net"]["sent"]
    if net is not None and ncfg.mode == 1:  # before t0 + τ the initial state held still
        first = jnp.broadcast_to(y0, (1, ncfg.L, y0.shape[0]))
        out["rec_dly"] = jnp.concatenate([first, rec])
    return dict(out, y=y, n_out=1 + jnp.sum(valid), y_last=c["y"], nrejected=c["nrej"], ends=ends)


def replay(
    fun,
    t0,
    y0,
    steps,
    method: str,
    t_eval_idx,
    t_eval,
    checkpoint: bool = True,
    net=None,
    n: int = 0,
    d: int = 0,
):
    """The run on the given accepted steps, differentiable: ``lax.scan`` over the step
    ends ``steps`` ``(S,)`` (held fixed: the gradient is the one of the run on this mesh,
    not of the controller's choice of it), each step a ``jax.checkpoint``.

    Returns ``(ys, ends, dense)``: the states at the samples ``t_eval`` (each in its step
    ``t_eval_idx``), the states at the step ends ``(S, m)``, and per step
    ``(t0, h, y0, y1, f0, f1, K)`` for the continuous-time minima.

    ``net`` (with ``n`` and ``d``): as for :func:`solve`; the network's state is replayed
    along the steps (the ring pushed, the breakpoints' deliveries made, ``f`` evaluated
    afresh where it jumps), so the replayed run is the solved one.
    """
    import jax
    import jax.numpy as jnp

    from .jax_network import breakpoint as net_breakpoint
    from .jax_network import push as net_push

    step_fn = _dp_step if method == "dopri5" else _rk4_step
    starts = jnp.concatenate([jnp.asarray([t0]), steps[:-1]])
    F, ncfg, arrays, st0 = _networked(fun, net, y0, n, d)

    def step(carry, tt):
        y, f, st = carry
        ta, tb = tt
        h = tb - ta
        y1, f1, K = step_fn(jnp, lambda a, b: F(a, b, st), ta, y, f, h)
        f_next = f1
        if net is not None:
            # the padding's empty steps after the run's are not history
            st = net_push(ncfg, arrays, st, method, ta, h, y, y1, f, f1, K, h > 0)
            st, jumped = net_breakpoint(ncfg, arrays, st, tb, y1, n, d)
            f_next = jax.lax.cond(jumped, lambda: F(tb, y1, st), lambda: f1)
        return (y1, f_next, st), (y, y1, f, f1, K)

    body = jax.checkpoint(step) if checkpoint else step
    f0 = F(t0, y0, st0)
    _, (ya, yb, fa, fb, K) = jax.lax.scan(body, (y0, f0, st0), (starts, steps))
    idx = jnp.asarray(t_eval_idx)
    te = jnp.asarray(t_eval)

    def sample(k, tt):
        ta, tb = starts[k], steps[k]
        h = tb - ta
        val = _dense(jnp, method, ta, h, ya[k], yb[k], fa[k], fb[k], K[k], tt)
        return jnp.where(tt == tb, yb[k], val)

    ys = jax.vmap(sample)(idx, te)
    ys = jnp.where((te == t0)[:, None], y0[None], ys)
    return ys, yb, (starts, steps, ya, yb, fa, fb, K)
