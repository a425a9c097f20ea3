"""The network of docs/equations.md §11 in the compiled engine: the law with known states
against its numpy twin, the ideal run reproduced bit for bit, the backend reported."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import formsim
from formsim.backends import dense
from formsim.backends.network import net_state
from formsim.errors import FormsimError
from formsim.model.network import Network, known_control, network_plan
from formsim.protocols.build import build_protocol


def with_network(sc, **kw):
    """``sc`` with ``[network]`` set to ``kw``."""
    return dataclasses.replace(sc, network=Network(**kw))


def _state(sc):
    n, d = sc.n, sc.dim
    y = np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])
    return y, n, d


PROTOCOLS = [
    ("paper-b", "paper"),
    ("paper-b", "linear-consensus"),
    ("paper-b", "olfati-saber"),
    ("paper-b", "paper+cbf"),
    ("saturated-crossing", "paper"),
    ("octahedron-3d", "paper"),
    ("octahedron-3d", "linear-consensus"),
]


@pytest.mark.parametrize(("name", "protocol"), PROTOCOLS)
def test_known_state_law_matches_numpy_twin(name, protocol):
    """Each agent's input on its own view (held packets with errors), compiled, equals
    ``known_control`` of the numpy protocol to 1e-10."""
    sc = formsim.load_scenario(name)
    if protocol != "paper":
        sc = sc.replace_protocol(protocol)
    sc = with_network(sc, period=0.1)
    y, n, d = _state(sc)
    rng = np.random.default_rng(np.random.SeedSequence(11))
    x = sc.positions + rng.normal(0.0, 0.5, (n, d))
    v = sc.velocities + rng.normal(0.0, 0.3, (n, d))
    y = np.concatenate([x.ravel(), v.ravel()])
    q = net_state(network_plan(sc), 0.0, y, n, d, 1000, 1)
    xh = x[None, :, :] + rng.normal(0.0, 0.4, (n, n, d))
    vh = v[None, :, :] + rng.normal(0.0, 0.2, (n, n, d))
    q.held[:, :, :d] = xh
    q.held[:, :, d:] = vh
    p = dense.params_from_scenario(sc)
    got = dense.network_rhs(y, p, q, t=3.0)
    want = known_control(build_protocol(sc), x, v, xh, vh, 3.0)
    np.testing.assert_allclose(got[n * d :].reshape(n, d), want, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(got[: n * d], v.ravel())


def test_delayed_view_matches_numpy_twin():
    """Continuous links with per-link delays: agent j's state as agent i knows it is the
    delayed state of its link's lag (``q.dly``), else the current one (zero delay)."""
    sc = formsim.load_scenario("paper-b")
    n, d = sc.n, sc.dim
    tau = np.full((n, n), 0.2)
    tau[0, 1] = 0.0
    tau[2, 3] = 0.5
    sc = with_network(sc, delay=tau)
    rng = np.random.default_rng(np.random.SeedSequence(5))
    y, _, _ = _state(sc)
    y = y + rng.normal(0.0, 0.5, y.shape)
    plan = network_plan(sc)
    assert plan.mode == 1 and list(plan.lags) == [0.2, 0.5]
    q = net_state(plan, 0.0, y, n, d, 1000, 1)
    q.dly[:] = y[None, :] + rng.normal(0.0, 0.4, q.dly.shape)
    got = dense.network_rhs(y, dense.params_from_scenario(sc), q)
    x, v = y[: n * d].reshape(n, d), y[n * d :].reshape(n, d)
    xh = np.repeat(x[None], n, axis=0)
    vh = np.repeat(v[None], n, axis=0)
    for i in range(n):
        for j in range(n):
            lag = plan.lag_of[i, j]
            if i != j and lag >= 0:
                xh[i, j] = q.dly[lag, : n * d].reshape(n, d)[j]
                vh[i, j] = q.dly[lag, n * d :].reshape(n, d)[j]
    want = known_control(build_protocol(sc), x, v, xh, vh)
    np.testing.assert_allclose(got[n * d :].reshape(n, d), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", ["paper-b", "octahedron-3d"])
def test_features_off_equal_the_ideal_run_bit_for_bit(name):
    sc = formsim.load_scenario(name).with_time(t_final=5.0)
    ideal = formsim.simulate(sc)
    for net in (dict(delay=0.0), dict(delay=np.zeros((sc.n, sc.n))), dict(seed=9)):
        r = formsim.simulate(with_network(sc, **net))
        np.testing.assert_array_equal(r.x, ideal.x)
        np.testing.assert_array_equal(r.v, ideal.v)
        np.testing.assert_array_equal(r.u, ideal.u)
        assert r.metrics == ideal.metrics


def test_zero_loss_equals_no_loss_bit_for_bit():
    sc = formsim.load_scenario("paper-b").with_time(t_final=5.0)
    a = formsim.simulate(with_network(sc, period=0.05, noise_position=0.01))
    b = formsim.simulate(with_network(sc, period=0.05, noise_position=0.01, loss=0.0))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.u, b.u)


def test_same_seed_same_run_and_other_seed_other_run():
    sc = formsim.load_scenario("paper-b").with_time(t_final=5.0)
    kw = dict(period=0.05, loss=0.3, noise_velocity=0.02)
    a = formsim.simulate(with_network(sc, seed=1, **kw))
    b = formsim.simulate(with_network(sc, seed=1, **kw))
    c = formsim.simulate(with_network(sc, seed=2, **kw))
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize(
    "net", [dict(delay=0.2), dict(period=0.1), dict(period=0.1, delay=0.15, loss=0.2)]
)
def test_network_runs_are_compiled_and_say_so(net):
    sc = with_network(formsim.load_scenario("paper-b").with_time(t_final=3.0), **net)
    r = formsim.simulate(sc)
    assert r.stats["backend"] == "numba"
    assert r.status == "ok"
    with pytest.raises(FormsimError, match="compiled engine only"):
        formsim.simulate(sc, backend="numpy")


def test_applied_input_is_the_known_state_law_at_the_samples():
    """The stored ``u`` of a sampled-link run is each agent's law on the packets it held
    at that sample (replayed in numpy from the run's states at the broadcasts)."""
    from formsim.model.network import held_at

    sc = with_network(
        formsim.load_scenario("paper-b").with_time(t_final=2.0, dt=0.05),
        period=0.1,
        delay=0.05,
        noise_position=0.02,
        loss=0.3,
        seed=4,
    )
    r = formsim.simulate(sc)
    plan = network_plan(sc)
    n, d = sc.n, sc.dim
    # the broadcast instants are on the output grid: the run's state there is the packet
    k_of = {round(float(t), 9): k for k, t in enumerate(r.t)}
    sent = np.array(
        [
            np.concatenate(
                [r.x[k_of[round(float(t), 9)]].ravel(), r.v[k_of[round(float(t), 9)]].ravel()]
            )
            for t in plan.send
        ]
    )
    proto = build_protocol(sc)
    for k in (0, 7, 13, 22, 31, 40):
        held = held_at(plan, sent, sent[0], float(r.t[k]), n, d)
        want = known_control(proto, r.x[k], r.v[k], held[:, :, :d], held[:, :, d:], float(r.t[k]))
        np.testing.assert_allclose(r.u[k], want, rtol=1e-8, atol=1e-8)


def test_batch_with_a_network_equals_looped_simulate():
    sc = with_network(formsim.load_scenario("paper-b").with_time(t_final=3.0), delay=0.1)
    rng = np.random.default_rng(np.random.SeedSequence(3))
    x0 = sc.positions[None] + rng.normal(0, 0.3, (3, sc.n, sc.dim))
    v0 = np.repeat(sc.velocities[None], 3, axis=0)
    batch = formsim.simulate_batch(sc, x0, v0)
    for b in range(3):
        r = formsim.simulate(sc.with_state(x0[b], v0[b]))
        np.testing.assert_array_equal(batch.x_final[b], r.x[-1])


@pytest.mark.parametrize(
    ("over", "field", "words"),
    [
        ({"network.delay": 1e-9}, "network.delay", "more than 5,000,000"),
        ({"network.delay": 1e-4}, "network.delay", "needs at least"),
        ({"network.period": 1e-5, "time.t_final": 10.0}, "network.period", "time.max_steps"),
    ],
)
def test_a_network_no_run_could_finish_is_refused_in_one_line(over, field, words):
    sc = formsim.load_scenario("paper-b", {"time.max_steps": 100_000, **over})
    with pytest.raises(formsim.ScenarioError) as err:
        formsim.simulate(sc)
    assert err.value.field == field and words in str(err.value) and "\n" not in str(err.value)


def test_batch_network_seeds_give_each_run_its_own_draws():
    sc = formsim.load_scenario(
        "paper-b", {"time.t_final": 2.0, "network.period": 0.05, "network.loss": 0.5}
    )
    x0 = np.repeat(sc.positions[None], 3, axis=0)
    v0 = np.repeat(sc.velocities[None], 3, axis=0)
    same = formsim.simulate_batch(sc, x0, v0)
    assert np.array_equal(same.x_final[0], same.x_final[1])
    own = formsim.simulate_batch(sc, x0, v0, network_seeds=[5, 6, 5])
    assert not np.array_equal(own.x_final[0], own.x_final[1])
    assert np.array_equal(own.x_final[0], own.x_final[2])
    alone = formsim.simulate(
        dataclasses.replace(sc, network=dataclasses.replace(sc.network, seed=6))
    )
    np.testing.assert_array_equal(own.x_final[1], alone.x[-1])
    for bad in ([1, 2], [1.5, 2, 3], [-1, 0, 0]):
        with pytest.raises(FormsimError, match="network_seeds"):
            formsim.simulate_batch(sc, x0, v0, network_seeds=bad)


def test_sweep_samples_share_network_draws_across_grid_points():
    """Sample s draws the same losses and noise at every grid point (common random
    numbers) and other samples other ones (studies/sweep/table.py)."""
    from formsim.studies.sweep.table import _network_seeds

    sc = formsim.load_scenario("paper-b", {"network.period": 0.1, "network.loss": 0.2})
    a = _network_seeds(sc, {"seed": 3}, 0, 4)
    b = _network_seeds(sc, {"seed": 3}, 2, 4)
    assert a[2:] == b and len(set(a)) == 4
    assert _network_seeds(formsim.load_scenario("paper-b"), {"seed": 3}, 0, 4) is None
