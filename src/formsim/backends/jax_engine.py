"""JAX twin of the paper protocol, a fixed-step RK4 under ``lax.scan``, and gradients of
a run's metrics with respect to scenario keys (issue 18; work in progress).

Mirrors, term by term, :mod:`formsim.protocols.paper` (eqs. 10, 11, 15 and the
reference term) on the formsim scenario's still ball obstacles, and
:func:`formsim.integrate.rk.rk4_step` on the output grid (one step per output
interval ``time.dt``, as formsim's ``rk4``). tests/test_jax_engine.py pins it to the
numpy and numba backends to 1e-9 and its gradients to central differences of the numba
backend.

What it does not cover yet, each refused by :func:`check_supported` in one line: the
rival protocols, saturation and the CBF filter, ``dopri5`` (adaptive steps with events),
networks, changing worlds (switching or proximity graphs, moving or shaped obstacles),
user laws and user kernels, sparse scenarios. A run that collides is not stopped at its
event: :func:`value_and_grad` refuses a run whose samples come within an obstacle or
closer than the collision distance.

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
    "run_rk4",
    "METRICS",
    "KEYS",
    "value_and_grad",
    "check_no_collision",
    "run_batch",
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
#: Scenario keys it differentiates with respect to (``obstacles[k].center`` too).
KEYS = (
    "protocol.a",
    "protocol.beta",
    "protocol.gamma",
    "reference.gain",
    "formation.distances",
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
    """Refuse, in one line naming the field, what this engine does not run yet."""
    from ..model.world import world_active
    from ..protocols.user import is_user_name

    p = scenario.protocol
    why = None
    if getattr(scenario, "sparse", False):
        why = ("agents.count", "a scenario stored sparsely runs on the sparse engine only")
    elif is_user_name(p.base) or p.base != "paper":
        why = ("protocol.name", f"{p.name!r}: the jax engine runs the paper protocol only, yet")
    elif p.cbf:
        why = ("protocol.name", "the CBF filter is not in the jax engine yet")
    elif scenario.actuator.u_max is not None:
        why = ("actuator.u_max", "saturation is not in the jax engine yet")
    elif not isinstance(p.kernel, str):
        why = ("protocol.kernel", "a user kernel is not in the jax engine; use a named one")
    elif scenario.time.method != "rk4":
        why = ("time.method", f"{scenario.time.method!r}: the jax engine steps rk4 only, yet")
    elif world_active(scenario):
        why = ("world", "switching or proximity graphs, moving or shaped obstacles: not yet")
    if why is not None:
        raise FormsimError(*why)
    from ..model.network import network_active

    if network_active(scenario):
        raise FormsimError("network", "networks are not in the jax engine yet")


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
            from ..protocols.build import build_protocol

            term = build_protocol(sc).reference
            times = np.array([0.0]) if term.times is None else term.times
            vel = np.atleast_2d(term.velocity)
            self.ref = (times, vel, term.mask.astype(float))
        from ..integrate.driver import output_grid

        self.t = output_grid(self.t_final, self.dt)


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
        a["ref_times"], a["ref_vel"], a["ref_mask"] = run.ref
    return a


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
    if s["radius"].shape[0]:
        rel = x[:, None, :] - p["obstacles.centers"][None]
        q = jnp.einsum("imk,imk->im", rel, rel)
        r2, big2 = s["radius"] ** 2, s["detection"] ** 2
        # the outer branch never sees the inner one's value: its gradient stays finite
        safe_q = jnp.where(q > big2, 0.5 * (r2 + big2), q)
        val = -2.0 * p["protocol.gamma"] * (big2 - r2) * (big2 - safe_q) / (safe_q - r2) ** 3
        coef_o = jnp.where(q > big2, 0.0, 2.0 * val)
        u_o = -jnp.einsum("im,imk->ik", coef_o, rel)
    else:
        u_o = jnp.zeros_like(x)
    if "ref_times" in s:
        vel = s["ref_vel"]
        vref = jnp.stack([jnp.interp(t, s["ref_times"], vel[:, k]) for k in range(vel.shape[1])])
        u_r = -p["reference.gain"] * (v - vref[None, :]) * s["ref_mask"][:, None]
    else:
        u_r = jnp.zeros_like(x)
    return u_x, u_v, u_o, u_r


def _scan(s: dict, p: dict, kernel: str, checkpoint: bool):
    """``(x, v, u)`` at the samples ``s["t"]``: RK4, one step per output interval."""
    import jax
    import jax.numpy as jnp

    def f(t, x, v):
        return v, sum(_terms(s, p, t, x, v, kernel))

    def step(carry, th):
        x, v = carry
        t, h = th  # each output interval is one step (the last may be shorter)
        k1x, k1v = f(t, x, v)
        k2x, k2v = f(t + h / 2, x + h / 2 * k1x, v + h / 2 * k1v)
        k3x, k3v = f(t + h / 2, x + h / 2 * k2x, v + h / 2 * k2v)
        k4x, k4v = f(t + h, x + h * k3x, v + h * k3v)
        x1 = x + h / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v1 = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return (x1, v1), (x1, v1)

    body = jax.checkpoint(step) if checkpoint else step
    t = s["t"]
    x0, v0 = p["agents.positions"], p["agents.velocities"]
    _, (xs, vs) = jax.lax.scan(body, (x0, v0), (t[:-1], jnp.diff(t)))
    xs = jnp.concatenate([x0[None], xs])
    vs = jnp.concatenate([v0[None], vs])
    us = jax.vmap(lambda tt, x, v: sum(_terms(s, p, tt, x, v, kernel)))(t, xs, vs)
    return xs, vs, us


_RUNNERS: dict = {}


def _runner(kernel: str, checkpoint: bool, batched: bool = False):
    """The jitted :func:`_scan` (vmapped over the starts when ``batched``), one per kind:
    jax caches its compilations by the inputs' shapes."""
    key = (kernel, checkpoint, batched)
    if key not in _RUNNERS:
        jax = require_jax()

        def one(s, p):
            return _scan(s, p, kernel, checkpoint)

        if batched:

            def many(s, p, x0, v0):
                return jax.vmap(
                    lambda a, b: one(s, {**p, "agents.positions": a, "agents.velocities": b})
                )(x0, v0)

            _RUNNERS[key] = jax.jit(many)
        else:
            _RUNNERS[key] = jax.jit(one)
    return _RUNNERS[key]


def run_rk4(run: JaxRun, params: dict | None = None, checkpoint: bool = True):
    """``(t, x, v, u)`` at the output samples: RK4 with step ``time.dt`` (formsim's
    ``rk4``), the input ``u`` at each sample. Each step is a ``jax.checkpoint`` so that
    reverse-mode memory is the states, not every stage. Jitted once per kernel and
    shapes (:func:`_runner`); under an outer transform (``grad``) it is traced inline."""
    p = run.params if params is None else params
    s = _arrays(run)
    xs, vs, us = _runner(run.kernel, checkpoint)(s, p)
    return s["t"], xs, vs, us


def run_batch(run: JaxRun, x0, v0):
    """``(x, v, u)`` of shape ``(B, T, n, d)``: the run from each start ``x0[b]``,
    ``v0[b]`` (``(B, n, d)``), vectorised with ``vmap`` and jitted."""
    import jax.numpy as jnp

    s = _arrays(run)
    return _runner(run.kernel, False, batched=True)(
        s, run.params, jnp.asarray(x0, dtype=float), jnp.asarray(v0, dtype=float)
    )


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


def run_centers(run: JaxRun):
    """The obstacle centres in force in the traced computation (set by value_and_grad)."""
    return (
        run._centers
        if getattr(run, "_centers", None) is not None
        else run.params["obstacles.centers"]
    )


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


def _key(key: str) -> tuple[str, int | None]:
    import re

    m = re.fullmatch(r"obstacles\[(\d+)\]\.center", key)
    if m:
        return "obstacles.centers", int(m.group(1))
    if key not in KEYS:
        raise FormsimError(
            "wrt", f"unknown key {key!r}; use {', '.join(KEYS)} or obstacles[k].center"
        )
    return key, None


def value_and_grad(scenario, metric: str = "formation_error", wrt=("protocol.a",)):
    """The metric of the scenario's run and its derivative with respect to each key.

    Parameters
    ----------
    scenario : Scenario
        Supported by :func:`check_supported` (the paper protocol, rk4, still balls).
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
    keys = [_key(k) for k in wrt]
    for (_, k), name in zip(keys, wrt, strict=True):
        if k is not None and not 0 <= k < run.m:
            raise FormsimError("wrt", f"{name}: the scenario has {run.m} obstacles")
    if metric not in METRICS:
        raise FormsimError("metric", f"unknown metric {metric!r}; use one of {', '.join(METRICS)}")

    if metric == "soft_min_clearance" and run.m == 0:
        raise FormsimError("metric", "soft_min_clearance needs an obstacle; the scenario has none")

    def loss(free):
        p = dict(run.params, **free)
        t, xs, vs, us = run_rk4(run, p)
        return _metric(run, metric, t, xs, vs, us, p)

    free = {base: jax.numpy.asarray(run.params[base]) for base, _ in keys}
    value, grads = jax.value_and_grad(loss)(free)
    check_no_collision(run, scenario)
    out = {}
    for (base, k), name in zip(keys, wrt, strict=True):
        g = np.asarray(grads[base])
        out[name] = float(g) if g.ndim == 0 else (g[k].copy() if k is not None else g)
    return float(value), out


def check_no_collision(run: JaxRun, scenario, xs=None) -> None:
    """Refuse a run whose samples ``xs`` (default: run now) meet an obstacle or each
    other: this engine does not stop at events yet, and a gradient through a collision
    means nothing."""
    if xs is None:
        xs = run_rk4(run, checkpoint=False)[1]
    xs = np.asarray(xs)
    if run.m:
        rel = xs[:, :, None, :] - run.params["obstacles.centers"][None, None]
        clear = np.sqrt((rel * rel).sum(-1)) - run.radius
        if (clear <= 0).any():
            k = int(np.argwhere(clear <= 0)[0][0])
            raise FormsimError(
                "scenario",
                f"the run meets an obstacle at t = {run.t[k]:g} s; the jax engine does not "
                "stop at events yet, so it gives no gradient through one",
            )
    cd = float(scenario.collision_distance)
    if cd > 0 and run.n > 1:
        diff = xs[:, :, None, :] - xs[:, None, :, :]
        dist = np.where(np.eye(run.n, dtype=bool), np.inf, np.sqrt((diff * diff).sum(-1)))
        if (dist <= cd).any():
            k = int(np.argwhere(dist <= cd)[0][0])
            raise FormsimError(
                "scenario",
                f"two agents meet at t = {run.t[k]:g} s; the jax engine does not stop at "
                "events yet, so it gives no gradient through one",
            )
