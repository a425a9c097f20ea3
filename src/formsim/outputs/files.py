"""Writing a run to disk: summary.json, trajectory.csv/.npz, scenario.toml (and figures).

The ``summary.json`` schema is documented in ``docs/outputs.md``. Every number in
it is finite or ``null``; wall-clock timings are left out so that re-running the
written ``scenario.toml`` reproduces the file byte for byte.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import FormsimError
from ..results import Result
from .atomic import FreshDir, atomic_write
from .run_data import event_summary, filtered_input

__all__ = [
    "summary_dict",
    "network_summary",
    "world_summary",
    "graph_changes_csv",
    "write_run",
    "write_run_into",
    "SUMMARY_KEYS",
    "RUN_OUTPUTS",
    "check_pgfplots",
    "NETWORK_LINKS_MAX",
    "WORLD_WINDOWS_MAX",
]

RUN_OUTPUTS = (
    "summary.json",
    "trajectory.csv",
    "trajectory.npz",
    "scenario.toml",
    "*.png",
    "*.svg",
    "*.pgf.csv",
    "animation.gif",
    "replay.html",
)
"""Glob patterns of the names :func:`write_run` writes (an existing folder holding
anything else is not replaced without ``force``)."""

SUMMARY_KEYS = (
    "formsim_version",
    "scenario",
    "status",
    "outcome",
    "message",
    "t_final",
    "final",
    "metrics",
    "event",
    "solver",
    "n_agents",
    "dim",
)


#: ``summary.json``'s ``network`` block holds the ``n x n`` per-link lists up to this many
#: agents (3 n² numbers); above, they are null (``network.per_link`` false).
NETWORK_LINKS_MAX = 100


def network_summary(report: dict, n: int) -> dict:
    """``summary.json``'s ``network`` block: the report of
    :func:`formsim.metrics_network.network_report` without its ``age_series`` (data for
    ``network.png``), and without the ``n x n`` lists past :data:`NETWORK_LINKS_MAX`
    agents (a summary, not the data)."""
    block = {k: v for k, v in report.items() if k != "age_series"}
    keep = n <= NETWORK_LINKS_MAX
    block["per_link"] = keep
    if not keep:
        if block.get("packets") is not None:
            block["packets"] = {**block["packets"], "delivered": None, "lost": None}
        block["age"] = {**block["age"], "mean_per_link": None}
    return block


#: ``summary.json``'s ``world`` block lists at most this many joint-connectivity windows
#: (the first ones; ``world.joint.windows_listed`` says how many, ``count`` how many in all).
WORLD_WINDOWS_MAX = 200


def graph_changes_csv(log) -> str:
    """``graph.csv``: one row per change of the graph, ``t`` (s), ``change`` (``switch``:
    the schedule's next graph; ``on`` / ``off``: a proximity link, both directions),
    ``i``, ``j`` (the link's agents; empty for a switch), ``links`` (directed links after
    the change)."""
    rows = ["t,change,i,j,links"]
    events = {float(e[0]): [] for e in log.events}
    for t, i, j, on in log.events:
        events[float(t)].append((int(i), int(j), "on" if on else "off"))
    for k in range(1, len(log.times)):
        t = float(log.times[k])
        links = int(np.count_nonzero(log.adjacency[k]))
        if t in events:
            rows += [f"{t!r},{what},{i},{j},{links}" for i, j, what in events[t]]
        else:
            rows.append(f"{t!r},switch,,,{links}")
    return "\n".join(rows) + "\n"


def world_summary(report: dict) -> dict:
    """``summary.json``'s ``world`` block: the report of
    :func:`formsim.metrics_world.world_report` without its ``series`` and
    ``events_series`` (data for ``world.png``), and with at most
    :data:`WORLD_WINDOWS_MAX` windows (a summary, not the data)."""
    block = {k: v for k, v in report.items() if k not in ("series", "events_series")}
    joint = dict(block["joint"])
    joint["windows"] = joint["windows"][:WORLD_WINDOWS_MAX]
    joint["windows_listed"] = len(joint["windows"])
    block["joint"] = joint
    return block


#: ``summary.json``'s ``final`` for a scenario stored sparsely: where the final state is.
FINAL_POINTER = {"file": "trajectory.npz", "x": "x_final", "v": "v_final"}


def summary_dict(result: Result) -> dict:
    """The content of ``summary.json`` for one run."""
    ev = result.event
    final_x = ev.x if ev is not None else result.x[-1]
    final_v = ev.v if ev is not None else result.v[-1]
    event = event_summary(ev)
    # Timings and whether this process compiled the kernels vary between reruns.
    solver = {k: v for k, v in result.stats.items() if k not in ("wall_time", "compiled")}
    sc = result.scenario
    final = {"x": final_x.tolist(), "v": final_v.tolist()}
    if getattr(sc, "sparse", False):
        # n x d numbers of a large swarm are data, not a summary: they go in the npz
        # (write_run_into writes them as x_final, v_final), and summary.json points there.
        final = dict(FINAL_POINTER)
    out = {
        "formsim_version": __version__,
        "scenario": sc.name,
        "status": result.status,
        # what happened (formsim.outcome); status says only how the integration ended
        "outcome": result.outcome,
        "message": result.message,
        "t_final": result.metrics["t_final"],
        "n_agents": sc.n,
        "dim": sc.dim,
        "final": final,
        "metrics": result.metrics,
        "event": event,
        "solver": solver,
    }
    if getattr(result, "network", None) is not None:
        out["network"] = network_summary(result.network, sc.n)
    if getattr(result, "world", None) is not None:
        out["world"] = world_summary(result.world)
    return out


def write_trajectory_csv(result: Result, path: Path) -> None:
    """Long form: one row per time and agent, ``t, agent, x, y[, z], vx, vy[, vz], ux, ...``.

    For a scenario stored sparsely (``scenario.sparse``) only the seeded agent sample of
    the figures (:func:`formsim.outputs.swarm_figures.agent_sample`) is written: the
    ``agent`` column holds their indices; ``trajectory.npz`` holds every agent.
    """
    axes = (
        "xyz"[: result.scenario.dim]
        if result.scenario.dim <= 3
        else [f"q{k}" for k in range(result.scenario.dim)]
    )
    cols = ["t", "agent", *axes, *(f"v{a}" for a in axes), *(f"u{a}" for a in axes)]
    T, n, d = result.x.shape
    x, v, u = result.x, result.v, result.u
    who = np.arange(n)
    if getattr(result.scenario, "sparse", False):
        from .swarm_figures import agent_sample

        who = agent_sample(n)
        x, v, u = x[:, who], v[:, who], u[:, who]
    t = np.repeat(result.t, who.size)[:, None]
    agent = np.tile(who, T)[:, None]
    body = np.hstack([t, agent, x.reshape(-1, d), v.reshape(-1, d), u.reshape(-1, d)])
    fmt = ["%.10g", "%d"] + ["%.17g"] * (3 * d)
    import io

    buf = io.StringIO()
    np.savetxt(buf, body, delimiter=",", header=",".join(cols), comments="", fmt=fmt)
    atomic_write(path, buf.getvalue().encode())


def check_pgfplots(scenario, option: str = "pgfplots") -> None:
    """Refuse pgfplots tables for a scenario stored sparsely, which draws swarm figures
    (:mod:`formsim.outputs.swarm_figures`), not the standard six the tables hold."""
    if getattr(scenario, "sparse", False):
        raise FormsimError(
            option,
            "writes the data of the six standard figures, which a scenario stored sparsely "
            "(more than 1000 agents) does not draw; leave it out",
        )


def write_run(
    result: Result,
    out_dir: str | Path,
    *,
    plots: bool = True,
    animate: bool = False,
    force: bool = False,
    animation: dict | None = None,
    pgfplots: bool = False,
    html: bool = True,
) -> list[Path]:
    """Write every output of one run as the folder ``out_dir``, replacing it whole.

    The files are written into a new folder beside ``out_dir``, which then replaces
    it (:class:`~formsim.outputs.atomic.FreshDir`): ``out_dir`` holds this run's files
    and no other, or, if writing fails (a full disk), what it held before.

    Parameters
    ----------
    result : Result
    out_dir : str or Path
        The output folder; an existing one is replaced if it holds only names of
        :data:`RUN_OUTPUTS`, else refused unless ``force``.
    plots, animate : bool
        Write the figures; write ``animation.gif``.
    force : bool
        Replace an existing ``out_dir`` whatever it holds.
    animation : dict, optional
        Keyword arguments of :func:`~formsim.outputs.animation.save_animation`
        (``size``, ``fps``, ``trail``).
    pgfplots : bool
        Also write ``<kind>.pgf.csv``, the data of each standard figure
        (:mod:`formsim.outputs.pgfplots`); not for a scenario stored sparsely.
    html : bool
        Write ``replay.html``, the interactive replay (:mod:`formsim.outputs.replay`).

    Returns
    -------
    list of Path
        The paths written, inside ``out_dir``.
    """
    fresh = FreshDir(out_dir, RUN_OUTPUTS, force=force, option="out_dir")
    with fresh as tmp:
        written = write_run_into(
            result,
            tmp,
            plots=plots,
            animate=animate,
            animation=animation,
            pgfplots=pgfplots,
            html=html,
        )
    return [fresh.target / p.relative_to(tmp) for p in written]


def write_run_into(
    result: Result,
    out_dir: str | Path,
    *,
    plots: bool = True,
    animate: bool = False,
    animation: dict | None = None,
    pgfplots: bool = False,
    html: bool = True,
) -> list[Path]:
    """Write every output of one run into the folder ``out_dir``, file by file.

    Each file is replaced atomically, but the folder is not: files of an earlier run
    that this one does not write stay. Use it on a fresh folder (the CLI's
    :class:`~formsim.outputs.atomic.FreshDir`); :func:`write_run` does both.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    summary = out / "summary.json"
    # allow_nan=False: a non-finite number is a defect upstream (metrics report an
    # overflow as None); raise rather than write Infinity or NaN, which is not JSON.
    text = json.dumps(summary_dict(result), indent=2, ensure_ascii=False, allow_nan=False)
    atomic_write(summary, (text + "\n").encode())
    written.append(summary)
    csv = out / "trajectory.csv"
    write_trajectory_csv(result, csv)
    written.append(csv)
    npz = out / "trajectory.npz"
    arrays = {
        "t": result.t,
        "x": result.x,
        "v": result.v,
        "u": result.u,
        "lyapunov": result.lyapunov,
    }
    arrays.update({f"u_{k}": a for k, a in result.u_terms.items()})
    if getattr(result.scenario, "sparse", False):  # summary.json's final points here
        ev = result.event
        arrays["x_final"] = ev.x if ev is not None else result.x[-1]
        arrays["v_final"] = ev.v if ev is not None else result.v[-1]
    if filtered_input(result):
        arrays["u_nominal"] = result.u_nominal
    atomic_write(npz, lambda f: np.savez_compressed(f, **arrays))
    written.append(npz)
    toml = out / "scenario.toml"
    atomic_write(toml, result.scenario.to_toml().encode())
    written.append(toml)
    log = getattr(result, "world_log", None)
    if log is not None:  # every change of the graph (§11.5-11.6), in time order
        path = out / "graph.csv"
        atomic_write(path, graph_changes_csv(log).encode())
        written.append(path)
    if plots and getattr(result.scenario, "sparse", False):
        from .swarm_figures import save_swarm_figures

        written += save_swarm_figures(result, out)
    elif plots:
        from .plotting import save_figures

        written += save_figures(result, out)
    if pgfplots:  # the data of each standard figure, beside it (formsim.outputs.pgfplots)
        check_pgfplots(result.scenario)
        from .pgfplots import save_pgfplots

        written += save_pgfplots(result, out)
    if plots and getattr(result, "network", None) is not None:
        from .network_figures import save_network_figure

        written.append(save_network_figure(result, out))
    if plots and getattr(result, "world", None) is not None:
        from .world_figures import save_world_figure

        written.append(save_world_figure(result, out))
    if animate:
        from .animation import save_animation

        gif = out / "animation.gif"
        save_animation(result, gif, **(animation or {}))
        written.append(gif)
    if html:  # the interactive replay: one self-contained page
        from .replay import write_replay

        written.append(write_replay(result, out / "replay.html"))
    return written
