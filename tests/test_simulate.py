"""simulate() and simulate_batch() (simulate.py): options, progress, batches equal loops."""

from __future__ import annotations

import copy

import numpy as np
import pytest

import formsim as fs
from formsim import FormsimError
from formsim.scenario import load_scenario, scenario_from_dict
from helpers import METRIC_KEYS, head_on_pair, paper_dict

# -- batch --------------------------------------------------------------------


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


def test_simulate_batch_trajectories_and_options(builtin_scenarios):
    sc = builtin_scenarios["paper-b"]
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


# -- simulate() API -----------------------------------------------------------


def test_simulate_options_and_progress(builtin_scenarios):
    sc = builtin_scenarios["paper-a"]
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
