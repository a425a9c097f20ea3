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
INIT_HELP = (
    "Initial-state distribution with --samples: perturb:SX[:SV] (scenario state "
    "plus Gaussian noise, m and m/s; default perturb:0.5:0.1), box:LO:HI[:VLO:VHI] "
    "(uniform positions), around:W[:SV] (formation plus uniform noise), or "
    "scenario."
)


@click.command(name="sweep")
@click.argument("scenario")
@click.option("--grid", "grids", multiple=True, metavar="KEY=VALUES", help=GRID_HELP)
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
    sets,
    samples,
    seed,
    init,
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
      formsim sweep paper-b --samples 1000 --scheduler tcp://head:8786 --out mc
    """
    from ..studies.sweep import SweepError, parse_grid_option, run_sweep

    if samples is None:
        if seed is not None:
            raise FormsimError("--seed", "seeds random initial states, so it needs --samples N")
    axes = [parse_grid_option(g) for g in grids]
    kwargs = {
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
    success = table["success"].to_numpy(zero_copy_only=False)
    status = table["status"].to_pylist()
    n = table.num_rows
    echo(
        f"sweep {scenario}: {n} runs in {stats.n_blocks} blocks of "
        f"{stats.block_size} ({stats.blocks_computed} computed, "
        f"{stats.blocks_resumed} already done)"
    )
    echo(
        f"  success {int(success.sum())}/{n} ({100 * success.mean():.1f} %); "
        f"collisions {status.count('collision')}, diverged {status.count('diverged')}"
    )
    if stats.blocks_computed:
        rate = ""
        if stats.blocks_resumed == 0:
            rate = f", {n / max(stats.wall_s, 1e-9):.0f} runs/s"
        echo(
            f"  {stats.wall_s:.2f} s on {stats.workers or 1} worker(s) "
            f"(+{stats.setup_s:.2f} s to start){rate}"
        )
    echo(f"  results in {Path(out)}/ (parts/, manifest.json, summary.md, summary.csv)")
