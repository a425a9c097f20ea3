"""``formsim list``: the built-in scenarios, one line each (a module named ``list``
would shadow the builtin inside this package)."""

from __future__ import annotations

import click

from .options import echo


@click.command(name="list")
def list_():
    """List the built-in scenarios."""
    from ..scenario import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        first = " ".join(sc.description.split(". ")[0].split())
        echo(
            f"{name:18s} {sc.n:3d} agents, {sc.dim}-D, {len(sc.obstacles)} obstacles. "
            f"{shorten(first, 70)}"
        )


def shorten(text: str, width: int) -> str:
    """``text`` cut at a word boundary to at most ``width`` characters, with an ellipsis."""
    if len(text) <= width:
        return text
    cut = text[: width - 1].rsplit(" ", 1)[0].rstrip(" ,;:(")
    return cut + "…"
