"""``network.png``: what the network of a run did (docs/equations.md §11.1-11.4).

Drawn from :attr:`formsim.results.Result.network` (the report of
:func:`formsim.metrics_network.network_report`), without pyplot, as the figures of
:mod:`formsim.outputs.plotting`:

(a) left: the fraction of arrivals each link delivered, an ``n x n`` heatmap (receiver
    ``i`` down, sender ``j`` across) for ``n <= HEATMAP_MAX``, else a histogram over the
    links; continuous links (no packets) show each link's mean age instead;
(b) right: the mean and the max age of held information over the links against time,
    with the mean over the run.

Colours are colour-blind safe: the ``cividis`` map, and Okabe-Ito blue and vermillion for
the two curves (told apart by line style too).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write

__all__ = ["HEATMAP_MAX", "network_figure", "save_network_figure"]

#: Most agents drawn as a heatmap; more get a histogram over the links.
HEATMAP_MAX = 30
#: Most agents whose heatmap cells are labelled with their percentage.
_LABEL_MAX = 8
_BLUE, _VERMILLION = "#0072B2", "#D55E00"  # Okabe & Ito (2008)


def _fraction(packets: dict) -> np.ndarray:
    """Delivered over arrived per link, NaN on the diagonal and where none arrived."""
    got = np.asarray(packets["delivered"], dtype=float)
    lost = np.asarray(packets["lost"], dtype=float)
    total = got + lost
    frac = np.full(got.shape, np.nan)
    np.divide(got, total, out=frac, where=total > 0)
    np.fill_diagonal(frac, np.nan)
    return frac


def _matrix(ax, fig, values: np.ndarray, *, vmax: float, label: str, head: str, pct: bool):
    """An ``n x n`` heatmap of per-link ``values`` (NaN grey), or their histogram."""
    n = values.shape[0]
    if n <= HEATMAP_MAX:
        from matplotlib import colormaps

        cmap = colormaps["cividis"].with_extremes(bad="0.85")
        im = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, vmin=0.0, vmax=vmax)
        cb = fig.colorbar(im, ax=ax, shrink=0.85, pad=0.02)
        cb.set_label(label)
        ticks = np.arange(n) if n <= 12 else np.arange(0, n, max(1, n // 6))
        ax.set_xticks(ticks)
        ax.set_yticks(ticks)
        ax.set_xlabel("sender j")
        ax.set_ylabel("receiver i")
        if n <= _LABEL_MAX:
            for i in range(n):
                for j in range(n):
                    if np.isfinite(values[i, j]):
                        ax.text(
                            j,
                            i,
                            f"{100 * values[i, j]:.0f}%" if pct else f"{values[i, j]:.3g}",
                            ha="center",
                            va="center",
                            fontsize="small",
                            color="w" if values[i, j] < 0.6 * vmax else "k",
                        )
        ax.set_title(head, fontsize="medium")
        return
    vals = values[~np.eye(n, dtype=bool)]
    vals = vals[np.isfinite(vals)]
    ax.hist(vals, bins=np.linspace(0.0, vmax, 21), color=_BLUE, edgecolor="w")
    ax.set_xlabel(label + ", per link")
    ax.set_ylabel("links")
    ax.set_xlim(0.0, vmax)
    ax.grid(True, alpha=0.3)
    ax.set_title(head.split("\n")[0] + f"\nover {vals.size:,} links", fontsize="medium")


def _packets_panel(ax, fig, report: dict, n: int) -> None:
    packets = report["packets"]
    if report["mode"] == "continuous-delay" and report["age"]["mean_per_link"] is not None:
        # no packets: each state arrives τ_ij later; what differs per link is the age
        per = np.array(report["age"]["mean_per_link"], dtype=float)
        np.fill_diagonal(per, np.nan)
        top = float(np.nanmax(per)) if np.isfinite(per).any() else 0.0
        head = "(a) continuous links (no packets): mean age per link\ngrey: own state"
        _matrix(ax, fig, per, vmax=top or 1.0, label="mean age (s)", head=head, pct=False)
        return
    if packets is None or packets["delivered"] is None:
        what = (
            "no link model: every state\nknown at once (actuator noise only)"
            if packets is None
            else "per-link counts not kept"
        )
        ax.text(0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes)
        ax.set_axis_off()
        ax.set_title("(a) packets", fontsize="medium")
        return
    lost = packets["lost_fraction"]
    head = (
        f"(a) delivered fraction per link: {packets['delivered_total']:,} delivered, "
        f"{packets['lost_total']:,} lost"
        + ("" if lost is None else f" ({100 * lost:.3g} %)")
        + "\ngrey: own state, or no arrival yet"
    )
    _matrix(ax, fig, _fraction(packets), vmax=1.0, label="delivered / arrived", head=head, pct=True)


def _age_panel(ax, result, report: dict) -> None:
    series = report.get("age_series")
    age = report["age"]
    if series is None:
        ax.text(0.5, 0.5, "one agent: no links", ha="center", va="center")
        ax.set_axis_off()
        return
    t = np.asarray(series["t"])
    ax.plot(t, series["max"], color=_VERMILLION, linewidth=0.9, label="max over links")
    ax.plot(t, series["mean"], color=_BLUE, linewidth=0.9, label="mean over links")
    if age["mean"] is not None:
        ax.axhline(
            age["mean"],
            color="k",
            linestyle="--",
            linewidth=1.4,
            zorder=5,
            label=f"mean over links and time: {age['mean']:.3g} s",
        )
    ev = result.event
    if ev is not None:
        ax.axvline(ev.t, color="red", linestyle=":", linewidth=1.2, zorder=0)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("age of held information (s)")
    ax.set_xlim(0.0, max(float(t[-1]), 1e-9))
    top = max(series["max"]) if series["max"] else 0.0
    ax.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)  # room above the curves for the legend
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", ncols=3, framealpha=0.9)
    peak = "" if age["max"] is None else f": max {age['max']:.3g} s"
    sampled = "" if series["exact"] else f" (sampled at {t.size} times)"
    ax.set_title(f"(b) age over time{peak}{sampled}", fontsize="medium")


def _subtitle(report: dict) -> str:
    """Two lines: the links, then the realised noise."""
    parts = [report["mode"]]
    if report["period"] is not None:
        parts.append(f"T_s = {report['period']:g} s")
    lags = report["lags"]
    if lags:
        parts.append(
            f"τ = {lags[0]:g} s" if len(lags) == 1 else f"τ in [{lags[0]:g}, {lags[-1]:g}] s"
        )
    noise = report["noise"]
    rms = []
    for key, unit in (("position", "m"), ("velocity", "m/s"), ("actuator", "m/s²")):
        value = noise[key]["rms"]
        if value is not None:
            rms.append(f"{key} {value:.3g} {unit}")
    text = ", ".join(parts)
    return text + ("\nrealised noise RMS: " + ", ".join(rms) if rms else "")


def network_figure(result):
    """The figure of ``network.png`` for a result whose ``network`` is not None."""
    from matplotlib.figure import Figure

    from ..errors import FormsimError

    report = result.network
    if report is None:
        raise FormsimError("result.network", "is None: this run had no network to draw")
    n = result.scenario.n
    fig = Figure(figsize=(12.0, 4.8), layout="constrained")
    left, right = fig.subplots(1, 2, width_ratios=(1.0, 1.25))
    _packets_panel(left, fig, report, n)
    _age_panel(right, result, report)
    name = getattr(result.scenario, "name", "run")
    title = f"{name} — network: {_subtitle(report)}"
    if result.status != "ok":
        when = f" at t = {result.event.t:.4g} s" if result.event is not None else ""
        title += f"\n[{result.status}{when}]"
    fig.suptitle(title, fontsize="medium")
    return fig


def save_network_figure(result, out_dir, dpi: float = 150) -> Path:
    """Write ``<out_dir>/network.png``; returns its path."""
    from .plotting import missing_glyphs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "network.png"
    with missing_glyphs():
        fig = network_figure(result)
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
        fig.clear()
    return path
