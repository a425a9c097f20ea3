"""``formsim validate``: load and check a scenario file without running it."""

from __future__ import annotations

import click

from .options import echo, load_with_sets, set_option


@click.command()
@click.argument("file")
@set_option()
def validate(file, sets):
    """Check a scenario file without running it."""
    sc = load_with_sets(file, sets)
    echo(
        f"{file}: ok ({sc.name}: {sc.n} agents in {sc.dim}-D, "
        f"{len(sc.obstacles)} obstacles, method {sc.time.method})"
    )
