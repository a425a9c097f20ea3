"""``formsim show``: print a built-in scenario's TOML."""

from __future__ import annotations

import click

from .options import echo


@click.command()
@click.argument("name")
def show(name):
    """Print a built-in scenario's TOML, to start your own from."""
    from ..scenario import builtin_text

    echo(builtin_text(name), nl=False)
