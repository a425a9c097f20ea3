"""Run scenarios: build the closed loop, integrate it, and package the result."""

from __future__ import annotations

import time as _time
from collections.abc import Callable

import numpy as np

from .errors import FormsimError
from .integrate import Event, solve
from .integrate.driver import output_grid
from .metrics import compute_metrics
from .obstacles import ObstacleField
from .potentials import get_kernel
from .protocols import (
    CBFFilter,
    FormationTerm,
    LinearConsensusTerm,
    ObstacleAvoidanceTerm,
    OlfatiSaberTerm,
    PaperProtocol,
    Protocol,
    ReferenceVelocityTerm,
    Saturated,
    SumProtocol,
    VelocityConsensusTerm,
)
from .results import BatchResult, EventInfo, Result
from .scenario import PROTOCOL_OPTIONS, Scenario

__all__ = ["build_protocol", "ClosedLoop", "simulate", "simulate_batch"]

_TIME_OPTIONS = ("t_final", "dt", "method", "rtol", "atol", "max_steps")


def build_protocol(scenario: Scenario) -> Protocol:
    """The scenario's control law: ``[protocol] name``, then saturation or the CBF filter.

    ``"paper"`` is Wang & Li 2020, eq. (16) (with the reference term if given);
    ``"linear-consensus"`` adds the paper's obstacle (and reference) terms;
    ``"olfati-saber"`` is Algorithm 3 with its own β- and γ-terms. Every protocol
    carries the paper's ``V`` (eq. 17) so that all are measured the same way.
    """
    paper = build_paper_protocol(scenario)
    p = scenario.protocol
    if p.base == "paper":
        nominal = paper
    elif p.base == "linear-consensus":
        term = LinearConsensusTerm(
            scenario.graph.adjacency,
            _aligned_offsets(scenario),
            p.option("linear-consensus", "k_p"),
            p.option("linear-consensus", "k_v"),
        )
        extra = (paper.reference,) if paper.reference is not None else ()
        nominal = SumProtocol("linear-consensus", (term, paper.obstacle, *extra), paper)
    else:
        nominal = SumProtocol("olfati-saber", (_olfati_saber(scenario, paper),), paper)
    act = scenario.actuator
    if p.cbf:
        d_min = p.option("cbf", "d_min")
        d_min = scenario.collision_distance if d_min is None else d_min
        return CBFFilter(
            nominal,
            paper.obstacle.field,
            margin=p.option("cbf", "margin"),
            d_min=d_min,
            k0=p.option("cbf", "k0"),
            k1=p.option("cbf", "k1"),
            u_max=act.u_max,
            mode=act.saturation,
        )
    if act.u_max is not None:
        return Saturated(nominal, act.u_max, act.saturation)
    return nominal


def _aligned_offsets(scenario: Scenario) -> np.ndarray:
    """Formation offsets ``p`` for displacement-based laws, rotated to the initial state.

    ``h`` fixes a shape only up to rotation and reflection; a displacement law needs
    one realisation. The fairest is the one closest to where the agents start: the
    orthogonal Procrustes fit of the formation's points to the initial positions.
    """
    from scipy.linalg import orthogonal_procrustes

    p = scenario.formation.points - scenario.formation.points.mean(axis=0)
    x0 = scenario.positions - scenario.positions.mean(axis=0)
    rot, _ = orthogonal_procrustes(p, x0)
    return p @ rot


def _olfati_saber(scenario: Scenario, paper: PaperProtocol) -> OlfatiSaberTerm:
    p = scenario.protocol
    opts = {k: p.option("olfati-saber", k) for k in PROTOCOL_OPTIONS["olfati-saber"] if k != "d"}
    d = p.option("olfati-saber", "d")
    if d is None:  # the lattice spacing: the formation's nearest-neighbour distance
        h = scenario.formation.distances
        d = float(h[h > 0].min()) if scenario.n > 1 else 1.0
    c0 = scenario.positions.mean(axis=0)
    ref = paper.reference
    v0 = scenario.velocities.mean(axis=0)

    def leader(t):
        # γ-agent: starts at the initial centroid and moves with v_ref(t) (or the mean
        # initial velocity when the scenario has no reference).
        t = np.asarray(t, dtype=float)
        if ref is None:
            return c0 + t[..., None] * v0, np.broadcast_to(v0, t.shape + v0.shape)
        return c0 + ref.reference_displacement(t), ref.reference_velocity(t)

    return OlfatiSaberTerm(d, paper.obstacle.field, leader, **opts)


def build_paper_protocol(scenario: Scenario) -> PaperProtocol:
    """Wang & Li 2020 eq. (16) for the scenario (plus its reference term)."""
    p = scenario.protocol
    a = scenario.graph.adjacency
    weights = np.ones_like(a) if scenario.pairs == "all" else a
    formation = FormationTerm(p.a, get_kernel(p.kernel), scenario.formation.distances, weights)
    velocity = VelocityConsensusTerm(p.beta, a)
    field = ObstacleField(scenario.obstacles, scenario.dim)
    obstacle = ObstacleAvoidanceTerm(p.gamma, field)
    reference = None
    if scenario.reference is not None:
        mask = np.zeros(scenario.n, dtype=bool)
        mask[list(scenario.reference.agents)] = True
        ref = scenario.reference
        reference = ReferenceVelocityTerm(ref.gain, ref.velocity, mask, ref.times)
    return PaperProtocol(formation, velocity, obstacle, reference)


__all__ += ["build_paper_protocol"]


class ClosedLoop:
    """The double integrators of eq. (1) under a protocol, as ``dy/dt = f(t, y)``.

    The flat state is ``y = [x.ravel(), v.ravel()]`` with ``x, v`` of shape ``(n, d)``.
    """

    def __init__(self, scenario: Scenario, protocol=None):
        self.scenario = scenario
        self.protocol = protocol if protocol is not None else build_protocol(scenario)
        self.n, self.d = scenario.n, scenario.dim
        self._m = self.n * self.d
        self.field = ObstacleField(scenario.obstacles, scenario.dim)

    def pack(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ravel(x), np.ravel(v)])

    def unpack(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = y.shape[:-1] + (self.n, self.d)
        return y[..., : self._m].reshape(shape), y[..., self._m :].reshape(shape)

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        x, v = self.unpack(y)
        out = np.concatenate([v.ravel(), self.protocol.control(x, v, t).ravel()])
        if not np.isfinite(out).all() and np.isfinite(y).all():
            # A finite state with a non-finite input: kept so that a failed run can
            # name the agents at fault (see diagnose).
            self.last_nonfinite = (t, y.copy())
        return out

    last_nonfinite: tuple[float, np.ndarray] | None = None

    def _max_speed(self, t, y) -> float:
        v = self.unpack(y)[1]
        return float(np.sqrt((v * v).sum(-1)).max())

    # -- events ---------------------------------------------------------------
    def events(self) -> list[Event]:
        evs = []
        f = self.field
        if len(f):

            def g_obstacle(t, y):
                return float(f.clearance(self.unpack(y)[0]).min())

            def describe_obstacle(t, y):
                i, k = self.obstacle_contact(y)
                return (
                    f"collision at t={t:.6f} s: agent {i} reached the surface of "
                    f"obstacles[{k}] (distance to centre = radius {f.radius[k]:g} m)"
                )

            evs.append(Event("obstacle", g_obstacle, describe_obstacle, self._max_speed))
        dmin = self.scenario.collision_distance
        if dmin > 0 and self.n > 1:
            iu = np.triu_indices(self.n, 1)

            def g_agents(t, y):
                x = self.unpack(y)[0]
                return float(np.linalg.norm(x[iu[0]] - x[iu[1]], axis=-1).min() - dmin)

            def describe_agents(t, y):
                i, j = self.agent_contact(y)
                return (
                    f"collision at t={t:.6f} s: agents {i} and {j} came within "
                    f"collision_distance {dmin:g} m"
                )

            def relative_speed(t, y):
                return 2.0 * self._max_speed(t, y)

            evs.append(Event("agents", g_agents, describe_agents, relative_speed))
        return evs

    def obstacle_contact(self, y) -> tuple[int, int]:
        c = self.field.clearance(self.unpack(y)[0])
        i, k = np.unravel_index(np.argmin(c), c.shape)
        return int(i), int(k)

    def agent_contact(self, y) -> tuple[int, int]:
        x = self.unpack(y)[0]
        d = np.linalg.norm(x[:, None] - x[None], axis=-1)
        d[np.diag_indices_from(d)] = np.inf
        i, j = np.unravel_index(np.argmin(d), d.shape)
        return int(min(i, j)), int(max(i, j))

    def diagnose(self, t: float, y) -> tuple[tuple[int, ...], str]:
        """Agents whose input is non-finite (or the closest pair), and a sentence.

        Uses the last state at which the right-hand side was non-finite, if any, else
        ``(t, y)``.
        """
        if self.last_nonfinite is not None:
            t, y = self.last_nonfinite
        x, v = self.unpack(y)
        with np.errstate(all="ignore"):
            u = self.protocol.control(x, v, t)
        bad = tuple(int(i) for i in np.flatnonzero(~np.isfinite(u).all(axis=1)))
        if bad:
            return bad, f"non-finite input for agent(s) {list(bad)} at t={t:.6g} s"
        if self.n > 1:
            i, j = self.agent_contact(y)
            dist = float(np.linalg.norm(x[i] - x[j]))
            return (i, j), f"closest agents {i} and {j} are {dist:.3g} m apart"
        return (), "no agent has a non-finite input at the last finite state"


def _time_options(scenario: Scenario, options: dict) -> Scenario:
    unknown = set(options) - set(_TIME_OPTIONS)
    if unknown:
        raise FormsimError(
            sorted(unknown)[0],
            f"unknown option; simulate() takes {', '.join(_TIME_OPTIONS)} (and backend, progress)",
        )
    return scenario.with_time(**options) if options else scenario


BACKENDS = ("auto", "numba", "numpy")


def compiled_supported(scenario: Scenario) -> str | None:
    """``None`` if the numba backend runs this scenario, else the reason it cannot."""
    p = scenario.protocol
    if p.name != "paper":
        return f"protocol {p.name!r} (only 'paper' is compiled)"
    if scenario.actuator.u_max is not None:
        return "actuator saturation"
    if not isinstance(p.kernel, str):
        return "a user kernel"
    if scenario.time.method not in ("rk4", "dopri5"):
        return f"method {scenario.time.method!r} (only rk4 and dopri5 are compiled)"
    return None


def _backend(scenario: Scenario, backend: str) -> str:
    if backend not in BACKENDS:
        raise FormsimError("backend", f"({backend!r}) must be one of {', '.join(BACKENDS)}")
    if backend == "numpy":
        return "numpy"
    why = compiled_supported(scenario)
    if why is None:
        return "numba"
    if backend == "numba":
        raise FormsimError(
            "backend", f"the numba backend does not support {why}; use backend='numpy' or 'auto'"
        )
    return "numpy"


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
        Called with the simulated time after every accepted step (numpy backend; the
        compiled loop reports once, at the end).
    **options
        Overrides of the ``[time]`` table: ``t_final``, ``dt``, ``method``,
        ``rtol``, ``atol``, ``max_steps``.

    Returns
    -------
    Result
        ``t`` ``(T,)``; ``x``, ``v``, ``u`` ``(T, n, d)``; ``u_terms``;
        ``status`` in ``{"ok", "collision", "diverged"}``; ``message``; ``metrics``.
        After an event the arrays hold the samples strictly before it and
        ``result.event`` holds the event state. Nothing stored is NaN or inf.
    """
    scenario = _time_options(scenario, options)
    engine = _backend(scenario, backend)
    tc = scenario.time
    loop = ClosedLoop(scenario)
    t_eval = output_grid(tc.t_final, tc.dt)
    y0 = loop.pack(scenario.positions, scenario.velocities)
    start = _time.perf_counter()
    compiled = None
    if engine == "numba":
        from . import _compiled

        before = _compile_count(_compiled._solve_one)
        sol = _compiled.solve_compiled(
            scenario, t_eval, y0, tc.method, tc.rtol, tc.atol, tc.dt, tc.max_steps, loop=loop
        )
        after = _compile_count(_compiled._solve_one)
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
        )
    wall = _time.perf_counter() - start
    result = _package(scenario, loop, sol, wall, engine)
    # A first run compiles the kernels, a first call in a process loads them from numba's
    # cache: both count in the wall time, so say which happened ("compiled", "loaded", None).
    result.stats["compiled"] = compiled
    return result


def _compile_count(dispatcher) -> tuple[int, int]:
    """``(loaded from cache, compiled)`` signature counts of a numba dispatcher so far."""
    stats = dispatcher.stats
    return sum(stats.cache_hits.values()), sum(stats.cache_misses.values())


def _package(scenario: Scenario, loop: ClosedLoop, sol, wall: float, engine: str) -> Result:
    """Turn a :class:`~formsim.integrate.Solution` into a :class:`Result` with metrics."""
    tc = scenario.time
    x, v = loop.unpack(sol.y)
    event, status, message = None, "ok", "reached t_final"
    if sol.status == "event":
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
        agents, why = loop.diagnose(t_last, sol.y[-1])
        # The last stored sample is the last finite state on the output grid.
        event = EventInfo("nonfinite", t_last, agents, None, x[-1].copy(), v[-1].copy())
        status = "diverged"
        message = f"diverged after t={t_last:.6f} s: {sol.message}; {why}"
    protocol = loop.protocol
    u_terms = protocol.control_terms(x, v, sol.t)
    u_nominal = sum(u_terms.values())
    cbf = isinstance(protocol, CBFFilter)
    if cbf:
        during = protocol.infeasible
        protocol.infeasible = 0
    filtered = cbf or isinstance(protocol, Saturated)
    u = protocol.control(x, v, sol.t) if filtered else u_nominal
    lyap = protocol.lyapunov(x, v)
    for arr in (u, u_nominal, lyap, *u_terms.values()):
        if not np.isfinite(arr).all():  # pragma: no cover - guarded by the events
            raise FloatingPointError("non-finite control in a stored sample; please report")
    metrics = compute_metrics(scenario, sol.t, x, v, u, lyap, status, event)
    if cbf:
        metrics["cbf_infeasible_evaluations"] = int(during)
        metrics["cbf_infeasible_samples"] = int(protocol.infeasible)
    stats = {
        "method": tc.method,
        "backend": engine,
        "nfev": sol.nfev,
        "nsteps": sol.nsteps,
        "nrejected": sol.nrejected,
        "wall_time": wall,
    }
    return Result(
        scenario, sol.t, x, v, u, u_terms, lyap, status, message, metrics, event, stats, u_nominal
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
    from ._validate import real_array

    x0 = real_array("x0", x0, ndim=3)
    v0 = real_array("v0", v0, ndim=3)
    shape = (scenario.n, scenario.dim)
    if x0.shape[1:] != shape or v0.shape != x0.shape:
        raise FormsimError(
            "x0",
            f"x0 and v0 must both have shape (B, {shape[0]}, {shape[1]}); "
            f"got {x0.shape} and {v0.shape}",
        )
    if store not in ("final", "trajectory"):
        raise FormsimError("store", f"({store!r}) must be 'final' or 'trajectory'")
    if isinstance(every, bool) or not isinstance(every, int) or every < 1:
        raise FormsimError("every", f"({every!r}) must be a positive integer")
    scenario = _time_options(scenario, options)
    engine = _backend(scenario, backend)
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
    from ._compiled import solve_batch_compiled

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
