"""The CLI package's shape: one lazily loaded module per command, light ``--help`` and ``run``.

Each check runs in a fresh interpreter, since what it measures is ``sys.modules``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import click
import pytest

import formsim.cli
from formsim.cli.root import COMMANDS

EVERY_COMMAND = {
    "bench",
    "compare",
    "list",
    "reproduce",
    "run",
    "sensitivity",
    "show",
    "sweep",
    "tune",
    "validate",
    "view",
}
HEAVY = ("optuna", "dask", "distributed", "matplotlib")
CLI_DIR = Path(formsim.cli.__file__).parent


def _call(*argv: str) -> dict:
    """Run ``formsim.cli.main(argv)`` in a fresh interpreter: its exit code, stdout and
    stderr, and the top-level packages and ``formsim.cli.*`` modules it imported."""
    code = f"""
import contextlib, io, json, sys
from formsim.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        main({list(argv)!r})
        rc = 0
    except SystemExit as exc:
        rc = exc.code
mods = sorted(sys.modules)
print(json.dumps({{
    "rc": rc,
    "stdout": out.getvalue(),
    "top": sorted({{m.split(".")[0] for m in mods}}),
    "cli": [m for m in mods if m.startswith("formsim.cli.")],
}}))
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    return {**json.loads(res.stdout.splitlines()[-1]), "stderr": res.stderr}


def _listed_commands(help_text: str) -> set[str]:
    section = help_text.split("Commands:\n", 1)[1]
    return {line.split()[0] for line in section.splitlines() if line.startswith("  ")}


def test_root_help_lists_every_command_and_imports_nothing_heavy():
    got = _call("--help")
    assert got["rc"] == 0
    assert _listed_commands(got["stdout"]) == EVERY_COMMAND
    assert not set(HEAVY) & set(got["top"]), got["top"]


def test_python_m_formsim_help_lists_every_command():
    res = subprocess.run(
        [sys.executable, "-m", "formsim", "--help"], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    assert _listed_commands(res.stdout) == EVERY_COMMAND


def test_every_command_module_is_in_the_table_and_loads():
    assert set(COMMANDS) == EVERY_COMMAND
    shared = {"__init__", "options", "root"}
    modules = {p.stem for p in CLI_DIR.glob("*.py")} - shared
    assert {target.partition(":")[0] for target in COMMANDS.values()} == modules
    ctx = click.Context(formsim.cli.cli)
    for name in sorted(EVERY_COMMAND):
        assert formsim.cli.cli.get_command(ctx, name).name == name


@pytest.mark.parametrize("name", sorted(EVERY_COMMAND))
def test_a_command_loads_only_its_own_module(name):
    got = _call(name, "--help")
    assert got["rc"] == 0
    assert f"Usage: formsim {name} " in got["stdout"]
    own = "formsim.cli." + COMMANDS[name].partition(":")[0]
    assert set(got["cli"]) == {"formsim.cli.options", "formsim.cli.root", own}
    assert not set(HEAVY) & set(got["top"]), got["top"]


def test_run_imports_neither_optuna_nor_dask(tmp_path):
    out = tmp_path / "out"
    got = _call("run", "paper-b", "--set", "time.t_final=0.5", "--no-plots", "--out", str(out))
    assert got["rc"] == 0
    assert (out / "summary.json").stat().st_size > 0
    assert not set(HEAVY) & set(got["top"]), got["top"]
    assert set(got["cli"]) == {"formsim.cli.options", "formsim.cli.root", "formsim.cli.run"}


def test_unknown_command_exits_2_without_loading_any_command():
    got = _call("nosuch")
    assert got["rc"] == 2
    assert got["stderr"] == "error: No such command 'nosuch'.\n"
    assert set(got["cli"]) == {"formsim.cli.options", "formsim.cli.root"}
