"""``formsim compare``: one scenario under several protocols, tabulated on equal terms."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import click

from ..errors import FormsimError
from .options import (
    EXIT_EVENT,
    EXIT_OK,
    echo,
    force_option,
    fresh_out,
    load_with_sets,
    no_plots_option,
    out_option,
    parse_sets,
    progress_bar,
    set_option,
)

COMPARE_OUTPUTS = (
    "compare.csv",
    "compare.md",
    "compare.tex",
    "compare_runs.csv",
    "compare.html",
    "compare_*.png",
    "compare-*.toml",
    "tune-*",
)
"""The names ``write_comparison`` and the tuning studies write (formsim.studies.compare)."""

INIT_HELP = (
    "Initial-state distribution with --samples / --tune-samples, as formsim sweep's: "
    "perturb:SX[:SV] (default perturb:0.5:0.1), box:LO:HI[:VLO:VHI], around:W[:SV] or "
    "scenario."
)


@click.command()
@click.argument("scenario", default="paper-b-tracking")
@click.option(
    "--protocols",
    default="paper,linear-consensus,olfati-saber,paper+cbf",
    show_default=True,
    help="Comma-separated protocol names; the first is the reference of the paired table.",
)
@out_option("formsim-compare")
@set_option(help="Override a scenario key for every protocol (repeatable).")
@click.option(
    "--param",
    "params",
    multiple=True,
    metavar="PROTOCOL.KEY=VALUE",
    help="A per-protocol parameter, e.g. --param olfati-saber.d=3 or "
    "--param cbf.margin=0.2 or --param paper.a=5, or a user law's --param user.k=2 "
    "(repeatable). With --tune-each: the starting gains, and the values of what is not "
    "searched.",
)
@click.option(
    "--params-file",
    type=click.Path(dir_okay=False),
    default=None,
    help="A TOML file of per-protocol tables: [olfati-saber] d = 3.0 ...",
)
@click.option(
    "--samples",
    type=int,
    default=None,
    metavar="M",
    help="Run every protocol from the same M random initial states and report rates, "
    "medians and paired tests with intervals (default: one run from the scenario's state).",
)
@click.option(
    "--seed",
    type=int,
    default=None,
    metavar="S",
    help="Seed of the starts (and of the tuning studies; default 0).",
)
@click.option("--init", "init", default=None, metavar="SPEC", help=INIT_HELP)
@click.option(
    "--tune-each",
    type=int,
    default=None,
    metavar="N",
    help="Tune every protocol first with the same budget: N Optuna trials each, same "
    "objective and starts; the studies are kept under --out as tune-<protocol>/.",
)
@click.option(
    "--tune-param",
    "tune_params",
    multiple=True,
    metavar="PROTOCOL.KEY=SPEC",
    help="A search range replacing a protocol's default one, in formsim tune's --param "
    "syntax, e.g. --tune-param paper.a=log:1:50 or cbf.k0=log:1:20 (repeatable).",
)
@click.option(
    "--objective",
    default=None,
    metavar="NAME",
    help="What the tuning minimises, as formsim tune's --objective (default convergence_time).",
)
@click.option(
    "--tune-samples",
    type=int,
    default=None,
    metavar="K",
    help="Random starts per tuning trial (default: the scenario's own state).",
)
@click.option("--latex", is_flag=True, help="Also write compare.tex (booktabs tables).")
@click.option(
    "--no-html",
    is_flag=True,
    help="Skip compare.html, the runs replayed on one timeline (written without --samples).",
)
@no_plots_option()
@force_option()
def compare(
    scenario,
    protocols,
    out,
    sets,
    params,
    params_file,
    samples,
    seed,
    init,
    tune_each,
    tune_params,
    objective,
    tune_samples,
    latex,
    no_html,
    no_plots,
    force,
):
    """Run SCENARIO under several protocols and tabulate them on equal terms.

    \b
    Examples:
      formsim compare saturated-crossing --samples 20 --seed 1
      formsim compare saturated-crossing --tune-each 20 --tune-samples 2 --samples 8
    """
    from ..studies import compare as study

    names = study.parse_protocols(protocols)
    sc = load_with_sets(scenario, sets)
    per = parse_params(params, params_file)
    if objective is not None and tune_each is None:
        raise FormsimError("--objective", "is what the tuning minimises, so it needs --tune-each N")
    plain = samples is None and tune_each is None
    for flag, given in (("--seed", seed), ("--init", init), ("--tune-samples", tune_samples)):
        if plain and given is not None:
            needs = "--tune-each N" if flag == "--tune-samples" else "--samples M or --tune-each N"
            raise FormsimError(flag, f"needs {needs}")
    if plain and tune_params:
        raise FormsimError("--tune-param", "sets up the tuning, so it needs --tune-each N")
    with fresh_out(out, COMPARE_OUTPUTS, force) as tmp:
        if plain:
            results = study.compare(
                sc, names, per, progress=lambda name: progress_bar(sc.time.t_final, name)
            )
            comp = results
            statuses = [r.status for r in results.values()]
        else:
            comp = study.compare_study(
                sc,
                names,
                per,
                samples=samples,
                seed=seed,
                init=init,
                tune_each=tune_each,
                tune_params=tune_params,
                objective=objective or "convergence_time",
                tune_samples=tune_samples,
                out=Path(tmp),
                plots=not no_plots,
                progress=lambda name: progress_bar(sc.time.t_final, name),
                log=lambda line: echo(line, err=True),
            )
            if comp.results is not None:
                statuses = [r.status for r in comp.results.values()]
            else:
                statuses = [s for b in comp.batches.values() for s in b.status]
        rows = study.write_comparison(
            comp, Path(tmp), plots=not no_plots, latex=latex, html=not no_html
        )
    if plain or comp.results is not None:
        for line in study.table_lines(rows):
            echo(line)
    else:
        md = (Path(out) / "compare.md").read_text("utf-8")
        echo("## Results" + md.split("## Results", 1)[1].split("## Parameters", 1)[0].rstrip())
    html = not no_html and (plain or comp.results is not None)
    echo(f"written to {out}/compare.csv, compare.md" + (", compare.html" if html else ""))
    sys.exit(EXIT_OK if all(s == "ok" for s in statuses) else EXIT_EVENT)


def parse_params(items: tuple[str, ...], path: str | None) -> dict:
    """Per-protocol parameters ``{protocol: {name: value}}`` from ``--params-file`` and then
    ``--param PROTOCOL.KEY=VALUE`` (which wins), each name checked against the protocol's."""
    from ..protocols.build import PROTOCOL_OPTIONS

    out: dict = {}
    if path:
        try:
            data = tomllib.loads(Path(path).read_text("utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise FormsimError("--params-file", f"cannot read {path}: {exc}") from None
        for proto, table in data.items():
            if not isinstance(table, dict):
                raise FormsimError("--params-file", f"{proto} must be a table [{proto}]")
            out.setdefault(proto, {}).update(table)
    for key, value in parse_sets(items).items():
        proto, _, name = key.rpartition(".")
        out.setdefault(proto, {})[name] = value
    valid = {
        "paper": {"a", "beta", "gamma", "kernel"},
        **{k: set(v) for k, v in PROTOCOL_OPTIONS.items()},
    }
    for proto, table in out.items():
        if proto == "user":  # a user law's parameters: checked by name by the law
            continue
        if proto not in valid:
            raise FormsimError(
                "--param", f"unknown protocol {proto!r}; use one of {', '.join(sorted(valid))}"
            )
        for name in table:
            if name not in valid[proto]:
                raise FormsimError(
                    f"--param {proto}.{name}",
                    f"unknown parameter; valid: {', '.join(sorted(valid[proto]))}",
                )
    return out
