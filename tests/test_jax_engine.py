"""The JAX engine (formsim.backends.jax_engine, issue 18, in progress): its trajectories
against the numpy and numba backends, its gradients against central differences."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

import formsim as fs
from formsim.errors import FormsimError

jax = pytest.importorskip("jax", reason="needs the optional extra: pip install 'formsim[jax]'")
J = pytest.importorskip("formsim.backends.jax_engine")


def rk4(name, t_final):
    return fs.load_scenario(name, {"time.t_final": t_final, "time.method": "rk4"})


@pytest.mark.parametrize(
    ("name", "t_final"),
    [("paper-a", 5.0), ("paper-b", 5.0), ("octahedron-3d", 5.0), ("paper-b-tracking", 20.0)],
)
def test_the_jax_run_equals_the_numpy_and_numba_runs(name, t_final):
    sc = rk4(name, t_final)
    t, xs, vs, us = J.run_rk4(J.prepare(sc))
    for backend in ("numpy", "numba"):
        r = fs.simulate(sc, backend=backend)
        assert r.status == "ok"
        np.testing.assert_array_equal(np.asarray(t), r.t)
        np.testing.assert_allclose(np.asarray(xs), r.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(vs), r.v, rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            np.asarray(us), r.u, rtol=0, atol=1e-9 * max(1, np.abs(r.u).max())
        )


def central(sc, metric, key, eps):
    base = float(sc.with_overrides({}).protocol.__getattribute__(key.split(".")[1]))
    hi = fs.simulate(sc.with_overrides({key: base + eps}), backend="numba").metrics[metric]
    lo = fs.simulate(sc.with_overrides({key: base - eps}), backend="numba").metrics[metric]
    return (hi - lo) / (2 * eps)


@pytest.mark.parametrize("metric", ["formation_error", "control_effort", "velocity_disagreement"])
def test_gradients_match_central_differences_of_the_numba_backend(metric):
    sc = rk4("paper-b", 10.0)
    value, grads = J.value_and_grad(sc, metric, ("protocol.a", "protocol.beta"))
    assert value == pytest.approx(fs.simulate(sc, backend="numba").metrics[metric], rel=1e-12)
    for key, eps in (("protocol.a", 2.5e-5), ("protocol.beta", 1.5e-4)):
        fd = central(sc, metric, key, eps)
        assert grads[key] == pytest.approx(fd, rel=1e-5), key


def test_the_gradient_with_respect_to_a_start_matches_central_differences():
    sc = rk4("paper-a", 5.0)
    _, g = J.value_and_grad(sc, "formation_error", "agents.positions")
    eps = 1e-6
    for i, k in ((0, 0), (2, 1)):
        vals = []
        for s in (1, -1):
            x0 = sc.positions.copy()
            x0[i, k] += s * eps
            vals.append(
                fs.simulate(sc.with_state(x0, sc.velocities), backend="numba").metrics[
                    "formation_error"
                ]
            )
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert g["agents.positions"][i, k] == pytest.approx(fd, rel=1e-5)


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"time.method": "dopri5"}, "time.method"),
        ({"protocol.name": "linear-consensus"}, "protocol.name"),
        ({"protocol.name": "paper+cbf"}, "protocol.name"),
    ],
)
def test_what_it_does_not_run_is_refused_in_one_line(over, field):
    sc = fs.load_scenario("paper-b", {"time.t_final": 1.0, "time.method": "rk4", **over})
    with pytest.raises(FormsimError, match=f"^{field}: ") as exc:
        J.prepare(sc)
    assert "\n" not in str(exc.value)


def test_unknown_keys_and_metrics_are_refused():
    sc = rk4("paper-b", 1.0)
    with pytest.raises(FormsimError, match="^wrt: unknown key 'protocol.z'"):
        J.value_and_grad(sc, "formation_error", "protocol.z")
    with pytest.raises(FormsimError, match="^wrt: obstacles\\[9\\].center: the scenario has 3"):
        J.value_and_grad(sc, "formation_error", "obstacles[9].center")
    with pytest.raises(FormsimError, match="^metric: unknown metric 'nope'"):
        J.value_and_grad(sc, "nope", "protocol.a")


def test_without_jax_the_error_names_the_extra(monkeypatch):
    real = builtins.__import__

    def no_jax(name, *args, **kwargs):
        if name == "jax" or name.startswith("jax."):
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_jax)
    with pytest.raises(
        FormsimError,
        match=r"^backend: 'jax' needs the optional extra: pip install 'formsim\[jax\]'$",
    ):
        J.require_jax()


@pytest.mark.parametrize("name", ["paper-a", "paper-b", "octahedron-3d"])
def test_simulate_with_the_jax_backend_gives_the_numba_result(name):
    sc = rk4(name, 5.0)
    a = fs.simulate(sc, backend="jax")
    b = fs.simulate(sc, backend="numba")
    assert a.stats["backend"] == "jax" and a.status == b.status == "ok"
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    for key in ("formation_error", "velocity_disagreement", "control_effort", "lyapunov_final"):
        assert a.metrics[key] == pytest.approx(b.metrics[key], rel=1e-9, abs=1e-12), key


def test_samples_that_meet_an_obstacle_are_refused_not_carried_past_the_event():
    """The guard of runs the engine cannot stop at their event (it does not locate
    events yet): a trajectory through obstacle 0 of paper-b is refused."""
    sc = rk4("paper-b", 1.0)
    run = J.prepare(sc)
    xs = np.repeat(sc.positions[None], run.t.size, axis=0)
    J.check_no_collision(run, sc, xs)  # the start is clear
    xs[-1, 2] = sc.obstacles[0].center
    with pytest.raises(FormsimError, match="^scenario: the run meets an obstacle at t = 1 s"):
        J.check_no_collision(run, sc, xs)


def test_the_front_door_value_and_grad_is_the_engines():
    sc = rk4("paper-b", 2.0)
    assert fs.value_and_grad(sc, "control_effort", ["protocol.a"]) == J.value_and_grad(
        sc, "control_effort", ["protocol.a"]
    )


def test_a_vmapped_batch_equals_single_numba_runs():
    sc = rk4("paper-b", 3.0)
    rng = np.random.default_rng(np.random.SeedSequence(11))
    x0 = sc.positions + rng.normal(scale=0.1, size=(3, *sc.positions.shape))
    v0 = np.repeat(sc.velocities[None], 3, axis=0)
    xs, vs, us = J.run_batch(J.prepare(sc), x0, v0)
    assert xs.shape == (3, 301, 4, 2)
    for b in range(3):
        r = fs.simulate(sc.with_state(x0[b], v0[b]), backend="numba")
        np.testing.assert_allclose(np.asarray(xs[b]), r.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(us[b]), r.u, rtol=0, atol=1e-9)


@pytest.mark.parametrize("metric", ["time_weighted_error", "soft_min_clearance"])
def test_the_surrogates_equal_their_numpy_twins_and_central_differences(metric):
    """On paper-b-tracking (its agents enter the detection zones within 20 s)."""
    sc = rk4("paper-b-tracking", 20.0)
    value, g = J.value_and_grad(sc, metric, ("protocol.a", "protocol.gamma"))
    r = fs.simulate(sc, backend="numba")
    assert value == pytest.approx(J.surrogate_numpy(metric, sc, r.t, r.x), rel=1e-9)
    for key, eps in (("protocol.a", 1e-4), ("protocol.gamma", 4e-5)):
        base = getattr(sc.protocol, key.split(".")[1])
        vals = []
        for sgn in (1, -1):
            s2 = sc.with_overrides({key: base + sgn * eps})
            r2 = fs.simulate(s2, backend="numba")
            vals.append(J.surrogate_numpy(metric, s2, r2.t, r2.x))
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert g[key] == pytest.approx(fd, rel=1e-5), key


def test_soft_min_clearance_needs_an_obstacle():
    with pytest.raises(FormsimError, match="^metric: soft_min_clearance needs an obstacle"):
        J.value_and_grad(rk4("paper-a", 1.0), "soft_min_clearance", "protocol.a")


def test_the_sensitivity_command_prints_and_writes_elasticities(tmp_path, capsys):
    from helpers import cli

    out = tmp_path / "sens"
    code, text, err = cli(
        [
            "sensitivity",
            "paper-b",
            "--set",
            "time.method=rk4",
            "--set",
            "time.t_final=5",
            "--metric",
            "formation_error",
            "--out",
            out,
        ],
        capsys,
    )
    assert code == 0, err
    assert "formation_error" in text and "protocol.gamma" in text
    rows = (out / "sensitivity.csv").read_text("utf-8").splitlines()
    assert len(rows) == 2 and rows[0].startswith("metric,value,d/d protocol.a")
    sc = rk4("paper-b", 5.0)
    value, g = J.value_and_grad(sc, "formation_error", "protocol.a")
    elasticity = float(rows[1].split(",")[5])
    assert elasticity == pytest.approx(g["protocol.a"] * sc.protocol.a / value, rel=1e-12)
    assert (out / "sensitivity.png").stat().st_size > 0
