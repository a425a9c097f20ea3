"""The step screen of the events (formsim.integrate.events.pair_screen, obstacle_screen):
a step proven free of a crossing skips its probes, and nothing it proves changes a run."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formsim.backends.dense import solve_compiled
from formsim.dynamics import ClosedLoop
from formsim.integrate import solve
from formsim.integrate.driver import output_grid
from formsim.integrate.rk import RK4, DormandPrince
from formsim.scenario import scenario_from_dict
from formsim.simulate import _tracker
from helpers import head_on_pair


def _graze(method: str, dt: float = 0.01) -> dict:
    """Two agents at 10 m/s, agent 1 into obstacle 0 (weak avoidance: a contact)."""
    return {
        "name": "graze",
        "time": {"t_final": 1.0, "dt": dt, "method": method},
        "agents": {"positions": [[0.0, 3.0], [0.0, 0.9]], "velocities": [[10.0, 0.0], [10.0, 0.0]]},
        "graph": {"kind": "undirected-ring"},
        "formation": {"distances": [[0, 3], [3, 0]]},
        "protocol": {"gamma": 0.001, "kernel": "log-inverse-square"},
        "obstacles": [{"center": [5.0, 0.0], "radius": 1.0, "detection_radius": 1.2}],
    }


CASES = {
    "agents-dopri5": lambda: head_on_pair(),
    "agents-rk4": lambda: {**head_on_pair(), "time": {"t_final": 2.0, "dt": 0.05, "method": "rk4"}},
    "coincide": lambda: {**head_on_pair(events={"collision_distance": 0.0})},
    "obstacle-dopri5": lambda: _graze("dopri5"),
    "obstacle-rk4": lambda: _graze("rk4", 0.05),
}


def _solve(sc, screened: bool):
    loop = ClosedLoop(sc)
    events = loop.events()
    if not screened:
        events = [dataclasses.replace(ev, screen=None) for ev in events]
    y0 = loop.pack(sc.positions, sc.velocities)
    t_eval = output_grid(sc.time.t_final, sc.time.dt)
    sol = solve(
        loop,
        t_eval,
        y0,
        sc.time.method,
        rtol=sc.time.rtol,
        atol=sc.time.atol,
        dt=sc.time.dt,
        events=events,
        extrema=_tracker(sc),
    )
    return sol, t_eval, y0


@pytest.mark.parametrize("case", sorted(CASES))
def test_screen_changes_no_event_nor_sample(case):
    sc = scenario_from_dict(CASES[case]())
    a, _, _ = _solve(sc, screened=True)
    b, _, _ = _solve(sc, screened=False)
    assert a.status == b.status and a.nsteps == b.nsteps
    assert (a.event is None) == (b.event is None)
    if a.event is not None:
        assert (a.event.name, a.event.t) == (b.event.name, b.event.t)
        np.testing.assert_array_equal(a.event.y, b.event.y)
    np.testing.assert_array_equal(a.y, b.y)
    assert a.extrema == b.extrema
    assert a.scan_capped <= b.scan_capped


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_screen_equals_numpy(case):
    sc = scenario_from_dict(CASES[case]())
    a, t_eval, y0 = _solve(sc, screened=True)
    b = solve_compiled(sc, t_eval, y0, sc.time.method, sc.time.rtol, sc.time.atol, sc.time.dt)
    assert (a.status, a.nsteps, a.scan_capped) == (b.status, b.nsteps, b.scan_capped)
    assert (a.event is None) == (b.event is None)
    if a.event is not None:
        assert a.event.name == b.event.name
        assert b.event.t == pytest.approx(a.event.t, rel=1e-10)
    np.testing.assert_allclose(b.y, a.y, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("cls", [RK4, DormandPrince])
def test_screen_is_sound_on_random_steps(cls):
    """Where a screen proves a step free, the pair distances on a fine grid of the step's
    interpolant stay above the threshold."""
    from formsim.integrate.events import pair_screen

    rng = np.random.default_rng(np.random.SeedSequence(13))
    n, d, dmin = 6, 2, 0.5
    screen = pair_screen(n, d, dmin, squared=False)
    iu = np.triu_indices(n, 1)
    proven = 0
    for _ in range(200):
        x0 = rng.uniform(0, 10, (n, d))
        v0 = rng.normal(scale=1.0, size=(n, d))
        w = rng.normal(size=(n, d))

        def fun(t, y, w=w):
            return np.concatenate([y[n * d :], (w * np.cos(3 * t)).ravel()])

        st = cls(fun, 0.0, np.concatenate([x0.ravel(), v0.ravel()]), 1.0, dt=0.2)
        st.step()
        dense = st.dense_output()
        x1 = st.y[: n * d].reshape(n, d)
        g1 = float(np.linalg.norm(x1[iu[0]] - x1[iu[1]], axis=-1).min() - dmin)
        if not (g1 > 0 and screen(dense, st.t_old, st.t, st.y, g1)):
            continue
        proven += 1
        for t in np.linspace(st.t_old, st.t, 201):
            x = dense(t)[: n * d].reshape(n, d)
            assert np.linalg.norm(x[iu[0]] - x[iu[1]], axis=-1).min() > dmin
    assert proven > 20
