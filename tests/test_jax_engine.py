"""The JAX engine (formsim.backends.jax_engine and jax_solve, issue 18): its runs
against the numpy and numba backends (rk4 and dopri5, events too), its gradients against
central differences of the numba backend, its batches against single runs."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

import formsim as fs
from formsim.errors import FormsimError
from helpers import extra

jax = extra("jax")
J = pytest.importorskip("formsim.backends.jax_engine")


def rk4(name, t_final):
    return fs.load_scenario(name, {"time.t_final": t_final, "time.method": "rk4"})


def short(name, t_final, **over):
    return fs.load_scenario(name, {"time.t_final": t_final, **over})


def assert_same_run(a, b, tol=1e-9):
    assert a.status == b.status and a.message == b.message
    assert a.stats["nsteps"] == b.stats["nsteps"] and a.stats["nrejected"] == b.stats["nrejected"]
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=tol)
    np.testing.assert_allclose(a.v, b.v, rtol=0, atol=tol)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=tol * max(1, np.abs(b.u).max()))


@pytest.mark.parametrize(
    ("name", "t_final", "method"),
    [
        ("paper-a", 10.0, "dopri5"),
        ("paper-b", 10.0, "dopri5"),
        ("octahedron-3d", 5.0, "dopri5"),
        ("paper-b-tracking", 20.0, "rk4"),
    ],
)
def test_the_jax_run_equals_the_numpy_and_numba_runs(name, t_final, method):
    """Every accepted and rejected step alike (the step counts are equal), the samples to
    1e-9 (measured: 1e-13 m), the metrics to 1e-9 relative, the continuous-time minima
    included."""
    sc = short(name, t_final, **{"time.method": method})
    a = fs.simulate(sc, backend="jax")
    assert a.stats["backend"] == "jax" and a.status == "ok"
    for backend in ("numpy", "numba"):
        b = fs.simulate(sc, backend=backend)
        assert_same_run(a, b)
        for key in (
            "formation_error",
            "velocity_disagreement",
            "control_effort",
            "lyapunov_final",
            "min_agent_distance",
        ):
            assert a.metrics[key] == pytest.approx(b.metrics[key], rel=1e-9, abs=1e-12), key
        np.testing.assert_allclose(
            a.metrics["min_obstacle_clearance"], b.metrics["min_obstacle_clearance"], rtol=1e-9
        )


#: paper-b-tracking without the obstacle term, from a moving start: agent 3 runs into
#: obstacles[0] at t = 13.315 s.
CRASH = {
    "protocol.gamma": 0.0,
    "agents.velocities": [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]],
}


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_a_collision_ends_the_jax_run_at_the_same_event(method):
    sc = fs.load_scenario("paper-b-tracking", {**CRASH, "time.method": method})
    a = fs.simulate(sc, backend="jax")
    for backend in ("numpy", "numba"):
        b = fs.simulate(sc, backend=backend)
        assert a.status == "collision" and a.event.kind == b.event.kind == "obstacle"
        assert a.event.agents == b.event.agents and a.event.obstacle == b.event.obstacle
        assert a.event.t == pytest.approx(b.event.t, rel=0, abs=1e-9)
        assert_same_run(a, b)
    assert 13.3 < a.event.t < 13.4


def test_agents_that_meet_end_the_run_with_their_pair():
    """Linear consensus has no pair barrier: two agents of paper-a come within 0.6 m of
    each other (0.568 m at the closest, measured without the event)."""
    sc = short(
        "paper-a", 10.0, **{"protocol.name": "linear-consensus", "events.collision_distance": 0.6}
    )
    a = fs.simulate(sc, backend="jax")
    b = fs.simulate(sc, backend="numba")
    assert a.status == b.status == "collision" and a.event.kind == "agents"
    assert a.event.agents == b.event.agents
    assert a.event.t == pytest.approx(b.event.t, abs=1e-9)
    assert_same_run(a, b)


@pytest.mark.parametrize("name", ["paper-b", "octahedron-3d"])
@pytest.mark.parametrize("law", ["linear-consensus", "olfati-saber"])
def test_the_rival_laws_run_on_the_jax_engine_as_on_numba(law, name):
    """Step for step. (On paper-b-tracking the numpy and numba backends themselves part
    by a step or two and 7e-8 m with Olfati-Saber: its reference schedule's kinks put
    error estimates at 1 within rounding; the jax run parts from numba alike.)"""
    sc = short(name, 10.0, **{"protocol.name": law})
    assert_same_run(fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba"))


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


def test_a_dopri5_gradient_matches_central_differences_of_the_numba_backend():
    """The gradient on the run's accepted steps (held fixed) against differences of
    adaptive runs, each with its own steps: 1e-9 relative measured on paper-b (10 s)."""
    sc = short("paper-b", 10.0)
    value, g = J.value_and_grad(sc, "formation_error", ("protocol.a", "protocol.beta"))
    assert value == pytest.approx(fs.simulate(sc, backend="numba").metrics["formation_error"])
    for key in ("protocol.a", "protocol.beta"):
        base = getattr(sc.protocol, key.split(".")[1])
        fd = central(sc, "formation_error", key, 1e-4 * base)
        assert g[key] == pytest.approx(fd, rel=1e-6), key


def test_a_rival_gain_has_its_gradient():
    sc = rk4("paper-b", 5.0).with_overrides({"protocol.name": "linear-consensus"})
    key = "protocol.linear-consensus.k_v"
    _, g = J.value_and_grad(sc, "control_effort", key)
    vals = []
    for sgn in (1, -1):
        s2 = sc.with_overrides({key: 2.0 + sgn * 1e-5})
        vals.append(fs.simulate(s2, backend="numba").metrics["control_effort"])
    assert g[key] == pytest.approx((vals[0] - vals[1]) / 2e-5, rel=1e-5)
    with pytest.raises(FormsimError, match="^wrt: unknown key 'protocol.a'; use protocol.linear"):
        J.value_and_grad(sc, "control_effort", "protocol.a")


def test_no_gradient_through_a_collision():
    sc = fs.load_scenario("paper-b-tracking", CRASH)
    with pytest.raises(FormsimError, match="^scenario: the run meets an obstacle at t = 13.31"):
        J.value_and_grad(sc, "formation_error", "protocol.a")


@pytest.mark.parametrize(
    ("over", "field"),
    [
        ({"time.method": "scipy:RK45"}, "time.method"),
        ({"protocol.name": "paper+cbf"}, "protocol.name"),
        ({"actuator.u_max": 5.0}, "actuator.u_max"),
        ({"obstacles[0].velocity": [0.1, 0.0]}, "world"),
    ],
)
def test_what_it_does_not_run_is_refused_in_one_line(over, field):
    sc = fs.load_scenario("paper-b", {"time.t_final": 1.0, **over})
    with pytest.raises(FormsimError, match=f"^{field}: ") as exc:
        J.prepare(sc)
    assert "\n" not in str(exc.value)
    with pytest.raises(FormsimError, match=f"^{field}: "):
        fs.simulate(sc, backend="jax")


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


def test_the_front_door_value_and_grad_is_the_engines():
    sc = rk4("paper-b", 2.0)
    assert fs.value_and_grad(sc, "control_effort", ["protocol.a"]) == J.value_and_grad(
        sc, "control_effort", ["protocol.a"]
    )


@pytest.mark.parametrize(("method", "vmap"), [("rk4", True), ("dopri5", True), ("dopri5", False)])
def test_a_jax_batch_equals_single_numba_runs(method, vmap, monkeypatch):
    """``simulate_batch(backend="jax")``: in vmapped chunks (forced for dopri5 here, as on
    a GPU) or run by run (dopri5 on the CPU), each run equal to its numba run."""
    sc = short("paper-b", 3.0, **{"time.method": method})
    monkeypatch.setattr(J, "lockstep", lambda run: vmap)
    rng = np.random.default_rng(np.random.SeedSequence(11))
    x0 = sc.positions + rng.normal(scale=0.1, size=(5, *sc.positions.shape))
    v0 = np.repeat(sc.velocities[None], 5, axis=0)
    v0[4] += 2.0  # a faster run: its steps differ from the others'
    a = fs.simulate_batch(sc, x0, v0, backend="jax", block=2, store="trajectory")
    b = fs.simulate_batch(sc, x0, v0, backend="numba", store="trajectory")
    assert list(a.status) == list(b.status)
    for k, value in a.metrics.items():
        if np.asarray(value).dtype.kind == "f":
            np.testing.assert_allclose(value, b.metrics[k], rtol=1e-9, atol=1e-12, err_msg=k)
        else:
            assert list(value) == list(b.metrics[k]), k
    for ra, rb in zip(a.trajectories, b.trajectories, strict=True):
        assert_same_run(ra, rb)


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


def test_the_template_gradient_is_the_chain_rule_of_the_distances():
    """``formation.template`` (the points formsim realises the shape with) against the
    gradient in ``formation.distances``: ``∂m/∂p_i = Σ_j (∂m/∂h_ij + ∂m/∂h_ji) (p_i −
    p_j) / h_ij``."""
    sc = rk4("paper-b", 5.0)
    value, g = J.value_and_grad(sc, "time_weighted_error", "formation.template")
    value_h, grads_h = J.value_and_grad(sc, "time_weighted_error", "formation.distances")
    assert value_h == pytest.approx(value, rel=1e-12)  # the points' distances, to rounding
    gh = grads_h["formation.distances"]
    p = sc.formation.points
    h = np.linalg.norm(p[:, None] - p[None], axis=-1)
    np.fill_diagonal(h, 1.0)
    sym = gh + gh.T
    np.fill_diagonal(sym, 0.0)
    want = ((sym / h)[:, :, None] * (p[:, None] - p[None])).sum(axis=1)
    np.testing.assert_allclose(g["formation.template"], want, rtol=1e-9, atol=1e-12)
    assert np.abs(want).max() > 0
    with pytest.raises(FormsimError, match="^wrt: formation.distances and formation.template"):
        J.value_and_grad(sc, "time_weighted_error", ("formation.distances", "formation.template"))
