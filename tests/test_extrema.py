"""Exact extrema: minima of distances over continuous time (formsim.integrate.extrema)."""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs
from formsim.dynamics import ClosedLoop
from formsim.integrate import solve
from formsim.integrate.driver import output_grid
from formsim.integrate.extrema import ExtremaTracker, poly_min
from formsim.scenario import scenario_from_dict
from formsim.simulate import _tracker
from helpers import head_on_pair

DTS = (0.1, 0.01, 0.001)


def grazing(dt: float, method: str = "dopri5") -> fs.Scenario:
    """Two agents at 10 m/s; agent 1 grazes obstacle 0 (weak avoidance, gamma 0.01)."""
    return scenario_from_dict(
        {
            "name": "graze",
            "time": {"t_final": 1.0, "dt": dt, "method": method},
            "agents": {
                "positions": [[0.0, 3.0], [0.0, 1.0]],
                "velocities": [[10.0, 0.0], [10.0, 0.0]],
            },
            "graph": {"kind": "undirected-ring"},
            "formation": {"distances": [[0, 3], [3, 0]]},
            "protocol": {"gamma": 0.01, "kernel": "log-inverse-square"},
            "obstacles": [{"center": [5.0, 0.0], "radius": 1.0, "detection_radius": 1.5}],
        }
    )


def near_miss(dt: float, method: str = "dopri5") -> fs.Scenario:
    """Two agents flying at each other, 0.5 m apart sideways; the barrier turns them."""
    d = head_on_pair(events={"collision_distance": 0.0})
    d["time"] = {**d["time"], "dt": dt, "method": method}
    return scenario_from_dict(d)


def _run(sc: fs.Scenario, dt: float, backend: str):
    """``sc`` sampled every ``dt`` s, ``dt`` given as simulate() gives it (no fixed first
    step: the adaptive stepper estimates its own): the same steps for every output grid."""
    from formsim.backends.dense import solve_compiled

    loop = ClosedLoop(sc)
    y0 = loop.pack(sc.positions, sc.velocities)
    t_eval = output_grid(sc.time.t_final, dt)
    if backend == "numba":
        return solve_compiled(sc, t_eval, y0, "dopri5", 1e-8, 1e-8, dt)
    return solve(loop, t_eval, y0, "dopri5", dt=dt, events=loop.events(), extrema=_tracker(sc))


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_exact_minima_do_not_depend_on_the_output_interval(backend):
    graze = [_run(grazing(0.01), dt, backend) for dt in DTS]
    miss = [_run(near_miss(0.01), dt, backend) for dt in DTS]
    # the adaptive step sequence does not depend on the output grid
    assert len({s.nsteps for s in graze}) == 1 and len({s.nsteps for s in miss}) == 1
    for s in graze[1:]:
        assert s.extrema.clearance[0] == pytest.approx(graze[0].extrema.clearance[0], rel=1e-9)
    for s in miss[1:]:
        assert s.extrema.agent_distance == pytest.approx(miss[0].extrema.agent_distance, rel=1e-9)
    # through the front door: the reported minima do not depend on time.dt either
    ran = [fs.simulate(near_miss(dt), backend=backend).metrics for dt in DTS]
    for m in ran[1:]:
        assert m["min_agent_distance"] == pytest.approx(ran[0]["min_agent_distance"], rel=1e-9)
    ran = [fs.simulate(grazing(dt), backend=backend).metrics for dt in DTS]
    for m in ran[1:]:
        np.testing.assert_allclose(
            m["min_obstacle_clearance"], ran[0]["min_obstacle_clearance"], rtol=1e-9, atol=0
        )
    # the sampled minimum at the coarsest grid is well above the exact one
    x = ClosedLoop(grazing(0.1)).unpack(graze[0].y)[0]
    sampled = float(grazing(0.1).obstacles[0].clearance(x).min())
    assert sampled - graze[0].extrema.clearance[0] > 1e-3


def _fine_grid(sc: fs.Scenario, step: float):
    """The dopri5 run sampled every ``step`` s: the same steps (the grid does not change
    them), so the samples lie on the interpolant the extrema are taken on."""
    loop = ClosedLoop(sc)
    y0 = loop.pack(sc.positions, sc.velocities)
    t_eval = output_grid(sc.time.t_final, step)
    sol = solve(loop, t_eval, y0, "dopri5", events=loop.events(), extrema=_tracker(sc))
    return sol, loop.unpack(sol.y)[0]


def test_exact_minima_match_a_fine_grid_of_the_dense_output():
    step = 1e-5
    sol, x = _fine_grid(grazing(0.01), step)
    ext = sol.extrema
    sc = grazing(0.01)
    clear = sc.obstacles[0].clearance(x)  # (T, n)
    k, i = np.unravel_index(np.argmin(clear), clear.shape)
    # the grid's minimum is above the exact one by at most its resolution: the
    # clearance is flat to second order at its minimum (|d²δ/dt²| <= ~1e4 m/s² here)
    assert ext.clearance[0] <= clear[k, i]
    assert clear[k, i] - ext.clearance[0] < 0.5 * 1e4 * step**2
    assert ext.clearance_agent[0] == i == 1
    assert abs(ext.clearance_time[0] - sol.t[k]) <= step
    sol, x = _fine_grid(near_miss(0.01), step)
    dist = np.linalg.norm(x[:, 0] - x[:, 1], axis=-1)
    k = int(np.argmin(dist))
    assert sol.extrema.agent_distance <= dist[k]
    assert dist[k] - sol.extrema.agent_distance < 0.5 * 1e4 * step**2
    assert sol.extrema.agent_pair == (0, 1)
    assert abs(sol.extrema.agent_time - sol.t[k]) <= step


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
@pytest.mark.parametrize("make", [grazing, near_miss])
def test_compiled_extrema_equal_numpy(method, make):
    sc = make(0.01, method)
    a = fs.simulate(sc, backend="numpy")
    b = fs.simulate(sc, backend="numba")
    ea, eb = a.metrics, b.metrics
    for key in ("min_agent_distance",):
        assert eb[key] == pytest.approx(ea[key], rel=1e-10, abs=0)
    np.testing.assert_allclose(
        eb["min_obstacle_clearance"], ea["min_obstacle_clearance"], rtol=1e-10, atol=0
    )
    c3a, c3b = ea["claims"]["C3"]["value"], eb["claims"]["C3"]["value"]
    assert (c3a is None and c3b is None) or c3b == pytest.approx(c3a, rel=1e-10, abs=0)


def test_compiled_extrema_record_equals_numpy():
    from formsim.backends.dense import solve_compiled

    sc = grazing(0.01)
    loop = ClosedLoop(sc)
    y0 = loop.pack(sc.positions, sc.velocities)
    t_eval = output_grid(1.0, 0.01)
    a = solve(loop, t_eval, y0, "dopri5", events=loop.events(), extrema=_tracker(sc)).extrema
    b = solve_compiled(sc, t_eval, y0, "dopri5", 1e-8, 1e-8, None).extrema
    assert (a.agent_pair, a.clearance_agent, a.capped) == (b.agent_pair, b.clearance_agent, 0)
    assert b.agent_distance == pytest.approx(a.agent_distance, rel=1e-10)
    assert b.agent_time == pytest.approx(a.agent_time, rel=1e-10)
    np.testing.assert_allclose(b.clearance, a.clearance, rtol=1e-10)
    np.testing.assert_allclose(b.clearance_time, a.clearance_time, rtol=1e-10)
    assert a.t_end == b.t_end == 1.0


def test_rk4_minimum_is_exact_for_its_own_step_and_below_the_samples():
    r = fs.simulate(grazing(0.01, "rk4"), backend="numpy")
    sampled = float(r.scenario.obstacles[0].clearance(r.x).min())
    assert r.metrics["min_obstacle_clearance"][0] < sampled


def test_batch_equals_loop_bit_for_bit():
    sc = grazing(0.01)
    rng = np.random.default_rng(np.random.SeedSequence(13))
    x0 = sc.positions[None] + rng.normal(0, 0.05, (3, 2, 2))
    v0 = np.repeat(sc.velocities[None], 3, axis=0)
    batch = fs.simulate_batch(sc, x0, v0, backend="numba")
    for b in range(3):
        r = fs.simulate(sc.with_state(x0[b], v0[b]), backend="numba")
        assert batch.metrics["min_agent_distance"][b] == r.metrics["min_agent_distance"]
        assert batch.metrics["min_obstacle_clearance"][b] == r.metrics["min_obstacle_clearance"]


def test_scipy_dense_output_gives_the_minimum_too():
    r = fs.simulate(grazing(0.1, "scipy:DOP853"), backend="numpy")
    ref = fs.simulate(grazing(0.1), backend="numpy")
    # two integrations at rtol = atol = 1e-8: their minima agree to that tolerance
    assert r.metrics["min_obstacle_clearance"][0] == pytest.approx(
        ref.metrics["min_obstacle_clearance"][0], abs=1e-7
    )


def test_poly_min_finds_the_minimum_of_a_straight_pass():
    # r(u) = (-1 + 2u, 0.01): |r| is smallest, 0.01, at u = 0.5
    R = np.array([[-1.0, 0.01], [2.0, 0.0]])
    size = 25
    bufs = [np.empty(size) for _ in range(2)]
    u, val, capped = poly_min(
        R, 1, 1.0, bufs[0], bufs[1], np.empty((50, size)), np.empty(50), np.empty(50),
        np.empty(size), np.empty(size),
    )  # fmt: skip
    assert u == pytest.approx(0.5, abs=1e-15)
    assert np.sqrt(val) == pytest.approx(0.01, rel=1e-14)
    assert not capped
    # nothing below the value to beat: no answer
    u, _, _ = poly_min(
        R, 1, 1e-5, bufs[0], bufs[1], np.empty((50, size)), np.empty(50), np.empty(50),
        np.empty(size), np.empty(size),
    )  # fmt: skip
    assert u == -1.0


def test_tracker_counts_the_initial_state():
    tr = ExtremaTracker(2, 2, np.zeros((1, 2)), [0.5])
    tr.start(0.0, np.array([1.0, 0.0, 4.0, 0.0, 0, 0, 0, 0]))
    e = tr.result()
    assert (e.agent_distance, e.agent_pair, e.agent_time) == (3.0, (0, 1), 0.0)
    assert e.clearance == (0.5,) and e.clearance_agent == (0,)
