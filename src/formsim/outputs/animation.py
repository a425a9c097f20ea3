"""An animated GIF of a run: agents with trails, obstacles and the formation edges.

Drawn on a pyplot-free :class:`matplotlib.figure.Figure` and written frame by
frame with :class:`matplotlib.animation.PillowWriter`, so it needs no display.
3-D runs are shown in their x-y projection; 1-D runs on the x axis.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon

from ..checks import integer
from ..errors import FormsimError
from .plotting import (
    _LEGEND_MAX,
    agent_colors,
    agent_labels,
    formation_edges,
    missing_glyphs,
    obstacle_track,
    shape_outline,
)

__all__ = ["save_animation", "check_animation_options"]

_SIZE_RANGE = (100, 4000)  # pixels, each side: smaller is unreadable, larger is megabytes/frame


def check_animation_options(
    size=None, fps=20, trail=None, max_frames=150, *, option_prefix: str = ""
) -> tuple[tuple[int, int] | None, int, float | None, int]:
    """Check the options of :func:`save_animation`; return them normalised.

    ``option_prefix`` prefixes the names in messages (``"--gif-"`` gives ``--gif-fps``).

    Raises
    ------
    FormsimError
        One line naming the option: ``size`` not two whole numbers of pixels in
        [100, 4000], ``fps`` not a whole number >= 1, ``trail`` negative or not finite,
        ``max_frames`` below 2.
    """
    pre = option_prefix
    fps = integer(f"{pre}fps", fps, minimum=1)
    if fps > 100:
        raise FormsimError(f"{pre}fps", f"({fps}) must be <= 100 (GIF frames last 10 ms or more)")
    max_frames = integer("max_frames", max_frames, minimum=2)
    if size is not None:
        try:
            w, h = size
        except (TypeError, ValueError):
            raise FormsimError(
                f"{pre}size", f"({size!r}) must be (width, height) in pixels, e.g. (800, 400)"
            ) from None
        w, h = integer(f"{pre}size", w), integer(f"{pre}size", h)
        lo, hi = _SIZE_RANGE
        if not (lo <= w <= hi and lo <= h <= hi):
            raise FormsimError(
                f"{pre}size", f"({w}x{h}) must be between {lo} and {hi} pixels on each side"
            )
        size = (w, h)
    if trail is not None:
        if isinstance(trail, bool) or not isinstance(trail, int | float | np.floating | np.integer):
            raise FormsimError(f"{pre}trail", f"expected a number of seconds, got {trail!r}")
        trail = float(trail)
        if not (np.isfinite(trail) and trail >= 0):
            raise FormsimError(f"{pre}trail", f"({trail:g}) must be finite seconds, >= 0")
    return size, fps, trail, max_frames


def _planar(arr: np.ndarray) -> np.ndarray:
    """The first two coordinates of ``(..., d)``; 1-D runs get y = 0."""
    if arr.shape[-1] >= 2:
        return arr[..., :2]
    return np.concatenate([arr, np.zeros_like(arr)], axis=-1)


def save_animation(
    result,
    path,
    fps: int = 20,
    max_frames: int = 150,
    dpi: float = 80,
    size: tuple[int, int] | None = None,
    trail: float | None = None,
) -> Path:
    """Write an animated GIF of ``result``.

    Parameters
    ----------
    result : Result
        From :func:`formsim.simulate`.
    path : str or Path
        The ``.gif`` to write; its folder is created if missing.
    fps : int
        Frames per second of the GIF.
    max_frames : int
        At most this many frames, evenly spaced over the stored samples (plus the
        event state, when the run ended in one).
    dpi : float
        Resolution (dots per inch) at which text and lines are drawn.
    size : (int, int), optional
        ``(width, height)`` of the GIF in pixels. Default: 560 pixels (7 in) of plot
        wide, plus the legend, and a height that follows the data's shape.
    trail : float, optional
        Length of the trail behind each agent in simulated seconds; ``0`` draws none.
        Default: the whole path so far.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FormsimError
        An option out of range (:func:`check_animation_options`).
    """
    size, fps, trail, max_frames = check_animation_options(size, fps, trail, max_frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sc = result.scenario
    t, x = result.t, result.x
    ev = result.event
    if ev is not None and ev.t > t[-1]:
        t = np.append(t, ev.t)
        x = np.concatenate([x, ev.x[None]], axis=0)
    p = _planar(x)
    n = p.shape[1]
    frames = np.unique(np.linspace(0, t.size - 1, min(max_frames, t.size)).round().astype(int))
    if frames.size < 2 and t.size >= 1:  # one stored sample: show it twice, still a movie
        frames = np.array([0, t.size - 1])

    pts = [p.reshape(-1, 2)]
    box = np.array([[-1.0, -1.0], [1.0, 1.0]])
    for ob in sc.obstacles:
        if ob.moving:  # every place it is drawn: its track's knots bound them
            track = _planar(obstacle_track(ob, float(t[0]), float(t[-1]))[1])
            pts += [c + ob.detection_radius * box for c in track]
        else:
            pts.append(_planar(ob.center) + ob.detection_radius * box)
    pts = np.concatenate(pts)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.05 * max(float((hi - lo).max()), 1.0)
    lo, hi = lo - pad, hi + pad
    # Shape the frame like the data (equal aspect), so it is not mostly blank.
    ratio = float((hi[1] - lo[1]) / (hi[0] - lo[0]))
    keyed = n <= _LEGEND_MAX  # a legend of agents, to the right of the plot
    if size is None:
        figsize = (7.0 + (1.3 if keyed else 0.0), float(np.clip(6.2 * ratio, 2.5, 6.5)) + 1.0)
    else:
        figsize = (size[0] / dpi, size[1] / dpi)
    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    ax = fig.add_subplot()
    colors = agent_colors(n)
    # still obstacles go into the background image; moving ones (§11.7) are redrawn
    # at each frame's time: (obstacle, body, zone)
    movers = []
    for ob in sc.obstacles:
        c = _planar(ob.center)
        if ob.shape is not None:  # its core grown by r and by R (§7), in the x-y plane
            body = Polygon(
                shape_outline(ob, c, (0, 1), ob.radius),
                facecolor="0.55",
                edgecolor="0.25",
                linewidth=1.0 if ob.radius > 0 else 2.5,
                zorder=1,
            )
            zone = Polygon(
                shape_outline(ob, c, (0, 1), ob.detection_radius),
                facecolor="none",
                edgecolor="0.25",
                linestyle="--",
                zorder=1,
            )
        else:
            body = Circle(c, ob.radius, facecolor="0.55", edgecolor="0.25", zorder=1)
            zone = Circle(
                c,
                ob.detection_radius,
                facecolor="none",
                edgecolor="0.25",
                linestyle="--",
                zorder=1,
            )
        ax.add_patch(body)
        ax.add_patch(zone)
        if ob.moving:
            movers.append((ob, body, zone))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)" if sc.dim >= 2 else "")
    ax.grid(True, alpha=0.3)
    view = {1: " (on the x axis)", 2: "", 3: " (x–y projection)"}.get(sc.dim, " (x1–x2)")
    title = f"{sc.name}{view}"
    if result.status != "ok" and ev is not None:
        title += f"\n[{result.status} at t = {ev.t:.4g} s]"
    ax.set_title(title, fontsize="medium")

    lw = 1.2 if n <= _LEGEND_MAX else 0.5
    ax.scatter(
        p[0, :, 0],
        p[0, :, 1],
        s=16 if n <= _LEGEND_MAX else 4,
        facecolors="none",
        edgecolors=colors,
        linewidths=0.8,
        zorder=2,
    )  # where each trail starts
    trails = [
        ax.plot([], [], color=colors[i], linewidth=lw, alpha=0.7, zorder=3)[0] for i in range(n)
    ]
    links = LineCollection([], colors="0.2", linewidths=1.0, zorder=4)
    ax.add_collection(links)
    dots = ax.scatter(
        p[0, :, 0],
        p[0, :, 1],
        s=36 if n <= _LEGEND_MAX else 10,
        c=colors,
        edgecolors="k",
        linewidths=0.5,
        zorder=5,
    )
    stamp = ax.text(
        0.02,
        0.97,
        "",
        transform=ax.transAxes,
        va="top",
        ha="left",
        fontsize="small",
        bbox=dict(facecolor="white", alpha=0.8, edgecolor="none"),
    )
    if keyed:
        # Outside the axes: inside, it hid the agents wherever they ended (the final
        # formation sat under "lower right" in paper-b).
        ax.legend(
            handles=[
                Line2D([], [], color=colors[i], marker="o", label=lab)
                for i, lab in enumerate(agent_labels(n))
            ],
            fontsize="x-small",
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            borderaxespad=0.0,
            frameon=False,
        )
    else:
        stamp.set_text(f"{n} agents")
    mark = ax.plot(
        [],
        [],
        color="red",
        marker="x",
        markersize=10,
        markeredgewidth=2.2,
        linestyle="none",
        zorder=10,
    )[0]

    # Draw everything that does not move once, into a background image; each frame
    # then draws only the image, the trails, dots, edges and time stamp (text layout
    # of ticks and legend made frames 5x slower).
    moving = [*trails, links, dots, stamp, mark, *(a for _, *pair in movers for a in pair)]
    for artist in moving:
        artist.set_visible(False)
    canvas = FigureCanvasAgg(fig)
    with missing_glyphs():  # the title holds the scenario's name, in any script
        fig.draw_without_rendering()
        fig.set_layout_engine(None)  # None, not "none": a placeholder engine redraws per save
        canvas.draw()
    background = np.asarray(canvas.buffer_rgba()).copy()
    drawn = {id(a) for _, *pair in movers for a in pair}
    static = [
        *(a for a in ax.patches if id(a) not in drawn),
        ax.title,
        *([ax.legend_] if ax.legend_ is not None else []),
    ]
    for artist in static:
        artist.set_visible(False)
    ax.set_axis_off()
    fig.figimage(background, zorder=-1, origin="upper")
    for artist in moving:
        artist.set_visible(True)
    moving = (trails, links, dots, stamp, mark, movers)
    # Trails through at most ~1000 samples: long runs (8000 samples) drew 8x slower.
    trail_idx = np.unique(np.linspace(0, t.size - 1, min(t.size, 1000)).round().astype(int))
    writer = PillowWriter(fps=int(fps))
    # Written under a temporary name and renamed, as atomic_write does (Pillow picks
    # the format from the suffix, so the temporary keeps ".gif").
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.tmp{path.suffix}")
    try:
        with missing_glyphs():
            _write_frames(
                writer, fig, tmp, dpi, frames, trail_idx, trail, t, p, ev, n, result, moving
            )
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _write_frames(writer, fig, tmp, dpi, frames, trail_idx, trail, t, p, ev, n, result, moving):
    trails, links, dots, stamp, mark, movers = moving
    edges = formation_edges(result.scenario.formation.distances)
    with writer.saving(fig, str(tmp), dpi):
        for k in frames:
            for ob, body, zone in movers:  # where the obstacle is at this frame's time
                c = _planar(ob.center_at(t[k]))
                if ob.shape is not None:
                    body.set_xy(shape_outline(ob, c, (0, 1), ob.radius))
                    zone.set_xy(shape_outline(ob, c, (0, 1), ob.detection_radius))
                else:
                    body.set_center(c)
                    zone.set_center(c)
            past = trail_idx[trail_idx < k]
            if trail is not None:
                past = past[t[past] >= t[k] - trail]
            past = np.append(past, k)
            for i, line in enumerate(trails):
                line.set_data(p[past, i, 0], p[past, i, 1])
            dots.set_offsets(p[k])
            links.set_segments(p[k][edges] if len(edges) else [])
            label = f"t = {t[k]:6.2f} s"
            if n > _LEGEND_MAX:
                label += f"   ({n} agents)"
            if ev is not None and k == t.size - 1 and ev.agents:
                pe = _planar(ev.x[list(ev.agents)])
                mark.set_data(pe[:, 0], pe[:, 1])
                label += f"\n{result.status}: {ev.kind} event"
            stamp.set_text(label)
            writer.grab_frame()
