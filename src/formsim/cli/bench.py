"""``formsim bench``: what users call, end to end, beside the kernel alone, as ratios.

Prints each case's figures and a summary table of every target (target, measured,
verdict, what limits it); ``--json`` writes every measured number
(:mod:`formsim.benchmarks.suite`).
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..errors import FormsimError
from .options import EXIT_EVENT, echo


@click.command()
@click.option(
    "--quick",
    is_flag=True,
    help="Small counts and few repeats (CI); the figures that use them say so.",
)
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also write every measured number to this file.",
)
@click.option(
    "--cases",
    default=None,
    help="Comma-separated cases to run (default: every case of formsim.benchmarks.suite).",
)
def bench(quick, json_path, cases):
    """Time simulate() end to end and the compiled kernels, against the targets."""
    import json

    from ..benchmarks.suite import CASES, run_all

    names = list(CASES) if cases is None else [c.strip() for c in cases.split(",") if c.strip()]
    for c in names:
        if c not in CASES:
            raise FormsimError("--cases", f"unknown case {c!r}; choose from {', '.join(CASES)}")
    res = run_all(quick=quick, cases=names, echo=click.echo)
    if json_path:
        from ..outputs.atomic import atomic_write

        text = json.dumps(res, indent=2, default=float, ensure_ascii=False) + "\n"
        atomic_write(Path(json_path), text.encode("utf-8"))
        echo(f"written to {json_path}")
    bad = [c for c, r in res["cases"].items() if not r.get("answers_match", True)]
    if bad:
        echo(f"answers differ in: {', '.join(bad)}", err=True)
        sys.exit(EXIT_EVENT)
