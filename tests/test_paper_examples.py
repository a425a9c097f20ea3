"""The paper's examples A and B: dopri5 against scipy's DOP853, B equals A, B's claims."""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs


@pytest.mark.parametrize("name", ["paper-a", "paper-b"])
def test_paper_examples_dopri5_agrees_with_scipy_dop853(
    name, builtin_scenarios, paper_a_result, paper_b_result
):
    sc = builtin_scenarios[name]
    ours = {"paper-a": paper_a_result, "paper-b": paper_b_result}[name]
    ref = fs.simulate(sc, method="scipy:DOP853", rtol=1e-10, atol=1e-10)
    assert ours.status == ref.status == "ok"
    assert ours.t[-1] == ref.t[-1] == 30.0
    assert np.abs(ours.x[-1] - ref.x[-1]).max() < 1e-6
    assert np.abs(ours.v[-1] - ref.v[-1]).max() < 1e-6
    assert ref.stats["method"] == "scipy:DOP853"


def test_paper_b_equals_paper_a_when_no_agent_meets_an_obstacle(paper_a_result, paper_b_result):
    # U and ∇U vanish beyond R: paper-b never enters a detection zone, so it is paper-a.
    a = paper_a_result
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
    # The printed initial velocities sum to zero (docs/equations.md §10).
    assert np.allclose(r.v[0].sum(axis=0), 0.0)
