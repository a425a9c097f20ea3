"""Metrics (metrics.py): the keys and claims, each value recomputed from the trajectory."""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs
from formsim.protocols.build import build_protocol
from formsim.scenario import scenario_from_dict
from helpers import METRIC_KEYS, assert_all_finite, paper_dict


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
    # Minima over continuous time (formsim.integrate.extrema): at most the sampled ones,
    # and within what the motion covers in one output interval (0.01 s, speeds < 1 m/s).
    assert pair.min() - 0.01 < m["min_agent_distance"] <= pair.min()
    clear = np.array([float(o.clearance(r.x).min()) for o in sc.obstacles])
    got = np.array(m["min_obstacle_clearance"])
    assert np.all(got <= clear) and np.all(clear - got < 0.01)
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
