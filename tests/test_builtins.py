"""The built-in scenarios: each loads, and the named departures do what they promise."""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs


@pytest.mark.parametrize("name", fs.builtin_names())
def test_builtin_loads_and_round_trips(name, tmp_path):
    sc = fs.load_scenario(name)
    path = tmp_path / f"{name}.toml"
    path.write_text(sc.to_toml())
    back = fs.load_scenario(path)
    assert np.array_equal(back.positions, sc.positions)
    assert back.to_dict() == sc.to_dict()
    assert sc.description  # every built-in says what it is (and names its departures)


def test_paper_b_tracking_meets_its_promise():
    sc = fs.load_scenario("paper-b-tracking")
    r = fs.simulate(sc)
    assert r.status == "ok"
    clear = r.metrics["min_obstacle_clearance"]
    for ob, c in zip(sc.obstacles, clear, strict=True):
        assert 0 < c < ob.detection_radius - ob.radius  # entered every detection zone
    assert r.metrics["formation_error"] < 0.05
    assert r.metrics["claims"]["C4"]["holds"] and r.metrics["claims"]["C4"]["tested"]


def test_paper_builtins_are_literal():
    a, b = fs.load_scenario("paper-a"), fs.load_scenario("paper-b")
    for sc in (a, b):
        assert np.array_equal(sc.positions, [[2.5, 1.7], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]])
        assert np.array_equal(sc.velocities, [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]])
        assert (sc.protocol.a, sc.protocol.beta, sc.protocol.gamma) == (2.5, 15.0, 4.0)
        assert sc.time.t_final == 30.0 and sc.reference is None
        assert np.array_equal(sc.graph.adjacency, fs.Graph.kind("ring", 4).adjacency)
    assert not a.obstacles
    assert [(o.center.tolist(), o.radius, o.detection_radius) for o in b.obstacles] == [
        ([26.0, 16.0], 2.5, 5.5),
        ([40.0, 30.0], 1.0, 2.5),
        ([60.0, 25.0], 2.0, 4.0),
    ]


def test_larger_and_3d_builtins():
    assert fs.load_scenario("swarm-24").n >= 20
    r = fs.simulate(fs.load_scenario("octahedron-3d"))
    assert r.scenario.dim == 3 and r.status == "ok"
    assert r.metrics["formation_error"] < 0.05
