"""Run scenarios: build the closed loop, integrate it, and package the result."""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np

from .backends import BACKENDS, compile_count, compiled_supported, select_backend
from .backends.notice import compile_notice
from .checks import describe, integer, real_array
from .dynamics import ClosedLoop
from .errors import FormsimError, FormsimTypeError
from .integrate import solve
from .integrate.driver import output_grid
from .integrate.extrema import ExtremaTracker
from .integrate.outcomes import Outcome
from .metrics import Series, metrics_from_series, series_numpy
from .model.network import SNAP, check_network_work, network_active, network_plan
from .model.world import GraphLog, graph_changes, proximity_adjacency, world_active
from .outcome import centroid_speed
from .protocols import CBFFilter, Saturated
from .results import BatchResult, EventInfo, Result
from .scenario import Scenario
from .scenario.budget import check_memory, check_work, output_samples

__all__ = ["simulate", "simulate_batch"]

#: Metrics whose value is a list of a run's own length: a batch keeps them as a tuple of
#: lists, one per run, not as an array.
RAGGED_METRICS = ("trapped_intervals",)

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
    backend : {"auto", "numba", "numpy", "sparse", "jax"}
        ``"numba"``: the compiled right-hand side and integrator loop; ``"numpy"``: the
        readable reference; ``"auto"`` (default): numba where it applies (the paper
        protocol, with or without saturation, with a named kernel or a user kernel numba
        compiles, methods rk4 and dopri5; :func:`formsim.backends.compiled_supported`),
        else numpy, the reason in ``stats["fallback"]``. Both give the same result to
        rounding (tested to 1e-10). A scenario stored sparsely (``scenario.sparse``: more
        than 1000 agents on a ``graph.knn`` graph, pairs ``"graph"``) runs on
        ``"sparse"`` (:mod:`formsim.backends.sparse_run`), the one engine that reads it;
        ``result.stats["backend"]`` says which ran. ``"jax"``: the differentiable engine
        (:mod:`formsim.backends.jax_engine`, the optional extra ``formsim[jax]``): the
        paper protocol and its rivals, rk4 and dopri5 with their events, still balls and
        fixed graphs, with or without a network (§11.1-11.4), equal to numba step for
        step (docs/jax.md); it refuses the rest in one line.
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
    with compile_notice():  # one line if this first run compiles the numba kernels
        return _simulate(scenario, backend, progress)


def _simulate(scenario: Scenario, backend: str, progress) -> Result:
    """:func:`simulate` after its checks."""
    engine = select_backend(scenario, backend)
    if engine == "sparse":  # a scenario stored sparsely: formsim.backends.sparse_run
        from .backends.sparse_run import simulate_sparse_scenario

        return simulate_sparse_scenario(scenario, progress)
    if engine == "jax":
        return _simulate_jax(scenario)
    check_work(scenario, engine)
    tc = scenario.time
    loop = ClosedLoop(scenario)
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = loop.pack(scenario.positions, scenario.velocities)
    network = _network_state(scenario, engine, backend, t_eval, y0)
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
            network=None if network is None else network[1],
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
    result = _package(scenario, loop, sol, wall, engine, network)
    # A first run compiles the kernels, a first call in a process loads them from numba's
    # cache: both count in the wall time, so say which happened ("compiled", "loaded", None).
    result.stats["compiled"] = compiled
    # Why "auto" ran the numpy reference (None when it ran compiled or numpy was asked for).
    result.stats["fallback"] = compiled_supported(scenario) if backend == "auto" else None
    return result


def _simulate_jax(scenario: Scenario) -> Result:
    """The run on the JAX engine (:mod:`formsim.backends.jax_engine`: formsim's rk4 and
    dopri5 with their events, under ``lax.while_loop``), packaged as every run is (the
    series and metrics in numpy, the minima over continuous time from its steps)."""
    from .backends import jax_engine

    run = jax_engine.prepare(scenario)
    start = _time.perf_counter()
    out = jax_engine.solve_run(run)
    loop = ClosedLoop(scenario)
    sol = jax_engine.to_solution(run, scenario, out, loop)
    wall = _time.perf_counter() - start
    result = _package(scenario, loop, sol, wall, "jax", jax_engine.network_state(run, out))
    result.stats["compiled"] = None
    result.stats["fallback"] = None
    return result


def _network_state(scenario: Scenario, engine: str, backend: str, t_eval, y0):
    """``(plan, state)``: the run's :class:`~formsim.model.network.NetworkPlan` and
    :class:`~formsim.backends.network.NetState` (docs/equations.md §11), or None without a
    network or world feature; its draws come from ``[network] seed``. The changing world
    (§11.5-11.7) rides on the same state: graph switch times and obstacle waypoints join
    the plan's breakpoints, and the state carries the schedule and the proximity graph.

    Raises
    ------
    FormsimError
        When the run would not be compiled: only the compiled engine models the network
        and the changing world; and for a changing graph together with a network.
    """
    net, world = network_active(scenario), world_active(scenario)
    if not (net or world):
        return None
    if engine != "numba":
        why = "" if backend != "auto" else f" ({compiled_supported(scenario)})"
        what = (
            "[network] delays, sampled links or actuator noise"
            if net
            else "a changing world (graph switches, a proximity graph, moving or shaped obstacles)"
        )
        raise FormsimError(
            "backend",
            f"a scenario with {what} runs on the compiled engine only, and this one would "
            f"run on {engine}{why}; use backend='numba' (or 'auto') with a compiled protocol",
        )
    from .backends.network import net_state

    changes = graph_changes(scenario)
    prox = scenario.world.proximity
    if net and (changes or prox is not None):
        key = "graph.kind" if prox is not None else "graph.switch"
        raise FormsimError(
            key,
            "a changing graph with [network] delays or sampled links is not supported yet; "
            "remove one of the two",
        )
    plan = network_plan(scenario)
    if world:
        plan, changes = _world_breakpoints(plan, scenario, changes)
    check_network_work(plan, scenario, t_eval.size)
    n, d = scenario.n, scenario.dim
    tc = scenario.time
    state = net_state(
        plan,
        float(t_eval[0]),
        y0,
        n,
        d,
        int(tc.max_steps),
        t_eval.size,
        switches=changes,
        proximity=prox,
    )
    return plan, state


def _world_breakpoints(plan, scenario: Scenario, changes):
    """The plan with the graph switch times and the obstacles' waypoint times among its
    breakpoints (§11.5, §11.7), times closer than the plan's snap tolerance merged (the
    switches then happen at the merged time); the switches with their snapped times."""
    t_final = float(scenario.time.t_final)
    times = [t for t, _ in changes]
    for o in scenario.obstacles:
        if o.moving:
            times += [float(tk) for tk in o.knots()[0]]
    if not times:
        return plan, changes
    tol = SNAP * max(1.0, t_final)
    bp = np.unique(np.concatenate([plan.breakpoints, np.asarray(times, dtype=float)]))
    bp = bp[(bp > 0) & (bp <= t_final)]
    if bp.size:
        bp = bp[np.concatenate([[True], np.diff(bp) > tol])]
    snapped = []
    for t, a in changes:
        k = int(np.searchsorted(bp, t + tol, side="right")) - 1
        snapped.append((float(bp[k]) if k >= 0 and t - bp[k] <= tol else float(t), a))
    return plan._replace(breakpoints=np.ascontiguousarray(bp)), snapped


def graph_log(scenario: Scenario, q, t_end: float) -> GraphLog | None:
    """What the run's graph did (:class:`~formsim.model.world.GraphLog`), from the
    engine's log of changes in ``q``, up to ``t_end``; None for a fixed graph."""
    if q is None or (q.sw_t.size == 0 and q.px.size == 0):
        return None
    prox = scenario.world.proximity
    if prox is not None:
        a = proximity_adjacency(scenario.positions, prox)
    else:
        a = np.array(scenario.graph.adjacency, dtype=float)
    from .backends.world import P_LOG

    count = int(q.ptr[P_LOG])
    lt, le = q.log_t[:count], q.log_e[:count]
    times, mats, events = [0.0], [a.copy()], []
    for e in range(count):
        t = float(lt[e])
        if t > t_end:
            break
        i, j, on = (int(v) for v in le[e])
        if i < 0:
            a = np.array(q.sw_adj[j], dtype=float)
        else:
            a = a.copy()
            a[i, j] = a[j, i] = float(prox.weight) if on else 0.0
            events.append((t, i, j, on))
        if t == times[-1]:
            mats[-1] = a
        else:
            times.append(t)
            mats.append(a)
    ev = np.array(events, dtype=float).reshape(len(events), 4)
    return GraphLog(np.array(times), np.stack(mats), float(t_end), ev)


def _network_series(scenario, ideal: Series, t, x, v, q) -> Series:
    """``ideal`` (the series of the states, with the ideal inputs) with the inputs the run
    applied: each agent's from its known states (§11). ``dV/dt`` stays exact: it is
    ``Σ_i v_i · (u_i - g_i)`` with ``g = -∇_x V`` of the true state, so it moves by
    ``Σ_i v_i · (u_i - u_i^ideal)``."""
    from dataclasses import replace

    from .backends.series import network_inputs

    terms, unom, u = network_inputs(scenario, t, x, v, q)
    with np.errstate(over="ignore", invalid="ignore"):
        rate = ideal.lyapunov_rate
        if rate is not None:
            rate = rate + (v * (u - ideal.u)).sum(axis=(1, 2))
        norm2 = (u * u).sum(axis=(1, 2))
        big = np.linalg.norm(u, axis=2).max(axis=1) if u.shape[1] else np.zeros(len(t))
    finite = ideal.finite & np.isfinite(u).all(axis=(1, 2)) & np.isfinite(unom).all(axis=(1, 2))
    for arr in terms.values():
        finite &= np.isfinite(arr).all(axis=(1, 2))
    return replace(
        ideal,
        u_terms=terms,
        u_nominal=unom,
        u=u,
        lyapunov_rate=rate,
        control_norm2=norm2,
        max_control=big,
        finite=finite,
    )


def _tracker(scenario: Scenario) -> ExtremaTracker:
    """The continuous-time minima of the run's distances (:mod:`formsim.integrate.extrema`)."""
    obs = scenario.obstacles
    centers = np.array([o.center for o in obs], dtype=float).reshape(len(obs), scenario.dim)
    return ExtremaTracker(scenario.n, scenario.dim, centers, [o.radius for o in obs])


def _first_overflow(series: Series, v):
    """The first stored sample where a derived quantity is not finite, as ``(k, words,
    agents)``, or None. ``words`` names the quantity and the agents, for
    :attr:`Outcome.QUANTITY_OVERFLOW <formsim.integrate.outcomes.Outcome>`."""
    if series.finite.all():
        return None
    k = int(np.argmin(series.finite))
    named = [(f"the {name} term of the input", arr) for name, arr in series.u_terms.items()]
    named += [("the input u", series.u_nominal), ("the applied input u", series.u)]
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


def _series(scenario, protocol, t, x, v, filtered: bool, engine: str, network=None) -> Series:
    """The run's :class:`Series`: compiled where the run was and the law is, else numpy;
    with a ``network``, the inputs as the run applied them (:func:`_network_series`).

    Either way a CBF filter's ``infeasible`` grows by the samples where it was infeasible
    (of the ideal filter on the true state, with a network).
    """
    # the inputs a network applied are replayed by the compiled series only (numba is
    # installed with formsim): a jax run with a network takes them too
    if engine == "numba" or (engine == "jax" and network is not None):
        from .backends import series as _compiled_series

        if _compiled_series.supported(scenario):
            log = graph_log(scenario, network[1], float(t[-1])) if network else None
            # with a changing graph, each sample on the graph in force then (§11.5-11.6)
            graphs = None if log is None else (log.times, log.adjacency)
            flags = np.zeros(t.shape[0], dtype=bool)
            series = _compiled_series.series_compiled(
                scenario, t, x, v, infeasible=flags, graphs=graphs
            )
            if isinstance(protocol, CBFFilter):
                protocol.infeasible += int(flags.sum())
            if network is not None and network_active(scenario):
                series = _network_series(scenario, series, t, x, v, network[1])
            return series
    return series_numpy(scenario, protocol, t, x, v, filtered)


def _metrics(
    scenario, t, series: Series, status, event, message: str, scan_capped: int, extrema=None
):
    """``(metrics, message)``: the metrics of the series (with the continuous-time minima
    ``extrema``, if any), and the message with the notes of a capped event scan and of the
    metrics that overflowed."""
    if scan_capped:
        message += (
            f" (the event scan ran out of its budget in {scan_capped} steps: a contact "
            "between their probes may have been missed)"
        )
    overflowed: list[str] = []
    metrics = metrics_from_series(
        scenario, t, series, status, event, extrema=extrema, overflowed=overflowed
    )
    if overflowed:
        message += f" ({', '.join(overflowed)} overflowed: reported as null)"
    return metrics, message


def _package(
    scenario: Scenario, loop: ClosedLoop, sol, wall: float, engine: str, network=None
) -> Result:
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
            i, k = loop.obstacle_contact(rec.y, rec.t)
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
    series = _series(scenario, protocol, t, x, v, filtered, engine, network)
    overflow = _first_overflow(series, v)
    if overflow is not None:
        k, words, agents = overflow
        if k == 0:
            raise FormsimError(
                "agents",
                f"the run cannot start: {words} is not finite (overflow) at the initial "
                f"state, t={float(t[0]):g} s; lower the gains or the initial speeds",
            )
        t_bad = float(t[k])
        x, v, t = x[:k], v[:k], t[:k]
        series = series.head(k)
        t_last = float(t[-1])
        event = EventInfo("nonfinite", t_last, agents, None, x[-1].copy(), v[-1].copy())
        status = "diverged"
        why = Outcome.QUANTITY_OVERFLOW.message(reason=words, t=t_bad)
        message = f"diverged after t={t_last:.6f} s: {why}"
        extrema = None
        if cbf:  # count the kept samples only
            protocol.infeasible = 0
            protocol.control(x, v, t)
    metrics, message = _metrics(
        scenario, t, series, status, event, message, sol.scan_capped, extrema
    )
    if cbf:
        metrics["cbf_infeasible_evaluations"] = int(during)
        metrics["cbf_infeasible_samples"] = int(protocol.infeasible)
    report = log = None
    t_end = float(event.t) if event is not None else float(t[-1])
    if network is not None and network_active(scenario):
        # what the network did, up to the end of the run (or its event)
        from .metrics_network import network_report

        report = network_report(network[0], t_end, scenario.n, scenario.dim)
    world = None
    if network is not None:  # what the graph did (§11.5-11.6)
        log = graph_log(scenario, network[1], t_end)
        if log is not None:
            from .metrics_world import world_report

            world = world_report(log, scenario.n)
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
        scenario,
        t,
        x,
        v,
        series.u,
        series.u_terms,
        series.lyapunov,
        status,
        message,
        metrics,
        event,
        stats,
        series.u_nominal,
        network=report,
        world_log=log,
        world=world,
        series=series,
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
    network_seeds=None,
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
    backend : {"auto", "numba", "numpy", "jax"}
        As for :func:`simulate`; with numba the runs share the cores (threads over runs),
        with jax each block of runs is one ``vmap`` of its solver.
    block : int
        Runs integrated together before their metrics are computed (bounds memory; with
        jax, the device memory).
    network_seeds : array_like of int, shape (B,), optional
        Run ``b``'s ``[network] seed`` (docs/equations.md §11.3-11.4), so that each run
        draws its own losses and noise; default: the scenario's seed for every run (the
        same realisation for all).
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
    if engine == "sparse":
        raise FormsimError("scenario", "batches of a scenario stored sparsely are not supported")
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
    if network_seeds is not None:
        runs = _seeded(runs, network_seeds)
    if engine == "numpy":
        results = (simulate(sc, backend="numpy") for sc in runs)
    elif engine == "jax":
        results = _batch_jax(runs, block)
    elif scenario.protocol.base != "paper" or network_active(scenario) or world_active(scenario):
        # A rival's compiled constants depend on the run's initial state (Olfati-Saber's
        # γ-agent starts at the mean position, linear consensus aligns its offsets to it),
        # which the threaded batch, one parameter set for all runs, cannot hold; nor can
        # it a network's state, draws and history, the run's own, nor a changing world's
        # graph and obstacle centres (written in place): run by run, on threads.
        results = _threaded(runs, block)
    else:
        results = _batch_compiled(scenario, runs, x0, v0, block, store == "final")
    with compile_notice():  # one line if this first batch compiles the numba kernels
        return _collect(results, store, every)


def _batch_jax(runs: list, block: int):
    """The batch on the JAX engine: ``block`` runs at a time as one ``vmap`` of its
    solver (:func:`formsim.backends.jax_engine.solve_batch`; on a GPU the chunk bounds
    the device memory), each packaged as :func:`simulate` packages it."""
    from .backends import jax_engine

    for lo in range(0, len(runs), block):
        part = runs[lo : lo + block]
        start = _time.perf_counter()
        jruns, outs = jax_engine.solve_batch(part, chunk=block)
        wall = (_time.perf_counter() - start) / len(part)
        for sc, run, out in zip(part, jruns, outs, strict=True):
            loop = ClosedLoop(sc)
            sol = jax_engine.to_solution(run, sc, out, loop)
            result = _package(sc, loop, sol, wall, "jax", jax_engine.network_state(run, out))
            result.stats["compiled"] = None
            result.stats["fallback"] = None
            yield result


def _seeded(runs: list, seeds) -> list:
    """Each run with its own ``[network] seed`` (:func:`simulate_batch`)."""
    from dataclasses import replace

    seeds = np.asarray(seeds)
    if seeds.shape != (len(runs),) or not np.issubdtype(seeds.dtype, np.integer):
        raise FormsimError(
            "network_seeds", f"must be {len(runs)} integers (one per run), got {describe(seeds)}"
        )
    if (seeds < 0).any():
        raise FormsimError("network_seeds", "must be >= 0 (SeedSequence entropy)")
    pairs = zip(runs, seeds, strict=True)
    return [replace(sc, network=replace(sc.network, seed=int(s))) for sc, s in pairs]


def _threaded(runs: list, block: int):
    """:func:`simulate` of each run (compiled), ``numba.get_num_threads()`` at a time on
    threads (the kernels release the GIL), in order, ``block`` runs in flight at most.

    Ctrl-C stops the batch after the runs in flight (a run off the main thread does not
    watch for it)."""
    from concurrent.futures import ThreadPoolExecutor

    import numba

    workers = max(1, min(numba.get_num_threads(), len(runs)))
    if workers == 1:
        yield from (simulate(sc, backend="numba") for sc in runs)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix="formsim-batch") as pool:
        for lo in range(0, len(runs), block):
            futures = [pool.submit(simulate, sc, backend="numba") for sc in runs[lo : lo + block]]
            try:
                for future in futures:
                    yield future.result()
            except BaseException:
                for future in futures:
                    future.cancel()
                raise


class _Summary(NamedTuple):
    """What :func:`_collect` keeps of a run whose full :class:`Result` was never built."""

    event: None
    x_final: np.ndarray
    v_final: np.ndarray
    status: str
    message: str
    metrics: dict


def _batch_compiled(scenario: Scenario, runs: list, x0, v0, block: int, final: bool):
    """The batch on numba threads (``prange`` over runs), packaged run by run.

    Each run keeps its own step-size control, so a run's result does not depend on
    the batch it is in; full trajectories are needed for the metrics, so the batch
    goes in blocks of ``block`` runs to bound memory. Yields one Result at a time, or,
    with ``final``, a :class:`_Summary` for each run that reached ``t_final`` with every
    sample finite: its series come from :func:`formsim.backends.series.batch_series`
    (``prange`` over the block's runs), the same values as :func:`simulate`'s, and its
    metrics from the same :func:`_metrics`. Other runs (events, failures, overflows)
    are packaged as by :func:`simulate`.
    """
    from .backends import series as _compiled_series
    from .backends.dense import (
        I_BAD,
        I_CBF_INFEASIBLE,
        I_SCAN,
        OK,
        cbf_counts,
        params_from_scenario,
        solve_batch_compiled,
    )

    tc = scenario.time
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = np.concatenate([x0.reshape(len(runs), -1), v0.reshape(len(runs), -1)], axis=1)
    final = final and _compiled_series.supported(scenario)
    params = params_from_scenario(scenario) if final else None
    m = scenario.n * scenario.dim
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
        if final:
            scal, clear, inside = _compiled_series.batch_series(
                scenario, t_eval, bs.trajectories, bs.n_out, params
            )
        for k in range(bs.y_final.shape[0]):
            n_out = int(bs.n_out[k])
            if final and bs.status[k] == OK and bs.info_i[k, I_BAD] < 0 and n_out > 0:
                vk = bs.trajectories[k, :n_out, m:].reshape(n_out, scenario.n, scenario.dim)
                series = _compiled_series.batch_run_series(
                    scal, clear, inside, k, n_out, centroid_speed(vk)
                )
                if series.finite.all():
                    t = t_eval[:n_out]
                    metrics, message = _metrics(
                        runs[lo + k],
                        t,
                        series,
                        "ok",
                        None,
                        "reached t_final",
                        int(bs.info_i[k, I_SCAN]),
                        bs.extrema(k),
                    )
                    if scenario.protocol.cbf:  # as _package
                        metrics["cbf_infeasible_evaluations"] = int(bs.info_i[k, I_CBF_INFEASIBLE])
                        metrics["cbf_infeasible_samples"] = int(
                            np.count_nonzero(scal[k, :n_out, 8])
                        )
                    y = bs.trajectories[k, n_out - 1]
                    xf = y[:m].reshape(scenario.n, scenario.dim).copy()
                    vf = y[m:].reshape(scenario.n, scenario.dim).copy()
                    yield _Summary(None, xf, vf, "ok", message, metrics)
                    continue
            loop = ClosedLoop(runs[lo + k])
            nonfinite = bs.last_nonfinite(k)
            if nonfinite is not None:
                loop.last_nonfinite = nonfinite
            cbf_counts(loop.protocol, bs.info_i[k])
            yield _package(runs[lo + k], loop, bs.solution(k), wall, "numba")


def _collect(results, store: str, every: int) -> BatchResult:
    """Reduce an iterable of Results (or :class:`_Summary`) to final states and metrics,
    one run at a time.

    Only the summaries (and, with ``store="trajectory"``, the subsampled Results) are
    kept, so memory grows with the number of runs, not with their trajectories.
    """
    xs, vs, statuses, messages, metric_list, kept = [], [], [], [], [], []
    for r in results:
        if isinstance(r, _Summary):
            xs.append(r.x_final)
            vs.append(r.v_final)
        else:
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
        elif key in RAGGED_METRICS:  # one list per run, of its own length
            metrics[key] = tuple(m[key] for m in metric_list)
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
        series=None if r.series is None else _series_every(r.series, sl),
    )


def _series_every(series: Series, sl: slice) -> Series:
    """``series`` at the samples ``sl`` (views), as :func:`_subsample` keeps them."""
    from dataclasses import fields, replace

    parts = {}
    for f in fields(series):
        val = getattr(series, f.name)
        if isinstance(val, Mapping):
            val = {k: a[sl] for k, a in val.items()}
        elif val is not None:
            val = val[sl]
        parts[f.name] = val
    if series.u is series.u_nominal:  # keep them one array, as Series.head does
        parts["u"] = parts["u_nominal"]
    return replace(series, **parts)
