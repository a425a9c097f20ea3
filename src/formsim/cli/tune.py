"""The ``formsim tune`` command (loaded by the ``formsim`` group when it is asked for).

Exit codes: 0 the trials ran and a feasible best trial exists; 1 no trial is feasible
(every one ended on an event or broke a constraint; the outputs are written, without
``best.toml``); 2 bad input, including a bad ``--param`` and a ``--study`` made for
another problem; 3 a worker process failed; 130 interrupted. Finished trials stay in the
storage in every case, so rerunning the same command continues the study.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from ..errors import FormsimError
from .options import (
    EXIT_EVENT,
    EXIT_INTERNAL,
    EXIT_INTERRUPTED,
    EXIT_OK,
    echo,
    no_plots_option,
    out_option,
    parse_sets,
    set_option,
)

PARAM_HELP = (
    "A scenario key to search: KEY=log:LO:HI, KEY=LO:HI, KEY=int:LO:HI or "
    "KEY=V1,V2,... (repeatable)."
)
OBJECTIVE_HELP = (
    "convergence_time (failures penalised), formation_error (at t_final), "
    "control_effort (subject to convergence), or a weighted sum "
    "NAME=W,NAME=W."
)


@click.command(name="tune")
@click.argument("scenario")
@click.option("--param", "params", multiple=True, metavar="KEY=SPEC", help=PARAM_HELP)
@click.option(
    "--objective",
    default="convergence_time",
    show_default=True,
    metavar="NAME[=W,...]",
    help=OBJECTIVE_HELP,
)
@click.option(
    "--trials",
    type=int,
    default=50,
    show_default=True,
    metavar="N",
    help="Trials to add in this call (0: only rewrite the outputs).",
)
@click.option(
    "--samples",
    type=int,
    default=None,
    metavar="M",
    help="Seeded random initial states per trial, run as one batch (default: "
    "the scenario's own state).",
)
@click.option(
    "--seed",
    type=int,
    default=None,
    metavar="S",
    help="Seeds the initial states (with --samples) and the sampler (default 0).",
)
@click.option(
    "--init",
    "init",
    default=None,
    metavar="SPEC",
    help="Initial-state distribution with --samples, as for formsim sweep "
    "(default perturb:0.5:0.1).",
)
@click.option(
    "--statistic",
    default=None,
    metavar="STAT",
    help="Per-trial score over the samples: mean (default), median, max (worst "
    "case) or quantile:Q.",
)
@click.option(
    "--min-clearance",
    type=float,
    default=None,
    metavar="METRES",
    help="Constraint: the smallest obstacle clearance δ - r over every run must be at least this.",
)
@click.option(
    "--max-effort",
    type=float,
    default=None,
    metavar="E",
    help="Constraint: every run's control effort ∫ Σ‖u_i‖² dt (m²/s³) must be at most E.",
)
@click.option(
    "--max-peak-u",
    type=float,
    default=None,
    metavar="U",
    help="Constraint: the peak ‖u_i‖ (m/s²) over every run, agent and sample must be at most U.",
)
@set_option(help="Fix a scenario key for every trial, e.g. --set time.t_final=30.")
@click.option(
    "--storage",
    default=None,
    metavar="URL",
    help="Optuna storage: an SQLAlchemy URL (sqlite:///study.db, "
    "postgresql://user:pass@host/db) or journal:PATH (default: "
    "sqlite:///OUT/study.db).",
)
@click.option(
    "--study",
    "study",
    default=None,
    metavar="NAME",
    help="Study name in the storage (default: the scenario's name); an existing "
    "study made for the same problem continues.",
)
@click.option(
    "--workers",
    type=int,
    default=1,
    show_default=True,
    metavar="K",
    help="Worker processes running trials at once, sharing the storage.",
)
@click.option(
    "--method",
    type=click.Choice(["optuna", "gradient"]),
    default="optuna",
    show_default=True,
    help="optuna: Optuna's --sampler; gradient: Adam restarts on a smooth surrogate, "
    "by the JAX engine (needs formsim[jax]; float ranges of gains only).",
)
@click.option(
    "--sampler",
    type=click.Choice(["tpe", "random", "qmc"]),
    default=None,
    help="Optuna's sampler with --method optuna (default tpe).",
)
@click.option(
    "--restarts",
    type=int,
    default=None,
    metavar="R",
    help="With --method gradient: descents from seeded random starts, sharing --trials "
    "(default 4).",
)
@click.option(
    "--lr",
    type=float,
    default=None,
    metavar="LR",
    help="With --method gradient: Adam's learning rate in unit coordinates of each range "
    "(log ranges in log space; default 0.05).",
)
@out_option("formsim-tune", help="Output directory.")
@no_plots_option(help="Skip history.png and slice.png.")
@click.option(
    "--latex", is_flag=True, help="Also write top.tex, the table of the best trials (booktabs)."
)
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no table.")
def tune(
    scenario,
    params,
    objective,
    trials,
    samples,
    seed,
    init,
    statistic,
    min_clearance,
    max_effort,
    max_peak_u,
    sets,
    storage,
    study,
    workers,
    method,
    sampler,
    restarts,
    lr,
    out,
    no_plots,
    latex,
    quiet,
):
    """Search SCENARIO's gains with Optuna (or by gradients, --method gradient); the
    study persists in a database.

    \b
    Examples:
      formsim tune paper-a --param protocol.a=log:0.01:30 --param protocol.beta=log:0.1:100
      formsim tune paper-b --param protocol.gamma=log:0.1:100 --samples 16 --seed 1 \\
          --statistic max --min-clearance 0.2
      formsim tune octahedron-3d --param protocol.a=log:0.1:1000 --samples 8 \\
          --max-effort 1000 --max-peak-u 50 --latex
      formsim tune swarm-24 --param protocol.a=log:0.1:30 --storage \\
          postgresql://user:pass@db/optuna --study swarm --workers 4
      formsim tune octahedron-3d --param protocol.a=log:0.1:100 --param \\
          protocol.beta=log:0.1:100 --set time.method=rk4 --method gradient --trials 60
    """
    from ..studies.tune import TuneError, at_bounds, cost_text, success_text, top_table
    from ..studies.tune import tune as run_tune

    if not params:
        raise FormsimError(
            "--param", "give at least one search space, e.g. --param protocol.a=log:0.01:30"
        )
    kwargs = dict(
        objective=objective,
        trials=trials,
        samples=samples,
        seed=seed,
        init=init,
        statistic=statistic,
        min_clearance=min_clearance,
        max_effort=max_effort,
        max_peak_u=max_peak_u,
        sets=parse_sets(sets),
        storage=storage,
        study=study,
        workers=workers,
        sampler=sampler,
        method=method,
        restarts=restarts,
        lr=lr,
        out=out,
        progress=not quiet,
        plots=not no_plots,
        latex=latex,
    )
    try:
        res = run_tune(scenario, list(params), **kwargs)
    except TuneError as exc:
        echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INTERNAL)
    except KeyboardInterrupt as exc:
        res = exc.args[0] if exc.args else None
        n = f"{res.n_after} trials are" if res is not None else "the finished trials are"
        echo(
            f"interrupted: {n} saved in the study; rerun the same command to continue it", err=True
        )
        sys.exit(EXIT_INTERRUPTED)
    if not quiet:
        _report(res, top_table, at_bounds, success_text, cost_text)
    sys.exit(EXIT_OK if res.best is not None else EXIT_EVENT)


def _report(res, top_table, at_bounds, success_text, cost_text) -> None:
    p = res.problem
    recs = res.records
    added = res.n_after - res.n_before
    echo(
        f"study {res.study.study_name!r} in {res.storage}: {res.n_after} trials "
        f"({added} added in {res.wall_s:.1f} s, {res.n_before} before)"
    )
    echo(
        f"  objective {p.objective_label} ({p.statistic.text()} over "
        f"{p.runs_per_trial} run(s) per trial); constraints: "
        f"{', '.join(p.constraint_names)}"
    )
    failed = sum(r.state == "FAIL" for r in recs)
    feas = sum(r.feasible for r in recs)
    echo(f"  {feas} feasible, {len(recs) - feas - failed} infeasible, {failed} failed")
    if res.method == "gradient":
        echo(f"  gradient: {res.surrogate_runs} value_and_grad runs in this call")
    for line in top_table(p, recs, 5):
        echo("  " + line)
    if res.best is None:
        echo("  no feasible trial: no best.toml written")
    else:
        b = res.best
        echo(
            f"  best: trial {b.number}, value {b.value:.6g}, converged in "
            f"{b.attrs.get('converged')}/{b.attrs.get('runs')} runs; "
            f"{success_text(b.attrs)}; {cost_text(b.attrs)}"
        )
        for msg in at_bounds(p, b):
            echo(f"  note: {msg}")
        if not b.converged_all:
            echo(
                "  warning: no feasible trial converged in every run; best.toml holds "
                "the least bad gains, not working ones"
            )
    echo(f"  outputs in {Path(res.files[0]).parent}/ ({', '.join(f.name for f in res.files)})")
