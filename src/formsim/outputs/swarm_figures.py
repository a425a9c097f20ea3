"""Figures of large (sparse) runs, bounded in size: a seeded sample of agents, PNG only.

A run of 100,000 agents cannot be drawn agent by agent as the standard figures
(:mod:`formsim.outputs.plotting`) are. These draw

* ``paths.png``: every agent's final position as a dot (rasterised), the obstacles, and
  the paths through the stored samples of :data:`SAMPLE_AGENTS` agents drawn with a
  seeded generator (:func:`agent_sample`, said in the title); in 2-D the plane, in 3-D
  its first two coordinates;
* ``errors.png``: the formation error over the graph's edges, the velocity disagreement
  and ``V`` of eq. (17) at the stored samples.

Only PNG is written: an SVG of 100,000 dots would be tens of megabytes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write

__all__ = ["SAMPLE_AGENTS", "SAMPLE_SEED", "agent_sample", "save_swarm_figures"]

#: Agents whose paths the figures draw (and whose rows trajectory.csv holds).
SAMPLE_AGENTS = 200
#: Seed of the agent sample (through ``numpy.random.SeedSequence``).
SAMPLE_SEED = 0


def agent_sample(n: int, size: int = SAMPLE_AGENTS, seed: int = SAMPLE_SEED) -> np.ndarray:
    """``min(n, size)`` distinct agent indices, sorted, drawn with a seeded generator."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    if n <= size:
        return np.arange(n)
    return np.sort(rng.choice(n, size=size, replace=False))


def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _paths(result):
    from matplotlib.patches import Circle

    sc = result.scenario
    n = sc.n
    idx = agent_sample(n)
    x = result.x
    final = result.event.x if result.event is not None else x[-1]
    fig = _figure((8.0, 7.0))
    ax = fig.add_subplot()
    ax.scatter(
        final[:, 0],
        final[:, 1] if sc.dim > 1 else np.zeros(n),
        s=0.2,
        c="0.6",
        linewidths=0,
        rasterized=True,
        label=f"all {n:,} agents at t = {result.metrics['t_final']:g} s",
    )
    for k, ob in enumerate(sc.obstacles):
        label = f"{len(sc.obstacles)} obstacles" if k == 0 else None
        ax.add_patch(Circle(ob.center[:2], ob.radius, color="tab:red", lw=0, label=label))
    ys = x[:, idx, 1] if sc.dim > 1 else np.zeros((x.shape[0], idx.size))
    ax.plot(x[:, idx, 0], ys, lw=0.8, color="tab:blue")
    ax.plot(x[0, idx, 0], ys[0], "o", ms=2, color="tab:blue", label="sample: start")
    ax.plot(x[-1, idx, 0], ys[-1], "s", ms=2, color="navy", label="sample: end")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    ax.set_title(
        f"{sc.name}: paths of {idx.size} of {n:,} agents (seeded sample, seed {SAMPLE_SEED}), "
        f"{result.t.size} stored samples",
        fontsize=9,
    )
    return fig


def _errors(result):
    sc = result.scenario
    t = result.t
    ef = np.array([sc.formation.edge_error(xs, sc.graph) for xs in result.x])
    v = result.v
    ev = np.linalg.norm(v - v.mean(axis=1, keepdims=True), axis=-1).max(axis=1)
    fig = _figure((7.0, 6.0))
    axes = fig.subplots(3, 1, sharex=True)
    axes[0].plot(t, ef, "o-", ms=3)
    axes[0].set_ylabel("formation error\nover edges (m)")
    axes[0].axhline(sc.formation_tolerance, color="0.5", ls="--", lw=0.8, label="tolerance")
    axes[0].legend(fontsize=8)
    axes[1].plot(t, ev, "o-", ms=3)
    axes[1].set_ylabel("velocity\ndisagreement (m/s)")
    axes[2].plot(t, result.lyapunov, "o-", ms=3)
    axes[2].set_ylabel("V of eq. (17)")
    axes[2].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"{sc.name}: all {sc.n:,} agents, at the {t.size} stored samples "
        f"(every {result.stats.get('stored_every', 1)} steps)",
        fontsize=9,
    )
    return fig


def save_swarm_figures(result, out_dir, dpi: float = 120) -> list[Path]:
    """Write ``paths.png`` and ``errors.png`` of a sparse run into ``out_dir``."""
    from .plotting import missing_glyphs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with missing_glyphs():
        for name, make in (("paths", _paths), ("errors", _errors)):
            fig = make(result)
            path = out / f"{name}.png"
            atomic_write(path, lambda f, fig=fig: fig.savefig(f, dpi=dpi, format="png"))
            written.append(path)
            fig.clear()
    return written
