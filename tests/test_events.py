"""Events in whole runs: obstacle and agent collisions, divergence, their times and claims."""

from __future__ import annotations

import numpy as np
import pytest
import tomli_w
from scipy.integrate import solve_ivp

import formsim as fs
from formsim import FormsimError
from formsim.dynamics import ClosedLoop
from formsim.scenario import load_scenario, scenario_from_dict
from helpers import assert_all_finite, head_on_pair, paper_dict


def capped_kernel(s_max: float) -> fs.UserKernel:
    """The default kernel, but non-finite beyond squared distance ``s_max``."""
    base = fs.LogInverseSquare()
    return fs.UserKernel(
        lambda s, h: np.where(s > s_max, np.inf, base.value(s, h)),
        lambda s, h: np.where(s > s_max, np.inf, base.ds(s, h)),
        name="capped",
    )


def obstacle_run(gamma: float, method: str, dt: float, **time) -> dict:
    """Agent 1 flies straight at obstacles[1]; agent 0 passes 3 m to its side."""
    return {
        "name": "hit",
        "time": {"t_final": 2.0, "dt": dt, "method": method, **time},
        "agents": {"positions": [[0.0, 3.0], [0.0, 0.0]], "velocities": [[10.0, 0], [10.0, 0]]},
        "graph": {"kind": "undirected-ring"},
        "formation": {"distances": [[0, 3], [3, 0]]},
        "protocol": {"gamma": gamma, "kernel": "log-inverse-square"},
        "obstacles": [
            {"center": [-20.0, -20.0], "radius": 1.0, "detection_radius": 2.0},
            {"center": [5.0, 0.0], "radius": 1.0, "detection_radius": 1.5},
        ],
    }


def test_coarse_rk4_collision_with_obstacle():
    r = fs.simulate(scenario_from_dict(obstacle_run(0.01, "rk4", 0.25)))
    assert r.status == "collision"
    assert "agent 1" in r.message and "obstacles[1]" in r.message
    assert r.event.kind == "obstacle" and r.event.agents == (1,) and r.event.obstacle == 1
    ob = r.scenario.obstacles[1]
    assert abs(np.linalg.norm(r.event.x[1] - ob.center) - ob.radius) < 1e-9
    assert f"t={r.event.t:.6f}" in r.message
    assert 0.25 < r.event.t < 0.5 and r.t[-1] < r.event.t
    assert_all_finite(r)
    assert r.metrics["min_obstacle_clearance"][1] == 0.0
    assert r.metrics["claims"]["C3"]["holds"] is False
    assert r.metrics["t_final"] == r.event.t


@pytest.mark.parametrize("dt", [0.25, 0.15, 1e-3])
def test_rk4_obstacle_collision_time_exact_for_straight_flight(dt):
    # gamma = 0 and a formation at rest: agent 1 flies x = 10 t and touches the
    # surface of obstacles[1] (centre (5, 0), radius 1) at t = 0.4 exactly.
    r = fs.simulate(scenario_from_dict(obstacle_run(0.0, "rk4", dt)))
    assert r.status == "collision" and r.event.agents == (1,) and r.event.obstacle == 1
    assert r.event.t == pytest.approx(0.4, abs=1e-9)
    assert np.allclose(r.event.x[1], [4.0, 0.0], atol=1e-8)


def test_rk4_step_onto_obstacle_surface_is_a_collision():
    # dt = 0.1: agent 1 sits at x = 3 at t = 0.3 and the next step reaches x = 4.0 exactly.
    r = fs.simulate(scenario_from_dict(obstacle_run(4.0, "rk4", 0.1)))
    assert r.status == "collision" and r.event.agents == (1,) and r.event.obstacle == 1
    assert r.event.t == pytest.approx(0.4, abs=1e-9)


def test_rk4_agent_collision_time_exact_for_straight_flight():
    # a = beta = 0: the agents fly straight; |x_1 - x_0| = 1 at t = 1 - sqrt(0.75)/10.
    d = head_on_pair()
    d["protocol"].update(a=0.0, beta=0.0)
    d["events"]["collision_distance"] = 1.0
    d["time"].update(method="rk4", dt=0.05)
    r = fs.simulate(scenario_from_dict(d))
    assert r.status == "collision" and r.event.agents == (0, 1)
    assert r.event.t == pytest.approx(1 - np.sqrt(0.75) / 10, abs=1e-9)


@pytest.mark.parametrize("case", ["obstacle", "agents"])
def test_adaptive_event_not_skipped_in_straight_flight(case):
    if case == "obstacle":  # gamma = 0: the agent crosses obstacles[1] during (0.4, 0.6)
        d = obstacle_run(0.0, "dopri5", 0.01, rtol=1e-10, atol=1e-10)
        t_hit = 0.4
    else:  # a = beta = 0: the agents pass 0.5 m apart, within collision_distance 1
        d = head_on_pair()
        d["protocol"].update(a=0.0, beta=0.0)
        d["events"]["collision_distance"] = 1.0
        t_hit = 1 - np.sqrt(0.75) / 10
    r = fs.simulate(scenario_from_dict(d))
    assert r.status == "collision"
    assert r.event.t == pytest.approx(t_hit, abs=1e-9)


def test_adaptive_agent_collision_time_matches_independent_reference():
    sc = scenario_from_dict(head_on_pair())
    r = fs.simulate(sc)
    assert r.status == "collision" and r.event.kind == "agents" and r.event.agents == (0, 1)
    assert "agents 0 and 1 came within collision_distance 1.5" in r.message
    assert r.event.obstacle is None
    x = r.event.x
    assert np.linalg.norm(x[0] - x[1]) == pytest.approx(1.5, abs=1e-9)
    assert_all_finite(r)
    # Independent reference: scipy's DOP853 with a terminal event at rtol 1e-12.
    loop = ClosedLoop(sc)

    def g(t, y):
        xs = loop.unpack(y)[0]
        return np.linalg.norm(xs[0] - xs[1]) - 1.5

    g.terminal, g.direction = True, -1
    ref = solve_ivp(
        loop,
        (0.0, 2.0),
        loop.pack(sc.positions, sc.velocities),
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        events=g,
    )
    assert ref.t_events[0].size == 1
    assert abs(r.event.t - ref.t_events[0][0]) < 1e-6
    state = loop.pack(r.event.x, r.event.v)
    assert np.abs(state - ref.y_events[0][0]).max() < 1e-6


def test_collision_distance_via_overrides(tmp_path):
    # Without the event this pair turns around at ~1.10 m; a 1.2 m threshold is crossed.
    d = head_on_pair()
    del d["events"]
    free = fs.simulate(scenario_from_dict(d))
    assert free.status == "ok" and 1.0 < free.metrics["min_agent_distance"] < 1.2
    path = tmp_path / "pair.toml"
    path.write_text(tomli_w.dumps(d))
    hit = fs.simulate(load_scenario(path, overrides={"events.collision_distance": 1.2}))
    assert hit.status == "collision" and hit.event.agents == (0, 1)
    assert hit.event.t < free.t[np.argmin(np.linalg.norm(free.x[:, 0] - free.x[:, 1], axis=1))]
    miss = fs.simulate(load_scenario(path, overrides={"events.collision_distance": 1.0}))
    assert miss.status == "ok"
    assert np.array_equal(miss.x, free.x)  # an event that never fires changes nothing


@pytest.mark.parametrize("method", ["rk4", "dopri5", "scipy:DOP853"])
def test_diverged_run_stops_with_finite_arrays(method):
    data = paper_dict("paper-a")
    data["protocol"]["kernel"] = capped_kernel(100.0)  # Θ = inf beyond 10 m
    data["time"]["t_final"] = 1.0
    r = fs.simulate(scenario_from_dict(data), method=method)
    assert r.status == "diverged"
    assert r.event.kind == "nonfinite"
    assert r.event.t == pytest.approx(0.46) and r.t[-1] == pytest.approx(0.46)
    assert "diverged after t=0.460000 s" in r.message
    assert "agent" in r.message and len(r.event.agents) >= 1
    assert_all_finite(r)
    assert r.metrics["claims"]["C1"]["holds"] is False
    assert "run ended early: diverged" in r.metrics["claims"]["C1"]["note"]


def test_diverged_run_names_the_agents_with_non_finite_input():
    data = paper_dict("paper-a")
    data["protocol"]["kernel"] = capped_kernel(100.0)
    data["time"]["t_final"] = 1.0
    r = fs.simulate(scenario_from_dict(data), method="rk4")
    assert r.status == "diverged"
    assert set(r.event.agents) == {0, 3}


def test_coincident_start_is_rejected_or_reported():
    try:
        sc = load_scenario(
            "paper-a",
            overrides={"agents.positions": [[0, 0], [0, 0], [1, 1], [2, 0]], "time.t_final": 0.1},
        )
    except FormsimError as exc:
        assert "agents.positions" in str(exc)
        return
    r = fs.simulate(sc, method="rk4")
    assert r.status == "diverged" and {0, 1} <= set(r.event.agents)


def test_agent_collision_does_not_fail_obstacle_claim():
    d = head_on_pair(obstacles=[{"center": [5.0, -4.0], "radius": 1.0, "detection_radius": 2.5}])
    r = fs.simulate(scenario_from_dict(d))
    assert r.status == "collision" and r.event.kind == "agents"
    c3 = r.metrics["claims"]["C3"]
    assert c3["value"] > 0
    assert c3["holds"] is True
