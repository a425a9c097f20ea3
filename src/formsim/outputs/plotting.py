"""Figures of a run: the counterparts of Wang & Li 2020, Figs 3-12, and a few more.

Every function draws on a :class:`matplotlib.figure.Figure` made without pyplot
(so nothing here needs a display, and nothing is left open in pyplot's figure
manager), or on axes the caller passes; ``plot(..., pyplot=True)`` (what
:meth:`formsim.Result.plot` does) makes the figure with ``pyplot.figure`` instead, so
that ``plt.show()`` shows it. Each agent keeps the colour of
:func:`agent_colors` in every figure and is numbered from 0, as in formsim's data and
messages, in legends and colour bars alike (the paper's Agent k is agent k-1).

Kinds (:data:`FIGURES` are the standard six, in the paper's order):

``positions``
    ``x_i(t)``, one panel per axis (paper Figs 3, 8).
``velocities``
    ``v_i(t)``, one panel per axis (Figs 4, 9).
``paths``
    Paths in the plane with the obstacles (``r`` filled, ``R`` dashed) and
    formation snapshots (Figs 5, 10). 3-D runs get a 3-D view and the x-y and
    x-z projections.
``distances``
    ``||x_i - x_j||`` against the desired ``h_ij``, and the error
    ``| ||x_i - x_j|| - h_ij |`` on a log scale (Figs 6, 11), for the pairs that
    matter: the formation's edges (:func:`formation_edges`) and the pair that sets
    ``formation_error`` at the end (drawn thicker and named in the legend), at most 10
    (``pairs="consecutive"``, ``"all"`` or a list for others).
``controls``
    ``u_i(t)``, one panel per axis (Figs 7, 12).
``lyapunov``
    ``V(t)`` of eq. (17), with its largest step change marked.
``terms``
    ``||u_i^term(t)||`` of each protocol term, one panel per term.

Every time-series figure shades the run's trapped episodes (:mod:`formsim.outcome`:
the group sat at an obstacle, slower than ``metrics.trap_speed``, unformed) with a
legend entry naming their times; ``paths`` draws the formation where each began.
"""

from __future__ import annotations

import difflib
import re
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Polygon
from matplotlib.ticker import MaxNLocator, NullFormatter

from ..errors import FormsimWarning
from .atomic import atomic_write
from .geometry import fit_rotation, formation_edges, shape_outline

__all__ = [
    "FIGURES",
    "KINDS",
    "plot",
    "save_figures",
    "agent_colors",
    "agent_labels",
    "formation_edges",
    "fit_rotation",
    "shape_outline",
]

FIGURES = ("positions", "velocities", "paths", "distances", "controls", "lyapunov")
KINDS = FIGURES + ("terms",)

_TITLES = {
    "positions": "positions",
    "velocities": "velocities",
    "paths": "paths",
    "distances": "inter-agent distances",
    "controls": "control inputs",
    "lyapunov": "Lyapunov function V",
    "terms": "protocol terms",
}
# Wang & Li 2020, Section 5: Example A is Figs 3-7, Example B Figs 8-12.
_PAPER_FIGS = {
    "paper-a": dict(zip(FIGURES[:5], range(3, 8), strict=True)),
    "paper-b": dict(zip(FIGURES[:5], range(8, 13), strict=True)),
}
_LEGEND_MAX = 10  # more agents than this get a colorbar instead of legend entries
_MAX_POINTS = 2000  # samples per time-series line; more only bloat the SVG
_EVENT_STYLE = dict(
    color="red", marker="x", markersize=10, markeredgewidth=2.2, linestyle="none", zorder=10
)


# -- agent identity ---------------------------------------------------------


def agent_colors(n: int) -> np.ndarray:
    """The colour of each agent, the same in every figure.

    ``tab10`` for ``n <= 10``, else ``n`` samples of ``viridis``.

    Returns
    -------
    ndarray, shape (n, 4)
        RGBA in [0, 1].
    """
    if n <= _LEGEND_MAX:
        rgb = np.asarray(colormaps["tab10"].colors[:n], dtype=float).reshape(n, 3)
        return np.column_stack([rgb, np.ones(n)])
    return colormaps["viridis"](np.linspace(0.0, 1.0, n))


def agent_labels(n: int) -> list[str]:
    """``["agent 0", ..., "agent n-1"]``: numbered from 0, as in formsim's data and messages.

    (The paper numbers from 1: its Agent k is formsim's agent k-1.)
    """
    return [f"agent {i}" for i in range(n)]


# -- entry points -----------------------------------------------------------


def plot(result, kind: str = "paths", ax=None, *, pyplot: bool = False, **kw) -> Figure:
    """Draw one figure of a run.

    Parameters
    ----------
    result : Result
        From :func:`formsim.simulate`.
    kind : str
        One of :data:`KINDS`.
    ax : Axes or sequence of Axes, optional
        Where to draw. Kinds with one panel per axis (``positions``,
        ``velocities``, ``controls``) take ``d`` axes, ``distances`` two,
        ``terms`` one per term; ``paths`` takes one (a 3-D axes for a 3-D view).
        By default a new figure is made.
    **kw
        Options of the kind. ``paths``: ``snapshots`` (how many formation
        snapshots, or their times in s; 4 by default, 2 for n > 10) and ``view``
        (``"all"``, ``"3d"``, ``"xy"``, ``"xz"``, ``"yz"``; 3-D runs only).
        ``distances``: ``pairs`` (``"consecutive"``, ``"all"`` for ``n <= 6``,
        or a list of ``(i, j)`` from 0). ``controls``: ``yscale`` (``"auto"``,
        the default, switches to symlog when the start-up spike is over 20x
        the 90th percentile of ``|u|``; ``"linear"``; ``"symlog"``). Every
        kind takes ``legend`` (bool).
    pyplot : bool
        Make the new figure with ``matplotlib.pyplot.figure``, managed by pyplot
        (``plt.show()``, ``plt.close``); default False: a bare ``Figure`` that nothing
        keeps once dropped (the file writers' choice). Ignored with ``ax``.

    Returns
    -------
    Figure
        The figure drawn on (the caller's, when ``ax`` is given).

    Raises
    ------
    ValueError
        For an unknown kind, or ``ax`` with the wrong number of axes.
    """
    if kind not in _DRAW:
        near = difflib.get_close_matches(str(kind), KINDS, n=1, cutoff=0.5)
        hint = f"did you mean {near[0]!r}? " if near else ""
        raise ValueError(f"kind: unknown figure {kind!r}; {hint}choose one of {', '.join(KINDS)}")
    token = _PYPLOT.set(bool(pyplot) and ax is None)
    try:
        return _DRAW[kind](result, ax=ax, **kw)
    finally:
        _PYPLOT.reset(token)


#: Whether :func:`plot` was asked for a pyplot-managed figure (read by :func:`_figure`).
_PYPLOT: ContextVar[bool] = ContextVar("formsim_pyplot_figure", default=False)


def _figure(**kw) -> Figure:
    """A new figure: bare (no pyplot state), or pyplot's when :func:`plot` was asked."""
    if _PYPLOT.get():
        import matplotlib.pyplot as plt

        return plt.figure(**kw)
    return Figure(**kw)


def save_figures(
    result,
    out_dir,
    formats: Sequence[str] = ("png", "svg"),
    kinds: Sequence[str] = FIGURES,
    dpi: float = 150,
) -> list[Path]:
    """Write ``<out_dir>/<kind>.<format>`` for every kind and format.

    Parameters
    ----------
    result : Result
    out_dir : str or Path
        Created if missing.
    formats : sequence of str
        Any format matplotlib writes (``png``, ``svg``, ``pdf``).
    kinds : sequence of str
        From :data:`KINDS`; the paper's six by default.
    dpi : float
        Resolution of raster formats.

    Returns
    -------
    list of Path
        The files written, kind by kind.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    with missing_glyphs():
        for kind in kinds:
            fig = plot(result, kind)
            for fmt in formats:
                path = out / f"{kind}.{fmt}"
                atomic_write(path, lambda f, fig=fig, fmt=fmt: fig.savefig(f, dpi=dpi, format=fmt))
                written.append(path)
            fig.clear()  # made without pyplot: dropping it frees it, nothing to close
    return written


_GLYPHS_WARNED: set[str] = set()
_GLYPH = re.compile(r"Glyph (\d+) .*missing from font\(s\) (.+?)\.?$")


@contextmanager
def missing_glyphs() -> Iterator[None]:
    """Gather matplotlib's "Glyph N missing from font(s)" warnings, one per character and
    figure, into one :class:`~formsim.errors.FormsimWarning` naming the characters.

    A scenario named "編隊" is drawn with the bundled DejaVu fonts, which lack CJK
    glyphs: the figures are written, with boxes for those characters.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    chars: dict[str, None] = {}
    fonts: dict[str, None] = {}
    for w in caught:
        m = _GLYPH.match(str(w.message))
        if m is None:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
            continue
        chars[chr(int(m.group(1)))] = None
        fonts[m.group(2)] = None
    text = ""
    if chars:
        text = (
            f"the font lacks {' '.join(chars)} (used in the figure titles), drawn as boxes; "
            f"fonts tried: {', '.join(fonts)}. Set matplotlib's font.family to a font that "
            "has them (e.g. Noto Sans CJK) to draw them"
        )
    # Once per process: the figures and the GIF of one run draw the same title, and
    # catch_warnings above resets the registry that would otherwise say "once".
    if text and text not in _GLYPHS_WARNED:
        _GLYPHS_WARNED.add(text)
        warnings.warn(
            text,
            FormsimWarning,
            stacklevel=1,
        )


# -- shared pieces -------------------------------------------------------------


def _axis_names(d: int) -> list[str]:
    return list("xyz"[:d]) if d <= 3 else [f"x{k + 1}" for k in range(d)]


def _stride(size: int) -> np.ndarray:
    """Sample indices for drawing: at most ``_MAX_POINTS``, always the first and last."""
    if size <= _MAX_POINTS:
        return np.arange(size)
    idx = np.arange(0, size, int(np.ceil(size / _MAX_POINTS)))
    return idx if idx[-1] == size - 1 else np.append(idx, size - 1)


def _title(result, kind: str) -> str:
    sc = result.scenario
    name = getattr(sc, "name", "run")
    fig_no = _PAPER_FIGS.get(name, {}).get(kind)
    if fig_no is not None and not _is_builtin(sc):
        name, fig_no = f"{name} (modified)", None
    text = f"{name} — {_TITLES[kind]}"
    if fig_no is not None:
        text += f" (cf. paper Fig. {fig_no})"
    if result.status != "ok":
        when = f" at t = {result.event.t:.4g} s" if result.event is not None else ""
        text += f"\n[{result.status}{when}]"
    return text


_SOLVER_KEYS = ("method", "dt", "rtol", "atol", "max_steps")


def _is_builtin(sc) -> bool:
    """Whether ``sc`` is its built-in namesake up to solver settings (which leave the
    figure's subject unchanged): only then is "cf. paper Fig. N" a fair comparison."""
    from ..scenario import load_scenario

    try:
        mine, ref = sc.to_dict(), load_scenario(sc.name).to_dict()
    except Exception:  # a user kernel (no TOML form) or no such built-in
        return False
    for d in (mine, ref):
        for key in _SOLVER_KEYS:
            d["time"].pop(key, None)
    return _same(mine, ref)


def _same(a, b) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(u, v) for u, v in zip(a, b, strict=True))
    return a == b


def _root(fig) -> Figure:
    while not isinstance(fig, Figure):  # a SubFigure: climb to the figure that saves
        fig = fig.figure
    return fig


def _axes(ax, count: int, *, figsize, sharex=True) -> tuple[Figure, list[Axes], bool]:
    """``count`` axes stacked in a new figure, or the caller's (checked)."""
    if ax is None:
        fig = _figure(figsize=figsize, layout="constrained")
        axes = fig.subplots(count, 1, sharex=sharex, squeeze=False)[:, 0]
        return fig, list(axes), True
    axes = [ax] if isinstance(ax, Axes) else list(np.ravel(np.asarray(ax, dtype=object)))
    if len(axes) != count:
        raise ValueError(
            f"ax: this figure needs {count} axes, got {len(axes)}; pass "
            f"{count} axes or leave ax out"
        )
    return _root(axes[0].figure), axes, False


def _finish(fig: Figure, axes, title: str, owned: bool) -> None:
    if owned:
        fig.suptitle(title)
    else:
        axes[0].set_title(title, fontsize="medium")


def _agent_key(
    fig: Figure, axes, n: int, owned: bool, extra=(), legend: bool = True, below: bool = False
) -> None:
    """A legend naming the agents (n <= 10) or a colorbar of agent numbers; ``below`` puts
    the legend under the panels, in rows (for a wide, short figure)."""
    handles = list(extra)
    if n <= _LEGEND_MAX:
        colors = agent_colors(n)
        handles = [
            Line2D([], [], color=colors[i], label=lab) for i, lab in enumerate(agent_labels(n))
        ] + handles
    elif legend:
        # Agents from 0, as in the legends, the data and the messages.
        sm = ScalarMappable(norm=Normalize(0, n - 1), cmap=colormaps["viridis"])
        cb = fig.colorbar(sm, ax=axes, shrink=0.8, pad=0.01)
        cb.locator = MaxNLocator(nbins=8, integer=True)
        cb.update_ticks()
        cb.set_label(f"agent (0–{n - 1})")
    if not (legend and handles):
        return
    if owned and below:
        fig.legend(
            handles=handles,
            loc="outside lower center",
            ncols=min(len(handles), _LEGEND_COLUMNS),
            fontsize="small",
            frameon=False,
        )
    elif owned:
        fig.legend(handles=handles, loc="outside right upper", fontsize="small", frameon=False)
    else:
        axes[0].legend(handles=handles, fontsize="small", loc="best")


_LEGEND_COLUMNS = 7


def _event_handle(result):
    ev = result.event
    if ev is None:
        return []
    return [Line2D([], [], label=f"{ev.kind} event, t = {ev.t:.4g} s", **_EVENT_STYLE)]


def _with_event(result, name: str):
    """``t`` and the series ``name`` with the event state appended (x and v only)."""
    t, arr = result.t, getattr(result, name)
    ev = result.event
    if ev is not None and name in ("x", "v") and ev.t > t[-1]:
        t = np.append(t, ev.t)
        arr = np.concatenate([arr, getattr(ev, name)[None]], axis=0)
    return t, arr


def _mark_event_time(result, axes, values=None, k=None) -> None:
    ev = result.event
    if ev is None:
        return
    for ax in axes:
        ax.axvline(ev.t, color="red", linestyle=":", linewidth=1.2, zorder=0)
    if values is not None and ev.agents:
        agents = list(ev.agents)
        axes[k].plot(np.full(len(agents), ev.t), values[agents, k], clip_on=False, **_EVENT_STYLE)


#: The shade of a trapped episode (formsim.outcome) in every figure.
_TRAPPED_STYLE = dict(color="tab:orange", alpha=0.18, linewidth=0, zorder=0)
_TRAPPED_EDGE = "tab:orange"


def _trapped_intervals(result) -> list[tuple[float, float]]:
    """The run's trapped episodes ``(t0, t1)`` in s (none for metrics without them)."""
    return [(float(a), float(b)) for a, b in result.metrics.get("trapped_intervals") or ()]


def _trapped_label(episodes) -> str:
    spans = ", ".join(f"{a:.3g}–{b:.3g} s" for a, b in episodes[:3])
    more = f" and {len(episodes) - 3} more" if len(episodes) > 3 else ""
    return f"trapped at an obstacle:\n{spans}{more}"


def _shade_trapped(result, axes) -> list:
    """Shade each trapped episode on every axes (time on x); returns its legend entry."""
    episodes = _trapped_intervals(result)
    if not episodes:
        return []
    for ax in axes:
        for a, b in episodes:
            ax.axvspan(a, b, **_TRAPPED_STYLE)
    style = {k: v for k, v in _TRAPPED_STYLE.items() if k != "zorder"}
    return [Patch(label=_trapped_label(episodes), **style)]


def _line_width(n: int) -> float:
    return 1.5 if n <= _LEGEND_MAX else max(0.4, 1.5 - 0.25 * np.log2(n / _LEGEND_MAX))


# -- time series per axis (Figs 3/8, 4/9, 7/12) ------------------------------


def _spike_threshold(arr: np.ndarray, ratio: float = 20.0) -> float | None:
    """A symlog threshold when a few samples dwarf the rest, else None.

    The paper's start (agents 1-2 m apart, h = 4 m) gives inputs near 200 m/s^2
    for a fraction of a second and below 10 m/s^2 after it; on a linear axis the
    rest of the run is a flat line.
    """
    mag = np.abs(arr)
    peak = float(mag.max()) if mag.size else 0.0
    typical = float(np.percentile(mag, 90)) if mag.size else 0.0
    if peak == 0.0 or typical <= 0.0 or peak < ratio * typical:
        return None
    return float(10.0 ** np.floor(np.log10(typical)))


def _per_axis(
    result,
    name: str,
    symbol: str,
    unit: str,
    kind: str,
    ax=None,
    legend: bool = True,
    yscale: str = "auto",
) -> Figure:
    t, arr = _with_event(result, name)
    n, d = arr.shape[1], arr.shape[2]
    if yscale not in ("auto", "linear", "symlog"):
        raise ValueError(f"yscale: ({yscale!r}) must be 'auto', 'linear' or 'symlog'")
    symlog = None
    if yscale != "linear" and name == "u":
        symlog = _spike_threshold(arr)
        if symlog is None and yscale == "symlog":
            symlog = max(float(np.percentile(np.abs(arr), 90)), 1e-12)
    fig, axes, owned = _axes(ax, d, figsize=(8.0, 1.2 + 2.1 * d))
    idx = _stride(t.size)
    colors = agent_colors(n)
    lw = _line_width(n)
    for k, (a, comp) in enumerate(zip(axes, _axis_names(d), strict=True)):
        for i in range(n):
            a.plot(t[idx], arr[idx, i, k], color=colors[i], linewidth=lw)
        label = comp if symbol == "" else f"${symbol}_{{{comp}}}$"
        if symlog is not None:
            a.set_yscale("symlog", linthresh=symlog, linscale=1.0)
        a.set_ylabel(f"{label} ({unit})")
        a.grid(True, alpha=0.3)
        a.set_xlim(t[0], max(t[-1], t[0] + 1e-9))
        if result.event is not None and name in ("x", "v"):
            _mark_event_time(result, axes, getattr(result.event, name), k)
    if result.event is not None and name not in ("x", "v"):
        _mark_event_time(result, axes)
    axes[-1].set_xlabel("t (s)")
    extra = _event_handle(result) + _shade_trapped(result, axes)
    if symlog is not None:
        extra.append(
            Line2D(
                [],
                [],
                linestyle="none",
                label=f"y: symlog, linear for |{symbol}| < {symlog:g} {unit}",
            )
        )
    _agent_key(fig, axes, n, owned, extra, legend)
    _finish(fig, axes, _title(result, kind), owned)
    return fig


def _positions(result, ax=None, legend=True):
    return _per_axis(result, "x", "", "m", "positions", ax, legend)


def _velocities(result, ax=None, legend=True):
    return _per_axis(result, "v", "v", "m/s", "velocities", ax, legend)


def _controls(result, ax=None, legend=True, yscale="auto"):
    return _per_axis(result, "u", "u", "m/s²", "controls", ax, legend, yscale)


# -- paths (Figs 5/10) -----------------------------------------------------------


def _fit_formation(points: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The desired formation placed on ``x`` ``(n, d)`` by least squares (rotation,
    reflection and translation; the distances ``h`` fix neither)."""
    p = points - points.mean(axis=0)
    rot, c = fit_rotation(p, x)
    return p @ rot + c


def _snapshot_indices(t: np.ndarray, snapshots) -> np.ndarray:
    if isinstance(snapshots, int | np.integer):
        k = max(int(snapshots), 2 if t.size > 1 else 1)
        return np.unique(np.linspace(0, t.size - 1, k).round().astype(int))
    times = np.asarray(snapshots, dtype=float).ravel()
    return np.unique(np.clip(np.searchsorted(t, times), 0, t.size - 1))


def obstacle_track(ob, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """A moving obstacle's centre over ``[t0, t1]`` (s), exactly: its path is piecewise
    linear in t (docs/equations.md §11.7), so the ends and the knots between them suffice.

    Returns
    -------
    times : ndarray, shape (K,)
        Seconds, increasing: ``t0``, the knots in ``(t0, t1)``, ``t1``.
    centers : ndarray, shape (K, d)
        ``ob.center_at(times)``, in metres.
    """
    knots = ob.knots()[0]
    inner = knots[(knots > t0) & (knots < t1)]
    times = np.unique(np.concatenate([[t0], inner, [t1]]))
    return times, ob.center_at(times).reshape(times.size, -1)


def _obstacle_reach(ob, t: np.ndarray) -> np.ndarray:
    """The centres ``(K, d)`` that bound where an obstacle is drawn over the times ``t``:
    its centre if still, else its track's knots (the extremes of a piecewise-linear
    path are among them)."""
    if not ob.moving:
        return ob.center[None]
    return obstacle_track(ob, float(t[0]), float(t[-1]))[1]


def _obstacle_patch(c, ob, dims, radius: float, **kw):
    """A ball's circle, or a shape's outline (grown by ``radius``), at ``c``."""
    if getattr(ob, "shape", None) is None:
        return Circle(c, radius, **kw)
    return Polygon(shape_outline(ob, c, dims, radius), closed=True, **kw)


def _obstacle_circles(ax, c, ob, *, faint: bool = False, dims=(0, 1)) -> list:
    """An obstacle's body (``r``, filled) and detection zone (``R``, dashed) at ``c``;
    ``faint``: where a moving one was at the start. A shape (§7) is drawn as its core
    grown by ``r`` and by ``R``."""
    alpha = 0.9 if not faint else 0.22
    lw = 1.0 if getattr(ob, "shape", None) is None or ob.radius > 0 else 2.5
    body = _obstacle_patch(
        c,
        ob,
        dims,
        ob.radius,
        facecolor="0.55",
        edgecolor="0.25",
        linewidth=lw,
        alpha=alpha,
        zorder=1,
    )
    zone = _obstacle_patch(
        c,
        ob,
        dims,
        ob.detection_radius,
        facecolor="none",
        edgecolor="0.25",
        linestyle="--",
        linewidth=1.0,
        alpha=1.0 if not faint else 0.3,
        zorder=1,
    )
    ax.add_patch(body)
    ax.add_patch(zone)
    return [body, zone]


def _draw_obstacles_2d(ax, result, dims, t_span=None, snap_times=(), snap_shades=()) -> list:
    """The obstacles in the plane ``dims``. A still one at its centre; a moving one
    (§11.7) where it is at the end ``t_span[1]`` (solid), at the start ``t_span[0]``
    (faint), its path between (dashed), and its body outlined at each of ``snap_times``
    in the shade of that formation snapshot."""
    patches = []
    dims = list(dims)
    for ob in result.scenario.obstacles:
        if not ob.moving:
            patches += _obstacle_circles(ax, ob.center[dims], ob, dims=dims)
            continue
        t0, t1 = t_span
        times, track = obstacle_track(ob, t0, t1)
        ax.plot(track[:, dims[0]], track[:, dims[1]], color="0.25", ls=(0, (6, 3)), lw=1.3)
        patches += _obstacle_circles(ax, track[0, dims], ob, faint=True, dims=dims)
        for ts, shade in zip(snap_times, snap_shades, strict=True):
            if t0 < ts < t1:
                ring = _obstacle_patch(
                    ob.center_at(ts)[dims],
                    ob,
                    dims,
                    ob.radius,
                    facecolor="none",
                    edgecolor=shade,
                    linewidth=1.0,
                    zorder=1,
                )
                ax.add_patch(ring)
                patches.append(ring)
        patches += _obstacle_circles(ax, track[-1, dims], ob, dims=dims)
    return patches


def _moving_handles(result, t_span) -> list:
    """Legend entries for the moving obstacles' start and path (none when all are still)."""
    if not any(ob.moving for ob in result.scenario.obstacles):
        return []
    return [
        Circle(
            (0, 0),
            1,
            facecolor="0.55",
            edgecolor="0.25",
            alpha=0.22,
            label=f"moving obstacle at t = {t_span[0]:.3g} s\n(solid: at t = {t_span[1]:.3g} s)",
        ),
        Line2D([], [], color="0.25", linestyle=(0, (6, 3)), lw=1.3, label="obstacle path (centre)"),
    ]


def _draw_plane(ax, result, dims, snapshots) -> list:
    """One planar view (``dims`` = the two coordinates shown); returns legend handles."""
    sc = result.scenario
    t, x = _with_event(result, "x")
    n = x.shape[1]
    colors = agent_colors(n)
    lw = _line_width(n)
    p = x[:, :, list(dims)]
    handles = []
    edges = formation_edges(sc.formation.distances)
    snaps = _snapshot_indices(result.t, snapshots)
    shades = [str(0.78 - 0.6 * rank / max(len(snaps) - 1, 1)) for rank in range(len(snaps))]
    if sc.obstacles:
        span = (float(t[0]), float(t[-1]))
        # moving obstacles: solid where they are at the end, as the agents' end markers
        snap_t = [float(result.t[s]) for s in snaps] if len(edges) else []
        _draw_obstacles_2d(ax, result, dims, span, snap_t, shades[: len(snap_t)])
        handles += [
            Circle((0, 0), 1, facecolor="0.55", edgecolor="0.25", label="obstacle (radius r)"),
            Line2D([], [], color="0.25", linestyle="--", label="detection radius R"),
        ]
        handles += _moving_handles(result, span)
    if len(edges):
        # Later snapshots are darker; the legend names their times (text labels collide).
        for s, shade in zip(snaps, shades, strict=True):
            ax.add_collection(LineCollection(p[s][edges], colors=shade, linewidths=1.0, zorder=2))
            handles.append(
                Line2D([], [], color=shade, label=f"formation at t = {result.t[s]:.3g} s")
            )
        episodes = _trapped_intervals(result)
        for t0, _ in episodes:  # where the group sat: its formation as the episode began
            s = int(min(np.searchsorted(result.t, t0 - 1e-9), result.t.size - 1))
            ax.add_collection(
                LineCollection(p[s][edges], colors=_TRAPPED_EDGE, linewidths=2.2, zorder=3)
            )
        if episodes:
            handles.append(
                Line2D(
                    [],
                    [],
                    color=_TRAPPED_EDGE,
                    linewidth=2.2,
                    label=_trapped_label(episodes) + "\n(formation as it began)",
                )
            )
        if result.status == "ok":
            fit = _fit_formation(sc.formation.points, x[-1])[:, list(dims)]
            ax.add_collection(
                LineCollection(
                    fit[edges], colors="k", linestyles=(0, (2, 2)), linewidths=1.0, zorder=3
                )
            )
            handles.append(
                Line2D(
                    [], [], color="k", linestyle=(0, (2, 2)), label="desired formation (fit to end)"
                )
            )
    idx = _stride(t.size)
    for i in range(n):
        ax.plot(p[idx, i, 0], p[idx, i, 1], color=colors[i], linewidth=lw, zorder=4)
    ms = 6 if n <= _LEGEND_MAX else 3
    ax.scatter(
        p[0, :, 0],
        p[0, :, 1],
        s=ms**2,
        c=colors,
        marker="o",
        edgecolors="k",
        linewidths=0.6,
        zorder=5,
    )
    ax.scatter(
        p[-1, :, 0],
        p[-1, :, 1],
        s=(ms * 1.2) ** 2,
        c=colors,
        marker="s",
        edgecolors="k",
        linewidths=0.6,
        zorder=5,
    )
    handles += [
        Line2D(
            [],
            [],
            marker="o",
            color="w",
            markerfacecolor="0.7",
            markeredgecolor="k",
            label=f"start (t = {t[0]:.3g} s)",
        ),
        Line2D(
            [],
            [],
            marker="s",
            color="w",
            markerfacecolor="0.7",
            markeredgecolor="k",
            label=f"end (t = {t[-1]:.3g} s)",
        ),
    ]
    ev = result.event
    if ev is not None and ev.agents:
        pe = ev.x[list(ev.agents)][:, list(dims)]
        ax.plot(pe[:, 0], pe[:, 1], **_EVENT_STYLE)
        handles += _event_handle(result)
    names = _axis_names(sc.dim)
    ax.set_xlabel(f"{names[dims[0]]} (m)")
    ax.set_ylabel(f"{names[dims[1]]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.ticklabel_format(style="sci", scilimits=(-3, 4), useMathText=True)
    ax.grid(True, alpha=0.3)
    return handles


def _draw_3d(ax, result) -> None:
    sc = result.scenario
    t, x = _with_event(result, "x")
    n = x.shape[1]
    colors = agent_colors(n)
    lw = _line_width(n)
    uu, vv = np.meshgrid(np.linspace(0, 2 * np.pi, 24), np.linspace(0, np.pi, 12))
    sphere = np.stack([np.cos(uu) * np.sin(vv), np.sin(uu) * np.sin(vv), np.cos(vv)])
    for ob in sc.obstacles:
        c = ob.center[:, None, None]
        if ob.moving:  # at the end (below, solid), at the start (faint), the path between
            _, track = obstacle_track(ob, float(t[0]), float(t[-1]))
            ax.plot(*track[:, :3].T, color="0.25", linestyle=(0, (6, 3)), linewidth=1.3)
            ax.plot_surface(
                *(track[0, :3, None, None] + ob.radius * sphere),
                color="0.55",
                alpha=0.2,
                linewidth=0,
            )
            c = track[-1, :, None, None]
        if ob.shape is not None:  # the core's hull (§7); its rounding r is not drawn
            from mpl_toolkits.mplot3d.art3d import Poly3DCollection

            verts = ob.shape.vertices + c[:, 0, 0]
            if len(ob.shape.faces):
                tris = [verts[list(f)] for f in ob.shape.faces]
                ax.add_collection3d(
                    Poly3DCollection(tris, facecolor="0.55", edgecolor="0.3", alpha=0.6)
                )
            else:
                for a, b in ob.shape.edges:
                    ax.plot(*verts[[a, b]].T, color="0.4", linewidth=2.5)
            continue
        body = c + ob.radius * sphere
        zone = c + ob.detection_radius * sphere
        ax.plot_surface(*body, color="0.55", alpha=0.8, linewidth=0)
        ax.plot_wireframe(
            *zone, color="0.3", linewidth=0.4, linestyles="--", alpha=0.5, rstride=2, cstride=2
        )
    idx = _stride(t.size)
    for i in range(n):
        ax.plot(x[idx, i, 0], x[idx, i, 1], x[idx, i, 2], color=colors[i], linewidth=lw)
    edges = formation_edges(sc.formation.distances)
    for s in (0, x.shape[0] - 1):
        for i, j in edges:
            ax.plot(*x[s, [i, j]].T, color="0.5" if s == 0 else "0.2", linewidth=0.8)
    ax.scatter(*x[0].T, c=colors, marker="o", edgecolors="k", depthshade=False)
    ax.scatter(*x[-1].T, c=colors, marker="s", edgecolors="k", depthshade=False)
    ev = result.event
    if ev is not None and ev.agents:
        ax.plot(*ev.x[list(ev.agents)].T, **_EVENT_STYLE)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    # Equal scale on all three axes over everything drawn, obstacles included.
    pts = [x.reshape(-1, 3)]
    for ob in sc.obstacles:
        for c in _obstacle_reach(ob, t):
            pts.append(c + ob.detection_radius * np.array([[-1.0] * 3, [1.0] * 3]))
    pts = np.concatenate(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    # Each axis spans its own data (a cube on the longest span left a flight along x
    # mostly empty space in y and z), and the box is shaped like the spans, so the
    # scale stays equal on all three; a flat axis keeps a fifth of the longest, to be seen.
    span = hi - lo
    longest = max(float(span.max()), 1e-9)
    span = np.maximum(span, 0.35 * longest) + 0.06 * longest
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
    ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
    ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
    ax.set_box_aspect(tuple(span / longest), zoom=0.95)
    for axis, share in zip((ax.xaxis, ax.yaxis, ax.zaxis), span / longest, strict=True):
        axis.set_major_locator(MaxNLocator(max(2, round(6 * share))))  # short axes: few ticks


def _paths_1d(result, ax, owned, fig):
    t, x = _with_event(result, "x")
    n = x.shape[1]
    colors = agent_colors(n)
    idx = _stride(t.size)
    for ob in result.scenario.obstacles:
        if ob.moving:  # x against t: the obstacle is a band that moves with t
            tt = np.union1d(t, obstacle_track(ob, float(t[0]), float(t[-1]))[0])
            c = ob.center_at(tt)[:, 0]
            ax.fill_between(tt, c - ob.radius, c + ob.radius, color="0.55", alpha=0.9, lw=0)
            for s in (-1, 1):
                ax.plot(tt, c + s * ob.detection_radius, color="0.25", linestyle="--", lw=1)
            continue
        c = float(ob.center[0])
        ax.axhspan(c - ob.radius, c + ob.radius, color="0.55", alpha=0.9, zorder=1)
        for s in (-1, 1):
            ax.axhline(c + s * ob.detection_radius, color="0.25", linestyle="--", linewidth=1)
    for i in range(n):
        ax.plot(t[idx], x[idx, i, 0], color=colors[i], linewidth=_line_width(n))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("x (m)")
    ax.grid(True, alpha=0.3)
    _mark_event_time(result, [ax], result.event.x if result.event else None, 0)
    extra = _event_handle(result)
    if result.scenario.obstacles:
        extra = [
            Circle((0, 0), 1, facecolor="0.55", label="obstacle (radius r)"),
            Line2D([], [], color="0.25", linestyle="--", label="detection radius R"),
        ] + extra
    _agent_key(fig, [ax], n, owned, extra)


_VIEWS = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def _plane_figsize(result, dims) -> tuple[float, float]:
    """A figure shaped like the data (equal aspect), so neither axis is mostly empty."""
    t, x = _with_event(result, "x")
    pts = [x[:, :, list(dims)].reshape(-1, 2)]
    for ob in result.scenario.obstacles:
        for c in _obstacle_reach(ob, t):
            pts.append(c[list(dims)] + ob.detection_radius * np.array([[-1.0, -1.0], [1.0, 1.0]]))
    span = np.ptp(np.concatenate(pts), axis=0)
    ratio = float(span[1] / span[0]) if span[0] > 0 else 1.0
    width = 6.5  # of the axes; the legend takes ~3 in more on the right
    return width + 3.2, float(np.clip(width * ratio, 3.0, 8.0)) + 1.1


def _all_figsize(result) -> tuple[float, float]:
    """The 3-D view and two projections: as tall as the flatter projection needs."""
    t, x = _with_event(result, "x")
    pts = [x.reshape(-1, x.shape[-1])[:, :3]]
    for ob in result.scenario.obstacles:
        for c in _obstacle_reach(ob, t):
            pts.append(c[:3] + ob.detection_radius * np.array([[-1.0] * 3, [1.0] * 3]))
    span = np.maximum(np.ptp(np.concatenate(pts), axis=0), 1e-9)
    ratio = max(span[1] / span[0], span[2] / span[0])
    n = result.scenario.n
    entries = (n if n <= _LEGEND_MAX else 1) + 6 + (result.event is not None)
    legend = 0.25 * -(-entries // _LEGEND_COLUMNS)  # rows of the legend below, in
    return 16.0, float(np.clip(4.6 * ratio, 2.0, 4.6)) + 1.0 + legend


def _paths(result, ax=None, snapshots=None, view=None, legend=True) -> Figure:
    d, n = result.scenario.dim, result.scenario.n
    if snapshots is None:  # many agents: start and end only, or the snapshots hide the paths
        snapshots = 4 if n <= _LEGEND_MAX else 2
    if d == 1:
        fig, axes, owned = _axes(ax, 1, figsize=(8.0, 4.0))
        _paths_1d(result, axes[0], owned, fig)
        _finish(fig, axes, _title(result, "paths"), owned)
        return fig
    if view is None:
        if d == 2:
            view = "xy"
        elif ax is None:
            view = "all"
        else:
            view = "3d" if getattr(ax, "name", "") == "3d" else "xy"
    allowed = ("xy",) if d == 2 else ("all", "3d", *_VIEWS)
    if view not in allowed:
        raise ValueError(f"view: ({view!r}) must be one of {', '.join(allowed)} for a {d}-D run")
    if ax is not None:
        if not isinstance(ax, Axes):
            raise ValueError("ax: paths draws on one Axes; pass one, or leave ax out")
        fig, owned, axes = _root(ax.figure), False, [ax]
    elif view == "all":
        fig = _figure(figsize=_all_figsize(result), layout="constrained")
        grid = fig.add_gridspec(1, 3, width_ratios=(1.15, 1.0, 1.0))
        axes = [
            fig.add_subplot(grid[0], projection="3d"),
            fig.add_subplot(grid[1]),
            fig.add_subplot(grid[2]),
        ]
        owned = True
    else:
        size = (8.5, 6.5) if view == "3d" else _plane_figsize(result, _VIEWS[view])
        fig = _figure(figsize=size, layout="constrained")
        axes = [fig.add_subplot(1, 1, 1, projection="3d" if view == "3d" else None)]
        owned = True
    handles: list = []
    if view in ("all", "3d"):
        _draw_3d(axes[0], result)
        if view == "all":
            axes[0].set_title("3-D view", fontsize="medium")
        planes = [(axes[1], "xy"), (axes[2], "xz")] if view == "all" else []
    else:
        planes = [(axes[0], view)]
    for a, v in planes:
        handles = _draw_plane(a, result, _VIEWS[v], snapshots)
        if d == 3:
            a.set_title(f"{v[0]}–{v[1]} projection", fontsize="medium")
            if view == "all":  # the panel shrinks to the data, not the data to the panel
                a.set_aspect("equal", adjustable="box")
    if not planes:  # the 3-D view alone: its own legend entries
        handles = _event_handle(result)
    if n > _LEGEND_MAX:
        handles = [Line2D([], [], color="0.4", label=f"paths of {n} agents")] + handles
    _agent_key(fig, axes, n, owned, handles, legend, below=view == "all")
    _finish(fig, axes, _title(result, "paths"), owned)
    return fig


# -- distances (Figs 6/11) -----------------------------------------------------


_PAIRS_MAX = 10  # pairs drawn one line each (tab10 colours, a readable legend)


def _pair_errors(x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``| ||x_i - x_j|| - h_ij |`` of one state ``x (n, d)``: ``(n, n)``, zero diagonal."""
    diff = x[:, None, :] - x[None, :, :]
    return np.abs(np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)) - h)


def worst_pair(x: np.ndarray, h: np.ndarray) -> tuple[int, int] | None:
    """The pair ``(i, j)``, ``i < j``, of largest ``| ||x_i - x_j|| - h_ij |`` in the state
    ``x (n, d)``: at the final state, the pair that sets ``formation_error``. None for n < 2."""
    n = x.shape[0]
    if n < 2:
        return None
    err = np.triu(_pair_errors(x, h), 1)
    i, j = np.unravel_index(int(np.argmax(err)), err.shape)
    return int(i), int(j)


def _formation_pairs(x_final: np.ndarray, h: np.ndarray) -> tuple[list[tuple[int, int]], int]:
    """The pairs that matter: the formation's edges (:func:`formation_edges`) and the
    worst pair at the end, at most :data:`_PAIRS_MAX`; returns them and the worst's index.

    With more edges than fit, the edges of largest final error are kept; the worst pair
    always is (it may be a diagonal, which is no edge: a pentagon's, say).
    """
    worst = worst_pair(x_final, h)
    if worst is None:
        return [], -1
    err = _pair_errors(x_final, h)
    edges = [(int(i), int(j)) for i, j in formation_edges(h)]
    others = [e for e in edges if e != worst]
    if len(others) > _PAIRS_MAX - 1:
        others = sorted(others, key=lambda e: -err[e])[: _PAIRS_MAX - 1]
    out = sorted({*others, worst})
    return out, out.index(worst)


def _pairs(n: int, pairs) -> list[tuple[int, int]]:
    if isinstance(pairs, str):
        if pairs == "consecutive":
            if n < 2:
                return []
            return [(0, 1)] if n == 2 else [(i, (i + 1) % n) for i in range(n)]
        if pairs == "all":
            if n > 6:
                raise ValueError(
                    f"pairs: 'all' draws n(n-1)/2 = {n * (n - 1) // 2} lines; "
                    "use it for n <= 6, or pass a list of (i, j)"
                )
            return [(i, j) for i in range(n) for j in range(i + 1, n)]
        raise ValueError(
            f"pairs: ({pairs!r}) must be 'formation', 'consecutive', 'all' or a list of "
            "(i, j) pairs (from 0)"
        )
    out = [(int(i), int(j)) for i, j in pairs]
    for i, j in out:
        if not (0 <= i < n and 0 <= j < n and i != j):
            raise ValueError(f"pairs: ({i}, {j}) must be two different agents in 0..{n - 1}")
    return out


def _pair_label(i: int, j: int) -> str:
    return f"‖x{i} − x{j}‖"


def _distances(result, ax=None, pairs="formation", legend=True) -> Figure:
    sc = result.scenario
    t, x = _with_event(result, "x")
    h = sc.formation.distances
    worst = -1
    if isinstance(pairs, str) and pairs == "formation":
        pl, worst = _formation_pairs(x[-1], h)
    else:
        pl = _pairs(sc.n, pairs)
    fig, axes, owned = _axes(ax, 2, figsize=(8.0, 6.4))
    top, bottom = axes
    if not pl:
        top.text(
            0.5, 0.5, "one agent: no distances", ha="center", va="center", transform=top.transAxes
        )
    idx = _stride(t.size)
    cmap = colormaps["tab10"] if len(pl) <= 10 else colormaps["viridis"]
    colors = cmap.colors[: len(pl)] if len(pl) <= 10 else cmap(np.linspace(0, 1, len(pl)))
    lw = _line_width(len(pl))
    tiny = 1e-12
    many = len(pl) > 10
    errors = []
    for k, (c, (i, j)) in enumerate(zip(colors, pl, strict=True)):
        dist = np.linalg.norm(x[idx, i] - x[idx, j], axis=-1)
        label, width = _pair_label(i, j), lw
        if k == worst:  # the pair that sets formation_error: named, and drawn thicker
            label, width = f"{label}: worst at the end\n(sets formation_error)", 2.6 * lw
        top.plot(t[idx], dist, color=c, linewidth=width, label=label, zorder=3 if k == worst else 2)
        errors.append(np.maximum(np.abs(dist - h[i, j]), tiny))
        if not many:
            bottom.plot(t[idx], errors[-1], color=c, linewidth=width, zorder=3 if k == worst else 2)
    if many:  # hundreds of crossing lines say nothing; their envelope does
        errors = np.array(errors)
        bottom.plot(t[idx], errors.max(axis=0), color="k", linewidth=1.3, label="max over pairs")
        bottom.plot(
            t[idx], np.median(errors, axis=0), color="0.5", linewidth=1.3, label="median over pairs"
        )
        bottom.legend(fontsize="small", loc="best")
    refs = np.unique(np.round([h[i, j] for i, j in pl], 9))
    top.relim()
    span = max(float(np.ptp(np.append(refs, top.dataLim.intervaly))), 1e-12)
    last = -np.inf
    for value in refs:
        top.axhline(value, color="k", linestyle="--", linewidth=0.9, zorder=0)
        if value - last > 0.04 * span and refs.size <= 8:  # labels that would overlap: skip
            top.annotate(
                f"h = {value:.3g} m",
                (1.0, value),
                xycoords=("axes fraction", "data"),
                xytext=(3, 0),
                textcoords="offset points",
                va="center",
                fontsize="x-small",
            )
            last = value
    bottom.axhline(sc.formation_tolerance, color="0.3", linestyle=":", linewidth=1.0)
    bottom.set_yscale("log")
    bottom.yaxis.set_minor_formatter(NullFormatter())
    top.set_ylabel("distance (m)")
    bottom.set_ylabel("|‖xi − xj‖ − hij| (m)")
    bottom.set_xlabel("t (s)")
    for a in axes:
        a.grid(True, alpha=0.3)
        a.set_xlim(t[0], max(t[-1], t[0] + 1e-9))
    _mark_event_time(result, axes)
    handles = [
        Line2D([], [], color="k", linestyle="--", label="desired $h_{ij}$"),
        Line2D([], [], color="0.3", linestyle=":", label=f"tolerance {sc.formation_tolerance:g} m"),
    ]
    handles += _event_handle(result) + _shade_trapped(result, axes)
    if legend:
        if len(pl) <= 10:
            lines = top.get_lines()[: len(pl)]
            handles = lines + handles
        else:
            what = "(i, i+1)" if pairs == "consecutive" else "drawn"
            handles = [Line2D([], [], color="0.4", label=f"{len(pl)} pairs {what}")] + handles
        edges = {(int(i), int(j)) for i, j in formation_edges(h)}
        drawn = len(edges.intersection(pl))
        if worst >= 0 and drawn < len(edges):  # capped: say which edges are drawn
            note = f"{drawn} of {len(edges)} edges:\nthose of largest final error"
            handles.append(Line2D([], [], color="none", label=note))
        if owned:
            fig.legend(handles=handles, loc="outside right upper", fontsize="small", frameon=False)
        else:
            top.legend(handles=handles, fontsize="small")
    _finish(fig, axes, _title(result, "distances"), owned)
    return fig


# -- Lyapunov function and terms -------------------------------------------------


def _lyapunov(result, ax=None, legend=True) -> Figure:
    t, V = result.t, result.lyapunov
    fig, axes, owned = _axes(ax, 1, figsize=(8.0, 4.2))
    a = axes[0]
    idx = _stride(t.size)
    a.plot(t[idx], V[idx], color="k", linewidth=1.5, label="V(t), eq. (17)")
    if V.size and (V > 0).all() and V.max() > 30.0 * V.min():
        a.set_yscale("log")
        a.yaxis.set_minor_formatter(NullFormatter())
    handles = [a.get_lines()[0]]
    if V.size > 1:
        dv = np.diff(V)
        k = int(np.argmax(dv))
        tol = 1e-6 * max(1.0, abs(float(V[0])))
        rising = dv[k] > tol
        mark = a.plot(
            t[k + 1],
            V[k + 1],
            marker="^" if rising else "o",
            markersize=8,
            color="red" if rising else "tab:green",
            linestyle="none",
            zorder=5,
            label=(
                f"largest rise ΔV = {dv[k]:+.3g} at t = {t[k + 1]:.3g} s"
                if rising
                else f"never rises: max ΔV = {dv[k]:+.3g} at t = {t[k + 1]:.3g} s"
            ),
        )
        handles += mark
    _mark_event_time(result, axes)
    handles += _event_handle(result) + _shade_trapped(result, axes)
    a.set_xlabel("t (s)")
    a.set_ylabel("V (m²/s²)")
    a.grid(True, which="both", alpha=0.3)
    a.set_xlim(t[0], max(t[-1], t[0] + 1e-9))
    if legend:
        a.legend(handles=handles, fontsize="small", loc="best")
    _finish(fig, axes, _title(result, "lyapunov"), owned)
    return fig


def _terms(result, ax=None, legend=True) -> Figure:
    terms = dict(result.u_terms)
    t = result.t
    n = result.scenario.n
    fig, axes, owned = _axes(ax, len(terms), figsize=(8.0, 1.2 + 2.0 * len(terms)))
    idx = _stride(t.size)
    colors = agent_colors(n)
    lw = _line_width(n)
    for a, (name, arr) in zip(axes, terms.items(), strict=True):
        norm = np.linalg.norm(arr[idx], axis=-1)
        if not norm.any():
            a.text(
                0.5,
                0.5,
                f"zero at every sample ({name} term never acts)",
                ha="center",
                va="center",
                transform=a.transAxes,
                color="0.4",
            )
            a.set_yticks([])
        else:
            for i in range(n):
                a.plot(t[idx], norm[:, i], color=colors[i], linewidth=lw)
            if (norm > 0).all() and norm.max() > 30.0 * norm.min():
                a.set_yscale("log")
                a.yaxis.set_minor_formatter(NullFormatter())
        a.set_ylabel(f"{name} term\n‖u_i‖ (m/s²)")
        a.grid(True, alpha=0.3)
        a.set_xlim(t[0], max(t[-1], t[0] + 1e-9))
    _mark_event_time(result, axes)
    axes[-1].set_xlabel("t (s)")
    extra = _event_handle(result) + _shade_trapped(result, axes)
    _agent_key(fig, axes, n, owned, extra, legend)
    _finish(fig, axes, _title(result, "terms"), owned)
    return fig


_DRAW = {
    "positions": _positions,
    "velocities": _velocities,
    "paths": _paths,
    "distances": _distances,
    "controls": _controls,
    "lyapunov": _lyapunov,
    "terms": _terms,
}
