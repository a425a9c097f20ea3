"""``world.png``: what the graph of a run did over time (docs/equations.md §11.5-11.6).

Drawn from :attr:`formsim.results.Result.world` (the report of
:func:`formsim.metrics_world.world_report`), without pyplot, as the figures of
:mod:`formsim.outputs.plotting`, in two panels over one time axis:

(a) top: the number of directed links, a step plot, with its time mean; a proximity
    graph's link changes as ticks along the top (on) and the bottom (off) of the panel;
(b) bottom: when the graph has a directed spanning tree (a shaded band), and the joint
    connectivity windows (alternating bars, each ending at the change where the union
    of the graphs over it first has a spanning tree), with the tail after the last
    window hatched when it is not jointly connected.

Colours are colour-blind safe: Okabe-Ito blue, bluish green, orange and vermillion,
told apart by place and hatching too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write

__all__ = ["world_figure", "save_world_figure"]

_BLUE, _GREEN, _ORANGE, _VERMILLION = "#0072B2", "#009E73", "#E69F00", "#D55E00"  # Okabe & Ito
#: Most graph changes drawn as faint vertical lines (more would grey the panels).
_CHANGE_LINES_MAX = 60


def _runs(t: np.ndarray, t_end: float, flag: np.ndarray) -> list[tuple[float, float]]:
    """``(start, width)`` of the maximal runs of consecutive intervals where ``flag``."""
    ends = np.append(t[1:], t_end)
    out = []
    k = 0
    while k < flag.size:
        if not flag[k]:
            k += 1
            continue
        j = k
        while j + 1 < flag.size and flag[j + 1]:
            j += 1
        if ends[j] > t[k]:
            out.append((float(t[k]), float(ends[j] - t[k])))
        k = j + 1
    return out


def _links_panel(ax, report: dict) -> None:
    from matplotlib.ticker import MaxNLocator

    s = report["series"]
    t, t_end = np.asarray(s["t"], dtype=float), float(s["t_end"])
    links = np.asarray(s["links"], dtype=float)
    # a step plot held to t_end: each value on [t_k, t_{k+1})
    ax.step(
        np.append(t, t_end),
        np.append(links, links[-1]),
        where="post",
        color=_BLUE,
        lw=1.3,
        zorder=3,
    )
    lk = report["links"]
    if lk["time_mean"] is not None:
        ax.axhline(
            lk["time_mean"],
            color="k",
            ls="--",
            lw=1.0,
            label=f"time mean {lk['time_mean']:.3g} (min {lk['min']}, max {lk['max']})",
        )
    n = report["n"]
    top = max(lk["max"], 1)  # not n(n-1): a sparse graph of many agents would be a flat line
    ax.set_ylim(-0.08 * top, 1.15 * top)  # the ticks of link changes fit above and below
    ax.set_ylabel("directed links")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ev = report["events_series"]
    if ev["t"]:
        et, on = np.asarray(ev["t"]), np.asarray(ev["on"], dtype=bool)
        tr = ax.get_xaxis_transform()  # x in data, y in axes fractions
        ax.vlines(et[on], 0.93, 1.0, transform=tr, color=_GREEN, lw=0.9, label="link on")
        ax.vlines(et[~on], 0.0, 0.07, transform=tr, color=_VERMILLION, lw=0.9, label="link off")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:  # none for a run of zero length without events
        ax.legend(fontsize="small", loc="center right", framealpha=0.9)
    p = report["proximity"]
    extra = f"; {p['on']} link-on, {p['off']} link-off events" if p["events"] else ""
    ax.set_title(f"(a) directed links (of n(n-1) = {n * (n - 1)}){extra}", fontsize="medium")


def _connectivity_panel(ax, report: dict) -> None:
    from matplotlib.patches import Patch

    s = report["series"]
    t, t_end = np.asarray(s["t"], dtype=float), float(s["t_end"])
    tree = np.asarray(s["spanning_tree"], dtype=bool)
    handles = []
    runs = _runs(t, t_end, tree)
    if runs:
        ax.broken_barh(runs, (1.1, 0.8), facecolors=_GREEN, alpha=0.75)
    handles.append(Patch(facecolor=_GREEN, alpha=0.75, label="spanning tree"))
    joint = report["joint"]
    wins = [(a, b - a) for a, b in joint["windows"]]
    for parity, colour in ((0, _BLUE), (1, _ORANGE)):
        part = wins[parity::2]
        if part:
            ax.broken_barh(part, (0.1, 0.8), facecolors=colour, edgecolors="k", linewidth=0.5)
    if wins:
        handles.append(Patch(facecolor=_BLUE, edgecolor="k", label="joint windows (alternating)"))
    tail = joint["tail"]
    if tail["end"] > tail["start"]:
        bad = tail["jointly_connected"] is False
        ax.broken_barh(
            [(tail["start"], tail["end"] - tail["start"])],
            (0.1, 0.8),
            facecolors="none",
            edgecolors=_VERMILLION if bad else "0.4",
            hatch="///" if bad else "..",
            linewidth=0.8,
        )
        what = "tail: not jointly connected" if bad else "tail: union has a tree, no change after"
        handles.append(
            Patch(
                facecolor="none",
                edgecolor=_VERMILLION if bad else "0.4",
                hatch="///" if bad else "..",
                label=what,
            )
        )
    if t.size - 1 <= _CHANGE_LINES_MAX:
        for c in t[1:]:
            ax.axvline(c, color="0.6", lw=0.6, ls=":", zorder=0)
    ax.set_ylim(0.0, 2.0)
    ax.set_yticks([0.5, 1.5], ["joint\nwindows", "spanning\ntree"])
    ax.set_xlabel("t (s)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(handles=handles, fontsize="small", loc="upper left", bbox_to_anchor=(1.0, 1.0))
    frac = report["spanning_tree"]["fraction"]
    share = "n/a" if frac is None else f"{100 * frac:.3g} % of the time"
    top = joint["max_length"]
    longest = "" if top is None else f", longest {top:.3g} s"
    ax.set_title(
        f"(b) spanning tree {share}; {joint['count']} joint window"
        f"{'' if joint['count'] == 1 else 's'}{longest}",
        fontsize="medium",
    )


def world_figure(result):
    """The figure of ``world.png`` for a result whose ``world`` is not None."""
    from matplotlib.figure import Figure

    from ..errors import FormsimError

    report = result.world
    if report is None:
        raise FormsimError("result.world", "is None: this run had a fixed graph, nothing to draw")
    fig = Figure(figsize=(11.0, 5.6), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(1.3, 1.0))
    _links_panel(top, report)
    _connectivity_panel(bottom, report)
    t_end = float(report["series"]["t_end"])
    bottom.set_xlim(0.0, max(t_end, 1e-9))
    ev = result.event
    if ev is not None:
        for ax in (top, bottom):
            ax.axvline(ev.t, color="red", linestyle=":", linewidth=1.2, zorder=0)
    name = getattr(result.scenario, "name", "run")
    k = report["changes"]
    title = f"{name} — graph over time: {k} change{'' if k == 1 else 's'}"
    if result.status != "ok":
        when = f" at t = {ev.t:.4g} s" if ev is not None else ""
        title += f"\n[{result.status}{when}]"
    fig.suptitle(title, fontsize="medium")
    return fig


def save_world_figure(result, out_dir, dpi: float = 150) -> Path:
    """Write ``<out_dir>/world.png``; returns its path."""
    from .plotting import missing_glyphs

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "world.png"
    with missing_glyphs():
        fig = world_figure(result)
        atomic_write(path, lambda f: fig.savefig(f, dpi=dpi, format="png"))
        fig.clear()
    return path
