"""One integration driver for every stepper: output sampling, events and failures."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .events import Event, EventRecord
from .extrema import Extrema, ExtremaTracker, position_coeffs
from .outcomes import CHORD_NOTE, Outcome
from .rk import RK4, DormandPrince, StepFailed, fixed_step_count, step_floor

__all__ = [
    "METHODS",
    "EVENT_PROBES",
    "SCAN_BUDGET",
    "STALL_WINDOW",
    "Solution",
    "solve",
    "output_grid",
]

METHODS = {"rk4": RK4, "dopri5": DormandPrince}

#: Interior points (fractions of the step) of each accepted step where event functions are
#: also checked, so that an excursion that starts and ends within one step is not missed.
EVENT_PROBES = (0.25, 0.5, 0.75)

# Midpoints the rate-bound scan may check per event and step (over the step's four
# probe intervals). A state that grazes a threshold (g held just above 0, as a CBF that
# holds a pair exactly on the collision distance does) needs ~ rate * h / g of them,
# without bound; past the budget the scan gives up on that step (the probes and the
# midpoints already checked still catch a crossing) and the step is counted in
# ``Solution.scan_capped``.
SCAN_BUDGET = 64

#: Accepted steps per window of the stall check of adaptive runs. At the end of every
#: window the pace ``(t - t_window_start) / STALL_WINDOW`` is projected: if the steps
#: that ``max_steps`` leaves could not reach the end at that pace, the run ends now
#: (:attr:`Outcome.STEP_STALLED <formsim.integrate.outcomes.Outcome.STEP_STALLED>`)
#: instead of grinding on to ``max_steps``. Usual runs take a few thousand steps in all;
#: a window of 10,000 steps costs the numpy driver about 10 s, the compiled loop well
#: under one.
STALL_WINDOW = 10_000


@dataclass(frozen=True)
class Solution:
    """What :func:`solve` returns.

    Attributes
    ----------
    t : ndarray, shape (T,)
        Output times: the requested grid up to the end (or up to an event).
    y : ndarray, shape (T, m)
        States at ``t``; always finite.
    status : {"ok", "event", "failed"}
    message : str
    event : EventRecord or None
    nfev, nsteps, nrejected : int
    scan_capped : int
        Steps (counted once per event) whose rate-bound scan ran out of its
        ``SCAN_BUDGET`` midpoints: between its probes such a step was not proven
        free of a crossing. 0 when every step was proven.
    failure : (float, ndarray of shape (m,)) or None
        ``(t, y)`` where the integration gave up on a finite state (step-size collapse:
        ``STEP_UNDERFLOW`` or ``STEP_STALLED``; ``MAX_STEPS``; a scipy solver that raised),
        for the diagnosis (:meth:`formsim.dynamics.ClosedLoop.stiffest`); None otherwise.
    extrema : Extrema or None
        With ``solve(..., extrema=tracker)``: the minima of the pair distances and
        obstacle clearances over continuous time, from every accepted step's dense
        output up to the last accepted step or the event (:mod:`formsim.integrate.extrema`).
    """

    t: np.ndarray
    y: np.ndarray
    status: str
    message: str
    event: EventRecord | None
    nfev: int
    nsteps: int
    nrejected: int
    scan_capped: int = 0
    failure: tuple[float, np.ndarray] | None = None
    extrema: Extrema | None = None


def output_grid(t_final: float, dt: float) -> np.ndarray:
    """``0, dt, 2 dt, ...`` up to ``t_final``, with ``t_final`` itself always last.

    The points are the fixed-step ends of :func:`~formsim.integrate.rk.fixed_step_end` from 0.
    """
    t = dt * np.arange(fixed_step_count(t_final, dt) + 1)
    t[-1] = t_final
    return t


def _make_stepper(method, fun, t0, y0, t_bound, rtol, atol, dt, max_step, adaptive):
    if method.startswith("scipy:"):
        import scipy.integrate

        name = method.split(":", 1)[1]
        cls = getattr(scipy.integrate, name, None)
        if not (isinstance(cls, type) and issubclass(cls, scipy.integrate.OdeSolver)):
            raise ValueError(
                f"unknown scipy method {name!r}; use RK45, RK23, DOP853, Radau, BDF or LSODA"
            )
        return cls(fun, t0, y0, t_bound, rtol=rtol, atol=atol, max_step=max_step)
    cls = METHODS.get(method)
    if cls is None:
        raise ValueError(
            f"unknown method {method!r}; use one of {sorted(METHODS)} or 'scipy:<name>'"
        )
    return cls(
        fun, t0, y0, t_bound, rtol=rtol, atol=atol, dt=dt, max_step=max_step, adaptive=adaptive
    )


def solve(
    fun: Callable,
    t_eval: np.ndarray,
    y0: np.ndarray,
    method: str = "dopri5",
    *,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    dt: float | None = None,
    adaptive: bool | None = None,
    events: Sequence[Event] = (),
    max_steps: int = 10_000_000,
    max_step: float = np.inf,
    progress: Callable[[float], None] | None = None,
    extrema: ExtremaTracker | None = None,
) -> Solution:
    """Integrate ``dy/dt = fun(t, y)`` from ``t_eval[0]`` and sample it on ``t_eval``.

    Parameters
    ----------
    fun
        Right-hand side, ``(t, y) -> dy/dt`` with ``y`` of shape ``(m,)``.
    t_eval
        Increasing output times, shape ``(T,)``; the run spans ``t_eval[0]..t_eval[-1]``.
    y0
        Initial state, shape ``(m,)``.
    method
        ``"rk4"`` (fixed step ``dt``), ``"dopri5"`` (adaptive unless ``adaptive=False``),
        or ``"scipy:<OdeSolver>"``, e.g. ``"scipy:DOP853"``.
    rtol, atol
        Error tolerances of adaptive methods.
    dt
        Step of fixed-step methods. Adaptive ones ignore it: their first step is the
        estimate of Hairer, Nørsett & Wanner (scipy's ``select_initial_step``), so their
        steps do not depend on the output interval.
    events
        Terminal events; the first crossing is located by Brent's method on the
        step's dense output and ends the run. Each accepted step checks ``g`` at
        ``t0 + (0.25, 0.5, 0.75, 1) h``; an event with a ``rate`` bound also has the
        gaps between those probes proven crossing-free by bisection, with at most
        ``SCAN_BUDGET`` midpoints per event and step (see ``Solution.scan_capped``).
    max_steps
        Give up (status ``"failed"``) after this many accepted steps; an adaptive run
        also gives up early when its step size collapses: a trial step below
        :func:`~formsim.integrate.rk.step_floor`, or a window of ``STALL_WINDOW``
        accepted steps whose pace cannot reach the end within ``max_steps``.
    progress
        Called with the current time after every accepted step.
    extrema
        An :class:`~formsim.integrate.extrema.ExtremaTracker`: every accepted step's
        dense output (up to the event, in the step with one) goes to it, and
        ``Solution.extrema`` holds its result. The step sequence does not depend on it.

    Returns
    -------
    Solution
        Samples on ``t_eval`` up to the end or strictly before the event time.
        A step that produces a non-finite state ends the run with status
        ``"failed"``; no non-finite value is ever stored.
    """
    # Near the float range the right-hand side and the event functions overflow: that is
    # a run's outcome (a failed or collapsed step, worded below), not a warning.
    with np.errstate(all="ignore"):
        return _solve(
            fun, t_eval, y0, method, rtol, atol, dt, adaptive, events, max_steps, max_step,
            progress, extrema,
        )  # fmt: skip


def _solve(
    fun, t_eval, y0, method, rtol, atol, dt, adaptive, events, max_steps, max_step, progress,
    tracker,
):  # fmt: skip
    """The body of :func:`solve`."""
    t_eval = np.asarray(t_eval, dtype=float)
    y0 = np.asarray(y0, dtype=float)
    t0, t_end = float(t_eval[0]), float(t_eval[-1])
    out_y = np.empty((t_eval.size, y0.size))
    out_y[0] = y0
    n_out = 1
    g_prev = [ev.g(t0, y0) for ev in events]
    status, message, record = Outcome.OK.status, Outcome.OK.message(), None
    if tracker is not None:
        tracker.start(t0, y0)
    with np.errstate(all="ignore"):
        f0 = np.asarray(fun(t0, y0), dtype=float)
    if not np.isfinite(f0).all():
        outcome = Outcome.INITIAL_NONFINITE
        return Solution(
            t_eval[:1].copy(),
            out_y[:1].copy(),
            outcome.status,
            outcome.message(t=t0),
            None,
            1,
            0,
            0,
            extrema=tracker.result() if tracker is not None else None,
        )
    stepper = _make_stepper(method, fun, t0, y0, t_end, rtol, atol, dt, max_step, adaptive)
    scipy_stepper = method.startswith("scipy:")
    is_adaptive = getattr(stepper, "adaptive", True)  # scipy's solvers all are
    nsteps = scan_capped = 0
    t_window = t0
    failure = None
    while stepper.t < t_end:
        if nsteps >= max_steps:
            outcome = Outcome.MAX_STEPS
            status, message = outcome.status, outcome.message(max_steps=max_steps, t=stepper.t)
            failure = (stepper.t, stepper.y.copy())
            break
        if is_adaptive and nsteps and nsteps % STALL_WINDOW == 0:
            pace = (stepper.t - t_window) / STALL_WINDOW
            if t_end - stepper.t > pace * (max_steps - nsteps):
                outcome = Outcome.STEP_STALLED
                status = outcome.status
                message = outcome.message(
                    t0=t_window, t1=stepper.t, min_step=pace, max_steps=max_steps
                )
                failure = (stepper.t, stepper.y.copy())
                break
            t_window = stepper.t
        t_before, y_before = stepper.t, np.array(stepper.y, copy=True)
        try:
            with np.errstate(all="ignore"):
                msg = stepper.step()
        except StepFailed as exc:
            status, message = "failed", str(exc)  # worded by the stepper, from Outcome
            if exc.states and events:
                # A state the failed step passed through may show a contact: it wins.
                record = _event_on_chord(events, t_before, stepper.y, exc.states)
                if record is not None:
                    status, message = "event", record.message
            elif exc.collapse:  # at the finite state (t, y) the step began from
                failure = (stepper.t, np.array(stepper.y, copy=True))
            break
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            # A scipy solver's own arithmetic gave up (Radau's LU of a non-finite
            # Jacobian raises ValueError): the run ends as failed, with scipy's words.
            if not scipy_stepper:
                raise
            outcome = Outcome.SCIPY_FAILED
            reason = f"{type(exc).__name__}: {exc}"
            status, message = outcome.status, outcome.message(t=t_before, reason=reason)
            failure = (t_before, np.array(stepper.y, copy=True))
            break
        nsteps += 1
        if msg is not None or getattr(stepper, "status", "running") == "failed":
            outcome = Outcome.SCIPY_FAILED
            status, message = outcome.status, outcome.message(t=t_before, reason=msg)
            break
        if scipy_stepper and stepper.t < t_end:
            # scipy's solvers stop only below 10 spacing(t): apply rk's floor (which the
            # formsim steppers check before every trial step) to the step scipy took.
            floor = step_floor(t_before, t_end)
            if stepper.t - t_before < floor:
                outcome = Outcome.STEP_UNDERFLOW
                status, message = outcome.status, outcome.message(min_step=floor, t=t_before)
                failure = (stepper.t, np.array(stepper.y, copy=True))
                break
        if not np.isfinite(stepper.y).all():
            outcome = Outcome.STEP_NONFINITE
            status, message = outcome.status, outcome.message(t=t_before)
            break
        want = events or n_out < t_eval.size or tracker is not None
        dense = stepper.dense_output() if want else None
        t_stop, y_stop = stepper.t, stepper.y
        for k, ev in enumerate(events):
            hit, capped = _locate(ev, dense, t_before, stepper.t, stepper.y, g_prev[k])
            scan_capped += capped
            if hit is not None and (record is None or hit[0] < record.t):
                record = EventRecord(ev.name, hit[0], hit[1], ev.describe(hit[0], hit[1]))
        if record is not None:
            t_stop, y_stop = record.t, record.y
            status, message = "event", record.message
        if tracker is not None:  # the step up to its end, or up to the event
            npos = tracker.n * tracker.d
            A = position_coeffs(dense, t_before, t_stop, npos)
            tracker.step(t_before, t_stop, y_before, y_stop, A)
        # Grid points in (t_before, t_stop]; before an event, only those strictly earlier.
        while n_out < t_eval.size and (
            t_eval[n_out] < t_stop or (record is None and t_eval[n_out] == t_stop)
        ):
            tk = t_eval[n_out]
            out_y[n_out] = y_stop if tk == stepper.t else dense(tk)
            n_out += 1
        if record is not None:
            break
        g_prev = [ev.g(stepper.t, stepper.y) for ev in events]
        if progress is not None:
            progress(stepper.t)
    if status == "ok" and n_out < t_eval.size:  # pragma: no cover - defensive
        status, message = Outcome.ENDED_EARLY.status, Outcome.ENDED_EARLY.message()
    ys = out_y[:n_out]
    bad = ~np.isfinite(ys).all(axis=1)
    if bad.any():  # dense output overshoot can only come from a broken stepper
        n_out = int(np.argmax(bad))
        ys = out_y[:n_out]
        status = Outcome.SAMPLE_NONFINITE.status
        message = message or Outcome.SAMPLE_NONFINITE.message()
    return Solution(
        t_eval[:n_out].copy(),
        ys.copy(),
        status,
        message,
        record,
        int(stepper.nfev),
        nsteps,
        int(getattr(stepper, "nrejected", 0)),
        scan_capped,
        failure if status == "failed" else None,
        tracker.result() if tracker is not None else None,
    )


def _locate(ev: Event, dense, t0: float, t1: float, y1: np.ndarray, g0: float):
    """First crossing of ``ev.g`` in ``(t0, t1]``, as ``((t, y) or None, capped)``.

    ``capped``: the scan ran out of its budget, so part of the step is unproven. A step
    the event's ``screen`` proves free is not probed (nor counted as capped).
    """
    g1 = ev.g(t1, y1)
    if ev.screen is not None and g1 > 0.0 and ev.screen(dense, t0, t1, y1, g1):
        return None, False  # proven free: the probes and the scan could find nothing
    h = t1 - t0
    probes = [t0 + th * h for th in EVENT_PROBES]
    values = [ev.g(t, dense(t)) for t in probes] + [g1]
    times = probes + [t1]
    budget = [SCAN_BUDGET, False]  # midpoints left, budget ran out
    ta, ga = t0, g0
    for tb, gb in zip(times, values, strict=True):
        bracket = (ta, ga, tb, gb) if gb <= 0.0 else _scan(ev, dense, ta, ga, tb, gb, 0, budget)
        if bracket is not None:
            return _refine(ev, dense, *bracket, t1, y1), budget[1]
        ta, ga = tb, gb
    return None, budget[1]


def _scan(ev: Event, dense, ta, ga, tb, gb, depth, budget):
    """Prove ``g > 0`` on ``[ta, tb]`` from its rate bound, or bisect to a crossing.

    Depth first, left half first; each midpoint checked takes one from ``budget[0]``,
    and a midpoint wanted once it is spent sets ``budget[1]`` (nothing more is checked).
    """
    if ev.rate is None or depth > 40 or tb - ta <= 1e-12 * max(1.0, abs(tb)):
        return None
    if budget[0] <= 0:
        budget[1] = True
        return None
    budget[0] -= 1
    tm = 0.5 * (ta + tb)
    ym = dense(tm)
    # 1.5: margin for the speed changing between the three points it is sampled at.
    speed = 1.5 * max(ev.rate(ta, dense(ta)), ev.rate(tm, ym), ev.rate(tb, dense(tb)))
    if ga + gb > speed * (tb - ta):
        return None
    gm = ev.g(tm, ym)
    if gm <= 0.0:
        return ta, ga, tm, gm
    return _scan(ev, dense, ta, ga, tm, gm, depth + 1, budget) or _scan(
        ev, dense, tm, gm, tb, gb, depth + 1, budget
    )


def _refine(ev: Event, dense, ta, ga, tb, gb, t1, y1):
    if gb == 0.0 and tb == t1:
        return tb, y1
    if not ga > 0:
        return ta, dense(ta)

    def g_of(t):
        return ev.g(t, dense(t))

    root = brentq(g_of, ta, tb, xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=200)
    return root, dense(root)


def _event_on_chord(events, t0, y0, states):
    """The first event among the states of a failed step, located on its chord from y0."""
    for t1, y1 in states:
        if not t1 > t0:
            continue
        best = None
        for ev in events:
            if ev.g(t1, y1) > 0:
                continue

            def dense(t, _t0=t0, _y0=y0, _dt=t1 - t0, _dy=y1 - y0):
                return _y0 + (t - _t0) / _dt * _dy

            hit = _refine(ev, dense, t0, ev.g(t0, y0), t1, ev.g(t1, y1), t1, y1)
            if best is None or hit[0] < best.t:
                msg = ev.describe(hit[0], hit[1]) + CHORD_NOTE
                best = EventRecord(ev.name, hit[0], hit[1], msg)
        if best is not None:
            return best
    return None
