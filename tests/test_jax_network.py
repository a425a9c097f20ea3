"""The network of docs/equations.md §11.1-11.4 on the JAX engine (formsim.backends.
jax_network, issue 18): delays, sampled links, loss, noise and the actuator's
disturbance, run for run against the numba engine (the only other that models them),
the events and the history's failure too, in batches, and through gradients."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import formsim as fs
from formsim.errors import FormsimError
from formsim.model.network import GilbertElliott, Network
from helpers import extra

jax = extra("jax")
J = pytest.importorskip("formsim.backends.jax_engine")


def with_network(name, t_final, method, **net):
    sc = fs.load_scenario(name, {"time.t_final": t_final, "time.method": method})
    return dataclasses.replace(sc, network=Network(**net))


def per_link(n):
    """Per-link delays: 0.2 s on most links, none on 0 <- 1, 0.5 s on 2 <- 3."""
    tau = np.full((n, n), 0.2)
    tau[0, 1] = 0.0
    tau[2, 3] = 0.5
    return tau


def assert_same_run(a, b, tol=1e-9):
    """Status, message, every step (accepted and rejected), the samples, the applied
    inputs, the metrics and the network's report."""
    assert a.stats["backend"] == "jax" and b.stats["backend"] == "numba"
    assert a.status == b.status and a.message == b.message
    assert a.stats["nsteps"] == b.stats["nsteps"] and a.stats["nrejected"] == b.stats["nrejected"]
    assert a.stats["nfev"] == b.stats["nfev"]
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=tol)
    np.testing.assert_allclose(a.v, b.v, rtol=0, atol=tol)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=tol * max(1, np.abs(b.u).max()))
    for key, value in b.metrics.items():
        if isinstance(value, float):
            assert a.metrics[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    np.testing.assert_allclose(
        a.metrics["min_obstacle_clearance"], b.metrics["min_obstacle_clearance"], rtol=1e-9
    )
    assert_close(a.network, b.network)


def assert_close(a, b, where="network"):
    """Nested reports equal, their floats to 1e-9 (an event time differs by rounding)."""
    if isinstance(b, dict):
        assert isinstance(a, dict) and a.keys() == b.keys(), where
        for key in b:
            assert_close(a[key], b[key], f"{where}.{key}")
    elif isinstance(b, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{where}[{k}]")
    elif isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), where
    else:
        assert a == b, where


CASES = {
    "sampled, delayed, lossy, noisy (rk4)": (
        "paper-b",
        10.0,
        "rk4",
        dict(period=0.1, delay=0.05, loss=0.2, noise_position=0.01, noise_velocity=0.01, seed=3),
    ),
    "per-link delays (dopri5)": ("paper-b", 10.0, "dopri5", dict(delay=per_link(4))),
    "sampled per-link, two-state loss (dopri5)": (
        "paper-b",
        10.0,
        "dopri5",
        dict(period=0.1, delay=per_link(4), loss=GilbertElliott(0.1, 0.5), seed=9),
    ),
    "octahedron-3d sampled (dopri5)": ("octahedron-3d", 10.0, "dopri5", dict(period=0.05)),
    "octahedron-3d delayed (rk4)": ("octahedron-3d", 10.0, "rk4", dict(delay=0.1)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_network_run_equals_the_numba_run(case):
    """Measured: equal step counts and 1e-13 m. (octahedron-3d is cut at 10 s: with a
    delay its formation is unstable, and beyond 20 s any rounding grows to metres, as
    between two numba runs that differ in the last bit.)"""
    name, t_final, method, net = CASES[case]
    sc = with_network(name, t_final, method, **net)
    assert_same_run(fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba"))


def test_the_actuators_disturbance_alone_runs_as_on_numba():
    sc = fs.load_scenario("paper-b", {"time.t_final": 10.0})
    act = dataclasses.replace(sc.actuator, noise=0.05, period=0.2)
    sc = dataclasses.replace(sc, actuator=act, network=Network(seed=4))
    assert_same_run(fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba"))


@pytest.mark.parametrize(
    ("law", "net"),
    [("olfati-saber", dict(period=0.1, loss=0.1, seed=1)), ("linear-consensus", dict(delay=0.3))],
)
def test_the_rivals_on_a_network_run_as_on_numba(law, net):
    sc = with_network("paper-b", 10.0, "rk4", **net).replace_protocol(law)
    assert_same_run(fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba"))


#: paper-b-tracking without the obstacle term, from a moving start (as in
#: test_jax_engine.py), on sampled links: agent 3 meets obstacles[0] at t = 14.68 s.
CRASH = {
    "protocol.gamma": 0.0,
    "agents.velocities": [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]],
    "network.period": 0.1,
}


def test_a_collision_on_sampled_links_ends_at_the_same_event():
    sc = fs.load_scenario("paper-b-tracking", CRASH)
    a, b = fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba")
    assert a.status == "collision" and a.event.agents == b.event.agents
    assert a.event.t == pytest.approx(b.event.t, abs=1e-9)
    assert_same_run(a, b)


def test_a_run_that_outgrows_the_delay_history_fails_as_on_numba():
    """A 42 s delay at dt = 0.01 needs 4,200 steps of history, more than the 4,096 the
    ring holds: both engines stop at t = 40.96 s with the same message."""
    sc = fs.load_scenario(
        "paper-b-tracking", {"time.method": "rk4", "time.t_final": 45.0, "network.delay": 42.0}
    )
    a, b = fs.simulate(sc, backend="jax"), fs.simulate(sc, backend="numba")
    assert a.status == "diverged" and "delay history (4096 steps) ran out" in a.message
    assert_same_run(a, b)


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_a_network_batch_with_its_own_seeds_equals_numba(method):
    """rk4 goes as one vmap (the held packets and the draws in its carry and inputs),
    dopri5 run by run; each run's draws come from its own seed."""
    sc = fs.load_scenario(
        "paper-b",
        {
            "time.t_final": 3.0,
            "time.method": method,
            "network.period": 0.05,
            "network.loss": 0.5,
        },
    )
    x0 = np.repeat(sc.positions[None], 3, axis=0)
    v0 = np.repeat(sc.velocities[None], 3, axis=0)
    kw = dict(network_seeds=[5, 6, 5], store="trajectory")
    a = fs.simulate_batch(sc, x0, v0, backend="jax", block=2, **kw)
    b = fs.simulate_batch(sc, x0, v0, backend="numba", **kw)
    assert not np.array_equal(a.x_final[0], a.x_final[1])
    np.testing.assert_array_equal(a.x_final[0], a.x_final[2])
    for ra, rb in zip(a.trajectories, b.trajectories, strict=True):
        assert_same_run(ra, rb)


def central(sc, metric, key, eps):
    base = float(getattr(sc.protocol, key.split(".")[1]))
    hi = fs.simulate(sc.with_overrides({key: base + eps}), backend="numba").metrics[metric]
    lo = fs.simulate(sc.with_overrides({key: base - eps}), backend="numba").metrics[metric]
    return (hi - lo) / (2 * eps)


@pytest.mark.parametrize(
    ("net", "metric"),
    [
        ({"network.period": 0.1, "network.loss": 0.2, "network.seed": 3}, "formation_error"),
        ({"network.delay": 0.2}, "formation_error"),
        ({"network.delay": 0.2}, "velocity_disagreement"),
    ],
)
def test_gradients_through_a_network_match_central_differences(net, metric):
    """The replay rebuilds the held packets and the delay history along the steps
    (measured: 1e-9 relative for the formation error, 3e-7 for the velocity
    disagreement, whose differences are the noisier)."""
    sc = fs.load_scenario("paper-b", {"time.t_final": 10.0, "time.method": "rk4", **net})
    value, grads = J.value_and_grad(sc, metric, ("protocol.a", "protocol.beta"))
    assert value == pytest.approx(fs.simulate(sc, backend="numba").metrics[metric], rel=1e-12)
    for key, eps in (("protocol.a", 2.5e-5), ("protocol.beta", 1.5e-4)):
        assert grads[key] == pytest.approx(central(sc, metric, key, eps), rel=1e-5), key


def test_the_control_effort_of_a_network_run_has_no_gradient_here():
    sc = fs.load_scenario("paper-b", {"time.t_final": 1.0, "network.period": 0.1})
    with pytest.raises(FormsimError, match="^metric: control_effort of a run with \\[network\\]"):
        J.value_and_grad(sc, "control_effort", "protocol.a")
