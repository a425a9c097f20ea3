"""``formsim run``: simulate one scenario, write its outputs and print its metrics."""

from __future__ import annotations

import sys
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
    progress_bar,
    set_option,
)


def parse_gif_size(text: str | None) -> tuple[int, int] | None:
    """``"800x400"`` -> ``(800, 400)`` pixels (width, height); None stays None."""
    if text is None:
        return None
    w, sep, h = text.lower().partition("x")
    if not sep or not (w.strip().isdigit() and h.strip().isdigit()):
        raise FormsimError("--gif-size", f"{text!r} must be WIDTHxHEIGHT in pixels, e.g. 800x400")
    return int(w), int(h)


@click.command()
@click.argument("scenario", default="paper-b")
@out_option("formsim-out", help="Output directory.")
@set_option(help="Override a scenario key, e.g. --set time.rtol=1e-10 (repeatable).")
@no_plots_option(help="Skip the figures.")
@click.option("--animate", is_flag=True, help="Also write animation.gif.")
@click.option(
    "--gif-size",
    default=None,
    metavar="WxH",
    help="Size of animation.gif in pixels, e.g. 800x400 (default: 560 wide, shaped like the data).",
)
@click.option(
    "--gif-fps",
    type=int,
    default=None,
    metavar="N",
    help="Frames per second of animation.gif (default 20).",
)
@click.option(
    "--gif-trail",
    type=float,
    default=None,
    metavar="SECONDS",
    help="Trail behind each agent in animation.gif, in simulated seconds "
    "(default: the whole path).",
)
@click.option(
    "--pgfplots",
    is_flag=True,
    help="Also write <figure>.pgf.csv beside each figure: the data it plots, for pgfplots "
    "(docs/outputs.md).",
)
@click.option(
    "--no-html",
    is_flag=True,
    help="Skip replay.html, the interactive replay page (formsim view builds it later).",
)
@force_option()
def run(
    scenario, out, sets, no_plots, animate, gif_size, gif_fps, gif_trail, pgfplots, no_html, force
):
    """Simulate SCENARIO (a built-in name or a .toml path; default paper-b)."""
    gif = {"size": parse_gif_size(gif_size), "fps": gif_fps, "trail": gif_trail}
    gif = {k: v for k, v in gif.items() if v is not None}
    if gif and not animate:
        name = f"--gif-{next(iter(gif))}"
        raise FormsimError(name, "shapes animation.gif, so it needs --animate")
    if gif:  # checked now, not after the simulation
        from ..outputs.animation import check_animation_options

        check_animation_options(**gif, option_prefix="--gif-")
    sc = load_with_sets(scenario, sets)
    if pgfplots:  # checked now, not after the simulation
        from ..outputs.files import check_pgfplots

        check_pgfplots(sc, "--pgfplots")
    result = run_one(
        sc,
        Path(out),
        not no_plots,
        animate,
        force=force,
        animation=gif,
        pgfplots=pgfplots,
        html=not no_html,
    )
    # The exit status follows `status`, not `outcome`: a run that reached t_final exits 0
    # whether or not it formed (`not formed`, `trapped`), as before outcomes existed;
    # summary.json's `outcome` says which (docs/outputs.md, "Outcomes").
    sys.exit(EXIT_OK if result.status == "ok" else EXIT_EVENT)


def network_line(report: dict) -> str:
    """One line of :func:`formsim.metrics_network.network_report`: packets delivered and
    lost, the lost fraction, the mean and max age of held information, the noise RMS."""

    def num(value, unit: str) -> str:
        return "n/a" if value is None else f"{value:.4g} {unit}"

    parts = [report["mode"]]
    p = report["packets"]
    if p is not None:
        frac = "n/a" if p["lost_fraction"] is None else f"{100 * p['lost_fraction']:.3g} %"
        parts.append(f"{p['delivered_total']:,} delivered, {p['lost_total']:,} lost ({frac})")
    age = report["age"]
    parts.append(f"age mean {num(age['mean'], 's')}, max {num(age['max'], 's')}")
    noise = report["noise"]
    rms = [
        f"{key} {noise[key]['rms']:.4g} {unit}"
        for key, unit in (("position", "m"), ("velocity", "m/s"), ("actuator", "m/s²"))
        if noise[key]["rms"] is not None
    ]
    if rms:
        parts.append("noise RMS " + ", ".join(rms))
    return "; ".join(parts)


def world_line(report: dict) -> str:
    """One line of :func:`formsim.metrics_world.world_report`: the graph changes, the
    share of time with a spanning tree, the joint-connectivity windows, the proximity
    link changes."""
    frac = report["spanning_tree"]["fraction"]
    share = "n/a" if frac is None else f"{100 * frac:.3g}% of the time"
    joint = report["joint"]
    parts = [
        f"{report['changes']:,} change{'' if report['changes'] == 1 else 's'}",
        f"spanning tree {share}",
        f"{joint['count']:,} joint window{'' if joint['count'] == 1 else 's'}"
        + ("" if joint["max_length"] is None else f" (longest {joint['max_length']:.4g} s)"),
    ]
    if joint["tail_disconnected"]:
        tail = joint["tail"]
        parts.append(f"not jointly connected after {tail['start']:.4g} s")
    p = report["proximity"]
    if p["events"]:
        parts.append(f"{p['on']:,} link-on, {p['off']:,} link-off events")
    return ", ".join(parts)


def run_one(
    sc,
    out: Path,
    plots: bool,
    animate: bool,
    quiet: bool = False,
    *,
    force: bool = False,
    animation: dict | None = None,
    pgfplots: bool = False,
    html: bool = True,
):
    """Simulate the scenario ``sc``, write its outputs as the folder ``out`` and, unless
    ``quiet``, print its metrics, one per line with units; returns the
    :class:`~formsim.Result`. ``pgfplots``: also the figures' data as CSV
    (:mod:`formsim.outputs.pgfplots`); ``html``: also ``replay.html``
    (:mod:`formsim.outputs.replay`).

    ``out`` is checked (and a fresh folder beside it made) before the simulation
    starts, and replaced whole once every output is written (docs/outputs.md).
    """
    from ..outcome import describe
    from ..outputs.files import RUN_OUTPUTS, write_run_into
    from ..simulate import simulate

    with fresh_out(out, RUN_OUTPUTS, force) as tmp:
        with progress_bar(sc.time.t_final, f"simulating {sc.name}") as update:
            result = simulate(sc, progress=update)
        write_run_into(
            result,
            tmp,
            plots=plots,
            animate=animate,
            animation=animation,
            pgfplots=pgfplots,
            html=html,
        )
    if not quiet:
        m = result.metrics
        conv = m["convergence_time"]
        # What happened first (formed, trapped, ...), then how the integration ended.
        echo(f"{sc.name}: {describe(result.outcome, result.status, result.message, m)}")
        echo(f"  formation_error       {m['formation_error']:.6g} m")
        echo(f"  velocity_disagreement {m['velocity_disagreement']:.6g} m/s")
        echo(f"  convergence_time      {'never' if conv is None else f'{conv:.3f} s'}")
        cl = m["min_obstacle_clearance"]
        if cl and len(cl) > 8:  # a large swarm's field: the closest approach, not 1,000 numbers
            known = [c for c in cl if c is not None]
            low = f"{min(known):.4g} m" if known else "null"
            echo(f"  min_obstacle_clearance {low} (the least over {len(cl)} obstacles)")
        elif cl:
            clear = ", ".join(f"{c:.4g}" for c in cl)
            echo(f"  min_obstacle_clearance [{clear}] m")
        if sc.obstacles:
            echo(f"  trapped_time          {m['trapped_time']:.4g} s")
        claims = " ".join(
            f"{k}={'yes' if c['holds'] else 'no'}" + ("" if c["tested"] else "(vacuous)")
            for k, c in m["claims"].items()
        )
        echo(f"  claims                {claims}")
        if getattr(result, "network", None) is not None:
            echo(f"  network               {network_line(result.network)}")
        if getattr(result, "world", None) is not None:
            echo(f"  graph                 {world_line(result.world)}")
        st = result.stats
        note = {
            "compiled": " (includes compiling the numba kernels: a first run)",
            "loaded": " (includes loading the compiled kernels from numba's cache)",
        }.get(st.get("compiled"), "")
        echo(
            f"  solver {st['method']} ({st['backend']}): {st['nsteps']} steps, "
            f"{st['nfev']} evaluations, wall {st['wall_time']:.3f} s{note}"
        )
        echo(f"  outputs in {out}/" + (f" (replay: {out / 'replay.html'})" if html else ""))
    return result
