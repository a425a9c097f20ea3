"""Gradient-based tuning (``formsim tune --method gradient``, issue 18): the same study and
outputs as TPE, Adam's steps in the unit coordinates of the search space, the surrogate
of each objective and statistic, the halving rule, and one-line refusals."""

from __future__ import annotations

import builtins
import csv
import math

import numpy as np
import pytest

import formsim as fs
from formsim.studies.tune import evaluate, make_problem, parse_param, tune
from formsim.studies.tune import gradient as G
from formsim.studies.tune.objective import parse_statistic
from helpers import cli

pytest.importorskip("jax", reason="needs the optional extra: pip install 'formsim[jax]'")
pytest.importorskip("optax", reason="needs the optional extra: pip install 'formsim[jax]'")

A = "protocol.a=log:0.1:30"
BETA = "protocol.beta=log:0.1:100"
#: paper-b on rk4 (the JAX engine's integrator) over 5 s: about 0.05 s a gradient.
SETS = {"time.method": "rk4", "time.t_final": 5}  # as --set parses it
SET_ARGS = ["--set", "time.method=rk4", "--set", "time.t_final=5"]


def unit(spec: str, value: float) -> float:
    """The unit coordinate of ``value`` in the range of ``--param spec``."""
    p = parse_param(spec)
    if p.log:
        return (math.log(value) - math.log(p.low)) / (math.log(p.high) - math.log(p.low))
    return (value - p.low) / (p.high - p.low)


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    with open(path, newline="") as f:
        head = f.readline().strip().split(",")
    return head, rows


def test_a_gradient_tune_writes_what_an_optuna_tune_writes(tmp_path, capsys):
    out = tmp_path / "g"
    argv = ["tune", "paper-b", "--param", A, "--param", BETA, *SET_ARGS, "--method", "gradient"]
    code, stdout, err = cli([*argv, "--trials", "6", "--restarts", "2", "--out", out], capsys)
    assert code == 0, err
    assert "6 value_and_grad runs in this call" in stdout
    ref = tmp_path / "o"
    code, _, err = cli(
        [
            "tune",
            "paper-b",
            "--param",
            A,
            "--param",
            BETA,
            *SET_ARGS,
            "--trials",
            "2",
            "--out",
            ref,
        ],
        capsys,
    )
    assert code == 0, err
    files = {p.name for p in out.iterdir()}
    assert files == {p.name for p in ref.iterdir()}
    assert {"best.toml", "trials.csv", "summary.md", "history.png", "slice.png"} <= files
    head, rows = read_csv(out / "trials.csv")
    assert head == read_csv(ref / "trials.csv")[0]
    assert [int(r["number"]) for r in rows] == list(range(6))
    assert {r["state"] for r in rows} == {"COMPLETE"}

    res = tune("paper-b", [A, BETA], sets=SETS, method="gradient", trials=0, out=out)
    recs = res.records
    for r, row in zip(recs, rows, strict=True):
        assert r.params == {k: float(row[k]) for k in ("protocol.a", "protocol.beta")}
    attrs = [res.study.trials[r.number].user_attrs for r in recs]
    assert [(a["method"], a["restart"], a["step"]) for a in attrs] == [
        ("gradient", r, k) for r in range(2) for k in range(3)
    ]
    assert all(a["surrogate_runs"] == 1 and "surrogate_error" not in a for a in attrs)
    # Each trial's value is the tuner's own score of its values (numba, the real
    # objective), and the descent lowered the surrogate in each restart.
    prob = make_problem("paper-b", [A, BETA], sets=SETS)
    assert recs[4].value == evaluate(prob, recs[4].params).value
    for r in range(2):
        s = [a["surrogate"] for a in attrs if a["restart"] == r]
        assert s[-1] < s[0], s
    assert fs.load_scenario(out / "best.toml").protocol.a == res.best.params["protocol.a"]

    # Adam's first step is -lr * sign(gradient) in unit coordinates (log space here):
    # this pins the chain rule d/dz = p (log hi - log lo) d/dp.
    sc = prob.scenario_for(recs[0].params)
    _, g = fs.value_and_grad(sc, "time_weighted_error", ("protocol.a", "protocol.beta"))
    for spec, key in ((A, "protocol.a"), (BETA, "protocol.beta")):
        z0, z1 = unit(spec, recs[0].params[key]), unit(spec, recs[1].params[key])
        assert z1 - z0 == pytest.approx(-G.DEFAULT_LR * np.sign(g[key]), rel=1e-6), key

    # A second call continues the study from fresh starts.
    res2 = tune("paper-b", [A, BETA], sets=SETS, method="gradient", trials=2, restarts=1, out=out)
    assert (res2.n_before, res2.n_after, res2.surrogate_runs) == (6, 8, 2)
    starts = {tuple(r.params.values()) for r, a in zip(recs, attrs, strict=True) if a["step"] == 0}
    assert tuple(res2.records[6].params.values()) not in starts
    # The method is not part of the problem: TPE continues the same study.
    res3 = tune("paper-b", [A, BETA], sets=SETS, trials=1, out=out, plots=False)
    assert (res3.n_before, res3.n_after, res3.method) == (8, 9, "optuna")
    assert "method" not in res3.study.trials[8].user_attrs


def test_the_surrogate_is_the_statistic_of_the_weighted_surrogates(tmp_path):
    """Two metrics and two initial states: four value_and_grad runs a trial, and the
    surrogate is the worst state's weighted sum of the stand-ins."""
    objective = "convergence_time=1,control_effort=0.001"
    kw = dict(objective=objective, samples=2, seed=3, statistic="max", sets=SETS)
    res = tune("paper-b", [A], **kw, method="gradient", trials=2, restarts=1, out=tmp_path)
    assert res.surrogate_runs == 8  # two trials
    t = res.study.trials[0]
    assert t.user_attrs["surrogate_runs"] == 4
    prob = make_problem("paper-b", [A], **kw)
    sc = prob.scenario_for(t.params)
    from formsim.studies.tune.objective import _initial_states

    x0, v0 = _initial_states(prob, sc)
    per = []
    for s in range(2):
        run = sc.with_state(x0[s], v0[s])
        twe, _ = fs.value_and_grad(run, "time_weighted_error", ("protocol.a",))
        effort, _ = fs.value_and_grad(run, "control_effort", ("protocol.a",))
        per.append(twe + 0.001 * effort)
    assert t.user_attrs["surrogate"] == pytest.approx(max(per), rel=1e-12)
    assert t.value == evaluate(prob, t.params).value


@pytest.mark.parametrize("stat", ["mean", "max", "median", "quantile:0.3"])
def test_the_statistic_of_the_surrogates_and_its_gradient(stat):
    rng = np.random.default_rng(0)
    values, grads = rng.normal(size=5), rng.normal(size=(5, 2))
    st = parse_statistic(stat)
    v, g = G._combine(st, values, grads)
    assert v == pytest.approx(st(values), rel=1e-12)
    # The gradient of the statistic of v + eps * d is the combination of the rows.
    d = rng.normal(size=2)
    eps = 1e-7
    fd = (st(values + eps * grads @ d) - st(values - eps * grads @ d)) / (2 * eps)
    assert fd == pytest.approx(g @ d, rel=1e-6)


def test_a_refused_gradient_halves_the_step_and_a_refused_start_redraws(tmp_path, monkeypatch):
    """Where value_and_grad refuses an iterate, the trial is recorded by its evaluation and
    the next iterate lies halfway back to the last one with a gradient."""
    real = G._surrogate
    calls = []

    def refuse_some(problem, values):
        calls.append(values)
        if len(calls) in (1, 3):  # the first start, and the second step from the new one
            return None, None, 1, "scenario: the run meets an obstacle at t = 1 s"
        return real(problem, values)

    monkeypatch.setattr(G, "_surrogate", refuse_some)
    res = tune(
        "paper-b", [A, BETA], sets=SETS, method="gradient", trials=4, restarts=1, out=tmp_path
    )
    at = [res.study.trials[i] for i in range(4)]
    assert [t.user_attrs["surrogate"] is None for t in at] == [True, False, True, False]
    assert "meets an obstacle" in at[2].user_attrs["surrogate_error"]
    assert all(t.state.name == "COMPLETE" for t in at)  # scored by their evaluation
    z = [
        np.array([unit(A, t.params["protocol.a"]), unit(BETA, t.params["protocol.beta"])])
        for t in at
    ]
    assert not np.allclose(z[1], z[0])  # a fresh draw, not a step from the refused start
    np.testing.assert_allclose(z[3], 0.5 * (z[1] + z[2]), rtol=1e-9)


def bad_cases():
    base = ["tune", "paper-b", "--param", A, *SET_ARGS, "--method", "gradient"]
    return [
        (base + ["--workers", "2"], "--workers (2): --method gradient runs in one process"),
        (base + ["--sampler", "random"], "--sampler: picks an Optuna sampler"),
        (base + ["--trials", "3", "--restarts", "4"], "--trials (3) is fewer than --restarts"),
        (base + ["--restarts", "0"], "--restarts (0) must be >= 1"),
        (base + ["--lr", "0"], "--lr (0.0) must be a finite number > 0"),
        (
            base + ["--param", "protocol.kernel=log-inverse-square,log-inverse"],
            "--method gradient searches float ranges",
        ),
        (base + ["--param", "obstacles[0].radius=0.5:1"], "differentiates protocol.a"),
        (
            base + ["--set", "actuator.u_max=5"],
            "--method gradient: the JAX engine cannot run this scenario: actuator.u_max",
        ),
        (["tune", "paper-b", "--param", A, *SET_ARGS, "--lr", "0.1"], "--lr: applies to"),
        (["tune", "paper-b", "--param", A, *SET_ARGS, "--restarts", "2"], "--restarts: applies"),
    ]


@pytest.mark.parametrize(("argv", "needle"), bad_cases())
def test_bad_gradient_options_exit_2_with_one_line(argv, needle, tmp_path, capsys):
    code, _, err = cli([*argv, "--out", tmp_path / "t"], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert needle in lines[0], lines[0]
    assert not (tmp_path / "t").exists()  # bad input writes nothing


def test_without_jax_the_gradient_method_names_the_extra(monkeypatch, tmp_path, capsys):
    real = builtins.__import__

    def no_jax(name, *args, **kwargs):
        if name in ("jax", "optax") or name.startswith(("jax.", "optax.")):
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_jax)
    code, _, err = cli(
        ["tune", "paper-b", "--param", A, *SET_ARGS, "--method", "gradient", "--out", tmp_path],
        capsys,
    )
    assert code == 2
    assert err.strip() == (
        "error: --method gradient: needs the optional extra (jax, optax): "
        "pip install 'formsim[jax]'"
    )
