"""Obstacles with a shape in the compiled engine (docs/equations.md §7 departure).

The compiled law against ClosedLoop's numpy twin, the exact minimum clearance against a
fine sampling, a collision with a wall located where the clearance is zero, and the
refusals (the CBF filter, Olfati-Saber, the numpy engine), each by key.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import formsim
from formsim.backends import dense
from formsim.model.obstacles import Obstacle
from formsim.model.shapes import Shape
from formsim.scenario import scenario_from_dict

WALL = """
name = "wall"
[time]
t_final = 20.0
dt = 0.01
[agents]
positions = [[4.0, 4.0], [0.0, 4.0], [0.0, 0.0], [4.0, 0.0]]
velocities = [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
[graph]
kind = "ring"
[formation]
distances = [[0.0, 4.0, 5.656854249492381, 4.0], [4.0, 0.0, 4.0, 5.656854249492381],
             [5.656854249492381, 4.0, 0.0, 4.0], [4.0, 5.656854249492381, 4.0, 0.0]]
[protocol]
a = 10.0
[reference]
velocity = [1.5, 0.0]
gain = 2.0
agents = "all"
[[obstacles]]
shape = "segment"
points = [[14.0, -3.0], [14.0, 3.0]]
radius = 0.25
detection_radius = 3.0
[[obstacles]]
shape = "box"
center = [25.0, 6.0]
size = [3.0, 2.0]
angle = 0.5
detection_radius = 2.0
"""


def _wall(**time):
    import tomllib

    data = tomllib.loads(WALL)
    data["time"].update(time)
    return scenario_from_dict(data)


@pytest.mark.parametrize("name", ["paper", "linear-consensus"])
def test_shape_law_matches_numpy_twin(name):
    from formsim.dynamics import ClosedLoop

    sc = _wall()
    sc = dataclasses.replace(sc, protocol=dataclasses.replace(sc.protocol, name=name))
    loop = ClosedLoop(sc)
    p = dense.params_from_scenario(sc)
    rng = np.random.default_rng(np.random.SeedSequence(161))
    near = 0
    for cx in (11.5, 12.5, 13.0, 22.0, 23.0):
        x = np.array([[cx, 0.0], [cx, 2.0], [cx - 1, -1.0], [cx + 0.4, 6.5]])
        x = x + rng.normal(scale=0.2, size=x.shape)
        v = rng.normal(scale=0.5, size=x.shape)
        y = loop.pack(x, v)
        want = loop(0.0, y)
        assert np.isfinite(want).all()
        got = dense.rhs(y, p)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
        near += int((np.min([ob.clearance(x) for ob in sc.obstacles], axis=0) < 2.0).any())
    assert near >= 3


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_exact_clearance_is_the_minimum_over_time(method):
    sc = _wall(method=method, dt=0.01)
    r = formsim.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    fine = formsim.simulate(_wall(method=method, dt=0.0005 if method == "dopri5" else 0.01))
    for k, ob in enumerate(sc.obstacles):
        sampled = ob.clearance(fine.x).min()
        exact = r.metrics["min_obstacle_clearance"][k]
        assert exact <= sampled + 1e-12
        assert exact == pytest.approx(sampled, abs=1e-5)


def test_collision_with_a_wall_is_located_on_its_surface():
    # saturated: the law cannot stop the group before the wall
    sc = _wall()
    sc = dataclasses.replace(
        sc,
        actuator=dataclasses.replace(sc.actuator, u_max=0.5),
        reference=dataclasses.replace(sc.reference, velocity=np.array([[3.0, 0.0]])),
    )
    r = formsim.simulate(sc)
    assert r.status == "collision" and r.event.kind == "obstacle"
    i, k = r.event.agents[0], r.event.obstacle
    assert k == 0
    clear = sc.obstacles[k].clearance(r.event.x[i][None])[0]
    assert abs(clear) < 1e-9
    assert r.metrics["min_obstacle_clearance"][0] == pytest.approx(0.0, abs=1e-9)


def test_shape_keys_round_trip_and_refusals():
    sc = _wall()
    assert sc.obstacles[0].shape.kind == "segment" and sc.obstacles[1].shape.kind == "box"
    again = scenario_from_dict(sc.to_dict())
    assert all(a == b for a, b in zip(again.obstacles, sc.obstacles, strict=True))
    import tomllib

    data = tomllib.loads(WALL)
    data["obstacles"][0].pop("shape")
    with pytest.raises(formsim.FormsimError, match=r"obstacles\[0\]\.points"):
        scenario_from_dict(data)
    data = tomllib.loads(WALL)
    data["protocol"]["name"] = "paper+cbf"
    with pytest.raises(formsim.FormsimError, match=r"protocol\.name"):
        scenario_from_dict(data)
    data["protocol"]["name"] = "olfati-saber"
    with pytest.raises(formsim.FormsimError, match=r"protocol\.name"):
        scenario_from_dict(data)
    with pytest.raises(formsim.FormsimError, match="compiled engine only"):
        formsim.simulate(sc, backend="numpy")


def test_shape_built_in_python_equals_the_table():
    sc = _wall()
    wall = Obstacle([0.0, 0.0], 0.25, 3.0, shape=Shape.segment([14.0, -3.0], [14.0, 3.0]))
    built = dataclasses.replace(sc, obstacles=(wall, sc.obstacles[1]))
    a = formsim.simulate(_wall(t_final=6.0))
    b = formsim.simulate(dataclasses.replace(built, time=a.scenario.time))
    assert np.array_equal(a.x, b.x)


def test_shapes_refused_where_the_engine_would_ignore_them():
    """A generator of obstacles draws balls, and the sparse engine knows only balls: a
    shape key there is refused by name, never silently dropped."""
    import tomllib

    data = tomllib.loads(WALL)
    gen = {"count": 3, "region": [[20.0, -5.0], [30.0, 5.0]], "radius": 0.5}
    data["obstacles"] = [{**gen, "detection_radius": 1.0, "shape": "box", "size": [1, 1]}]
    with pytest.raises(formsim.FormsimError, match=r"obstacles\[0\]\.shape"):
        scenario_from_dict(data)
    swarm = {
        "name": "s",
        "time": {"t_final": 1.0, "dt": 0.1, "method": "rk4"},
        "agents": {
            "count": 1001,
            "dim": 2,
            "seed": 1,
            "positions": {"box": [[-60, -60], [60, 60]]},
        },
        "graph": {"knn": 4},
        "formation": {"shape": "grid", "side": 3.0, "pairs": "graph"},
        "obstacles": [WALL_SEGMENT],
    }
    with pytest.raises(formsim.FormsimError, match=r"obstacles\[0\]\.shape"):
        scenario_from_dict(swarm)


WALL_SEGMENT = {
    "shape": "segment",
    "points": [[100.0, -3.0], [100.0, 3.0]],
    "radius": 0.25,
    "detection_radius": 3.0,
}
