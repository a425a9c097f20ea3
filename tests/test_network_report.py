"""What the network did (issue 14, item 4): metrics_network against brute force and hand
cases, Result.network, summary.json's network block, network.png, the CLI's line."""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from types import SimpleNamespace as NS

import numpy as np
import pytest

from formsim.cli.run import network_line, run_one
from formsim.metrics_network import SERIES_GRID, age_series, network_report
from formsim.model.network import GilbertElliott, Network, held_at, network_plan
from formsim.outputs import files
from formsim.outputs.network_figures import network_figure, save_network_figure
from formsim.results import Result
from formsim.scenario import load_scenario
from formsim.simulate import simulate

SIMULATE = importlib.import_module("formsim.simulate")

#: A per-link delay matrix of four agents (s): a zero link, a link longer than t_final.
TAU4 = np.array(
    [
        [0.0, 0.03, 0.0, 0.12],
        [0.05, 0.0, 0.03, 0.03],
        [0.2, 0.05, 0.0, 0.0],
        [0.03, 5.0, 0.12, 0.0],
    ]
)


@pytest.fixture(scope="module")
def small():
    """A small real scenario (paper-a: 4 agents in the plane) over 1 s."""
    return load_scenario("paper-a", {"time.t_final": 1.0})


def stand_in(sc, network=None, *, noise=0.0, period=None, t_final=None, n=None):
    """What network_plan reads of a scenario (n, dim, time, actuator, network)."""
    t = sc.time if t_final is None else NS(t_final=t_final)
    return NS(
        n=sc.n if n is None else n,
        dim=sc.dim,
        time=t,
        actuator=NS(noise=noise, period=period),
        network=network,
    )


def plan_of(sc, network=None, **kw):
    return network_plan(stand_in(sc, network, **kw))


# -- brute force: the held packet's send time, arrival by arrival --------------------


def held_sends(plan, times):
    """``s_ij(t)`` at sorted ``times``, by walking the arrivals in order (sampled links)."""
    n = plan.tau.shape[0]
    held = np.zeros((n, n))
    out = np.empty((len(times), n, n))
    e = 0
    for q, t in enumerate(times):
        while e < plan.arr_t.size and plan.arr_t[e] <= t:
            k, m = int(plan.arr_k[e]), int(plan.arr_m[e])
            for i in range(n):
                for j in range(n):
                    if i != j and plan.lag_of[i, j] == m and not plan.lost[i, j, k]:
                        held[i, j] = plan.send[k]
            e += 1
        out[q] = held
    return out


def brute_ages(plan, t_end, cells=20_000):
    """Ages at the midpoints of ``cells`` even cells of ``[0, t_end]``: (times, (Q, n, n))."""
    t = (np.arange(cells) + 0.5) * (t_end / cells)
    n = plan.tau.shape[0]
    if plan.mode == 2:
        age = t[:, None, None] - held_sends(plan, t)
    elif plan.mode == 1:
        age = np.minimum(t[:, None, None], plan.tau[None])
    else:
        age = np.zeros((t.size, n, n))
    age[:, np.eye(n, dtype=bool)] = 0.0
    return t, age


def check_against_brute(plan, t_end, n, d, cells=20_000):
    rep = network_report(plan, t_end, n, d)
    t, age = brute_ages(plan, t_end, cells)
    off = ~np.eye(n, dtype=bool)
    h = t_end / cells
    # the midpoint rule is exact on each linear piece; a cell holding a drop is off by at
    # most h x (the drop, <= the max age); a link has at most t_end / T_s + 1 drops; a
    # cell holding the kink of min(t, τ) is off by less than h²
    drops = (t_end / plan.period + 1) if plan.mode == 2 else 0
    tol = (2 * drops * h * max(rep["age"]["max"], 1e-12) + h * h) / t_end + 1e-12
    per = np.array(rep["age"]["mean_per_link"])
    np.testing.assert_allclose(per[off], age.mean(axis=0)[off], rtol=0, atol=tol)
    assert rep["age"]["mean"] == pytest.approx(age[:, off].mean(), abs=tol)
    # the sup is approached from the left of a drop, within a cell of the samples
    assert age[:, off].max() <= rep["age"]["max"] + 1e-12
    assert rep["age"]["max"] - age[:, off].max() <= 1.5 * h
    return rep


def test_held_sends_agree_with_held_at(small):
    """The brute force's send times are the module's readable twin's held values: with no
    noise, broadcasting the send time itself as the state makes held_at return it."""
    net = Network(delay=TAU4, period=0.1, loss=0.3, seed=5)
    plan = plan_of(small, net)
    n, d = small.n, small.dim
    sent = np.repeat(plan.send[:, None], 2 * n * d, axis=1)
    y0 = np.zeros(2 * n * d)
    times = np.sort(np.random.default_rng(np.random.SeedSequence(1)).uniform(0, 1, 40))
    times = np.concatenate([times, plan.arr_t[:10]])  # on arrivals too (right-continuous)
    times.sort()
    brute = held_sends(plan, times)
    for q, t in enumerate(times):
        h = held_at(plan, sent, y0, t, n, d)
        off = ~np.eye(n, dtype=bool)
        np.testing.assert_array_equal(h[..., 0][off], brute[q][off])


@pytest.mark.parametrize(
    "network",
    [
        Network(delay=TAU4, period=0.1, loss=0.3, seed=5),
        Network(delay=0.03, period=0.07, loss=GilbertElliott(0.2, 0.4), seed=2),
        Network(delay=0.0, period=0.1, seed=0),
    ],
    ids=["per-link-loss", "gilbert-elliott", "ideal-sampled"],
)
@pytest.mark.parametrize("t_end", [1.0, 0.6234])
def test_sampled_age_matches_dense_sampling(small, network, t_end):
    check_against_brute(plan_of(small, network), t_end, small.n, small.dim)


@pytest.mark.parametrize("t_end", [1.0, 0.11])
def test_continuous_age_matches_dense_sampling(small, t_end):
    plan = plan_of(small, Network(delay=TAU4))
    assert plan.mode == 1
    rep = check_against_brute(plan, t_end, small.n, small.dim)
    assert rep["packets"] is None and rep["period"] is None
    assert rep["mode"] == "continuous-delay"


# -- hand-computed cases ----------------------------------------------------------------


def test_sawtooth_without_delay(small):
    """T_s = 0.1, τ = 0, no loss: the age runs 0 -> 0.1 each period, mean T_s / 2."""
    plan = plan_of(small, Network(period=0.1), t_final=2.0)
    rep = network_report(plan, 2.0, small.n, small.dim)
    assert rep["mode"] == "sampled" and rep["period"] == 0.1 and rep["lags"] == [0.0]
    assert rep["age"]["mean"] == pytest.approx(0.05, abs=1e-12)
    assert rep["age"]["max"] == pytest.approx(0.1, abs=1e-12)
    assert rep["packets"]["lost_total"] == 0 and rep["packets"]["lost_fraction"] == 0.0
    # broadcasts 0, 0.1, ..., 2.0 arrive at once: 21 per link
    assert rep["packets"]["delivered_total"] == 21 * small.n * (small.n - 1)
    delivered = np.array(rep["packets"]["delivered"])
    assert (np.diag(delivered) == 0).all()


def test_sawtooth_with_delay(small):
    """τ = 0.03: age t until the first packet arrives at τ, then τ -> τ + T_s. Over
    T = τ + N T_s the mean is (τ²/2 + N (T_s τ + T_s²/2)) / T -> T_s / 2 + τ."""
    Ts, tau, N = 0.1, 0.03, 50
    T = tau + N * Ts
    plan = plan_of(small, Network(period=Ts, delay=tau), t_final=T)
    rep = network_report(plan, T, small.n, small.dim)
    want = (tau**2 / 2 + N * (Ts * tau + Ts**2 / 2)) / T
    assert rep["age"]["mean"] == pytest.approx(want, abs=1e-10)
    assert abs(rep["age"]["mean"] - (Ts / 2 + tau)) < 1e-3
    assert rep["age"]["max"] == pytest.approx(tau + Ts, abs=1e-10)


def test_loss_lengthens_the_age(small):
    """Bernoulli loss p: a held packet's age is on average τ + T_s / 2 + T_s p / (1 - p)."""
    Ts, p = 0.1, 0.4
    plan = plan_of(small, Network(period=Ts, loss=p, seed=11), t_final=400.0)
    rep = network_report(plan, 400.0, small.n, small.dim)
    assert rep["age"]["mean"] == pytest.approx(Ts / 2 + Ts * p / (1 - p), rel=0.05)
    packets = rep["packets"]
    arrivals = packets["delivered_total"] + packets["lost_total"]
    sd = math.sqrt(p * (1 - p) / arrivals)
    assert abs(packets["lost_fraction"] - p) < 5 * sd


def test_continuous_hand_cases(small):
    """min(t, τ): τ = 0.5 over 2 s has mean (τ²/2 + τ (2 - τ)) / 2; τ = 0 links age 0."""
    tau = np.full((4, 4), 0.5)
    tau[0, 1] = 0.0
    tau[2, 3] = 3.0  # longer than the run: age t, mean t_end / 2
    rep = network_report(plan_of(small, Network(delay=tau)), 2.0, 4, small.dim)
    per = np.array(rep["age"]["mean_per_link"])
    assert per[1, 0] == pytest.approx((0.125 + 0.75) / 2, abs=1e-14)
    assert per[0, 1] == 0.0 and per[2, 3] == pytest.approx(1.0, abs=1e-14)
    assert rep["age"]["max"] == 2.0
    assert (np.diag(per) == 0).all()


def test_counts_are_the_plans_flags(small):
    """Delivered + lost on a link = the arrivals of its lag by t_end; lost = its flags."""
    plan = plan_of(small, Network(delay=TAU4, period=0.1, loss=0.3, seed=9))
    t_end = 0.77
    rep = network_report(plan, t_end, small.n, small.dim)
    delivered, lost = np.array(rep["packets"]["delivered"]), np.array(rep["packets"]["lost"])
    for i in range(4):
        for j in range(4):
            if i == j:
                assert delivered[i, j] == lost[i, j] == 0
                continue
            ks = [
                int(k)
                for t, k, m in zip(plan.arr_t, plan.arr_k, plan.arr_m, strict=True)
                if t <= t_end and m == plan.lag_of[i, j]
            ]
            assert lost[i, j] == sum(bool(plan.lost[i, j, k]) for k in ks)
            assert delivered[i, j] + lost[i, j] == len(ks)
    assert delivered[3, 1] + lost[3, 1] == 0  # τ = 5 s: nothing arrived
    assert rep["packets"]["delivered_total"] == delivered.sum()


# -- noise ----------------------------------------------------------------------------------


def test_noise_rms_of_delivered_packets(small):
    sx, sv = 0.2, 0.05
    net = Network(delay=TAU4, period=0.1, loss=0.3, noise_position=sx, noise_velocity=sv, seed=4)
    plan = plan_of(small, net, noise=0.3, period=0.07)
    n, d, t_end = small.n, small.dim, 0.9
    rep = network_report(plan, t_end, n, d)
    pos, vel = [], []
    for t, k, m in zip(plan.arr_t, plan.arr_k, plan.arr_m, strict=True):
        if t > t_end:
            continue
        for i in range(n):
            for j in range(n):
                if i != j and plan.lag_of[i, j] == m and not plan.lost[i, j, k]:
                    pos += list(plan.noise[i, j, k, :d])
                    vel += list(plan.noise[i, j, k, d:])
    assert rep["noise"]["position"]["count"] == len(pos) == rep["packets"]["delivered_total"] * d
    assert rep["noise"]["position"]["rms"] == pytest.approx(np.sqrt(np.mean(np.square(pos))))
    assert rep["noise"]["velocity"]["rms"] == pytest.approx(np.sqrt(np.mean(np.square(vel))))
    # the actuator: periods [k 0.07, (k + 1) 0.07) begun before 0.9 s are k = 0..12
    act = rep["noise"]["actuator"]
    assert act["count"] == 13 * n * d and act["period"] == 0.07
    want = np.sqrt(np.mean(np.square(plan.act_noise[:13])))
    assert act["rms"] == pytest.approx(want, rel=1e-14)


def test_noise_rms_is_the_standard_deviation(small):
    """Many draws: the realised RMS is σ within a few standard errors."""
    net = Network(period=0.05, noise_position=0.2, noise_velocity=0.05, seed=8)
    plan = plan_of(small, net, noise=0.3, period=0.01, t_final=20.0)
    rep = network_report(plan, 20.0, small.n, small.dim)
    for key, sigma in (("position", 0.2), ("velocity", 0.05), ("actuator", 0.3)):
        c = rep["noise"][key]
        # RMS² of N normal draws: mean σ², standard deviation σ² sqrt(2 / N)
        assert abs(c["rms"] ** 2 / sigma**2 - 1) < 5 * math.sqrt(2 / c["count"]), key


def test_actuator_only(small):
    plan = plan_of(small, None, noise=0.1, period=0.25)
    assert plan.mode == 0
    rep = network_report(plan, 1.0, small.n, small.dim)
    assert rep["mode"] == "actuator-only" and rep["packets"] is None and rep["lags"] == []
    assert rep["age"]["mean"] == 0.0 and rep["age"]["max"] == 0.0
    assert rep["noise"]["position"] == {"rms": None, "count": 0}
    assert rep["noise"]["actuator"]["count"] == 4 * small.n * small.dim  # 0, .25, .5, .75


# -- undefined quantities are None, never inf or NaN -----------------------------------------


@pytest.mark.parametrize(
    "case",
    ["one-agent", "t_end-0", "nothing-arrived", "actuator-only", "continuous-0"],
)
def test_report_is_json_without_nan(small, case):
    n, t_end, kw = small.n, 1.0, {}
    net = Network(period=0.1, loss=0.2, noise_position=0.1, seed=1)
    if case == "one-agent":
        n = 1
    elif case == "t_end-0":
        t_end = 0.0
    elif case == "nothing-arrived":
        net = Network(period=0.1, delay=2.0, noise_position=0.1)
    elif case == "actuator-only":
        net, kw = None, {"noise": 0.1, "period": 0.3}
    elif case == "continuous-0":
        net, t_end = Network(delay=0.2), 0.0
    plan = plan_of(small, net, n=n, **kw)
    rep = network_report(plan, t_end, n, small.dim)
    json.dumps(rep, allow_nan=False)
    if case == "one-agent":
        assert rep["links"] == 0 and rep["age"]["mean"] is None and rep["age"]["max"] is None
        assert rep["packets"]["lost_fraction"] is None and rep["age_series"] is None
    elif case in ("t_end-0", "continuous-0"):
        assert rep["age"]["mean"] is None and rep["age"]["max"] == 0.0
        assert rep["age_series"]["t"] == [0.0]
    elif case == "nothing-arrived":
        assert rep["packets"]["delivered_total"] == rep["packets"]["lost_total"] == 0
        assert rep["packets"]["lost_fraction"] is None
        assert rep["noise"]["position"] == {"rms": None, "count": 0}
        assert rep["age"]["mean"] == pytest.approx(0.5) and rep["age"]["max"] == 1.0
    elif case == "actuator-only":
        assert rep["noise"]["velocity"]["rms"] is None


def test_report_checks_its_arguments(small):
    from formsim.errors import FormsimError

    plan = plan_of(small, Network(period=0.1))
    with pytest.raises(FormsimError, match="t_end"):
        network_report(plan, math.inf, small.n, small.dim)
    with pytest.raises(FormsimError, match="n: 3"):
        network_report(plan, 1.0, 3, small.dim)
    with pytest.raises(FormsimError, match="d: 3"):
        network_report(plan, 1.0, small.n, 3)


# -- the age series ------------------------------------------------------------------------


@pytest.mark.parametrize("network", [Network(delay=TAU4, period=0.1, loss=0.3, seed=5)])
def test_age_series_matches_brute_force(small, network):
    plan = plan_of(small, network)
    times = np.sort(np.random.default_rng(np.random.SeedSequence(2)).uniform(0, 1, 200))
    mean, top = age_series(plan, times)
    off = ~np.eye(small.n, dtype=bool)
    age = times[:, None, None] - held_sends(plan, times)
    np.testing.assert_allclose(mean, age[:, off].mean(axis=1), rtol=0, atol=1e-14)
    np.testing.assert_allclose(top, age[:, off].max(axis=1), rtol=0, atol=1e-14)
    # at an arrival the right limit counts it, the left limit does not
    at = plan.arr_t[5:8]
    right = age_series(plan, at)[0]
    left = age_series(plan, at, left=True)[0]
    want_left = age_series(plan, at - 1e-9)[0] + 1e-9
    np.testing.assert_allclose(left, want_left, atol=1e-12)
    assert (right <= left).all()


@pytest.mark.parametrize(
    "network",
    [
        Network(delay=TAU4, period=0.1, loss=0.3, seed=5),
        Network(delay=TAU4),
        Network(period=0.1, delay=0.03),
    ],
    ids=["sampled", "continuous", "sampled-uniform"],
)
def test_report_series_integrates_to_the_mean(small, network):
    """The series holds both limits at every drop: joining its points draws the curve, so
    its trapezoid integral is the report's exact mean age."""
    plan = plan_of(small, network)
    rep = network_report(plan, 0.95, small.n, small.dim)
    s = rep["age_series"]
    assert s["exact"] and s["t"][0] == 0.0 and s["t"][-1] == 0.95
    assert np.all(np.diff(s["t"]) >= 0)
    area = np.trapezoid(s["mean"], s["t"])
    assert area / 0.95 == pytest.approx(rep["age"]["mean"], abs=1e-12)
    assert max(s["max"]) == pytest.approx(rep["age"]["max"], abs=1e-12)


def test_report_series_grid_when_too_many_arrivals(small):
    plan = plan_of(small, Network(period=0.001), t_final=2.0)
    s = network_report(plan, 2.0, small.n, small.dim)["age_series"]
    assert not s["exact"] and len(s["t"]) == SERIES_GRID


# -- Result, summary.json, network.png, the CLI -----------------------------------------------


@pytest.fixture(scope="module")
def run(small):
    return simulate(small)


@pytest.fixture(scope="module")
def net_run(run, small):
    net = Network(delay=TAU4, period=0.1, loss=0.3, noise_position=0.05, seed=3)
    plan = plan_of(small, net, noise=0.1, period=0.05)
    rep = network_report(plan, run.metrics["t_final"], small.n, small.dim)
    return dataclasses.replace(run, network=rep)  # Result is frozen


def test_result_network_defaults_to_none(run):
    assert run.network is None
    bare = Result(run.scenario, run.t, run.x, run.v, run.u, run.u_terms, run.lyapunov, "ok", "", {})
    assert bare.network is None and bare.u_nominal is None


def test_summary_network_block(run, net_run):
    assert "network" not in files.summary_dict(run)
    summary = files.summary_dict(net_run)
    block = summary["network"]
    text = json.dumps(summary, allow_nan=False)  # raises on inf or NaN
    assert "age_series" not in block and block["per_link"] is True
    assert block["packets"] == net_run.network["packets"]
    assert block["age"] == net_run.network["age"]
    assert json.loads(text)["network"]["noise"] == net_run.network["noise"]


def test_summary_drops_per_link_lists_past_the_limit(small):
    n = files.NETWORK_LINKS_MAX + 1
    plan = plan_of(small, Network(period=0.5, loss=0.1), n=n)
    rep = network_report(plan, 1.0, n, small.dim, series=False)
    block = files.network_summary(rep, n)
    assert block["per_link"] is False and block["age"]["mean_per_link"] is None
    assert block["packets"]["delivered"] is None and block["packets"]["lost"] is None
    assert block["packets"]["delivered_total"] == rep["packets"]["delivered_total"]
    assert len(json.dumps(block)) < 2000


def test_write_run_writes_network_png(tmp_path, run, net_run):
    import matplotlib.image as mpimg

    written = files.write_run(net_run, tmp_path / "with", plots=True)
    png = tmp_path / "with" / "network.png"
    assert png in written
    img = mpimg.imread(png)
    assert img.shape[0] > 300 and img.shape[1] > 600
    assert json.loads((tmp_path / "with" / "summary.json").read_text())["network"]
    files.write_run(run, tmp_path / "without", plots=True)
    assert not (tmp_path / "without" / "network.png").exists()
    files.write_run(net_run, tmp_path / "noplots", plots=False)
    assert not (tmp_path / "noplots" / "network.png").exists()


@pytest.mark.parametrize("case", ["continuous", "histogram", "actuator-only", "one-agent", "event"])
def test_network_figure_kinds(tmp_path, small, run, case):
    """Each layout draws: continuous links (mean age per link), n > 30 (a histogram),
    no link model, one agent (no links), a run that ended on an event."""
    n, net, kw, status, event = small.n, None, {}, "ok", None
    if case == "continuous":
        net = Network(delay=TAU4)
    elif case == "histogram":
        n, net = 31, Network(period=0.2, loss=0.2)
    elif case == "actuator-only":
        kw = {"noise": 0.1, "period": 0.2}
    elif case == "one-agent":
        n, net = 1, Network(period=0.2)
    else:
        net = Network(period=0.1, loss=0.2)
        status, event = "collision", NS(t=0.5)
    rep = network_report(plan_of(small, net, n=n, **kw), 1.0, n, small.dim)
    result = NS(scenario=NS(n=n, name=f"case {case}"), status=status, event=event, network=rep)
    fig = network_figure(result)
    axes = fig.get_axes()
    if case == "histogram":
        assert sum(p.get_height() for p in axes[0].patches) == n * (n - 1)
    if case == "event":
        assert "collision" in fig._suptitle.get_text()
    path = save_network_figure(result, tmp_path)
    assert path.name == "network.png" and path.stat().st_size > 10_000


def test_network_line(net_run):
    line = network_line(net_run.network)
    p = net_run.network["packets"]
    assert line.startswith("sampled; ")
    assert f"{p['delivered_total']:,} delivered, {p['lost_total']:,} lost" in line
    assert f"max {net_run.network['age']['max']:.4g} s" in line
    # σ_v = 0: the realised velocity errors are 0 (counted), not absent
    assert "position" in line and "actuator" in line and "velocity 0 m/s" in line


def test_cli_run_prints_the_network(tmp_path, small, net_run, capsys, monkeypatch):
    """run_one prints the line and writes network.png when the result has a network (the
    engine that sets it comes separately: simulate is swapped for one that does)."""
    monkeypatch.setattr(SIMULATE, "simulate", lambda sc, progress=None: net_run)
    out = tmp_path / "out"
    run_one(small, out, plots=True, animate=False)
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if ln.strip().startswith("network")]
    assert len(lines) == 1 and network_line(net_run.network) in lines[0]
    assert (out / "network.png").exists()
