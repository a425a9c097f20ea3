"""Figures and animation: every kind draws what it claims, for 2-D, 3-D and a collision."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from PIL import Image  # noqa: E402

import formsim  # noqa: E402
from formsim.outputs import plotting  # noqa: E402
from formsim.outputs.animation import save_animation  # noqa: E402
from formsim.scenario import scenario_from_dict  # noqa: E402

TETRA = {
    "name": "tetra-3d",
    "time": {"t_final": 20.0, "dt": 0.05},
    "agents": {
        "positions": [[0, 0, 0], [2, 0.5, 0.2], [0.5, 2, 0.4], [0.8, 0.6, 2.2]],
        "velocities": [[0.6, 0.4, 0.1], [0.5, 0.3, 0], [0.6, 0.3, 0.2], [0.4, 0.5, 0.1]],
    },
    "graph": {"kind": "ring"},
    "formation": {"shape": "tetrahedron", "side": 3.0},
    "protocol": {"name": "paper", "kernel": "log-inverse-square"},
    "obstacles": [{"center": [8.0, 6.0, 2.0], "radius": 1.0, "detection_radius": 2.5}],
}

# A coarse RK4 step lets agent 1 (9 m/s at the start) jump the 0.1 m avoidance ring of an
# obstacle put on its path: a numerical collision, which is what the figures must show.
COLLISION = {
    "time.method": "rk4",
    "time.dt": 0.05,
    "time.t_final": 10.0,
    "obstacles[0].center": [18.3, -7.0],
    "obstacles[0].radius": 1.5,
    "obstacles[0].detection_radius": 1.6,
}


@pytest.fixture(scope="module")
def paper_b(paper_b_default):
    return paper_b_default  # shared and read-only (conftest.py)


@pytest.fixture(scope="module")
def tetra():
    return formsim.simulate(scenario_from_dict(TETRA))


@pytest.fixture(scope="module")
def collision():
    r = formsim.simulate(formsim.load_scenario("paper-b", COLLISION))
    if r.status != "collision":
        pytest.skip(f"the collision set-up no longer collides ({r.message})")
    return r


def _ring(n, d=2, t_final=1.0):
    angle = 2 * np.pi * np.arange(n) / n
    pos = np.zeros((n, d))
    pos[:, 0], pos[:, min(1, d - 1)] = 3 * n * np.cos(angle) / np.pi, 3 * n * np.sin(angle)
    data = {
        "name": f"ring-{n}",
        "time": {"t_final": t_final, "dt": 0.05, "method": "rk4"},
        "agents": {"positions": pos.tolist(), "velocities": np.zeros((n, d)).tolist()},
        "graph": {"kind": "ring"},
        "formation": {"shape": "polygon", "side": 3.0},
        "protocol": {"name": "paper", "kernel": "log-inverse-square"},
    }
    return formsim.simulate(scenario_from_dict(data))


def _legend_texts(fig):
    texts = [t.get_text() for leg in fig.legends for t in leg.get_texts()]
    for ax in fig.axes:
        if ax.get_legend() is not None:
            texts += [t.get_text() for t in ax.get_legend().get_texts()]
    return texts


def _title(fig):
    return fig._suptitle.get_text() if fig._suptitle is not None else fig.axes[0].get_title()


def _circles(ax):
    return [p for p in ax.patches if isinstance(p, Circle)]


def _event_marks(ax):
    return [
        ln
        for ln in ax.get_lines()
        if ln.get_marker() == "x" and ln.get_color() == "red" and len(ln.get_xdata())
    ]


# -- agent identity and the kinds ------------------------------------------------


def test_figures_are_the_paper_six_in_order():
    assert plotting.FIGURES == (
        "positions",
        "velocities",
        "paths",
        "distances",
        "controls",
        "lyapunov",
    )
    assert set(plotting.FIGURES) < set(plotting.KINDS)


def test_agent_colors_are_tab10_then_a_colormap():
    c4, c200 = plotting.agent_colors(4), plotting.agent_colors(200)
    assert c4.shape == (4, 4) and c200.shape == (200, 4)
    assert np.allclose(c4[:, :3], np.array(matplotlib.colormaps["tab10"].colors[:4]))
    assert len({tuple(c) for c in c200}) == 200
    assert plotting.agent_labels(3) == ["agent 0", "agent 1", "agent 2"]


def test_unknown_kind_names_the_nearest(paper_b):
    with pytest.raises(ValueError, match="did you mean 'paths'"):
        plotting.plot(paper_b, "path")


def test_formation_edges_of_a_square_are_its_sides(paper_b):
    edges = plotting.formation_edges(paper_b.scenario.formation.distances)
    assert sorted(map(tuple, edges)) == [(0, 1), (0, 3), (1, 2), (2, 3)]


# -- paper-b, every kind -------------------------------------------------------------


@pytest.mark.parametrize(
    "kind, fig_no, unit",
    [("positions", 8, "(m)"), ("velocities", 9, "(m/s)"), ("controls", 12, "(m/s²)")],
)
def test_per_axis_kinds(paper_b, kind, fig_no, unit):
    fig = plotting.plot(paper_b, kind)
    assert isinstance(fig, Figure)
    axes = fig.axes
    assert len(axes) == 2  # one panel per axis, d = 2
    for ax, comp in zip(axes, "xy", strict=True):
        assert comp in ax.get_ylabel() and ax.get_ylabel().endswith(unit)
        assert len(ax.get_lines()) == 4
    assert axes[-1].get_xlabel() == "t (s)"
    assert _title(fig) == f"paper-b — {plotting._TITLES[kind]} (cf. paper Fig. {fig_no})"
    assert _legend_texts(fig)[:4] == ["agent 0", "agent 1", "agent 2", "agent 3"]
    colors = [tuple(ln.get_color()) for ln in axes[0].get_lines()]
    assert np.allclose(colors, plotting.agent_colors(4))
    i = {"positions": paper_b.x, "velocities": paper_b.v, "controls": paper_b.u}[kind]
    assert np.allclose(axes[1].get_lines()[2].get_ydata(), i[:, 2, 1][plotting._stride(i.shape[0])])


def test_controls_spike_gets_a_symlog_axis_and_says_so(paper_b):
    fig = plotting.plot(paper_b, "controls")
    assert fig.axes[0].get_yscale() == "symlog"
    assert any("symlog" in t for t in _legend_texts(fig))
    assert plotting.plot(paper_b, "controls", yscale="linear").axes[0].get_yscale() == "linear"


def test_paths_draws_obstacles_in_view(paper_b):
    fig = plotting.plot(paper_b, "paths")
    (ax,) = fig.axes
    circles = _circles(ax)
    assert len(circles) == 2 * len(paper_b.scenario.obstacles) == 6
    assert sum(c.get_linestyle() == "--" for c in circles) == 3  # R dashed, r solid
    assert {c.get_radius() for c in circles} == {2.5, 5.5, 1.0, 4.0, 2.0}
    fig.canvas.draw()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    for ob in paper_b.scenario.obstacles:
        (cx, cy), big_r = ob.center, ob.detection_radius
        assert x0 <= cx - big_r and cx + big_r <= x1 and y0 <= cy - big_r and cy + big_r <= y1
    assert ax.get_aspect() == 1.0
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("x (m)", "y (m)")
    texts = _legend_texts(fig)
    assert {"agent 3", "obstacle (radius r)", "detection radius R"} <= set(texts)
    assert sum(t.startswith("formation at t = ") for t in texts) == 4
    assert "Fig. 10" in _title(fig)


def test_distances_consecutive_pairs_and_references(paper_b):
    fig = plotting.plot(paper_b, "distances", pairs="consecutive")
    top, bottom = fig.axes
    labels = [ln.get_label() for ln in top.get_lines()[:4]]
    assert labels == ["‖x0 − x1‖", "‖x1 − x2‖", "‖x2 − x3‖", "‖x3 − x0‖"]
    refs = [ln.get_ydata()[0] for ln in top.get_lines()[4:]]
    assert refs == [4.0]  # the four consecutive pairs of the square share h = 4
    assert bottom.get_yscale() == "log" and bottom.get_xlabel() == "t (s)"
    assert "Fig. 11" in _title(fig)
    fig6 = plotting.plot(paper_b, "distances", pairs="all")
    assert len(fig6.axes[0].get_lines()) == 6 + 2  # 6 pairs, h = 4 and h = 4√2


def test_distances_all_pairs_is_for_small_groups():
    with pytest.raises(ValueError, match="n <= 6"):
        plotting.plot(_ring(7, t_final=0.1), "distances", pairs="all")


def test_lyapunov_and_terms(paper_b):
    fig = plotting.plot(paper_b, "lyapunov")
    (ax,) = fig.axes
    idx = plotting._stride(paper_b.t.size)
    assert np.allclose(ax.get_lines()[0].get_ydata(), paper_b.lyapunov[idx])
    assert any("never rises" in t for t in _legend_texts(fig))  # C5 holds for paper-b
    fig = plotting.plot(paper_b, "terms")
    assert len(fig.axes) == len(paper_b.u_terms) == 3
    assert [ax.texts[0].get_text() for ax in fig.axes if ax.texts] == [
        "zero at every sample (obstacle term never acts)"
    ]  # agents never reach them


def test_result_plot_and_caller_axes(paper_b):
    assert isinstance(paper_b.plot("paths"), Figure)
    mine = Figure()
    axes = mine.subplots(2, 1)
    assert plotting.plot(paper_b, "positions", ax=axes) is mine
    with pytest.raises(ValueError, match="needs 2 axes"):
        plotting.plot(paper_b, "velocities", ax=axes[0])


def test_cf_only_for_the_papers_own_scenarios(tetra, paper_b):
    assert "cf." not in _title(plotting.plot(tetra, "paths"))
    moved = formsim.simulate(
        formsim.load_scenario("paper-b", {"obstacles[0].radius": 3.0, "time.t_final": 2.0})
    )
    assert _title(plotting.plot(moved, "paths")).startswith("paper-b (modified) — paths")
    solver = formsim.simulate(
        formsim.load_scenario("paper-b", {"time.method": "rk4"}), t_final=30.0
    )
    assert "cf. paper Fig. 10" in _title(plotting.plot(solver, "paths"))
    assert "cf. paper Fig. 8" in _title(plotting.plot(paper_b, "positions"))


# -- 3-D, collision, many agents, 1-D -----------------------------------------------


def test_3d_paths_has_a_3d_view_and_two_projections(tetra):
    fig = plotting.plot(tetra, "paths")
    ax3, xy, xz = fig.axes
    assert ax3.name == "3d" and ax3.get_zlabel() == "z (m)"
    assert (xy.get_xlabel(), xy.get_ylabel()) == ("x (m)", "y (m)")
    assert (xz.get_xlabel(), xz.get_ylabel()) == ("x (m)", "z (m)")
    assert len(_circles(xy)) == len(_circles(xz)) == 2
    only = plotting.plot(tetra, "paths", view="xz")
    assert len(only.axes) == 1 and only.axes[0].get_ylabel() == "z (m)"
    with pytest.raises(ValueError, match="view"):
        plotting.plot(tetra, "paths", view="zx")


@pytest.mark.parametrize("kind", plotting.KINDS)
def test_3d_every_kind(tetra, kind):
    fig = plotting.plot(tetra, kind)
    if kind in ("positions", "velocities", "controls"):
        assert len(fig.axes) == 3 and "z" in fig.axes[2].get_ylabel()
    assert fig.axes and "tetra-3d" in _title(fig)


def test_collision_is_marked(collision):
    ev = collision.event
    for kind in plotting.KINDS:
        fig = plotting.plot(collision, kind)
        assert f"[collision at t = {ev.t:.4g} s]" in _title(fig)
    paths = plotting.plot(collision, "paths").axes[0]
    (mark,) = _event_marks(paths)
    assert np.allclose(mark.get_xydata(), ev.x[list(ev.agents)])
    fig = plotting.plot(collision, "positions")
    assert _event_marks(fig.axes[0])
    assert any(np.allclose(ln.get_xdata(), ev.t) for ln in fig.axes[1].get_lines())
    # the paths end at the event, not one sample before it
    agent = ev.agents[0]
    line = paths.get_lines()[agent]
    assert np.allclose(line.get_xydata()[-1], ev.x[agent])


def test_many_agents_get_a_colorbar_not_a_legend():
    r = _ring(12)
    fig = plotting.plot(r, "positions")
    texts = _legend_texts(fig)
    assert not any(t.startswith("agent") for t in texts)
    assert any("agent (0–11)" in ax.get_ylabel() for ax in fig.axes)  # the colorbar
    assert sum(len(ax.get_lines()) for ax in fig.axes[:2]) == 24
    fig = plotting.plot(r, "paths")
    assert "paths of 12 agents" in _legend_texts(fig)


def test_one_dimensional_runs():
    data = {
        "name": "line",
        "time": {"t_final": 1.0, "dt": 0.05, "method": "rk4"},
        "agents": {"positions": [[0.0], [1.5], [3.5]], "velocities": [[0.0]] * 3},
        "graph": {"kind": "ring"},
        "formation": {"template": [[0.0], [2.0], [4.0]]},
        "protocol": {"name": "paper", "kernel": "log-inverse-square"},
        "obstacles": [{"center": [-5.0], "radius": 1.0, "detection_radius": 2.0}],
    }
    r = formsim.simulate(scenario_from_dict(data))
    for kind in plotting.KINDS:
        assert plotting.plot(r, kind).axes


# -- files -------------------------------------------------------------------------


def test_save_figures_writes_png_and_svg(paper_b, tmp_path):
    written = plotting.save_figures(paper_b, tmp_path / "figs")
    assert [p.name for p in written] == [
        f"{k}.{f}" for k in plotting.FIGURES for f in ("png", "svg")
    ]
    for p in written:
        assert p.stat().st_size > 1000
    with Image.open(tmp_path / "figs" / "paths.png") as im:
        assert im.size[0] > 800  # 150 dpi
    assert (tmp_path / "figs" / "paths.svg").read_text()[:200].lstrip().startswith("<?xml")


@pytest.mark.parametrize("case", ["paper_b", "tetra", "collision"])
def test_animation_writes_a_gif(case, request, tmp_path):
    r = request.getfixturevalue(case)
    path = save_animation(r, tmp_path / "run.gif", fps=10, max_frames=25)
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == min(25, r.t.size + (r.event is not None)) > 1


def test_animation_checks_its_arguments(paper_b, tmp_path):
    with pytest.raises(ValueError, match="max_frames"):
        save_animation(paper_b, tmp_path / "x.gif", max_frames=1)


# -- issue 12: the pairs that matter, agents from 0, 3-D without empty space ----------


def _pentagon_off(t_final=0.05):
    """A regular pentagon of side 1.2 with agent 0 pushed 0.3 m outwards, run briefly:
    its diagonals (0, 2) and (0, 3) are further from h than any edge."""
    ang = 2 * np.pi * np.arange(5) / 5
    pos = 1.2 / (2 * np.sin(np.pi / 5)) * np.column_stack([np.cos(ang), np.sin(ang)])
    pos[0] *= 1 + 0.3 / np.linalg.norm(pos[0])
    data = {
        "name": "pentagon-off",
        "time": {"t_final": t_final, "dt": 0.01, "method": "rk4"},
        "agents": {"positions": pos.tolist(), "velocities": np.zeros((5, 2)).tolist()},
        "graph": {"kind": "ring"},
        "formation": {"shape": "polygon", "side": 1.2},
        "protocol": {"name": "paper"},
    }
    return formsim.simulate(scenario_from_dict(data))


def _pair_lines(ax):
    return {ln.get_label(): ln for ln in ax.get_lines() if ln.get_label().startswith("‖")}


def test_distances_draw_the_pair_that_sets_formation_error():
    """Reproducer: the pentagon's worst pair, a diagonal, was left out of the figure."""
    r = _pentagon_off()
    h = r.scenario.formation.distances
    x = r.x[-1]
    err = np.abs(np.linalg.norm(x[:, None] - x[None], axis=-1) - h)
    i, j = np.unravel_index(np.argmax(np.triu(err, 1)), err.shape)
    assert {int(i), int(j)} in ({0, 2}, {0, 3})  # a diagonal, not an edge
    assert err[i, j] == pytest.approx(r.metrics["formation_error"], rel=1e-9)
    assert plotting.worst_pair(x, h) == (int(i), int(j))
    fig = plotting.plot(r, "distances")
    lines = _pair_lines(fig.axes[0])
    worst = [lab for lab in lines if "sets formation_error" in lab]
    assert len(worst) == 1 and worst[0].startswith(f"‖x{i} − x{j}‖")
    edges = [f"‖x{a} − x{b}‖" for a, b in plotting.formation_edges(h)]
    assert len(edges) == 5 and set(edges) <= set(lines)
    assert len(lines) == 6
    widths = {lab: ln.get_linewidth() for lab, ln in lines.items()}
    assert widths[worst[0]] > 2 * max(w for lab, w in widths.items() if lab != worst[0])


def test_distances_of_a_lattice_draw_its_edges_not_ring_pairs():
    """Reproducer: a 6-column grid got the pairs (i, i+1), across row ends too."""
    r = formsim.simulate(formsim.load_scenario("swarm-24", {"time.t_final": 0.5}))
    h = r.scenario.formation.distances
    edges = {(int(a), int(b)) for a, b in plotting.formation_edges(h)}
    assert (5, 6) not in edges  # the end of one row and the start of the next
    fig = plotting.plot(r, "distances")
    lines = _pair_lines(fig.axes[0])
    pairs = {
        tuple(int(v) for v in lab.split("‖")[1].replace("x", "").split(" − ")) for lab in lines
    }
    worst = plotting.worst_pair(r.x[-1], h)
    assert len(pairs) == 10 and worst in pairs
    assert pairs - {worst} <= edges
    assert any("of 38 edges" in t for t in _legend_texts(fig))


def test_colorbar_numbers_agents_from_zero():
    fig = plotting.plot(_ring(12), "positions")
    bar = next(ax for ax in fig.axes if "agent (" in ax.get_ylabel())
    ticks = bar.get_yticks()
    lo, hi = bar.get_ylim()
    shown = [tk for tk in ticks if lo - 1e-9 <= tk <= hi + 1e-9]
    assert (lo, hi) == (0, 11) and shown[0] == 0 and shown[-1] <= 11
    assert all(float(tk).is_integer() for tk in shown)


def test_3d_paths_fit_the_data_at_equal_scale():
    """Reproducer: the 3-D view was a cube on the longest span, mostly empty."""
    r = formsim.simulate(formsim.load_scenario("octahedron-3d", {"time.t_final": 20.0}))
    fig = plotting.plot(r, "paths")
    ax3, xy, xz = fig.axes
    spans = np.array([np.ptp(ax3.get_xlim()), np.ptp(ax3.get_ylim()), np.ptp(ax3.get_zlim())])
    box = np.asarray(ax3.get_box_aspect())
    assert np.allclose(spans / box, (spans / box)[0])  # one scale on the three axes
    data = np.ptp(r.x.reshape(-1, 3), axis=0)
    assert spans[0] > 2.5 * spans[1]  # a flight along x: no longer a cube
    assert np.all(spans >= data)
    for ax in (xy, xz):
        assert ax.get_aspect() == 1.0 and ax.get_adjustable() == "box"
        assert np.ptp(ax.get_xlim()) > 2.5 * np.ptp(ax.get_ylim())
    width, height = fig.get_size_inches()
    assert height < 0.3 * width


def test_animation_size_and_trail(paper_b, tmp_path):
    path = save_animation(paper_b, tmp_path / "a.gif", max_frames=5, size=(800, 400), trail=2.0)
    with Image.open(path) as im:
        assert im.size == (800, 400)
    assert [p.name for p in tmp_path.iterdir()] == ["a.gif"]  # no temporary left
    with pytest.raises(ValueError, match=r"^size \(50x400\) must be between 100 and 4000"):
        save_animation(paper_b, tmp_path / "b.gif", size=(50, 400))
    with pytest.raises(ValueError, match=r"^trail \(-1\) must be finite seconds"):
        save_animation(paper_b, tmp_path / "b.gif", trail=-1)
