"""The CBF safety filter: its d_min default, the infeasible fallback, its counts, its cost."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

import formsim as fs
from formsim.integrate import driver
from formsim.model.obstacles import Obstacle, ObstacleField
from formsim.protocols import CBFFilter
from formsim.protocols.build import build_protocol
from formsim.scenario import scenario_from_dict
from formsim.studies.compare import compare


class Fixed:
    """A nominal protocol that returns a set input."""

    name, terms = "fixed", ()

    def __init__(self, u=None):
        self.u = u

    def control(self, x, v, t=0.0):
        return self.u


def _bound(u, mode):
    return np.linalg.norm(u, axis=-1).max() if mode == "norm" else np.abs(u).max()


# -- d_min -------------------------------------------------------------------


def _pentagon(protocol="paper+cbf", cbf=None, t_final=20.0) -> dict:
    """Five agents on a pentagon of side 1.2 with collision_distance 1, flown at 1.5 m/s
    through a 1.2 m gap between two obstacles with ||u|| <= 2: the gap squeezes pairs onto
    the CBF's d_min (issue 12's 5-agent comparison row, as ``formsim compare`` runs it)."""
    ang = 2 * np.pi * np.arange(5) / 5
    radius = 1.2 / (2 * np.sin(np.pi / 5))
    d = {
        "name": "pentagon-gap",
        "time": {"t_final": t_final, "dt": 0.05},
        "agents": {"positions": (radius * np.column_stack([np.cos(ang), np.sin(ang)])).tolist()},
        "graph": {"kind": "ring"},
        "formation": {"shape": "polygon", "side": 1.2},
        "protocol": {"name": protocol},
        "reference": {"velocity": [1.5, 0.0], "gain": 2.0},
        "actuator": {"u_max": 2.0},
        "events": {"collision_distance": 1.0},
        "obstacles": [
            {"center": [12.0, 2.6], "radius": 2.0, "detection_radius": 4.0},
            {"center": [12.0, -2.6], "radius": 2.0, "detection_radius": 4.0},
        ],
    }
    if cbf is not None:
        d["protocol"]["cbf"] = cbf
    return d


@pytest.mark.parametrize(
    "cbf, collision, d_min",
    [(None, 1.0, 1.1), ({"margin": 0.3}, 1.0, 1.3), ({"d_min": 1.05}, 1.0, 1.05), (None, 0, 0)],
)
def test_d_min_defaults_to_collision_distance_plus_margin(cbf, collision, d_min):
    d = _pentagon(cbf=cbf)
    d["events"]["collision_distance"] = collision
    f = build_protocol(scenario_from_dict(d))
    assert isinstance(f, CBFFilter) and f.d_min == pytest.approx(d_min, abs=1e-15)


def _count_scan(monkeypatch):
    calls = [0]
    scan = driver._scan

    def counting(*args):
        calls[0] += 1
        return scan(*args)

    monkeypatch.setattr(driver, "_scan", counting)
    return calls


def test_pair_constraints_run_finishes_with_bounded_work(monkeypatch):
    # With d_min = collision_distance this run held a pair on the agent event's threshold
    # and did not finish in 300 s (the scan recursed ~1/g times per step); with the
    # default d_min = 1.1: 2209 evaluations, 306 steps, 2448 scan calls.
    calls = _count_scan(monkeypatch)
    r = compare(scenario_from_dict(_pentagon()), ["paper+cbf"])["paper+cbf"]
    assert r.status == "ok"
    assert r.stats["nfev"] < 3000 and r.stats["nsteps"] < 400
    assert r.stats["event_scan_capped"] == 0 and calls[0] < 4000
    # The gap did squeeze a pair onto d_min (below the formation's side 1.2).
    assert 1.1 - 1e-6 <= r.metrics["min_agent_distance"] < 1.15
    assert _bound(r.u, "norm") <= 2.0 * (1 + 1e-12)


def test_pair_held_on_the_threshold_costs_a_bounded_scan(monkeypatch):
    # d_min = collision_distance: the grazing case. Every step's scan stops at its budget
    # and says so (2473 evaluations, 346 steps, 7816 scan calls, measured).
    calls = _count_scan(monkeypatch)
    r = fs.simulate(scenario_from_dict(_pentagon(cbf={"d_min": 1.0})))
    assert r.status == "ok" and r.stats["nsteps"] < 500
    capped = r.stats["event_scan_capped"]
    assert capped > 0 and f"ran out of its budget in {capped} steps" in r.message
    # One top-level scan per probe gap, two events (obstacle, agents), at most 2 calls per
    # midpoint (the left and right halves), plus the calls refused once the budget is out.
    n = r.stats["nsteps"]
    assert calls[0] <= 2 * n * (4 + 2 * driver.SCAN_BUDGET + 8)
    assert r.metrics["min_agent_distance"] >= 1.0 - 1e-6


# -- the infeasible fallback ---------------------------------------------------


def _random_instance(rng, trial):
    n, d = int(rng.integers(2, 6)), (2, 2, 3)[trial % 3]
    field = ObstacleField([Obstacle(rng.uniform(-3, 3, d), 1.0, 2.0) for _ in range(2)], d)
    mode = ("norm", "component")[trial % 2]
    f = CBFFilter(Fixed(), field, margin=0.1, d_min=1.0, u_max=2.0, mode=mode)
    x = rng.uniform(-3, 3, (n, d)) * 10 ** rng.uniform(-2, 1)
    v = rng.normal(0, 1, (n, d)) * 10 ** rng.uniform(-1, 3)
    f.inner.u = rng.normal(0, 1, (n, d)) * 10 ** rng.uniform(-1, 4)
    return f, x, v, mode


def _lp(A, b, n):
    return linprog(np.zeros(n), A_ub=A, b_ub=b, bounds=[(None, None)] * n, method="highs")


def test_random_instances_stay_within_bounds_and_infeasible_ones_are_counted():
    rng = np.random.default_rng(np.random.SeedSequence(20240612))
    seen = {"feasible": 0, "infeasible": 0}
    for trial in range(300):
        f, x, v, mode = _random_instance(rng, trial)
        u = f.control(x, v)
        assert np.isfinite(u).all() and _bound(u, mode) <= 2.0 * (1 + 1e-12)
        n = u.size
        G, h = f.constraints(x, v)
        G, h = G / np.linalg.norm(G, axis=1)[:, None], h / np.linalg.norm(G, axis=1)
        Gb, hb = f._bounds(*x.shape)
        A = np.vstack([G, Gb])
        # Decided by HiGHS, away from the borderline: feasible with 1e-7 to spare, or
        # infeasible even with 1e-7 of slack on every condition.
        if _lp(A, np.concatenate([h - 1e-7, hb]), n).status == 0:
            seen["feasible"] += 1
            assert f.infeasible == 0
            assert (G @ u.ravel() - h).max() <= 1e-6
        elif _lp(A, np.concatenate([h + 1e-7, hb]), n).status == 2:
            seen["infeasible"] += 1
            assert f.infeasible == 1
            # Least violating: the slack QP's optimum is no worse than HiGHS's least total
            # violation (u*, s*), so ||s||² <= ||s*||² + ||u* - u_nom||² / penalty.
            m = G.shape[0]
            lp = linprog(
                np.concatenate([np.zeros(n), np.ones(m)]),
                A_ub=np.block([[G, -np.eye(m)], [Gb, np.zeros((Gb.shape[0], m))]]),
                b_ub=np.concatenate([h, hb]),
                bounds=[(None, None)] * n + [(0, None)] * m,
                method="highs",
            )
            assert lp.status == 0
            u_star, s_star = lp.x[:n], lp.x[n:]
            s = np.maximum(0.0, G @ u.ravel() - h)
            dev = ((u_star - f.inner.u.ravel()) ** 2).sum() / f.SLACK_PENALTY
            assert (s * s).sum() <= (s_star * s_star).sum() + dev + 1e-6 * (1 + m)
    # Both kinds were drawn, many times.
    assert seen["feasible"] > 100 and seen["infeasible"] > 50


def test_last_resort_when_quadprog_fails_stays_within_bounds(monkeypatch):
    import qpsolvers

    monkeypatch.setattr(qpsolvers, "solve_qp", lambda *a, **k: None)
    rng = np.random.default_rng(np.random.SeedSequence(7))
    for trial in range(20):
        f, x, v, mode = _random_instance(rng, trial)
        f.inner.u = np.full(x.shape, 1e3)  # far outside the bounds: the filter must act
        u = f.control(x, v)
        assert _bound(u, mode) <= 2.0 * (1 + 1e-12)
        assert f.infeasible == 1 and f.unsolved == 1


def test_coincident_agents_give_a_finite_input():
    # The pair row has a zero gradient: no input changes it; it is counted, not divided by.
    f = CBFFilter(Fixed(np.array([[3.0, 0.0], [-3.0, 0.0]])), ObstacleField([], 2), d_min=1.0)
    x = np.array([[1.0, 1.0], [1.0, 1.0]])
    u = f.control(x, np.zeros((2, 2)))
    assert np.isfinite(u).all() and f.infeasible == 1
    f.u_max = 2.0
    u = f.control(x, np.zeros((2, 2)))
    assert np.isfinite(u).all() and _bound(u, "norm") <= 2.0 and f.infeasible == 2


def test_within_bounds_is_exact_for_every_polytope():
    rng = np.random.default_rng(np.random.SeedSequence(3))
    for mode, d in (("norm", 2), ("norm", 3), ("component", 2)):
        f = CBFFilter(Fixed(), ObstacleField([], d), u_max=1.5, mode=mode)
        w = f.within_bounds(rng.normal(0, 10, (50, d)))
        assert _bound(w, mode) <= 1.5 * (1 + 1e-15)
        faces, limit = f._faces(d)
        assert (w @ faces.T).max() <= limit * (1 + 1e-15)
        inside = np.full((1, d), 0.5)  # already inside: unchanged
        np.testing.assert_array_equal(f.within_bounds(inside), inside)


# -- the counts in the metrics -------------------------------------------------


def test_infeasible_counts_in_the_metrics():
    # An agent at 3 m/s, 4 m from an obstacle's surface, may brake at 1 m/s²: the ECBF
    # condition cannot be met, the filter brakes as hard as the bounds allow, and the
    # agent still reaches the surface.
    sc = scenario_from_dict(
        {
            "name": "brake",
            "time": {"t_final": 4.0, "dt": 0.05},
            "agents": {"positions": [[0.0, 0.0], [0.0, -6.0]], "velocities": [[3.0, 0], [0, 0]]},
            "graph": {"kind": "complete"},
            "formation": {"distances": [[0, 6.0], [6.0, 0]]},
            "protocol": {"name": "paper+cbf", "gamma": 0.0},
            "actuator": {"u_max": 1.0},
            "obstacles": [{"center": [5.0, 0.0], "radius": 1.0, "detection_radius": 2.0}],
        }
    )
    r = fs.simulate(sc)
    assert r.status == "collision" and r.event.obstacle == 0
    assert _bound(r.u, "norm") <= 1.0 * (1 + 1e-12)
    # Samples: recount with a fresh filter, and by HiGHS, at each stored sample.
    fresh = build_protocol(sc)
    infeasible = 0
    for k in range(r.t.size):
        before = fresh.infeasible
        fresh.control(r.x[k], r.v[k], r.t[k])
        G, h = fresh.constraints(r.x[k], r.v[k])
        G, h = G / np.linalg.norm(G, axis=1)[:, None], h / np.linalg.norm(G, axis=1)
        Gb, hb = fresh._bounds(*r.x[k].shape)
        lp = _lp(np.vstack([G, Gb]), np.concatenate([h, hb]), G.shape[1])
        assert (lp.status == 2) == (fresh.infeasible > before)
        infeasible += lp.status == 2
    assert r.metrics["cbf_infeasible_samples"] == infeasible and 0 < infeasible < r.t.size
    # Evaluations: every right-hand side of the integration (the stepper's nfev and the
    # driver's check of the initial state), of which the infeasible ones.
    assert 0 < r.metrics["cbf_infeasible_evaluations"] <= r.stats["nfev"] + 1
