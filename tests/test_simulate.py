"""simulate(), events, batches, the Lyapunov function, metrics and paper cross-checks."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest
import tomli_w
from scipy.integrate import solve_ivp

import formsim as fs
from formsim import FormsimError
from formsim.dynamics import ClosedLoop
from formsim.protocols.build import build_protocol
from formsim.scenario import builtin_text, load_scenario, scenario_from_dict

METRIC_KEYS = {
    "formation_error",
    "velocity_disagreement",
    "convergence_time",
    "min_agent_distance",
    "min_obstacle_clearance",
    "control_effort",
    "lyapunov_initial",
    "lyapunov_final",
    "lyapunov_max_increase",
    "claims",
}


def paper_dict(name: str = "paper-b") -> dict:
    return tomllib.loads(builtin_text(name))


def capped_kernel(s_max: float) -> fs.UserKernel:
    """The default kernel, but non-finite beyond squared distance ``s_max``."""
    base = fs.LogInverseSquare()
    return fs.UserKernel(
        lambda s, h: np.where(s > s_max, np.inf, base.value(s, h)),
        lambda s, h: np.where(s > s_max, np.inf, base.ds(s, h)),
        name="capped",
    )


def head_on_pair(**extra) -> dict:
    """Two agents flying at each other; the formation barrier turns them around."""
    d = {
        "name": "head-on",
        "time": {"t_final": 2.0, "dt": 0.01, "method": "dopri5", "rtol": 1e-9, "atol": 1e-9},
        "agents": {"positions": [[0.0, 0.0], [10.0, 0.5]], "velocities": [[5.0, 0.0], [-5.0, 0.0]]},
        "graph": {"kind": "undirected-ring"},
        "formation": {"distances": [[0, 3], [3, 0]]},
        "protocol": {"kernel": "log-inverse-square"},
        "events": {"collision_distance": 1.5},
    }
    d.update(extra)
    return d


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


def assert_all_finite(r: fs.Result) -> None:
    for name in ("t", "x", "v", "u", "lyapunov"):
        assert np.isfinite(getattr(r, name)).all(), name
    for name, arr in r.u_terms.items():
        assert np.isfinite(arr).all(), name
    if r.event is not None:
        assert np.isfinite(r.event.x).all() and np.isfinite(r.event.v).all()
        assert math.isfinite(r.event.t)
    for key, val in r.metrics.items():
        if key == "claims":
            for c in val.values():
                assert c["value"] is None or math.isfinite(c["value"])
        elif isinstance(val, list):
            assert all(math.isfinite(x) for x in val), key
        elif val is not None:
            assert math.isfinite(val), key


@pytest.fixture(scope="module")
def paper_b_result() -> fs.Result:
    return fs.simulate(load_scenario("paper-b"), rtol=1e-10, atol=1e-10)


# -- paper cross-checks ----------------------------------------------------


@pytest.mark.parametrize("name", ["paper-a", "paper-b"])
def test_paper_examples_dopri5_agrees_with_scipy_dop853(name, paper_b_result):
    sc = load_scenario(name)
    ours = paper_b_result if name == "paper-b" else fs.simulate(sc, rtol=1e-10, atol=1e-10)
    ref = fs.simulate(sc, method="scipy:DOP853", rtol=1e-10, atol=1e-10)
    assert ours.status == ref.status == "ok"
    assert ours.t[-1] == ref.t[-1] == 30.0
    assert np.abs(ours.x[-1] - ref.x[-1]).max() < 1e-6
    assert np.abs(ours.v[-1] - ref.v[-1]).max() < 1e-6
    assert ref.stats["method"] == "scipy:DOP853"


def test_paper_b_equals_paper_a_when_no_agent_meets_an_obstacle(paper_b_result):
    # U and ∇U vanish beyond R: paper-b never enters a detection zone, so it is paper-a.
    a = fs.simulate(load_scenario("paper-a"), rtol=1e-10, atol=1e-10)
    b = paper_b_result
    radii = [o.detection_radius - o.radius for o in b.scenario.obstacles]
    assert all(c > r for c, r in zip(b.metrics["min_obstacle_clearance"], radii, strict=True))
    assert np.abs(a.x - b.x).max() < 1e-12 and np.abs(a.v - b.v).max() < 1e-12
    assert np.all(b.u_terms["obstacle"] == 0.0)


def test_paper_b_claims(paper_b_result):
    r = paper_b_result
    claims = r.metrics["claims"]
    assert claims["C3"]["holds"] and claims["C3"]["value"] > 0
    assert claims["C3"]["value"] == pytest.approx(min(r.metrics["min_obstacle_clearance"]))
    assert claims["C5"]["holds"]
    assert r.metrics["lyapunov_final"] < r.metrics["lyapunov_initial"]
    # C4 is untested (no agent meets an obstacle) and says so.
    assert claims["C4"]["tested"] is False and "untested" in claims["C4"]["note"]
    # The printed initial velocities sum to zero (EQUATIONS.md §10).
    assert np.allclose(r.v[0].sum(axis=0), 0.0)


# -- Lyapunov function -----------------------------------------------------


@pytest.fixture(scope="module")
def obstacle_zone_run() -> fs.Result:
    # paper-b with obstacles[0] moved onto agent 0's early path, so it enters the zone.
    sc = load_scenario(
        "paper-b",
        overrides={
            "obstacles[0].center": [11.8, -1.2],
            "obstacles[0].radius": 1.0,
            "obstacles[0].detection_radius": 3.0,
            "time.t_final": 2.0,
            "time.dt": 1e-3,
            "time.rtol": 1e-12,
            "time.atol": 1e-12,
        },
    )
    return fs.simulate(sc)


def test_lyapunov_rate_matches_finite_differences_of_v(obstacle_zone_run):
    r = obstacle_zone_run
    assert r.status == "ok"
    proto = build_protocol(r.scenario)
    dt = r.t[1] - r.t[0]
    ob = r.scenario.obstacles[0]
    in_zone = (ob.clearance(r.x) + ob.radius <= ob.detection_radius).any(axis=1)
    assert in_zone.sum() > 100  # an agent spends > 0.1 s inside the detection radius
    assert np.abs(r.u_terms["obstacle"][in_zone]).max() > 1.0
    assert r.metrics["claims"]["C4"]["tested"]

    rate = proto.lyapunov_rate(r.x, r.v)
    lyap = r.lyapunov
    assert np.allclose(lyap, proto.lyapunov(r.x, r.v), rtol=1e-14)
    # Fourth-order central differences of the stored V; skip the violent first 0.05 s.
    fd = (-lyap[4:] + 8 * lyap[3:-1] - 8 * lyap[1:-3] + lyap[:-4]) / (12 * dt)
    keep = r.t[2:-2] >= 0.05
    scale = np.abs(rate).max()
    err = np.abs(fd - rate[2:-2])
    assert err[keep].max() < 2e-5 * scale
    assert err[keep & in_zone[2:-2]].max() < 2e-5 * scale
    # Plain second-order central differences agree to O(dt^2) as well.
    fd2 = (lyap[2:] - lyap[:-2]) / (2 * dt)
    assert np.abs(fd2 - rate[1:-1])[r.t[1:-1] >= 0.05].max() < 1e-3 * scale
    # The check is sensitive to the obstacle term: V without U does not match.
    v_no_obstacle = lyap - proto.obstacle.potential(r.x)
    fd_wrong = (v_no_obstacle[2:] - v_no_obstacle[:-2]) / (2 * dt)
    assert np.abs(fd_wrong - rate[1:-1])[in_zone[1:-1]].max() > 1e-2 * scale


def test_stored_u_is_the_acceleration(obstacle_zone_run):
    r = obstacle_zone_run
    dt = r.t[1] - r.t[0]
    dv = (r.v[2:] - r.v[:-2]) / (2 * dt)
    keep = r.t[1:-1] >= 0.05
    err = np.abs(dv - r.u[1:-1])[keep]
    assert err.max() < 1e-3 * np.abs(r.u[1:-1][keep]).max()
    dx = (r.x[2:] - r.x[:-2]) / (2 * dt)
    assert np.abs(dx - r.v[1:-1])[keep].max() < 1e-4 * np.abs(r.v).max()


# -- events ----------------------------------------------------------------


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


# -- batch -----------------------------------------------------------------


def _assert_batch_matches(batch, singles):
    assert len(batch) == len(singles)
    for b, r in enumerate(singles):
        end_x = r.event.x if r.event is not None else r.x[-1]
        end_v = r.event.v if r.event is not None else r.v[-1]
        assert np.abs(batch.x_final[b] - end_x).max() <= 1e-12
        assert np.abs(batch.v_final[b] - end_v).max() <= 1e-12
        assert batch.t_final[b] == r.metrics["t_final"]
        assert batch.status[b] == r.status and batch.messages[b] == r.message
        for key, val in r.metrics.items():
            if key == "claims":
                for c, claim in val.items():
                    assert batch.metrics["claims"][c]["holds"][b] == claim["holds"]
                    want = np.nan if claim["value"] is None else claim["value"]
                    np.testing.assert_allclose(
                        batch.metrics["claims"][c]["value"][b], want, rtol=0, atol=1e-12
                    )
            else:
                want = np.nan if val is None else np.asarray(val, dtype=float)
                np.testing.assert_allclose(batch.metrics[key][b], want, rtol=0, atol=1e-12)


def test_simulate_batch_equals_loop_including_an_event():
    d = head_on_pair(obstacles=[{"center": [5.0, -4.0], "radius": 1.0, "detection_radius": 2.5}])
    sc = scenario_from_dict(d)
    x0 = np.array([[[0, 0], [10, 0.5]], [[0, 0], [5, 0.5]], [[2, -1], [6, 1]]], float)
    v0 = np.array([[[5, 0], [-5, 0]], [[0, 0], [0, 0]], [[0, -1], [0, 0.5]]], float)
    batch = fs.simulate_batch(sc, x0, v0)
    singles = [fs.simulate(sc.replace(positions=x0[b], velocities=v0[b])) for b in range(3)]
    assert [r.status for r in singles] == ["collision", "ok", "ok"]
    _assert_batch_matches(batch, singles)
    assert batch.trajectories is None
    assert set(batch.metrics) >= METRIC_KEYS


def test_simulate_batch_trajectories_and_options():
    sc = load_scenario("paper-b")
    x0 = np.stack([sc.positions, sc.positions + [[0.1, 0], [0, 0.1], [0, 0], [0, 0]]])
    v0 = np.stack([sc.velocities, sc.velocities])
    batch = fs.simulate_batch(sc, x0, v0, store="trajectory", every=10, t_final=1.0)
    assert np.all(batch.t_final == 1.0)
    full = fs.simulate(sc, t_final=1.0)
    traj = batch.trajectories[0]
    assert np.array_equal(traj.t, full.t[::10]) and np.array_equal(traj.x, full.x[::10])
    assert np.array_equal(batch.x_final[0], full.x[-1])
    with pytest.raises(FormsimError, match=r"^x0.*shape \(B, 4, 2\)"):
        fs.simulate_batch(sc, x0[:, :3], v0[:, :3])
    with pytest.raises(FormsimError, match=r"^store.*'final' or 'trajectory'"):
        fs.simulate_batch(sc, x0, v0, store="all")
    with pytest.raises(FormsimError, match=r"^every \(0\) must be >= 1"):
        fs.simulate_batch(sc, x0, v0, every=0)


def test_simulate_batch_with_kernel_object():
    data = paper_dict("paper-a")
    data["protocol"]["kernel"] = fs.LogInverseSquare()
    sc = scenario_from_dict(data)
    batch = fs.simulate_batch(sc, sc.positions[None], sc.velocities[None], t_final=1.0)
    single = fs.simulate(sc, t_final=1.0)
    assert np.abs(batch.x_final[0] - single.x[-1]).max() <= 1e-12


# -- scenario round trip ---------------------------------------------------


def _assert_same_result(a: fs.Result, b: fs.Result) -> None:
    assert a.status == b.status and a.message == b.message
    for name in ("t", "x", "v", "u", "lyapunov"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metrics == b.metrics


def test_scenario_toml_round_trip(tmp_path):
    sc = load_scenario(
        "paper-b",
        overrides={
            "time.t_final": 4.0,
            "obstacles[0].center": [11.8, -1.2],
            "obstacles[0].radius": 1.0,
            "obstacles[0].detection_radius": 3.0,
        },
    )
    path = tmp_path / "round.toml"
    path.write_text(sc.to_toml())
    back = load_scenario(path)
    assert back.to_dict() == sc.to_dict()
    assert back.name == sc.name and back.description == sc.description
    _assert_same_result(fs.simulate(sc), fs.simulate(back))


def test_scenario_toml_round_trip_generated_start_and_reference(tmp_path):
    data = {
        "name": "generated",
        "time": {"t_final": 2.0, "dt": 0.05, "method": "rk4"},
        "agents": {
            "count": 5,
            "seed": 7,
            "positions": {"box": [[-3, -3], [3, 3]]},
            "velocities": {"around": "formation", "noise": 0.2},
        },
        "graph": {"kind": "star", "weight": 2.0},
        "formation": {"shape": "polygon", "side": 2.0, "pairs": "graph"},
        "protocol": {"a": 1.0, "beta": 5.0, "gamma": 2.0, "kernel": "log-inverse"},
        "reference": {"velocity": [1.0, 0.5], "gain": 0.5, "agents": [0]},
        "metrics": {"formation_tolerance": 0.1, "velocity_tolerance": 0.2},
    }
    sc = scenario_from_dict(data)
    assert sc.n == 5 and sc.pairs == "graph" and sc.reference.agents == (0,)
    again = scenario_from_dict(data)
    assert np.array_equal(sc.positions, again.positions)  # seeded generator
    path = tmp_path / "gen.toml"
    path.write_text(sc.to_toml())
    back = load_scenario(path)
    assert np.array_equal(back.positions, sc.positions)
    assert back.formation == sc.formation and back.graph == sc.graph
    _assert_same_result(fs.simulate(sc), fs.simulate(back))


# -- metrics ---------------------------------------------------------------


def test_metrics_sanity(paper_b_result):
    r = paper_b_result
    m = r.metrics
    assert set(m) >= METRIC_KEYS
    assert set(m["claims"]) == {"C1", "C2", "C3", "C4", "C5"}
    for claim in m["claims"].values():
        assert {"holds", "value", "note"} <= set(claim)
        assert isinstance(claim["holds"], bool) and isinstance(claim["note"], str)
        assert claim["note"]
        assert claim["value"] is None or isinstance(claim["value"], float)
    assert r.status == "ok" and r.message == "reached t_final" and r.event is None
    assert_all_finite(r)
    # u is the sum of its terms, and both match the protocol evaluated afresh.
    assert set(r.u_terms) == {"formation", "velocity", "obstacle"}
    assert np.allclose(r.u, sum(r.u_terms.values()), rtol=0, atol=1e-12)
    proto = build_protocol(r.scenario)
    assert np.allclose(r.u, proto.control(r.x, r.v), rtol=1e-12, atol=1e-12)
    for name, arr in proto.control_terms(r.x, r.v).items():
        assert np.allclose(r.u_terms[name], arr, rtol=1e-12, atol=1e-12)


def test_metrics_values_are_consistent(paper_b_result):
    r = paper_b_result
    m, sc = r.metrics, r.scenario
    assert m["formation_error"] == pytest.approx(float(sc.formation.error(r.x[-1])), rel=1e-12)
    vbar = r.v[-1].mean(axis=0)
    assert m["velocity_disagreement"] == pytest.approx(
        np.linalg.norm(r.v[-1] - vbar, axis=1).max(), rel=1e-12
    )
    pair = np.linalg.norm(r.x[:, :, None] - r.x[:, None], axis=-1)
    pair[:, np.arange(4), np.arange(4)] = np.inf
    assert m["min_agent_distance"] == pytest.approx(pair.min(), rel=1e-12)
    clear = [float(o.clearance(r.x).min()) for o in sc.obstacles]
    assert m["min_obstacle_clearance"] == pytest.approx(clear, rel=1e-12)
    effort = np.trapezoid((r.u**2).sum(axis=(1, 2)), r.t)
    assert m["control_effort"] == pytest.approx(effort, rel=1e-12)
    v0 = build_protocol(sc).lyapunov(sc.positions, sc.velocities)
    assert m["lyapunov_initial"] == pytest.approx(v0, rel=1e-14)
    assert m["lyapunov_final"] == pytest.approx(r.lyapunov[-1], rel=1e-14)
    assert m["lyapunov_max_increase"] == pytest.approx(np.diff(r.lyapunov).max(), rel=1e-12)
    assert m["t_final"] == 30.0
    # The paper-b group never settles into the square: no convergence time, C1 fails.
    assert m["convergence_time"] is None and not m["claims"]["C1"]["holds"]


def test_convergence_time_reported_when_formation_is_reached():
    # A start on the desired square, at rest: converged from t = 0.
    data = paper_dict("paper-a")
    h = 4.0
    data["agents"]["positions"] = [[0, 0], [h, 0], [h, h], [0, h]]
    data["agents"]["velocities"] = [[0.0, 0.0]] * 4
    data["time"]["t_final"] = 1.0
    r = fs.simulate(scenario_from_dict(data))
    assert r.metrics["convergence_time"] == 0.0
    assert r.metrics["formation_error"] < 1e-12
    assert all(r.metrics["claims"][c]["holds"] for c in ("C1", "C2", "C5"))
    assert r.metrics["claims"]["C3"]["tested"] is False


# -- simulate() API --------------------------------------------------------


def test_simulate_options_and_progress():
    sc = load_scenario("paper-a")
    seen = []
    r = fs.simulate(sc, t_final=0.5, dt=0.1, progress=seen.append, backend="numpy")
    assert np.allclose(r.t, [0, 0.1, 0.2, 0.3, 0.4, 0.5]) and r.x.shape == (6, 4, 2)
    assert seen and seen[-1] == 0.5 and all(b > a for a, b in zip(seen, seen[1:], strict=False))
    assert r.stats["nsteps"] == len(seen) and r.stats["nfev"] > 0
    # The compiled loop reports once, at the end.
    seen.clear()
    fs.simulate(sc, t_final=0.5, dt=0.1, progress=seen.append, backend="numba")
    assert seen == [0.5]
    with pytest.raises(FormsimError, match=r"^rtoll.*unknown option"):
        fs.simulate(sc, rtoll=1e-3)
    with pytest.raises(FormsimError, match=r"^time\.dt.*must be positive"):
        fs.simulate(sc, dt=-1.0)
    assert copy.deepcopy(sc.time) == sc.time  # options never mutate the scenario
    assert sc.time.t_final == 30.0


def test_rk4_and_dopri5_agree_on_a_short_horizon():
    sc = load_scenario("paper-b", overrides={"time.t_final": 1.0})
    ref = fs.simulate(sc, rtol=1e-11, atol=1e-11)
    rk4 = fs.simulate(sc, method="rk4", dt=1e-3)
    assert rk4.status == "ok" and rk4.stats["nsteps"] == 1000
    assert np.abs(rk4.x[-1] - ref.x[-1]).max() < 1e-5
