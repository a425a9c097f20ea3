"""What the graph of one run did (docs/equations.md §11.5-11.6), from its log.

Everything here reads a :class:`~formsim.model.world.GraphLog`: the piecewise-constant
adjacency the run used, ``adjacency[k]`` on ``[times[k], times[k+1])`` (the last up to
``t_end``), and a proximity graph's link changes ``(t, i, j, on)``. Nothing reads the
trajectory. Conventions as :class:`~formsim.model.graph.Graph`: ``a_ij > 0`` means agent
``i`` receives from ``j`` (the directed link ``j -> i``); a graph has a **spanning tree**
when some agent (a root) reaches every agent along directed links
(:attr:`Graph.has_spanning_tree <formsim.model.graph.Graph.has_spanning_tree>`).

The report is about the graph as a function of time, ``A(t)`` on ``[0, t_end)``: the
log's entries are read as **effective intervals** (:func:`effective_intervals`): an entry
of zero length (two entries at one instant, or one at ``t_end``) holds at no time and is
dropped, and consecutive entries with the same adjacency (weights included, the diagonal
ignored) are one interval. A *graph change* is a boundary between effective intervals.
The graph is constant on each, so every time fraction and time mean is an exact sum.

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

__all__ = ["world_report", "effective_intervals", "spanning_tree", "joint_windows"]


def spanning_tree(adjacency) -> bool:
    """Whether the graph ``adjacency`` ``(n, n)`` has a directed spanning tree (the rule of
    :attr:`formsim.model.graph.Graph.has_spanning_tree`: one source component in the
    condensation)."""
    a = np.asarray(adjacency) > 0
    np.fill_diagonal(a, False)  # a self-loop reaches no one else; Graph refuses one
    # two agents that receive from no one would both have to be roots: no tree (a cheap
    # test that settles most sparse graphs and the first unions of a window)
    if np.count_nonzero(~a.any(axis=1)) > 1:
        return False
    return Graph(a.astype(float), warn=False).has_spanning_tree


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


def effective_intervals(log: GraphLog, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The graph of ``log`` as a function of time on ``[0, t_end)`` (module docstring).

    Returns
    -------
    start, end : ndarray, shape (K,)
        Interval ``k`` is ``[start[k], end[k])`` (s); ``end[k] = start[k+1]``, the last
        ``end`` is ``t_end``; every length is positive, except for ``t_end = 0``: then one
        interval ``[0, 0)`` holds the graph in force at 0.
    adjacency : ndarray, shape (K, n, n)
        The graph on each, with a zero diagonal; consecutive ones differ.
    """
    times, adj, t_end = _check(log, n)
    upto = times <= t_end  # entries after the run's end never held
    start = np.clip(times[upto], 0.0, t_end)
    a = adj[upto].copy()
    a[:, np.arange(n), np.arange(n)] = 0.0  # a self-loop is no link (Graph refuses one)
    end = np.append(start[1:], t_end)
    held = end > start
    if not held.any():  # t_end = 0: the graph in force at 0, for no time
        return np.zeros(1), np.zeros(1), a[-1:]
    start, a = start[held], a[held]
    new = np.ones(start.size, dtype=bool)
    new[1:] = np.any(a[1:] != a[:-1], axis=(1, 2))
    start, a = start[new], a[new]
    return start, np.append(start[1:], t_end), a


def joint_windows(
    start: np.ndarray, links: np.ndarray, tree=None
) -> tuple[list[tuple[float, float]], int]:
    """The greedy joint-connectivity windows (module docstring).

    Parameters
    ----------
    start : ndarray, shape (K,)
        The effective intervals' starts (s), increasing: each ``start[k]``, ``k >= 1``,
        is a graph change.
    links : ndarray of bool, shape (K, n, n)
        The graph of each interval.
    tree : callable, optional
        ``tree(a)`` for a boolean ``(n, n)``: whether it has a spanning tree
        (:func:`spanning_tree` by default; the report passes a memoised one).

    Returns
    -------
    windows : list of (float, float)
        ``[(t_a, t_b), ...]``, s.
    tail : int
        The first interval of the tail after the last window.
    """
    tree = spanning_tree if tree is None else tree
    windows = []
    lo = 0
    union = np.zeros(links.shape[1:], dtype=bool)
    for k in range(1, len(start)):
        union |= links[k - 1]
        # a change at start[k]: does the union over [start[lo], start[k]) have a tree?
        if tree(union):
            windows.append((float(start[lo]), float(start[k])))
            lo = k
            union = np.zeros_like(union)
    return windows, lo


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
            The graph changes in ``(0, t_end)``: boundaries between effective intervals
            (:func:`effective_intervals`).
        ``links``
            Directed links: ``min``, ``max``, ``mean`` over the effective intervals
            (each counted once), ``time_mean`` (weighted by their lengths; None when
            ``t_end = 0``), ``initial`` (the first interval's) and ``final`` (the last
            one's: the graph the run ended on).
        ``spanning_tree``
            ``fraction`` of ``[0, t_end]`` with a spanning tree (None when ``t_end =
            0``), ``time`` (s), ``initial``, ``final`` (bools, of the first and the last
            interval).
        ``proximity``
            The link changes by ``t_end`` of a proximity graph: ``events``, ``on``,
            ``off`` (0 for a switching graph; each counts an undirected pair, both
            directions).
        ``joint``
            ``windows``: ``[[t_a, t_b], ...]`` (s); ``count``; ``max_length`` (s, None
            without windows); ``tail``: ``{"start", "end", "jointly_connected"}``, what
            follows the last window, never empty but for ``t_end = 0``
            (``jointly_connected`` None then); ``tail_disconnected``: its union has no
            spanning tree.
        ``series``
            For the figure: ``t`` (each effective interval's start, s), ``links``
            (ints) and ``spanning_tree`` (bools) per interval, ``t_end``.
        ``events_series``
            For the figure: ``t`` (s) and ``on`` (bools) of the proximity link changes.
    """
    start, end, adj = effective_intervals(log, n)
    t_end = float(log.t_end)
    length = end - start
    a = adj > 0
    links = a.sum(axis=(1, 2)).astype(np.int64)
    seen: dict[bytes, bool] = {}  # a proximity graph comes back to the same graphs

    def tree(m: np.ndarray) -> bool:
        key = np.packbits(m).tobytes()
        if key not in seen:
            seen[key] = spanning_tree(m)
        return seen[key]

    trees = np.array([tree(m) for m in a], dtype=bool)
    windows, tail = joint_windows(start, a, tree)
    tail_ok = spanning_tree(a[tail:].any(axis=0)) if t_end > start[tail] else None
    ev = np.asarray(log.events, dtype=float).reshape(-1, 4)
    ev = ev[ev[:, 0] <= t_end]
    on = ev[:, 3] != 0
    span = [b - s for s, b in windows]
    return {
        "t_end": t_end,
        "n": int(n),
        "changes": int(start.size - 1),
        "links": {
            "min": int(links.min()),
            "max": int(links.max()),
            "mean": float(links.mean()),
            "time_mean": float((links * length).sum() / t_end) if t_end > 0 else None,
            "initial": int(links[0]),
            "final": int(links[-1]),
        },
        "spanning_tree": {
            "fraction": float((length * trees).sum() / t_end) if t_end > 0 else None,
            "time": float((length * trees).sum()),
            "initial": bool(trees[0]),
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
            "tail": {"start": float(start[tail]), "end": t_end, "jointly_connected": tail_ok},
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
