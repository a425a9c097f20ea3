"""``formsim run``: simulate one scenario, write its outputs and print its metrics."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .options import (
    EXIT_EVENT,
    EXIT_OK,
    load_with_sets,
    no_plots_option,
    out_option,
    progress_bar,
    set_option,
)


@click.command()
@click.argument("scenario", default="paper-b")
@out_option("formsim-out", help="Output directory.")
@set_option(help="Override a scenario key, e.g. --set time.rtol=1e-10 (repeatable).")
@no_plots_option(help="Skip the figures.")
@click.option("--animate", is_flag=True, help="Also write animation.gif.")
def run(scenario, out, sets, no_plots, animate):
    """Simulate SCENARIO (a built-in name or a .toml path; default paper-b)."""
    sc = load_with_sets(scenario, sets)
    result = run_one(sc, Path(out), not no_plots, animate)
    sys.exit(EXIT_OK if result.status == "ok" else EXIT_EVENT)


def run_one(sc, out: Path, plots: bool, animate: bool, quiet: bool = False):
    """Simulate the scenario ``sc``, write its outputs to ``out`` and, unless ``quiet``,
    print its metrics, one per line with units; returns the :class:`~formsim.Result`."""
    from ..outputs.files import write_run
    from ..simulate import simulate

    with progress_bar(sc.time.t_final, f"simulating {sc.name}") as update:
        result = simulate(sc, progress=update)
    write_run(result, out, plots=plots, animate=animate)
    if not quiet:
        m = result.metrics
        conv = m["convergence_time"]
        click.echo(f"{sc.name}: {result.status}: {result.message}")
        click.echo(f"  formation_error       {m['formation_error']:.6g} m")
        click.echo(f"  velocity_disagreement {m['velocity_disagreement']:.6g} m/s")
        click.echo(f"  convergence_time      {'never' if conv is None else f'{conv:.3f} s'}")
        if m["min_obstacle_clearance"]:
            clear = ", ".join(f"{c:.4g}" for c in m["min_obstacle_clearance"])
            click.echo(f"  min_obstacle_clearance [{clear}] m")
        claims = " ".join(
            f"{k}={'yes' if c['holds'] else 'no'}" + ("" if c["tested"] else "(vacuous)")
            for k, c in m["claims"].items()
        )
        click.echo(f"  claims                {claims}")
        st = result.stats
        note = {
            "compiled": " (includes compiling the numba kernels: a first run)",
            "loaded": " (includes loading the compiled kernels from numba's cache)",
        }.get(st.get("compiled"), "")
        click.echo(
            f"  solver {st['method']} ({st['backend']}): {st['nsteps']} steps, "
            f"{st['nfev']} evaluations, wall {st['wall_time']:.3f} s{note}"
        )
        click.echo(f"  outputs in {out}/")
    return result
