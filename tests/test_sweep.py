"""Sweeps: grid parsing, seeds, Dask blocks, Parquet parts, kill and resume, summaries."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from itertools import product

import numpy as np
import pytest

from formsim import FormsimError, load_scenario, simulate
from formsim.metrics import METRICS
from formsim.studies.stats import convergence_km
from formsim.studies.sweep import (
    METRIC_COLUMNS,
    default_block_size,
    initial_state,
    load_results,
    parse_grid,
    parse_grid_option,
    parse_init,
    run_sweep,
    summarize,
)

# Tiny runs (~3 ms each): paper-a over 1 s with loose tolerances; loose metric
# tolerances so that some runs count as converged.
SETS = {
    "time.t_final": 1.0,
    "time.rtol": 1e-3,
    "time.atol": 1e-3,
    "metrics.formation_tolerance": 12.0,
    "metrics.velocity_tolerance": 8.0,
}
CLI_SETS = [arg for k, v in SETS.items() for arg in ("--set", f"{k}={v}")]
GRID = {"protocol.a": "1:2.5:2", "protocol.beta": [5, 15]}


def formsim(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args], capture_output=True, text=True, timeout=120, **kw
    )


def frame(table):
    """Columns as Python lists, for exact comparison with clear failure messages."""
    return {name: table[name].to_pylist() for name in table.column_names}


# -- parsing -----------------------------------------------------------------


def test_grid_forms():
    assert parse_grid_option("protocol.a=0.5:5:10").values == tuple(np.linspace(0.5, 5, 10))
    ax = parse_grid_option("protocol.beta=1,5,15")
    assert ax.values == (1, 5, 15) and ax.dtype == "int64"
    log = parse_grid_option("protocol.gamma=log:0.01:10:9").values
    assert log[0] == 0.01 and log[-1] == 10 and np.allclose(np.diff(np.log10(log)), 0.375)
    assert parse_grid_option("agents.seed=0:4:5").values == (0, 1, 2, 3, 4)
    assert parse_grid_option("protocol.a=2:2:1").values == (2,)
    axes = parse_grid({"protocol.a": [1.0, 2], "time.t_final": "1,2"})
    assert [a.key for a in axes] == ["protocol.a", "time.t_final"]
    with pytest.raises(FormsimError, match="not a number"):
        parse_grid({"protocol.a": ["x"]})


@pytest.mark.parametrize(
    "spec",
    [
        "protocol.aa=1,2",
        "protocol.a=",
        "protocol.a=1,x",
        "protocol.a=1:2:0",
        "protocol.a=log:0:1:3",
        "protocol.a=log:-1:1:3",
        "protocol.a=1:2",
        "protocol.a",
        "protocol.a=1:2:1.5",
        "protocol.a=-1,2",
        "nosuch.key=1",
    ],
)
def test_bad_grid_spec_exits_2_naming_it(spec):
    res = formsim("sweep", "paper-a", "--grid", spec, "--workers", "0")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and spec in lines[0], lines


def test_bad_options_exit_2(tmp_path):
    for args in (
        ["--init", "gauss:1"],
        ["--samples", "0"],
        ["--seed", "3"],
        ["--samples", "2", "--init", "box:2:1"],
        ["--workers", "1", "--scheduler", "tcp://127.0.0.1:1"],
    ):
        res = formsim("sweep", "paper-a", *args, "--out", str(tmp_path / "x"))
        assert res.returncode == 2, (args, res.stderr)
        assert res.stderr.startswith("error: ") and "Traceback" not in res.stderr


def test_initial_states_follow_the_documented_distribution():
    sc = load_scenario("paper-a")
    x0, v0 = initial_state(sc, "perturb:0.5:0.1", 7, 3, 11)
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(3, 11)))
    assert np.array_equal(x0, sc.positions + 0.5 * rng.standard_normal((4, 2)))
    assert np.array_equal(v0, sc.velocities + 0.1 * rng.standard_normal((4, 2)))
    xb, vb = initial_state(sc, "box:-2:2", 0, 0, 0)
    assert (np.abs(xb) <= 2).all() and np.array_equal(vb, sc.velocities)
    xa, _ = initial_state(sc, "around:0", 0, 0, 0)
    assert sc.formation.error(xa) < 1e-9
    assert parse_init(None).text() == "perturb:0.5:0.1"
    # Starts inside an obstacle are redrawn: every paper-b start is valid.
    scb = load_scenario("paper-b")
    for s in range(20):
        x, _ = initial_state(scb, "box:0:30", 1, 0, s)
        for ob in scb.obstacles:
            assert (ob.clearance(x) > 0).all()


def test_default_block_size():
    assert default_block_size(1e-6, 10**7, 2) == 500_000  # 0.5 s of work
    assert default_block_size(1e-3, 10**6, 2) == 1000  # at least 1000 runs
    assert default_block_size(1.0, 10**6, 2) == 60  # at most ~60 s
    assert default_block_size(1e-3, 100, 2) == 13  # 4 blocks per worker


# -- results -----------------------------------------------------------------


def test_sweep_equals_serial_loop():
    grid = {"protocol.a": "1:2.5:2", "protocol.gamma": [1, 4]}
    table = run_sweep("paper-b", grid, samples=3, seed=7, sets=SETS, workers=1, block_size=5)
    assert table.num_rows == 12
    rows = table.to_pylist()
    k = 0
    for p, (a, gamma) in enumerate(product((1.0, 2.5), (1, 4))):
        sc = load_scenario("paper-b", {**SETS, "protocol.a": a, "protocol.gamma": gamma})
        for s in range(3):
            # Paired (the default): sample s is the same draw at every point (key 0).
            x0, v0 = initial_state(sc, "perturb:0.5:0.1", 7, 0, s)
            r = simulate(sc.replace(positions=x0, velocities=v0))
            m, row = r.metrics, rows[k]
            k += 1
            assert (row["point"], row["sample"], row["seed"], row["draws"]) == (p, s, 7, 1)
            assert row["x0"] == x0.ravel().tolist() and row["v0"] == v0.ravel().tolist()
            assert row["outcome"] == r.outcome and row["horizon"] == 1.0
            assert (row["protocol.a"], row["protocol.gamma"]) == (a, gamma)
            assert row["status"] == r.status and row["message"] == r.message
            for key in (
                "t_final",
                "formation_error",
                "velocity_disagreement",
                "convergence_time",
                "min_agent_distance",
                "control_effort",
                "max_control",
                "lyapunov_max_increase",
                "trapped_time",
            ):
                assert row[key] == m[key], key
            assert row["min_obstacle_clearance"] == min(m["min_obstacle_clearance"])
            for c in ("C1", "C2", "C3", "C4", "C5"):
                assert row[c] == m["claims"][c]["holds"]
            assert row["success"] == (r.outcome == "formed")
            assert row["x_final"] == r.x[-1].ravel().tolist()
            assert row["v_final"] == r.v[-1].ravel().tolist()


def test_same_seed_bit_identical_any_block_size_and_workers(tmp_path):
    kw = {"samples": 6, "seed": 3, "sets": SETS}
    a = run_sweep("paper-a", GRID, workers=2, block_size=7, out=tmp_path / "a", **kw)
    b = run_sweep("paper-a", GRID, workers=0, block_size=24, out=tmp_path / "b", **kw)
    c = run_sweep("paper-a", GRID, workers=0, block_size=1, **kw)
    assert a.num_rows == 24 and a.equals(b) and a.equals(c)
    on_disk = [load_results(tmp_path / d) for d in ("a", "b")]
    assert on_disk[0].equals(on_disk[1]) and on_disk[0].equals(a)
    assert len(list((tmp_path / "a" / "parts").glob("*.parquet"))) == 4
    other = run_sweep("paper-a", GRID, workers=0, samples=6, seed=4, sets=SETS)
    assert frame(other)["x_final"] != frame(a)["x_final"]


def test_outputs_summary_and_manifest(tmp_path):
    out = tmp_path / "s"
    table = run_sweep(
        "paper-a", GRID, samples=5, seed=1, sets=SETS, workers=0, block_size=6, out=out
    )
    man = json.loads((out / "manifest.json").read_text())
    assert man["samples"] == 5 and man["seed"] == 1 and man["init"] == "perturb:0.5:0.1"
    assert man["paired"] is True and man["zip"] == [] and "spawn_key=(0, sample)" in man["rng"]
    assert man["block_size"] == 6 and man["n_blocks"] == 4 and man["n_runs"] == 20
    assert [g["key"] for g in man["grid"]] == ["protocol.a", "protocol.beta"]
    assert "t_final = 1.0" in man["scenario_toml"] and man["formsim_version"]
    for name in (
        "summary.md",
        "summary.csv",
        "paired.csv",
        "km.png",
        "heatmap_success_rate.png",
        "heatmap_convergence_median.png",
        "summary.html",
    ):
        assert (out / name).stat().st_size > 0
    page = (out / "summary.html").read_text("utf-8")
    assert "default-src 'none'" in page and page.count("<rect") >= 4 + 20  # cells, colour bar
    assert "formed" in page and "Wilson 95 %" in page
    assert not (out / "summary.tex").exists()  # only with latex=True
    summ = summarize(table, ["protocol.a", "protocol.beta"])
    conv = np.array(table["convergence_time"].to_pylist(), dtype=float)
    ok = np.array(table["success"].to_pylist())
    assert ok.any() and not ok.all()
    for r in summ.to_pylist():
        sel = np.array(table["point"].to_pylist()) == r["point"]
        assert r["success_rate"] == ok[sel].mean()
        km = convergence_km(conv[sel], 1.0).median
        got = (r["convergence_km_median"], r["convergence_km_low"], r["convergence_km_high"])
        assert got == (km.estimate, km.low, km.high)
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith('"point","protocol.a","protocol.beta","runs"') and len(csv) == 5
    assert "nan" not in (out / "summary.csv").read_text().lower()
    # A plain parameter sweep (no --samples) runs the scenario's own state once per point.
    plain = run_sweep("paper-a", {"protocol.beta": [5, 15]}, sets=SETS, workers=0)
    ref = simulate(load_scenario("paper-a", {**SETS, "protocol.beta": 15}))
    assert (
        plain.num_rows == 2
        and plain["formation_error"][1].as_py() == ref.metrics["formation_error"]
    )


def test_resume_refuses_a_different_definition(tmp_path):
    out = tmp_path / "s"
    run_sweep("paper-a", GRID, samples=2, seed=1, sets=SETS, workers=0, block_size=4, out=out)
    with pytest.raises(FormsimError, match="already holds a sweep"):
        run_sweep("paper-a", GRID, samples=2, seed=1, sets=SETS, workers=0, out=out)
    res = formsim(
        "sweep",
        "paper-a",
        "--grid",
        "protocol.a=1:2.5:2",
        "--grid",
        "protocol.beta=5,15",
        "--samples",
        "2",
        "--seed",
        "2",
        *CLI_SETS,
        "--workers",
        "0",
        "--out",
        str(out),
        "--resume",
    )
    assert res.returncode == 2 and "different sweep" in res.stderr and "seed" in res.stderr
    with pytest.raises(FormsimError, match="block_size"):
        run_sweep(
            "paper-a",
            GRID,
            samples=2,
            seed=1,
            sets=SETS,
            workers=0,
            block_size=5,
            out=out,
            resume=True,
        )
    # Same definition: nothing is recomputed.
    before = {p.name: p.stat().st_mtime_ns for p in (out / "parts").iterdir()}
    _, stats = run_sweep(
        "paper-a",
        GRID,
        samples=2,
        seed=1,
        sets=SETS,
        workers=0,
        out=out,
        resume=True,
        return_stats=True,
    )
    assert stats.blocks_computed == 0 and stats.blocks_resumed == 2
    assert before == {p.name: p.stat().st_mtime_ns for p in (out / "parts").iterdir()}


def test_table_columns_come_from_the_metric_table(tmp_path):
    table = run_sweep("paper-a", {"protocol.beta": [5]}, samples=2, sets=SETS, workers=0)
    names = table.column_names
    i = names.index("horizon") + 1
    assert tuple(names[i : i + len(METRIC_COLUMNS)]) == METRIC_COLUMNS
    assert set(METRIC_COLUMNS) <= set(METRICS)
    with pytest.raises(FormsimError, match="'max_control' is not a scenario key"):
        parse_grid({"max_control": [1, 2]})


def test_resume_removes_the_temporaries_of_a_killed_write(tmp_path):
    out = tmp_path / "s"
    run_sweep("paper-a", GRID, samples=2, sets=SETS, workers=0, block_size=4, out=out)
    # What atomic_write leaves behind when its process is killed mid-write.
    stale = [
        out / "parts" / ".block-000001.parquet.0123abcd.tmp",
        out / ".manifest.json.0123abcd.tmp",
        out / ".summary.md.0123abcd.tmp",
        out / ".heatmap_success_rate.png.0123abcd.tmp",
    ]
    for path in stale:
        path.write_bytes(b"half a file")
    mine = out / "notes.tmp"  # not formsim's: left alone
    mine.write_text("keep")
    run_sweep("paper-a", GRID, samples=2, sets=SETS, workers=0, out=out, resume=True)
    assert not any(p.exists() for p in stale) and mine.exists()


# -- failures ----------------------------------------------------------------

KILL_ARGS = [
    "sweep",
    "paper-a",
    "--grid",
    "protocol.a=1:2.5:4",
    "--grid",
    "protocol.beta=5,15",
    "--samples",
    "75",
    "--seed",
    "5",
    *CLI_SETS,
    "--block-size",
    "10",
    "--workers",
    "2",
    "--no-plots",
]  # 600 runs, 60 blocks


def _wait_for_parts(parts, n, proc=None, timeout=90.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if parts.exists() and len(list(parts.glob("block-*.parquet"))) >= n:
            return
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"sweep exited early: {proc.communicate()}")
        time.sleep(0.02)
    raise AssertionError("no part files appeared")


def test_sigkill_then_resume_is_complete_and_exact(tmp_path):
    out = tmp_path / "k"
    proc = subprocess.Popen(
        [sys.executable, "-m", "formsim", *KILL_ARGS, "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_for_parts(out / "parts", 3, proc)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    kept = {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
        for p in (out / "parts").glob("block-*.parquet")
    }
    assert 3 <= len(kept) < 60, len(kept)
    res = formsim(*KILL_ARGS, "--out", str(out), "--resume", "-q")
    assert res.returncode == 0, res.stderr
    after = {
        p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
        for p in (out / "parts").glob("block-*.parquet")
    }
    assert len(after) == 60 and all(after[k] == v for k, v in kept.items())
    assert not list((out / "parts").glob(".*.tmp"))
    table = load_results(out)
    keys = list(zip(table["point"].to_pylist(), table["sample"].to_pylist(), strict=True))
    assert len(keys) == len(set(keys)) == 600
    ref = run_sweep(
        "paper-a",
        {"protocol.a": "1:2.5:4", "protocol.beta": "5,15"},
        samples=75,
        seed=5,
        sets=SETS,
        workers=0,
        block_size=10,
    )
    assert table.equals(ref)
    assert (out / "summary.md").exists() and (out / "summary.csv").exists()


def test_killed_worker_block_is_retried(tmp_path):
    from distributed import Client, LocalCluster

    out = tmp_path / "w"
    grid = {"protocol.a": "1:2.5:4", "protocol.beta": [5, 15]}
    kw = {"samples": 50, "seed": 9, "sets": SETS, "block_size": 10}  # 400 runs, 40 blocks
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        box = {}

        def target():
            try:
                box["table"] = run_sweep(
                    "paper-a", grid, scheduler=cluster.scheduler_address, out=out, **kw
                )
            except BaseException as exc:  # noqa: BLE001 - reported below
                box["error"] = exc

        th = threading.Thread(target=target)
        th.start()
        _wait_for_parts(out / "parts", 2)
        victim = sorted(pids.values())[0]
        os.kill(victim, signal.SIGKILL)
        th.join(120)
        assert not th.is_alive() and "error" not in box, box.get("error")
        assert victim not in client.run(os.getpid).values()
    ref = run_sweep("paper-a", grid, workers=0, **kw)
    assert box["table"].equals(ref) and box["table"].num_rows == 400
