"""The JAX engine: a run of the paper protocol or a rival as arrays, solved by the traced
driver of :mod:`.jax_solve`, and gradients of its metrics with respect to scenario keys
(issue 18; docs/jax.md).

The paper law mirrors, term by term, :mod:`formsim.protocols.paper` (eqs. 10, 11, 15
and the reference term) on the scenario's still ball obstacles (:func:`_terms`); the
rivals are :mod:`.jax_rivals`. :func:`solve_run` and :func:`solve_batch` run formsim's
rk4 and dopri5 with their events (:mod:`.jax_solve`); :func:`to_solution` turns a run
into the driver's :class:`~formsim.integrate.Solution`, with the continuous-time minima
(:func:`extrema_of`), for ``simulate(..., backend="jax")``. :func:`value_and_grad`
differentiates a metric through the run's accepted steps, replayed under ``lax.scan``
with a checkpoint per step. tests/test_jax_engine.py pins the runs to the numpy and
numba backends (step for step, 1e-9) and the gradients to central differences of the
numba backend. A network (docs/equations.md §11.1-11.4: delays, sampled links, loss,
noise, the actuator's disturbance) runs from numba's own plan of draws and breakpoints
(:mod:`.jax_network`; tests/test_jax_network.py).

Refused by :func:`check_supported`, in one line naming the field: saturation and the
CBF filter, changing worlds (switching or proximity graphs, moving or shaped
obstacles), user laws and user kernels, ``scipy:`` methods, sparse scenarios. A run
that ends at an event or fails has no gradient (:func:`check_finished`), nor has the
control effort of a run with a network (:func:`value_and_grad`).

jax is optional (``pip install 'formsim[jax]'``); :func:`require_jax` names the extra.
"""

from __future__ import annotations

import numpy as np

from ..errors import FormsimError

__all__ = [
    "require_jax",
    "check_supported",
    "JaxRun",
    "prepare",
    "METRICS",
    "KEYS",
    "value_and_grad",
    "solve_run",
    "solve_batch",
    "to_solution",
    "network_state",
    "check_finished",
]

#: The metrics :func:`value_and_grad` differentiates: three of formsim's (their
#: definitions as :mod:`formsim.metrics`'s) and two smooth surrogates (docs/jax.md).
METRICS = (
    "formation_error",
    "velocity_disagreement",
    "control_effort",
    "time_weighted_error",
    "soft_min_clearance",
)
#: The temperature of ``soft_min_clearance``, m.
SOFT_TAU = 0.05
#: The steppers it runs (formsim's, operation for operation: :mod:`.jax_solve`).
METHODS = ("rk4", "dopri5")
#: Scenario keys it differentiates with respect to (``obstacles[k].center`` too).
KEYS = (
    "protocol.a",
    "protocol.beta",
    "protocol.gamma",
    "reference.gain",
    "formation.distances",
    "formation.template",
    "agents.positions",
    "agents.velocities",
)


def require_jax():
    """The ``jax`` module, with float64 enabled; a one-line error naming the extra."""
    try:
        import jax
    except ImportError:
        raise FormsimError(
            "backend",
            "'jax' needs the optional extra: pip install 'formsim[jax]'",
        ) from None
    jax.config.update("jax_enable_x64", True)
    return jax


def check_supported(scenario) -> None:
    """Refuse, in one line naming the field, what this engine does not run."""
    from ..model.world import world_active
    from ..protocols.user import is_user_name

    p = scenario.protocol
    why = None
    if getattr(scenario, "sparse", False):
        why = ("agents.count", "a scenario stored sparsely runs on the sparse engine only")
    elif is_user_name(p.base):
        why = ("protocol.name", f"{p.name!r}: a user law is not in the jax engine; use numba")
    elif p.cbf:
        why = (
            "protocol.name",
            "the CBF filter (a QP at every evaluation) is not in the jax engine; use numba",
        )
    elif scenario.actuator.u_max is not None:
        why = ("actuator.u_max", "saturation is not in the jax engine; use numba")
    elif not isinstance(p.kernel, str):
        why = ("protocol.kernel", "a user kernel is not in the jax engine; use a named one")
    elif scenario.time.method not in METHODS:
        why = (
            "time.method",
            f"{scenario.time.method!r}: the jax engine steps {' or '.join(METHODS)}",
        )
    elif world_active(scenario):
        why = (
            "world",
            "switching or proximity graphs, moving or shaped obstacles are not in the jax "
            "engine; use numba",
        )
    if why is not None:
        raise FormsimError(*why)


class JaxRun:
    """A scenario as arrays: ``params`` (what may be differentiated) and the rest."""

    def __init__(self, scenario):
        sc = scenario
        n, d = sc.positions.shape
        obs = sc.obstacles
        ref = sc.reference
        self.params = {
            "protocol.a": float(sc.protocol.a),
            "protocol.beta": float(sc.protocol.beta),
            "protocol.gamma": float(sc.protocol.gamma),
            "reference.gain": float(ref.gain) if ref is not None else 0.0,
            "formation.distances": np.asarray(sc.formation.distances, dtype=float),
            "formation.template": np.asarray(sc.formation.points, dtype=float),
            "agents.positions": np.asarray(sc.positions, dtype=float),
            "agents.velocities": np.asarray(sc.velocities, dtype=float),
            "obstacles.centers": np.array([o.center for o in obs], dtype=float).reshape(-1, d),
        }
        off = ~np.eye(n, dtype=bool)
        adj = np.asarray(sc.graph.adjacency, dtype=float)
        weights = np.where(off, 1.0, 0.0) if sc.pairs == "all" else np.where(off, adj, 0.0)
        self.weights, self.adjacency, self.off = weights, adj, off
        self.radius = np.array([o.radius for o in obs], dtype=float)
        self.detection = np.array([o.detection_radius for o in obs], dtype=float)
        self.kernel = sc.protocol.kernel
        self.n, self.d, self.m = n, d, len(obs)
        self.dt = float(sc.time.dt)
        self.t_final = float(sc.time.t_final)
        self.ref = None
        if ref is not None:
            from ..protocols.build import build_paper_protocol

            term = build_paper_protocol(sc).reference
            times = np.array([0.0]) if term.times is None else term.times
            vel = np.atleast_2d(term.velocity)
            self.ref = (times, vel, term.mask.astype(float))
        from ..integrate.driver import output_grid

        self.t = output_grid(self.t_final, self.dt)
        tc = sc.time
        self.method, self.rtol, self.atol = tc.method, float(tc.rtol), float(tc.atol)
        self.max_steps = int(tc.max_steps)
        self.law = sc.protocol.base
        self.dmin = float(sc.collision_distance)
        events = ["obstacle"] if self.m else []
        if n > 1 and self.dmin > 0:
            events.append("agents")
        elif n > 1 and self.law != "paper":  # ClosedLoop.can_merge: bounded laws
            events.append("coincide")
        self.events = tuple(events)
        self.rival = None
        #: the network (docs/equations.md §11.1-11.4): its plan, drawn from [network]
        #: seed as for the numba engine, and its traced form (:mod:`.jax_network`)
        self.plan = self.net = None
        from ..model.network import check_network_work, network_active, network_plan

        if network_active(sc):
            from .jax_network import net_arrays

            self.plan = network_plan(sc)
            check_network_work(self.plan, sc, self.t.size)
            self.net = net_arrays(self.plan, float(self.t[0]), n, d, self.max_steps)
        #: the keys value_and_grad takes (besides obstacles[k].center)
        self.keys = KEYS
        if self.law != "paper":
            from .jax_rivals import rival_arrays, rival_params

            self.rival = rival_arrays(sc)
            gains = rival_params(sc)
            self.params.update(gains)
            # a rival's offsets and leader are fitted to the start (build.py): the start
            # and the distances are constants of its law here, not parameters
            self.keys = tuple(gains)


def prepare(scenario) -> JaxRun:
    """Check the scenario (:func:`check_supported`) and turn it into a :class:`JaxRun`."""
    require_jax()
    check_supported(scenario)
    return JaxRun(scenario)


def _arrays(run: JaxRun) -> dict:
    """The run's fixed arrays, passed to the jitted runner as inputs (not constants), so
    that one compiled runner serves every scenario of the same shapes."""
    a = {"weights": run.weights, "adjacency": run.adjacency, "off": run.off.astype(float)}
    a["radius"], a["detection"], a["t"] = run.radius, run.detection, run.t
    if run.ref is not None:
        a["ref_times"], a["ref_velocity"], a["ref_mask"] = run.ref
    if run.rival is not None:
        a["rival"] = run.rival
    if run.net is not None:
        a["net"] = run.net[1]
    a["num"] = {
        "rtol": run.rtol,
        "atol": run.atol,
        "dt": run.dt,
        "max_steps": run.max_steps,
        "dmin": run.dmin,
    }
    return a


def _input(s: dict, p: dict, t, x, v, kernel: str, law: str):
    """The control input ``(n, d)`` of the law at ``(t, x, v)``."""
    if law == "paper":
        u_x, u_v, u_o, u_r = _terms(s, p, t, x, v, kernel)
        return ((u_x + u_v) + u_o) + u_r
    from .jax_rivals import rival_input

    return rival_input(law, s["rival"], p, t, x, v)


def _rhs(s: dict, p: dict, kernel: str, law: str, n: int, d: int):
    """``f(t, y)`` on the flat state ``y = (x, v)``, as :class:`formsim.dynamics.ClosedLoop`."""
    import jax.numpy as jnp

    def f(t, y):
        x, v = y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
        return jnp.concatenate([v.ravel(), _input(s, p, t, x, v, kernel, law).ravel()])

    return f


def _net_rhs(s: dict, p: dict, run: JaxRun, cfg):
    """``f(t, y, state)`` of a run with a network (docs/equations.md §11): each agent's
    input is its own row of the law on its own view (:func:`.jax_network.views`: held
    packets or delayed states), plus the actuator's disturbance of the hold period; the
    twin of ``dense._net_apply``."""
    import jax
    import jax.numpy as jnp

    from .jax_network import disturbance, views

    n, d = run.n, run.d
    a = s["net"]

    def f(t, y, st):
        x, v = y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
        if cfg.mode == 0:
            u = _input(s, p, t, x, v, run.kernel, run.law)
        else:
            seen = views(cfg, a, st, run.method, t, y, n, d)

            def own(i, yv):
                xv, vv = yv[: n * d].reshape(n, d), yv[n * d :].reshape(n, d)
                return _input(s, p, t, xv, vv, run.kernel, run.law)[i]

            u = jax.vmap(own)(jnp.arange(n), seen)
        noise = disturbance(cfg, a, st)
        if noise is not None:
            u = u + noise
        return jnp.concatenate([v.ravel(), u.ravel()])

    return f


def _fun(s: dict, p: dict, run: JaxRun, cfg=None):
    """The run's right-hand side and the network argument of :mod:`.jax_solve`;
    ``cfg``: the network's :class:`~.jax_network.NetConfig`, if not the run's."""
    if run.net is None:
        return _rhs(s, p, run.kernel, run.law, run.n, run.d), None
    cfg = run.net[0] if cfg is None else cfg
    return _net_rhs(s, p, run, cfg), (cfg, s["net"])


def _terms(s: dict, p: dict, t, x, v, kernel: str):
    """``(formation, velocity, obstacle, reference)`` inputs ``(n, d)``: the twins of
    :class:`~formsim.protocols.paper.FormationTerm`, :class:`VelocityConsensusTerm`,
    :class:`ObstacleAvoidanceTerm` and :class:`ReferenceVelocityTerm`; ``s`` holds
    :func:`_arrays`."""
    import jax.numpy as jnp

    off = s["off"] > 0
    diff = x[:, None, :] - x[None, :, :]
    ss = jnp.where(off, jnp.einsum("ijk,ijk->ij", diff, diff), 1.0)
    h = jnp.where(off, p["formation.distances"], 1.0)
    if kernel == "log-inverse-square":
        ds = (ss - h * h) / (ss * ss)
    else:  # log-inverse
        ds = (1.0 - h / jnp.sqrt(ss)) / (2.0 * ss)
    coef = 2.0 * p["protocol.a"] * s["weights"] * ds
    u_x = -jnp.einsum("ij,ijk->ik", coef, diff)
    e = v[:, None, :] - v[None, :, :]
    psi = p["protocol.beta"] * e / (1.0 + (e * e).sum(-1, keepdims=True))
    u_v = -jnp.einsum("ij,ijk->ik", s["adjacency"], psi)
    if s["radius"].shape[0]:  # the paper's obstacle term, which the rivals keep too
        from .jax_rivals import _paper_obstacle

        u_o = _paper_obstacle(s, p, x)
    else:
        u_o = jnp.zeros_like(x)
    if "ref_times" in s:  # the reference term, as the rivals keep it too
        from .jax_rivals import _paper_reference

        u_r = _paper_reference(s, p, t, v)
    else:
        u_r = jnp.zeros_like(x)
    return u_x, u_v, u_o, u_r


_RUNNERS: dict = {}


#: Accepted steps per output interval whose ends a run keeps (for the replay of
#: :func:`extrema_of` and :func:`value_and_grad`); a run with more in some interval is
#: solved once more with four times the room.
STEP_ROOM = 4


def _solver(run: JaxRun, room: int, batched: bool = False):
    """The jitted :func:`formsim.backends.jax_solve.solve` of the run's kind: one per
    method, events, kernel, law and room (jax caches by the inputs' shapes)."""
    netcfg = None if run.net is None else run.net[0]
    key = ("solve", run.method, run.events, run.kernel, run.law, run.n, run.d, room, batched)
    key += (netcfg,)
    if key not in _RUNNERS:
        jax = require_jax()
        import jax.numpy as jnp

        from .jax_solve import Config, solve

        cfg = Config(run.method, run.events)
        n, d = run.n, run.d

        def one(s, p):
            fun, net = _fun(s, p, run)
            y0 = jnp.concatenate([p["agents.positions"].ravel(), p["agents.velocities"].ravel()])
            return solve(
                fun, s["t"], y0, cfg, s["num"], n, d, p["obstacles.centers"], s["radius"], room, net
            )

        _RUNNERS[key] = jax.jit(jax.vmap(one) if batched else one)
    return _RUNNERS[key]


def solve_run(run: JaxRun, params: dict | None = None) -> dict:
    """The run by :func:`formsim.backends.jax_solve.solve`, as numpy arrays, with
    ``steps``: the end of every accepted step (solved again with more room per output
    interval where they did not fit)."""
    p = run.params if params is None else params
    room = STEP_ROOM
    while True:
        out = _numpy(_solver(run, room)(_arrays(run), p))
        if not out["crowded"]:
            return out
        room *= 4


def _numpy(raw: dict) -> dict:
    """A raw run as numpy arrays, its step ends gathered into ``steps``."""
    out = {k: np.asarray(v) for k, v in raw.items()}
    ends = out.pop("ends")
    out["steps"] = ends[np.isfinite(ends)]
    return out


def lockstep(run: JaxRun) -> bool:
    """Whether a batch of such runs goes as one ``vmap`` (True) or run by run.

    A vmapped loop runs in lockstep: each output interval costs every run as many trial
    steps as the run that needs the most. Fixed steps (rk4) are in lockstep anyway; on
    a GPU the lanes are there to be used; but adaptive runs on the CPU cores go faster
    one after the other, each run its own jitted loop (docs/jax.md has the figures).
    Runs with delayed continuous links go one by one everywhere: their delay history
    rides in the loop's carry, which a vmapped loop would copy at every trial step.
    """
    jax = require_jax()
    if run.net is not None and run.net[0].mode == 1:
        return False
    return run.method == "rk4" or jax.default_backend() != "cpu"


def solve_batch(scenarios, chunk: int = 256, vmap: bool | None = None):
    """The raw runs (as :func:`solve_run`'s) of scenarios that differ only in their
    values (starts, gains, distances, obstacle centres): ``chunk`` of them at a time as
    one ``vmap`` of the solver, so that memory stays bounded by the chunk (on a GPU, the
    device memory). Returns ``(runs, outs)``, the :class:`JaxRun` of each and its raw run.
    ``vmap``: force one way or the other (default: :func:`lockstep`).
    """
    jax = require_jax()
    runs = [prepare(sc) for sc in scenarios]
    outs: list = []
    if not (lockstep(runs[0]) if vmap is None else vmap):
        return runs, [solve_run(r) for r in runs]
    for lo in range(0, len(runs), chunk):
        part = runs[lo : lo + chunk]
        S = jax.tree.map(lambda *a: np.stack(a), *[_arrays(r) for r in part])
        P = jax.tree.map(lambda *a: np.stack(a), *[r.params for r in part])
        raw = {k: np.asarray(v) for k, v in _solver(part[0], STEP_ROOM, True)(S, P).items()}
        for b, r in enumerate(part):
            out = _numpy({k: v[b] for k, v in raw.items()})
            outs.append(solve_run(r) if out["crowded"] else out)  # alone, with more room
    return runs, outs


def to_solution(run: JaxRun, scenario, out: dict, loop, extrema: bool = True):
    """A :class:`formsim.integrate.Solution` of the raw run ``out``, worded by the
    driver's :class:`~formsim.integrate.outcomes.Outcome` (the event sentence by the
    run's :class:`~formsim.dynamics.ClosedLoop`), with the continuous-time minima of the
    replayed steps (:func:`extrema_of`) unless ``extrema`` is False."""
    from ..integrate.driver import Solution
    from ..integrate.events import EventRecord
    from ..integrate.outcomes import Outcome
    from .jax_solve import STATUS

    n_out = int(out["n_out"])
    status = STATUS[int(out["status"])]
    t_stop, y_stop = float(out["t"]), out["y_last"]
    record = failure = None
    word, message = "ok", Outcome.OK.message()
    if status == "event":
        name = run.events[int(out["event"])]
        name = "agents" if name == "coincide" else name
        ev = next(e for e in loop.events() if e.name == name)
        te, ye = float(out["t_event"]), out["y_event"]
        record = EventRecord(name, te, ye.copy(), ev.describe(te, ye))
        word, message = "event", record.message
    elif status == "underflow":
        word = "failed"
        message = Outcome.STEP_UNDERFLOW.message(min_step=float(out["floor"]), t=t_stop)
        failure = (t_stop, y_stop.copy())
    elif status == "max_steps":
        word = "failed"
        message = Outcome.MAX_STEPS.message(max_steps=run.max_steps, t=t_stop)
        failure = (t_stop, y_stop.copy())
    elif status == "stalled":
        word = "failed"
        message = Outcome.STEP_STALLED.message(
            t0=float(out["t_window"]),
            t1=t_stop,
            min_step=float(out["pace"]),
            max_steps=run.max_steps,
        )
        failure = (t_stop, y_stop.copy())
    elif status == "nonfinite":
        word = "failed"
        if run.method == "rk4":
            t1 = float(run.t[min(n_out, run.t.size - 1)])
            message = Outcome.FIXED_STEP_NONFINITE.message(t0=t_stop, t1=t1)
        else:
            message = Outcome.STEP_NONFINITE.message(t=t_stop)
    elif status == "initial_nonfinite":
        word = "failed"
        message = Outcome.INITIAL_NONFINITE.message(t=float(run.t[0]))
    elif status == "history":
        word = "failed"
        message = Outcome.HISTORY_OVERFLOW.message(t=t_stop, capacity=run.net[0].C)
        failure = (t_stop, y_stop.copy())
    ex = None
    if extrema and word != "failed" and status != "initial_nonfinite":
        ex = extrema_of(run, scenario, out, record)
    return Solution(
        t=run.t[:n_out].copy(),
        y=out["y"][:n_out].copy(),
        status=word,
        message=message,
        event=record,
        nfev=int(out["nfev"]),
        nsteps=int(out["nsteps"]),
        nrejected=int(out["nrejected"]),
        failure=failure,
        extrema=ex,
    )


def network_state(run: JaxRun, out: dict):
    """``(plan, state)`` of a run with a network, as ``simulate`` packages the numba
    engine's: a :class:`~formsim.backends.network.NetState` holding what the series
    replay (the broadcast states of sampled links, the delayed states at the samples of
    continuous links) from the raw run ``out``; None without a network."""
    if run.plan is None:
        return None
    from .network import net_state

    p = run.params
    y0 = np.concatenate([p["agents.positions"].ravel(), p["agents.velocities"].ravel()])
    q = net_state(run.plan, float(run.t[0]), y0, run.n, run.d, run.max_steps, run.t.size)
    if "sent" in out:
        q.sent[:] = out["sent"]
    if "rec_dly" in out:
        q.rec_dly[:] = out["rec_dly"]
    return run.plan, q


def _replayer(run: JaxRun, checkpoint: bool, ring: int | None = None):
    """The jitted :func:`formsim.backends.jax_solve.replay` of the run's kind; ``ring``:
    the delay history's capacity, if not the run's (:func:`_ring_for`)."""
    netcfg = None if run.net is None else run.net[0]
    if ring is not None:
        netcfg = netcfg._replace(C=ring)
    key = ("replay", run.method, run.kernel, run.law, run.n, run.d, checkpoint, netcfg)
    if key not in _RUNNERS:
        jax = require_jax()
        import jax.numpy as jnp

        from .jax_solve import replay

        n, d = run.n, run.d

        def go(s, p, steps, idx):
            fun, net = _fun(s, p, run, netcfg)
            y0 = jnp.concatenate([p["agents.positions"].ravel(), p["agents.velocities"].ravel()])
            return replay(fun, s["t"][0], y0, steps, run.method, idx, s["t"], checkpoint, net, n, d)

        _RUNNERS[key] = go if checkpoint else jax.jit(go)
    return _RUNNERS[key]


def _ring_for(run: JaxRun, steps: np.ndarray) -> int | None:
    """The delay history a replay of these steps needs (continuous links with delays;
    else None): the most steps a stage's look back of ``τ_max`` spans, with a margin, to
    a power of two. A gradient's checkpoints keep the ring once per step, so it is held
    to what the run used rather than the solver's bound (:data:`~.network.HISTORY_MIN`)."""
    if run.net is None or run.net[0].mode != 1 or not steps.size:
        return None
    starts = np.concatenate([[run.t[0]], steps[:-1]])
    back = np.searchsorted(starts, starts - run.net[1]["tau_max"], side="right") - 1
    need = int((np.arange(starts.size) - np.maximum(back, 0)).max()) + 4
    return min(1 << int(np.ceil(np.log2(need))), run.net[0].C)


def _padded(steps: np.ndarray, t: np.ndarray):
    """The step ends padded with empty steps to a power of two, at least 512 (a
    compilation per size: few sizes), and each sample's step: the first whose end is
    at or after it."""
    size = max(512, 1 << int(np.ceil(np.log2(max(steps.size, 1)))))
    pad = np.full(size, steps[-1] if steps.size else t[0])
    pad[: steps.size] = steps
    idx = np.minimum(np.searchsorted(steps, t, side="left"), max(steps.size - 1, 0))
    return pad, idx


def extrema_of(run: JaxRun, scenario, out: dict, record):
    """The continuous-time minima (:class:`formsim.integrate.extrema.ExtremaTracker`) over
    the run's accepted steps, replayed (:func:`formsim.backends.jax_solve.replay`) and
    handed to the numpy tracker, up to the event in the step with one.

    Only the steps that may hold a minimum go to the tracker (a Python call each): a
    step whose every pair distance and obstacle distance is bounded below, by its end
    value less the tracker's own motion bound ``Σ_c c |A_c|``, by more than the least
    value at any step end, cannot hold the run's minimum, so leaving it out changes
    nothing the tracker returns (bar the count of capped searches). The last step
    always goes (it sets the span's end)."""
    from ..integrate.extrema import ExtremaTracker
    from .jax_solve import _P

    steps = out["steps"]
    obs = scenario.obstacles
    centers = np.array([o.center for o in obs], dtype=float).reshape(len(obs), run.d)
    tracker = ExtremaTracker(run.n, run.d, centers, [o.radius for o in obs])
    p = run.params
    y0 = np.concatenate([p["agents.positions"].ravel(), p["agents.velocities"].ravel()])
    tracker.start(float(run.t[0]), y0)
    S = steps.size
    if not S:
        return tracker.result()
    pad, idx = _padded(steps, run.t)
    _, _, (starts, ends, ya, yb, fa, fb, K) = _replayer(run, False)(_arrays(run), p, pad, idx)
    starts, ends, ya, yb, fa, fb = (np.asarray(a)[:S] for a in (starts, ends, ya, yb, fa, fb))
    K = np.asarray(K)[:S]
    n, d = run.n, run.d
    npos = n * d
    h = ends - starts
    t_stop = ends.copy()
    y_stop = yb.copy()
    if record is not None:
        t_stop[-1], y_stop[-1] = record.t, record.y
    # A (S, q, npos): positions y0 + Σ_c A_c u^c on [t0, t_stop] (position_coeffs)
    if run.method == "dopri5":
        Q = np.einsum("skm,kc->smc", K, _P)  # (S, m, 4)
        A = h[:, None, None] * np.transpose(Q[:, :npos, :], (0, 2, 1))
    else:
        dx = yb[:, :npos] - ya[:, :npos]
        f0, f1 = h[:, None] * fa[:, :npos], h[:, None] * fb[:, :npos]
        A = np.stack([f0, 3.0 * dx - 2.0 * f0 - f1, -2.0 * dx + f0 + f1], axis=1)
    q = A.shape[1]
    scale = ((t_stop - starts) / h)[:, None] ** np.arange(1, q + 1)[None, :]
    A = A * scale[:, :, None]
    Ax = A.reshape(S, q, n, d)
    sigma = (np.arange(1, q + 1)[None, :, None] * np.linalg.norm(Ax, axis=-1)).sum(axis=1)
    x_end = y_stop[:, :npos].reshape(S, n, d)
    x_all = np.concatenate([p["agents.positions"][None], x_end])
    need = np.zeros(S, dtype=bool)
    need[-1] = True
    if n > 1:
        i, j = np.triu_indices(n, 1)
        dist = np.linalg.norm(x_all[:, i] - x_all[:, j], axis=-1)
        bound = dist.min()
        need |= (dist[1:] - (sigma[:, i] + sigma[:, j]) <= bound).any(axis=1)
    for c in centers:
        dist = np.linalg.norm(x_all - c, axis=-1)
        need |= (dist[1:] - sigma <= dist.min()).any(axis=1)
    for k in np.flatnonzero(need):
        tracker.step(float(starts[k]), float(t_stop[k]), ya[k], y_stop[k], A[k])
    return tracker.result()


def _metric(run: JaxRun, name: str, t, xs, vs, us, p: dict):
    """The metric ``name`` of the sampled run with parameters ``p``: formsim's
    (:mod:`formsim.metrics`) or a surrogate (docs/jax.md)."""
    import jax.numpy as jnp

    h = p["formation.distances"]
    if name == "formation_error":  # max_{i,j} | ||x_i - x_j|| - h_ij | at t_final
        x = xs[-1]
        diff = x[:, None, :] - x[None, :, :]
        dist = jnp.sqrt(jnp.where(run.off, (diff * diff).sum(-1), 1.0))
        return jnp.max(jnp.where(run.off, jnp.abs(dist - h), 0.0))
    if name == "velocity_disagreement":  # max_i ||v_i - mean v|| at t_final
        v = vs[-1]
        e = v - v.mean(axis=0)
        return jnp.sqrt(jnp.max((e * e).sum(-1)))
    if name == "control_effort":  # ∫ Σ ||u_i||² dt, trapezoid on the output grid
        c = (us * us).sum(axis=(1, 2))
        return jnp.sum(0.5 * (c[1:] + c[:-1]) * jnp.diff(t))
    if name == "time_weighted_error":
        # (2 / T²) ∫ t e(t) dt, e the mean over pairs of (||x_i - x_j|| - h_ij)², m²:
        # smooth where the group is formed too (an RMS would not be, at e = 0)
        diff = xs[:, :, None, :] - xs[:, None, :, :]
        dist = jnp.sqrt(jnp.where(run.off, (diff * diff).sum(-1), 1.0))
        err = jnp.where(run.off, dist - h, 0.0)
        e = (err * err).sum(axis=(1, 2)) / max(run.off.sum(), 1)
        w = t * e
        span = t[-1] - t[0]
        return 2.0 / (span * span) * jnp.sum(0.5 * (w[1:] + w[:-1]) * jnp.diff(t))
    if name == "soft_min_clearance":  # -τ log Σ exp(-c/τ) over samples, agents, obstacles
        rel = xs[:, :, None, :] - p["obstacles.centers"][None, None]
        c = jnp.sqrt((rel * rel).sum(-1)) - run.radius
        return -SOFT_TAU * jax_logsumexp(-c.ravel() / SOFT_TAU)
    raise FormsimError("metric", f"unknown metric {name!r}; use one of {', '.join(METRICS)}")


def jax_logsumexp(a):
    from jax.scipy.special import logsumexp

    return logsumexp(a)


def surrogate_numpy(name: str, scenario, t, x) -> float:
    """The numpy twin of the surrogate ``name`` on sampled positions ``x`` ``(T, n, d)``
    (tests pin the JAX value to it on a numba run)."""
    h = np.asarray(scenario.formation.distances, dtype=float)
    n = x.shape[1]
    off = ~np.eye(n, dtype=bool)
    if name == "time_weighted_error":
        dist = np.linalg.norm(x[:, :, None, :] - x[:, None, :, :], axis=-1)
        e = (np.where(off, dist - h, 0.0) ** 2).sum(axis=(1, 2)) / max(off.sum(), 1)
        span = t[-1] - t[0]
        return float(2.0 / span**2 * np.trapezoid(t * e, t))
    if name == "soft_min_clearance":
        from scipy.special import logsumexp

        c = np.stack([o.clearance(x) for o in scenario.obstacles], axis=-1)
        return float(-SOFT_TAU * logsumexp(-c.ravel() / SOFT_TAU))
    raise FormsimError("metric", f"{name!r} is not a surrogate")


def _key(key: str, run: JaxRun) -> tuple[str, int | None]:
    """``(parameter, obstacle index or None)`` of a ``wrt`` key of the run's law."""
    import re

    m = re.fullmatch(r"obstacles\[(\d+)\]\.center", key)
    if m:
        return "obstacles.centers", int(m.group(1))
    if key not in run.keys:
        raise FormsimError(
            "wrt", f"unknown key {key!r}; use {', '.join(run.keys)} or obstacles[k].center"
        )
    return key, None


def value_and_grad(scenario, metric: str = "formation_error", wrt=("protocol.a",)):
    """The metric of the scenario's run and its derivative with respect to each key.

    Parameters
    ----------
    scenario : Scenario
        Supported by :func:`check_supported` (the paper protocol or a rival, rk4 or
        dopri5, still balls, a network or none).
    metric : str
        One of :data:`METRICS`.
    wrt : sequence of str
        Keys of :data:`KEYS`, or ``obstacles[k].center``.

    Returns
    -------
    value : float
    grads : dict of str to float or ndarray
        The derivative with respect to each key, shaped like the key's value.

    Raises
    ------
    FormsimError
        For what the engine does not run, an unknown key or metric, or a run whose
        samples collide (the gradient would pass through the event).
    """
    jax = require_jax()
    run = prepare(scenario)
    if isinstance(wrt, str):
        wrt = (wrt,)
    keys = [_key(k, run) for k in wrt]
    for (_, k), name in zip(keys, wrt, strict=True):
        if k is not None and not 0 <= k < run.m:
            raise FormsimError("wrt", f"{name}: the scenario has {run.m} obstacles")
    if {"formation.distances", "formation.template"} <= set(wrt):
        raise FormsimError(
            "wrt", "formation.distances and formation.template are one parameter; name one"
        )
    if metric not in METRICS:
        raise FormsimError("metric", f"unknown metric {metric!r}; use one of {', '.join(METRICS)}")
    if metric == "soft_min_clearance" and run.m == 0:
        raise FormsimError("metric", "soft_min_clearance needs an obstacle; the scenario has none")
    if metric == "control_effort" and run.net is not None:
        raise FormsimError(
            "metric",
            "control_effort of a run with [network] needs the inputs each agent applied on "
            "its own view, which the gradient's replay does not rebuild; use another metric",
        )
    out = solve_run(run)
    check_finished(run, scenario, out)
    pad, idx = _padded(out["steps"], run.t)
    free = {base: jax.numpy.asarray(run.params[base]) for base, _ in keys}
    ring = _ring_for(run, out["steps"])
    value, grads = _gradient(run, metric, tuple(sorted(free)), ring)(
        _arrays(run), run.params, free, pad, idx
    )
    result = {}
    for (base, k), name in zip(keys, wrt, strict=True):
        g = np.asarray(grads[base])
        result[name] = float(g) if g.ndim == 0 else (g[k].copy() if k is not None else g)
    return float(value), result


def _gradient(run: JaxRun, metric: str, names: tuple, ring: int | None = None):
    """The jitted value and gradient of ``metric`` in the parameters ``names``, on the
    run's accepted steps (:func:`formsim.backends.jax_solve.replay`, each step a
    ``jax.checkpoint``; a delay history of ``ring`` steps)."""
    netcfg = None if run.net is None else run.net[0]
    key = ("grad", run.method, run.kernel, run.law, run.n, run.d, run.m, metric, names)
    key += (netcfg, ring)
    if key not in _RUNNERS:
        jax = require_jax()

        go = _replayer(run, True, ring)
        n, d = run.n, run.d

        def loss(free, s, p, pad, idx):
            q = dict(p, **free)
            if "formation.template" in free:  # the distances of the template's points
                q["formation.distances"] = _template_distances(q["formation.template"])
            ys = go(s, q, pad, idx)[0]
            xs = ys[:, : n * d].reshape(-1, n, d)
            vs = ys[:, n * d :].reshape(-1, n, d)
            us = jax.vmap(lambda tt, x, v: _input(s, q, tt, x, v, run.kernel, run.law))(
                s["t"], xs, vs
            )
            return _metric(run, metric, s["t"], xs, vs, us, q)

        def vg(s, p, free, pad, idx):
            return jax.value_and_grad(loss)(free, s, p, pad, idx)

        _RUNNERS[key] = jax.jit(vg)
    return _RUNNERS[key]


def _template_distances(points):
    """``‖p_i − p_j‖`` of the template's points, 0 on the diagonal (its gradient too)."""
    import jax.numpy as jnp

    diff = points[:, None, :] - points[None, :, :]
    sq = (diff * diff).sum(-1)
    off = ~jnp.eye(points.shape[0], dtype=bool)
    return jnp.where(off, jnp.sqrt(jnp.where(off, sq, 1.0)), 0.0)


def check_finished(run: JaxRun, scenario, out: dict) -> None:
    """Refuse a run that did not reach ``t_final``: a gradient through a collision or a
    failed step means nothing (the metric jumps there)."""
    from .jax_solve import STATUS

    status = STATUS[int(out["status"])]
    if status == "ok":
        return
    if status == "event":
        name = run.events[int(out["event"])]
        what = "meets an obstacle" if name == "obstacle" else "ends in a collision of two agents"
        raise FormsimError(
            "scenario",
            f"the run {what} at t = {float(out['t_event']):.6g} s; a metric's gradient "
            "through an event means nothing (change the start or the gains)",
        )
    raise FormsimError(
        "scenario",
        f"the run failed at t = {float(out['t']):.6g} s ({status}); no gradient of a failed run",
    )
