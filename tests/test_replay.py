"""The replay page's data and files (formsim.outputs.replay), without a browser.

What the page draws from that data is checked in a real browser by test_replay_browser.py.
"""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

import formsim as fs
from formsim.outputs.replay import (
    CSP,
    RunView,
    compare_html,
    frame_indices,
    payload,
    replay_html,
    view_of_folder,
    view_of_result,
)
from formsim.outputs.replay import embed as P
from formsim.scenario import load_scenario
from formsim.simulate import simulate
from helpers import cli

MB = 1_000_000


def page_data(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="formsim-data">(.*?)</script>', text, re.S)
    assert m, "the page embeds its data"
    return json.loads(m.group(1).replace("<\\/", "</"))


def f32(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype="<f4")


@pytest.fixture(scope="module")
def tracking() -> fs.Result:
    return simulate(load_scenario("paper-b-tracking"))


@pytest.fixture(scope="module")
def short() -> fs.Result:
    return simulate(load_scenario("paper-b", {"time.t_final": 2.0}))


# -- the thinning rule -------------------------------------------------------------


@pytest.mark.parametrize(
    ("T", "frame_bytes"),
    [(1, 100), (2, 100), (8001, 192), (8001, 224), (100, 10**6), (4001, 24000)],
)
def test_the_frames_follow_the_stated_rule(T, frame_bytes):
    idx = frame_indices(T, frame_bytes)
    cap = max(P.MIN_FRAMES, P.FRAME_BYTES // frame_bytes)
    cap = max(2, min(cap, P.MAX_FRAME_BYTES // frame_bytes))
    assert idx[0] == 0 and idx[-1] == T - 1
    assert idx.size <= max(cap, 1) or T <= cap
    if T <= cap:
        assert np.array_equal(idx, np.arange(T))
    else:
        k = idx[1] - idx[0]
        assert np.all(np.diff(idx[:-1]) == k)  # every k-th sample, then the last
        assert 0 < idx[-1] - idx[-2] <= k
        # k is the smallest stride that keeps at most cap frames
        assert (T - 1) / (k - 1) > cap - 1 if k > 1 else True


def test_the_paper_b_tracking_page_is_within_its_budget(tracking):
    text = replay_html(tracking)
    size = len(text.encode("utf-8"))
    assert size <= 2 * MB, f"{size / MB:.2f} MB"
    data = page_data(text)
    (run,) = data["runs"]
    assert run["samples"] == 8001 and run["n"] == 4 and run["dim"] == 2
    # four terms and the positions and velocities: 192 bytes a frame -> every 2nd sample
    assert run["stride"] == 2 and run["frames"] == 4001
    assert run["u"] is None  # no filter: the input is the sum of the terms
    assert set(run["terms"]) == set(tracking.u_terms)


def test_a_thousand_agents_stay_under_20_mb():
    """The 1,000-agent page, from 4,001 samples in 3-D (the terms are dropped above 100
    agents; the frames are capped by MAX_FRAME_BYTES)."""
    T, n, d = 4001, 1000, 3
    rng = np.random.default_rng(np.random.SeedSequence(7))
    x = rng.normal(size=(T, n, d))
    view = RunView(
        name="synthetic",
        label="synthetic",
        t=np.linspace(0.0, 40.0, T),
        x=x,
        v=x,
        u=x,
        u_terms={"formation": x, "velocity": x},
        filtered=False,
        lyapunov=np.ones(T),
        status="ok",
        outcome="not formed",
        message="reached t_final",
    )
    data = payload(view)
    text = json.dumps({"runs": [data]})
    assert len(text) < 20 * MB, f"{len(text) / MB:.1f} MB"
    assert data["terms"] == {} and data["u"] is not None
    assert data["frames"] * (3 * n * d * 4) <= P.MAX_FRAME_BYTES


# -- what the page holds -----------------------------------------------------------


def test_the_page_holds_the_run_at_its_frames(tracking):
    data = page_data(replay_html(tracking))
    (run,) = data["runs"]
    idx = frame_indices(8001, 192)
    t = np.frombuffer(base64.b64decode(run["t"]), dtype="<f8")
    assert np.array_equal(t, tracking.t[idx])
    x = f32(run["x"]).reshape(-1, 4, 2)
    np.testing.assert_allclose(x, tracking.x[idx], rtol=1e-6, atol=1e-5)
    terms = sum(f32(a).reshape(-1, 4, 2) for a in run["terms"].values())
    np.testing.assert_allclose(terms, tracking.u[idx], rtol=1e-5, atol=1e-5)
    fe = f32(run["series"]["formation_error"])
    np.testing.assert_allclose(fe, tracking.series.formation_error[idx], rtol=1e-6, atol=1e-6)
    cl = f32(run["series"]["clearance"])
    np.testing.assert_allclose(cl, tracking.series.clearance.min(axis=1)[idx], rtol=1e-6)
    assert len(run["obstacles"]) == 3 and run["obstacles"][0]["R"] == 5.5
    # the obstacle term switching on, at the sample where an agent enters a zone
    on = [e["t"] for e in run["events"] if e["kind"] == "zone-on"]
    inside = tracking.series.inside_zone
    first = tracking.t[np.flatnonzero(inside)[0]]
    assert on[0] == first
    # the directed ring: i receives from j
    g = np.frombuffer(base64.b64decode(run["graph"]["edges"]), dtype="<i4").reshape(-1, 2)
    assert {tuple(e) for e in g} == {(0, 3), (1, 0), (2, 1), (3, 2)}
    assert run["outcome"] == "formed" and run["status"] == "ok"


def test_the_desired_shape_is_the_formation_fitted_to_the_agents(tracking):
    (run,) = page_data(replay_html(tracking))["runs"]
    s = run["formation"]["shape"]
    q = f32(s["points"]).reshape(4, 2)
    rot = f32(s["R"]).reshape(-1, 2, 2)
    c = f32(s["c"]).reshape(-1, 2)
    fit = q @ rot[-1] + c[-1]
    dist = np.linalg.norm(fit[:, None] - fit[None], axis=-1)
    np.testing.assert_allclose(dist, tracking.scenario.formation.distances, atol=1e-4)
    # at the end the group has formed: the fitted shape sits on the agents
    np.testing.assert_allclose(fit, tracking.x[-1], atol=0.02)


def test_the_page_asks_for_nothing(short):
    text = replay_html(short)
    assert f'content="{CSP}"' in text and "default-src 'none'" in CSP
    # no address of any kind in the page's own code or data
    assert not re.search(r"(?i)\b(https?:|//cdn|src=\"http)", text)


def test_a_folder_gives_the_page_a_result_gives(short, tmp_path):
    from formsim.outputs.files import write_run

    out = tmp_path / "out"
    write_run(short, out, plots=False)
    assert (out / "replay.html").is_file()
    a = payload(view_of_result(short))
    for path in (out, out / "trajectory.npz"):
        b = payload(view_of_folder(path))
        for key in ("t", "x", "v", "u"):
            assert a[key] == b[key], key
        assert a["terms"] == b["terms"]
        assert a["status"] == b["status"] and a["outcome"] == b["outcome"]
        assert a["graph"] == b["graph"] and a["obstacles"] == b["obstacles"]
        for key, arr in a["series"].items():
            np.testing.assert_allclose(f32(b["series"][key]), f32(arr), rtol=1e-6, atol=1e-9)


def test_a_bare_trajectory_is_drawn_without_its_scenario(short, tmp_path):
    from formsim.outputs.files import write_run

    out = tmp_path / "out"
    write_run(short, out, plots=False, html=False)
    assert not (out / "replay.html").exists()
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "trajectory.npz").write_bytes((out / "trajectory.npz").read_bytes())
    data = payload(view_of_folder(bare / "trajectory.npz"))
    assert data["obstacles"] == [] and data["graph"] is None and data["formation"] is None
    assert any("no scenario.toml" in note for note in data["notes"])


def test_compare_puts_every_run_on_one_page(short):
    other = simulate(short.scenario.replace_protocol("linear-consensus"))
    text = compare_html([short, other], labels=["paper", "linear-consensus"], title="x")
    data = page_data(text)
    assert [r["label"] for r in data["runs"]] == ["paper", "linear-consensus"]
    assert data["title"] == "x"


def test_result_to_html_and_its_jupyter_view(short, tmp_path):
    text = short.to_html()
    assert text.startswith("<!doctype html>")
    p = short.to_html(tmp_path / "r.html")
    assert p.read_text("utf-8") == text
    frame = short._repr_html_()
    assert frame.startswith("<iframe srcdoc=") and "&lt;!doctype html&gt;" in frame


# -- the commands ------------------------------------------------------------------


def test_run_writes_the_replay_and_no_html_skips_it(tmp_path, capsys):
    out = tmp_path / "out"
    code, text, err = cli(
        ["run", "paper-b", "--set", "time.t_final=1", "--out", out, "--no-plots"], capsys
    )
    assert code == 0, err
    assert (out / "replay.html").is_file() and "replay.html" in text
    code, _, err = cli(
        ["run", "paper-b", "--set", "time.t_final=1", "--out", out, "--no-plots", "--no-html"],
        capsys,
    )
    assert code == 0, err
    assert not (out / "replay.html").exists()
    code, text, err = cli(["view", out], capsys)
    assert code == 0, err
    assert (out / "replay.html").is_file() and str(out / "replay.html") in text
    code, text, err = cli(["view", out / "trajectory.npz", "--out", tmp_path / "v.html"], capsys)
    assert code == 0, err and (tmp_path / "v.html").is_file()


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda p: p, "is not a file or folder"),
        (lambda p: (p.mkdir(), p)[1], "holds no trajectory.npz"),
        (lambda p: (p.write_bytes(b"not a zip"), p)[1], "is not a readable .npz"),
        (lambda p: (np.savez(p, t=np.zeros(3)), p.with_suffix(".npz"))[1], "has no x, v, u"),
    ],
)
def test_view_refuses_what_is_not_a_run_in_one_line(tmp_path, capsys, make, needle):
    path = make(tmp_path / "thing")
    code, _, err = cli(["view", path], capsys)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("error: PATH:") and needle in err


def test_view_refuses_a_trajectory_of_another_scenario(short, tmp_path, capsys):
    from formsim.outputs.files import write_run

    out = tmp_path / "out"
    write_run(short, out, plots=False, html=False)
    (out / "scenario.toml").write_text(load_scenario("octahedron-3d").to_toml(), "utf-8")
    code, _, err = cli(["view", out], capsys)
    assert code == 2 and "are not of one run" in err and err.count("\n") == 1


def test_a_damaged_summary_or_graph_log_is_named_not_fatal(short, tmp_path):
    from formsim.outputs.files import write_run

    out = tmp_path / "out"
    write_run(short, out, plots=False, html=False)
    for text in ("[1, 2]", "{", '{"event": {"t": "soon"}, "metrics": {"trapped_intervals": 3}}'):
        (out / "summary.json").write_text(text, "utf-8")
        data = payload(view_of_folder(out))
        assert data["status"] == "unknown" and data["event"] is None
        assert any("summary.json" in note for note in data["notes"]), text


def test_a_trajectory_with_a_bad_term_keeps_the_rest(short, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    np.savez(
        out / "trajectory.npz",
        t=short.t,
        x=short.x,
        v=short.v,
        u=short.u,
        u_formation=short.u_terms["formation"],
        u_broken=np.zeros(3),
        lyapunov=np.full(short.t.shape, np.nan),
    )
    data = payload(view_of_folder(out))
    assert list(data["terms"]) == ["formation"] and data["series"]["lyapunov"] is None
    assert any("u_broken" in n for n in data["notes"]) and any("V" in n for n in data["notes"])


def test_a_graph_too_large_to_embed_is_named_on_the_page(monkeypatch, tracking):
    monkeypatch.setattr(P, "GRAPH_MAX_EDGES", 3)  # the ring has 4 edges
    data = payload(view_of_result(tracking))
    assert data["graph"]["edges"] == [] and "the graph's edges (more than 3)" in data["notes"]
