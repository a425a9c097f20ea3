"""Series, then metrics (metrics.py, backends/series.py): compiled twin, dV/dt, batch bits."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tests.test_protocols import free_team

import formsim as fs
from formsim import load_scenario
from formsim.backends.series import series_compiled, supported
from formsim.dynamics import ClosedLoop
from formsim.integrate.extrema import Extrema
from formsim.metrics import Series, compute_metrics, metrics_from_series, series_numpy
from formsim.scenario import scenario_from_dict

CASES = {
    "paper-b": {},
    "paper-a": {},
    "paper-b-tracking": {},  # the reference term, a schedule
    "swarm-24": {"formation.pairs": "graph"},
    "octahedron-3d": {},  # d = 3, with a reference term
}


def _fields(series: Series):
    for f in dataclasses.fields(series):
        val = getattr(series, f.name)
        if isinstance(val, dict):
            for name, arr in val.items():
                yield f"{f.name}[{name}]", arr
        else:
            yield f.name, val


@pytest.mark.parametrize("name", CASES)
def test_compiled_series_equals_numpy(name):
    sc = load_scenario(name, overrides={**CASES[name], "time.t_final": 4.0})
    assert supported(sc)
    r = fs.simulate(sc, backend="numba")
    ref = series_numpy(sc, ClosedLoop(sc).protocol, r.t, r.x, r.v, False)
    got = series_compiled(sc, r.t, r.x, r.v)
    assert list(got.u_terms) == list(ref.u_terms)
    assert got.u is got.u_nominal
    for (key, want), (_, have) in zip(_fields(ref), _fields(got), strict=True):
        want, have = np.asarray(want), np.asarray(have)
        assert want.shape == have.shape, key
        if want.dtype == bool:
            np.testing.assert_array_equal(have, want, err_msg=key)
        else:
            scale = max(1.0, float(np.abs(want).max(initial=0.0)))
            np.testing.assert_allclose(have, want, rtol=0, atol=1e-10 * scale, err_msg=key)


def _crossing(name, saturated=True, **time):
    """``saturated-crossing`` (4 agents, 3 obstacles, a reference schedule, ``u_max``)
    under the law ``name``, its saturation kept or dropped."""
    d = load_scenario("saturated-crossing").to_dict()
    d["protocol"]["name"] = name
    if not saturated:
        d.pop("actuator", None)
    d["time"] = {**d["time"], "t_final": 12.0, **time}
    return scenario_from_dict(d)


FILTERED = {
    "linear-consensus": ("linear-consensus", False),
    "olfati-saber": ("olfati-saber", False),
    "paper saturated": ("paper", True),
    "olfati-saber saturated": ("olfati-saber", True),
    "paper+cbf": ("paper+cbf", True),  # the filter's u_max
    "linear-consensus+cbf": ("linear-consensus+cbf", False),
    "olfati-saber+cbf": ("olfati-saber+cbf", True),
}


@pytest.mark.parametrize("case", FILTERED)
def test_compiled_series_of_rivals_and_filters_equals_numpy(case):
    name, saturated = FILTERED[case]
    sc = _crossing(name, saturated)
    assert supported(sc)
    r = fs.simulate(sc, backend="numba")
    protocol = ClosedLoop(sc).protocol
    filtered = saturated or "+cbf" in name
    ref = series_numpy(sc, protocol, r.t, r.x, r.v, filtered)
    flags = np.ones(r.t.size, dtype=bool)
    got = series_compiled(sc, r.t, r.x, r.v, infeasible=flags)
    assert list(got.u_terms) == list(ref.u_terms)
    assert (got.u is got.u_nominal) == (not filtered)
    if saturated:
        assert np.abs(ref.u - ref.u_nominal).max() > 1e-3  # the bound acted
    for (key, want), (_, have) in zip(_fields(ref), _fields(got), strict=True):
        want, have = np.asarray(want), np.asarray(have)
        assert want.shape == have.shape, key
        if want.dtype == bool:
            np.testing.assert_array_equal(have, want, err_msg=key)
        else:
            scale = max(1.0, float(np.abs(want).max(initial=0.0)))
            np.testing.assert_allclose(have, want, rtol=0, atol=1e-10 * scale, err_msg=key)
    # the samples where the filter was infeasible: CBFFilter.infeasible's count
    assert flags.sum() == getattr(protocol, "infeasible", 0)


def test_compiled_series_flags_the_infeasible_samples():
    """States where the CBF conditions contradict the bound (agents rushing at an
    obstacle, u_max = 2) or cannot change (coincident agents): each flagged sample is one
    that CBFFilter counts infeasible, and the inputs still agree."""
    sc = _crossing("paper+cbf")
    rng = np.random.default_rng(np.random.SeedSequence(29))
    T = 12
    x = np.array([29.0, 16.0]) + rng.normal(scale=0.3, size=(T, sc.n, 2))
    v = rng.normal(scale=4.0, size=(T, sc.n, 2)) - np.array([6.0, 0.0])
    x[::3, 1] = x[::3, 0]
    v[::3, 1] = v[::3, 0]
    t = np.linspace(0.0, 5.0, T)
    protocol = ClosedLoop(sc).protocol
    ref = series_numpy(sc, protocol, t, x, v, True)
    flags = np.zeros(T, dtype=bool)
    got = series_compiled(sc, t, x, v, infeasible=flags)
    assert 0 < flags.sum() == protocol.infeasible
    for key in ("u", "u_nominal", "lyapunov_rate", "control_norm2"):
        want, have = getattr(ref, key), getattr(got, key)
        scale = max(1.0, float(np.abs(want[np.isfinite(want)]).max()))  # NaN: coincident
        np.testing.assert_allclose(have, want, rtol=0, atol=1e-10 * scale, err_msg=key)


def test_series_then_metrics_equals_compute_metrics():
    sc = load_scenario("paper-b", overrides={"time.t_final": 6.0})
    r = fs.simulate(sc, backend="numpy")
    series = series_numpy(sc, ClosedLoop(sc).protocol, r.t, r.x, r.v, False)
    sampled = metrics_from_series(sc, r.t, series, r.status, r.event)
    assert compute_metrics(sc, r.t, r.x, r.v, r.u, r.lyapunov, r.status, r.event) == sampled
    # The run's minima are over continuous time (formsim.integrate.extrema); over the
    # samples they can only be larger. Everything else is the same.
    exact = ("min_agent_distance", "min_obstacle_clearance", "claims")
    assert {k: v for k, v in sampled.items() if k not in exact} == {
        k: v for k, v in r.metrics.items() if k not in exact
    }
    assert r.metrics["min_agent_distance"] <= sampled["min_agent_distance"]
    for got, want in zip(
        r.metrics["min_obstacle_clearance"], sampled["min_obstacle_clearance"], strict=True
    ):
        assert got <= want


@pytest.mark.parametrize("name", ["paper-b", "paper-b-tracking"])
def test_compiled_packaging_gives_the_numpy_metrics(name):
    sc = load_scenario(name, overrides={"time.t_final": 8.0})
    a, b = fs.simulate(sc, backend="numba"), fs.simulate(sc, backend="numpy")
    assert a.metrics.keys() == b.metrics.keys()
    for key in ("formation_error", "control_effort", "lyapunov_final", "max_control"):
        assert a.metrics[key] == pytest.approx(b.metrics[key], rel=1e-7, abs=1e-9), key
    assert {c: v["holds"] for c, v in a.metrics["claims"].items()} == {
        c: v["holds"] for c, v in b.metrics["claims"].items()
    }


@pytest.mark.parametrize(
    "scenario",
    [
        lambda: load_scenario("paper-b-tracking", overrides={"time.t_final": 6.0}),
        lambda: scenario_from_dict(free_team("linear-consensus")),
    ],
    ids=["paper-reference", "linear-consensus"],
)
def test_lyapunov_rate_is_the_derivative_of_v(scenario):
    # dV/dt from the terms against the central difference of V on a fine grid.
    sc = scenario()
    sc = sc.with_time(dt=0.001, t_final=min(sc.time.t_final, 6.0), rtol=1e-11, atol=1e-11)
    r = fs.simulate(sc, backend="numpy")
    series = series_numpy(sc, ClosedLoop(sc).protocol, r.t, r.x, r.v, False)
    fd = np.gradient(series.lyapunov, r.t)
    scale = np.abs(series.lyapunov_rate).max()
    assert scale > 0
    np.testing.assert_allclose(series.lyapunov_rate[1:-1], fd[1:-1], rtol=0, atol=1e-3 * scale)


def test_extrema_override_the_sample_minima():
    sc = load_scenario("paper-b", overrides={"time.t_final": 4.0})
    r = fs.simulate(sc)
    series = series_compiled(sc, r.t, r.x, r.v)
    dmin = r.metrics["min_agent_distance"]
    clear = r.metrics["min_obstacle_clearance"]
    m_obs = len(clear)
    lower = Extrema(
        agent_distance=dmin - 0.01,
        agent_time=1.0,
        agent_pair=(0, 1),
        clearance=tuple(c - 0.02 for c in clear),
        clearance_time=(1.0,) * m_obs,
        clearance_agent=(0,) * m_obs,
        t_end=float(r.t[-1]),
        capped=0,
    )
    m = metrics_from_series(sc, r.t, series, r.status, r.event, extrema=lower)
    assert m["min_agent_distance"] == pytest.approx(dmin - 0.01)
    assert m["min_obstacle_clearance"] == pytest.approx([c - 0.02 for c in clear])
    assert m["formation_error"] == r.metrics["formation_error"]


def test_batch_final_is_bit_identical_to_looped_simulate():
    sc = load_scenario("paper-a", overrides={"time.t_final": 5.0, "time.method": "rk4"})
    rng = np.random.default_rng(np.random.SeedSequence(13))
    b = 6
    x0 = sc.positions + rng.normal(scale=0.5, size=(b, sc.n, sc.dim))
    v0 = sc.velocities + rng.normal(scale=0.1, size=(b, sc.n, sc.dim))
    batch = fs.simulate_batch(sc, x0, v0, block=4)
    assert (batch.status == "ok").all()  # every run through the compiled final path
    for k in range(b):
        r = fs.simulate(sc.with_state(x0[k], v0[k]))
        end = r.event if r.event is not None else None
        np.testing.assert_array_equal(batch.x_final[k], end.x if end else r.x[-1])
        np.testing.assert_array_equal(batch.v_final[k], end.v if end else r.v[-1])
        assert (batch.status[k], batch.messages[k]) == (r.status, r.message)
        for key, value in r.metrics.items():
            if key == "claims":
                for c, claim in value.items():
                    assert batch.metrics["claims"][c]["holds"][k] == claim["holds"]
                    want = np.nan if claim["value"] is None else claim["value"]
                    np.testing.assert_array_equal(batch.metrics["claims"][c]["value"][k], want)
            else:
                want = np.array(np.nan if value is None else value, dtype=float)
                np.testing.assert_array_equal(batch.metrics[key][k], want, err_msg=key)
