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
    fig = plotting.plot(paper_b, "distances")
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
    assert any("agent (1–12)" in ax.get_ylabel() for ax in fig.axes)  # the colorbar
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
