"""The ``formsim`` command.

Exit codes: 0 ok; 1 a run ended on an event (collision or divergence), after its
outputs were written; 2 bad input (one line on stderr, no traceback); 3 an
internal error (one line; set ``FORMSIM_DEBUG=1`` for the traceback).
"""

from __future__ import annotations

import os
import sys
import tomllib
from contextlib import contextmanager
from pathlib import Path

import click

from ..errors import FormsimError

EXIT_OK, EXIT_EVENT, EXIT_INPUT, EXIT_INTERNAL = 0, 1, 2, 3


def _parse_sets(items: tuple[str, ...]) -> dict:
    """``KEY=VALUE`` pairs; VALUE is read as a TOML value, else taken as a string."""
    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise FormsimError("--set", f"{item!r} must look like KEY=VALUE, e.g. time.rtol=1e-10")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[key.strip()] = value
    return out


@contextmanager
def _progress(total: float, label: str):
    """A progress bar over simulated time that appears only after about a second."""
    from tqdm import tqdm

    bar = tqdm(
        total=round(total, 6),
        desc=label,
        unit="s sim",
        delay=1.0,
        leave=False,
        file=sys.stderr,
        bar_format="{desc}: {percentage:3.0f}%|{bar}| "
        "{n:.1f}/{total:.1f} s [{elapsed}<{remaining}]",
    )
    last = [0.0]

    def update(t: float) -> None:
        bar.update(t - last[0])
        last[0] = t

    try:
        yield update
    finally:
        bar.close()


def _load(scenario: str, sets: tuple[str, ...]):
    from ..scenario import load_scenario

    return load_scenario(scenario, _parse_sets(sets))


def _run_one(sc, out: Path, plots: bool, animate: bool, quiet: bool = False):
    from ..outputs.files import write_run
    from ..simulate import simulate

    with _progress(sc.time.t_final, f"simulating {sc.name}") as update:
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


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="formsim")
def cli():
    """formsim: formation control with obstacle avoidance (Wang & Li 2020), simulated exactly."""


@cli.command()
@click.argument("scenario", default="paper-b")
@click.option(
    "--out",
    "out",
    type=click.Path(file_okay=False),
    default="formsim-out",
    show_default=True,
    help="Output directory.",
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a scenario key, e.g. --set time.rtol=1e-10 (repeatable).",
)
@click.option("--no-plots", is_flag=True, help="Skip the figures.")
@click.option("--animate", is_flag=True, help="Also write animation.gif.")
def run(scenario, out, sets, no_plots, animate):
    """Simulate SCENARIO (a built-in name or a .toml path; default paper-b)."""
    sc = _load(scenario, sets)
    result = _run_one(sc, Path(out), not no_plots, animate)
    sys.exit(EXIT_OK if result.status == "ok" else EXIT_EVENT)


@cli.command(name="list")
def list_():
    """List the built-in scenarios."""
    from ..scenario import builtin_names, load_scenario

    for name in builtin_names():
        sc = load_scenario(name)
        first = sc.description.split(". ")[0].replace("\n", " ")
        click.echo(
            f"{name:18s} {sc.n:3d} agents, {sc.dim}-D, {len(sc.obstacles)} obstacles. {first[:70]}"
        )


@cli.command()
@click.argument("name")
def show(name):
    """Print a built-in scenario's TOML, to start your own from."""
    from ..scenario import builtin_text

    click.echo(builtin_text(name), nl=False)


@cli.command()
@click.argument("file")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE")
def validate(file, sets):
    """Check a scenario file without running it."""
    sc = _load(file, sets)
    click.echo(
        f"{file}: ok ({sc.name}: {sc.n} agents in {sc.dim}-D, "
        f"{len(sc.obstacles)} obstacles, method {sc.time.method})"
    )


@cli.command()
@click.option(
    "--out", "out", type=click.Path(file_okay=False), default="formsim-reproduce", show_default=True
)
def reproduce(out):
    """Run the paper's Examples A and B and write REPORT.md with figures."""
    from ..outputs.report import write_report

    path = write_report(Path(out), progress=_progress)
    click.echo(f"report written to {path}")


@cli.command()
@click.argument("scenario", default="paper-b-tracking")
@click.option(
    "--protocols",
    default="paper,linear-consensus,olfati-saber,paper+cbf",
    show_default=True,
    help="Comma-separated protocol names.",
)
@click.option(
    "--out", "out", type=click.Path(file_okay=False), default="formsim-compare", show_default=True
)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a scenario key for every protocol (repeatable).",
)
@click.option(
    "--param",
    "params",
    multiple=True,
    metavar="PROTOCOL.KEY=VALUE",
    help="A per-protocol parameter, e.g. --param olfati-saber.d=3 or "
    "--param cbf.margin=0.2 or --param paper.a=5 (repeatable).",
)
@click.option(
    "--params-file",
    type=click.Path(dir_okay=False),
    default=None,
    help="A TOML file of per-protocol tables: [olfati-saber] d = 3.0 ...",
)
@click.option("--no-plots", is_flag=True)
def compare(scenario, protocols, out, sets, params, params_file, no_plots):
    """Run SCENARIO under several protocols and tabulate them on equal terms."""
    from ..studies.compare import compare as run_compare
    from ..studies.compare import parse_protocols, table_lines, write_comparison

    names = parse_protocols(protocols)
    sc = _load(scenario, sets)
    per = _parse_params(params, params_file)

    results = run_compare(sc, names, per, progress=lambda name: _progress(sc.time.t_final, name))
    rows = write_comparison(results, Path(out), plots=not no_plots)
    for line in table_lines(rows):
        click.echo(line)
    click.echo(f"written to {out}/compare.csv, compare.md")
    sys.exit(EXIT_OK if all(r.status == "ok" for r in results.values()) else EXIT_EVENT)


def _parse_params(items, path) -> dict:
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
    for key, value in _parse_sets(items).items():
        proto, _, name = key.rpartition(".")
        out.setdefault(proto, {})[name] = value
    valid = {
        "paper": {"a", "beta", "gamma", "kernel"},
        **{k: set(v) for k, v in PROTOCOL_OPTIONS.items()},
    }
    for proto, table in out.items():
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


@cli.command()
@click.option("--quick", is_flag=True, help="Smaller sizes and fewer repeats (CI).")
@click.option(
    "--json",
    "json_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also write every measured number to this file.",
)
@click.option("--cases", default="paper_b,pairs,batch,sparse", show_default=True)
def bench(quick, json_path, cases):
    """Measure speed against baselines in one run and report ratios."""
    import json

    from ..benchmarks.suite import CASES, run_all

    names = [c.strip() for c in cases.split(",") if c.strip()]
    for c in names:
        if c not in CASES:
            raise FormsimError("--cases", f"unknown case {c!r}; choose from {', '.join(CASES)}")
    res = run_all(quick=quick, cases=names, echo=click.echo)
    if json_path:
        Path(json_path).write_text(json.dumps(res, indent=2, default=float) + "\n")
        click.echo(f"written to {json_path}")
    bad = [c for c, r in res["cases"].items() if not r.get("answers_match", True)]
    if bad:
        click.echo(f"answers differ in: {', '.join(bad)}", err=True)
        sys.exit(EXIT_EVENT)


def _register_commands() -> None:
    from .sweep import sweep
    from .tune import tune

    cli.add_command(sweep)
    cli.add_command(tune)


_register_commands()


def main(argv=None) -> None:
    """Entry point: run the CLI, mapping errors to exit codes without tracebacks."""
    try:
        cli.main(args=argv, prog_name="formsim", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.UsageError as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        sys.exit(EXIT_INPUT)
    except click.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except FormsimError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_INPUT)
    except SystemExit:
        raise
    except BrokenPipeError:
        sys.exit(EXIT_OK)
    except Exception as exc:  # noqa: BLE001 - the CLI never shows a traceback
        if os.environ.get("FORMSIM_DEBUG"):
            raise
        click.echo(
            f"internal error: {type(exc).__name__}: {exc} "
            "(set FORMSIM_DEBUG=1 for the traceback; please report)",
            err=True,
        )
        sys.exit(EXIT_INTERNAL)


if __name__ == "__main__":
    main()
