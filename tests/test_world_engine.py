"""The changing world in the compiled engine (docs/equations.md §11.5-11.7).

Pins backends/world.py to its numpy twins (the crossing finder to numpy's roots, the
obstacle knots to ``Obstacle.center_at``, the graph loader to ``params_from_scenario``),
checks the bit-for-bit reductions the issue asks for, and checks switching and proximity
runs against closed forms: a switched linear system solved by matrix exponentials, and
link changes at the instants where a distance equals the range.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

import formsim
from formsim.backends import dense
from formsim.backends.world import SNAP_T, first_crossing, load_adjacency, obstacles_at
from formsim.model.graph import Graph
from formsim.model.network import SNAP
from formsim.model.obstacles import Obstacle
from formsim.model.world import GraphSwitch, Proximity, World, proximity_adjacency


def _time(sc, **kw):
    return dataclasses.replace(sc, time=dataclasses.replace(sc.time, **kw))


@pytest.fixture(scope="module")
def paper_b():
    return formsim.load_scenario("paper-b")


# -- the primitives against their numpy twins ------------------------------------------


def _scratch(deg):
    return np.zeros((deg + 1, deg + 1)), np.zeros((2, deg + 2)), np.zeros(2, dtype=np.int64)


def _first_crossing_numpy(P, up):
    roots = np.roots(P[::-1])
    real = np.sort(roots[np.abs(roots.imag) < 1e-9].real)
    for r in real[(real > 0) & (real <= 1)]:
        lo, hi = np.polyval(P[::-1], r - 1e-7), np.polyval(P[::-1], r + 1e-7)
        if (up and lo <= 0 < hi) or (not up and lo > 0 >= hi):
            return r
    return -1.0


def test_first_crossing_matches_numpy_roots():
    rng = np.random.default_rng(np.random.SeedSequence(151))
    checked = 0
    for _ in range(400):
        deg = int(rng.integers(2, 9))
        P = rng.normal(size=deg + 1)
        for up in (True, False):
            want = _first_crossing_numpy(P, up)
            got = first_crossing(P.copy(), deg, up, *_scratch(deg))
            if want < 0:
                # no crossing, or one numpy's probe step cannot see: only a 'no' is pinned
                if got >= 0:
                    assert abs(np.polyval(P[::-1], got)) < 1e-9
                continue
            assert got == pytest.approx(want, abs=1e-9)
            checked += 1
    assert checked > 150


def test_first_crossing_double_root_and_ends():
    # (u - 0.5)^2 + 1e-9 comes within 1e-9 of 0 without crossing: none either way
    P = np.array([0.25 + 1e-9, -1.0, 1.0])
    assert first_crossing(P, 2, True, *_scratch(2)) == -1.0
    assert first_crossing(P, 2, False, *_scratch(2)) == -1.0
    # (u - 0.5)^2 - 1e-6: down at 0.5 - 1e-3, up at 0.5 + 1e-3
    P = np.array([0.25 - 1e-6, -1.0, 1.0])
    assert first_crossing(P, 2, False, *_scratch(2)) == pytest.approx(0.499, abs=1e-12)
    assert first_crossing(P, 2, True, *_scratch(2)) == pytest.approx(0.501, abs=1e-12)
    # u - 1: reaches 0 at the end only, from below: no upward crossing within (0, 1]
    P = np.array([-1.0, 1.0])
    assert first_crossing(P, 1, True, *_scratch(1)) == -1.0
    # 0.3 - u crosses downward at 0.3, to one ulp
    P = np.array([0.3, -1.0])
    assert first_crossing(P, 1, False, *_scratch(1)) == pytest.approx(0.3, abs=1e-15)


def test_snap_rules_agree():
    assert SNAP_T == SNAP


@pytest.mark.parametrize(
    "ob",
    [
        Obstacle([1.0, 2.0], 0.5, 1.0, velocity=[0.3, -0.1]),
        Obstacle([0.0, 0.0, 1.0], 0.5, 1.0, velocity=[0.0, 0.2, 0.0]),
        Obstacle([0.0, 0.0], 0.5, 1.0, path=[[1.0, 0.0, 0.0], [3.0, 2.0, 1.0], [4.0, 2.0, 5.0]]),
    ],
)
def test_obstacles_at_matches_center_at(ob):
    d = ob.dim
    times, pts, tail = ob.knots()
    kt, kx = times[None, :].copy(), pts[None, :, :].copy()
    kn, tl = np.array([times.size]), tail[None, :].copy()
    C, V = np.zeros((1, d)), np.zeros((1, d))
    for t in [0.0, 0.5, 1.0, 1.7, 3.0, 3.5, 4.0, 9.0]:
        obstacles_at(t, kt, kx, kn, tl, C, V)
        np.testing.assert_allclose(C[0], ob.center_at(t), rtol=0, atol=1e-14)
        np.testing.assert_allclose(V[0], ob.velocity_at(t), rtol=0, atol=1e-14)


def test_load_adjacency_matches_fresh_params(paper_b):
    n = paper_b.n
    rng = np.random.default_rng(np.random.SeedSequence(152))
    A = rng.uniform(0.5, 2.0, (n, n)) * (rng.uniform(size=(n, n)) < 0.6)
    np.fill_diagonal(A, 0.0)
    for pairs in ("all", "graph"):
        sc = dataclasses.replace(paper_b, pairs=pairs)
        p = dense.params_from_scenario(sc)
        cap = n * n
        ptr, idx, val = np.zeros(n + 1, np.int64), np.zeros(cap, np.int64), np.zeros(cap)
        adj, w = p.adjacency.copy(), p.weights.copy()
        awT = p.awT.copy() if p.uniform else np.zeros((n, n))
        load_adjacency(A, n, ptr, idx, val, adj, w, awT, p.c2a, p.uniform, np.zeros((0, 0)))
        fresh = dense.params_from_scenario(dataclasses.replace(sc, graph=Graph(A, warn=False)))
        nnz = fresh.adj_ptr[-1]
        assert np.array_equal(ptr, fresh.adj_ptr)
        assert np.array_equal(idx[:nnz], fresh.adj_idx)
        assert np.array_equal(val[:nnz], fresh.adj_val)
        assert np.array_equal(adj, fresh.adjacency)
        assert np.array_equal(awT, fresh.awT)
        if pairs == "graph":
            assert np.array_equal(w, fresh.weights)


# -- reductions, bit for bit ------------------------------------------------------------


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_still_moving_obstacle_equals_still(paper_b, method):
    sc = _time(paper_b, method=method, t_final=12.0)
    o = sc.obstacles[0]
    zero = Obstacle(o.center, o.radius, o.detection_radius, velocity=np.zeros(sc.dim))
    a = formsim.simulate(sc)
    b = formsim.simulate(dataclasses.replace(sc, obstacles=(zero, *sc.obstacles[1:])))
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert a.metrics == b.metrics


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_one_graph_schedule_equals_fixed(paper_b, method):
    sc = _time(paper_b, method=method, t_final=12.0)
    g = Graph(sc.graph.adjacency)
    sw = World(switches=(GraphSwitch(2.5, g), GraphSwitch(5.0, g), GraphSwitch(7.5, g)))
    a = formsim.simulate(sc)
    b = formsim.simulate(dataclasses.replace(sc, world=sw))
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert b.world_log is None  # no effective change: the fixed-graph run itself


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_wide_proximity_equals_complete(paper_b, method):
    sc = _time(paper_b, method=method, t_final=12.0)
    n = sc.n
    full = dataclasses.replace(sc, graph=Graph(np.ones((n, n)) - np.eye(n)))
    wide = dataclasses.replace(full, world=World(proximity=Proximity(1e6)))
    a = formsim.simulate(full)
    b = formsim.simulate(wide)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert b.stats["backend"] == "numba"
    assert b.world_log is not None and b.world_log.events.shape == (0, 4)


# -- closed forms -----------------------------------------------------------------------


def _consensus(n=4, kp=1.0, kv=2.0):
    sc = formsim.load_scenario("paper-a")
    rng = np.random.default_rng(np.random.SeedSequence(153))
    x0 = rng.uniform(-3, 3, (n, 2))
    v0 = rng.uniform(-1, 1, (n, 2))
    base = sc.with_state(x0[: sc.n], v0[: sc.n])
    proto = dataclasses.replace(
        base.protocol,
        name="linear-consensus",
        options={"linear-consensus": {"k_p": kp, "k_v": kv}},
    )
    return dataclasses.replace(base, protocol=proto, obstacles=())


def _switched_exact(sc, schedule, t_final):
    """``x(t_final), v(t_final)`` of ``ẍ = -k_p L(t) (x - P) - k_v L(t) v`` by matrix
    exponentials over the constant pieces."""
    from formsim.protocols.build import build_protocol

    term = build_protocol(sc).terms[0]
    n = sc.n
    z = np.vstack([sc.positions - term.offsets, sc.velocities])
    times = [0.0] + [t for t, _ in schedule] + [t_final]
    mats = [np.array(sc.graph.adjacency)] + [a for _, a in schedule]
    for k, a in enumerate(mats):
        dt = times[k + 1] - times[k]
        if dt <= 0:
            continue
        lap = np.diag(a.sum(1)) - a
        M = np.block([[np.zeros((n, n)), np.eye(n)], [-term.k_p * lap, -term.k_v * lap]])
        z = expm(M * dt) @ z
    return z[:n] + term.offsets, z[n:]


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_switched_linear_consensus_matches_matrix_exponentials(method):
    sc = _consensus()
    n = sc.n
    graphs = [Graph.from_edges(n, [(k, k + 1)], warn=False) for k in range(n - 1)]
    schedule, t = [], 0.0
    for k in range(12):  # period 0.7 s, not on the rk4 grid
        t += 0.7
        schedule.append((t, np.array(graphs[(k + 1) % len(graphs)].adjacency)))
    sw = World(switches=tuple(GraphSwitch(t, Graph(a, warn=False)) for t, a in schedule))
    sc = dataclasses.replace(sc, graph=graphs[0], world=sw)
    sc = _time(sc, method=method, t_final=8.0, dt=0.01, rtol=1e-10, atol=1e-12)
    r = formsim.simulate(sc)
    assert r.status == "ok"
    x, v = _switched_exact(sc, [s for s in schedule if s[0] <= 8.0], 8.0)
    tol = 1e-8 if method == "dopri5" else 1e-6
    np.testing.assert_allclose(r.x[-1], x, atol=tol)
    np.testing.assert_allclose(r.v[-1], v, atol=tol)
    assert np.allclose(r.world_log.times[1:], [s[0] for s in schedule if s[0] <= 8.0])


RANGE = 3.0


def _proximity_run(method):
    sc = formsim.load_scenario("paper-a")
    sc = dataclasses.replace(sc, world=World(proximity=Proximity(RANGE)))
    return _time(sc, method=method, t_final=20.0)


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_proximity_changes_where_distance_equals_range(method):
    sc = _proximity_run(method)
    r = formsim.simulate(sc)
    ev = r.world_log.events
    assert ev.shape[0] > 0
    for t_e, i, j, _on in ev[:6]:
        # the run cut at the change: its last state is the state at t_e
        cut = formsim.simulate(_time(sc, t_final=float(t_e)))
        d = np.linalg.norm(cut.x[-1, int(i)] - cut.x[-1, int(j)])
        assert d == pytest.approx(RANGE, rel=1e-6)
    # at every sample the graph in force is the proximity graph of the state (no change
    # missed), except for pairs within rounding of the range
    for s in range(0, r.t.size, 7):
        a = proximity_adjacency(r.x[s], sc.world.proximity)
        dist = np.linalg.norm(r.x[s][:, None] - r.x[s][None], axis=-1)
        clear = np.abs(dist - RANGE) > 1e-6
        assert np.array_equal(a[clear], r.world_log.at(r.t[s])[clear])


def _periodic(sc, graphs, period, t_final):
    sw, t, k = [], period, 1
    while t < t_final:
        sw.append(GraphSwitch(t, graphs[k % len(graphs)]))
        t += period
        k += 1
    return dataclasses.replace(sc, graph=graphs[0], world=World(switches=tuple(sw)))


def test_periodic_switching_consensus_needs_a_spanning_tree_of_the_union():
    """Jadbabaie-Lin-Morse / Ren-Beard: consensus under joint connectivity. Three graphs
    with one edge each (none has a spanning tree) whose union is the path 0->1->2->3 reach
    velocity consensus; without the edge 2->3 the union has none and agent 3 keeps its
    own velocity."""
    base = _time(_consensus(), t_final=60.0, method="rk4", dt=0.01)
    n = base.n
    path = [Graph.from_edges(n, [(k, k + 1)], warn=False) for k in range(n - 1)]
    assert not any(g.has_spanning_tree for g in path)
    r = formsim.simulate(_periodic(base, path, 0.5, 60.0))
    spread = np.ptp(r.v[-1], axis=0).max()
    assert spread < 1e-3
    broken = formsim.simulate(_periodic(base, path[:2], 0.5, 60.0))
    assert np.ptp(broken.v[-1], axis=0).max() > 0.1
    np.testing.assert_allclose(broken.v[-1, 3], base.velocities[3], atol=1e-12)


@pytest.mark.parametrize("name", ["paper", "paper+cbf", "linear-consensus", "olfati-saber"])
def test_moving_obstacle_law_matches_numpy_twin(name):
    """The compiled right-hand side with the obstacle where it is at t (§11.7) against
    ClosedLoop's numpy protocol, near the obstacle (every term active)."""
    from formsim.dynamics import ClosedLoop

    sc = formsim.load_scenario("moving-crossing")
    sc = dataclasses.replace(sc, protocol=dataclasses.replace(sc.protocol, name=name))
    loop = ClosedLoop(sc)
    p = dense.params_from_scenario(sc)
    rng = np.random.default_rng(np.random.SeedSequence(155))
    active = 0
    for t in [0.0, 3.0, 7.9, 8.2, 8.5]:
        x = sc.positions + np.array([1.5 * t, 0.0]) + rng.normal(scale=0.3, size=(sc.n, 2))
        v = rng.normal(scale=0.5, size=x.shape)
        y = loop.pack(x, v)
        want = loop(t, y)
        got = dense.rhs(y, p, t=t)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
        c = sc.obstacles[0].center_at(t)
        active += bool((np.linalg.norm(x - c, axis=1) < sc.obstacles[0].detection_radius).any())
    assert active >= 2


def test_lyapunov_rate_counts_the_obstacle_motion():
    """dV/dt of the series (§9) with a moving obstacle includes ∂U/∂t: it matches the
    time derivative of V along the run to the finite-difference error."""
    from formsim.backends.series import series_compiled

    sc = formsim.load_scenario("moving-crossing")
    sc = dataclasses.replace(sc, actuator=dataclasses.replace(sc.actuator, u_max=None))
    sc = _time(sc, dt=0.001, t_final=12.0)
    r = formsim.simulate(sc)
    s = series_compiled(sc, r.t, r.x, r.v)
    near = np.linalg.norm(r.x - sc.obstacles[0].center_at(r.t)[:, None], axis=-1).min(1)
    assert (near < sc.obstacles[0].detection_radius).sum() > 100  # the term acts
    fd = np.gradient(s.lyapunov, r.t)
    err = np.abs(fd - s.lyapunov_rate)[5:-5]
    assert err.max() < 1e-4 * np.abs(s.lyapunov_rate).max() + 5e-3


def test_switch_with_graph_pairs_equals_restarted_runs(paper_b):
    """pairs = "graph": a switch changes the formation pairs too. The switched run equals
    two runs, the second started at the switch from the first's end on the new graph."""
    sc = _time(dataclasses.replace(paper_b, pairs="graph", obstacles=()), rtol=1e-11, atol=1e-11)
    n = sc.n
    ring = Graph(sc.graph.adjacency)
    full = Graph(np.ones((n, n)) - np.eye(n))
    ts, tf = 3.0, 6.0
    switched = formsim.simulate(
        _time(dataclasses.replace(sc, world=World(switches=(GraphSwitch(ts, full),))), t_final=tf)
    )
    first = formsim.simulate(_time(sc, t_final=ts))
    second = dataclasses.replace(sc.with_state(first.x[-1], first.v[-1]), graph=full)
    second = formsim.simulate(_time(second, t_final=tf - ts))
    np.testing.assert_allclose(switched.x[-1], second.x[-1], atol=1e-8)
    np.testing.assert_allclose(switched.v[-1], second.v[-1], atol=1e-8)
    # and the formation law did change: the ring alone ends elsewhere
    alone = formsim.simulate(_time(dataclasses.replace(sc, graph=ring), t_final=tf))
    assert np.abs(alone.x[-1] - switched.x[-1]).max() > 1e-3
