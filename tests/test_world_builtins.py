"""The changing world's built-in scenarios do what their descriptions say (issue 15)."""

from __future__ import annotations

import dataclasses

import networkx as nx
import numpy as np
import pytest

import formsim
from formsim.model.graph import Graph
from formsim.model.world import World


def _with(sc, **protocol):
    return dataclasses.replace(sc, protocol=dataclasses.replace(sc.protocol, **protocol))


def test_moving_crossing_paper_collides_and_cbf_avoids():
    sc = formsim.load_scenario("moving-crossing")
    assert sc.obstacles[0].moving
    paper = formsim.simulate(sc)
    assert paper.status == "collision" and paper.event.kind == "obstacle"
    assert paper.stats["backend"] == "numba"
    cbf = formsim.simulate(_with(sc, name="paper+cbf"))
    assert cbf.status == "ok"
    assert min(cbf.metrics["min_obstacle_clearance"]) > 0.5
    assert "paper+cbf" in sc.description and "collision" not in cbf.message


def _components(r):
    return nx.number_connected_components(nx.from_numpy_array(r.world_log.at(r.t[-1])))


def test_proximity_flock_holds_at_its_range_and_splits_when_short():
    sc = formsim.load_scenario("proximity-flock")
    held = formsim.simulate(sc)
    assert held.status == "ok" and held.stats["backend"] == "numba"
    assert held.world_log.events.shape[0] == 0 and _components(held) == 1
    assert held.metrics["velocity_disagreement"] < sc.velocity_tolerance
    short = dataclasses.replace(
        sc, world=World(proximity=dataclasses.replace(sc.world.proximity, range=3.0))
    )
    split = formsim.simulate(short)
    assert _components(split) == 2
    spread = np.linalg.norm(split.x[-1][:, None] - split.x[-1][None], axis=-1).max()
    assert spread > 50.0


def test_switching_union_reaches_consensus_that_no_single_graph_does():
    sc = formsim.load_scenario("switching-union")
    graphs = [sc.graph] + [s.graph for s in sc.world.switches[:1]]
    assert not any(g.has_spanning_tree for g in graphs)
    union = Graph(sum(np.array(g.adjacency) for g in graphs), warn=False)
    assert union.has_spanning_tree
    r = formsim.simulate(sc)
    assert r.metrics["velocity_disagreement"] < sc.velocity_tolerance
    assert r.metrics["formation_error"] < sc.formation_tolerance
    alone = formsim.simulate(dataclasses.replace(sc, world=World()))
    assert alone.metrics["velocity_disagreement"] > 0.1


@pytest.mark.parametrize("name", ["moving-crossing", "proximity-flock", "switching-union"])
def test_world_builtins_refuse_numpy_in_one_line(name):
    sc = formsim.load_scenario(name)
    with pytest.raises(formsim.FormsimError, match="compiled engine only"):
        formsim.simulate(sc, backend="numpy")


def test_run_writes_the_graph_changes(tmp_path):
    """`formsim run` on a switching schedule: graph.csv lists every switch, summary.json
    has the world block, world.png is written, and the run line names the graph."""
    import json
    import subprocess
    import sys

    out = tmp_path / "su"
    cmd = [sys.executable, "-m", "formsim", "run", "switching-union", "--out", str(out)]
    cmd += ["--set", "time.t_final=1.0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    rows = (out / "graph.csv").read_text().splitlines()
    assert rows[0] == "t,change,i,j,links"
    times = [float(r.split(",")[0]) for r in rows[1:]]
    assert times == pytest.approx([0.2, 0.4, 0.6, 0.8], abs=1e-12)
    assert all(r.split(",")[1] == "switch" for r in rows[1:])
    world = json.loads((out / "summary.json").read_text())["world"]
    assert world["changes"] == 4 and world["spanning_tree"]["fraction"] == 0.0
    assert (out / "world.png").stat().st_size > 10_000
    assert "graph" in proc.stdout and "4 changes" in proc.stdout
