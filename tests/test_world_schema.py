"""A changing world's scenario keys (docs/equations.md §11.5-11.7): ``[[graph.switch]]``,
the periodic and Markov schedules, the proximity graph, moving obstacles; and the numpy
twins of the moving obstacle (the paper's obstacle term, Olfati-Saber's β-agents, the CBF
filter). Reading and the readable laws only: no run here (the compiled engine's tests
are its own)."""

from __future__ import annotations

import re
import tomllib
import warnings

import numpy as np
import pytest

from formsim.errors import FormsimWarning, ScenarioError
from formsim.model.obstacles import Obstacle, ObstacleField
from formsim.model.potentials import obstacle_potential_ds
from formsim.model.world import Proximity, centers_at, velocities_at, world_active
from formsim.protocols.base import Protocol
from formsim.protocols.build import build_protocol
from formsim.protocols.filters import CBFFilter
from formsim.protocols.paper import ObstacleAvoidanceTerm
from formsim.scenario import load_scenario, scenario_from_dict
from formsim.scenario.generators import MAX_SWITCHES, markov_switches
from formsim.studies.sweep.plan import plan_sweep
from helpers import paper_dict

RING = [[0, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]


def paper(graph=None, obstacles=None, **time) -> dict:
    """paper-b (4 agents, t_final = 30 s) with another ``[graph]`` or ``[[obstacles]]``."""
    d = paper_dict("paper-b")
    if graph is not None:
        d["graph"] = graph
    if obstacles is not None:
        d["obstacles"] = obstacles
    d["time"].update(time)
    return d


def load(data):
    """The scenario of ``data``, failing on any warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return scenario_from_dict(data)


def refused(data, field: str, rest: str) -> ScenarioError:
    """``data`` is refused in one line that names ``field`` and matches ``rest``."""
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    err, text = info.value, str(info.value)
    assert "\n" not in text
    assert err.field == field, text
    assert re.match(re.escape(field) + r"(: | \()", text), text
    assert re.search(rest, text), text
    return err


def round_trip(sc):
    back = scenario_from_dict(tomllib.loads(sc.to_toml()))
    assert back.to_dict() == sc.to_dict()
    return back


def same_switches(a, b) -> bool:
    sa, sb = a.world.switches, b.world.switches
    return len(sa) == len(sb) and all(
        x.t == y.t and np.array_equal(x.graph.adjacency, y.graph.adjacency)
        for x, y in zip(sa, sb, strict=True)
    )


# -- [[graph.switch]] ------------------------------------------------------------------


def test_switch_entries_with_each_graph_key():
    sc = load(
        paper(
            {
                "adjacency": RING,
                "switch": [
                    {"t": 1.0, "kind": "complete", "weight": 2.0},
                    {"t": 2.5, "edges": [[0, 1], [1, 2], [2, 3], [3, 0]]},
                    {"t": 4.0, "adjacency": RING},
                    {"t": 99.0, "kind": "star"},  # past t_final = 30 s: allowed, never reached
                ],
            }
        )
    )
    sw = sc.world.switches
    assert [s.t for s in sw] == [1.0, 2.5, 4.0, 99.0]
    assert np.array_equal(sc.graph.adjacency, RING)
    assert np.array_equal(sw[0].graph.adjacency, 2.0 * (1 - np.eye(4)))
    want = np.zeros((4, 4))
    want[[1, 2, 3, 0], [0, 1, 2, 3]] = 1.0
    assert np.array_equal(sw[1].graph.adjacency, want)
    assert np.array_equal(sw[2].graph.adjacency, RING)
    assert sc.world.schedule is None and sc.world.proximity is None
    assert sc.world.graph_at(sc.graph, 0.99) is sc.graph
    assert sc.world.graph_at(sc.graph, 1.0) is sw[0].graph
    assert world_active(sc)
    back = round_trip(sc)
    assert same_switches(back, sc)
    assert "switch" in sc.to_dict()["graph"]


def test_no_graph_of_a_schedule_warns_alone_only_a_union_without_spanning_tree():
    # Each graph lacks a spanning tree, their union has one: no warning at all.
    half = {"edges": [[0, 1], [2, 3]]}
    other = {"edges": [[1, 2]]}
    sc = load(paper({**half, "switch": [{"t": 1.0, **other}]}))
    assert not sc.graph.has_spanning_tree and not sc.world.switches[0].graph.has_spanning_tree
    # The union has none either: one warning, in one line, for the union.
    with pytest.warns(FormsimWarning) as record:
        scenario_from_dict(paper({**half, "switch": [{"t": 1.0, "edges": [[0, 1]]}]}))
    assert len(record) == 1
    text = str(record[0].message)
    assert "\n" not in text and "union" in text


@pytest.mark.parametrize(
    "switch, field, rest",
    [
        ([{"kind": "ring"}], "graph.switch[0].t", "missing required key"),
        ([{"t": 0.0, "kind": "ring"}], "graph.switch[0].t", "must be positive"),
        ([{"t": -1.0, "kind": "ring"}], "graph.switch[0].t", "must be positive"),
        ([{"t": float("inf"), "kind": "ring"}], "graph.switch[0].t", "must be finite"),
        ([{"t": float("nan"), "kind": "ring"}], "graph.switch[0].t", "must be finite"),
        (
            [{"t": 2.0, "kind": "ring"}, {"t": 2.0, "kind": "star"}],
            "graph.switch[1].t",
            "strictly increase",
        ),
        (
            [{"t": 2.0, "kind": "ring"}, {"t": 1.0, "kind": "star"}],
            "graph.switch[1].t",
            "strictly increase",
        ),
        ([{"t": 1.0}], "graph.switch[0]", "give exactly one of adjacency, edges or kind"),
        (
            [{"t": 1.0, "kind": "ring", "adjacency": RING}],
            "graph.switch[0]",
            r"exactly one .*\(got adjacency, kind\)",
        ),
        ([{"t": 1.0, "kidn": "ring"}], "graph.switch[0].kidn", "did you mean 'kind'"),
        ([{"t": 1.0, "knn": 2}], "graph.switch[0].knn", "unknown key"),
        ([{"t": 1.0, "kind": "rnig"}], "graph.switch[0].kind", "did you mean 'ring'"),
        ([{"t": 1.0, "kind": "proximity"}], "graph.switch[0].kind", "cannot be scheduled"),
        ([{"t": 1.0, "edges": [[0, 1]], "weight": 2}], "graph.switch[0].weight", "only applies"),
        ([{"t": 1.0, "adjacency": [[0, 1], [1, 0]]}], "graph.switch[0].adjacency", "4 x 4"),
        ([{"t": 1.0, "edges": [[0, 9]]}], "graph.switch[0].edges[0]", "out of range"),
        ([{"t": "1", "kind": "ring"}], "graph.switch[0].t", "expected a number"),
    ],
)
def test_switch_entries_refused_by_key(switch, field, rest):
    refused(paper({"adjacency": RING, "switch": switch}), field, rest)


def test_switch_must_be_an_array_of_tables():
    refused(paper({"adjacency": RING, "switch": {"t": 1.0}}), "graph.switch", "array of tables")


def test_switch_overrides_by_dotted_key(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        load(paper({"adjacency": RING, "switch": [{"t": 1.0, "kind": "star"}]})).to_toml()
    )
    sc = load_scenario(path, {"graph.switch[0].t": 3.0})
    assert sc.world.switches[0].t == 3.0


# -- schedule = "periodic" -----------------------------------------------------------


def test_periodic_schedule_expands_to_t_final():
    graphs = [{"kind": "ring"}, {"kind": "star"}, {"edges": [[0, 1], [1, 2], [2, 3]]}]
    sc = load(paper({"schedule": "periodic", "period": 4.0, "graphs": graphs}, t_final=30.0))
    ring, star = (scenario_from_dict(paper({"kind": k})).graph for k in ("ring", "star"))
    sw = sc.world.switches
    # graph k mod 3 on [4k, 4(k + 1)), up to t = 30: switches at 4, 8, ..., 28.
    assert [s.t for s in sw] == [4.0 * k for k in range(1, 8)]
    assert np.array_equal(sc.graph.adjacency, ring.adjacency)
    for k, s in enumerate(sw, start=1):
        assert s.graph is sc.world.schedule.graphs[k % 3]
    assert np.array_equal(sw[0].graph.adjacency, star.adjacency)
    # Written back as the generator, not the expansion; read back to the same switches.
    gd = sc.to_dict()["graph"]
    assert gd["schedule"] == "periodic" and gd["period"] == 4.0 and len(gd["graphs"]) == 3
    assert "switch" not in gd
    assert same_switches(round_trip(sc), sc)
    # A switch time equal to t_final is never reached, so not made.
    sc = load(paper({"schedule": "periodic", "period": 3.0, "graphs": graphs}, t_final=30.0))
    assert sc.world.switches[-1].t == 27.0
    # with_time expands it again up to the new horizon.
    assert [s.t for s in sc.with_time(t_final=10.0).world.switches] == [3.0, 6.0, 9.0]


def test_periodic_with_one_graph_never_switches():
    sc = load(paper({"schedule": "periodic", "period": 1.0, "graphs": [{"kind": "ring"}]}))
    assert sc.world.switches == () and not world_active(sc)


@pytest.mark.parametrize(
    "graph, field, rest",
    [
        ({"schedule": "periodic", "graphs": [{"kind": "ring"}]}, "graph.period", "missing"),
        (
            {"schedule": "periodic", "period": 0.0, "graphs": [{"kind": "ring"}]},
            "graph.period",
            "positive",
        ),
        ({"schedule": "periodic", "period": 1.0}, "graph.graphs", "missing"),
        ({"schedule": "periodic", "period": 1.0, "graphs": []}, "graph.graphs", "at least one"),
        (
            {"schedule": "periodic", "period": 1.0, "graphs": [{"kind": "ring"}], "kind": "star"},
            "graph.kind",
            "does not apply with graph.schedule = 'periodic'",
        ),
        (
            {"schedule": "periodic", "period": 1.0, "graphs": [{"kind": "ring"}], "weight": 2},
            "graph.weight",
            "does not apply",
        ),
        (
            {"schedule": "periodic", "period": 1.0, "graphs": [{"kind": "ring"}, {}]},
            "graph.graphs[1]",
            "give exactly one",
        ),
        (
            {"schedule": "periodic", "period": 1.0, "graphs": [{"knd": "ring"}]},
            "graph.graphs[0].knd",
            "did you mean 'kind'",
        ),
        ({"kind": "ring", "period": 1.0}, "graph.period", "only applies with graph.schedule"),
        ({"kind": "ring", "graphs": [{"kind": "ring"}]}, "graph.graphs", "only applies"),
        ({"kind": "ring", "schedule": "weekly"}, "graph.schedule", "choose one of periodic"),
        (
            {"kind": "ring", "schedule": "markov", "rate_fail": 1, "rate_recover": 1, "switch": []},
            "graph.switch",
            "not both",
        ),
    ],
)
def test_periodic_refused_by_key(graph, field, rest):
    refused(paper(graph), field, rest)


def test_periodic_refuses_more_switches_than_the_limit():
    graphs = [{"kind": "ring"}, {"kind": "star"}]
    period = 30.0 / (MAX_SWITCHES + 2)
    refused(
        paper({"schedule": "periodic", "period": period, "graphs": graphs}),
        "graph.period",
        f"over the limit of {MAX_SWITCHES}",
    )


# -- schedule = "markov" -------------------------------------------------------------


def markov(seed=3, rate_fail=0.5, rate_recover=2.0, **graph):
    base = graph or {"kind": "complete"}
    return paper(
        {
            **base,
            "schedule": "markov",
            "rate_fail": rate_fail,
            "rate_recover": rate_recover,
            "seed": seed,
        }
    )


def test_markov_is_reproducible_for_a_seed_and_round_trips():
    a, b = load(markov(seed=3)), load(markov(seed=3))
    assert len(a.world.switches) > 50 and same_switches(a, b)
    assert not same_switches(a, load(markov(seed=4)))
    gd = a.to_dict()["graph"]
    assert gd["schedule"] == "markov" and gd["seed"] == 3 and "switch" not in gd
    assert same_switches(round_trip(a), a)
    times = np.array([s.t for s in a.world.switches])
    assert (np.diff(times) > 0).all() and times[0] > 0 and times[-1] < 30.0
    # Every switch flips exactly one edge of the base graph (on at t = 0).
    prev = a.graph.adjacency
    for s in a.world.switches:
        changed = np.argwhere(s.graph.adjacency != prev)
        assert changed.shape == (1, 2)
        i, j = changed[0]
        assert a.graph.adjacency[i, j] == 1.0
        prev = s.graph.adjacency


def flips_of(sc, i, j):
    """The times at which edge ``j -> i`` flips in ``sc``'s schedule."""
    out, prev = [], sc.graph.adjacency[i, j]
    for s in sc.world.switches:
        if s.graph.adjacency[i, j] != prev:
            out.append(s.t)
            prev = s.graph.adjacency[i, j]
    return out


def test_markov_edges_are_independent_and_drawn_from_their_own_stream():
    full = load(markov(seed=7))
    ring = load(markov(seed=7, edges=[[0, 1], [1, 2], [2, 3], [3, 0]]))
    # Edge 0 -> 1 (a_10) flips at the same times whatever the other edges are.
    assert flips_of(full, 1, 0) == flips_of(ring, 1, 0)
    # Its first flip (off) is the first exponential draw of SeedSequence(7, (0, 1)), over
    # rate_fail; the second (back on) the next draw over rate_recover.
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(0, 1)))
    e = rng.standard_exponential(16)
    got = flips_of(full, 1, 0)
    assert got[0] == pytest.approx(e[0] / 0.5, rel=1e-15)
    assert got[1] == pytest.approx(e[0] / 0.5 + e[1] / 2.0, rel=1e-15)
    # The per-edge streams differ.
    assert flips_of(full, 1, 0)[:3] != flips_of(full, 0, 1)[:3]


def test_markov_flip_counts_match_the_chain():
    # Long-run flip rate of a two-state chain: 2 rf rr / (rf + rr) per second; 12 edges
    # over 30 s at rf = 0.5, rr = 2: 288 on average, Poisson-like spread (about 17).
    counts = [len(load(markov(seed=s)).world.switches) for s in range(8)]
    assert 200 < np.mean(counts) < 360


def test_markov_refuses_too_many_switches_naming_the_rates():
    err = refused(markov(rate_fail=2000.0, rate_recover=2000.0), "graph.rate_fail", "rate_recover")
    assert f"more than {MAX_SWITCHES}" in str(err) and "2000/s" in str(err)


def test_markov_switches_bounds_the_memory_of_large_graphs():
    a = 1.0 - np.eye(600)
    with pytest.raises(ScenarioError, match="1 GiB"):
        markov_switches(a, 1.0, 1.0, 0, 30.0)


@pytest.mark.parametrize(
    "graph, field, rest",
    [
        ({"kind": "ring", "schedule": "markov", "rate_recover": 1.0}, "graph.rate_fail", "missing"),
        (
            {"kind": "ring", "schedule": "markov", "rate_fail": 0, "rate_recover": 1.0},
            "graph.rate_fail",
            "positive",
        ),
        (
            {"kind": "ring", "schedule": "markov", "rate_fail": 1.0, "rate_recover": -1},
            "graph.rate_recover",
            "positive",
        ),
        (
            {"kind": "ring", "schedule": "markov", "rate_fail": 1, "rate_recover": 1, "seed": -1},
            "graph.seed",
            ">= 0",
        ),
        (
            {"kind": "ring", "schedule": "markov", "rate_fail": 1, "rate_recover": 1, "seed": 1.5},
            "graph.seed",
            "integer",
        ),
        ({"schedule": "markov", "rate_fail": 1, "rate_recover": 1}, "graph", "exactly one"),
        ({"kind": "ring", "rate_fail": 1.0}, "graph.rate_fail", "'markov'"),
        ({"kind": "ring", "seed": 1}, "graph.seed", "'markov'"),
    ],
)
def test_markov_refused_by_key(graph, field, rest):
    refused(paper(graph), field, rest)


# -- kind = "proximity" --------------------------------------------------------------


def test_proximity_initial_graph_is_the_start_within_range():
    sc = load(paper({"kind": "proximity", "range": 1.6, "weight": 2.0, "hysteresis": 0.25}))
    assert sc.world.proximity == Proximity(1.6, 2.0, 0.25) and sc.world.switches == ()
    x = sc.positions
    dist = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    want = np.where((dist <= 1.6) & ~np.eye(4, dtype=bool), 2.0, 0.0)
    assert np.array_equal(sc.graph.adjacency, want)
    # paper-b's start: agents 0-2 (0.92 m), 1-3 (0.99), 0-1 (1.5), 2-3 (1.58) within 1.6 m.
    pairs = {(int(i), int(j)) for i, j in np.argwhere(want) if i < j}
    assert pairs == {(0, 1), (0, 2), (1, 3), (2, 3)}
    assert world_active(sc)
    gd = sc.to_dict()["graph"]
    assert gd == {"kind": "proximity", "range": 1.6, "weight": 2.0, "hysteresis": 0.25}
    round_trip(sc)
    # Defaults; no spanning tree at the start (range 1 m: two pairs) warns nothing.
    sc = load(paper({"kind": "proximity", "range": 1.0}))
    assert sc.world.proximity == Proximity(1.0, 1.0, 0.0)
    assert int((sc.graph.adjacency > 0).sum()) == 4
    # A new start gets its own initial graph.
    moved = sc.with_state(sc.positions * 0.5, sc.velocities)
    x = moved.positions
    dist = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    assert np.array_equal(moved.graph.adjacency, np.where((dist <= 1.0) & (dist > 0), 1.0, 0.0))


@pytest.mark.parametrize(
    "graph, field, rest",
    [
        ({"kind": "proximity"}, "graph.range", "missing required key"),
        ({"kind": "proximity", "range": 0}, "graph.range", "positive"),
        ({"kind": "proximity", "range": 1, "weight": 0}, "graph.weight", "positive"),
        ({"kind": "proximity", "range": 1, "hysteresis": -0.1}, "graph.hysteresis", "negative"),
        ({"kind": "ring", "range": 1.0}, "graph.range", "only applies with graph.kind"),
        ({"kind": "ring", "hysteresis": 1.0}, "graph.hysteresis", "'proximity'"),
        (
            {"kind": "proximity", "range": 1, "switch": [{"t": 1.0, "kind": "ring"}]},
            "graph.switch",
            "does not apply with graph.kind = 'proximity'",
        ),
        (
            {"kind": "proximity", "range": 1, "schedule": "markov"},
            "graph.schedule",
            "does not apply",
        ),
        ({"kind": "proximity", "range": 1, "adjacency": RING}, "graph.adjacency", "does not"),
        ({"kind": "proximity", "range": 1, "knn": 2}, "graph.knn", "does not apply"),
        ({"kind": "proximty", "range": 1}, "graph.kind", "did you mean 'proximity'"),
    ],
)
def test_proximity_refused_by_key(graph, field, rest):
    refused(paper(graph), field, rest)


def swarm_dict(**graph):
    """swarm-100k cut to 1,200 agents and 5 obstacles: still stored sparsely."""
    d = paper_dict("swarm-100k")
    d["agents"]["count"] = 1200
    d["obstacles"][0]["count"] = 5
    d["graph"].update(graph)
    return d


@pytest.mark.parametrize(
    "graph, field",
    [
        ({"kind": "proximity", "range": 1.0}, "graph.range"),
        ({"switch": [{"t": 1.0, "kind": "ring"}]}, "graph.switch"),
        ({"schedule": "markov", "rate_fail": 1.0, "rate_recover": 1.0}, "graph.schedule"),
    ],
)
def test_sparse_scenarios_refuse_a_changing_world(graph, field):
    refused(swarm_dict(**graph), field, "stored sparsely")


def test_sparse_scenarios_refuse_moving_obstacles():
    d = swarm_dict()
    d["obstacles"].append(
        {"center": [1e4, 1e4], "radius": 1.0, "detection_radius": 2.0, "velocity": [1.0, 0.0]}
    )
    k = len(d["obstacles"]) - 1
    refused(d, f"obstacles[{k}].velocity", "stored sparsely")


def test_proximity_range_through_set_and_the_sweep_grid(tmp_path):
    path = tmp_path / "prox.toml"
    path.write_text(load(paper({"kind": "proximity", "range": 1.0})).to_toml())
    sc = load_scenario(path, {"graph.range": 2.0})
    assert sc.world.proximity.range == 2.0
    assert int((sc.graph.adjacency > 0).sum()) == 12
    plan = plan_sweep(str(path), ["graph.range=1,1.6,2"])
    assert [s.world.proximity.range for s in plan.scenarios] == [1.0, 1.6, 2.0]
    assert [int((s.graph.adjacency > 0).sum()) for s in plan.scenarios] == [4, 8, 12]
    plan = plan_sweep(str(path), ["graph.hysteresis=0,0.5"], sets={"graph.range": 1.6})
    assert [(s.world.proximity.range, s.world.proximity.hysteresis) for s in plan.scenarios] == [
        (1.6, 0.0),
        (1.6, 0.5),
    ]
    # From a Scenario object too (its to_dict writes the proximity keys).
    plan = plan_sweep(load_scenario(path), ["graph.range=1.6"])
    assert plan.scenarios[0].world.proximity.range == 1.6


# -- moving obstacles ---------------------------------------------------------------


OB = {"center": [26.0, 16.0], "radius": 2.5, "detection_radius": 5.5}


def test_moving_obstacles_read_and_round_trip():
    obstacles = [
        {**OB, "velocity": [0.5, -0.25]},
        {
            "path": [[0.0, 40.0, 30.0], [10.0, 50.0, 30.0], [20.0, 50.0, 40.0]],
            "radius": 1.0,
            "detection_radius": 2.5,
        },
        {
            "center": [60.0, 25.0],
            "path": [[2.0, 60.0, 25.0], [5.0, 61.0, 25.0]],
            "radius": 2.0,
            "detection_radius": 4.0,
        },
        {**OB, "center": [10.0, 10.0], "velocity": [0.0, 0.0]},  # does not move
    ]
    sc = load(paper(obstacles=obstacles))
    o = sc.obstacles
    assert np.array_equal(o[0].velocity, [0.5, -0.25]) and o[0].moving
    assert np.array_equal(o[1].center, [40.0, 30.0]) and o[1].moving
    assert np.array_equal(o[2].center, [60.0, 25.0]) and o[2].path.shape == (2, 3)
    assert not o[3].moving and world_active(sc)
    back = round_trip(sc)
    assert back.obstacles == sc.obstacles
    # replace(obstacles=...) keeps the motion.
    assert sc.replace(obstacles=sc.obstacles[:2]).obstacles == sc.obstacles[:2]
    # Still obstacles only: no world to run.
    assert not world_active(load(paper(obstacles=[obstacles[3]])))


@pytest.mark.parametrize(
    "entry, field, rest",
    [
        (
            {**OB, "velocity": [1.0, 0.0], "path": [[0.0, 26.0, 16.0]]},
            "obstacles[0].path",
            "not both",
        ),
        (
            {**OB, "path": [[0.0, 26.0, 17.0], [1.0, 27.0, 17.0]]},
            "obstacles[0].center",
            "first way",
        ),
        ({**OB, "velocity": [1.0]}, "obstacles[0].velocity", "1 coordinates, the centre 2"),
        ({**OB, "velocity": [1.0, float("inf")]}, "obstacles[0].velocity", "finite"),
        ({**OB, "path": [[0.0, 26.0, 16.0], [0.0, 27.0, 16.0]]}, "obstacles[0].path", "increase"),
        ({**OB, "path": [[-1.0, 26.0, 16.0]]}, "obstacles[0].path", "t >= 0"),
        ({**OB, "path": [[0.0, 26.0]]}, "obstacles[0].path", "waypoints"),
        ({"radius": 2.5, "detection_radius": 5.5}, "obstacles[0].center", "missing required key"),
        ({**OB, "velcity": [1.0, 0.0]}, "obstacles[0].velcity", "did you mean 'velocity'"),
        (
            {
                "count": 2,
                "region": [[0, 0], [9, 9]],
                "radius": 0.1,
                "detection_radius": 0.2,
                "velocity": [1.0, 0.0],
            },
            "obstacles[0].velocity",
            "does not apply with count",
        ),
    ],
)
def test_moving_obstacles_refused_by_key(entry, field, rest):
    refused(paper(obstacles=[entry]), field, rest)


def test_path_without_center_and_a_bad_path():
    refused(
        paper(obstacles=[{"path": [[0.0, 1.0, 2.0, 3.0]], "radius": 1, "detection_radius": 2}]),
        "obstacles[0].center",
        "3 coordinates but agents live in 2-D",
    )
    refused(
        paper(obstacles=[{"path": [[0.0]], "radius": 1, "detection_radius": 2}]),
        "obstacles[0].path",
        "waypoints",
    )


# -- the numpy twins of a moving obstacle (§11.7) ------------------------------------------


def barrier_input(x, c, r, big_r, gamma):
    """Hand formula of eq. (15) for one obstacle at centre ``c``: ``-∇U`` per agent."""
    rel = x - c
    d2 = (rel * rel).sum(-1, keepdims=True)
    coef = 4 * gamma * (big_r**2 - r**2) * (big_r**2 - d2) / (d2 - r**2) ** 3
    return np.where(d2 <= big_r**2, coef * rel, 0.0)


MOVER = Obstacle([0.0, 0.0], 1.0, 3.0, velocity=[0.5, 0.25])
WALKER = Obstacle([4.0, 0.0], 0.5, 2.0, path=[[1.0, 4.0, 0.0], [3.0, 4.0, 2.0], [5.0, 6.0, 2.0]])


def test_centres_and_velocities_of_moving_obstacles():
    t = np.array([0.0, 0.5, 2.0, 4.0, 6.0])
    c = centers_at((MOVER, WALKER), t)
    assert c.shape == (5, 2, 2)
    assert np.allclose(c[:, 0], np.array([0.5, 0.25]) * t[:, None], rtol=0, atol=1e-15)
    assert np.allclose(c[:, 1], [[4, 0], [4, 0], [4, 1], [5, 2], [6, 2]], rtol=0, atol=1e-15)
    assert np.array_equal(velocities_at((MOVER, WALKER), 2.0), [[0.5, 0.25], [0.0, 1.0]])
    assert np.array_equal(velocities_at((MOVER, WALKER), 3.0), [[0.5, 0.25], [1.0, 0.0]])
    assert np.array_equal(velocities_at((MOVER, WALKER), 5.0), [[0.5, 0.25], [0.0, 0.0]])
    assert centers_at((MOVER,), 2.0).shape == (1, 2)


def test_paper_obstacle_term_follows_the_moving_centre():
    gamma = 4.0
    term = ObstacleAvoidanceTerm(gamma, ObstacleField((MOVER, WALKER), 2))
    x = np.array([[2.6, 1.9], [4.9, 2.2], [9.0, 9.0]])
    v = np.zeros_like(x)
    for t in (1.0, 2.0, 3.0):
        want = barrier_input(x, MOVER.center_at(t), 1.0, 3.0, gamma)
        want += barrier_input(x, WALKER.center_at(t), 0.5, 2.0, gamma)
        assert np.abs(want).max() > 0.1
        assert np.allclose(term(x, v, t), want, rtol=1e-10, atol=1e-12)
    # A batch of states, one time each, equals each state at its time.
    ts = np.array([1.0, 2.0, 3.0])
    xs = np.stack([x, x + 0.05, x - 0.05])
    batch = term(xs, np.zeros_like(xs), ts)
    for k in range(3):
        assert np.allclose(batch[k], term(xs[k], v, float(ts[k])), rtol=1e-14, atol=1e-14)
    # Its potential follows the centre too: U at t equals U of still obstacles there.
    still = ObstacleAvoidanceTerm(
        gamma,
        ObstacleField(
            (Obstacle(MOVER.center_at(2.0), 1.0, 3.0), Obstacle(WALKER.center_at(2.0), 0.5, 2.0)),
            2,
        ),
    )
    assert np.allclose(term.potential(x, 2.0), still.potential(x), rtol=1e-12)
    assert np.allclose(term.potential(xs, ts)[1], still.potential(xs[1]), rtol=1e-12)


def still_copy(d: dict, t: float) -> dict:
    """``d`` with each moving obstacle replaced by a still one at its centre at ``t``."""
    sc = scenario_from_dict(d)
    out = dict(d)
    out["obstacles"] = [
        {
            "center": o.center_at(t).tolist(),
            "radius": o.radius,
            "detection_radius": o.detection_radius,
        }
        for o in sc.obstacles
    ]
    return out


@pytest.mark.parametrize("name", ["paper", "linear-consensus", "olfati-saber"])
def test_each_protocol_sees_a_moving_obstacle_where_it_is(name):
    # Obstacle 0 moves from (26, 16) towards the start; at t = 38 s its centre is at
    # (7, 6.5), 3.7 to 5.3 m from the agents: within its detection radius (5.5 m).
    obstacles = [{**OB, "velocity": [-0.5, -0.25]}]
    d = paper(obstacles=obstacles)
    d["protocol"]["name"] = name
    sc = scenario_from_dict(d)
    x, v = sc.positions + 2.0, sc.velocities
    t = 38.0
    moving = build_protocol(sc)
    still = build_protocol(scenario_from_dict(still_copy(d, t)))
    u = moving.control(x, v, t)
    assert np.allclose(u, still.control(x, v, t), rtol=1e-12, atol=1e-12)
    # ... and it matters: far away at t = 0 the input is another.
    assert not np.allclose(u, moving.control(x, v, 0.0), rtol=1e-6)


def test_olfati_saber_beta_agents_of_a_batch_follow_each_time():
    d = paper(obstacles=[{**OB, "velocity": [-0.5, -0.25]}])
    d["protocol"]["name"] = "olfati-saber"
    sc = scenario_from_dict(d)
    proto = build_protocol(sc)
    ts = np.array([36.0, 38.0])
    xs = np.stack([sc.positions + 2.0, sc.positions + 2.5])
    vs = np.stack([sc.velocities, sc.velocities])
    batch = proto.control(xs, vs, ts)
    for k in range(2):
        assert np.allclose(batch[k], proto.control(xs[k], vs[k], float(ts[k])), rtol=1e-13)


def test_cbf_rows_of_a_moving_obstacle_against_the_hand_formula():
    # A nominal input that drives both agents hard at the obstacles, so the filter acts.
    f = CBFFilter(
        Constant(np.array([[-40.0, -40.0], [-40.0, -40.0]])),
        ObstacleField((MOVER, WALKER), 2),
        margin=0.1,
        k0=4.0,
        k1=3.0,
    )
    x = np.array([[2.6, 1.9], [4.9, 2.2]])
    v = np.array([[0.3, -0.2], [-0.1, 0.4]])
    t = 2.0  # WALKER on its second leg's start: velocity (0, 1); MOVER (0.5, 0.25)
    G, h = f.constraints(x, v, t)
    assert G.shape == (4, 4)
    row = 0
    for i in range(2):
        for o in (MOVER, WALKER):
            c, vc = o.center_at(t), o.velocity_at(t)
            rel, dv = x[i] - c, v[i] - vc
            hh = rel @ rel - (o.radius + 0.1) ** 2
            want = 2 * dv @ dv + 3.0 * 2 * rel @ dv + 4.0 * hh
            g = np.zeros(4)
            g[2 * i : 2 * i + 2] = -2 * rel
            assert np.allclose(G[row], g, rtol=0, atol=1e-14)
            assert h[row] == pytest.approx(want, rel=1e-12, abs=1e-12)
            row += 1
    h_obs, _ = f.barriers(x, t)
    want = [[_h(x[i], o, t) for o in (MOVER, WALKER)] for i in range(2)]
    assert np.allclose(h_obs, want, rtol=1e-12)
    # The filtered input meets every row (a feasible QP: no input bound), and had to act.
    u = f.control(x, v, t)
    assert (G @ u.ravel() <= h + 1e-9).all()
    assert not np.allclose(u, -40.0) and f.infeasible == 0


class Constant(Protocol):
    """A nominal law that returns one fixed input ``(n, d)``, whatever the state."""

    name = "constant"
    terms = ()

    def __init__(self, u):
        self.u = u

    def control(self, x, v, t=0.0):
        return np.broadcast_to(self.u, x.shape).copy()

    def lyapunov(self, x, v):
        return np.zeros(x.shape[:-2])


def _h(x, o, t):
    rel = x - o.center_at(t)
    return rel @ rel - (o.radius + 0.1) ** 2


# -- a still world is unchanged -------------------------------------------------------


def old_obstacle_term(x, field, gamma):
    """The obstacle term as written before moving obstacles (the fixed centres)."""
    diff = x[..., :, None, :] - field.centers
    q = np.einsum("...k,...k->...", diff, diff)
    coef = 2.0 * obstacle_potential_ds(q, field.radius, field.detection_radius, gamma)
    return -np.einsum("...im,...imk->...ik", coef, diff)


@pytest.mark.parametrize("name", ["paper", "linear-consensus", "olfati-saber", "paper+cbf"])
def test_a_still_scenario_gives_the_same_inputs_bit_for_bit(name):
    d = paper()
    d["protocol"]["name"] = name
    sc = scenario_from_dict(d)
    # Agents 3.7 to 5.3 m from the first obstacle, so that its term (and the filter) acts.
    x = sc.positions + np.array([21.0, 11.5])
    v = sc.velocities
    proto = build_protocol(sc)
    # Zero velocities and paths that stay put are still: the same inputs, at any t.
    d2 = paper(obstacles=[{**o, "velocity": [0.0, 0.0]} for o in d["obstacles"]])
    d2["obstacles"][1] = {**d["obstacles"][1], "path": [[0.0, 40.0, 30.0], [5.0, 40.0, 30.0]]}
    d2["protocol"]["name"] = name
    other = build_protocol(scenario_from_dict(d2))
    for t in (0.0, 7.5):
        assert np.array_equal(other.control(x, v, t), proto.control(x, v, t))
    if name == "paper":
        field = proto.obstacle.field
        assert np.array_equal(proto.obstacle(x, v, 3.0), old_obstacle_term(x, field, 4.0))
        assert np.abs(proto.obstacle(x, v)).max() > 0
    if name == "paper+cbf":
        G, h = proto.constraints(x, v, 5.0)
        rel = x[:, None, :] - proto.field.centers
        hh = (rel * rel).sum(-1) - (proto.field.radius + proto.margin) ** 2
        hdot = 2.0 * (rel * v[:, None, :]).sum(-1)
        vv = (v * v).sum(-1)
        want = [
            2.0 * vv[i] + proto.k1 * hdot[i, k] + proto.k0 * hh[i, k]
            for i in range(4)
            for k in range(3)
        ]
        assert np.array_equal(h, np.array(want))
        assert np.array_equal(G, proto.constraints(x, v)[0])
