"""The sparse large-swarm path (formsim.backends.sparse) against the dense numpy reference."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from formsim import FormsimError, Obstacle, simulate
from formsim.backends.sparse import SparseSwarm, Stepper, rhs, rk4_step, simulate_sparse
from formsim.dynamics import ClosedLoop
from formsim.model.obstacles import ObstacleField
from formsim.protocols.paper import ObstacleAvoidanceTerm
from formsim.scenario import scenario_from_dict

KERNELS = ("log-inverse-square", "log-inverse")
GAINS = {"a": 2.5, "beta": 15.0, "gamma": 4.0}


def _template(dim: int, rng) -> np.ndarray:
    """About 30 jittered grid points (spacing 1.5) in 2-D or 3-D."""
    if dim == 2:
        g = np.stack(np.meshgrid(np.arange(6), np.arange(5), indexing="ij"), -1).reshape(-1, 2)
    else:
        g = np.stack(np.meshgrid(*[np.arange(4)] * 2, np.arange(2), indexing="ij"), -1)
        g = g.reshape(-1, 3)[:30]
    return 1.5 * g + rng.uniform(-0.3, 0.3, g.shape)


def _obstacles(x: np.ndarray, rng, count=2, r=0.3, big_r=2.0) -> list[dict]:
    """Obstacles clear of every agent (> r + 0.3) with several agents in their zone."""
    lo, hi = x.min(0), x.max(0)
    out = []
    while len(out) < count:
        c = rng.uniform(lo, hi)
        dist = np.linalg.norm(x - c, axis=1)
        if dist.min() > r + 0.3 and (dist <= big_r).sum() >= 3:
            out.append({"center": c.tolist(), "radius": r, "detection_radius": big_r})
    return out


def _dense_adjacency(sw: SparseSwarm) -> np.ndarray:
    a = np.zeros((sw.n, sw.n))
    rows = np.repeat(np.arange(sw.n), np.diff(sw.indptr))
    a[rows, sw.indices] = sw.weights
    return a


def _case(dim: int, kernel: str, seed: int = 0, random_weights: bool = False):
    """A scenario with pairs = "graph" on the kNN graph of SparseSwarm.from_template."""
    rng = np.random.default_rng(seed)
    pts = _template(dim, rng)
    knn = SparseSwarm.from_template(pts, 6, kernel=kernel, **GAINS)
    adj = _dense_adjacency(knn)
    if random_weights:  # same pairs, directed weights a_ij != a_ji
        adj = adj * rng.uniform(0.5, 2.0, adj.shape)
    x0 = pts + 0.15 * rng.standard_normal(pts.shape)
    v0 = 0.5 * rng.standard_normal(pts.shape)
    data = {
        "name": "sparse-equivalence",
        "time": {"t_final": 0.5, "dt": 0.01, "method": "rk4"},
        "agents": {"positions": x0.tolist(), "velocities": v0.tolist()},
        "graph": {"adjacency": adj.tolist()},
        "formation": {"template": pts.tolist(), "pairs": "graph"},
        "protocol": {**GAINS, "kernel": kernel},
        "obstacles": _obstacles(x0, rng),
    }
    sc = scenario_from_dict(data)
    return sc, SparseSwarm.from_scenario(sc), knn


def _max_rel(a, b) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("random_weights", [False, True])
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("dim", [2, 3])
def test_rhs_equals_dense_reference(dim, kernel, random_weights):
    sc, sw, knn = _case(dim, kernel, seed=dim, random_weights=random_weights)
    assert np.array_equal(sw.indptr, knn.indptr) and np.array_equal(sw.indices, knn.indices)
    np.testing.assert_allclose(sw.distances, knn.distances, rtol=1e-14)
    loop = ClosedLoop(sc)
    x0, v0 = sc.positions, sc.velocities
    # Some agents feel an obstacle, so all three terms are exercised.
    field = ObstacleField(sc.obstacles, dim)
    assert (field.distances(x0) <= field.detection_radius).any()
    rng = np.random.default_rng(1)
    for trial in range(3):
        x = x0 + (0.05 * rng.standard_normal(x0.shape) if trial else 0.0)
        v = v0 + (0.3 * rng.standard_normal(v0.shape) if trial else 0.0)
        y = loop.pack(x, v)
        assert _max_rel(rhs(y, sw), loop(0.0, y)) <= 1e-12


@pytest.mark.parametrize(("dim", "kernel"), [(2, KERNELS[0]), (3, KERNELS[1])])
def test_rk4_trajectory_equals_simulate(dim, kernel):
    sc, sw, _ = _case(dim, kernel, seed=10 + dim, random_weights=True)
    ref = simulate(sc, method="rk4", t_final=0.5, dt=0.01)
    got = simulate_sparse(sw, sc.positions, sc.velocities, 0.5, 0.01)
    assert ref.status == got.status == "ok"
    np.testing.assert_allclose(got.t, ref.t, rtol=0, atol=1e-12)
    scale = max(1.0, float(np.abs(ref.x).max()))
    assert np.abs(got.x - ref.x).max() <= 1e-10 * scale
    assert np.abs(got.v - ref.v).max() <= 1e-10 * max(1.0, float(np.abs(ref.v).max()))
    # One hand-rolled step agrees too, and in place.
    y = sw.pack(sc.positions, sc.velocities)
    y1 = rk4_step(y, 0.01, sw)
    np.testing.assert_allclose(sw.unpack(y1)[0], ref.x[1], rtol=1e-12, atol=1e-12)
    rk4_step(y, 0.01, sw, out=y)
    np.testing.assert_array_equal(y, y1)


def test_subsampling_keeps_last_state():
    sc, sw, _ = _case(2, KERNELS[0], seed=3)
    full = simulate_sparse(sw, sc.positions, sc.velocities, 0.3, 0.01)
    sub = simulate_sparse(sw, sc.positions, sc.velocities, 0.3, 0.01, every=7)
    np.testing.assert_allclose(sub.t, [0.0, 0.07, 0.14, 0.21, 0.28, 0.3], atol=1e-12)
    np.testing.assert_array_equal(sub.x, full.x[[0, 7, 14, 21, 28, 30]])


def test_parallel_equals_serial_bitwise():
    sc, sw, _ = _case(2, KERNELS[0], seed=4, random_weights=True)
    y = sw.pack(sc.positions, sc.velocities)
    np.testing.assert_array_equal(rhs(y, sw, parallel=True), rhs(y, sw, parallel=False))
    np.testing.assert_array_equal(
        rk4_step(y, 0.01, sw, parallel=True), rk4_step(y, 0.01, sw, parallel=False)
    )


@pytest.mark.parametrize("dim", [2, 3])
def test_cell_list_never_misses_an_obstacle(dim):
    rng = np.random.default_rng(100 + dim)
    m = 150
    centers = rng.uniform(-20, 20, (m, dim))
    big_r = rng.uniform(0.3, 3.0, m)
    r = 0.5 * big_r
    sw = SparseSwarm(
        np.zeros(2, int),
        np.zeros(0, int),
        [],
        [],
        dim=dim,
        **GAINS,
        centers=centers,
        radius=r,
        detection_radius=big_r,
    )
    assert sw.cell_size >= big_r.max()
    pts = [rng.uniform(-25, 25, (20000, dim))]
    # On and next to cell borders (each coordinate on a grid line, nudged by ulps).
    lines = sw.cell_lo + sw.cell_size * rng.integers(0, sw.cell_shape + 1, (4000, dim))
    for nudge in (0.0, np.inf, -np.inf):
        on = lines.copy()
        if nudge:
            on = np.nextafter(on, nudge)
        pts.append(np.where(rng.random(on.shape) < 0.5, on, rng.uniform(-25, 25, on.shape)))
    # On (and just inside) the detection spheres.
    u = rng.standard_normal((m * 20, dim))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    k = np.repeat(np.arange(m), 20)
    for f in (1.0, 1.0 - 1e-15, 1.0 - 1e-9):
        pts.append(centers[k] + (f * big_r[k])[:, None] * u)
    x = np.concatenate(pts)
    q = ((x[:, None, :] - centers[None]) ** 2).sum(-1)
    need = q <= big_r**2
    assert need.sum() > 1000
    indptr, idx = sw.nearby_obstacles(x)
    have = np.zeros_like(need)
    have[np.repeat(np.arange(x.shape[0]), np.diff(indptr)), idx] = True
    missed = np.argwhere(need & ~have)
    assert missed.size == 0, f"cell list missed (point, obstacle) pairs {missed[:5].tolist()}"
    # And the culled obstacle force is the full dense sum (agents with no edges).
    n = 3000
    xs = x[rng.choice(x.shape[0], n, replace=False)]
    xs = xs[(np.linalg.norm(xs[:, None] - centers, axis=-1) > r).all(1)]  # outside every r
    n = xs.shape[0]
    sw2 = SparseSwarm(
        np.zeros(n + 1, int),
        np.zeros(0, int),
        [],
        [],
        dim=dim,
        **GAINS,
        centers=centers,
        radius=r,
        detection_radius=big_r,
    )
    obs = [Obstacle(c, a, b) for c, a, b in zip(centers, r, big_r, strict=True)]
    ref = ObstacleAvoidanceTerm(GAINS["gamma"], ObstacleField(obs, dim))(xs, 0 * xs)
    got = sw2.unpack(rhs(sw2.pack(xs, np.zeros_like(xs)), sw2))[1]
    assert _max_rel(got, ref) <= 1e-12


def _line_swarm(gamma: float):
    """A 3 x 3 grid moving rigidly at (1, 0); an obstacle ahead of agent (2, 1)."""
    pts = np.stack(np.meshgrid(np.arange(3.0), np.arange(3.0), indexing="ij"), -1).reshape(-1, 2)
    obstacles = [Obstacle([3.5, 1.0], 0.5, 1.0)]
    sw = SparseSwarm.from_template(pts, 4, a=2.5, beta=15.0, gamma=gamma, obstacles=obstacles)
    return sw, pts, np.tile([1.0, 0.0], (9, 1))


def test_obstacle_event_fires():
    sw, x0, v0 = _line_swarm(gamma=0.0)
    res = simulate_sparse(sw, x0, v0, 3.0, 0.05)
    assert res.status == "collision"
    agent = int(np.flatnonzero((x0 == [2.0, 1.0]).all(1))[0])
    ev = res.event
    assert ev.kind == "obstacle" and ev.agents == (agent,) and ev.obstacle == 0
    # The agent reaches the surface (δ = r) at t = 1.0; the event is the first step end after.
    assert 1.0 - 1e-9 <= ev.t <= 1.05 + 1e-9
    assert np.linalg.norm(ev.x[agent] - [3.5, 1.0]) <= 0.5
    assert f"agent {agent}" in res.message and "obstacle 0" in res.message
    assert res.t[-1] < ev.t and np.isfinite(res.x).all()
    assert (np.linalg.norm(res.x[:, agent] - [3.5, 1.0], axis=-1) > 0.5).all()


def test_nonfinite_state_is_reported():
    sw, x0, v0 = _line_swarm(gamma=4.0)
    x0 = x0.copy()
    x0[1] = x0[0]  # neighbours 0 and 1 coincide: the formation potential is infinite
    res = simulate_sparse(sw, x0, v0, 1.0, 0.05)
    assert res.status == "diverged" and res.event.kind == "nonfinite"
    assert res.event.t == 0.0 and res.event.agents[0] in (0, 1)
    assert np.isfinite(res.x).all() and res.x.shape[0] == 1


def test_from_template_is_symmetric_and_connected():
    rng = np.random.default_rng(7)
    pts = np.concatenate([rng.uniform(0, 1, (20, 2)), rng.uniform(50, 51, (15, 2))])
    sw = SparseSwarm.from_template(pts, 3, **GAINS)
    g = csr_matrix((sw.weights, sw.indices, sw.indptr), shape=(sw.n, sw.n))
    assert (g != g.T).nnz == 0
    assert connected_components(g, directed=True, connection="strong")[0] == 1
    assert (np.diff(sw.indptr) >= 3).all()
    rows = np.repeat(np.arange(sw.n), np.diff(sw.indptr))
    np.testing.assert_allclose(sw.distances, np.linalg.norm(pts[rows] - pts[sw.indices], axis=1))


def test_step_allocates_nothing_large():
    rng = np.random.default_rng(8)
    pts = np.stack(np.meshgrid(np.arange(60.0), np.arange(50.0)), -1).reshape(-1, 2)
    pts += rng.uniform(-0.2, 0.2, pts.shape)
    sw = SparseSwarm.from_template(pts, 6, **GAINS, obstacles=[Obstacle([10.5, 10.5], 0.2, 2.0)])
    st = Stepper(sw, parallel=False)
    y = sw.pack(pts, np.zeros_like(pts))
    out = np.empty_like(y)
    st.step(y, 0.01, out)
    tracemalloc.start()
    st.step(y, 0.01, out)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < y.nbytes / 8


def _csr_args():
    # 3 agents on a path 0 - 1 - 2.
    return {
        "indptr": [0, 1, 3, 4],
        "indices": [1, 0, 2, 1],
        "weights": [1.0, 1.0, 1.0, 1.0],
        "distances": [1.0, 1.0, 2.0, 2.0],
        "dim": 2,
        **GAINS,
    }


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"indptr": [1, 1, 3, 4]}, "indptr"),
        ({"indptr": [0, 3, 1, 4]}, "indptr"),
        ({"indptr": [0.0, 1.0, 3.0, 4.0]}, "indptr"),
        ({"indices": [1, 0, 5, 1]}, "indices"),
        ({"indices": [0, 0, 2, 1]}, "indices"),
        ({"indptr": [0, 1, 3, 4], "indices": [1, 2, 2, 1]}, "indices"),
        ({"weights": [1.0, 0.0, 1.0, 1.0]}, "weights"),
        ({"weights": [1.0, 1.0]}, "weights"),
        ({"distances": [1.0, 1.0, 2.0, np.nan]}, "distances"),
        ({"distances": [1.0, 1.5, 2.0, 2.0]}, "distances"),
        ({"a": -1.0}, "a"),
        ({"beta": "x"}, "beta"),
        ({"kernel": "gaussian"}, "kernel"),
        ({"dim": 4}, "dim"),
        ({"centers": [[0.0, 0.0]], "radius": [1.0]}, "centers"),
        ({"centers": [[0.0, 0.0, 0.0]], "radius": [1.0], "detection_radius": [2.0]}, "centers"),
        ({"centers": [[0.0, 0.0]], "radius": [-1.0], "detection_radius": [2.0]}, "radius[0]"),
        (
            {"centers": [[0.0, 0.0]], "radius": [1.0], "detection_radius": [1.0]},
            "detection_radius[0]",
        ),
    ],
)
def test_validation_names_the_field(change, field):
    with pytest.raises(FormsimError) as exc:
        SparseSwarm(**{**_csr_args(), **change})
    assert exc.value.field == field


def test_validation_of_constructors_and_runs():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(FormsimError) as exc:
        SparseSwarm.from_template(pts, 3, **GAINS)
    assert exc.value.field == "k"
    with pytest.raises(FormsimError) as exc:
        SparseSwarm.from_template(np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]]), 1, **GAINS)
    assert exc.value.field == "points"
    sc, _, _ = _case(2, KERNELS[0])
    d = sc.to_dict()
    d["formation"]["pairs"] = "all"
    with pytest.raises(FormsimError) as exc:
        SparseSwarm.from_scenario(scenario_from_dict(d))
    assert exc.value.field == "formation.pairs"
    sw = SparseSwarm(**_csr_args(), centers=[[5.0, 5.0]], radius=[1.0], detection_radius=[2.0])
    x0, v0 = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]]), np.zeros((3, 2))
    with pytest.raises(FormsimError) as exc:
        simulate_sparse(sw, x0[:2], v0, 1.0, 0.1)
    assert exc.value.field == "x0"
    with pytest.raises(FormsimError) as exc:
        simulate_sparse(sw, np.array([[0.0, 0.0], [1.0, 0.0], [5.2, 5.0]]), v0, 1.0, 0.1)
    assert exc.value.field == "x0[2]"
    for kwargs, field in (({"dt": -1.0}, "dt"), ({"every": 0}, "every")):
        args = {"t_final": 1.0, "dt": 0.1, **kwargs}
        with pytest.raises(FormsimError) as exc:
            simulate_sparse(sw, x0, v0, args.pop("t_final"), args.pop("dt"), **args)
        assert exc.value.field == field
    with pytest.raises(FormsimError) as exc:
        rhs(np.zeros(5), sw)
    assert exc.value.field == "y"
    with pytest.raises(FormsimError) as exc:
        rk4_step(np.zeros(12), 0.1, sw, out=np.zeros(12, dtype=np.float32))
    assert exc.value.field == "out"


# -- one spelling per law, one table per vocabulary ---------------------------


@pytest.mark.parametrize("name", KERNELS)
def test_scalar_laws_equal_the_numpy_laws(name):
    """The sparse path's laws, under the codes of KERNEL_CODES, against
    formsim.model.potentials: ∂φ/∂s bit for bit (same operations), Ψ and eq. (14) to
    rounding."""
    from formsim.backends import sparse as S
    from formsim.model.potentials import (
        KERNEL_CODES,
        KERNELS,
        obstacle_potential_ds,
        velocity_adjust,
    )

    assert S.KERNEL_CODES is KERNEL_CODES  # one table for both backends
    rng = np.random.default_rng(5)
    s, h = rng.uniform(0.01, 30.0, 200), rng.uniform(0.5, 5.0, 200)
    got = np.array([S._kernel_ds(KERNEL_CODES[name], si, hi) for si, hi in zip(s, h, strict=True)])
    np.testing.assert_array_equal(got, KERNELS[name]().ds(s, h))
    e = rng.normal(size=(50, 2))
    got = np.array([S._velocity_gain(15.0 * 0.5, q) for q in (e * e).sum(-1)])[:, None] * e
    np.testing.assert_allclose(got, 0.5 * velocity_adjust(e, 15.0), rtol=1e-15, atol=0)
    r, big_r, gamma = 0.3, 2.0, 4.0
    q = rng.uniform(0.1, 4.0, 100)
    got = np.array([S._obstacle_ds2(gamma, r * r, big_r * big_r, qi) for qi in q])
    want = 2.0 * obstacle_potential_ds(q, r, big_r, gamma)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


def test_rk4_step_uses_the_rk4_tableau():
    """The sparse stepper is classical RK4 with the weights of integrate.rk.RK4 (each stage
    from the previous slope only), the same bits as those steps written out in numpy."""
    from formsim.integrate.rk import RK4

    A = RK4.A
    np.testing.assert_array_equal(A, np.diag(np.diag(A, -1), -1))  # only the subdiagonal
    np.testing.assert_array_equal(RK4.C[1:], np.diag(A, -1))
    sc, sw, _ = _case(2, KERNELS[1], seed=6, random_weights=True)
    y, h = sw.pack(sc.positions, sc.velocities), 0.013
    k1 = rhs(y, sw)
    k2 = rhs(y + (A[1, 0] * h) * k1, sw)
    k3 = rhs(y + (A[2, 1] * h) * k2, sw)
    k4 = rhs(y + (A[3, 2] * h) * k3, sw)
    b = RK4.B
    want = y + h * (((b[0] * k1 + b[1] * k2) + b[2] * k3) + b[3] * k4)
    np.testing.assert_array_equal(rk4_step(y, h, sw), want)


def test_run_grid_and_messages_come_from_the_shared_tables():
    """Sample times are the fixed-step grid of integrate.rk (as output_grid); the messages
    are Outcome's."""
    from formsim.integrate import output_grid
    from formsim.integrate.outcomes import Outcome

    sc, sw, _ = _case(2, KERNELS[0], seed=3)
    res = simulate_sparse(sw, sc.positions, sc.velocities, 0.337, 0.01)
    np.testing.assert_array_equal(res.t, output_grid(0.337, 0.01))
    assert (res.status, res.message) == ("ok", Outcome.REACHED_T_FINAL.message())
    sw, x0, v0 = _line_swarm(gamma=0.0)
    res = simulate_sparse(sw, x0, v0, 3.0, 0.05)
    ev = res.event
    (agent,) = ev.agents
    dist = float(np.linalg.norm(ev.x[agent] - sw.centers[0]))
    assert res.status == Outcome.STEP_END_OBSTACLE.result_status == "collision"
    want = Outcome.STEP_END_OBSTACLE.message(
        t=ev.t, agent=agent, obstacle=0, distance=dist, radius=0.5
    )
    assert res.message == want
    sw, x0, v0 = _line_swarm(gamma=4.0)
    x0 = x0.copy()
    x0[1] = x0[0]
    res = simulate_sparse(sw, x0, v0, 1.0, 0.05)
    assert res.status == Outcome.STEP_DIVERGED.result_status == "diverged"
    want = Outcome.STEP_DIVERGED.message(t0=0.0, t1=0.05, agent=res.event.agents[0])
    assert res.message == want
