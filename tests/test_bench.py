"""`formsim bench`: every case runs, reports its targets, and its answers match.

`formsim bench --quick` runs in CI. Timings are reported, never asserted (shared machines
are noisy): the checks are the structure of the report, the answers, and the
measurement helpers (per-child peak memory, the parsed solver line).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from formsim.benchmarks.suite import (
    CASES,
    VERDICTS,
    parse_run_stdout,
    run_child,
    summary_table,
    target_row,
)
from formsim.scenario.files import builtin_names

ROW_KEYS = {"case", "figure", "target", "value", "measured", "verdict", "limits", "quick"}


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "bench", "--quick", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(out.read_text()), res.stdout


def test_quick_runs_every_case_and_answers_match(quick):
    data, stdout = quick
    assert data["quick"] is True
    assert list(data["cases"]) == list(CASES)
    for name, case in data["cases"].items():
        assert case["answers_match"] is True, name
        assert case["targets"], name
    assert "| case | figure | target | measured | verdict | what limits it |" in stdout


def test_every_target_row_is_complete_and_its_verdict_follows_its_value(quick):
    data, _ = quick
    rows = data["targets"]
    assert sum(len(c["targets"]) for c in data["cases"].values()) == len(rows)
    for row in rows:
        assert set(row) == ROW_KEYS, row["figure"]
        assert row["verdict"] in VERDICTS
        assert row["limits"], row["figure"]
        # A verdict needs a value; a value without one is a figure off the target's size.
        if row["verdict"] in ("met", "missed"):
            assert row["value"] is not None, row["figure"]
        if row["value"] is None:
            assert row["verdict"] in ("not measured", "not available"), row["figure"]


def test_quick_cases_measure_what_users_call(quick):
    data, _ = quick
    c = data["cases"]
    a = c["paper_b"]
    assert max(a["error"].values()) <= 1e-6
    assert a["seconds"]["simulate"] > a["seconds"]["simulate_integration"] > 0
    assert a["backend"] == "numba"
    p = c["pairs"]
    assert p["n"] == 1024 and p["evaluations"] == 40 and p["backend"] == "numba"
    assert [r["n"] for r in p["rows"]] == [4, 16, 64, 256, 1024]
    b = c["batch"]
    assert b["runs"] == 128 and sum(b["status_counts"].values()) == 128
    assert all(row["quick"] for row in b["targets"])  # fewer runs: flagged
    r = c["rivals"]
    assert set(r["protocols"]) == {"linear-consensus", "olfati-saber", "paper", "paper+cbf"}
    assert all(row["backend"] in ("numba", "numpy") for row in r["protocols"].values())
    assert r["compare"]["rc"] in (0, 1)
    s = c["swarm"]
    if "swarm-100k" in builtin_names():
        assert s["run"]["available"] and s["run"]["solver"]["nsteps"] > 0
    else:
        assert s["run"] == {"available": False}
        assert [t["verdict"] for t in s["targets"][:2]] == ["not available"] * 2
    assert [k["N"] for k in s["kernel"]["rows"]] == [1000, 10000]
    assert c["cold_start"]["measured"] is False
    assert c["cold_start"]["targets"][0]["verdict"] == "not measured"


def test_run_child_reports_the_peak_memory_of_that_child_alone():
    # the child holds its peak a while: the parent reads VmHWM every 20 ms while it runs
    big = run_child(
        [sys.executable, "-c", "import time; b = b'x' * (300 * 2**20); time.sleep(0.3)"]
    )
    small = run_child([sys.executable, "-c", "pass"])
    assert big["rc"] == 0 and small["rc"] == 0 and not big["timed_out"]
    assert big["peak_rss_mb"] >= 300
    assert small["peak_rss_mb"] < 200  # not the maximum over earlier children
    failed = run_child([sys.executable, "-c", "import sys; print('out'); sys.exit(3)"])
    assert failed["rc"] == 3 and failed["stdout"].strip() == "out"


def test_parse_run_stdout_reads_what_formsim_run_prints(tmp_path):
    out = tmp_path / "run"
    args = ["run", "paper-a", "--no-plots", "--set", "time.t_final=1", "--out", str(out)]
    child = run_child([sys.executable, "-m", "formsim", *args], timeout=300)
    assert child["rc"] == 0, child["stderr"][-2000:]
    solver = parse_run_stdout(child["stdout"])
    summary = json.loads((out / "summary.json").read_text())["solver"]
    assert solver["nsteps"] == summary["nsteps"] and solver["nfev"] == summary["nfev"]
    assert (solver["method"], solver["backend"]) == (summary["method"], summary["backend"])
    assert solver["compiled"] in ("compiled", "loaded", None)
    assert parse_run_stdout("no solver line here") is None


def test_target_row_verdicts_and_the_summary_table():
    met = target_row("f", ">= 1x", 2.0, "2x", True, "why")
    missed = target_row("g", ">= 1x", 0.5, "0.5x", False, "why", quick=True)
    absent = target_row("h", "<= 1 s", None, "n/a", None, "why", verdict="not available")
    assert [r["verdict"] for r in (met, missed, absent)] == ["met", "missed", "not available"]
    assert target_row("i", "t", None, "n/a", None, "why")["verdict"] == "not measured"
    lines = summary_table([{"case": "c", **r} for r in (met, missed, absent)])
    assert len(lines) == 5 and "0.5x (quick)" in lines[3] and "| met |" in lines[2]


def test_bench_rejects_unknown_case():
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "bench", "--cases", "warp"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "warp" in res.stderr
