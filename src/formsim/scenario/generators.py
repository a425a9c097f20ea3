"""Generators for large scenarios: jittered grids, k-nearest-neighbour pairs, random obstacles,
and the graph schedules of a changing world (periodic and Markov switching, §11.5).

They let a TOML file describe 100,000 agents in a few lines (docs/scenarios.md,
"Generators"). Every draw comes from a ``numpy.random.Generator`` seeded through
``numpy.random.SeedSequence``; neighbours come from ``scipy.spatial.cKDTree``. Each
error is a one-line :class:`~formsim.errors.ScenarioError` naming the key.
"""

from __future__ import annotations

import numpy as np

from ..checks import bounded, real_array, real_scalar
from ..errors import ScenarioError
from .schema import _integer, _number

__all__ = [
    "SPARSE_MIN_AGENTS",
    "MAX_KNN",
    "MAX_GENERATED_OBSTACLES",
    "OBSTACLE_DRAW_ROUNDS",
    "grid_points",
    "knn_edges",
    "generate_obstacles",
    "MAX_SWITCHES",
    "MAX_SWITCH_ENTRIES",
    "periodic_switches",
    "markov_switches",
]

#: Above this many agents, a scenario with ``graph.knn`` and ``formation.pairs = "graph"``
#: is stored sparsely (CSR graph, desired distances on its edges) and runs on the sparse
#: engine; at or below it every scenario is stored and checked densely, as before.
SPARSE_MIN_AGENTS = 1000
#: The largest ``graph.knn``: the graph then has at most ``2 MAX_KNN n`` edges.
MAX_KNN = 64
#: The most obstacles one ``[[obstacles]]`` generator entry may draw.
MAX_GENERATED_OBSTACLES = 100_000
#: Rounds of candidate draws an obstacle generator makes before giving up; each round
#: draws ``max(1024, 4 x missing)`` candidates.
OBSTACLE_DRAW_ROUNDS = 20
#: The most graph switches a schedule may hold (explicit entries or a generator's).
MAX_SWITCHES = 100_000
#: The most adjacency entries all the switches' graphs may hold together (1 GiB of floats):
#: each switch of a Markov schedule stores its own ``n x n`` matrix.
MAX_SWITCH_ENTRIES = 2**27


def grid_points(spec: dict, n: int, dim: int, rng: np.random.Generator, where: str) -> np.ndarray:
    """``n`` points of a square (cubic) grid of spacing ``grid``, jittered, shifted by ``center``.

    The grid has ``s = ceil(n^(1/d))`` points per side and is filled in row-major order
    (the last coordinate fastest); each coordinate then moves by an independent uniform
    draw in ``[-jitter, jitter]`` (``jitter < grid / 2``, so points stay distinct).
    """
    spacing = _number(spec, "grid", where, positive=True)
    jitter = _number(spec, "jitter", where, 0.0, nonnegative=True)
    if not jitter < spacing / 2:
        raise ScenarioError(
            f"{where}.jitter",
            f"({jitter:g}) must be below half the grid spacing ({spacing / 2:g} m), so that "
            "jittered points stay distinct",
        )
    center = real_array(f"{where}.center", spec.get("center", [0.0] * dim), ndim=1)
    if center.size != dim:
        raise ScenarioError(f"{where}.center", f"needs {dim} coordinates")
    side = max(1, int(np.ceil(n ** (1.0 / dim))))
    while side**dim < n:  # the float root may fall one short
        side += 1
    while side > 1 and (side - 1) ** dim >= n:
        side -= 1
    if not spacing * side < 1e150:
        raise ScenarioError(
            f"{where}.grid",
            f"({spacing:g} m) x {side} points per side exceeds the coordinate limit 1e150 m",
        )
    idx = np.unravel_index(np.arange(n), (side,) * dim)
    pts = np.column_stack(idx).astype(float) * spacing
    if jitter > 0:
        pts += rng.uniform(-jitter, jitter, size=(n, dim))
    pts += center
    bounded(where, pts)
    return pts


def knn_edges(points: np.ndarray, k: int, symmetric: bool, field: str = "graph.knn"):
    """The k-nearest-neighbour edges of ``points`` ``(n, d)`` as sorted CSR ``(indptr, indices)``.

    Agent ``i`` receives from its ``k`` nearest points (``scipy.spatial.cKDTree``); with
    ``symmetric`` the reverse edges are added too (the union: ``a_ij = a_ji``, at least ``k``
    neighbours each), else the graph is directed with in-degree exactly ``k``.
    """
    from scipy.spatial import cKDTree

    n = points.shape[0]
    if k > n - 1:
        raise ScenarioError(field, f"({k}) must be at most the agent count minus one ({n - 1})")
    if k > MAX_KNN:
        raise ScenarioError(field, f"({k}) must be at most {MAX_KNN}")
    dist, nb = cKDTree(points).query(points, k=k + 1)
    dist, nb = dist.reshape(n, k + 1), nb.reshape(n, k + 1)
    scale = max(1.0, float(np.abs(points).max()))
    same = np.flatnonzero(dist[:, 1] <= 1e-12 * scale)
    if same.size:
        i = int(same[0])
        j = int(nb[i, 1]) if nb[i, 1] != i else int(nb[i, 0])
        raise ScenarioError(
            "formation.template",
            f"points {min(i, j)} and {max(i, j)} coincide; template points must differ",
        )
    rows = np.repeat(np.arange(n, dtype=np.int64), k)
    cols = nb[:, 1:].reshape(-1).astype(np.int64)
    keep = cols != rows  # the point itself comes first (distances are distinct from 0)
    rows, cols = rows[keep], cols[keep]
    if symmetric:
        rows, cols = np.concatenate([rows, cols]), np.concatenate([cols, rows])
    key = np.unique(rows * n + cols)
    rows, cols = key // n, key % n
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    return indptr, cols


def _radius_range(spec: dict, where: str) -> tuple[float, float]:
    raw = spec.get("radius")
    if raw is None:
        raise ScenarioError(f"{where}.radius", "missing required key")
    if isinstance(raw, list):
        arr = real_array(f"{where}.radius", raw, ndim=1)
        if arr.size != 2 or not (0 < arr[0] <= arr[1]):
            raise ScenarioError(
                f"{where}.radius", "a range is [lo, hi] with 0 < lo <= hi, in m (or one number)"
            )
        return float(arr[0]), float(arr[1])
    r = real_scalar(f"{where}.radius", raw, positive=True)
    return r, r


def generate_obstacles(spec: dict, where: str, dim: int, positions: np.ndarray):
    """Obstacle centres, radii and detection radii drawn by one ``[[obstacles]]`` generator.

    ``count`` obstacles with centres uniform in ``region`` and radii uniform in ``radius``
    (``[lo, hi]``, or one number), each kept at least ``clearance`` m (surface to agent)
    from every initial position; candidates that come closer are redrawn, for at most
    :data:`OBSTACLE_DRAW_ROUNDS` rounds. Seeded by ``seed`` through ``SeedSequence``.

    Returns ``(centers (m, d), radius (m,), detection_radius (m,))``.
    """
    from scipy.spatial import cKDTree

    for key in ("center",):
        if key in spec:
            raise ScenarioError(
                f"{where}.{key}", "does not apply with count (the generator draws the centres)"
            )
    for key in ("shape", "points", "size", "angle"):
        if key in spec:
            raise ScenarioError(
                f"{where}.{key}",
                "does not apply with count (the generator draws balls); give a shape its "
                "own [[obstacles]] entry",
            )
    for key in ("velocity", "path"):
        if key in spec:
            raise ScenarioError(
                f"{where}.{key}",
                "does not apply with count (the generator draws still obstacles); "
                "give a moving obstacle its own [[obstacles]] entry with center",
            )
    count = _integer(spec, "count", where, minimum=1)
    if count > MAX_GENERATED_OBSTACLES:
        raise ScenarioError(
            f"{where}.count", f"({count}) must be at most {MAX_GENERATED_OBSTACLES}"
        )
    lo_r, hi_r = _radius_range(spec, where)
    big_r = _number(spec, "detection_radius", where, positive=True)
    if not big_r > hi_r:
        raise ScenarioError(
            f"{where}.detection_radius", f"({big_r:g}) must exceed the largest radius ({hi_r:g})"
        )
    clearance = _number(spec, "clearance", where, 0.0, nonnegative=True)
    seed = _integer(spec, "seed", where, 0)
    if "region" not in spec:
        raise ScenarioError(f"{where}.region", "missing required key")
    box = real_array(f"{where}.region", spec["region"], ndim=2)
    if box.shape != (2, dim):
        raise ScenarioError(
            f"{where}.region",
            f"must be [[lo...], [hi...]] with {dim} coordinates each, got shape {box.shape}",
        )
    if (box[1] < box[0]).any():
        raise ScenarioError(f"{where}.region", "each upper bound must be >= its lower bound")
    bounded(f"{where}.region", box)
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    tree = cKDTree(positions)
    centers, radii = [], []
    got, drawn = 0, 0
    for _ in range(OBSTACLE_DRAW_ROUNDS):
        batch = max(1024, 4 * (count - got))
        c = rng.uniform(box[0], box[1], size=(batch, dim))
        r = rng.uniform(lo_r, hi_r, size=batch) if hi_r > lo_r else np.full(batch, lo_r)
        near, _ = tree.query(c, k=1)
        ok = np.flatnonzero(near > r + clearance)[: count - got]
        centers.append(c[ok])
        radii.append(r[ok])
        got += ok.size
        drawn += batch
        if got == count:
            break
    if got < count:
        raise ScenarioError(
            f"{where}.count",
            f"only {got} of {count} obstacles fit in {where}.region at least "
            f"{where}.clearance ({clearance:g} m) plus their radius from every agent, after "
            f"{drawn} draws; lower count, radius or clearance, or enlarge region",
        )
    c = np.concatenate(centers)
    r = np.concatenate(radii)
    return c, r, np.full(count, big_r)


def periodic_switches(graphs: tuple, period: float, t_final: float) -> list[tuple[float, object]]:
    """The switches ``(t, graph)`` of ``[graph] schedule = "periodic"`` (§11.5).

    ``graphs[k mod L]`` holds on ``[k period, (k + 1) period)``: a switch at every
    ``t = k period < t_final``, ``k >= 1`` (``graphs[0]`` is the graph at ``t = 0``). Each
    time is ``k * period``, not a running sum, so no rounding accumulates. One graph only:
    nothing ever changes, so no switch.
    """
    L = len(graphs)
    if L < 2:
        return []
    count = max(0, int(np.ceil(t_final / period)) - 1)
    while count > 0 and count * period >= t_final:  # the float ratio may be one off
        count -= 1
    while (count + 1) * period < t_final:
        count += 1
    if count > MAX_SWITCHES:
        raise ScenarioError(
            "graph.period",
            f"({period:g} s) over time.t_final = {t_final:g} s gives {count} graph switches, "
            f"over the limit of {MAX_SWITCHES}; lengthen graph.period or shorten the run",
        )
    return [(k * period, graphs[k % L]) for k in range(1, count + 1)]


def _edge_flips(rng, rates: np.ndarray, t_final: float, room: int) -> np.ndarray | None:
    """The flip times ``< t_final`` of one edge's chain (on at 0): holding times
    ``E_k / rates[k mod 2]`` with ``E_k`` standard exponential, drawn in chunks of a fixed
    sequence of sizes (16, 32, ... 4096), so the times depend on the seed alone. None once
    more than ``room`` flips are found."""
    times = []
    t, k, chunk, found = 0.0, 0, 16, 0
    while True:
        hold = rng.standard_exponential(chunk) / rates[(k + np.arange(chunk)) % 2]
        ts = t + np.cumsum(hold)
        below = int(np.searchsorted(ts, t_final, side="left"))  # ts < t_final
        times.append(ts[:below])
        found += below
        if found > room:
            return None
        if below < chunk:
            return np.concatenate(times)
        t, k, chunk = float(ts[-1]), k + chunk, min(2 * chunk, 4096)


def markov_switches(
    adjacency: np.ndarray, rate_fail: float, rate_recover: float, seed: int, t_final: float
) -> list[tuple[float, np.ndarray]]:
    """The switches ``(t, adjacency)`` of ``[graph] schedule = "markov"`` (§11.5).

    Every edge ``j -> i`` of ``adjacency`` (``a_ij > 0``) is an independent continuous-time
    two-state Markov chain, on at ``t = 0``, that turns off at rate ``rate_fail`` and back
    on at ``rate_recover`` (1/s): exponential holding times drawn from
    ``default_rng(SeedSequence(seed, spawn_key=(j, i)))``, so one edge's draws do not
    depend on the others'. Each flip time ``< t_final`` is a switch to the adjacency with
    the edges that are off zeroed (flips at one time, which continuous draws make
    improbable, are one switch).

    Raises
    ------
    ScenarioError
        Naming ``graph.rate_fail`` when more than :data:`MAX_SWITCHES` switches would
        result, or when their matrices would exceed :data:`MAX_SWITCH_ENTRIES` entries.
    """
    a = np.asarray(adjacency, dtype=float)
    n = a.shape[0]
    rows, cols = np.nonzero(a > 0)
    rates = np.array([rate_fail, rate_recover], dtype=float)
    room = min(MAX_SWITCHES, MAX_SWITCH_ENTRIES // max(1, n * n))

    def too_many():
        what = (
            f"more than {MAX_SWITCHES} graph switches"
            if room == MAX_SWITCHES
            else f"more than {room} graph switches of {n} x {n} matrices (1 GiB)"
        )
        return ScenarioError(
            "graph.rate_fail",
            f"({rate_fail:g}/s) with graph.rate_recover ({rate_recover:g}/s) on {rows.size} "
            f"edges up to time.t_final = {t_final:g} s gives {what}; lower the rates or "
            "shorten the run",
        )

    times, which = [], []
    total = 0
    for e, (i, j) in enumerate(zip(rows.tolist(), cols.tolist(), strict=True)):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(j, i)))
        ts = _edge_flips(rng, rates, t_final, room - total)
        if ts is None:
            raise too_many()
        total += ts.size
        times.append(ts)
        which.append(np.full(ts.size, e, dtype=np.int64))
    if total == 0:
        return []
    t_all = np.concatenate(times)
    e_all = np.concatenate(which)
    order = np.argsort(t_all, kind="stable")
    t_all, e_all = t_all[order], e_all[order]
    on = np.ones(rows.size, dtype=bool)
    current = a.copy()
    out = []
    start = 0
    while start < t_all.size:
        stop = start + 1
        while stop < t_all.size and t_all[stop] == t_all[start]:
            stop += 1
        for e in e_all[start:stop].tolist():
            on[e] = not on[e]
            current[rows[e], cols[e]] = a[rows[e], cols[e]] if on[e] else 0.0
        out.append((float(t_all[start]), current.copy()))
        start = stop
    return out
