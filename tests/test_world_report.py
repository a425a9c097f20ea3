"""What the graph did and where the obstacles were (issue 15, items 3 and 5):
metrics_world against hand cases and a brute force, Result.world, summary.json's world
block, world.png, the CLI's line, and moving obstacles drawn at their times."""

from __future__ import annotations

import dataclasses
import importlib
import json
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace as NS

import networkx as nx
import numpy as np
import pytest
from matplotlib.patches import Circle

from formsim.cli.run import run_one, world_line
from formsim.errors import FormsimError
from formsim.metrics_world import spanning_tree, world_report
from formsim.model.obstacles import Obstacle
from formsim.model.world import GraphLog
from formsim.outputs import animation, files, plotting
from formsim.outputs.world_figures import save_world_figure, world_figure
from formsim.results import Result
from formsim.scenario import load_scenario, scenario_from_dict
from formsim.simulate import simulate

SIMULATE = importlib.import_module("formsim.simulate")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def ring(n: int) -> np.ndarray:
    """The directed ring ``i -> i+1``: ``a[i+1, i] = 1`` (agent i+1 receives from i)."""
    a = np.zeros((n, n))
    for i in range(n):
        a[(i + 1) % n, i] = 1.0
    return a


def halves(n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Two graphs without a spanning tree whose union is the ring: the ring's links from
    the even agents, and from the odd ones."""
    r = ring(n)
    even, odd = r.copy(), r.copy()
    even[:, 1::2] = 0.0
    odd[:, 0::2] = 0.0
    return even, odd


def alternating(k: int, t_end: float, n: int = 4) -> GraphLog:
    even, odd = halves(n)
    adj = np.array([even if j % 2 == 0 else odd for j in range(k)])
    return GraphLog(np.arange(k, dtype=float), adj, t_end)


# -- brute force, with networkx ---------------------------------------------------------


def nx_tree(a: np.ndarray) -> bool:
    """Some agent reaches all along the links ``j -> i`` of ``a_ij > 0`` (networkx)."""
    g = nx.DiGraph()
    g.add_nodes_from(range(a.shape[0]))
    g.add_edges_from((int(j), int(i)) for i, j in zip(*np.nonzero(a), strict=True) if i != j)
    return any(len(nx.descendants(g, r)) == a.shape[0] - 1 for r in g.nodes)


def union_over(log: GraphLog, lo: float, hi: float) -> np.ndarray:
    """The union of the graphs in force on some instant of ``[lo, hi)``, sampled at every
    interval's midpoint (each interval of positive length holds at its midpoint); the
    run ends at t_end, so an interval is clipped there."""
    ends = np.minimum(np.append(log.times[1:], log.t_end), log.t_end)
    mids = [(s + e) / 2 for s, e in zip(log.times, ends, strict=True) if e > s]
    picked = [log.at(m) > 0 for m in mids if lo <= m < hi]
    return np.any(picked, axis=0) if picked else np.zeros(log.adjacency.shape[1:], bool)


def held_intervals(log: GraphLog) -> list[tuple[float, float, np.ndarray]]:
    """``(start, end, links)`` of the log's entries that hold for a positive time."""
    ends = np.minimum(np.append(log.times[1:], log.t_end), log.t_end)
    out = []
    for s, e, a in zip(log.times, ends, log.adjacency, strict=True):
        if e > s:
            links = a.copy()
            np.fill_diagonal(links, 0.0)
            out.append((float(s), float(e), links))
    return out


def true_changes(log: GraphLog) -> list[float]:
    """The times where the graph differs from the one just before (left limit)."""
    held = held_intervals(log)
    return [s for (s, _, a), (_, _, b) in zip(held[1:], held[:-1], strict=True) if (a != b).any()]


def check_windows(log: GraphLog, rep: dict) -> None:
    """The windows are the greedy ones: contiguous from 0; each one's union first has a
    tree at its end, at no change before; no change in the tail closes one."""
    changes = true_changes(log)
    a = 0.0
    for lo, hi in rep["joint"]["windows"]:
        assert lo == a and hi in changes
        assert nx_tree(union_over(log, lo, hi))
        assert not any(nx_tree(union_over(log, lo, c)) for c in changes if lo < c < hi)
        a = hi
    tail = rep["joint"]["tail"]
    assert tail["start"] == a and tail["end"] == log.t_end
    assert not any(nx_tree(union_over(log, a, c)) for c in changes if c > a)
    if log.t_end > a:
        assert tail["jointly_connected"] == nx_tree(union_over(log, a, log.t_end))


def random_log(seed: int, n: int = 5, k: int = 25, p: float = 0.12) -> GraphLog:
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    times = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 10.0, k - 1))])
    times[5] = times[4]  # a zero-length interval: two changes at one instant
    adj = (rng.random((k, n, n)) < p).astype(float)
    adj[:, np.arange(n), np.arange(n)] = 0.0
    adj[7] = adj[6]  # a logged "change" to the graph in force: no change
    return GraphLog(times, adj, 9.0, np.array([[1.0, 0, 1, 1], [2.0, 0, 1, 0], [9.5, 1, 2, 1]]))


# -- hand cases --------------------------------------------------------------------------


def test_alternating_halves_of_a_ring():
    """Two graphs alternating with period 1 whose union is the ring: never a spanning
    tree, joint windows of length 2, back to back."""
    rep = world_report(alternating(8, 8.0), 4)
    assert rep["spanning_tree"]["fraction"] == 0.0 and rep["spanning_tree"]["time"] == 0.0
    assert rep["joint"]["windows"] == [[0.0, 2.0], [2.0, 4.0], [4.0, 6.0]]
    assert rep["joint"]["count"] == 3 and rep["joint"]["max_length"] == 2.0
    # [6, 8): even on [6, 7), odd from 7: its union is the ring, but no change closes it
    assert rep["joint"]["tail"] == {"start": 6.0, "end": 8.0, "jointly_connected": True}
    assert rep["joint"]["tail_disconnected"] is False
    assert rep["changes"] == 7
    assert rep["links"] == {
        "min": 2,
        "max": 2,
        "mean": 2.0,
        "time_mean": 2.0,
        "initial": 2,
        "final": 2,
    }
    check_windows(alternating(8, 8.0), rep)


def test_tail_not_jointly_connected():
    """After the last window only one half holds: the tail's union has no tree."""
    even, odd = halves()
    log = GraphLog(np.array([0.0, 1.0, 2.0]), np.array([even, odd, even]), 5.0)
    rep = world_report(log, 4)
    assert rep["joint"]["windows"] == [[0.0, 2.0]]
    assert rep["joint"]["tail"] == {"start": 2.0, "end": 5.0, "jointly_connected": False}
    assert rep["joint"]["tail_disconnected"] is True
    assert "not jointly connected after 2 s" in world_line(rep)


def test_exact_time_fractions_and_links():
    """Tree on [0, 1) and [3, 4), none on [1, 3): 50 % of 4 s; links time-weighted."""
    full = np.ones((4, 4)) - np.eye(4)  # 12 links, a tree
    even, _ = halves()  # 2 links, none
    log = GraphLog(np.array([0.0, 1.0, 3.0]), np.array([full, even, ring(4)]), 4.0)
    rep = world_report(log, 4)
    assert rep["spanning_tree"] == {"fraction": 0.5, "time": 2.0, "initial": True, "final": True}
    assert rep["links"]["min"] == 2 and rep["links"]["max"] == 12
    assert rep["links"]["mean"] == pytest.approx((12 + 2 + 4) / 3, abs=1e-12)
    assert rep["links"]["time_mean"] == pytest.approx((12 * 1 + 2 * 2 + 4 * 1) / 4, abs=1e-12)
    # [0, 1) has a tree: a window; [1, 3) has none, so no window closes at 3; the tail
    # [1, 4) holds the ring from 3 on: jointly connected, though no change closes it
    assert rep["joint"]["windows"] == [[0.0, 1.0]]
    assert rep["joint"]["tail"] == {"start": 1.0, "end": 4.0, "jointly_connected": True}


def test_changes_zero_length_intervals_and_the_end():
    """A switch to the graph in force is no change; a graph that holds for no time counts
    nowhere; entries after t_end are not read; a self-loop is no link (so the first
    switch, which only drops one, changes nothing)."""
    even, odd = halves()
    loop = even.copy()
    loop[0, 0] = 5.0
    times = np.array([0.0, 1.0, 2.0, 2.0, 3.0, 7.0])
    adj = np.array([loop, even, np.ones((4, 4)), odd, odd, ring(4)])
    rep = world_report(GraphLog(times, adj, 4.0), 4)
    assert rep["changes"] == 1  # even -> odd at 2; the complete graph held for no time
    assert rep["series"]["t"] == [0.0, 2.0] and rep["series"]["links"] == [2, 2]
    assert rep["links"]["max"] == 2 and rep["spanning_tree"]["time"] == 0.0
    assert rep["links"]["final"] == 2 and rep["spanning_tree"]["final"] is False
    # at the change 2 the union over [0, 2) is even alone (no tree): no window; the tail
    # [0, 4) holds even and odd, whose union is the ring
    assert rep["joint"]["windows"] == [] and rep["joint"]["tail"]["jointly_connected"] is True


def test_a_logged_switch_to_the_same_graph_closes_no_window():
    """Entries every 0.5 s, the graph switching every 1 s: the window closes at the true
    change 2 s (the union over [0, 1.5) already has a tree, but nothing changed at 1.5)."""
    even, odd = halves()
    t = np.arange(0.0, 4.0, 0.5)
    adj = np.array([even if k % 4 < 2 else odd for k in range(t.size)])
    rep = world_report(GraphLog(t, adj, 4.0), 4)
    assert rep["changes"] == 3 and rep["series"]["t"] == [0.0, 1.0, 2.0, 3.0]
    assert rep["joint"]["windows"] == [[0.0, 2.0]]


def test_fixed_tree_and_zero_length_run():
    log = GraphLog(np.array([0.0]), ring(3)[None], 2.0)
    rep = world_report(log, 3)
    assert rep["spanning_tree"]["fraction"] == 1.0 and rep["changes"] == 0
    assert rep["joint"]["windows"] == [] and rep["joint"]["max_length"] is None
    assert rep["joint"]["tail"]["jointly_connected"] is True
    empty = world_report(GraphLog(np.array([0.0]), ring(3)[None], 0.0), 3)
    assert empty["spanning_tree"]["fraction"] is None and empty["links"]["time_mean"] is None
    assert empty["joint"]["tail"]["jointly_connected"] is None
    assert empty["links"]["initial"] == 3 and empty["spanning_tree"]["initial"] is True
    json.dumps(empty, allow_nan=False)


def test_one_agent_always_has_a_tree():
    rep = world_report(GraphLog(np.array([0.0]), np.zeros((1, 1, 1)), 1.0), 1)
    assert rep["spanning_tree"]["fraction"] == 1.0 and rep["links"]["max"] == 0


def test_proximity_events_counted_to_the_end():
    events = np.array([[0.5, 0, 1, 1], [1.5, 0, 1, 0], [1.7, 1, 2, 1], [2.5, 1, 2, 0]])
    log = GraphLog(np.array([0.0]), ring(3)[None], 2.0, events)
    rep = world_report(log, 3)
    assert rep["proximity"] == {"events": 3, "on": 2, "off": 1}
    assert rep["events_series"] == {"t": [0.5, 1.5, 1.7], "on": [True, False, True]}


@pytest.mark.parametrize("seed", range(6))
def test_random_logs_against_networkx(seed):
    """Spanning trees against networkx; the fraction against the midpoint samples; the
    greedy windows against their definition; the whole report JSON-safe."""
    log = random_log(seed)
    rep = world_report(log, 5)
    json.dumps(rep, allow_nan=False)  # raises on inf or NaN
    held = held_intervals(log)
    assert rep["changes"] == len(true_changes(log))
    assert rep["series"]["t"] == [held[0][0], *true_changes(log)]
    assert rep["links"]["time_mean"] == pytest.approx(
        sum((e - s) * (a > 0).sum() for s, e, a in held) / log.t_end, abs=1e-12
    )
    want = sum(e - s for s, e, a in held if nx_tree(a))
    assert rep["spanning_tree"]["time"] == pytest.approx(want, abs=1e-12)
    assert rep["spanning_tree"]["fraction"] == pytest.approx(want / log.t_end, abs=1e-12)
    check_windows(log, rep)


def test_spanning_tree_is_the_graphs_rule():
    even, odd = halves()
    assert not spanning_tree(even) and spanning_tree(even + odd)
    star_in = np.zeros((3, 3))
    star_in[0, 1] = star_in[0, 2] = 1.0  # 0 receives from 1 and 2: two sources, no root
    assert not spanning_tree(star_in) and spanning_tree(star_in.T)


def test_report_checks_the_log():
    with pytest.raises(FormsimError, match="log.adjacency"):
        world_report(GraphLog(np.array([0.0]), np.zeros((1, 3, 3)), 1.0), 4)
    with pytest.raises(FormsimError, match="log.times"):
        world_report(GraphLog(np.array([0.0, 1.0]), np.zeros((1, 3, 3)), 1.0), 3)
    with pytest.raises(FormsimError, match="log.times"):
        world_report(GraphLog(np.array([0.0, 2.0, 1.0]), np.zeros((3, 3, 3)), 3.0), 3)
    with pytest.raises(FormsimError, match="log.times"):
        world_report(GraphLog(np.array([0.5]), np.zeros((1, 3, 3)), 1.0), 3)
    with pytest.raises(FormsimError, match="log.times"):
        world_report(GraphLog(np.array([0.0]), np.zeros((1, 3, 3)), float("nan")), 3)


# -- Result, summary.json, world.png, the CLI ---------------------------------------------


@pytest.fixture(scope="module")
def run():
    """paper-b over 10 s: four agents and three still obstacles in the plane."""
    return simulate(load_scenario("paper-b", {"time.t_final": 10.0}))


@pytest.fixture(scope="module")
def world_run(run):
    even, odd = halves()
    t = np.arange(0.0, 10.0, 0.5)
    adj = np.array([even if k % 4 < 2 else odd for k in range(t.size)])
    adj[6:8] = ring(4)
    events = np.array([[0.7, 0, 1, 1], [3.2, 0, 1, 0], [4.1, 2, 3, 1]])
    log = GraphLog(t, adj, float(run.t[-1]), events)
    return dataclasses.replace(run, world_log=log, world=world_report(log, 4))


def test_result_world_defaults_and_is_kept(run, world_run):
    assert run.world is None and run.world_log is None
    bare = Result(run.scenario, run.t, run.x, run.v, run.u, run.u_terms, run.lyapunov, "ok", "", {})
    assert bare.world is None and bare.world_log is None
    sub = SIMULATE._subsample(world_run, 3)
    assert sub.t.size < world_run.t.size
    assert sub.world is world_run.world and sub.world_log is world_run.world_log


def test_summary_world_block(run, world_run):
    assert "world" not in files.summary_dict(run)
    summary = files.summary_dict(world_run)
    text = json.dumps(summary, allow_nan=False)
    block = json.loads(text)["world"]
    assert "series" not in block and "events_series" not in block
    assert block["spanning_tree"] == world_run.world["spanning_tree"]
    assert block["joint"]["windows"] == world_run.world["joint"]["windows"]
    assert block["joint"]["windows_listed"] == world_run.world["joint"]["count"]


def test_summary_lists_at_most_the_first_windows():
    log = alternating(2 * files.WORLD_WINDOWS_MAX + 10, 2.0 * files.WORLD_WINDOWS_MAX + 10)
    rep = world_report(log, 4)
    block = files.world_summary(rep)
    assert rep["joint"]["count"] == files.WORLD_WINDOWS_MAX + 4
    assert block["joint"]["windows_listed"] == files.WORLD_WINDOWS_MAX
    assert block["joint"]["windows"] == rep["joint"]["windows"][: files.WORLD_WINDOWS_MAX]
    assert block["joint"]["count"] == rep["joint"]["count"]


def assert_png(path: Path, min_w: int, min_h: int) -> None:
    """A PNG of at least ``min_w x min_h`` pixels that is not one flat colour."""
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.shape[0] >= min_h and img.shape[1] >= min_w
    rgb = img[..., :3].reshape(-1, 3)
    assert rgb.std(axis=0).max() > 0.05  # drawn on, not blank
    assert len(np.unique(rgb.round(2), axis=0)) > 20


def test_write_run_writes_world_png(tmp_path, run, world_run):
    written = files.write_run(world_run, tmp_path / "with", plots=True)
    png = tmp_path / "with" / "world.png"
    assert png in written
    assert_png(png, 1200, 600)
    assert json.loads((tmp_path / "with" / "summary.json").read_text())["world"]
    files.write_run(run, tmp_path / "without", plots=True)
    assert not (tmp_path / "without" / "world.png").exists()
    files.write_run(world_run, tmp_path / "noplots", plots=False)
    assert not (tmp_path / "noplots" / "world.png").exists()


@pytest.mark.parametrize("case", ["alternating", "tail", "event", "many", "empty"])
def test_world_figure_kinds(tmp_path, case):
    """Each layout draws: windows and a tail, a disconnected tail, a run that ended on an
    event, many changes (no change lines), a run of zero length."""
    even, odd = halves()
    status, event = "ok", None
    if case == "alternating":
        log = alternating(9, 9.5)
    elif case == "tail":
        log = GraphLog(np.array([0.0, 1.0, 2.0]), np.array([even, odd, even]), 5.0)
    elif case == "event":
        log = alternating(6, 5.2)
        status, event = "collision", NS(t=5.2)
    elif case == "many":
        log = alternating(400, 20.0)
        log = GraphLog(log.times / 20.0, log.adjacency, 20.0, np.array([[3.0, 0, 1, 1]]))
    else:
        log = GraphLog(np.array([0.0]), ring(4)[None], 0.0)
    rep = world_report(log, 4)
    result = NS(scenario=NS(n=4, name=f"case {case}"), status=status, event=event, world=rep)
    fig = world_figure(result)
    if case == "event":
        assert "collision" in fig._suptitle.get_text()
    path = save_world_figure(result, tmp_path)
    assert path.name == "world.png"
    assert_png(path, 1200, 600)


def test_world_figure_needs_a_world(run):
    with pytest.raises(FormsimError, match="result.world"):
        world_figure(run)


def test_world_line(world_run):
    line = world_line(world_run.world)
    rep = world_run.world
    assert line.startswith(f"{rep['changes']} changes, spanning tree ")
    frac = rep["spanning_tree"]["fraction"]
    assert f"{100 * frac:.3g}% of the time" in line
    assert f"{rep['joint']['count']} joint windows" in line
    assert "2 link-on, 1 link-off events" in line


def test_cli_run_prints_the_graph(tmp_path, run, world_run, capsys, monkeypatch):
    """run_one prints the line and writes world.png when the result has a world (the
    engine that sets it comes separately: simulate is swapped for one that does)."""
    monkeypatch.setattr(SIMULATE, "simulate", lambda sc, progress=None: world_run)
    out = tmp_path / "out"
    run_one(run.scenario, out, plots=True, animate=False)
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if ln.strip().startswith("graph ")]
    assert len(lines) == 1 and world_line(world_run.world) in lines[0]
    assert (out / "world.png").exists()


# -- moving obstacles drawn where they are (§11.7) ------------------------------------------


def moving_result(run):
    """``run`` with obstacle 0 moving at a constant velocity, obstacle 1 on a path, and
    obstacle 2 still (drawing only: the trajectory is the still run's)."""
    a, b, c = run.scenario.obstacles
    mv = Obstacle(a.center, a.radius, a.detection_radius, velocity=[0.6, 0.3])
    p = b.center
    path = [[0.0, *p], [4.0, p[0] + 3, p[1] - 4], [8.0, p[0] + 6, p[1]]]
    pth = Obstacle(p, b.radius, b.detection_radius, path=path)
    sc = dataclasses.replace(run.scenario, obstacles=(mv, pth, c))
    return dataclasses.replace(run, scenario=sc)


def circles(ax):
    return [p for p in ax.patches if isinstance(p, Circle)]


def test_paths_draws_moving_obstacles_at_their_times(run):
    r = moving_result(run)
    t0, t1 = float(r.t[0]), float(r.t[-1])
    fig = plotting.plot(r, "paths")
    ax = fig.get_axes()[0]
    got = circles(ax)
    for ob in r.scenario.obstacles[:2]:
        for t, alpha in ((t1, 0.9), (t0, 0.22)):  # solid at the end, faint at the start
            c = ob.center_at(t)
            body = [p for p in got if np.allclose(p.center, c) and p.radius == ob.radius]
            zone = [p for p in got if np.allclose(p.center, c) and p.radius == ob.detection_radius]
            assert len(body) == 1 and len(zone) == 1
            assert body[0].get_alpha() == pytest.approx(alpha)
        # its body outlined at each intermediate formation snapshot
        snaps = [t for t in r.t[plotting._snapshot_indices(r.t, 4)] if t0 < t < t1]
        for t in snaps:
            assert any(
                np.allclose(p.center, ob.center_at(t)) and p.get_facecolor()[3] == 0 for p in got
            )
        # its path, dashed, through its knots
        times, track = plotting.obstacle_track(ob, t0, t1)
        lines = [
            ln
            for ln in ax.get_lines()
            if ln.get_xydata().shape == track.shape and np.allclose(ln.get_xydata(), track)
        ]
        assert len(lines) == 1 and lines[0].get_linestyle() == "--"
    still = r.scenario.obstacles[2]
    assert sum(np.allclose(p.center, still.center) for p in got) == 2
    labels = [h.get_label() for h in fig.legends[0].legend_handles]
    assert "obstacle path (centre)" in labels


def test_track_is_exact_and_bounds_the_drawing(run):
    ob = moving_result(run).scenario.obstacles[1]
    times, track = plotting.obstacle_track(ob, 1.0, 9.0)
    assert times.tolist() == [1.0, 4.0, 8.0, 9.0]
    np.testing.assert_allclose(track, ob.center_at(times), rtol=0, atol=0)
    fine = np.linspace(1.0, 9.0, 801)
    # joining the track's points draws the centre exactly (piecewise linear in t)
    for k in range(2):
        np.testing.assert_allclose(
            np.interp(fine, times, track[:, k]), ob.center_at(fine)[:, k], atol=1e-12
        )


def test_paths_3d_and_1d_moving(run):
    """3-D: the path line and the end body; 1-D: the band follows the centre."""
    sc3 = load_scenario("octahedron-3d", {"time.t_final": 0.5})
    r3 = simulate(sc3)
    ob = Obstacle([1.0, 2.0, 0.5], 0.3, 0.8, velocity=[1.0, -0.5, 0.2])
    r3 = dataclasses.replace(r3, scenario=dataclasses.replace(sc3, obstacles=(ob,)))
    fig = plotting.plot(r3, "paths")
    track = plotting.obstacle_track(ob, float(r3.t[0]), float(r3.t[-1]))[1]
    ax3 = fig.get_axes()[0]
    assert any(
        np.column_stack(ln.get_data_3d()).shape == track.shape
        and np.allclose(np.column_stack(ln.get_data_3d()), track)
        and ln.get_linestyle() == "--"
        for ln in ax3.get_lines()
    )
    line = {
        "name": "line",
        "time": {"t_final": 1.0, "dt": 0.05, "method": "rk4"},
        "agents": {"positions": [[0.0], [1.5], [3.5]], "velocities": [[0.0]] * 3},
        "graph": {"kind": "ring"},
        "formation": {"template": [[0.0], [2.0], [4.0]]},
        "protocol": {"name": "paper", "kernel": "log-inverse-square"},
    }
    r1 = simulate(scenario_from_dict(line))
    ob1 = Obstacle([-5.0], 1.0, 2.0, path=[[0.0, -5.0], [0.5, -2.0]])
    one = dataclasses.replace(r1, scenario=dataclasses.replace(r1.scenario, obstacles=(ob1,)))
    fig = plotting.plot(one, "paths")
    ax = fig.get_axes()[0]
    tt = np.union1d(r1.t, [0.5])
    upper = [ln for ln in ax.get_lines() if ln.get_linestyle() == "--"]
    assert len(upper) == 2
    want = ob1.center_at(tt)[:, 0] + ob1.detection_radius
    assert any(np.allclose(ln.get_ydata(), want) for ln in upper)


class Recorder:
    """A stand-in for PillowWriter: records each frame's obstacle patches (centre,
    radius) among the visible ones, and writes a file so the rename succeeds."""

    frames: list = []

    def __init__(self, fps):
        Recorder.frames = []

    @contextmanager
    def saving(self, fig, path, dpi):
        self.fig = fig
        yield
        Path(path).write_bytes(b"GIF89a")

    def grab_frame(self):
        ax = self.fig.get_axes()[0]
        Recorder.frames.append(
            [(tuple(p.center), p.radius) for p in circles(ax) if p.get_visible()]
        )


def frame_times(t, max_frames):
    idx = np.unique(np.linspace(0, t.size - 1, min(max_frames, t.size)).round().astype(int))
    return t[idx]


def test_animation_moves_obstacles_per_frame(tmp_path, run, monkeypatch):
    r = moving_result(run)
    monkeypatch.setattr(animation, "PillowWriter", Recorder)
    animation.save_animation(r, tmp_path / "a.gif", max_frames=12)
    times = frame_times(r.t, 12)
    assert len(Recorder.frames) == times.size
    moving = r.scenario.obstacles[:2]
    for drawn, t in zip(Recorder.frames, times, strict=True):
        # the moving bodies and zones, at this frame's time; the still one is in the
        # background image, not redrawn
        assert len(drawn) == 2 * len(moving)
        for ob in moving:
            c = ob.center_at(t)
            assert any(np.allclose(xy, c) and rad == ob.radius for xy, rad in drawn)
            assert any(np.allclose(xy, c) and rad == ob.detection_radius for xy, rad in drawn)


def test_animation_still_obstacles_stay_in_the_background(tmp_path, run, monkeypatch):
    monkeypatch.setattr(animation, "PillowWriter", Recorder)
    animation.save_animation(run, tmp_path / "a.gif", max_frames=5)
    assert Recorder.frames and all(drawn == [] for drawn in Recorder.frames)


def test_still_obstacles_draw_as_before(tmp_path, run):
    """A zero velocity, or a path that stays put, is a still obstacle: the figure and the
    GIF are byte for byte those of the plain obstacle; and the plain one draws two
    circles at its centre and no path."""
    a, b, c = run.scenario.obstacles
    zero = Obstacle(a.center, a.radius, a.detection_radius, velocity=[0.0, 0.0])
    put = Obstacle(b.center, b.radius, b.detection_radius, path=[[0.0, *b.center], [5, *b.center]])
    r0 = dataclasses.replace(
        run, scenario=dataclasses.replace(run.scenario, obstacles=(zero, put, c))
    )
    for tag, res in (("plain", run), ("zero", r0)):
        plotting.save_figures(res, tmp_path / tag, formats=("png",), kinds=("paths",))
        animation.save_animation(res, tmp_path / tag / "a.gif", max_frames=6)
    for name in ("paths.png", "a.gif"):
        assert (tmp_path / "plain" / name).read_bytes() == (tmp_path / "zero" / name).read_bytes()
    ax = plotting.plot(run, "paths").get_axes()[0]
    got = circles(ax)
    assert len(got) == 2 * len(run.scenario.obstacles)
    for ob in run.scenario.obstacles:
        assert sum(np.allclose(p.center, ob.center) for p in got) == 2
    assert not any(ln.get_linestyle() == "--" for ln in ax.get_lines())  # no path
