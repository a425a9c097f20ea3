"""Gain tuning: search-space parsing, scoring, Optuna studies in SQLite, resume, workers."""

from __future__ import annotations

import csv
import signal
import sqlite3
import subprocess
import sys
import time

import numpy as np
import pytest

from formsim import FormsimError, load_scenario, simulate
from formsim.scenario import builtin_text
from formsim.studies.sweep import initial_state, load_results, run_sweep
from formsim.studies.tune import (
    best_record,
    evaluate,
    failure_score,
    make_problem,
    open_storage,
    parse_objective,
    parse_param,
    parse_statistic,
    trial_records,
    tune,
)

A = "protocol.a=log:0.1:30"
BETA = "protocol.beta=log:0.1:100"


def formsim(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args], capture_output=True, text=True, timeout=300, **kw
    )


@pytest.fixture(scope="module")
def near(tmp_path_factory):
    """Example A's team, ring and square, started 0.2-0.3 m off the square at rest, over
    20 s: here good gains exist (a 0.5-13 with β below about 2a converge)."""
    text = builtin_text("paper-a")
    for old, new in (
        (
            "[[2.5, 1.7], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]]",
            "[[0.3, -0.2], [4.2, 0.3], [3.8, 4.3], [-0.2, 3.7]]",
        ),
        (
            "[[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]]",
            "[[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]",
        ),
        ("t_final = 30.0", "t_final = 20.0"),
        ("dt = 0.01", "dt = 0.05"),
        ("rtol = 1e-8", "rtol = 1e-6"),
        ("atol = 1e-8", "atol = 1e-6"),
        ('name = "paper-a"', 'name = "near-square"'),
    ):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path_factory.mktemp("near") / "near.toml"
    path.write_text(text)
    return path


def n_trials(db) -> dict:
    con = sqlite3.connect(db)
    try:
        rows = con.execute("SELECT state, COUNT(*) FROM trials GROUP BY state").fetchall()
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        con.close()
    return dict(rows)


# -- parsing ---------------------------------------------------------------------------


def test_param_forms():
    p = parse_param("protocol.a=log:0.01:30")
    assert (p.key, p.kind, p.low, p.high, p.log) == ("protocol.a", "float", 0.01, 30.0, True)
    p = parse_param("protocol.beta=0:20")
    assert (p.kind, p.low, p.high, p.log) == ("float", 0.0, 20.0, False)
    p = parse_param("obstacles[0].radius=int:1:3")
    assert (p.kind, p.low, p.high) == ("int", 1, 3)
    p = parse_param("protocol.kernel=log-inverse-square,log-inverse")
    assert p.choices == ("log-inverse-square", "log-inverse")
    assert parse_param("protocol.gamma=1,2.5").choices == (1, 2.5)


def test_objective_and_statistic_forms():
    assert parse_objective("convergence_time") == {"convergence_time": 1.0}
    assert parse_objective("convergence_time=1,control_effort=0.01") == {
        "convergence_time": 1.0,
        "control_effort": 0.01,
    }
    s = np.array([1.0, 2.0, 3.0, 10.0])
    assert parse_statistic(None)(s) == 4.0
    assert parse_statistic("max")(s) == parse_statistic("worst")(s) == 10.0
    assert parse_statistic("median")(s) == 2.5
    assert parse_statistic("quantile:0.5")(s) == 2.5
    with pytest.raises(FormsimError, match="--objective"):
        parse_objective("speed")
    with pytest.raises(FormsimError, match="--statistic"):
        parse_statistic("quantile:1.5")


BAD_PARAMS = [
    ("protocol.a", "KEY=SPEC"),
    ("protocol.a=", "no range"),
    ("protocol.a=3", "single value"),
    ("protocol.a=5:1", "must be below"),
    ("protocol.a=log:0:1", "must be positive"),
    ("protocol.a=log:x:1", "not a number"),
    ("protocol.a=log:1:2:3", "malformed range"),
    ("protocol.a=-1:1", "protocol.a"),
    ("protocol.alpha=0:1", "unknown key"),
    ("protocol.kernel=a,b", "protocol.kernel"),
    ("protocol.a=1,1", "repeats"),
    ("protocol.a=int:1.5:3", "whole number"),
]


@pytest.mark.parametrize("spec,needle", BAD_PARAMS)
def test_bad_param_is_a_formsim_error_naming_it(spec, needle):
    with pytest.raises(FormsimError) as exc:
        make_problem("paper-a", [spec])
    assert "--param" in str(exc.value) and needle in str(exc.value)


def test_bad_cli_input_exits_2_with_one_line(tmp_path):
    out = str(tmp_path / "t")
    cases = [
        (["--param", "protocol.a=5:1"], "must be below"),
        (["--param", "nope=0:1"], "unknown key"),
        (["--param", A, "--param", A], "searched twice"),
        (["--param", A, "--set", "protocol.a=2"], "also fixed with --set"),
        (["--param", A, "--objective", "speed"], "--objective"),
        (["--param", A, "--statistic", "max"], "needs --samples"),
        (["--param", A, "--init", "box:0:1"], "needs --samples"),
        (["--param", A, "--min-clearance", "0.5"], "no obstacles"),
        (["--param", A, "--storage", "study.db"], "--storage"),
        (["--param", A, "--storage", "postgresql://u:p@127.0.0.1:1/db"], "database is up"),
        (["--param", A, "--trials", "-1"], "--trials"),
        (["--param", A, "--workers", "0"], "--workers"),
        ([], "--param"),
    ]
    for args, needle in cases:
        res = formsim("tune", "paper-a", *args, "--out", out)
        assert res.returncode == 2, (args, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error:"), (args, res.stderr)
        assert needle in lines[0], (args, lines[0])
        assert "Traceback" not in res.stderr
    assert not (tmp_path / "t").exists()  # bad input writes nothing


# -- scoring ---------------------------------------------------------------------------


def test_scores_follow_the_documented_rules(near):
    prob = make_problem(near, [A, BETA])
    good = evaluate(prob, {"protocol.a": 2.6, "protocol.beta": 1.9})
    ref = simulate(load_scenario(near, {"protocol.a": 2.6, "protocol.beta": 1.9}))
    assert ref.metrics["convergence_time"] is not None
    assert good.value == ref.metrics["convergence_time"]
    assert good.converged.all() and good.constraints == (0.0,) and good.feasible
    bad = evaluate(prob, {"protocol.a": 0.1, "protocol.beta": 100.0})
    sc = load_scenario(near)
    expect = failure_score(
        20.0,
        bad.formation_error,
        bad.velocity_disagreement,
        sc.formation_tolerance,
        sc.velocity_tolerance,
    )
    assert not bad.converged.any() and bad.value == float(expect[0]) >= 40.0
    assert bad.feasible  # no event: a failure to converge is penalised, not infeasible
    assert good.attrs()["converged"] == 1 and bad.attrs()["converged"] == 0


def test_control_effort_is_subject_to_convergence_and_weights_add(near):
    prob = make_problem(near, [A, BETA], objective="control_effort")
    assert prob.constraint_names == ["events", "convergence"]
    bad = evaluate(prob, {"protocol.a": 0.1, "protocol.beta": 100.0})
    assert bad.constraints == (0.0, 1.0) and not bad.feasible
    assert bad.value == bad.control_effort[0]
    vals = {"protocol.a": 0.1, "protocol.beta": 100.0}
    conv_only = evaluate(make_problem(near, [A, BETA]), vals)
    w = make_problem(near, [A, BETA], objective="convergence_time=1,formation_error=10")
    ev = evaluate(w, vals)
    assert w.constraint_names == ["events"]
    assert ev.value == pytest.approx(conv_only.value + 10 * ev.formation_error[0], rel=1e-12)


def test_samples_share_initial_states_and_the_statistic_applies(near):
    prob = make_problem(near, [A], samples=6, seed=4, init="perturb:0.3:0.1", statistic="max")
    ev = evaluate(prob, {"protocol.a": 2.0})
    assert ev.scores.shape == (6,) and ev.value == ev.scores.max()
    sc = prob.scenario_for({"protocol.a": 2.0})
    for s in (0, 5):
        x0, v0 = initial_state(sc, prob.init, 4, 0, s)
        conv = simulate(sc.with_state(x0, v0)).metrics["convergence_time"]
        np.testing.assert_array_equal(ev.convergence_time[s], np.nan if conv is None else conv)


def test_min_clearance_and_events_are_constraints():
    prob = make_problem("saturated-crossing", ["protocol.a=log:0.5:5"], min_clearance=0.3)
    assert prob.constraint_names == ["events", "clearance"]
    ev = evaluate(prob, {"protocol.a": prob.scenario.protocol.a})
    assert ev.status[0] == "collision"
    assert ev.constraints[0] == 1.0 and ev.constraints[1] == pytest.approx(0.3)
    assert not ev.feasible


# -- studies ------------------------------------------------------------------------------


def test_tuner_finds_converging_gains_that_a_grid_sweep_confirms(near, tmp_path):
    res = tune(near, [A, BETA], trials=60, seed=0, out=tmp_path / "t")
    best = res.best
    assert best is not None and best.converged_all
    assert best.value < 20.0  # converged within t_final
    # best.toml is the scenario with the best gains, ready for `formsim run`.
    sc = load_scenario(tmp_path / "t" / "best.toml")
    assert sc.protocol.a == best.params["protocol.a"]
    assert sc.protocol.beta == best.params["protocol.beta"]
    assert simulate(sc).metrics["convergence_time"] == best.value
    # An independent 6 x 6 grid sweep over the same box: no grid point beats the tuner
    # by more than one output sample (convergence times are sample times; 60 seeded TPE
    # trials beat this grid outright), and the sweep, run at the tuned gains, agrees with
    # the tuner's score exactly.
    grid = {"protocol.a": "log:0.1:30:6", "protocol.beta": "log:0.1:100:6"}
    table = run_sweep(near, grid, workers=0, out=tmp_path / "grid", plots=False)
    conv = np.array(table["convergence_time"].to_pylist(), dtype=float)
    assert np.isfinite(conv).any()
    assert best.value <= np.nanmin(conv) + sc.time.dt
    at = {k: [v] for k, v in best.params.items()}
    here = run_sweep(near, at, workers=0, out=tmp_path / "at", plots=False)
    assert here["convergence_time"].to_pylist() == [best.value]
    assert load_results(tmp_path / "at").num_rows == 1


def test_outputs_and_resume_grow_one_study(near, tmp_path):
    out = tmp_path / "t"
    r1 = tune(near, [A, BETA], trials=4, out=out, plots=True)
    assert (r1.n_before, r1.n_after) == (0, 4)
    names = {f.name for f in r1.files}
    assert {"best.toml", "trials.csv", "history.png", "slice.png", "summary.md"} <= names
    for png in ("history.png", "slice.png"):
        assert (out / png).stat().st_size > 10_000
    r2 = tune(near, [A, BETA], trials=3, out=out, plots=False)
    assert (r2.n_before, r2.n_after) == (4, 7)
    assert [r.number for r in r2.records] == list(range(7))
    # The resumed call does not replay the first call's start-up points.
    p1 = {tuple(r.params.values()) for r in r1.records}
    assert not p1 & {tuple(r.params.values()) for r in r2.records[4:]}
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["number"]) for r in rows] == list(range(7))
    assert {r["state"] for r in rows} == {"COMPLETE"}
    assert float(rows[0]["value"]) == r2.records[0].value
    # Another problem under the same study name is refused, naming what differs.
    with pytest.raises(FormsimError, match="params"):
        tune(near, [A, "protocol.beta=log:0.1:10"], trials=1, out=out)
    with pytest.raises(FormsimError, match="objective"):
        tune(near, [A, BETA], objective="formation_error", trials=1, out=out)
    assert n_trials(out / "study.db") == {"COMPLETE": 7}


@pytest.mark.parametrize("workers", ["1", "2"])
def test_interrupted_study_resumes_in_the_same_storage(near, tmp_path, workers):
    """SIGINT to the command (workers get it forwarded) finishes the running trials,
    leaves none RUNNING, exits 130; the same command then continues the study."""
    out = tmp_path / "t"
    args = ["tune", str(near), "--param", A, "--param", BETA, "--out", str(out), "-q"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "formsim", *args, "--trials", "100000", "--workers", workers],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    db = out / "study.db"
    deadline = time.time() + 120
    done = 0
    while time.time() < deadline and done < 5:
        time.sleep(0.5)
        if db.exists():
            try:
                done = n_trials(db).get("COMPLETE", 0)
            except sqlite3.OperationalError:
                pass
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "rerun the same command" in err and "Traceback" not in err
    before = n_trials(db)
    assert before.get("COMPLETE", 0) >= 5 and set(before) <= {"COMPLETE", "FAIL"}
    res = formsim(*args[:-1], "--trials", "3", "--no-plots")
    assert res.returncode == 0, res.stderr
    after = n_trials(db)
    assert after["COMPLETE"] == before["COMPLETE"] + 3
    assert f"{sum(before.values())} before" in res.stdout


def test_two_workers_and_two_commands_share_one_sqlite_study(near, tmp_path):
    out = tmp_path / "t"
    args = ["tune", str(near), "--param", A, "--param", BETA, "--out", str(out), "-q"]
    res = formsim(*args, "--trials", "16", "--workers", "2")
    assert res.returncode == 0, res.stderr
    assert n_trials(out / "study.db") == {"COMPLETE": 16}
    # Two independent commands on the same study at once, as two machines would.
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "formsim", *args, "--trials", "12"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    assert n_trials(out / "study.db") == {"COMPLETE": 40}
    st = open_storage(f"sqlite:///{out / 'study.db'}")
    import optuna

    recs = trial_records(optuna.load_study(study_name="near-square", storage=st))
    assert [r.number for r in recs] == list(range(40))
    assert all(r.attrs["runs"] == 1 for r in recs)
    assert best_record(recs).value == min(r.value for r in recs if r.feasible)


def test_journal_storage_and_no_feasible_trial_exit_1(tmp_path):
    out = tmp_path / "t"
    journal = tmp_path / "j.log"
    res = formsim(
        "tune",
        "saturated-crossing",
        "--param",
        "protocol.a=log:2:3",
        "--trials",
        "2",
        "--storage",
        f"journal:{journal}",
        "--out",
        str(out),
        "--no-plots",
    )
    assert res.returncode == 1, res.stderr
    assert "no feasible trial" in res.stdout
    assert journal.stat().st_size > 0 and not (out / "best.toml").exists()
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and all(r["feasible"] == "False" for r in rows)
    assert all(float(r["constraint_events"]) == 1.0 for r in rows)


def test_a_best_value_at_a_range_end_is_flagged(near):
    from formsim.studies.tune import TrialRecord, at_bounds

    prob = make_problem(near, [A, BETA, "protocol.kernel=log-inverse-square,log-inverse"])

    def rec(a, beta):
        params = {"protocol.a": a, "protocol.beta": beta, "protocol.kernel": "log-inverse"}
        return TrialRecord(0, "COMPLETE", 1.0, params, True, (0.0,), {}, None, None, None)

    assert at_bounds(prob, rec(2.0, 3.0)) == []
    msgs = at_bounds(prob, rec(29.0, 0.1))
    assert len(msgs) == 2
    assert "protocol.a (29) is at the upper end" in msgs[0]
    assert "protocol.beta (0.1) is at the lower end" in msgs[1]
    assert at_bounds(prob, None) == []


def test_figures_label_the_score_with_the_objectives_unit(near):
    from formsim.metrics import METRICS
    from formsim.studies.tune import TrialRecord
    from formsim.studies.tune.figures import tuning_history, tuning_slice

    def rec(n, a, value, feasible=True):
        return TrialRecord(
            n, "COMPLETE", value, {"protocol.a": a}, feasible, (0.0,), {}, *[None] * 3
        )

    done = [rec(0, 1.0, 12.0), rec(1, 3.0, 45.0, feasible=False), rec(2, 5.0, 8.5)]
    for objective, unit in (
        ("convergence_time", METRICS["convergence_time"].unit),
        ("formation_error", METRICS["formation_error"].unit),
        ("convergence_time=1,control_effort=0.01", ""),  # a sum: the weights carry units
    ):
        prob = make_problem(near, [A], objective=objective)
        assert prob.objective_unit == unit
        want = f"score ({unit}): " if unit else "score: "
        want += f"{prob.objective_label} (mean)"
        hist = tuning_history(prob, done, done[2], "s")
        assert hist.axes[0].get_ylabel() == want
        assert tuning_slice(prob, done, done[2], "s").axes[0].get_ylabel() == want


@pytest.mark.filterwarnings("ignore:XDG_RUNTIME_DIR is not set")
def test_postgresql_storage_shared_by_workers_and_commands(near, tmp_path):
    """A real PostgreSQL server (pgserver's bundled binaries), as several machines would
    share: two workers, then a second command, on one study."""
    import optuna
    import pgserver

    srv = pgserver.get_server(tmp_path / "pg", cleanup_mode="stop")
    try:
        url = srv.get_uri()
        args = [
            "tune",
            str(near),
            "--param",
            A,
            "--param",
            BETA,
            "--storage",
            url,
            "--study",
            "shared",
            "--out",
            str(tmp_path / "t"),
            "--no-plots",
            "-q",
        ]
        for extra in (["--trials", "10", "--workers", "2"], ["--trials", "4"]):
            res = formsim(*args, *extra)
            assert res.returncode == 0, res.stderr
        study = optuna.load_study(study_name="shared", storage=open_storage(url))
        recs = trial_records(study)
        assert [r.number for r in recs] == list(range(14))
        assert {r.state for r in recs} == {"COMPLETE"}
        assert not (tmp_path / "t" / "study.db").exists()  # the URL, not the default
        with open(tmp_path / "t" / "trials.csv", newline="") as f:
            assert len(list(csv.DictReader(f))) == 14
    finally:
        srv.cleanup()


def test_workers_from_a_script_without_a_main_guard(near, tmp_path):
    """Workers are fresh interpreters: a plain script (no __main__ guard) can use them."""
    script = tmp_path / "plain.py"
    script.write_text(
        "from formsim.studies.tune import tune\n"
        f"r = tune({str(near)!r}, [{A!r}], trials=6, workers=2, out={str(tmp_path / 't')!r},"
        " plots=False)\n"
        "print(r.n_after, sorted({x.state for x in r.records}))\n"
    )
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split("\n")[0] == "6 ['COMPLETE']"
