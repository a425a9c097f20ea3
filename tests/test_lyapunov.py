"""Along a run that enters a detection zone: V's rate is dV/dt, and the stored u is dv/dt."""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs
from formsim.protocols.build import build_protocol
from formsim.scenario import load_scenario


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
