"""The replay page in a real browser: headless Chromium driven by Playwright.

The browser is the system's (Debian's ``chromium`` package, through Playwright's
``executable_path``: ``playwright install`` cannot download one here). Without it these
tests skip, naming the package; ``.ci/run`` installs it and sets
``FORMSIM_REQUIRE_BROWSER=1``, under which a missing browser fails instead.
"""

from __future__ import annotations

import io
import os
import shutil

import numpy as np
import pytest

from formsim.outputs.replay import frame_indices, write_compare, write_replay
from formsim.scenario import builtin_names, load_scenario
from formsim.simulate import simulate

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
VIEWPORT = {"width": 1280, "height": 800}


def _browser_path() -> str | None:
    env = os.environ.get("FORMSIM_CHROMIUM")
    if env:
        return env
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def _missing(reason: str):
    if os.environ.get("FORMSIM_REQUIRE_BROWSER") == "1":
        pytest.fail(f"FORMSIM_REQUIRE_BROWSER=1 but {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("needs the Python package playwright (pip install 'formsim[test]')")
    path = _browser_path()
    if path is None:
        _missing(
            "needs a Chromium browser: install Debian's package chromium "
            "(apt-get install chromium), or set FORMSIM_CHROMIUM to its path"
        )
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=path, args=["--no-sandbox"])
        yield b
        b.close()


class Page:
    """A page of the browser with every console message, page error and request kept."""

    def __init__(self, browser, path):
        self.page = browser.new_page(viewport=VIEWPORT, device_scale_factor=1)
        self.console, self.requests = [], []
        self.page.on("console", lambda m: self.console.append((m.type, m.text)))
        self.page.on("pageerror", lambda e: self.console.append(("pageerror", str(e))))
        self.page.on("request", lambda r: self.requests.append(r.url))
        self.url = path.resolve().as_uri()
        self.page.goto(self.url)
        # a function, not a string: the page's CSP forbids eval, which a string would need
        self.page.wait_for_function("() => window.formsim && window.formsim.ready", timeout=20000)

    def js(self, expr, arg=None):
        return self.page.evaluate(expr, arg)

    def shot(self) -> np.ndarray:
        """The viewport as RGB ``(H, W, 3)`` in 0..255."""
        from matplotlib.image import imread

        png = self.page.screenshot(type="png")
        return (imread(io.BytesIO(png), format="png")[..., :3] * 255).round().astype(int)

    def close(self):
        self.page.close()


@pytest.fixture(scope="module")
def tracking():
    return simulate(load_scenario("paper-b-tracking"))


@pytest.fixture(scope="module")
def tracking_page(browser, tracking, tmp_path_factory):
    path = write_replay(tracking, tmp_path_factory.mktemp("replay") / "replay.html")
    page = Page(browser, path)
    yield page
    page.close()


def hex_rgb(color: str) -> np.ndarray:
    return np.array([int(color[k : k + 2], 16) for k in (1, 3, 5)])


def test_the_page_loads_offline_with_no_request_and_no_error(tracking_page):
    p = tracking_page
    assert p.requests == [p.url], "the page asked for more than itself"
    assert p.console == [], p.console
    assert p.js("() => window.formsim.errors") == []
    assert p.js("() => window.formsim.frames") == 4001
    assert p.js("() => Object.keys(window.formsim.layers)") == [
        "obstacles",
        "graph",
        "formation",
        "shape",
        "trails",
        "agents",
        "velocity",
        "input",
    ]


def agents_only(p):
    for name in p.js("() => Object.keys(window.formsim.layers)"):
        p.js("([n, on]) => window.formsim.setLayer(n, on)", [name, name == "agents"])


def test_agents_are_drawn_where_the_trajectory_puts_them(tracking_page, tracking):
    """At the first and the last frame, each agent's disc is centred on its position
    (projected by the page's camera) to within a pixel, in its own colour; the two
    pictures differ."""
    p = tracking_page
    agents_only(p)
    idx = frame_indices(8001, 192)
    pictures = []
    for frame in (0, 4000):
        assert p.js("(i) => window.formsim.setFrame(i)", frame) == frame
        assert p.js("() => window.formsim.frame") == frame
        k = idx[frame]
        assert p.js("() => window.formsim.time") == pytest.approx(tracking.t[k], abs=1e-12)
        img = p.shot()
        pictures.append(img)
        for i in range(4):
            sx, sy = p.js("(q) => window.formsim.toScreen(q)", tracking.x[k, i].tolist())
            color = hex_rgb(p.js("(i) => window.formsim.agentColor(i, 4)", i))
            x0, y0 = int(sx) - 9, int(sy) - 9
            win = img[y0 : y0 + 19, x0 : x0 + 19]
            mask = np.abs(win - color).sum(axis=-1) <= 30
            assert mask.sum() >= 20, f"agent {i} not drawn near ({sx:.1f}, {sy:.1f})"
            ys, xs = np.nonzero(mask)
            # pixel (col, row) covers [col, col + 1): its centre is col + 0.5
            cx, cy = x0 + xs.mean() + 0.5, y0 + ys.mean() + 0.5
            assert abs(cx - sx) <= 1.0 and abs(cy - sy) <= 1.0, (i, frame, cx - sx, cy - sy)
    assert np.abs(pictures[0] - pictures[1]).sum() > 0
    assert p.js("() => window.formsim.errors") == []


def test_toggling_a_layer_changes_the_picture(tracking_page):
    p = tracking_page
    p.js("() => window.formsim.setFrame(2500)")
    for name in ("trails", "obstacles", "graph", "velocity", "input", "shape", "formation"):
        p.js(
            "() => { for (const k of Object.keys(window.formsim.layers)) "
            "window.formsim.setLayer(k, k === 'agents') }"
        )
        before = p.shot()
        p.js("(n) => window.formsim.setLayer(n, true)", name)
        assert p.js("(n) => window.formsim.layers[n]", name) is True
        assert np.abs(p.shot() - before).sum() > 0, name
        p.js("(n) => window.formsim.setLayer(n, false)", name)
        assert np.array_equal(p.shot(), before), name
    with pytest.raises(Exception, match="no layer"):
        p.js("() => window.formsim.setLayer('nope', true)")


def test_play_pause_and_the_keyboard(tracking_page):
    p = tracking_page
    p.js("() => window.formsim.setFrame(0)")
    p.js("() => window.formsim.play()")
    p.page.wait_for_timeout(400)
    p.js("() => window.formsim.pause()")
    moved = p.js("() => window.formsim.frame")
    assert moved > 0
    p.page.wait_for_timeout(200)
    assert p.js("() => window.formsim.frame") == moved  # paused: it stays
    p.page.keyboard.press("ArrowRight")
    assert p.js("() => window.formsim.frame") == moved + 1
    p.page.keyboard.press("Shift+ArrowRight")
    assert p.js("() => window.formsim.frame") == moved + 11
    p.page.keyboard.press("ArrowLeft")
    assert p.js("() => window.formsim.frame") == moved + 10
    rate = p.js("() => window.formsim.rate()")
    p.page.keyboard.press("+")
    assert p.js("() => window.formsim.rate()") == 2 * rate
    p.page.keyboard.press("-")
    p.page.keyboard.press("-")
    assert p.js("() => window.formsim.rate()") == rate / 2
    p.page.keyboard.press(" ")
    assert p.js("() => window.formsim.playing()") is True
    p.page.keyboard.press(" ")
    assert p.js("() => window.formsim.playing()") is False
    p.page.keyboard.press("End")
    assert p.js("() => window.formsim.frame") == 4000
    # after a click on the play button, space pauses (the button does not keep the focus)
    p.page.get_by_title("play / pause (space)").click()
    assert p.js("() => window.formsim.playing()") is True
    p.page.keyboard.press(" ")
    assert p.js("() => window.formsim.playing()") is False
    was = p.js("() => window.formsim.layers.trails")
    frame = p.js("() => window.formsim.setFrame(100)")
    p.page.locator("input[data-layer=trails]").click()  # a layer's checkbox, the same
    p.page.keyboard.press("ArrowLeft")
    assert p.js("() => window.formsim.layers.trails") is (not was)  # toggled once
    assert p.js("() => window.formsim.frame") == frame - 1  # the key reached the page
    p.page.locator("input[data-layer=trails]").click()
    assert p.js("() => window.formsim.errors") == []


def test_hover_shows_the_agent_its_speed_and_its_input_by_term(tracking_page, tracking):
    p = tracking_page
    agents_only(p)
    frame = 2500
    p.js("(i) => window.formsim.setFrame(i)", frame)
    k = frame_indices(8001, 192)[frame]
    sx, sy = p.js("(q) => window.formsim.toScreen(q)", tracking.x[k, 2].tolist())
    p.page.mouse.move(sx, sy)
    tip = p.page.locator("#tip")
    assert tip.is_visible()
    text = tip.inner_text()
    assert "agent 2" in text
    speed = float(np.linalg.norm(tracking.v[k, 2]))
    assert f"{float(f'{speed:.4g}'):g} m/s" in text
    for term in tracking.u_terms:
        assert term in text
    p.page.mouse.move(5, 5)


@pytest.fixture(scope="module")
def octahedron_page(browser, tmp_path_factory):
    r = simulate(load_scenario("octahedron-3d"))
    path = write_replay(r, tmp_path_factory.mktemp("oct") / "replay.html")
    page = Page(browser, path)
    yield page, r
    page.close()


def test_a_3d_run_orbits_and_zooms(octahedron_page):
    p, r = octahedron_page
    assert p.console == [] and p.requests == [p.url]
    p.js("() => window.formsim.setFrame(300)")
    box = p.page.locator("#stage canvas").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    q = r.x[0, 0].tolist()
    before_px = p.js("(q) => window.formsim.toScreen(q)", q)
    before = p.shot()
    yaw = p.js("() => window.formsim.camera.yaw")
    p.page.mouse.move(cx, cy)
    p.page.mouse.down()
    p.page.mouse.move(cx + 120, cy + 40, steps=6)
    p.page.mouse.up()
    assert p.js("() => window.formsim.camera.yaw") == pytest.approx(yaw + 1.2, abs=1e-9)
    assert p.js("(q) => window.formsim.toScreen(q)", q) != before_px
    assert np.abs(p.shot() - before).sum() > 0
    zoom = p.js("() => window.formsim.camera.zoom")
    p.page.mouse.move(cx, cy)
    p.page.mouse.wheel(0, -200)
    p.page.wait_for_function("(z) => window.formsim.camera.zoom > z", arg=zoom)
    assert p.js("() => window.formsim.errors") == []


def test_compare_html_syncs_the_runs_on_one_timeline(browser, tmp_path):
    sc = load_scenario("paper-b", {"time.t_final": 4.0})
    runs = [simulate(sc), simulate(sc.replace_protocol("linear-consensus"))]
    path = write_compare(runs, tmp_path / "compare.html", labels=["paper", "linear"], title="t")
    p = Page(browser, path)
    try:
        assert p.console == [] and p.requests == [p.url]
        assert [r["label"] for r in p.js("() => window.formsim.runs")] == ["paper", "linear"]
        assert p.page.locator("#stage canvas").count() == 2
        p.js("() => window.formsim.setFrame(100)")
        t = p.js("() => window.formsim.time")
        assert t == pytest.approx(runs[0].t[100])
        assert p.js("() => window.formsim.overlay(true)") is True
        assert p.page.locator("#stage canvas").count() == 1
        p.js("() => window.formsim.overlay(false)")
        assert p.page.locator("#stage canvas").count() == 2
        assert p.js("() => window.formsim.errors") == []
    finally:
        p.close()


#: Built-ins made small enough for a quick page: the large swarm as test_swarm.py scales it.
SMALL = {
    "swarm-100k": {
        "agents.count": 2000,
        "obstacles[0].count": 20,
        "obstacles[0].region": [[-44.0, -44.0], [44.0, 44.0]],
        "time.t_final": 0.05,
    }
}


@pytest.mark.parametrize("name", builtin_names())
def test_every_builtin_page_draws_without_error(browser, tmp_path, name):
    """Every built-in scenario (its first seconds) replays with no error: moving
    obstacles, shapes, switching and proximity graphs, networks, 3-D, 2,000 agents."""
    sc = load_scenario(name)
    over = SMALL.get(name, {"time.t_final": min(sc.time.t_final, 3.0)})
    r = simulate(load_scenario(name, over))
    p = Page(browser, write_replay(r, tmp_path / "replay.html"))
    try:
        assert p.requests == [p.url] and p.console == [], p.console
        frames = p.js("() => window.formsim.frames")
        for f in (0, frames // 2, frames - 1):
            p.js("(i) => window.formsim.setFrame(i)", f)
        for layer in p.js("() => Object.keys(window.formsim.layers)"):
            p.js("(n) => window.formsim.setLayer(n, true)", layer)
        p.js("() => window.formsim.setFrame(1)")
        assert p.js("() => window.formsim.errors") == []
    finally:
        p.close()


@pytest.mark.parametrize(("T", "n", "d"), [(1, 3, 2), (5, 2, 1), (5, 3, 4), (3, 1, 3)])
def test_odd_runs_draw_without_error(browser, tmp_path, T, n, d):
    """One sample, 1-D, 4-D (the first three coordinates drawn), one agent: a bare
    trajectory (no scenario) of each replays without error."""
    from formsim.outputs.replay import RunView

    x = np.arange(T * n * d, dtype=float).reshape(T, n, d)
    view = RunView(
        name="odd",
        label="odd",
        t=np.linspace(0.0, 1.0, T),
        x=x,
        v=np.ones_like(x),
        u=np.zeros_like(x),
        u_terms={},
        filtered=False,
        lyapunov=None,
        status="ok",
        outcome="unknown",
        message="",
    )
    p = Page(browser, write_replay(view, tmp_path / "odd.html"))
    try:
        assert p.console == [] and p.js("() => window.formsim.frames") == T
        p.js("(i) => window.formsim.setFrame(i)", T - 1)
        p.page.keyboard.press("ArrowRight")
        for layer in p.js("() => Object.keys(window.formsim.layers)"):
            p.js("(n) => window.formsim.setLayer(n, true)", layer)
        p.js("() => { window.formsim.play(); window.formsim.pause(); }")
        assert p.js("() => window.formsim.errors") == []
    finally:
        p.close()
