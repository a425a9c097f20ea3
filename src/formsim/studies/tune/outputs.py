"""The files of a study: ``best.toml``, ``trials.csv``, ``summary.md`` and the figures.

Every file is rewritten whole from the storage after each call of :func:`formsim.studies.tune.tune`
(:func:`formsim.outputs.atomic.atomic_write`), so it always describes every trial in
the study, whichever process ran them.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ...metrics import METRICS
from ...outputs.atomic import atomic_write
from .objective import TRIAL_METRICS
from .problem import TuneProblem
from .records import TrialRecord

__all__ = [
    "write_outputs",
    "best_description",
    "at_bounds",
    "top_table",
    "summary_lines",
]


def _fmt(v, digits: int = 4) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def best_description(problem: TuneProblem, best: TrialRecord, study_name: str) -> str:
    sc = problem.scenario
    gains = ", ".join(f"{k} = {v!r}" for k, v in best.params.items())
    runs = best.attrs.get("runs", 1)
    over = (
        f"over {runs} seeded initial states ({problem.statistic.text()}, init "
        f"{problem.init.text()}, seed {problem.seed})"
        if problem.samples
        else "from the scenario's own initial state"
    )
    first = sc.description.strip()
    if first and first[-1] not in ".!?":  # two sentences, not one run-on
        first += "."
    return (
        f"{first} Tuned by formsim tune (study {study_name!r}, "
        f"trial {best.number}): {gains}; objective {problem.objective_label} = "
        f"{best.value:.6g} {over}; converged in {best.attrs.get('converged')}/{runs} "
        "runs."
    ).strip()


def _columns(problem: TuneProblem) -> list[str]:
    cols = [
        "number",
        "state",
        "value",
        "feasible",
        *(p.key for p in problem.params),
        "runs",
        "converged",
        "collisions",
        "diverged",
    ]
    for k in TRIAL_METRICS:
        cols += [f"{k}_mean", f"{k}_max"]
    cols += [
        "min_clearance",
        *(f"constraint_{c}" for c in problem.constraint_names),
        "started",
        "duration_s",
        "error",
    ]
    return cols


def _row(r: TrialRecord, problem: TuneProblem) -> dict:
    row: dict[str, Any] = {
        "number": r.number,
        "state": r.state,
        "value": r.value,
        "feasible": r.feasible,
    }
    for p in problem.params:
        row[p.key] = r.params.get(p.key)
    a = r.attrs
    for k in ("runs", "converged", "collisions", "diverged"):
        row[k] = a.get(k)
    for k in TRIAL_METRICS:
        s = a.get(k) or {}
        row[f"{k}_mean"], row[f"{k}_max"] = s.get("mean"), s.get("max")
    row["min_clearance"] = a.get("min_clearance")
    for name, c in zip(problem.constraint_names, r.constraints, strict=False):
        row[f"constraint_{name}"] = c
    row["started"], row["duration_s"], row["error"] = r.started, r.duration_s, r.error
    return row


def write_outputs(
    study,
    problem: TuneProblem,
    records: Sequence[TrialRecord],
    best: TrialRecord | None,
    out,
    spec: str,
    *,
    plots: bool = True,
) -> list[Path]:
    """Write ``best.toml`` (if a trial is feasible), ``trials.csv``, ``summary.md`` and,
    with ``plots``, ``history.png`` and ``slice.png`` into ``out``."""
    out = Path(out)
    files = []
    if best is not None:
        sc = problem.scenario_for(best.params)
        sc = replace(sc, description=best_description(problem, best, study.study_name))
        text = sc.to_toml()
        atomic_write(out / "best.toml", text.encode())
        files.append(out / "best.toml")
    else:
        (out / "best.toml").unlink(missing_ok=True)
    cols = _columns(problem)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow(
            {
                k: ("" if v is None else (repr(v) if isinstance(v, float) else v))
                for k, v in _row(r, problem).items()
            }
        )
    data = buf.getvalue().encode()
    atomic_write(out / "trials.csv", data)
    files.append(out / "trials.csv")
    if plots:
        from .figures import tuning_history, tuning_slice

        done = [r for r in records if r.value is not None]
        if done:
            for fname, draw in (("history.png", tuning_history), ("slice.png", tuning_slice)):
                fig = draw(problem, done, best, study.study_name)
                atomic_write(out / fname, lambda f, fig=fig: fig.savefig(f, format="png", dpi=110))
                files.append(out / fname)
    text = "\n".join(summary_lines(problem, records, best, study.study_name, spec)) + "\n"
    atomic_write(out / "summary.md", text.encode())
    files.append(out / "summary.md")
    return files


def at_bounds(problem: TuneProblem, best: TrialRecord | None, share: float = 0.02) -> list[str]:
    """Messages for searched keys whose best value lies within ``share`` of its range's
    ends (measured in log space for log ranges): the optimum may lie outside."""
    if best is None:
        return []
    out = []
    for p in problem.params:
        if p.kind == "choice" or p.key not in best.params:
            continue
        v = best.params[p.key]
        lo, hi, x = (np.log(p.low), np.log(p.high), np.log(v)) if p.log else (p.low, p.high, v)
        frac = (x - lo) / (hi - lo)
        if frac <= share or frac >= 1 - share:
            end = "lower" if frac <= share else "upper"
            out.append(
                f"the best {p.key} ({v:.4g}) is at the {end} end of its range "
                f"{p.text()}; the optimum may lie outside it, so widen the range"
            )
    return out


def top_table(problem: TuneProblem, records: Sequence[TrialRecord], k: int = 5) -> list[str]:
    """A markdown table of the ``k`` best feasible trials."""
    ok = sorted(
        (r for r in records if r.feasible and r.value is not None),
        key=lambda r: (r.value, r.number),
    )[:k]
    head = [
        "rank",
        "trial",
        "value",
        *(p.key for p in problem.params),
        "converged",
        f"conv. time mean ({METRICS['convergence_time'].unit})",
        f"formation error mean ({METRICS['formation_error'].unit})",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, r in enumerate(ok, 1):
        a = r.attrs
        cells = [
            i,
            r.number,
            _fmt(r.value),
            *(_fmt(r.params.get(p.key)) for p in problem.params),
            f"{a.get('converged')}/{a.get('runs')}",
            _fmt((a.get("convergence_time") or {}).get("mean")),
            _fmt((a.get("formation_error") or {}).get("mean")),
        ]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return lines


def summary_lines(problem: TuneProblem, records, best, study_name: str, spec: str) -> list[str]:
    states = [r.state for r in records]
    n_feas = sum(r.feasible for r in records)
    n_conv = sum(r.converged_all for r in records if r.state == "COMPLETE")
    lines = [
        f"# Tuning study `{study_name}`: {problem.source}",
        "",
        f"- storage `{spec}`",
        f"- objective `{problem.objective_label}`, statistic `{problem.statistic.text()}`"
        f" over {problem.runs_per_trial} run(s) per trial"
        + (
            f" (init `{problem.init.text()}`, seed {problem.seed})"
            if problem.samples
            else " (the scenario's own initial state)"
        ),
        f"- constraints: {', '.join(problem.constraint_names)} (feasible when <= 0)",
    ]
    for p in problem.params:
        lines.append(f"- `{p.key}` in `{p.text()}`")
    lines += [
        f"- {len(records)} trials: {states.count('COMPLETE')} complete, "
        f"{states.count('FAIL')} failed, {states.count('RUNNING')} running; "
        f"{n_feas} feasible; {n_conv} converged in every run",
        "",
    ]
    if best is None:
        lines.append("No trial is feasible, so no `best.toml` was written.")
    else:
        a = best.attrs
        lines.append(
            f"Best: trial {best.number}, value {best.value:.6g}, converged in "
            f"{a.get('converged')}/{a.get('runs')} runs; "
            + ", ".join(f"`{k}` = {v!r}" for k, v in best.params.items())
            + ". Written to `best.toml`."
        )
        for msg in at_bounds(problem, best):
            lines += ["", f"Note: {msg}."]
        if not best.converged_all:
            lines.append("")
            lines.append(
                "**No feasible trial converged in every run**: the best is the "
                "least bad, not a working set of gains."
            )
    lines += ["", *top_table(problem, records, 10)]
    errors = [r for r in records if r.error]
    if errors:
        lines += ["", f"{len(errors)} trials failed on invalid input; first: {errors[0].error}"]
    return lines
