"""``formsim reproduce``: the paper's Examples A and B, as REPORT.md with figures."""

from __future__ import annotations

from pathlib import Path

import click

from .options import out_option, progress_bar


@click.command()
@out_option("formsim-reproduce")
def reproduce(out):
    """Run the paper's Examples A and B and write REPORT.md with figures."""
    from ..outputs.report import write_report

    path = write_report(Path(out), progress=progress_bar)
    click.echo(f"report written to {path}")
