"""A changing world: switching and proximity graphs (docs/equations.md §11.5-11.6).

Moving obstacles (§11.7) live with the obstacles (:class:`formsim.model.obstacles.Obstacle`,
``velocity`` and ``path``); this module owns the graph over time:

- :class:`GraphSwitch` and :attr:`World.switches`: the graph of ``[graph]`` holds from
  ``t = 0`` and each switch replaces it from its time on (right-continuous);
- :class:`Proximity`: ``a_ij(t) = weight`` while ``||x_i(t) - x_j(t)|| <= range``, else 0,
  with an optional hysteresis band (a link that is on turns off only beyond
  ``range + hysteresis``; with 0, exactly §11.6);
- :class:`GraphLog`: what a run's graph did, as the piecewise-constant adjacency
  ``adjacency[k]`` on ``[times[k], times[k+1])`` (the last up to the run's end), and for a
  proximity graph each link change ``(t, i, j, on)``.

The compiled engine (:mod:`formsim.backends.world`) lands on switch times, locates link
changes like collisions, and returns the :class:`GraphLog` that the diagnostics
(:mod:`formsim.metrics_world`) read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .graph import Graph

__all__ = [
    "GraphLog",
    "GraphSwitch",
    "Proximity",
    "Schedule",
    "World",
    "centers_at",
    "graph_changes",
    "proximity_adjacency",
    "velocities_at",
    "world_active",
]


@dataclass(frozen=True, eq=False)
class GraphSwitch:
    """The graph from time ``t`` (s, > 0) on, until the next switch."""

    t: float
    graph: Graph


@dataclass(frozen=True)
class Proximity:
    """``[graph] kind = "proximity"``: a link ``j -> i`` of weight ``weight`` while agents
    ``i`` and ``j`` are within ``range`` (m) of each other (§11.6).

    ``hysteresis`` (m, >= 0): a link that is on stays on up to ``range + hysteresis``; a
    link that is off turns on at ``range``. With 0 the graph is exactly §11.6's.
    """

    range: float
    weight: float = 1.0
    hysteresis: float = 0.0


@dataclass(frozen=True, eq=False)
class Schedule:
    """A generated schedule, ``[graph] schedule = "periodic"`` or ``"markov"``.

    Kept beside its expansion (:attr:`World.switches`) so that a scenario writes the
    generator back (``to_dict``), not thousands of switches.

    ``"periodic"``: ``graphs[k mod len(graphs)]`` on ``[k period, (k + 1) period)`` (s).
    ``"markov"``: every edge of the initial graph is an independent two-state chain, on at
    ``t = 0``, leaving "on" at ``rate_fail`` and "off" at ``rate_recover`` (1/s), drawn
    from ``SeedSequence(seed, spawn_key=(j, i))`` for the edge ``j -> i``.
    """

    kind: str
    period: float | None = None
    graphs: tuple[Graph, ...] = ()
    rate_fail: float | None = None
    rate_recover: float | None = None
    seed: int = 0


@dataclass(frozen=True, eq=False)
class World:
    """The graph over time: a switching schedule or a proximity graph (or neither).

    ``switches`` are sorted by strictly increasing ``t > 0``; a schedule and a proximity
    graph exclude each other. ``schedule``: the generator the switches were expanded
    from, or None for explicit ``[[graph.switch]]`` entries (or no schedule).
    """

    switches: tuple[GraphSwitch, ...] = ()
    proximity: Proximity | None = None
    schedule: Schedule | None = None

    def graph_at(self, initial: Graph, t: float) -> Graph:
        """The scheduled graph at time ``t`` (right-continuous); ``initial`` before the
        first switch. Not defined for a proximity graph (it depends on the state)."""
        g = initial
        for s in self.switches:
            if s.t <= t:
                g = s.graph
        return g


def graph_changes(scenario) -> list[tuple[float, np.ndarray]]:
    """The schedule's effective changes ``(t, adjacency)``: switches to the adjacency in
    force already are dropped (the right-hand side does not jump there, so the run equals
    the fixed-graph run bit for bit)."""
    current = np.asarray(scenario.graph.adjacency, dtype=float)
    out = []
    for s in scenario.world.switches:
        a = np.asarray(s.graph.adjacency, dtype=float)
        if not np.array_equal(a, current):
            out.append((float(s.t), a))
            current = a
    return out


def world_active(scenario) -> bool:
    """Whether the run needs the changing-world machinery: an effective graph switch, a
    proximity graph, an obstacle that moves, or one with a shape."""
    w = getattr(scenario, "world", None)
    if w is not None and (w.proximity is not None or graph_changes(scenario)):
        return True
    # obstacles that move, or have a shape: the compiled engine only (its exact minima)
    return any(
        getattr(o, "moving", False) or getattr(o, "shape", None) is not None
        for o in scenario.obstacles
    )


def centers_at(obstacles, t) -> np.ndarray:
    """The centres ``O_k(t)`` of ``obstacles`` (§11.7): ``(m, d)`` for a scalar ``t``,
    ``t.shape + (m, d)`` for an array of times (each obstacle's
    :meth:`~formsim.model.obstacles.Obstacle.center_at`)."""
    tt = np.asarray(t, dtype=float)
    flat = tt.reshape(-1)
    obstacles = tuple(obstacles)
    d = obstacles[0].dim if obstacles else 0
    out = np.empty((flat.size, len(obstacles), d))
    for k, o in enumerate(obstacles):
        out[:, k, :] = o.center_at(flat).reshape(flat.size, d)
    return out.reshape(tt.shape + (len(obstacles), d))


def velocities_at(obstacles, t: float) -> np.ndarray:
    """The centres' velocities ``dO_k/dt`` at ``t`` (right-continuous), ``(m, d)``."""
    obstacles = tuple(obstacles)
    d = obstacles[0].dim if obstacles else 0
    out = np.zeros((len(obstacles), d))
    for k, o in enumerate(obstacles):
        out[k] = o.velocity_at(float(t))
    return out


def proximity_adjacency(x, prox: Proximity, previous=None) -> np.ndarray:
    """The proximity graph's adjacency ``(n, n)`` at positions ``x`` ``(n, d)`` (§11.6).

    With ``previous`` (the adjacency just before) and a hysteresis band, a link that was
    on stays on up to ``range + hysteresis``.
    """
    x = np.asarray(x, dtype=float)
    diff = x[:, None, :] - x[None, :, :]
    dist2 = (diff * diff).sum(-1)
    on = dist2 <= prox.range * prox.range
    if previous is not None and prox.hysteresis > 0:
        keep = dist2 <= (prox.range + prox.hysteresis) ** 2
        on |= keep & (np.asarray(previous) != 0)
    np.fill_diagonal(on, False)
    return np.where(on, float(prox.weight), 0.0)


@dataclass(frozen=True, eq=False)
class GraphLog:
    """The graph a run used: ``adjacency[k]`` ``(n, n)`` on ``[times[k], times[k+1])``,
    the last until ``t_end``; ``events`` ``(E, 4)``: each proximity link change
    ``(t, i, j, on)`` (undirected: ``i < j`` stands for both directions)."""

    times: np.ndarray
    adjacency: np.ndarray
    t_end: float
    events: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def at(self, t: float) -> np.ndarray:
        """The adjacency in force at ``t`` (right-continuous)."""
        k = int(np.searchsorted(self.times, t, side="right")) - 1
        return self.adjacency[max(k, 0)]
