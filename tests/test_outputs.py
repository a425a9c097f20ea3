"""Output folders (issue 12, deliverable 7): checked before the run, replaced whole, never
mixed, on a full disk too; any name written and printed; one-line CLI warnings; GIF options.
"""

from __future__ import annotations

import errno
import importlib
import json
import os
import subprocess
import sys
import tomllib
import warnings

import numpy as np
import pytest

from formsim.cli import main
from formsim.errors import FormsimError
from formsim.outputs import files
from formsim.outputs.atomic import FreshDir, atomic_write
from formsim.outputs.files import write_run
from formsim.scenario import builtin_text, load_scenario
from formsim.simulate import simulate
from helpers import cli

UNICODE_NAME = "編隊 café"
# the module (formsim.simulate, the attribute, is the function it exports)
SIMULATE = importlib.import_module("formsim.simulate")


def short_text(t_final: float = 1.0, name: str | None = None) -> str:
    text = builtin_text("paper-b").replace("t_final = 30.0", f"t_final = {t_final}")
    if name is not None:
        text = text.replace('name = "paper-b"', f'name = "{name}"', 1)
    return text


@pytest.fixture(scope="module")
def short_run():
    return simulate(load_scenario("paper-b", {"time.t_final": 1.0}))


@pytest.fixture(scope="module")
def other_run():
    return simulate(load_scenario("paper-b", {"time.t_final": 0.5}))


def snapshot(folder) -> dict:
    """Every file under ``folder`` (relative path -> bytes)."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def no_simulation(*args, **kwargs):
    raise AssertionError("the simulation ran before the output folder was checked")


# -- the folder is checked before any work ------------------------------------------


@pytest.mark.parametrize("command", ["run", "compare", "reproduce"])
def test_an_unwritable_out_is_refused_before_the_simulation(command, tmp_path, monkeypatch, capsys):
    """Reproducer: --out under a regular file was reported only after the whole run."""
    import formsim.outputs.report
    import formsim.studies.compare

    monkeypatch.setattr(SIMULATE, "simulate", no_simulation)
    monkeypatch.setattr(formsim.studies.compare, "compare", no_simulation)
    monkeypatch.setattr(formsim.outputs.report, "simulate", no_simulation)
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    scenario = tmp_path / "s.toml"
    scenario.write_text(short_text())
    args = {"run": [scenario], "compare": [scenario], "reproduce": []}[command]
    code, out, err = cli([command, *args, "--out", blocker / "out"], capsys)
    assert code == 2
    assert err.startswith("error: --out: cannot create") and err.count("\n") == 1, err
    assert "a-file" in err
    assert blocker.read_text() == "not a folder"


def test_a_folder_with_foreign_files_is_refused_without_force(tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    scenario = tmp_path / "s.toml"
    scenario.write_text(short_text())
    real = SIMULATE.simulate
    monkeypatch.setattr(SIMULATE, "simulate", no_simulation)
    code, _, err = cli(["run", scenario, "--out", out, "--no-plots"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "notes.txt" in err and "--force" in err
    assert snapshot(out) == {"notes.txt": b"mine"}
    monkeypatch.setattr(SIMULATE, "simulate", real)
    code, _, err = cli(["run", scenario, "--out", out, "--no-plots", "--force"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [
        "replay.html",
        "scenario.toml",
        "summary.json",
        "trajectory.csv",
        "trajectory.npz",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "s.toml"]


def test_the_working_folder_is_never_replaced(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for target in (".", tmp_path, tmp_path.parent):
        with pytest.raises(FormsimError, match=r"^--out: .* is the working folder or holds it"):
            FreshDir(target, ("*",), force=True)
    with pytest.raises(FormsimError, match="is a file, not a folder"):
        (tmp_path / "f").write_text("")
        FreshDir(tmp_path / "f")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


# -- replaced whole, or not at all ------------------------------------------------


def test_a_rerun_keeps_no_stale_figures(short_run, other_run, tmp_path):
    """Reproducer: a rerun with --no-plots kept the old PNG, SVG and GIF files beside
    the new summary.json."""
    out = tmp_path / "out"
    write_run(short_run, out, plots=False)
    for stale in ("paths.png", "paths.svg", "animation.gif"):  # what a plotted run left
        (out / stale).write_bytes(b"old figure")
    write_run(other_run, out, plots=False)
    assert sorted(p.name for p in out.iterdir()) == [
        "replay.html",
        "scenario.toml",
        "summary.json",
        "trajectory.csv",
        "trajectory.npz",
    ]
    assert json.loads((out / "summary.json").read_text("utf-8"))["t_final"] == pytest.approx(0.5)
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def enospc_midway(monkeypatch, after: int):
    """Make the ``after``-th file written by write_run fail half-way with ENOSPC."""
    calls = []

    def full_disk(path, data):
        calls.append(path)
        if len(calls) < after:
            return atomic_write(path, data)

        def half(f):
            f.write(b"the first half of the file")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        return atomic_write(path, half)

    monkeypatch.setattr(files, "atomic_write", full_disk)
    return calls


@pytest.mark.parametrize("after", [1, 2, 3, 4])
def test_a_full_disk_leaves_the_old_folder_intact(
    short_run, other_run, tmp_path, monkeypatch, after
):
    """Reproducer: on a full disk summary.json was the new run's while the trajectories
    and scenario.toml were the old run's, and a partial trajectory.csv.tmp stayed."""
    out = tmp_path / "out"
    write_run(short_run, out, plots=False)
    before = snapshot(out)
    calls = enospc_midway(monkeypatch, after)
    with pytest.raises(FormsimError, match=r"^out_dir: writing the outputs failed \(No space"):
        write_run(other_run, out, plots=False)
    assert len(calls) == after
    assert snapshot(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder or file


def test_a_full_disk_in_the_cli_exits_2_with_one_line(tmp_path, monkeypatch, capsys):
    scenario = tmp_path / "s.toml"
    scenario.write_text(short_text())
    out = tmp_path / "out"
    code, _, err = cli(["run", scenario, "--out", out, "--no-plots"], capsys)
    assert code == 0, err
    before = snapshot(out)
    enospc_midway(monkeypatch, 3)
    code, stdout, err = cli(["run", scenario, "--out", out, "--no-plots"], capsys)
    assert code == 2
    assert err == (
        f"error: --out: writing the outputs failed (No space left on device); {out} is "
        "unchanged and the new outputs were discarded\n"
    )
    assert snapshot(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "s.toml"]


def test_an_interrupted_write_removes_the_new_folder(short_run, tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_run(short_run, out, plots=False)
    before = snapshot(out)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(files, "write_trajectory_csv", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_run(short_run, out, plots=False)
    assert snapshot(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_a_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("old")
    real = os.rename

    def rename(src, dst):
        if str(src).endswith(".tmp"):  # the new folder into place
            raise OSError(errno.EXDEV, os.strerror(errno.EXDEV))
        return real(src, dst)

    fresh = FreshDir(out, ("summary.json",))
    (fresh.path / "summary.json").write_text("new")
    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(FormsimError, match="is unchanged"):
        fresh.commit()
    assert snapshot(out) == {"summary.json": b"old"}
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


# -- any name, in any language -------------------------------------------------------


def test_a_unicode_name_is_written_in_utf8(tmp_path):
    """Reproducer: a scenario named "café" simulated, then failed with
    UnicodeEncodeError, leaving an empty folder."""
    path = tmp_path / "s.toml"
    path.write_text(short_text(0.5, UNICODE_NAME), encoding="utf-8")
    r = simulate(load_scenario(str(path)))
    out = tmp_path / "out"
    write_run(r, out, plots=False)
    assert json.loads((out / "summary.json").read_bytes().decode("utf-8"))["scenario"] == (
        UNICODE_NAME
    )
    again = load_scenario(str(out / "scenario.toml"))
    assert again.name == UNICODE_NAME
    assert tomllib.loads((out / "scenario.toml").read_bytes().decode("utf-8"))["name"] == (
        UNICODE_NAME
    )


def ascii_env() -> dict:
    """A C locale with Python's UTF-8 fallbacks off: stdout and open() are ASCII."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONIOENCODING", "PYTHONUTF8")}
    env.update(LANG="C", LC_ALL="C", PYTHONCOERCECLOCALE="0", PYTHONUTF8="0")
    return env


def test_a_unicode_name_runs_and_prints_in_an_ascii_locale(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(short_text(0.5, UNICODE_NAME), encoding="utf-8")
    out = tmp_path / "out"
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "run", str(path), "--out", str(out), "--animate"],
        capture_output=True,
        env=ascii_env(),
        timeout=300,
    )
    assert res.returncode == 0, res.stderr.decode("utf-8", "replace")
    assert b"Traceback" not in res.stderr
    assert UNICODE_NAME.encode("utf-8") in res.stdout or b"\\u7de8" in res.stdout
    summary = json.loads((out / "summary.json").read_bytes().decode("utf-8"))
    assert summary["scenario"] == UNICODE_NAME
    assert (out / "paths.png").stat().st_size > 0 and (out / "animation.gif").stat().st_size > 0
    # the figure titles lack glyphs for 編隊 in the bundled font: one line says so
    warned = [line for line in res.stderr.decode("utf-8").splitlines() if "warning" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: the font lacks"), warned


def test_a_unicode_comparison_is_written(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(short_text(0.5, UNICODE_NAME), encoding="utf-8")
    out = tmp_path / "cmp"
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "compare", str(path), "--out", str(out)]
        + ["--protocols", "paper,linear-consensus", "--no-plots"],
        capture_output=True,
        env=ascii_env(),
        timeout=300,
    )
    assert res.returncode == 0, res.stderr.decode("utf-8", "replace")
    assert UNICODE_NAME in (out / "compare.md").read_bytes().decode("utf-8")


# -- one-line warnings ---------------------------------------------------------------


def test_cli_warnings_are_one_line_without_source(tmp_path):
    """Reproducer: a warning printed its Python file, line number and source line."""
    path = tmp_path / "s.toml"
    path.write_text(short_text())
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "validate", str(path), "--set"]
        + ["graph.adjacency=[[0,0,0,0],[1,0,0,0],[0,0,0,0],[0,0,1,0]]"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("warning: graph.adjacency: the graph has no directed spanning tree")
    assert ".py:" not in res.stderr


def test_main_restores_the_warning_printer(capsys):
    shown = warnings.showwarning
    main(["show", "paper-b"])
    assert warnings.showwarning is shown
    with pytest.raises(SystemExit):
        main(["show", "paper-z"])
    assert warnings.showwarning is shown
    capsys.readouterr()


# -- GIF options --------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, message",
    [
        (["--gif-size", "800by400"], "--gif-size: '800by400' must be WIDTHxHEIGHT in pixels"),
        (["--gif-size", "20x20"], "--gif-size (20x20) must be between 100 and 4000 pixels"),
        (["--gif-fps", "0"], "--gif-fps (0) must be >= 1"),
        (["--gif-trail", "-1"], "--gif-trail (-1) must be finite seconds, >= 0"),
        (["--gif-trail", "nan"], "--gif-trail (nan) must be finite seconds, >= 0"),
    ],
)
def test_gif_options_are_checked_before_the_run(args, message, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(SIMULATE, "simulate", no_simulation)
    code, _, err = cli(["run", "--out", tmp_path / "o", "--animate", *args], capsys)
    assert code == 2
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err
    assert not (tmp_path / "o").exists()


def test_gif_options_need_animate(tmp_path, capsys):
    code, _, err = cli(["run", "--out", tmp_path / "o", "--gif-fps", "10"], capsys)
    assert code == 2
    assert err == "error: --gif-fps: shapes animation.gif, so it needs --animate\n"


def test_gif_size_fps_and_trail_reach_the_gif(tmp_path, capsys):
    from PIL import Image

    scenario = tmp_path / "s.toml"
    scenario.write_text(short_text(2.0))
    out = tmp_path / "o"
    code, _, err = cli(
        ["run", scenario, "--out", out, "--no-plots", "--animate"]
        + ["--gif-size", "800x400", "--gif-fps", "10", "--gif-trail", "0.5"],
        capsys,
    )
    assert code == 0, err
    with Image.open(out / "animation.gif") as im:
        assert im.size == (800, 400)
        assert im.info["duration"] == 100  # ms per frame at 10 fps
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    assert last.shape == (400, 800, 3)


# -- small things ------------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-b", "octahedron-3d", "swarm-24", "saturated-crossing"])
def test_resolved_toml_writes_rows_and_round_trips(name, tmp_path):
    """Reproducer: the resolved scenario.toml printed one number per line."""
    from formsim.scenario import scenario_from_dict

    sc = load_scenario(name)
    text = sc.to_toml()
    lines = text.splitlines()
    assert not [ln for ln in lines if ln.strip().rstrip(",").replace(".", "").isdigit()]
    n = sc.n
    start = next(k for k, ln in enumerate(lines) if ln.startswith("positions = [["))
    assert all(ln.endswith(("],", "]]")) for ln in lines[start : start + n])
    assert lines[start + n - 1].endswith("]]")
    path = tmp_path / "s.toml"
    path.write_bytes(text.encode("utf-8"))
    again = load_scenario(str(path))
    assert again.to_toml() == text
    assert again.to_dict() == sc.to_dict()
    assert scenario_from_dict(tomllib.loads(text)).to_dict() == sc.to_dict()


def test_best_description_joins_two_sentences():
    """Reproducer: "... without a full stop Tuned by formsim tune ..."."""
    from types import SimpleNamespace

    from formsim.studies.tune.outputs import best_description

    base = load_scenario("paper-a")
    for desc, joined in [
        ("A square of four agents", "A square of four agents. Tuned by"),
        ("Ends with a stop.", "Ends with a stop. Tuned by"),
        ("", "Tuned by"),
    ]:
        problem = SimpleNamespace(
            scenario=SimpleNamespace(description=desc, name=base.name),
            samples=None,
            objective_label="convergence_time",
        )
        best = SimpleNamespace(params={"protocol.a": 2.0}, attrs={"runs": 1, "converged": 1})
        best.number, best.value = 3, 1.5
        text = best_description(problem, best, "study")
        assert text.startswith(joined), text


def test_formsim_list_cuts_descriptions_at_a_word_boundary():
    from formsim.cli.list_cmd import shorten

    text = "a grid of 24 agents crosses an obstacle field behind two leaders, then re-forms"
    cut = shorten(text, 40)
    assert len(cut) <= 40 and cut.endswith("…")
    assert text.startswith(cut[:-1]) and text[len(cut) - 1] == " "  # a whole word
    assert shorten("short", 40) == "short"


def test_a_deeply_nested_set_value_is_one_line(tmp_path):
    import subprocess
    import sys

    deep = "[" * 5000 + "1" + "]" * 5000
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "validate", "paper-b", "--set", f"time.dt={deep}"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [
        "error: --set time.dt: the value nests too deeply; give a number, string or row"
    ]
