"""``formsim reproduce``: the paper's Examples A and B, as REPORT.md with figures."""

from __future__ import annotations

from pathlib import Path

import click

from .options import echo, force_option, out_option, progress_bar


@click.command()
@out_option("formsim-reproduce")
@force_option()
def reproduce(out, force):
    """Run the paper's Examples A and B and write REPORT.md with figures."""
    from ..outputs.report import write_report

    write_report(Path(out), progress=progress_bar, force=force, option="--out")
    echo(f"report written to {Path(out) / 'REPORT.md'}")
