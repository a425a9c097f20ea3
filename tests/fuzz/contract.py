"""The fuzz contract: what ``formsim validate`` and ``formsim run`` must answer to any file.

For every case, both commands run in subprocesses, each under a time budget and an
address-space limit (so that a file that makes formsim allocate without bound ends in a
``MemoryError`` instead of taking the shared machine down). The answer is correct when

* ``run`` exits 0 or 1 and its ``summary.json`` parses with a strict JSON parser (no
  ``NaN``, ``Infinity`` or overflowing literal) and ``trajectory.csv`` holds no ``inf``
  or ``nan``; or
* a command exits 2 with exactly one visible stderr line, at most
  :data:`MAX_LINE` characters, that names the key (:func:`names_key`);

and neither command exits 3 or runs past its budget, ``validate`` and ``run`` agree
(``validate`` exits 0 exactly when ``run`` does not exit 2), and an input the case marks
invalid (``expect="reject"``) is refused. :func:`check` returns a :class:`Verdict`
whose :attr:`~Verdict.outcome` is the worst violation, in the order of :data:`OUTCOMES`.
When ``validate`` runs past its budget, ``run`` is not tried: it loads the file alike.
The campaign may also skip ``run`` after a ``validate`` exit 2 for a share of the cases
(``--run-rejected-every``), to spare time.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .mutations import Case, materialize

__all__ = ["Budget", "Verdict", "OUTCOMES", "PASSING", "check", "names_key", "visible_lines"]

#: Outcomes, worst first, with the wording of the issue's table.
OUTCOMES = {
    "timeout": "no answer within the time budget",
    "other-exit": "another exit status (a signal, a crash)",
    "exit-3": "exit 3 'internal error ... please report'",
    "non-finite-output": "finished run wrote Infinity/NaN (summary.json, trajectory.csv)",
    "disagree": "validate and run disagree (validate ok <=> run does not exit 2)",
    "invalid-accepted": "an invalid input accepted (exit 0 or 1)",
    "exit-2-unclear": "exit 2 but the message names the wrong key or is not one line",
    "exit-2-clear": "exit 2 with a clear one-line message naming the key",
    "exit-0-1": "exit 0 or 1 with finite outputs",
}
PASSING = ("exit-2-clear", "exit-0-1")

#: Longest stderr line that still counts as a clear one-line message (characters).
MAX_LINE = 500

# Run formsim with an address-space limit set in the child itself (no preexec_fn, which
# is unsafe with the campaign's threads).
_LAUNCH = (
    "import resource, runpy, sys\n"
    "lim = int(sys.argv[1])\n"
    "resource.setrlimit(resource.RLIMIT_AS, (lim, lim))\n"
    "sys.argv = ['formsim', *sys.argv[2:]]\n"
    "runpy.run_module('formsim', run_name='__main__', alter_sys=True)\n"
)


@dataclass(frozen=True)
class Budget:
    """Limits per command: wall-clock seconds, and address space in MiB."""

    validate_s: float = 10.0
    run_s: float = 30.0
    memory_mb: int = 4096


@dataclass
class Call:
    """One CLI command: exit status (``None``: killed at the budget), seconds, output."""

    args: list[str]
    rc: int | None
    seconds: float
    stdout: str
    stderr: str


@dataclass
class Verdict:
    """The judged answer to one case."""

    case: Case
    outcome: str
    violations: list[str] = field(default_factory=list)
    validate: Call | None = None
    run: Call | None = None  # None: not run, because validate ran past its budget
    line: str = ""

    @property
    def ok(self) -> bool:
        return self.outcome in PASSING

    def explain(self) -> str:
        calls = [c for c in (self.validate, self.run) if c is not None]
        rcs = ", ".join(f"{c.args[0]}: rc={c.rc} in {c.seconds:.1f} s" for c in calls)
        return (
            f"{self.case.name}\n  outcome: {OUTCOMES[self.outcome]}\n  {rcs}\n"
            + "".join(f"  - {v}\n" for v in self.violations)
            + (f"  stderr: {self.line}\n" if self.line else "")
        )


def _env() -> dict:
    env = dict(os.environ)
    # One BLAS thread per child: the campaign runs several children on a shared machine.
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("FORMSIM_DEBUG", None)
    return env


def call_cli(args: list[str], cwd: Path, timeout: float, memory_mb: int) -> Call:
    """Run ``formsim ARGS`` in ``cwd``; kill its process group at ``timeout`` seconds."""
    cmd = [sys.executable, "-c", _LAUNCH, str(memory_mb * 2**20), *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        env=_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
        rc: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        rc = None
    seconds = time.perf_counter() - t0
    return Call(args, rc, seconds, out.decode("utf-8", "replace"), err.decode("utf-8", "replace"))


def visible_lines(stderr: str) -> list[str]:
    """The non-blank lines a terminal would show (text after a line's last ``\\r``)."""
    lines = (seg.rsplit("\r", 1)[-1] for seg in stderr.split("\n"))
    return [line for line in lines if line.strip()]


def names_key(line: str, keys) -> bool:
    """Whether ``line`` names one of ``keys``.

    ``"obstacles[1].radius"`` is named by that text, or by its parent
    (``"obstacles[1]"``) together with its last part as a word (``radius``), as in
    ``time.dt (0.01) must not exceed t_final`` for ``time.t_final``.
    """
    for key in keys:
        if key and key in line:
            return True
        parent, dot, leaf = key.rpartition(".")
        if dot and parent in line and re.search(rf"(?<![\w.]){re.escape(leaf)}(?!\w)", line):
            return True
        if not dot and re.search(rf"(?<![\w.]){re.escape(key)}(?!\w)", line):
            return True
    return False


def _strict_float(text: str) -> float:
    value = float(text)
    if value in (float("inf"), float("-inf")):
        raise ValueError(f"number {text} overflows to infinity")
    return value


def _reject_constant(name: str):
    raise ValueError(f"non-standard JSON constant {name}")


_NONFINITE_CSV = re.compile(r"(?i)(?<![a-z])[-+]?(inf|nan)")


def check_outputs(out: Path) -> list[str]:
    """Violations in a finished run's outputs (missing files, non-finite values)."""
    problems = []
    summary = out / "summary.json"
    if not summary.is_file():
        problems.append("run exited 0/1 but wrote no summary.json")
    else:
        try:
            json.loads(
                summary.read_text("utf-8"),
                parse_constant=_reject_constant,
                parse_float=_strict_float,
            )
        except ValueError as exc:
            problems.append(f"summary.json is not strict JSON: {str(exc)[:200]}")
    csv = out / "trajectory.csv"
    if not csv.is_file():
        problems.append("run exited 0/1 but wrote no trajectory.csv")
    else:
        with open(csv, encoding="utf-8", errors="replace") as fh:
            for lineno, row in enumerate(fh, 1):
                m = _NONFINITE_CSV.search(row)
                if m:
                    problems.append(f"trajectory.csv line {lineno} holds {m.group(0)!r}")
                    break
    return problems


def _message_problem(call: Call, keys) -> tuple[str | None, str]:
    """``(problem or None, the line)`` for a command that exited 2."""
    lines = visible_lines(call.stderr)
    if len(lines) != 1:
        first = lines[0] if lines else ""
        return f"{call.args[0]}: exit 2 with {len(lines)} stderr lines", first[:MAX_LINE]
    line = lines[0]
    if len(line) > MAX_LINE:
        return f"{call.args[0]}: exit 2 with a {len(line)}-character line", line[:MAX_LINE]
    if not names_key(line, keys):
        return f"{call.args[0]}: exit 2 but the message names none of {list(keys)}", line
    return None, line


def _last_line(call: Call | None) -> str:
    if call is None:
        return ""
    lines = visible_lines(call.stderr)
    return lines[-1][:MAX_LINE] if lines else ""


def check(
    case: Case,
    folder: Path,
    budget: Budget | None = None,
    *,
    keep: bool = False,
    run: bool = True,
    run_after_reject: bool = True,
) -> Verdict:
    """Run ``validate`` then ``run`` on ``case`` in ``folder`` and judge the answers.

    Parameters
    ----------
    case, folder
        The case, and an empty folder to put its file and outputs in.
    budget
        Time and memory limits (default :class:`Budget`).
    keep
        Keep the folder (file and outputs) instead of deleting it.
    run
        ``False``: check ``validate`` alone (exit 0, or exit 2 with a one-line
        message naming the key; exit 2 if the case is invalid).
    run_after_reject
        ``False``: skip ``run`` when ``validate`` exits 2 (both load the file through
        the same code, so this only spares time; agreement is then not checked).
    """
    budget = budget or Budget()
    folder = Path(folder)
    arg, cwd, fname = materialize(case, folder)
    keys = tuple(fname if k == "{file}" else k for k in case.keys)
    out = folder / "out"
    found: set[str] = set()
    violations: list[str] = []
    try:
        v = call_cli(["validate", arg], cwd, budget.validate_s, budget.memory_mb)
        r = None
        # After a validate hang, run (which loads the file alike) would hang too.
        if run and v.rc is not None and (run_after_reject or v.rc != 2):
            run_args = ["run", arg, "--out", str(out), "--no-plots"]
            r = call_cli(run_args, cwd, budget.run_s, budget.memory_mb)
        line = ""
        for call, limit in ((v, budget.validate_s), (r, budget.run_s)):
            if call is None:
                continue
            name = call.args[0]
            if call.rc is None:
                found.add("timeout")
                violations.append(f"{name}: no answer within {limit:g} s")
            elif call.rc == 3:
                found.add("exit-3")
                violations.append(f"{name}: exit 3")
                line = line or _last_line(call)
            elif call.rc == 2:
                problem, msg = _message_problem(call, keys)
                line = line or msg
                if problem:
                    found.add("exit-2-unclear")
                    violations.append(problem)
            elif call.rc not in (0, 1) or (name == "validate" and call.rc == 1):
                found.add("other-exit")
                violations.append(f"{name}: exit status {call.rc}")
                line = line or _last_line(call)
        if r is not None and r.rc in (0, 1):
            problems = check_outputs(out)
            if problems:
                found.add("non-finite-output")
                violations += problems
            if case.expect == "reject":
                found.add("invalid-accepted")
                violations.append(f"run: exit {r.rc} on an invalid input (validate: rc={v.rc})")
        if r is not None and v.rc in (0, 2) and r.rc in (0, 1, 2) and (v.rc == 0) == (r.rc == 2):
            found.add("disagree")
            violations.append(f"validate rc={v.rc} but run rc={r.rc}")
            line = line or _last_line(r if r.rc == 2 else v)
        if not run and v.rc == 0 and case.expect == "reject":
            found.add("invalid-accepted")
            violations.append("validate: exit 0 on an invalid input")
        if not found:
            found.add("exit-2-clear" if (r or v).rc == 2 else "exit-0-1")
        outcome = next(o for o in OUTCOMES if o in found)
        return Verdict(case, outcome, violations, v, r, line)
    finally:
        if not keep:
            _remove(folder)


def _remove(folder: Path) -> None:
    """Delete a case's folder, FIFOs and dangling symlinks included."""
    shutil.rmtree(folder, ignore_errors=True)
