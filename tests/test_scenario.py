"""Scenarios (scenario/): building, overrides, validation errors, files and TOML round trips."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

import formsim as fs
from formsim import FormsimError, FormsimWarning, Graph, ScenarioError
from formsim.scenario import builtin_names, builtin_text, load_scenario, scenario_from_dict
from helpers import RING4, TETRA_H, pin, square_h


@pytest.fixture
def paper_b() -> dict:
    return tomllib.loads(builtin_text("paper-b"))


def with_value(data: dict, path, value) -> dict:
    """A deep copy of ``data`` with ``data[path[0]][path[1]]... = value``."""
    d = copy.deepcopy(data)
    node = d
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return d


def without(data: dict, path) -> dict:
    d = copy.deepcopy(data)
    node = d
    for key in path[:-1]:
        node = node[key]
    del node[path[-1]]
    return d


# -- building -----------------------------------------------------------------


def test_builtin_scenarios_load(paper_b):
    assert {"paper-a", "paper-b"} <= set(builtin_names())
    sc = load_scenario("paper-b")
    assert (sc.n, sc.dim) == (4, 2)
    assert sc.graph == Graph(RING4)
    assert np.allclose(sc.formation.distances, square_h(), rtol=1e-15)
    assert [o.center.tolist() for o in sc.obstacles] == [[26, 16], [40, 30], [60, 25]]
    assert [(o.radius, o.detection_radius) for o in sc.obstacles] == [
        (2.5, 5.5),
        (1.0, 2.5),
        (2.0, 4.0),
    ]
    assert (sc.protocol.a, sc.protocol.beta, sc.protocol.gamma) == (2.5, 15.0, 4.0)
    assert sc.time.t_final == 30.0 and sc.pairs == "all"
    assert np.array_equal(sc.positions, [[2.5, 1.7], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]])
    assert np.array_equal(sc.velocities, [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]])
    assert load_scenario("paper-a").obstacles == ()
    assert scenario_from_dict(paper_b).graph == sc.graph


def test_overrides_apply(paper_b):
    sc = load_scenario(
        "paper-b",
        overrides={
            "time.rtol": 1e-10,
            "protocol.a": 1.0,
            "obstacles[0].radius": 2.0,
            "obstacles.1.detection_radius": 3.0,
            "events.collision_distance": 0.5,
        },
    )
    assert sc.time.rtol == 1e-10 and sc.protocol.a == 1.0
    assert sc.obstacles[0].radius == 2.0 and sc.obstacles[1].detection_radius == 3.0
    assert sc.collision_distance == 0.5


def test_scenario_with_graph_kind_edges_and_shapes(paper_b):
    d = without(paper_b, ["graph", "adjacency"])
    d["graph"]["kind"] = "ring"
    assert scenario_from_dict(d).graph == Graph(RING4)
    d["graph"] = {"edges": [[3, 0], [0, 1], [1, 2], [2, 3]]}
    assert scenario_from_dict(d).graph == Graph(RING4)
    d["formation"] = {"shape": "polygon", "side": 4.0}
    assert np.allclose(scenario_from_dict(d).formation.distances, square_h(), atol=1e-12)


def test_scenario_3d_tetrahedron():
    data = {
        "name": "tetra",
        "time": {"t_final": 1.0, "dt": 0.1},
        "agents": {"positions": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]},
        "graph": {"kind": "ring"},
        "formation": {"distances": TETRA_H},
        "protocol": {"kernel": "log-inverse-square"},
    }
    sc = scenario_from_dict(data)
    assert (sc.n, sc.dim) == (4, 3)
    assert np.array_equal(sc.velocities, np.zeros((4, 3)))


def test_graph_without_spanning_tree_warns_from_scenario(paper_b):
    two_parts = [[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]]
    data = with_value(paper_b, ["graph", "adjacency"], two_parts)
    with pytest.warns(FormsimWarning, match="spanning tree"):
        scenario_from_dict(data)


def test_replace_and_with_time_revalidate():
    sc = load_scenario("paper-b")
    moved = sc.replace(positions=sc.positions + 1.0)
    assert np.array_equal(moved.positions, sc.positions + 1.0)
    assert sc.with_time(rtol=1e-11).time.rtol == 1e-11
    with pytest.raises(ScenarioError, match=r"agents\.positions\[0\]: agent 0 starts inside"):
        sc.replace(positions=[[26, 16], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]])
    with pytest.raises(FormsimError, match=pin("time.dt", r"\(-1(\.0)?\) must be positive")):
        sc.with_time(dt=-1.0)
    with pytest.raises(FormsimError, match=r"graph: replace\(\) takes positions"):
        sc.replace(graph=None)


def test_scenario_from_dict_accepts_kernel_object(paper_b):
    data = with_value(paper_b, ["protocol", "kernel"], fs.LogInverse())
    sc = scenario_from_dict(data)
    assert isinstance(sc.protocol.kernel, fs.LogInverse)
    with pytest.raises(FormsimError, match=r"protocol\.kernel: a user kernel object cannot"):
        sc.to_toml()


@pytest.mark.parametrize("drop", [["protocol", "kernel"], ["protocol"]])
def test_protocol_defaults(paper_b, drop):
    # [protocol] keys are optional; the defaults are the paper's gains and the default kernel.
    sc = scenario_from_dict(without(paper_b, drop))
    assert sc.protocol.kernel == "log-inverse-square"
    assert (sc.protocol.a, sc.protocol.beta, sc.protocol.gamma) == (2.5, 15.0, 4.0)


# -- errors -------------------------------------------------------------------


BAD_VALUES = [
    # wrong shapes
    (
        ["agents", "positions"],
        [[1, 2], [3, 4], [5, 6]],
        r"formation\.distances: must be 3 x 3 for 3 agents, got 4 x 4",
    ),
    (
        ["agents", "velocities"],
        [[1, 2], [3, 4], [5, 6]],
        r"agents\.velocities: must have shape 4 x 2 \(4 agents in 2-D\), got 3 x 2",
    ),
    (
        ["agents", "velocities"],
        [[1, 2, 0]] * 4,
        r"agents\.velocities: must have shape 4 x 2 \(4 agents in 2-D\), got 4 x 3",
    ),
    (["agents", "positions"], [1.0, 2.0], r"agents\.positions: expected a list of equal-length"),
    (["graph", "adjacency"], [[0, 1], [1, 0]], r"graph\.adjacency: must be 4 x 4 for 4 agents"),
    (
        ["formation", "distances"],
        [[0, 1], [1, 0]],
        r"formation\.distances: must be 4 x 4 for 4 agents, got 2 x 2",
    ),
    (
        ["obstacles", 0, "center"],
        [1.0, 2.0, 3.0],
        r"obstacles\[0\]\.center: has 3 coordinates but agents live in 2-D",
    ),
    # NaN / inf
    (
        ["agents", "positions"],
        [[1, np.nan], [3, 4], [5, 6], [0, 0]],
        r"agents\.positions: entry \[0\]\[1\] is nan; every value must be finite",
    ),
    (
        ["agents", "velocities"],
        [[1, 0], [3, np.inf], [5, 6], [0, 0]],
        r"agents\.velocities: entry \[1\]\[1\] is inf; every value must be finite",
    ),
    (["obstacles", 2, "radius"], np.inf, pin("obstacles[2].radius", r"\(inf\) must be finite")),
    (["protocol", "gamma"], np.nan, pin("protocol.gamma", r"\(nan\) must be finite")),
    (["time", "rtol"], np.inf, pin("time.rtol", r"\(inf\) must be finite")),
    # negative gains and non-positive times
    (["protocol", "a"], -1.0, pin("protocol.a", r"\(-1(\.0)?\) must be non-negative")),
    (["protocol", "beta"], -15.0, pin("protocol.beta", r"\(-15(\.0)?\) must be non-negative")),
    (["protocol", "gamma"], -4.0, pin("protocol.gamma", r"\(-4(\.0)?\) must be non-negative")),
    (["time", "dt"], -0.01, pin("time.dt", r"\(-0\.01\) must be positive")),
    (["time", "t_final"], 0.0, pin("time.t_final", r"\(0(\.0)?\) must be positive")),
    (["time", "dt"], 40.0, pin("time.dt", r"\(40(\.0)?\) must not exceed t_final")),
    (["time", "max_steps"], 0, pin("time.max_steps", r"\(0\) must be >= 1")),
    (["protocol", "a"], "2.5", r"protocol\.a: expected a number, got '2\.5'"),
    (["protocol", "a"], True, r"protocol\.a: expected a number, got True"),
    # R <= r
    (
        ["obstacles", 1, "detection_radius"],
        1.0,
        pin("obstacles[1].detection_radius", r"\(1(\.0)?\) must exceed radius \(1(\.0)?\)"),
    ),
    (
        ["obstacles", 1, "detection_radius"],
        0.5,
        pin("obstacles[1].detection_radius", r"\(0\.5\) must exceed radius \(1(\.0)?\)"),
    ),
    # an agent that starts inside an obstacle
    (
        ["obstacles", 1, "center"],
        [1.3, 0.9],
        r"agents\.positions\[1\]: agent 1 starts inside obstacles\[1\] \(distance 0\.1 <= "
        r"radius 1\)",
    ),
    # non-realisable h
    (
        ["formation", "distances"],
        [[0, 1, 10, 1], [1, 0, 1, 1], [10, 1, 0, 1], [1, 1, 1, 0]],
        r"formation\.distances: no point set realises these distances: entries break the "
        r"triangle inequality",
    ),
    (
        ["formation", "distances"],
        TETRA_H,
        r"formation\.distances: these distances need 3 dimensions but agents live in 2-D",
    ),
    # self-loop and negative weight
    (
        ["graph", "adjacency"],
        [[1, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
        r"graph\.adjacency: entry \[0\]\[0\] is a self-loop \(1\); set the diagonal to 0",
    ),
    (
        ["graph", "adjacency"],
        [[0, 0, 0, -1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]],
        r"graph\.adjacency: entry \[0\]\[3\] is -1; weights must be >= 0",
    ),
    # bad choices
    (["time", "method"], "rk5", r"time\.method: unknown method 'rk5'"),
    (["time", "method"], "scipy:Foo", r"time\.method: scipy has no solver 'Foo'"),
    (
        ["protocol", "kernel"],
        "log-inv",
        r"protocol\.kernel: unknown value 'log-inv'; did you mean 'log-inverse'\?",
    ),
    (
        ["formation", "pairs"],
        "grap",
        r"formation\.pairs: unknown value 'grap'; did you mean "
        r"'graph'\?",
    ),
    (["protocol", "name"], "tanner", r"protocol\.name: unknown value 'tanner'"),
    (
        ["graph"],
        {"kind": "ring", "adjacency": RING4},
        r"graph: give exactly one of adjacency, edges or kind \(got adjacency, kind\)",
    ),
    (["obstacles"], {"center": [0, 0]}, r"obstacles: must be an array of tables"),
    (["time"], 3, r"time: must be a table \(\[time\]\), got int"),
]


@pytest.mark.parametrize(
    "path, value, match",
    BAD_VALUES,
    ids=[f"{'.'.join(map(str, p))}={v!r}"[:60] for p, v, _ in BAD_VALUES],
)
def test_scenario_rejects_bad_value(paper_b, path, value, match):
    # Every message starts with the dotted path of the offending field.
    with pytest.raises(FormsimError, match="^" + match) as info:
        scenario_from_dict(with_value(paper_b, path, value))
    assert info.value.field and str(info.value).startswith(info.value.field)


@pytest.mark.parametrize(
    "key, match",
    [
        ("protocol.gama", r"protocol\.gama: unknown key; did you mean 'gamma'\?"),
        ("time.rtoll", r"time\.rtoll: unknown key; did you mean 'rtol'\?"),
        ("protocl.a", r"protocl: unknown key; did you mean 'protocol'\?"),
        ("obstacles[0].raduis", r"obstacles\[0\]\.raduis: unknown key; did you mean 'radius'\?"),
        ("agents.velocity", r"agents\.velocity: unknown key; did you mean 'velocities'\?"),
    ],
)
def test_unknown_key_names_nearest_valid_key_in_dict(paper_b, key, match):
    d = copy.deepcopy(paper_b)
    parts = key.replace("]", "").replace("[", ".").split(".")
    node = d
    for p in parts[:-1]:
        node = node[int(p)] if p.isdigit() else node.setdefault(p, {})
    node[parts[-1]] = 1.0
    with pytest.raises(ScenarioError, match=match):
        scenario_from_dict(d)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (
            {"protocol.gama": 1.0},
            r"^paper-b \(built-in\): protocol\.gama: unknown key; did you mean 'gamma'\?",
        ),
        ({"time.rtoll": 1e-9}, r"time\.rtoll: unknown key; did you mean 'rtol'\?"),
        (
            {"obstacles[5].radius": 1.0},
            r"obstacles\[5\]\.radius: index 5 is out of range: 'obstacles' has 3 entries",
        ),
        (
            {"protocol.a": -2.0},
            r"^paper-b \(built-in\): " + pin("protocol.a", r"\(-2(\.0)?\) must be non-negative"),
        ),
        (
            {"obstacles[0].detection_radius": 2.0},
            pin("obstacles[0].detection_radius", r"\(2(\.0)?\) must exceed radius \(2\.5\)"),
        ),
        (
            {"agents.positions": [[26.0, 15.0], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]]},
            r"agents\.positions\[0\]: agent 0 starts inside obstacles\[0\]",
        ),
        (
            {"events.collision_distance": 1.0},
            r"agents\.positions: agents 0 and 2 start 0\.922 apart, within "
            r"events\.collision_distance \(1\)",
        ),
        ({"time..rtol": 1.0}, r"time\.\.rtol: malformed key"),
    ],
)
def test_load_scenario_override_errors(overrides, match):
    with pytest.raises(ScenarioError, match=match):
        load_scenario("paper-b", overrides=overrides)


def test_scenario_missing_required_keys(paper_b):
    with pytest.raises(ScenarioError, match=r"^time: missing required key"):
        scenario_from_dict(without(paper_b, ["time"]))
    with pytest.raises(ScenarioError, match=r"time\.t_final: missing required key"):
        scenario_from_dict(without(paper_b, ["time", "t_final"]))
    with pytest.raises(ScenarioError, match=r"obstacles\[1\]\.radius: missing required key"):
        scenario_from_dict(without(paper_b, ["obstacles", 1, "radius"]))
    with pytest.raises(ScenarioError, match=r"formation: give exactly one of distances"):
        scenario_from_dict(without(paper_b, ["formation", "distances"]))


def test_load_scenario_file_errors(tmp_path):
    with pytest.raises(ScenarioError, match=r"no built-in scenario named 'paper-z'"):
        load_scenario("paper-z")
    with pytest.raises(ScenarioError, match=r"missing\.toml: no such file"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[time\nt_final = 1\n")
    with pytest.raises(ScenarioError, match=r"^bad\.toml: not valid TOML"):
        load_scenario(bad)
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    with pytest.raises(ScenarioError, match=r"^empty\.toml: the file is empty"):
        load_scenario(empty)
    typo = tmp_path / "typo.toml"
    typo.write_text(builtin_text("paper-b").replace("gamma = 4.0", "gama = 4.0"))
    with pytest.raises(
        ScenarioError,
        match=r"^typo\.toml: protocol\.gama: unknown key; "
        r"did you mean 'gamma'\?",
    ):
        load_scenario(typo)


def test_scenario_from_dict_raises_scenario_error_as_documented(paper_b):
    with pytest.raises(ScenarioError, match=r"protocol\.a"):
        scenario_from_dict(with_value(paper_b, ["protocol", "a"], -1.0))


# -- TOML round trip ----------------------------------------------------------


def _assert_same_result(a: fs.Result, b: fs.Result) -> None:
    assert a.status == b.status and a.message == b.message
    for name in ("t", "x", "v", "u", "lyapunov"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metrics == b.metrics


def test_scenario_toml_round_trip(tmp_path):
    sc = load_scenario(
        "paper-b",
        overrides={
            "time.t_final": 4.0,
            "obstacles[0].center": [11.8, -1.2],
            "obstacles[0].radius": 1.0,
            "obstacles[0].detection_radius": 3.0,
        },
    )
    path = tmp_path / "round.toml"
    path.write_text(sc.to_toml())
    back = load_scenario(path)
    assert back.to_dict() == sc.to_dict()
    assert back.name == sc.name and back.description == sc.description
    _assert_same_result(fs.simulate(sc), fs.simulate(back))


def test_scenario_toml_round_trip_generated_start_and_reference(tmp_path):
    data = {
        "name": "generated",
        "time": {"t_final": 2.0, "dt": 0.05, "method": "rk4"},
        "agents": {
            "count": 5,
            "seed": 7,
            "positions": {"box": [[-3, -3], [3, 3]]},
            "velocities": {"box": [[-0.2, -0.2], [0.2, 0.2]]},
        },
        "graph": {"kind": "star", "weight": 2.0},
        "formation": {"shape": "polygon", "side": 2.0, "pairs": "graph"},
        "protocol": {"a": 1.0, "beta": 5.0, "gamma": 2.0, "kernel": "log-inverse"},
        "reference": {"velocity": [1.0, 0.5], "gain": 0.5, "agents": [0]},
        "metrics": {"formation_tolerance": 0.1, "velocity_tolerance": 0.2},
    }
    sc = scenario_from_dict(data)
    assert sc.n == 5 and sc.pairs == "graph" and sc.reference.agents == (0,)
    again = scenario_from_dict(data)
    assert np.array_equal(sc.positions, again.positions)  # seeded generator
    path = tmp_path / "gen.toml"
    path.write_text(sc.to_toml())
    back = load_scenario(path)
    assert np.array_equal(back.positions, sc.positions)
    assert back.formation == sc.formation and back.graph == sc.graph
    _assert_same_result(fs.simulate(sc), fs.simulate(back))


# -- friendlier inputs (issue 12) -------------------------------------------------------


def test_one_velocity_row_is_every_agents_velocity(paper_b, tmp_path):
    text = builtin_text("paper-b").replace(
        "velocities = [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]]",
        "velocities = [1.0, 0.0]",
    )
    path = tmp_path / "one-row.toml"
    path.write_text(text, encoding="utf-8")
    assert np.array_equal(load_scenario(path).velocities, np.tile([1.0, 0.0], (4, 1)))
    with pytest.raises(ScenarioError, match=r"agents\.velocities: one row for every agent needs 2"):
        scenario_from_dict(with_value(paper_b, ["agents", "velocities"], [1.0, 0.0, 0.0]))
    with pytest.raises(
        ScenarioError,
        match=r"^agents\.positions: expected a list of equal-length rows, one row per",
    ):
        scenario_from_dict(with_value(paper_b, ["agents", "positions"], [1.0, 0.0]))


@pytest.mark.parametrize(
    "formation, n, dim",
    [
        ({"distances": square_h().tolist()}, 4, 2),
        ({"template": [[0, 0], [2, 0], [1, 2]]}, 3, 2),
        ({"shape": "octahedron", "side": 2.0}, 6, 3),
        ({"shape": "cube"}, 8, 3),
    ],
    ids=["distances", "template", "octahedron", "cube"],
)
def test_agents_count_is_inferred_where_the_formation_fixes_it(formation, n, dim):
    d = {
        "name": "inferred",
        "time": {"t_final": 1.0, "dt": 0.1},
        "agents": {"positions": {"box": [[0.0] * dim, [9.0] * dim]}},
        "graph": {"kind": "ring"},
        "formation": formation,
    }
    sc = scenario_from_dict(d)
    assert (sc.n, sc.dim) == (n, dim)
    d["formation"] = {"shape": "polygon"}
    with pytest.raises(ScenarioError, match=r"agents\.count: missing required key.*unless the"):
        scenario_from_dict(d)
