"""``formsim sensitivity``: each metric's elasticity with respect to each gain, by
gradients through the whole run (the JAX engine, docs/jax.md)."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import click

from .options import EXIT_OK, echo, load_with_sets, out_option, set_option


def elasticities(sc, metrics=None):
    """``[(metric, value, {gain: (derivative, elasticity)})]``: ``∂m/∂p`` and
    ``∂ log m / ∂ log p = (p / m) ∂m/∂p`` (None where ``m`` or ``p`` is 0) for each gain
    of the scenario's law: for the paper's, ``protocol.a``, ``beta``, ``gamma`` (with
    obstacles) and ``reference.gain`` (with a reference); for a rival, its own gains."""
    import numpy as np

    from ..backends.jax_engine import prepare, value_and_grad

    run = prepare(sc)
    gains = [k for k in run.keys if np.ndim(run.params[k]) == 0]
    if not sc.obstacles:
        gains = [g for g in gains if g != "protocol.gamma"]
    if sc.reference is None:
        gains = [g for g in gains if g != "reference.gain"]
    if metrics is None:
        metrics = ["formation_error", "velocity_disagreement", "control_effort"]
        metrics.append("time_weighted_error")
        if sc.obstacles:
            metrics.append("soft_min_clearance")
    rows = []
    for m in metrics:
        value, grads = value_and_grad(sc, m, gains)
        per = {}
        for g in gains:
            d, p = grads[g], float(run.params[g])
            per[g] = (d, None if value == 0 or p == 0 else float(d * p / value))
        rows.append((m, value, per))
    return rows


@click.command()
@click.argument("scenario", default="paper-b")
@set_option(help="Override a scenario key, e.g. --set time.t_final=10 (repeatable).")
@out_option("formsim-sensitivity", help="Output directory (sensitivity.csv, sensitivity.png).")
@click.option(
    "--metric",
    "metrics",
    multiple=True,
    help="A metric (repeatable; default: every one that applies).",
)
def sensitivity(scenario, sets, out, metrics):
    """Print each metric's elasticity d log m / d log p with respect to each gain of
    SCENARIO, from gradients through the whole run (needs the optional extra
    formsim[jax]; the paper protocol or a rival, rk4 or dopri5)."""
    sc = load_with_sets(scenario, sets)
    rows = elasticities(sc, list(metrics) or None)
    gains = list(rows[0][2])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sensitivity.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["metric", "value", *(f"d/d {g}" for g in gains), *(f"elasticity {g}" for g in gains)]
        )
        for m, v, per in rows:
            w.writerow(
                [
                    m,
                    repr(v),
                    *(repr(per[g][0]) for g in gains),
                    *("" if per[g][1] is None else repr(per[g][1]) for g in gains),
                ]
            )
    _figure(rows, gains, out / "sensitivity.png", sc.name)
    echo(f"{sc.name}: elasticities d log m / d log p (the jax engine, {sc.time.method})")
    echo(f"  {'metric':<22} {'value':>12} " + " ".join(f"{g:>16}" for g in gains))
    for m, v, per in rows:
        cells = " ".join(
            f"{'n/a' if per[g][1] is None else f'{per[g][1]:+.4g}':>16}" for g in gains
        )
        echo(f"  {m:<22} {v:>12.6g} {cells}")
    echo(f"  written to {out}/sensitivity.csv, sensitivity.png")
    sys.exit(EXIT_OK)


def _figure(rows, gains, path: Path, name: str) -> None:
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    vals = np.array(
        [[np.nan if per[g][1] is None else per[g][1] for g in gains] for _, _, per in rows]
    )
    fig = Figure(figsize=(1.6 + 1.5 * len(gains), 1.0 + 0.5 * len(rows)), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    lim = float(np.nanmax(np.abs(vals))) if np.isfinite(vals).any() else 1.0
    im = ax.imshow(vals, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto")
    ax.set_xticks(range(len(gains)), gains)
    ax.set_yticks(range(len(rows)), [m for m, _, _ in rows])
    for i in range(vals.shape[0]):
        for j in range(vals.shape[1]):
            text = "n/a" if not np.isfinite(vals[i, j]) else f"{vals[i, j]:+.3g}"
            dark = np.isfinite(vals[i, j]) and abs(vals[i, j]) > 0.6 * lim
            color = "white" if dark else "black"  # legible on the darkest cells
            ax.text(j, i, text, ha="center", va="center", fontsize=8, color=color)
    ax.set_title(f"{name}: elasticity ∂ log m / ∂ log p")
    fig.colorbar(im, ax=ax)
    fig.savefig(path, dpi=110)
