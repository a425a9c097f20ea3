"""Figures of large (sparse) runs, bounded in size: a seeded sample of agents, PNG only.

A run of 100,000 agents cannot be drawn agent by agent as the standard figures
(:mod:`formsim.outputs.plotting`) are. These draw

* ``paths.png``: left, every agent's final position as a dot (rasterised), the obstacle
  centres and :data:`SAMPLE_AGENTS` agents drawn with a seeded generator
  (:func:`agent_sample`, said in the title); right, a window of ``2 ZOOM_HALF`` m around
  the obstacle nearest the swarm's centre, with the graph's edges among the agents that
  start in it, their start positions and their displacements over the run as arrows,
  magnified by a round factor said in the title and legend (agents move centimetres in
  a 2 s run: unmagnified paths hide under their markers), and the obstacles at scale; in
  3-D the first two coordinates;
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
#: Half the side of the zoomed window of ``paths.png``, m.
ZOOM_HALF = 4.0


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
    from matplotlib.patches import Circle, Rectangle

    sc = result.scenario
    n = sc.n
    idx = agent_sample(n)
    x = result.x if sc.dim > 1 else np.concatenate([result.x, np.zeros_like(result.x)], -1)
    final = x[-1]
    fig = _figure((12.0, 6.2))
    over, zoom = fig.subplots(1, 2)
    over.scatter(final[:, 0], final[:, 1], s=0.2, c="0.6", linewidths=0, rasterized=True)
    centers = np.array([ob.center[:2] for ob in sc.obstacles]).reshape(-1, 2)
    over.plot(centers[:, 0], centers[:, 1], ".", ms=3, color="tab:red", label="obstacle centres")
    over.plot(final[idx, 0], final[idx, 1], "s", ms=2, color="navy", label="seeded sample")
    # The zoom: a window of ZOOM_HALF around the obstacle nearest the swarm's centre (the
    # sampled agent nearest it without obstacles), so that avoidance is in view.
    mid = final.mean(axis=0)
    if len(centers):
        c = centers[np.argmin(np.linalg.norm(centers - mid, axis=1))]
    else:
        c = final[idx[np.argmin(np.linalg.norm(final[idx] - mid, axis=1))]]
    lo, hi = c - ZOOM_HALF, c + ZOOM_HALF
    over.add_patch(Rectangle(lo, *(hi - lo), fill=False, color="k", lw=1.0))
    over.plot(*c, "s", ms=9, mfc="none", mec="k", mew=1.2, label="zoom (right)")
    over.set_aspect("equal")
    over.set_title(f"all {n:,} agents at t = {result.metrics['t_final']:g} s", fontsize=9)
    over.legend(loc="upper right", fontsize=7, markerscale=1.5)
    inside = np.flatnonzero(((x[0] >= lo) & (x[0] <= hi)).all(axis=1))
    # Agents move a few centimetres in a short run: the paths would hide under their
    # markers, so the displacement x(t_end) - x(0) is drawn as an arrow magnified by `gain`
    # (a round number that makes the largest arrow in the window about 1 m long).
    disp = x[-1, inside] - x[0, inside]
    big = float(np.linalg.norm(disp, axis=1).max()) if inside.size else 0.0
    gain = _round_gain(1.0 / big) if big > 0 else 1.0
    g = sc.graph
    if inside.size:
        pos = np.full(n, -1)
        pos[inside] = np.arange(inside.size)
        rows = np.repeat(np.arange(n), np.diff(g.indptr))
        both = (pos[rows] >= 0) & (pos[g.indices] >= 0) & (rows < g.indices)
        for i, j in zip(rows[both], g.indices[both], strict=True):
            zoom.plot(*x[-1, [i, j]].T[:2], lw=0.5, color="0.75", zorder=1)
    zoom.plot([], [], lw=0.5, color="0.75", label="graph edges (end)")
    zoom.plot(x[0, inside, 0], x[0, inside, 1], "o", ms=3, color="tab:blue", label="start")
    zoom.quiver(
        x[0, inside, 0],
        x[0, inside, 1],
        gain * disp[:, 0],
        gain * disp[:, 1],
        angles="xy",
        scale_units="xy",
        scale=1.0,
        width=0.004,
        color="navy",
        zorder=3,
        label=f"displacement ×{gain:g}",
    )
    for ob in sc.obstacles:
        if np.all(np.abs(ob.center[:2] - c) <= ZOOM_HALF + ob.detection_radius):
            zoom.add_patch(Circle(ob.center[:2], ob.radius, color="tab:red", lw=0))
            zoom.add_patch(
                Circle(ob.center[:2], ob.detection_radius, fill=False, color="tab:red", ls=":")
            )
    zoom.set_xlim(lo[0], hi[0])
    zoom.set_ylim(lo[1], hi[1])
    zoom.set_aspect("equal")
    zoom.legend(loc="upper right", fontsize=7)
    longest = f" (longest {big:.2g} m)" if big > 0 else ""
    zoom.set_title(
        f"{inside.size} agents in a {2 * ZOOM_HALF:g} m window: displacement over the run "
        f"×{gain:g}{longest}\nobstacles red, detection radius dotted",
        fontsize=9,
    )
    for ax in (over, zoom):
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)" if sc.dim > 1 else "(1-D)")
    fig.suptitle(
        f"{sc.name}: {idx.size} of {n:,} agents marked (seeded sample, seed {SAMPLE_SEED}); "
        f"displacements from {result.t.size} stored samples",
        fontsize=10,
    )
    return fig


def _round_gain(raw: float) -> float:
    """The largest of 1, 2, 5 times a power of ten at most ``raw`` (and at least 1)."""
    if raw <= 1.0:
        return 1.0
    e = 10.0 ** np.floor(np.log10(raw))
    return float(max(m * e for m in (1.0, 2.0, 5.0) if m * e <= raw))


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
