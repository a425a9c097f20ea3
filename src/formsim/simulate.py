"""Run scenarios: build the closed loop, integrate it, and package the result."""

from __future__ import annotations

import time as _time
from collections.abc import Callable

import numpy as np

from .backends import BACKENDS, compile_count, select_backend
from .checks import describe, integer, real_array
from .dynamics import ClosedLoop
from .errors import FormsimError, FormsimTypeError
from .integrate import solve
from .integrate.driver import output_grid
from .integrate.extrema import ExtremaTracker
from .integrate.outcomes import Outcome
from .metrics import compute_metrics
from .protocols import CBFFilter, Saturated
from .results import BatchResult, EventInfo, Result
from .scenario import Scenario
from .scenario.budget import check_memory, check_work, output_samples, pair_block

__all__ = ["simulate", "simulate_batch"]

_TIME_OPTIONS = ("t_final", "dt", "method", "rtol", "atol", "max_steps")


def _check_scenario(scenario) -> None:
    if not isinstance(scenario, Scenario):
        raise FormsimTypeError(
            "scenario",
            f"expected a formsim.Scenario, got {type(scenario).__name__}; "
            "load one with formsim.load_scenario",
        )


def _check_backend(backend) -> None:
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise FormsimError(
            "backend", f"({describe(backend)}) must be one of {', '.join(map(repr, BACKENDS))}"
        )


def _time_options(scenario: Scenario, options: dict) -> Scenario:
    unknown = set(options) - set(_TIME_OPTIONS)
    if unknown:
        raise FormsimError(
            sorted(unknown)[0],
            f"unknown option; simulate() takes {', '.join(_TIME_OPTIONS)} (and backend, progress)",
        )
    return scenario.with_time(**options) if options else scenario


def simulate(
    scenario: Scenario,
    *,
    backend: str = "auto",
    progress: Callable[[float], None] | None = None,
    **options,
) -> Result:
    """Simulate one scenario.

    Parameters
    ----------
    scenario
        From :func:`formsim.load_scenario` or built directly.
    backend : {"auto", "numba", "numpy"}
        ``"numba"``: the compiled right-hand side and integrator loop; ``"numpy"``: the
        readable reference; ``"auto"`` (default): numba where it applies (the paper
        protocol without saturation, methods rk4 and dopri5), else numpy. Both give
        the same result to rounding (tested to 1e-10).
    progress
        Called with the simulated time after every accepted step (numpy backend); the
        compiled loop reports from its waiting thread, about 20 times a second after the
        first second, and at the end. Ctrl-C (KeyboardInterrupt) stops either backend
        within about one step.
    **options
        Overrides of the ``[time]`` table: ``t_final``, ``dt``, ``method``,
        ``rtol``, ``atol``, ``max_steps``.

    Returns
    -------
    Result
        ``t`` ``(T,)``; ``x``, ``v``, ``u`` ``(T, n, d)``; ``u_terms``;
        ``status`` in ``{"ok", "collision", "diverged"}``; ``message``; ``metrics``.
        After an event the arrays hold the samples strictly before it and
        ``result.event`` holds the event state. Nothing stored is NaN or inf: where the
        input or ``V`` overflows at a sample the run ends there as ``"diverged"``, and an
        adaptive run whose step size collapses ends as ``"diverged"`` within a bounded
        number of steps (:func:`formsim.integrate.solve`); the message names the agent,
        the obstacle or pair, and the time. A metric that overflows is ``None``.

    Raises
    ------
    FormsimError
        Also when the input or ``V`` is not finite at the initial state (the run cannot
        start).
    KeyboardInterrupt
        On Ctrl-C, from either backend.
    """
    _check_scenario(scenario)
    _check_backend(backend)
    if progress is not None and not callable(progress):
        raise FormsimTypeError(
            "progress", f"expected a callable progress(t) or None, got {describe(progress)}"
        )
    scenario = _time_options(scenario, options)
    engine = select_backend(scenario, backend)
    check_work(scenario, engine)
    tc = scenario.time
    loop = ClosedLoop(scenario)
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = loop.pack(scenario.positions, scenario.velocities)
    start = _time.perf_counter()
    compiled = None
    if engine == "numba":
        from .backends import dense as _compiled

        before = compile_count(_compiled._solve_one)
        sol = _compiled.solve_compiled(
            scenario,
            t_eval,
            y0,
            tc.method,
            tc.rtol,
            tc.atol,
            tc.dt,
            tc.max_steps,
            loop=loop,
            progress=progress,
        )
        after = compile_count(_compiled._solve_one)
        compiled = (
            "compiled" if after[1] > before[1] else "loaded" if after[0] > before[0] else None
        )
        if progress is not None:
            progress(float(sol.t[-1]))
    else:
        sol = solve(
            loop,
            t_eval,
            y0,
            tc.method,
            rtol=tc.rtol,
            atol=tc.atol,
            dt=tc.dt,
            events=loop.events(),
            max_steps=tc.max_steps,
            progress=progress,
            extrema=_tracker(scenario),
        )
    wall = _time.perf_counter() - start
    result = _package(scenario, loop, sol, wall, engine)
    # A first run compiles the kernels, a first call in a process loads them from numba's
    # cache: both count in the wall time, so say which happened ("compiled", "loaded", None).
    result.stats["compiled"] = compiled
    return result


def _tracker(scenario: Scenario) -> ExtremaTracker:
    """The continuous-time minima of the run's distances (:mod:`formsim.integrate.extrema`)."""
    obs = scenario.obstacles
    centers = np.array([o.center for o in obs], dtype=float).reshape(len(obs), scenario.dim)
    return ExtremaTracker(scenario.n, scenario.dim, centers, [o.radius for o in obs])


def _stored_inputs(protocol, x, v, t, filtered: bool):
    """``(u_terms, u_nominal, u, V)`` at the stored samples, in chunks of samples.

    Every term is evaluated per sample (leading axes broadcast), so a chunk's values are
    those of one call over all samples.
    """
    T, n, d = x.shape
    # The terms broadcast over all pairs: blocks of samples bound the (samples, n, n, d)
    # pair arrays (scenario.budget.PAIR_BLOCK_BYTES); one block is one call, as before.
    chunk = pair_block(n, d)
    if T <= chunk:
        u_terms = protocol.control_terms(x, v, t)
        u_nominal = sum(u_terms.values())
        u = protocol.control(x, v, t) if filtered else u_nominal
        return u_terms, u_nominal, u, protocol.lyapunov(x, v)
    u_terms, u_nominal, lyap = {}, np.empty_like(x), np.empty(T)
    u = np.empty_like(x) if filtered else u_nominal
    for lo in range(0, T, chunk):
        sl = slice(lo, lo + chunk)
        terms = protocol.control_terms(x[sl], v[sl], t[sl])
        for name, arr in terms.items():
            u_terms.setdefault(name, np.empty_like(x))[sl] = arr
        u_nominal[sl] = sum(terms.values())
        if filtered:
            u[sl] = protocol.control(x[sl], v[sl], t[sl])
        lyap[sl] = protocol.lyapunov(x[sl], v[sl])
    return u_terms, u_nominal, u, lyap


def _first_overflow(u_terms, u_nominal, u, lyap, v):
    """The first stored sample where a derived quantity is not finite, as ``(k, words,
    agents)``, or None. ``words`` names the quantity and the agents, for
    :attr:`Outcome.QUANTITY_OVERFLOW <formsim.integrate.outcomes.Outcome>`."""
    named = [(f"the {name} term of the input", arr) for name, arr in u_terms.items()]
    named += [("the input u", u_nominal), ("the applied input u", u)]
    if np.isfinite(lyap).all() and all(np.isfinite(arr).all() for _, arr in named):
        return None  # the usual case, at a tenth of the cost of the per-sample test
    bad = ~np.isfinite(lyap)
    for _, arr in named:
        bad |= ~np.isfinite(arr).all(axis=(1, 2))
    if not bad.any():
        return None
    k = int(np.argmax(bad))
    for words, arr in named:
        agents = [int(i) for i in np.flatnonzero(~np.isfinite(arr[k]).all(axis=1))]
        if agents:
            return k, f"{words} of agent(s) {agents}", tuple(agents)
    with np.errstate(over="ignore"):
        kinetic = 0.5 * (v[k] * v[k]).sum(axis=1)
    fast = [int(i) for i in np.flatnonzero(~np.isfinite(kinetic))]
    if fast:
        return k, f"V of eq. (17) (the kinetic energy of agent(s) {fast})", tuple(fast)
    return k, "V of eq. (17) (its potential energy)", ()


def _package(scenario: Scenario, loop: ClosedLoop, sol, wall: float, engine: str) -> Result:
    """Turn a :class:`~formsim.integrate.Solution` into a :class:`Result` with metrics.

    Nothing non-finite is stored: where ``u``, a term of it or ``V`` (eq. 17) overflows
    at a stored sample ``k >= 1``, the run ends there as ``"diverged"`` (samples before
    ``k``, the message naming the quantity, the agents and the time); at the first
    sample, the run cannot start and a :class:`FormsimError` says why. A metric that
    overflows is ``None`` and the message says so.
    """
    tc = scenario.time
    x, v = loop.unpack(sol.y)
    t = sol.t
    protocol = loop.protocol
    cbf = isinstance(protocol, CBFFilter)
    if cbf:  # before diagnose() below evaluates the filter once more
        during = protocol.infeasible
        protocol.infeasible = 0
    event, status, message = None, "ok", "reached t_final"
    # The continuous-time minima cover the run up to its last step or its event; a run cut
    # short at a sample (below) or a failed one keeps the minima over its samples.
    extrema = sol.extrema if sol.status != "failed" else None
    merged = loop.first_coincidence(x) if loop.can_merge else None
    if merged is not None:
        # Agents that coincide at a stored sample the events' probes did not see (dense
        # output between them): the same collision at distance 0, at that sample.
        k, i, j = merged
        event = EventInfo("agents", float(t[k]), (i, j), None, x[k].copy(), v[k].copy())
        status, message = "collision", loop.coincidence_message(float(t[k]), i, j)
        x, v, t = x[:k], v[:k], t[:k]
        extrema = None
    elif sol.status == "event":
        rec = sol.event
        xe, ve = loop.unpack(rec.y)
        if rec.name == "obstacle":
            i, k = loop.obstacle_contact(rec.y)
            event = EventInfo("obstacle", rec.t, (i,), k, xe, ve)
        else:
            i, j = loop.agent_contact(rec.y)
            event = EventInfo("agents", rec.t, (i, j), None, xe, ve)
        status, message = "collision", rec.message
    elif sol.status == "failed":
        t_last = float(sol.t[-1])
        if sol.failure is not None:  # the step size collapsed (or max_steps): at that state
            agents, why = loop.stiffest(*sol.failure)
        else:
            agents, why = loop.diagnose(t_last, sol.y[-1])
        # The last stored sample is the last finite state on the output grid.
        event = EventInfo("nonfinite", t_last, agents, None, x[-1].copy(), v[-1].copy())
        status = "diverged"
        message = f"diverged after t={t_last:.6f} s: {sol.message}; {why}"
    filtered = cbf or isinstance(protocol, Saturated)
    if cbf:  # count the samples' infeasible filter calls only
        protocol.infeasible = 0
    with np.errstate(all="ignore"):
        u_terms, u_nominal, u, lyap = _stored_inputs(protocol, x, v, t, filtered)
    overflow = _first_overflow(u_terms, u_nominal, u, lyap, v)
    if overflow is not None:
        k, words, agents = overflow
        if k == 0:
            raise FormsimError(
                "agents",
                f"the run cannot start: {words} is not finite (overflow) at the initial "
                f"state, t={float(t[0]):g} s; lower the gains or the initial speeds",
            )
        t_bad = float(t[k])
        x, v, t, lyap = x[:k], v[:k], t[:k], lyap[:k]
        u, u_nominal = u[:k], u_nominal[:k]
        u_terms = {name: arr[:k] for name, arr in u_terms.items()}
        t_last = float(t[-1])
        event = EventInfo("nonfinite", t_last, agents, None, x[-1].copy(), v[-1].copy())
        status = "diverged"
        why = Outcome.QUANTITY_OVERFLOW.message(reason=words, t=t_bad)
        message = f"diverged after t={t_last:.6f} s: {why}"
        extrema = None
        if cbf:  # count the kept samples only
            protocol.infeasible = 0
            protocol.control(x, v, t)
    if sol.scan_capped:
        message += (
            f" (the event scan ran out of its budget in {sol.scan_capped} steps: a contact "
            "between their probes may have been missed)"
        )
    overflowed: list[str] = []
    metrics = compute_metrics(
        scenario, t, x, v, u, lyap, status, event, overflowed=overflowed, extrema=extrema
    )
    if overflowed:
        message += f" ({', '.join(overflowed)} overflowed: reported as null)"
    if cbf:
        metrics["cbf_infeasible_evaluations"] = int(during)
        metrics["cbf_infeasible_samples"] = int(protocol.infeasible)
    stats = {
        "method": tc.method,
        "backend": engine,
        "nfev": sol.nfev,
        "nsteps": sol.nsteps,
        "nrejected": sol.nrejected,
        "event_scan_capped": sol.scan_capped,
        "wall_time": wall,
    }
    return Result(
        scenario, t, x, v, u, u_terms, lyap, status, message, metrics, event, stats, u_nominal
    )


def simulate_batch(
    scenario: Scenario,
    x0,
    v0,
    *,
    store: str = "final",
    every: int = 1,
    backend: str = "auto",
    block: int = 256,
    **options,
) -> BatchResult:
    """Simulate one scenario from ``B`` initial states.

    Parameters
    ----------
    scenario
    x0, v0 : array_like, shape (B, n, d)
        Initial positions and velocities.
    store : {"final", "trajectory"}
        Keep only final states and metrics (default), or full results too.
    every : int
        With ``store="trajectory"``, keep every ``every``-th sample.
    backend : {"auto", "numba", "numpy"}
        As for :func:`simulate`; with numba the runs share the cores (threads over runs).
    block : int
        Runs integrated together before their metrics are computed (bounds memory).
    **options
        As for :func:`simulate`.

    Returns
    -------
    BatchResult
        Equal, run by run, to looped :func:`simulate` calls.
    """
    _check_scenario(scenario)
    _check_backend(backend)
    x0 = real_array("x0", x0, ndim=3)
    v0 = real_array("v0", v0, ndim=3)
    shape = (scenario.n, scenario.dim)
    if x0.shape[1:] != shape or v0.shape != x0.shape:
        raise FormsimError(
            "x0",
            f"x0 and v0 must both have shape (B, {shape[0]}, {shape[1]}); "
            f"got {x0.shape} and {v0.shape}",
        )
    if x0.shape[0] == 0:
        raise FormsimError("x0", "the batch is empty (B = 0); give at least one initial state")
    if not isinstance(store, str) or store not in ("final", "trajectory"):
        raise FormsimError("store", f"({describe(store)}) must be 'final' or 'trajectory'")
    every = integer("every", every, minimum=1)
    block = integer("block", block, minimum=1)
    scenario = _time_options(scenario, options)
    engine = select_backend(scenario, backend)
    check_work(scenario, engine)
    if engine == "numba":
        # The compiled batch keeps the full trajectories of `block` runs at once.
        tc = scenario.time
        samples = output_samples(tc.t_final, tc.dt)
        check_memory(
            scenario.n,
            scenario.dim,
            samples,
            len(scenario.obstacles),
            tc.method,
            extra=16.0 * min(block, x0.shape[0]) * samples * scenario.n * scenario.dim,
            extra_key="block",
        )
    runs = [scenario.with_state(x0[b], v0[b]) for b in range(x0.shape[0])]
    if engine == "numpy":
        results = (simulate(sc, backend="numpy") for sc in runs)
    else:
        results = _batch_compiled(scenario, runs, x0, v0, block)
    return _collect(results, store, every)


def _batch_compiled(scenario: Scenario, runs: list, x0, v0, block: int):
    """The batch on numba threads (``prange`` over runs), packaged run by run.

    Each run keeps its own step-size control, so a run's result does not depend on
    the batch it is in; full trajectories are needed for the metrics, so the batch
    goes in blocks of ``block`` runs to bound memory. Yields one Result at a time.
    """
    from .backends.dense import solve_batch_compiled

    tc = scenario.time
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = np.concatenate([x0.reshape(len(runs), -1), v0.reshape(len(runs), -1)], axis=1)
    for lo in range(0, len(runs), block):
        start = _time.perf_counter()
        bs = solve_batch_compiled(
            scenario,
            t_eval,
            y0[lo : lo + block],
            tc.method,
            tc.rtol,
            tc.atol,
            tc.dt,
            tc.max_steps,
            keep_every=1,
        )
        wall = (_time.perf_counter() - start) / bs.y_final.shape[0]
        for k in range(bs.y_final.shape[0]):
            loop = ClosedLoop(runs[lo + k])
            nonfinite = bs.last_nonfinite(k)
            if nonfinite is not None:
                loop.last_nonfinite = nonfinite
            yield _package(runs[lo + k], loop, bs.solution(k), wall, "numba")


def _collect(results, store: str, every: int) -> BatchResult:
    """Reduce an iterable of Results to final states and metrics, one run at a time.

    Only the summaries (and, with ``store="trajectory"``, the subsampled Results) are
    kept, so memory grows with the number of runs, not with their trajectories.
    """
    xs, vs, statuses, messages, metric_list, kept = [], [], [], [], [], []
    for r in results:
        xs.append(r.event.x if r.event is not None else r.x[-1].copy())
        vs.append(r.event.v if r.event is not None else r.v[-1].copy())
        statuses.append(r.status)
        messages.append(r.message)
        metric_list.append(r.metrics)
        if store == "trajectory":
            kept.append(_subsample(r, every))
    first = metric_list[0]
    metrics: dict = {}
    for key in first:
        if key == "claims":
            metrics["claims"] = {
                c: {
                    "holds": np.array([m["claims"][c]["holds"] for m in metric_list]),
                    "value": np.array(
                        [
                            np.nan if m["claims"][c]["value"] is None else m["claims"][c]["value"]
                            for m in metric_list
                        ]
                    ),
                }
                for c in first["claims"]
            }
        else:
            metrics[key] = np.array(
                [np.nan if m[key] is None else m[key] for m in metric_list], dtype=float
            )
    return BatchResult(
        np.array(xs),
        np.array(vs),
        metrics["t_final"].copy(),
        np.array(statuses),
        tuple(messages),
        metrics,
        tuple(kept) if store == "trajectory" else None,
    )


def _subsample(r: Result, every: int) -> Result:
    if every == 1:
        return r
    from dataclasses import replace

    sl = slice(None, None, every)
    return replace(
        r,
        t=r.t[sl],
        x=r.x[sl],
        v=r.v[sl],
        u=r.u[sl],
        u_nominal=r.u_nominal[sl],
        u_terms={k: a[sl] for k, a in r.u_terms.items()},
        lyapunov=r.lyapunov[sl],
    )
