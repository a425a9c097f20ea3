"""``formsim view``: build the interactive replay page of an existing run."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .options import EXIT_OK, echo


@click.command()
@click.argument("path", type=click.Path(), default="formsim-out")
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    default=None,
    help="Where to write the page (default: replay.html in the run's folder).",
)
def view(path, out):
    """Build replay.html from PATH, an output folder of 'formsim run' or its
    trajectory.npz (default formsim-out), and print where it is.

    The page is one file that works offline: open it in a browser.
    """
    from ..outputs.replay import view_path

    target = view_path(Path(path), out)
    size = target.stat().st_size
    echo(f"replay written to {target} ({size / 1e6:.2f} MB); open it in a browser")
    sys.exit(EXIT_OK)
