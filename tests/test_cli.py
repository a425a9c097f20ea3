"""The formsim command, run as a subprocess: exit codes, outputs, schema, error messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from formsim.output import SUMMARY_KEYS

from formsim.scenario import builtin_text

METRIC_KEYS = {
    "formation_error",
    "velocity_disagreement",
    "convergence_time",
    "min_agent_distance",
    "min_obstacle_clearance",
    "control_effort",
    "lyapunov_initial",
    "lyapunov_final",
    "lyapunov_max_increase",
    "claims",
}


def formsim(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


def short(tmp_path, name="short.toml", t_final=3.0):
    """paper-b over a short horizon, as a file."""
    text = builtin_text("paper-b").replace("t_final = 30.0", f"t_final = {t_final}")
    path = tmp_path / name
    path.write_text(text)
    return path


def test_list_names_every_builtin():
    res = formsim("list")
    assert res.returncode == 0
    for name in ("paper-a", "paper-b", "paper-b-tracking", "octahedron-3d", "swarm-24"):
        assert name in res.stdout


def test_show_prints_loadable_toml(tmp_path):
    res = formsim("show", "paper-b")
    assert res.returncode == 0
    path = tmp_path / "mine.toml"
    path.write_text(res.stdout)
    assert formsim("validate", str(path)).returncode == 0


def test_show_unknown_exits_2():
    res = formsim("show", "paper-z")
    assert res.returncode == 2
    assert "paper-z" in res.stderr and "Traceback" not in res.stderr


def test_validate_ok(tmp_path):
    res = formsim("validate", str(short(tmp_path)))
    assert res.returncode == 0
    assert "ok" in res.stdout


def test_run_writes_outputs_and_schema(tmp_path):
    out = tmp_path / "out"
    res = formsim("run", str(short(tmp_path)), "--out", str(out), "--no-plots")
    assert res.returncode == 0, res.stderr
    for name in ("summary.json", "trajectory.csv", "trajectory.npz", "scenario.toml"):
        assert (out / name).stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(SUMMARY_KEYS) <= set(summary)
    assert summary["scenario"] == "paper-b"
    assert summary["status"] == "ok"
    assert summary["t_final"] == pytest.approx(3.0)
    assert len(summary["final"]["x"]) == 4 and len(summary["final"]["v"][0]) == 2
    assert METRIC_KEYS <= set(summary["metrics"])
    assert set(summary["metrics"]["claims"]) == {"C1", "C2", "C3", "C4", "C5"}
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header == "t,agent,x,y,vx,vy,ux,uy"
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * 301


def test_rerunning_resolved_scenario_reproduces_summary(tmp_path):
    first, second = tmp_path / "a", tmp_path / "b"
    assert (
        formsim(
            "run",
            str(short(tmp_path)),
            "--out",
            str(first),
            "--no-plots",
            "--set",
            "time.rtol=1e-9",
        ).returncode
        == 0
    )
    res = formsim("run", str(first / "scenario.toml"), "--out", str(second), "--no-plots")
    assert res.returncode == 0, res.stderr
    assert (first / "summary.json").read_text() == (second / "summary.json").read_text()


def test_run_with_figures_and_animation(tmp_path):
    out = tmp_path / "figs"
    res = formsim("run", str(short(tmp_path, t_final=2.0)), "--out", str(out), "--animate")
    assert res.returncode == 0, res.stderr
    for kind in ("positions", "velocities", "paths", "distances", "controls", "lyapunov"):
        assert (out / f"{kind}.png").stat().st_size > 0
        assert (out / f"{kind}.svg").stat().st_size > 0
    assert (out / "animation.gif").stat().st_size > 0


def test_run_3d_csv_has_z_columns(tmp_path):
    out = tmp_path / "o3"
    res = formsim(
        "run", "octahedron-3d", "--out", str(out), "--no-plots", "--set", "time.t_final=1.0"
    )
    assert res.returncode == 0, res.stderr
    header = (out / "trajectory.csv").read_text().splitlines()[0]
    assert header == "t,agent,x,y,z,vx,vy,vz,ux,uy,uz"


def test_collision_exits_1_after_writing_outputs(tmp_path):
    out = tmp_path / "hit"
    res = formsim(
        "run",
        str(short(tmp_path, t_final=4.0)),
        "--out",
        str(out),
        "--no-plots",
        "--set",
        "obstacles[0].center=[4.5, 1.0]",
        "--set",
        "obstacles[0].radius=0.8",
        "--set",
        "obstacles[0].detection_radius=1.2",
        "--set",
        "time.method='rk4'",
        "--set",
        "time.dt=0.25",
    )
    assert res.returncode == 1, res.stderr + res.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "collision"
    assert "obstacles[0]" in summary["message"]
    assert summary["event"]["obstacle"] == 0


def test_set_rejects_unknown_key():
    res = formsim("run", "--set", "time.rtoll=1e-3", "--no-plots")
    assert res.returncode == 2
    assert "did you mean 'rtol'" in res.stderr


def test_reproduce_writes_report(tmp_path):
    out = tmp_path / "rep"
    res = formsim("reproduce", "--out", str(out))
    assert res.returncode == 0, res.stderr
    report = (out / "REPORT.md").read_text()
    for k in range(3, 13):
        assert f"Figure {k}" in report
    for c in ("C1", "C2", "C3", "C4", "C5"):
        assert c in report
    assert (out / "paper-a" / "paths.png").exists() and (out / "paper-b" / "paths.png").exists()


# -- malformed scenario files: each exits 2 with one line naming the key --------------

PAPER_B = builtin_text("paper-b")
MALFORMED = {
    "missing-key": (PAPER_B.replace("t_final = 30.0\n", ""), "time.t_final"),
    "misspelled-key": (PAPER_B.replace("gamma = 4.0", "gama = 4.0"), "did you mean 'gamma'"),
    "misspelled-section": (PAPER_B.replace("[protocol]", "[protocl]"), "protocol"),
    "wrong-type": (PAPER_B.replace("t_final = 30.0", 't_final = "long"'), "time.t_final"),
    "wrong-type-bool": (PAPER_B.replace("a = 2.5", "a = true"), "protocol.a"),
    "wrong-shape": (PAPER_B.replace("[1.3, 0.8]", "[1.3, 0.8, 0.1]"), "agents.positions"),
    "count-mismatch": (
        PAPER_B.replace(
            "velocities = [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]]",
            "velocities = [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3]]",
        ),
        "agents.velocities",
    ),
    "adjacency-size": (
        PAPER_B.replace("[0, 0, 1, 0]]", "[0, 0, 1, 0], [0, 0, 0, 0]]"),
        "graph.adjacency",
    ),
    "nan": (PAPER_B.replace("beta = 15.0", "beta = nan"), "protocol.beta"),
    "inf-position": (PAPER_B.replace("[2.5, 1.7]", "[inf, 1.7]"), "agents.positions"),
    "R-below-r": (
        PAPER_B.replace("detection_radius = 5.5", "detection_radius = 2.0"),
        "obstacles[0].detection_radius (2.0) must exceed radius (2.5)",
    ),
    "negative-gain": (PAPER_B.replace("gamma = 4.0", "gamma = -4.0"), "protocol.gamma"),
    "start-inside": (
        PAPER_B.replace("center = [26.0, 16.0]", "center = [2.5, 1.0]"),
        "obstacles[0]",
    ),
    "non-realisable": (
        PAPER_B.replace("[0.0, 4.0, 5.656854249492381, 4.0],", "[0.0, 4.0, 50.0, 4.0],", 1),
        "formation.distances",
    ),
    "self-loop": (
        PAPER_B.replace("adjacency = [[0, 0, 0, 1]", "adjacency = [[1, 0, 0, 1]"),
        "self-loop",
    ),
    "unknown-method": (PAPER_B.replace('method = "dopri5"', 'method = "euler"'), "time.method"),
    "empty": ("", "empty"),
    "not-toml": ("this is { not toml", "not valid TOML"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_scenario_exits_2_with_one_line(tmp_path, case):
    text, needle = MALFORMED[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    res = formsim("validate", str(path))
    assert res.returncode == 2, (case, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "Traceback" not in res.stderr
    assert needle in lines[0], lines[0]
    assert path.name in lines[0]


def test_directory_exits_2(tmp_path):
    res = formsim("validate", str(tmp_path))
    assert res.returncode == 2
    assert "directory" in res.stderr and len(res.stderr.strip().splitlines()) == 1


def test_missing_file_exits_2(tmp_path):
    res = formsim("run", str(tmp_path / "nope.toml"))
    assert res.returncode == 2
    assert "no such file" in res.stderr and "Traceback" not in res.stderr
