"""Scenarios stored sparsely, run through :func:`formsim.simulate`: the sparse engine packaged.

A scenario with more than :data:`~formsim.scenario.generators.SPARSE_MIN_AGENTS` agents on
a ``graph.knn`` graph with ``formation.pairs = "graph"`` (:attr:`Scenario.sparse`) runs on
:mod:`formsim.backends.sparse` (fixed-step RK4, O(N k) per step). This module turns that
run into a normal :class:`~formsim.results.Result`, with nothing of size ``n x n``:

* **thinned samples**: every :func:`~formsim.scenario.budget.stored_every`-th step is
  stored (and the last), so that ``x``, ``v``, ``u`` hold at most
  :data:`~formsim.scenario.budget.STORED_FLOATS_MAX` floats; the engine still checks every
  step for contact and divergence;
* ``u`` at the stored samples is the engine's right-hand side (``dv/dt``); the split into
  terms is not stored (``u_terms`` is empty);
* ``V`` of eq. (17) with the formation potential on the graph's edges (docs/equations.md §9);
* the metrics of :func:`sparse_metrics`: those of :func:`formsim.metrics.compute_metrics`
  with the formation error over the graph's edges (the pairs the law sums over) and the
  distances from ``scipy.spatial.cKDTree`` at the stored samples.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..errors import FormsimError
from ..integrate.outcomes import Outcome
from ..integrate.rk import fixed_step_count
from ..metrics import _claims
from ..model.obstacles import ObstacleField
from ..model.potentials import KERNELS, obstacle_potential
from ..results import EventInfo, Result
from ..scenario.budget import stored_every
from .sparse import SparseSwarm, simulate_sparse

__all__ = [
    "swarm_of",
    "simulate_sparse_scenario",
    "sparse_lyapunov",
    "sparse_metrics",
    "min_agent_distance",
]


def swarm_of(scenario) -> SparseSwarm:
    """The :class:`SparseSwarm` of a scenario stored sparsely (its CSR graph, ``h`` on edges)."""
    g, p = scenario.graph, scenario.protocol
    field = ObstacleField(scenario.obstacles, scenario.dim)
    return SparseSwarm(
        g.indptr,
        g.indices,
        g.weights,
        scenario.formation.edge_distances,
        dim=scenario.dim,
        a=p.a,
        beta=p.beta,
        gamma=p.gamma,
        kernel=p.kernel,
        centers=field.centers,
        radius=field.radius,
        detection_radius=field.detection_radius,
    )


def simulate_sparse_scenario(scenario, progress: Callable[[float], None] | None = None) -> Result:
    """Run a scenario stored sparsely on the sparse engine and package a :class:`Result`.

    ``result.stats`` holds ``backend = "sparse"``, ``stored_every`` (steps between stored
    samples), ``nsteps``, ``nfev`` (4 per step), ``parallel`` and ``wall_time`` (s, the
    integration alone).
    """
    if not scenario.sparse:
        raise FormsimError("backend", "the sparse engine runs only scenarios stored sparsely")
    from . import compile_count

    tc = scenario.time
    swarm = swarm_of(scenario)
    st = swarm.stepper()
    before = compile_count(st._f)
    every = stored_every(swarm.n, swarm.dim, fixed_step_count(tc.t_final, tc.dt))
    run = simulate_sparse(
        swarm,
        scenario.positions,
        scenario.velocities,
        tc.t_final,
        tc.dt,
        every=every,
        progress=progress,
    )
    after = compile_count(st._f)
    compiled = "compiled" if after[1] > before[1] else "loaded" if after[0] > before[0] else None
    t, x, v = run.t, run.x, run.v
    status, message, event = run.status, run.message, run.event
    u = np.empty_like(x)
    out = np.empty(swarm.state_size)
    m = swarm.n * swarm.dim
    with np.errstate(all="ignore"):
        for k in range(t.size):
            st.rhs(swarm.pack(x[k], v[k]), out)
            u[k] = out[m:].reshape(swarm.n, swarm.dim)
        lyap = sparse_lyapunov(scenario, x, v)
    bad = ~np.isfinite(lyap) | ~np.isfinite(u).all(axis=(1, 2))
    if bad.any():
        k = int(np.argmax(bad))
        if k == 0:
            raise FormsimError(
                "agents",
                "the run cannot start: the input or V of eq. (17) is not finite (overflow) at "
                "the initial state, t=0 s; lower the gains or the initial speeds",
            )
        t_bad = float(t[k])
        t, x, v, u, lyap = t[:k], x[:k], v[:k], u[:k], lyap[:k]
        agents = tuple(int(i) for i in np.flatnonzero(~np.isfinite(u[-1]).all(axis=1)))
        event = EventInfo("nonfinite", float(t[-1]), agents, None, x[-1].copy(), v[-1].copy())
        status = "diverged"
        why = Outcome.QUANTITY_OVERFLOW.message(reason="the input u or V of eq. (17)", t=t_bad)
        message = f"diverged after t={float(t[-1]):.6f} s: {why}"
    metrics = sparse_metrics(scenario, t, x, v, u, lyap, status, event)
    nsteps = int(run.stats["nsteps"])
    stats = {
        "method": "rk4",
        "backend": "sparse",
        "nfev": 4 * nsteps,
        "nsteps": nsteps,
        "nrejected": 0,
        "event_scan_capped": 0,
        "stored_every": every,
        "parallel": bool(run.stats["parallel"]),
        "wall_time": float(run.stats["wall_time"]),
        "compiled": compiled,
    }
    return Result(scenario, t, x, v, u, {}, lyap, status, message, metrics, event, stats, u)


def sparse_lyapunov(scenario, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``V`` of eq. (17) at samples ``(S, n, d)`` -> ``(S,)``, in ``O(N k)`` per sample.

    Kinetic energy, ``1/2 Σ_edges a_ij a φ(s_ij, h_ij)`` (the formation potential over the
    pairs the law sums over, as :meth:`FormationTerm.potential` with ``w_ij = a_ij``) and
    ``Σ_i Σ_k U_k(x_i)`` over the agents within each detection radius (cKDTree).
    """
    from scipy.spatial import cKDTree

    g, f, p = scenario.graph, scenario.formation, scenario.protocol
    kernel = KERNELS[p.kernel]()
    obs = scenario.obstacles
    centers = np.array([o.center for o in obs]).reshape(-1, scenario.dim)
    radius = np.array([o.radius for o in obs])
    big_r = np.array([o.detection_radius for o in obs])
    out = np.empty(x.shape[0])
    for k in range(x.shape[0]):
        kinetic = 0.5 * float(np.einsum("ij,ij->", v[k], v[k]))
        diff = x[k][g.rows] - x[k][g.indices]
        s = np.einsum("ij,ij->i", diff, diff)
        formation = 0.5 * float((p.a * g.weights * kernel.value(s, f.edge_distances)).sum())
        avoid = 0.0
        if len(obs) and p.gamma != 0:
            near = cKDTree(x[k]).query_ball_point(centers, big_r)
            for j, agents in enumerate(near):
                if agents:
                    dd = x[k][agents] - centers[j]
                    q = np.einsum("ij,ij->i", dd, dd)
                    avoid += float(obstacle_potential(q, radius[j], big_r[j], p.gamma).sum())
        out[k] = kinetic + formation + avoid
    return out


def min_agent_distance(x_all: np.ndarray) -> float | None:
    """``min over samples and pairs of ||x_i - x_j||`` for ``(S, n, d)``, via cKDTree.

    At the stored samples only (thinned for large runs). The one place the sparse path
    measures agent distances, so that a continuous-time minimum can replace it.
    """
    from scipy.spatial import cKDTree

    if x_all.shape[1] < 2:
        return None
    return float(min(cKDTree(xs).query(xs, k=2)[0][:, 1].min() for xs in x_all))


def _obstacle_clearances(scenario, x_all: np.ndarray, x: np.ndarray):
    """Per obstacle the min over samples of ``δ - r`` (nearest agent), and per stored
    sample whether any agent is within a detection radius."""
    from scipy.spatial import cKDTree

    obs = scenario.obstacles
    if not obs:
        return [], np.zeros(x.shape[0], dtype=bool)
    centers = np.array([o.center for o in obs])
    radius = np.array([o.radius for o in obs])
    big_r = np.array([o.detection_radius for o in obs])
    clear = np.full(len(obs), np.inf)
    inside = np.zeros(x.shape[0], dtype=bool)
    for k, xs in enumerate(x_all):
        near, _ = cKDTree(xs).query(centers, k=1)
        clear = np.minimum(clear, near - radius)
        if k < x.shape[0]:
            inside[k] = bool((near <= big_r).any())
    return [float(c) for c in clear], inside


def sparse_metrics(scenario, t, x, v, u, lyapunov, status, event=None) -> dict:
    """The metrics of :func:`formsim.metrics.compute_metrics` for a run stored sparsely.

    Departures, for ``O(N k)`` memory: ``formation_error`` (and claims C1, C4) is the max
    over the graph's edges of ``| ||x_i - x_j|| - h_ij |`` (the pairs the formation law
    sums over), not over all pairs; distances and clearances are taken at the stored
    samples (and the event state) with cKDTree. Overflows are ``None``, as there.
    """
    g, f = scenario.graph, scenario.formation
    ftol, vtol = scenario.formation_tolerance, scenario.velocity_tolerance
    with np.errstate(all="ignore"):
        ef = np.array([f.edge_error(xs, g) for xs in x])
        ev = np.linalg.norm(v - v.mean(axis=1, keepdims=True), axis=-1).max(axis=1)
        ok = (ef < ftol) & (ev < vtol)
        conv = None
        if status == "ok" and ok[-1]:
            bad = np.flatnonzero(~ok)
            conv = float(t[0] if bad.size == 0 else t[bad[-1] + 1])
        x_all = x if event is None else np.concatenate([x, event.x[None]], axis=0)
        clear, inside = _obstacle_clearances(scenario, x_all, x)
        if event is not None and event.obstacle is not None:
            clear[event.obstacle] = 0.0
        effort = float(np.trapezoid((u * u).sum(axis=(1, 2)), t)) if t.size > 1 else 0.0
        dv = np.diff(lyapunov)
        max_inc = float(dv.max()) if dv.size else 0.0
        metrics = {
            "formation_error": float(ef[-1]),
            "velocity_disagreement": float(ev[-1]),
            "convergence_time": conv,
            "min_agent_distance": min_agent_distance(x_all),
            "min_obstacle_clearance": clear,
            "control_effort": effort,
            "lyapunov_initial": float(lyapunov[0]),
            "lyapunov_final": float(lyapunov[-1]),
            "lyapunov_max_increase": max_inc,
            "max_control": float(np.linalg.norm(u, axis=-1).max()),
            "t_final": float(t[-1] if event is None else event.t),
        }
    hit = event is not None and event.obstacle is not None
    metrics["claims"] = _claims(scenario, t, ef, ev, clear, inside, lyapunov, max_inc, status, hit)
    for key, value in metrics.items():
        if isinstance(value, float) and not np.isfinite(value):
            metrics[key] = None
    metrics["min_obstacle_clearance"] = [c if np.isfinite(c) else None for c in clear]
    return metrics
