"""Generators for large scenarios: jittered grids, k-nearest-neighbour pairs, random obstacles.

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
