"""The ``formsim sweep`` command (loaded by the ``formsim`` group when it is asked for).

Exit codes as for the rest of the CLI: 0 the sweep finished (runs that ended on an
event are results, not failures); 2 bad input, including a bad ``--grid`` spec or a
``--resume`` whose manifest does not match; 3 the sweep could not finish (a block
failed after its retries, the cluster was lost); 130 interrupted. Finished blocks are
always kept, so ``--resume`` continues after 3 or 130.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..errors import FormsimError
from .options import (
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    echo,
    no_plots_option,
    out_option,
    parse_sets,
    set_option,
)

GRID_HELP = (
    "Sweep a scenario key: KEY=START:STOP:COUNT (linear, inclusive), "
    "KEY=log:START:STOP:COUNT, or KEY=V1,V2,... (repeatable; the grid is the "
    "product)."
)
ZIP_HELP = (
    "Keys that advance together: --zip protocol.a=1,5 --zip protocol.beta=2,10 makes the "
    "settings (1, 2) and (5, 10) (equal lengths; values as for --grid and may repeat); "
    "combined with --grid as a product."
)
INIT_HELP = (
    "Initial-state distribution with --samples: perturb:SX[:SV] (scenario state "
    "plus Gaussian noise, m and m/s; default perturb:0.5:0.1), box:LO:HI[:VLO:VHI] "
    "(uniform positions), around:W[:SV] (formation plus uniform noise), or "
    "scenario."
)


@click.command(name="sweep")
@click.argument("scenario")
@click.option("--grid", "grids", multiple=True, metavar="KEY=VALUES", help=GRID_HELP)
@click.option("--zip", "zips", multiple=True, metavar="KEY=VALUES", help=ZIP_HELP)
@set_option(help="Override a scenario key at every point, e.g. --set time.t_final=5.")
@click.option(
    "--samples",
    type=int,
    default=None,
    metavar="N",
    help="Random initial states per grid point (default: one run per point "
    "from the scenario's own state).",
)
@click.option(
    "--seed", type=int, default=None, metavar="S", help="Master seed for --samples (default 0)."
)
@click.option("--init", "init", default=None, metavar="SPEC", help=INIT_HELP)
@click.option(
    "--independent",
    is_flag=True,
    help="Each grid point draws its own --samples starts (default: sample s is the same "
    "start at every point, common random numbers, and the points are compared pair by pair).",
)
@click.option(
    "--baseline",
    type=int,
    default=0,
    metavar="INDEX",
    help="The grid point the others are compared with in paired.csv (default 0).",
)
@click.option("--latex", is_flag=True, help="Also write summary.tex and paired.tex (booktabs).")
@click.option(
    "--workers",
    type=int,
    default=None,
    metavar="K",
    help="Local worker processes (default: the CPU count; 0 runs in this process without Dask).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Use a running Dask cluster, e.g. tcp://host:8786, instead of local workers.",
)
@click.option(
    "--block-size",
    type=int,
    default=None,
    metavar="N",
    help="Runs per task (default: at least 1000 runs or ~0.5 s of work).",
)
@out_option("formsim-sweep", help="Output directory.")
@click.option(
    "--resume", is_flag=True, help="Finish the sweep in --out: run only the blocks not yet written."
)
@no_plots_option(help="Skip the heatmaps.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no summary lines.")
def sweep(
    scenario,
    grids,
    zips,
    sets,
    samples,
    seed,
    init,
    independent,
    baseline,
    latex,
    workers,
    scheduler,
    block_size,
    out,
    resume,
    no_plots,
    quiet,
):
    """Run SCENARIO over a parameter grid, with Monte Carlo initial states.

    \b
    Examples:
      formsim sweep paper-a --grid protocol.a=0.5:5:10 --grid protocol.beta=1,5,15
      formsim sweep paper-b --grid protocol.gamma=log:0.1:10:5 --samples 100 --seed 1
      formsim sweep paper-b --zip protocol.a=1,5 --zip protocol.beta=2,10 --samples 50
      formsim sweep paper-b --samples 1000 --scheduler tcp://head:8786 --out mc
    """
    from ..studies.sweep import SweepError, parse_grid_option, parse_zip_option, run_sweep

    if samples is None:
        if seed is not None:
            raise FormsimError("--seed", "seeds random initial states, so it needs --samples N")
    axes = [parse_grid_option(g) for g in grids]
    zipped = [parse_zip_option(z) for z in zips]
    kwargs = {
        "zipped": zipped,
        "paired": not independent,
        "baseline": baseline,
        "latex": latex,
        "samples": samples,
        "seed": seed,
        "init": init,
        "sets": parse_sets(sets),
        "workers": workers,
        "scheduler": scheduler,
        "out": out,
        "resume": resume,
        "block_size": block_size,
        "progress": not quiet,
        "plots": not no_plots,
        "return_stats": True,
    }
    try:
        table, stats = run_sweep(scenario, axes, **kwargs)
    except SweepError as exc:
        echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INTERNAL)
    except KeyboardInterrupt:
        echo(
            f"interrupted: the finished blocks are saved in {out}/; rerun with --resume to finish",
            err=True,
        )
        sys.exit(EXIT_INTERRUPTED)
    if quiet:
        return
    n = table.num_rows
    echo(
        f"sweep {scenario}: {n} runs in {stats.n_blocks} blocks of "
        f"{stats.block_size} ({stats.blocks_computed} computed, "
        f"{stats.blocks_resumed} already done)"
    )
    for line in _summary_lines(table):
        echo(line)
    if stats.blocks_computed:
        rate = ""
        if stats.blocks_resumed == 0:
            rate = f", {n / max(stats.wall_s, 1e-9):.0f} runs/s"
        echo(
            f"  {stats.wall_s:.2f} s on {stats.workers or 1} worker(s) "
            f"(+{stats.setup_s:.2f} s to start){rate}"
        )
    written = "summary.md, summary.csv"
    for extra in ("paired.csv", "summary.html"):
        if (Path(out) / extra).exists():
            written += f", {extra}"
    echo(f"  results in {Path(out)}/ (parts/, manifest.json, {written})")


MAX_POINT_LINES = 12


def _summary_lines(table) -> list[str]:
    """All runs' success with its Wilson interval, outcomes and costs; then one line per
    grid point (up to 12)."""
    import numpy as np

    from ..metrics import METRICS
    from ..studies.stats import median_ci, wilson
    from ..studies.sweep import summarize

    n = table.num_rows
    outcome = table["outcome"].to_pylist()
    k = outcome.count("formed")
    eu, uu = METRICS["control_effort"].unit, METRICS["max_control"].unit

    def med(name):
        return median_ci([np.nan if v is None else v for v in table[name].to_pylist()]).text()

    lines = [
        f"  success (formed) {k}/{n}: {wilson(k, n).text('{:.1f}', 100.0)} %; "
        + ", ".join(f"{o} {outcome.count(o)}" for o in ("not formed", "trapped", "collision"))
        + f", diverged {outcome.count('diverged')}",
        f"  median control effort {med('control_effort')} {eu}; "
        f"median peak ‖u‖ {med('max_control')} {uu}",
    ]
    summ = summarize(table, [])
    rows = summ.to_pylist()
    if len(rows) > 1:
        for r in rows[:MAX_POINT_LINES]:
            succ = f"{r['success']}/{r['runs']}"
            lines.append(
                f"  point {r['point']}: success {succ} = {100 * r['success_rate']:.1f} % "
                f"[{100 * r['success_low']:.1f}, {100 * r['success_high']:.1f}]; "
                f"effort median {_num(r['control_effort_median'])} {eu}, "
                f"peak ‖u‖ median {_num(r['max_control_median'])} {uu}"
            )
        if len(rows) > MAX_POINT_LINES:
            lines.append(f"  ({len(rows) - MAX_POINT_LINES} more points in summary.md)")
    return lines


def _num(v) -> str:
    return "-" if v is None else f"{v:.4g}"
