"""What the graph of one run did (docs/equations.md §11.5-11.6), from its log.

Everything here reads a :class:`~formsim.model.world.GraphLog`: the piecewise-constant
adjacency the run used, ``adjacency[k]`` on ``[times[k], times[k+1])`` (the last up to
``t_end``), and a proximity graph's link changes ``(t, i, j, on)``. Nothing reads the
trajectory. Conventions as :class:`~formsim.model.graph.Graph`: ``a_ij > 0`` means agent
``i`` receives from ``j`` (the directed link ``j -> i``); a graph has a **spanning tree**
when some agent (a root) reaches every agent along directed links
(:attr:`Graph.has_spanning_tree <formsim.model.graph.Graph.has_spanning_tree>`).

The graph is constant between changes, so every time fraction and time mean is an exact
sum over the intervals; an interval of zero length (two changes at one instant) holds at
no time and counts nowhere but in :data:`changes`.

**Joint connectivity.** Switching and proximity graphs need not have a spanning tree at
each instant; consensus results ask instead that the union of the graphs over bounded
windows has one. From ``t_a = 0``, a window ``[t_a, t_b)`` ends at the first graph change
``t_b > t_a`` at which the union of the graphs in force over ``[t_a, t_b)`` has a
spanning tree, and the next window starts at ``t_b`` (greedy: the shortest windows that
end on changes). What follows the last window up to ``t_end`` is the *tail*; it is
*not jointly connected* when the union over it has no spanning tree.
"""

from __future__ import annotations

import math

import numpy as np

from .model.graph import Graph
from .model.world import GraphLog

__all__ = ["world_report", "intervals", "spanning_tree", "joint_windows"]


def spanning_tree(adjacency) -> bool:
    """Whether the graph ``adjacency`` ``(n, n)`` has a directed spanning tree (the rule of
    :attr:`formsim.model.graph.Graph.has_spanning_tree`: one source component in the
    condensation)."""
    a = (np.asarray(adjacency) > 0).astype(float)
    np.fill_diagonal(a, 0.0)  # a self-loop reaches no one else; Graph refuses one
    return Graph(a, warn=False).has_spanning_tree


def _check(log: GraphLog, n: int) -> tuple[np.ndarray, np.ndarray, float]:
    from .errors import FormsimError

    times = np.asarray(log.times, dtype=float).ravel()
    adj = np.asarray(log.adjacency, dtype=float)
    t_end = float(log.t_end)
    if adj.ndim != 3 or adj.shape[1:] != (n, n):
        raise FormsimError(
            "log.adjacency", f"must be (K, {n}, {n}) for {n} agents, got {list(adj.shape)}"
        )
    if times.size != adj.shape[0] or times.size < 1:
        raise FormsimError(
            "log.times", f"has {times.size} times for {adj.shape[0]} adjacencies; give one each"
        )
    if not (np.isfinite(times).all() and math.isfinite(t_end)):
        raise FormsimError("log.times", "must be finite, and so must log.t_end")
    if np.any(np.diff(times) < 0):
        raise FormsimError("log.times", "must not decrease")
    if times[0] > 0 or t_end < 0:
        raise FormsimError(
            "log.times",
            f"starts at {times[0]:g} s and t_end is {t_end:g} s; the log must cover "
            "[0, t_end] from times[0] <= 0",
        )
    return times, adj, t_end


def intervals(log: GraphLog) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The log's intervals within ``[0, t_end]``.

    Returns
    -------
    start, end : ndarray, shape (K,)
        ``adjacency[k]`` holds on ``[start[k], end[k])`` (s), clipped to ``[0, t_end]``
        (length 0 for a graph that never held there).
    index : ndarray of int, shape (K,)
        The entries of ``log.adjacency`` (those that start at or before ``t_end``).
    """
    times = np.asarray(log.times, dtype=float).ravel()
    t_end = float(log.t_end)
    keep = np.flatnonzero(times <= t_end)
    if keep.size == 0:
        keep = np.array([0])
    start = np.clip(times[keep], 0.0, t_end)
    end = np.append(start[1:], t_end)
    return start, end, keep


def joint_windows(start, held, links) -> tuple[list[tuple[float, float]], float]:
    """The greedy joint-connectivity windows (module docstring).

    Parameters
    ----------
    start : ndarray, shape (K,)
        The intervals' starts (s), non-decreasing; interval ``k`` ends at ``start[k+1]``.
    held : ndarray of bool, shape (K,)
        Whether interval ``k`` has a positive length (only those enter a union).
    links : ndarray of bool, shape (K, n, n)
        The graph of each interval.

    Returns
    -------
    windows : list of (float, float)
        ``[(t_a, t_b), ...]``, s.
    tail_start : float
        Where the tail after the last window starts (s).
    """
    windows = []
    lo = 0
    union = np.zeros(links.shape[1:], dtype=bool)
    for k in range(1, len(start)):
        if held[k - 1]:
            union |= links[k - 1]
        # a change at start[k]: does the union over [start[lo], start[k]) have a tree?
        if start[k] > start[lo] and spanning_tree(union):
            windows.append((float(start[lo]), float(start[k])))
            lo = k
            union = np.zeros_like(union)
    return windows, float(start[lo])


def world_report(log: GraphLog, n: int) -> dict:
    """What the graph of ``log`` did over ``[0, t_end]`` (§11.5-11.6), as plain data.

    Parameters
    ----------
    log : GraphLog
        The run's graph over time (:class:`formsim.model.world.GraphLog`): ``times``
        ``(K,)`` s, non-decreasing from ``times[0] <= 0``; ``adjacency`` ``(K, n, n)``;
        ``t_end`` s, the time the run reached; ``events`` ``(E, 4)`` ``(t, i, j, on)``.
    n : int
        Agents (checked against the log).

    Returns
    -------
    dict
        JSON-ready: ints, floats, bools, lists, None; never inf or NaN, None where a
        quantity is undefined (noted per key). Links are directed: the ordered pairs
        ``(i, j)``, ``i != j``, with ``a_ij > 0``.

        ``t_end``, ``n``
            The time reported on (s) and the agents.
        ``changes``
            The graph changes in ``(0, t_end]``: entries of the log whose adjacency
            differs from the one before.
        ``links``
            Directed links: ``min``, ``max``, ``mean`` over the graphs that held for a
            positive time (each counted once), ``time_mean`` (weighted by how long each
            held; None when ``t_end = 0``), ``initial`` (at 0) and ``final`` (at
            ``t_end``).
        ``spanning_tree``
            ``fraction`` of ``[0, t_end]`` with a spanning tree (None when ``t_end =
            0``), ``time`` (s), ``initial``, ``final`` (bools, at 0 and at ``t_end``).
        ``proximity``
            The link changes by ``t_end`` of a proximity graph: ``events``, ``on``,
            ``off`` (0 for a switching graph; each counts an undirected pair, both
            directions).
        ``joint``
            ``windows``: ``[[t_a, t_b], ...]`` (s); ``count``; ``max_length`` (s, None
            without windows); ``tail``: ``{"start", "end", "jointly_connected"}``, what
            follows the last window (``jointly_connected`` None when it is empty);
            ``tail_disconnected``: the tail is not empty and its union has no spanning
            tree.
        ``series``
            For the figure: ``t`` (each interval's start, s), ``links`` (ints) and
            ``spanning_tree`` (bools) per interval, ``t_end``.
        ``events_series``
            For the figure: ``t`` (s) and ``on`` (bools) of the proximity link changes.
    """
    times, adj, t_end = _check(log, n)
    start, end, index = intervals(log)
    length = end - start
    held = length > 0
    a = adj[index] > 0
    off = ~np.eye(n, dtype=bool)
    a &= off  # the diagonal is no link
    links = a.sum(axis=(1, 2)).astype(np.int64)
    trees = np.array([spanning_tree(m) for m in a], dtype=bool)
    kept = adj[index]
    changes = int(sum(not np.array_equal(kept[k], kept[k - 1]) for k in range(1, len(kept))))
    lk = links[held] if held.any() else links[:1]  # t_end = 0: the graph at 0
    first = int(np.flatnonzero(held)[0]) if held.any() else 0

    windows, tail_start = joint_windows(start, held, a)
    tail_idx = np.flatnonzero((start >= tail_start) & held)
    if tail_idx.size:
        tail_union = a[tail_idx].any(axis=0)
        tail_ok = spanning_tree(tail_union)
    else:
        tail_ok = None
    ev = np.asarray(log.events, dtype=float).reshape(-1, 4)
    ev = ev[ev[:, 0] <= t_end]
    on = ev[:, 3] != 0
    span = [b - s for s, b in windows]
    return {
        "t_end": t_end,
        "n": int(n),
        "changes": changes,
        "links": {
            "min": int(lk.min()),
            "max": int(lk.max()),
            "mean": float(lk.mean()),
            "time_mean": float((links * length).sum() / t_end) if t_end > 0 else None,
            "initial": int(links[first]),
            "final": int(links[-1]),
        },
        "spanning_tree": {
            "fraction": float((length * trees).sum() / t_end) if t_end > 0 else None,
            "time": float((length * trees).sum()),
            "initial": bool(trees[first]),
            "final": bool(trees[-1]),
        },
        "proximity": {
            "events": int(ev.shape[0]),
            "on": int(on.sum()),
            "off": int((~on).sum()),
        },
        "joint": {
            "windows": [[s, b] for s, b in windows],
            "count": len(windows),
            "max_length": float(max(span)) if span else None,
            "tail": {"start": tail_start, "end": t_end, "jointly_connected": tail_ok},
            "tail_disconnected": tail_ok is False,
        },
        "series": {
            "t": [float(s) for s in start],
            "links": [int(k) for k in links],
            "spanning_tree": [bool(b) for b in trees],
            "t_end": t_end,
        },
        "events_series": {"t": [float(s) for s in ev[:, 0]], "on": [bool(b) for b in on]},
    }
