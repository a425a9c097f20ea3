"""Large swarms through the front door: generators, sparse storage, the sparse backend.

The 100,000-agent built-in is loaded (not run: too slow for unit tests); its claims are
checked on a 2,000-agent copy of the same generators (``SCALED``), which is stored and run
the same way (above ``SPARSE_MIN_AGENTS``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import formsim as fs
from formsim.errors import FormsimError, ScenarioError
from formsim.model.sparse import SparseFormation, SparseGraph
from formsim.scenario import builtin_text
from formsim.scenario.budget import STORED_FLOATS_MAX, stored_every
from formsim.scenario.generators import SPARSE_MIN_AGENTS

#: swarm-100k scaled to 2,000 agents: the same generators, the obstacle region and count
#: scaled with the area the swarm covers (45 x 45 grid points of 2 m).
SCALED = {
    "agents.count": 2000,
    "obstacles[0].count": 20,
    "obstacles[0].region": [[-44.0, -44.0], [44.0, 44.0]],
}


def small_text(count=2000, extra=""):
    return f"""
name = "gen"
[time]
t_final = 0.05
dt = 0.005
method = "rk4"
[agents]
count = {count}
seed = 1
positions = {{ around = "formation", noise = 0.1 }}
[graph]
knn = 6
[formation]
template = {{ grid = 2.0, jitter = 0.1, seed = 2 }}
pairs = "graph"
{extra}
"""


def load_text(tmp_path, text, overrides=None):
    path = tmp_path / "gen.toml"
    path.write_text(text)
    return fs.load_scenario(path, overrides)


@pytest.fixture(scope="module")
def scaled_run():
    return fs.simulate(fs.load_scenario("swarm-100k", SCALED))


# -- loading 100,000 agents -----------------------------------------------------------


def test_swarm_100k_loads_without_a_dense_matrix():
    tracemalloc.start()
    try:
        sc = fs.load_scenario("swarm-100k")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    n = 100_000
    assert sc.sparse and (sc.n, sc.dim) == (n, 2)
    assert isinstance(sc.graph, SparseGraph) and isinstance(sc.formation, SparseFormation)
    assert not hasattr(sc.graph, "adjacency") and not hasattr(sc.formation, "distances")
    assert sc.graph.indptr.shape == (n + 1,)
    assert sc.graph.indices.shape == sc.formation.edge_distances.shape == (sc.graph.nnz,)
    assert 6 * n <= sc.graph.nnz <= 12 * n and sc.graph.symmetric
    assert len(sc.obstacles) == 1000
    # One n x n float64 matrix alone would be 80 GB; the whole load stays under 200 MB.
    assert peak < 200 * 2**20, peak


def test_swarm_100k_round_trips_through_its_generators(tmp_path):
    sc = fs.load_scenario("swarm-100k", SCALED)
    text = sc.to_toml()
    assert len(text) < 4000  # generators, not 2,000 rows
    back = load_text(tmp_path, text)
    assert back.to_dict() == sc.to_dict()
    assert np.array_equal(back.positions, sc.positions)
    assert np.array_equal(back.graph.indices, sc.graph.indices)
    assert [o.center.tolist() for o in back.obstacles] == [o.center.tolist() for o in sc.obstacles]


def test_swarm_100k_description_names_its_measured_outcome():
    desc = fs.load_scenario("swarm-100k", SCALED).description
    assert "Outcome, measured:" in desc and "2,000-agent copy" in desc


# -- the scaled copy: what the description claims ---------------------------------------


def test_scaled_copy_runs_on_the_sparse_backend(scaled_run):
    r = scaled_run
    assert r.stats["backend"] == "sparse" and r.status == "ok"
    assert 3 * r.x.size // r.x.shape[0] * r.t.size <= STORED_FLOATS_MAX + 3 * r.x[0].size
    assert r.u.shape == r.x.shape and r.lyapunov.shape == r.t.shape


def test_scaled_copy_meets_its_claims(scaled_run):
    # The claims of swarm-100k's description, on the 2,000-agent copy of its generators.
    r, sc = scaled_run, scaled_run.scenario
    m = r.metrics
    ef = [sc.formation.edge_error(x, sc.graph) for x in r.x]
    ev = np.linalg.norm(r.v - r.v.mean(axis=1, keepdims=True), axis=-1).max(axis=1)
    assert ef[-1] < ef[0]  # the formation error over the edges falls
    assert ev[-1] < ev[0] / 3  # velocities agree: the disagreement falls by more than 3x
    assert m["claims"]["C3"]["holds"] and min(m["min_obstacle_clearance"]) > 0.4  # no contact
    assert m["claims"]["C5"]["holds"]  # V never increases between stored samples
    assert m["min_agent_distance"] > 1.0  # agents on the 2 m grid stay apart


def test_sparse_metrics_agree_with_brute_force(scaled_run):
    r, sc = scaled_run, scaled_run.scenario
    from scipy.spatial.distance import pdist

    brute = min(pdist(x).min() for x in r.x[:: max(1, r.t.size // 5)])
    assert r.metrics["min_agent_distance"] <= brute + 1e-12
    centers = np.array([o.center for o in sc.obstacles])
    radius = np.array([o.radius for o in sc.obstacles])
    d = np.linalg.norm(r.x[:, :, None, :] - centers, axis=-1).min(axis=(0, 1)) - radius
    assert np.allclose(r.metrics["min_obstacle_clearance"], d, rtol=0, atol=1e-12)


def test_sparse_lyapunov_matches_the_dense_protocol():
    # Below the threshold the same generators give a dense scenario: V must agree.
    from formsim.backends.sparse_run import sparse_lyapunov
    from formsim.dynamics import ClosedLoop

    over = {**SCALED, "agents.count": 400, "obstacles[0].count": 5}
    over["obstacles[0].region"] = [[-20.0, -20.0], [20.0, 20.0]]
    dense = fs.load_scenario("swarm-100k", over)
    assert not dense.sparse
    over["agents.count"] = SPARSE_MIN_AGENTS + 1
    x = dense.positions[None]
    v = dense.velocities[None]
    want = ClosedLoop(dense).protocol.lyapunov(x, v)
    # The sparse V of the same state, graph and template (built as a sparse scenario would be).
    from formsim.scenario.model import _sparse_parts

    graph, form = _sparse_parts({"knn": 6}, dense.formation.points)
    fake = type("S", (), {})()
    fake.graph, fake.formation, fake.protocol = graph, form, dense.protocol
    fake.obstacles, fake.dim = dense.obstacles, dense.dim
    assert sparse_lyapunov(fake, x, v) == pytest.approx(want, rel=1e-10)


# -- below the threshold: dense, as before --------------------------------------------------


def test_small_generated_scenarios_are_dense(tmp_path):
    sc = load_text(tmp_path, small_text(count=50))
    assert not sc.sparse and isinstance(sc.graph, fs.Graph)
    a = sc.graph.adjacency
    assert a.shape == (50, 50) and np.array_equal(a, a.T) and (a.sum(axis=1) >= 6).all()
    assert sc.formation.distances.shape == (50, 50)


def test_sparse_scenario_refuses_other_backends(tmp_path):
    sc = load_text(tmp_path, small_text())
    with pytest.raises(FormsimError, match=r"^backend \('numba'\) this scenario is stored"):
        fs.simulate(sc, backend="numba")
    with pytest.raises(FormsimError, match=r"^backend: the sparse engine runs only"):
        fs.simulate(fs.load_scenario("paper-a"), backend="sparse")


# -- generator errors: one line, naming the key ----------------------------------------------


BAD = [
    (
        {"graph.knn": 2000},
        r"^gen\.toml: graph\.knn \(2000\) must be at most the agent count minus one",
    ),
    ({"graph.knn": 0}, r"^gen\.toml: graph\.knn"),
    ({"formation.template.grid": -1.0}, r"^gen\.toml: formation\.template\.grid"),
    (
        {"formation.template.jitter": 1.0},
        r"^gen\.toml: formation\.template\.jitter \(1\) must be below",
    ),
    ({"agents.positions": {"grid": 0.0}}, r"^gen\.toml: agents\.positions\.grid"),
    (
        {"agents.positions": {"grid": 1.0, "box": [[0, 0], [1, 1]]}},
        r"^gen\.toml: agents\.positions\.box",
    ),
    ({"graph.symmetric": "yes"}, r"^gen\.toml: graph\.symmetric: expected true or false"),
    ({"time.method": "dopri5"}, r"^gen\.toml: time\.method \('dopri5'\) a scenario that is stored"),
]
OBST = "[[obstacles]]\ncount = {count}\nradius = {radius}\ndetection_radius = 1.0\n{region}"
REGION = "region = [[-44.0, -44.0], [44.0, 44.0]]\nclearance = 0.5\n"
ONLY = r"^gen\.toml: obstacles\[0\]\.count: only 0 of 3 obstacles fit"
BAD_OBSTACLES = [
    # on a 2 m grid every point is within 1.5 m of an agent: nothing is 3 m clear
    (OBST.format(count=3, radius=0.3, region=REGION.replace("0.5", "3.0")), ONLY),
    (
        OBST.format(count=5, radius="[0.3, 0.2]", region=REGION),
        r"^gen\.toml: obstacles\[0\]\.radius",
    ),
    (
        OBST.format(count=5, radius=1.5, region=REGION),
        r"^gen\.toml: obstacles\[0\]\.detection_radius",
    ),
    (OBST.format(count=5, radius=0.3, region=""), r"^gen\.toml: obstacles\[0\]\.region: missing"),
    (OBST.format(count=0, radius=0.3, region=REGION), r"^gen\.toml: obstacles\[0\]\.count"),
]


@pytest.mark.parametrize("overrides, match", BAD)
def test_generator_errors_name_the_key(tmp_path, overrides, match):
    with pytest.raises(ScenarioError, match=match) as info:
        load_text(tmp_path, small_text(), overrides)
    assert "\n" not in str(info.value) and "nan" not in str(info.value).lower()


@pytest.mark.parametrize("extra, match", BAD_OBSTACLES)
def test_obstacle_generator_errors_name_the_key(tmp_path, extra, match):
    with pytest.raises(ScenarioError, match=match) as info:
        load_text(tmp_path, small_text(extra=extra))
    assert "\n" not in str(info.value)


def test_obstacles_are_kept_clear_of_the_agents(tmp_path):
    sc = load_text(tmp_path, small_text(extra=OBST.format(count=50, radius=0.3, region=REGION)))
    for ob in sc.obstacles:
        assert np.linalg.norm(sc.positions - ob.center, axis=1).min() > ob.radius + 0.5


def test_stored_every_bounds_the_stored_floats():
    for n, steps in ((100_000, 400), (2000, 10_000), (10, 5)):
        k = stored_every(n, 2, steps)
        stored = steps // k + 2
        assert 3 * n * 2 * stored <= STORED_FLOATS_MAX or stored <= 3


# -- the command line ---------------------------------------------------------------------


def formsim(*args):
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize("command", ["validate", "run"])
def test_cli_bad_generator_exits_2_with_one_line(tmp_path, command):
    path = tmp_path / "bad.toml"
    path.write_text(small_text().replace("knn = 6", "knn = 5000"))
    res = formsim(command, str(path), *(["--out", str(tmp_path / "o")] if command == "run" else []))
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "graph.knn" in lines[0] and "Traceback" not in res.stderr


def test_cli_run_writes_bounded_outputs(tmp_path):
    path = tmp_path / "gen.toml"
    path.write_text(builtin_text("swarm-100k"))
    out = tmp_path / "out"
    sets = [f"--set={k}={json.dumps(v)}" for k, v in SCALED.items()]
    res = formsim("run", str(path), "--out", str(out), *sets, "--set=time.t_final=0.05")
    assert res.returncode == 0, res.stderr
    assert "(sparse)" in res.stdout and "the least over 20 obstacles" in res.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"]["backend"] == "sparse" and summary["n_agents"] == 2000
    # the final state of every agent is in the npz, summary.json points there
    assert summary["final"] == {"file": "trajectory.npz", "x": "x_final", "v": "v_final"}
    assert (out / "summary.json").stat().st_size < 20_000
    with np.load(out / "trajectory.npz") as z:
        assert z["x_final"].shape == z["v_final"].shape == (2000, 2)
        assert np.array_equal(z["x_final"], z["x"][-1])
        assert np.array_equal(z["v_final"], z["v"][-1])
        terms = z["u_formation"] + z["u_velocity"] + z["u_obstacle"]
        assert np.allclose(terms, z["u"], rtol=0, atol=1e-10 * max(1.0, np.abs(z["u"]).max()))
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert len(rows) - 1 == 200 * 11  # the seeded 200-agent sample at the 11 samples
    assert {p.name for p in out.iterdir()} >= {"paths.png", "errors.png", "trajectory.npz"}
    # the replay of 2,000 agents: every one at each of the 11 samples, under 20 MB
    assert (out / "replay.html").stat().st_size < 20_000_000


# -- the series of a sparse run: compiled pass, numpy twin, dense protocol ------------------


def _close(got, want):
    """1e-10 relative to the largest magnitude of ``want`` (the terms reach 1e5 m/s² near
    an obstacle, where one ulp is 1e-11)."""
    want = np.asarray(want)
    scale = max(1.0, float(np.abs(want).max())) if want.size else 1.0
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * scale)


def test_sparse_series_compiled_matches_numpy_twin(scaled_run):
    from formsim.backends.sparse_run import sparse_lyapunov, swarm_of
    from formsim.backends.sparse_series import sample_compiled, sample_numpy

    r, sc = scaled_run, scaled_run.scenario
    swarm = swarm_of(sc)
    got, want = sample_compiled(swarm, r.x, r.v), sample_numpy(swarm, r.x, r.v)
    for a, b in zip(got, want, strict=True):
        _close(a, b)
    _close(got[2][:, 0], sparse_lyapunov(sc, r.x, r.v))
    # u is the engine's own dv/dt, bit for bit
    st, out = swarm.stepper(), np.empty(swarm.state_size)
    st.rhs(swarm.pack(r.x[-1], r.v[-1]), out)
    assert np.array_equal(out[swarm.n * swarm.dim :].reshape(r.x[-1].shape), got[1][-1])


def test_sparse_series_terms_match_the_dense_protocol():
    # Below the threshold the same generators give a dense scenario: its protocol's terms,
    # V and dV/dt are the numpy reference of the compiled sparse pass on the same graph.
    from formsim.backends.sparse import SparseSwarm
    from formsim.backends.sparse_series import TERMS, sample_compiled
    from formsim.dynamics import ClosedLoop
    from formsim.metrics import series_numpy

    over = {**SCALED, "agents.count": 300, "obstacles[0].count": 8}
    over["obstacles[0].region"] = [[-17.0, -17.0], [17.0, 17.0]]
    over["time.t_final"] = 0.1
    dense = fs.load_scenario("swarm-100k", over)
    assert not dense.sparse
    r = fs.simulate(dense, backend="numpy")
    assert r.status == "ok" and r.metrics["claims"]["C4"]["tested"]  # obstacles are met
    terms, u, scal = sample_compiled(SparseSwarm.from_scenario(dense), r.x, r.v)
    ref = series_numpy(dense, ClosedLoop(dense).protocol, r.t, r.x, r.v, filtered=False)
    for k, name in enumerate(TERMS):
        _close(terms[k], ref.u_terms[name])
    _close(u, ref.u)
    _close(scal[:, 0], ref.lyapunov)
    _close(scal[:, 1], ref.lyapunov_rate)
    _close(scal[:, 3], ref.velocity_disagreement)
    _close(scal[:, 4], ref.control_norm2)
    _close(scal[:, 5], ref.max_control)
    assert np.array_equal(scal[:, 6] != 0, ref.inside_zone)


def test_sparse_result_holds_the_terms(scaled_run):
    r, sc = scaled_run, scaled_run.scenario
    assert set(r.u_terms) == {"formation", "velocity", "obstacle"}
    _close(sum(r.u_terms.values()), r.u)
    from scipy.spatial.distance import pdist

    from formsim.backends.sparse_run import nearest_distances

    dmin, clear = nearest_distances(sc, r.x[-1:])
    assert dmin[0] == pdist(r.x[-1]).min()
    centers = np.array([o.center for o in sc.obstacles])
    radius = np.array([o.radius for o in sc.obstacles])
    want = np.linalg.norm(r.x[-1][:, None] - centers, axis=-1).min(axis=0) - radius
    _close(clear[0], want)
    assert "over the graph's edges" in r.metrics["claims"]["C1"]["note"]


@pytest.mark.parametrize("side", [1e-300, 1e300])
def test_a_sparse_shape_side_out_of_range_is_refused_by_key(tmp_path, side):
    """As for a dense formation: points a side apart must stay distinct and finite."""
    text = small_text().replace(
        "template = { grid = 2.0, jitter = 0.1, seed = 2 }", f'shape = "grid"\nside = {side}'
    )
    with pytest.raises(ScenarioError, match=r"^gen\.toml: formation\.side \(1e[-+]300\) must lie"):
        load_text(tmp_path, text)
