"""``[network]`` and the ``[actuator]`` noise keys (docs/equations.md §11): reading,
validation by key, round trip, overrides. Parsing only: no run reads the network here."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from formsim.errors import ScenarioError
from formsim.model.network import GilbertElliott, Network, network_active
from formsim.scenario import load_scenario, scenario_from_dict
from formsim.studies.sweep.plan import plan_sweep
from helpers import paper_dict


def formsim(*args):
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args], capture_output=True, text=True, timeout=120
    )


def paper(network=None, actuator=None, **time):
    """paper-b (4 agents, dopri5, dt = 0.01 s) with ``[network]``, ``[actuator]``, ``[time]``."""
    d = paper_dict("paper-b")
    if network is not None:
        d["network"] = network
    if actuator is not None:
        d["actuator"] = actuator
    d["time"].update(time)
    return d


def refused(data) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert "\n" not in str(info.value)
    return info.value


def named(err: ScenarioError, field: str, rest: str) -> bool:
    """Whether the message is ``field: ...`` or ``field (value) ...`` and matches ``rest``."""
    text = str(err)
    assert err.field == field, text
    assert re.match(re.escape(field) + r"(: | \()", text), text
    assert re.search(rest, text), text
    return True


def round_trip(sc):
    back = scenario_from_dict(tomllib.loads(sc.to_toml()))
    assert back.to_dict() == sc.to_dict()
    return back


def swarm(**over):
    """swarm-100k cut to 1,200 agents and 5 obstacles: still stored sparsely."""
    return load_scenario("swarm-100k", {"agents.count": 1200, "obstacles[0].count": 5, **over})


# -- defaults and reading -------------------------------------------------------------


def test_defaults_are_the_ideal_network():
    sc = scenario_from_dict(paper())
    net = sc.network
    assert isinstance(net, Network) and not net.active and not network_active(sc)
    assert (net.delay, net.period, net.loss, net.seed) == (0.0, None, 0.0, 0)
    assert (sc.actuator.noise, sc.actuator.period) == (0.0, None)
    assert "network" not in sc.to_dict() and "[network]" not in sc.to_toml()
    assert "actuator" not in sc.to_dict()


def test_explicit_defaults_are_not_written():
    zeros = {"delay": 0, "loss": 0, "noise_position": 0.0, "noise_velocity": 0, "seed": 0}
    sc = scenario_from_dict(paper(zeros, {"noise": 0.0}))
    assert "network" not in sc.to_dict() and "actuator" not in sc.to_dict()
    assert not network_active(sc)


def test_scalar_delay_is_a_float_and_active():
    sc = scenario_from_dict(paper({"delay": 1}))
    assert type(sc.network.delay) is float and sc.network.delay == 1.0
    assert sc.network.active and network_active(sc)
    assert sc.to_dict()["network"] == {"delay": 1.0}


def test_delay_matrix_is_read_only_float_with_its_diagonal_zeroed():
    tau = [[9.0, 0.1, 0.2, 0.3], [0.1, 0, 0.2, 0.3], [0.1, 0.2, 0, 0.3], [1, 2, 3, 5]]
    net = scenario_from_dict(paper({"delay": tau})).network
    assert isinstance(net.delay, np.ndarray) and net.delay.dtype == float
    assert net.delay.shape == (4, 4) and not net.delay.flags.writeable
    assert np.array_equal(np.diag(net.delay), np.zeros(4))
    expect = np.array(tau, dtype=float)
    np.fill_diagonal(expect, 0.0)
    assert np.array_equal(net.delay, expect) and np.array_equal(net.delays(4), expect)


def test_period_alone_is_active():
    sc = scenario_from_dict(paper({"period": 0.05}))
    assert sc.network.period == 0.05 and network_active(sc)


def test_loss_table_is_a_gilbert_elliott_channel():
    net = scenario_from_dict(
        paper({"period": 0.1, "loss": {"p_fail": 0.1, "p_recover": 0.4}})
    ).network
    assert net.loss == GilbertElliott(0.1, 0.4) and net.loss_rate == pytest.approx(0.2)
    for edge in ({"p_fail": 0, "p_recover": 1}, {"p_fail": 1, "p_recover": 1e-9}):
        loss = scenario_from_dict(paper({"period": 0.1, "loss": edge})).network.loss
        assert loss == GilbertElliott(float(edge["p_fail"]), float(edge["p_recover"]))


def test_actuator_noise_and_period_are_read():
    sc = scenario_from_dict(paper(actuator={"noise": 0.3, "period": 0.2}))
    assert sc.actuator == type(sc.actuator)(None, "norm", 0.3, 0.2)
    assert network_active(sc) and not sc.network.active
    both = scenario_from_dict(paper(actuator={"u_max": 2.0, "noise": 0.3, "period": 0.2}))
    assert (both.actuator.u_max, both.actuator.saturation) == (2.0, "norm")


def test_actuator_period_without_noise_is_allowed_and_inert():
    sc = scenario_from_dict(paper(actuator={"period": 0.2}))
    assert sc.actuator.period == 0.2 and sc.actuator.u_max is None and not network_active(sc)


def test_saturation_still_needs_u_max():
    err = refused(paper(actuator={"saturation": "component"}))
    assert err.field == "actuator.u_max" and "missing required key" in str(err)


def test_seed_bounds():
    assert scenario_from_dict(paper({"seed": 2**63 - 1})).network.seed == 2**63 - 1
    err = refused(paper({"seed": 2**63}))
    assert err.field == "network.seed" and "below 2**63" in str(err)
    assert refused(paper({"seed": -1})).field == "network.seed"
    err = refused(paper({"seed": 1.5}))
    assert err.field == "network.seed" and "expected an integer" in str(err)


# -- one-line errors, by key ----------------------------------------------------------


@pytest.mark.parametrize(
    "network, field, rest",
    [
        ({"delay": -0.1}, "network.delay", r"\(-0.1\) must be non-negative"),
        ({"delay": float("inf")}, "network.delay", "must be finite"),
        ({"delay": "1s"}, "network.delay", "expected a number \\(s\\) or a matrix of shape 4 x 4"),
        ({"delay": True}, "network.delay", "expected a number"),
        ({"delay": [0.1, 0.2]}, "network.delay", "must be a number or a matrix of shape 4 x 4"),
        ({"delay": [[0.0, 0.1], [0.1, 0.0]]}, "network.delay", r".*got shape 2 x 2"),
        (
            {"delay": [[0, 1, 1, 1], [1, 0, -2, 1], [1, 1, 0, 1], [1, 1, 1, 0]]},
            "network.delay",
            r"entry \[1\]\[2\] is -2; every delay must be >= 0 s",
        ),
        ({"period": 0}, "network.period", "must be positive"),
        ({"period": -1}, "network.period", "must be positive"),
        ({"period": float("nan")}, "network.period", "must be finite"),
        ({"period": 0.1, "loss": 1.0}, "network.loss", r"\(1\) must lie in \[0, 1\)"),
        ({"period": 0.1, "loss": -0.1}, "network.loss", r"\(-0.1\) must lie in \[0, 1\)"),
        ({"period": 0.1, "loss": "high"}, "network.loss", "expected a probability in"),
        ({"period": 0.1, "loss": [0.1]}, "network.loss", "or a table"),
        (
            {"period": 0.1, "loss": {"p_fial": 0.1, "p_recover": 0.5}},
            "network.loss.p_fial",
            "unknown key; did you mean 'p_fail'",
        ),
        (
            {"period": 0.1, "loss": {"p_fail": 1.5, "p_recover": 0.5}},
            "network.loss.p_fail",
            r"\(1.5\) must lie in \[0, 1\]",
        ),
        (
            {"period": 0.1, "loss": {"p_fail": 0.1, "p_recover": 0}},
            "network.loss.p_recover",
            r"\(0\) must lie in \(0, 1\]",
        ),
        (
            {"period": 0.1, "loss": {"p_fail": 0.1}},
            "network.loss.p_recover",
            "missing required key",
        ),
        ({"noise_position": -1}, "network.noise_position", "must be non-negative"),
        ({"noise_velocity": float("inf")}, "network.noise_velocity", "must be finite"),
        ({"dealy": 0.1}, "network.dealy", "unknown key; did you mean 'delay'"),
    ],
)
def test_bad_values_are_refused_by_key(network, field, rest):
    err = refused(paper(network))
    assert err.field == field
    assert named(err, field, rest)


def test_network_must_be_a_table():
    err = refused({**paper(), "network": 0.1})
    assert err.field == "network" and "must be a table" in str(err)


@pytest.mark.parametrize(
    "actuator, field, rest",
    [
        ({"noise": -0.1}, "actuator.noise", "must be non-negative"),
        ({"noise": 0.1, "period": 0}, "actuator.period", "must be positive"),
        ({"noise": 0.1, "period": "1"}, "actuator.period", "expected a number"),
        ({"nosie": 0.1}, "actuator.nosie", "unknown key; did you mean 'noise'"),
    ],
)
def test_bad_actuator_values_are_refused_by_key(actuator, field, rest):
    err = refused(paper(actuator=actuator))
    assert named(err, field, rest)


# -- which key needs which ------------------------------------------------------------


@pytest.mark.parametrize(
    "network, field, shown",
    [
        ({"loss": 0.1}, "network.loss", "(0.1)"),
        ({"loss": {"p_fail": 0.1, "p_recover": 0.5}}, "network.loss", "(a two-state channel)"),
        ({"loss": {"p_fail": 0, "p_recover": 0.5}}, "network.loss", "(a two-state channel)"),
        ({"noise_position": 0.01}, "network.noise_position", "(0.01)"),
        ({"noise_velocity": 0.02, "delay": 0.1}, "network.noise_velocity", "(0.02)"),
    ],
)
def test_packet_features_need_the_period(network, field, shown):
    err = refused(paper(network))
    assert err.field == field
    assert str(err).startswith(f"{field} {shown} needs network.period: ")
    assert str(err).endswith(f"set network.period = T_s (s) or {field} = 0")


def test_actuator_noise_needs_its_period():
    err = refused(paper(actuator={"noise": 0.2}))
    assert err.field == "actuator.noise"
    assert str(err).startswith("actuator.noise (0.2) needs actuator.period: ")
    assert str(err).endswith("set actuator.period (s) or actuator.noise = 0")
    err = refused(paper({"period": 0.1}, {"noise": 0.2}))  # the network's period is not it
    assert err.field == "actuator.noise"


def test_zero_values_need_nothing():
    sc = scenario_from_dict(paper({"loss": 0, "noise_position": 0, "noise_velocity": 0.0}))
    assert not network_active(sc)
    with_period = {"period": 0.1, "loss": 0.1, "noise_position": 0.01, "noise_velocity": 0.02}
    net = scenario_from_dict(paper(with_period)).network
    assert (net.loss, net.noise_position, net.noise_velocity) == (0.1, 0.01, 0.02)


# -- rk4 and the smallest delay -------------------------------------------------------

RK4_MESSAGE = (
    "time.dt (0.01) must be at most the smallest positive network.delay, {} s, for rk4; "
    "lower time.dt or use dopri5"
)


def test_rk4_step_longer_than_the_delay_is_refused():
    err = refused(paper({"delay": 0.005}, method="rk4"))
    assert err.field == "time.dt" and str(err) == RK4_MESSAGE.format("0.005")
    assert scenario_from_dict(paper({"delay": 0.01}, method="rk4")).network.delay == 0.01
    assert scenario_from_dict(paper({"delay": 0.005})).time.method == "dopri5"
    assert scenario_from_dict(paper({"delay": 0.005}, method="rk4", dt=0.005))


def test_rk4_check_reads_the_matrix_off_the_diagonal():
    tau = np.full((4, 4), 0.05)
    tau[2, 1] = 0.002
    tau[1, 3] = 0.0  # a link without delay does not limit the step
    np.fill_diagonal(tau, 1e-6)  # not read
    err = refused(paper({"delay": tau.tolist()}, method="rk4"))
    assert str(err) == RK4_MESSAGE.format("0.002")
    tau[2, 1] = 0.05
    assert scenario_from_dict(paper({"delay": tau.tolist()}, method="rk4"))


def test_with_time_checks_the_step_against_the_delay():
    sc = scenario_from_dict(paper({"delay": 0.005}))
    with pytest.raises(ScenarioError) as info:
        sc.with_time(method="rk4")
    assert str(info.value) == RK4_MESSAGE.format("0.005")
    assert sc.with_time(method="rk4", dt=0.005).network.delay == 0.005


# -- sparse scenarios -----------------------------------------------------------------


@pytest.mark.parametrize(
    "over, field",
    [
        ({"network.delay": 0.01}, "network.delay"),
        ({"network.period": 0.1}, "network.period"),
        ({"network.period": 0.1, "network.noise_position": 0.1}, "network.period"),
        ({"actuator.noise": 0.1, "actuator.period": 0.1}, "actuator.noise"),
    ],
)
def test_sparse_scenarios_refuse_the_network(over, field):
    with pytest.raises(ScenarioError) as info:
        swarm(**over)
    err = info.value
    assert err.field == field and "\n" not in str(err)
    assert "the sparse engine does not model the network yet" in str(err)
    assert f"remove {field}" in str(err)


def test_sparse_scenarios_take_a_seed_and_an_inert_period():
    sc = swarm(**{"network.seed": 5, "actuator.period": 0.1})
    assert sc.sparse and sc.network.seed == 5 and not network_active(sc)
    assert round_trip(sc).network.seed == 5


# -- round trip and copies ------------------------------------------------------------

FULL = {
    "delay": [[0, 0.1, 0.2, 0.3], [0.1, 0, 0.2, 0.3], [0.1, 0.2, 0, 0.3], [0.1, 0.2, 0.3, 0]],
    "period": 0.05,
    "loss": {"p_fail": 0.1, "p_recover": 0.5},
    "noise_position": 0.01,
    "noise_velocity": 0.02,
    "seed": 7,
}


@pytest.mark.parametrize(
    "network, actuator",
    [
        ({"delay": 0.1}, None),
        ({"period": 0.1, "loss": 0.25, "seed": 3}, {"noise": 0.2, "period": 0.1}),
        (FULL, {"u_max": 2.0, "saturation": "component", "noise": 0.2, "period": 0.1}),
        ({"seed": 11}, {"period": 0.3}),
    ],
)
def test_load_to_toml_load_is_the_same_scenario(network, actuator):
    sc = scenario_from_dict(paper(network, actuator))
    back = round_trip(sc)
    assert back.actuator == sc.actuator
    a, b = sc.network, back.network
    assert (a.period, a.loss, a.noise_position, a.noise_velocity, a.seed) == (
        b.period,
        b.loss,
        b.noise_position,
        b.noise_velocity,
        b.seed,
    )
    assert np.array_equal(a.delay, b.delay) and type(a.delay) is type(b.delay)
    # only the keys that differ from their defaults are written
    assert set(sc.to_dict()["network"]) == {k for k, v in network.items() if v != 0}


def test_copies_keep_the_network():
    sc = scenario_from_dict(paper(FULL, {"noise": 0.2, "period": 0.1}))
    copies = [
        sc.replace(time=sc.time),
        sc.replace(positions=sc.positions + 0.5),
        sc.with_state(sc.positions + 0.5, sc.velocities),
        sc.with_time(rtol=1e-9),
        sc.replace_protocol("linear-consensus"),
    ]
    for c in copies:
        assert c.network.seed == 7 and c.network.loss == GilbertElliott(0.1, 0.5)
        assert np.array_equal(c.network.delay, sc.network.delay)
        assert c.actuator == sc.actuator


def test_check_parts_type_checks_the_network():
    sc = scenario_from_dict(paper())
    with pytest.raises(ScenarioError, match=r"^network: expected a Network, got dict"):
        dataclasses.replace(sc, network={"delay": 0.1})
    with pytest.raises(ScenarioError, match=r"^network.delay: has shape \(2, 2\)"):
        dataclasses.replace(sc, network=Network(delay=np.zeros((2, 2))))
    assert dataclasses.replace(sc, network=Network(delay=0.2)).network.active


# -- overrides: --set, load_scenario, sweep grids ---------------------------------------


def test_overrides_create_the_absent_section():
    assert "network" not in paper_dict("paper-b-tracking")
    sc = load_scenario("paper-b-tracking", {"network.delay": 0.1})
    assert sc.network.delay == 0.1
    sc = load_scenario(
        "paper-b",
        {"network.loss": {"p_fail": 0.2, "p_recover": 0.3}, "network.period": 0.1},
    )
    assert sc.network.loss == GilbertElliott(0.2, 0.3)
    with pytest.raises(ScenarioError, match="did you mean 'delay'"):
        load_scenario("paper-b", {"network.dely": 0.1})


def test_cli_set_parses_the_network():
    res = formsim("validate", "paper-b-tracking", "--set", "network.delay=0.1")
    assert res.returncode == 0 and "ok" in res.stdout, res.stderr
    res = formsim(
        "validate",
        "paper-b",
        "--set",
        "network.loss={ p_fail = 0.1, p_recover = 0.5 }",
        "--set",
        "network.period=0.1",
        "--set",
        "actuator.noise=0.2",
        "--set",
        "actuator.period=0.05",
    )
    assert res.returncode == 0, res.stderr


def test_cli_set_refusal_is_one_line_naming_the_missing_key():
    res = formsim("validate", "paper-b", "--set", "network.loss=0.1")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr
    assert "network.loss (0.1) needs network.period" in lines[0]


def test_sweep_grid_builds_each_network():
    plan = plan_sweep("paper-b", ["network.delay=0,0.1"])
    assert [s.network.delay for s in plan.scenarios] == [0.0, 0.1]
    assert [network_active(s) for s in plan.scenarios] == [False, True]
    plan = plan_sweep(
        "paper-b", ["network.loss=0,0.1", "network.seed=1,2"], sets={"network.period": 0.1}
    )
    got = [(s.network.loss, s.network.seed) for s in plan.scenarios]
    assert got == [(0.0, 1), (0.0, 2), (0.1, 1), (0.1, 2)]


def test_cli_sweep_grid_refuses_a_loss_without_period():
    res = formsim("sweep", "paper-b", "--grid", "network.loss=0,0.1", "--workers", "0")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--grid network.loss=0,0.1" in lines[0]
    assert "network.loss (0.1) needs network.period" in lines[0]


def test_numpy_values_from_python_are_read():
    sc = load_scenario("paper-b", {"network.delay": np.array(0.2), "network.seed": np.int64(4)})
    assert type(sc.network.delay) is float and sc.network.delay == 0.2 and sc.network.seed == 4
    tau = load_scenario("paper-b", {"network.delay": np.full((4, 4), 0.2)}).network.delay
    assert np.array_equal(tau, np.where(np.eye(4, dtype=bool), 0.0, 0.2))
