"""Issue 12, the input side: each defect found by the fuzz run, from its reproducer.

Strict types, keys that were silently ignored, special files, the memory and work
budgets, starts inside a barrier's numerical range, and the API's argument checks.
Every refusal is one FormsimError naming the key; the CLI exits 2 with one line.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import formsim as fs
from formsim import FormsimError, ScenarioError
from formsim.errors import FormsimTypeError
from formsim.scenario import builtin_text, load_scenario, scenario_from_dict
from formsim.scenario.budget import memory_estimate, output_samples
from formsim.scenario.files import MAX_FILE_BYTES
from helpers import paper_dict

PAPER_B = builtin_text("paper-b")


def _file(tmp_path, old: str, new: str, name: str = "mutant.toml"):
    """paper-b's text with one exact substring replaced, written to ``tmp_path/name``."""
    assert old in PAPER_B
    path = tmp_path / name
    path.write_text(PAPER_B.replace(old, new, 1), encoding="utf-8")
    return path


def _cli(*args, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "formsim", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _one_line_exit_2(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


def _swarm(n: int, **extra) -> dict:
    """``n`` agents drawn in a box, a grid formation and a complete graph, 30 s at 0.01 s."""
    side = float(np.ceil(np.sqrt(n))) * 3.0
    d = {
        "name": f"swarm-{n}",
        "time": {"t_final": 30.0, "dt": 0.01},
        "agents": {"count": n, "positions": {"box": [[0.0, 0.0], [side, side]]}},
        "graph": {"kind": "complete"},
        "formation": {"shape": "grid", "side": 2.0},
    }
    for section, table in extra.items():
        d.setdefault(section, {}).update(table)
    return d


# -- strict types -------------------------------------------------------------


def test_a_boolean_in_the_adjacency_is_refused_by_key_and_index(tmp_path):
    path = _file(tmp_path, "adjacency = [[0, 0, 0, 1],", "adjacency = [[0, true, 0, 1],")
    with pytest.raises(
        ScenarioError, match=r"graph\.adjacency: entry \[0\]\[1\] is True; expected a number"
    ):
        load_scenario(path)


def test_a_string_in_the_velocities_is_refused_by_key_and_index(tmp_path):
    path = _file(tmp_path, "[-0.5, 0.3], [0.5, -0.3]", '["1.5", 0.3], [0.5, -0.3]')
    with pytest.raises(
        ScenarioError,
        match=r"agents\.velocities: entry \[1\]\[0\] is '1\.5'; expected a number "
        r"\(write numbers without quotes\)",
    ):
        load_scenario(path)


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("t_final = 30.0", "t_final = " + "9" * 400, r"time\.t_final: got an integer of 400"),
        ("radius = 2.5", "radius = " + "9" * 400, r"obstacles\[0\]\.radius: got an integer"),
        (
            "center = [26.0, 16.0]",
            "center = [26, " + "1" * 400 + "]",
            r"obstacles\[0\]\.center: entry \[1\] is an integer of 400 digits",
        ),
        ("[2.5, 1.7]", "[2.5, -" + "7" * 400 + "]", r"agents\.positions: entry \[0\]\[1\]"),
    ],
    ids=["scalar", "radius", "array", "negative-in-rows"],
)
def test_integers_beyond_the_float_range_are_refused_by_name(tmp_path, old, new, key):
    # Was: OverflowError, exit 3 ("internal error ... please report").
    with pytest.raises(ScenarioError, match=key + r".*beyond the float range"):
        load_scenario(_file(tmp_path, old, new))


def test_a_huge_integer_count_is_refused_by_the_memory_budget_before_allocating():
    d = _swarm(4)
    d["agents"]["count"] = 10**400
    with pytest.raises(ScenarioError, match=r"agents\.count: the run needs .*1\.00e\+400 agents"):
        scenario_from_dict(d)


@pytest.mark.parametrize("depth", [100, 600], ids=["parsed", "beyond-the-parser"])
def test_deeply_nested_arrays_are_refused_by_name(tmp_path, depth):
    # Was: RecursionError, exit 3. 600 levels break tomllib itself; 100 parse but are
    # refused before anything recurses through them.
    nested = "[" * depth + "1" + "]" * depth
    path = _file(
        tmp_path,
        "positions = [[2.5, 1.7], [1.3, 0.8], [1.9, 2.4], [0.6, 1.5]]",
        f"positions = {nested}",
    )
    with pytest.raises(ScenarioError, match=r"nested"):
        load_scenario(path)


def test_deep_data_from_python_is_refused_without_recursion():
    d = paper_dict()
    deep: list = [1.0]
    for _ in range(5000):
        deep = [deep]
    d["agents"]["positions"] = deep
    with pytest.raises(
        ScenarioError, match=r"^agents\.positions: is nested more than 6 levels deep"
    ):
        scenario_from_dict(d)


def test_protocol_kernel_3_is_refused_by_validate_as_by_run(tmp_path):
    # Was: validate said ok (the kernel was checked only when the protocol was built).
    path = _file(tmp_path, 'kernel = "log-inverse-square"', "kernel = 3")
    lines = [_one_line_exit_2(_cli(cmd, str(path))) for cmd in ("validate", "run")]
    assert lines[0] == lines[1]
    assert "protocol.kernel: expected a kernel name (log-inverse-square, log-inverse)" in lines[0]


@pytest.mark.parametrize("name", ["OdeSolver", "DenseOutput", "odeint", "Foo"])
def test_scipy_methods_that_formsim_cannot_run_are_refused_on_loading(name):
    # scipy:OdeSolver was accepted (a subclass of itself) and failed at run time: its
    # constructor takes no rtol.
    with pytest.raises(ScenarioError, match=rf"time\.method: scipy has no solver '{name}'"):
        load_scenario("paper-b", {"time.method": f"scipy:{name}"})


def test_a_position_generator_is_not_a_velocity_generator(tmp_path):
    # Was: { around = "formation" } gave velocities equal to positions (2.55 m/s...).
    path = _file(
        tmp_path,
        "velocities = [[0.5, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]]",
        'velocities = { around = "formation" }',
    )
    with pytest.raises(
        ScenarioError,
        match=r"agents\.velocities\.around: 'around' is a position generator; velocities "
        r"are drawn only from a box",
    ):
        load_scenario(path)
    sc = load_scenario("paper-b", {"agents.velocities": {"box": [[-1, -1], [1, 1]]}})
    assert (np.abs(sc.velocities) <= 1).all()


def test_distances_whose_squares_overflow_are_refused_before_the_mds_check(tmp_path):
    # Was: LinAlgError ("Eigenvalues did not converge") from eigh on a matrix of inf.
    h = [[0, 1e200, 1e200], [1e200, 0, 1e200], [1e200, 1e200, 0]]
    with pytest.raises(FormsimError, match=r"formation\.distances: entry \[0\]\[1\] \(1e\+200\)"):
        fs.Formation(h, 2)


def test_coordinates_whose_squares_overflow_are_refused():
    # Was: an obstacle at 1e200 ran and wrote clearances of Infinity.
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]\.center: entry \[0\] \(1e\+200\)"):
        load_scenario("paper-b", {"obstacles[0].center": [1e200, 16.0]})
    with pytest.raises(ScenarioError, match=r"agents\.velocities: entry \[0\]\[0\] \(1e\+200\)"):
        load_scenario("paper-b", {"agents.velocities": [1e200, 0.0]})


# -- keys silently ignored or misread ---------------------------------------------


@pytest.mark.parametrize(
    "graph, fix",
    [
        ({"adjacency": None, "weight": 2.0}, "in the matrix"),
        ({"edges": None, "weight": 2.0}, r"as \[from, to, weight\]"),
    ],
    ids=["adjacency", "edges"],
)
def test_graph_weight_beside_adjacency_or_edges_is_an_error(graph, fix):
    d = paper_dict()
    ring = d["graph"]["adjacency"]
    d["graph"] = {
        k: (ring if k == "adjacency" else [[3, 0], [0, 1], [1, 2], [2, 3]]) if v is None else v
        for k, v in graph.items()
    }
    with pytest.raises(
        ScenarioError, match=r"^graph\.weight: only applies with graph\.kind.*" + fix
    ):
        scenario_from_dict(d)


def test_agents_dim_that_disagrees_with_the_rows_is_an_error():
    with pytest.raises(
        ScenarioError,
        match=r"agents\.dim \(3\) disagrees with the 2 columns of agents\.positions",
    ):
        load_scenario("paper-b", {"agents.dim": 3})
    assert load_scenario("paper-b", {"agents.dim": 2}).dim == 2


def test_a_scenario_file_without_the_toml_suffix_is_read(tmp_path, monkeypatch):
    (tmp_path / "mine").write_text(PAPER_B, encoding="utf-8")
    assert load_scenario(tmp_path / "mine").name == "paper-b"
    monkeypatch.chdir(tmp_path)
    assert load_scenario("mine").name == "paper-b"  # a bare name that is a file
    with pytest.raises(ScenarioError, match=r"no built-in scenario named 'yours' and no such file"):
        load_scenario("yours")


def test_a_utf8_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + PAPER_B.encode("utf-8"))
    assert load_scenario(path).name == "paper-b"


def test_setting_a_key_inside_a_number_says_it_is_a_number():
    with pytest.raises(
        ScenarioError,
        match=r"time\.dt\.x: 'time\.dt' is a number, not a table, so it has no key 'x'",
    ):
        load_scenario("paper-b", {"time.dt.x": 1})
    proc = _cli("validate", "paper-b", "--set", "time.dt.x=1")
    assert "'time.dt' is a number, not a table" in _one_line_exit_2(proc)


def test_setting_inside_a_generator_table_and_odd_digits():
    d = paper_dict("swarm-24")
    assert isinstance(d["agents"]["positions"], dict)
    sc = load_scenario("swarm-24", {"agents.seed": 3})
    with pytest.raises(ScenarioError, match=r"obstacles\.²: unknown key"):
        load_scenario("paper-b", {"obstacles.²": 1})  # '²'.isdigit() is True
    assert sc.n == 24


# -- special files -------------------------------------------------------------


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_is_refused_without_blocking(tmp_path):
    # Was: validate and run waited for a writer forever.
    fifo = tmp_path / "scenario.toml"
    os.mkfifo(fifo)
    for cmd in ("validate", "run"):
        line = _one_line_exit_2(_cli(cmd, str(fifo), timeout=60))
        assert "is a FIFO (named pipe), not a regular file" in line


@pytest.mark.skipif(not os.path.exists("/dev/zero"), reason="needs /dev/zero")
def test_a_symlink_to_dev_zero_is_refused_without_reading(tmp_path):
    # Was: read until memory ran out.
    link = tmp_path / "zero.toml"
    link.symlink_to("/dev/zero")
    with pytest.raises(ScenarioError, match=r"zero\.toml: is a character device, not a regular"):
        load_scenario(link)
    assert "is a character device" in _one_line_exit_2(_cli("validate", str(link), timeout=60))


def test_a_directory_and_an_oversized_file_are_refused(tmp_path):
    with pytest.raises(ScenarioError, match=r"is a directory"):
        load_scenario(tmp_path)
    big = tmp_path / "big.toml"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(ScenarioError, match=r"big\.toml: is 16\.0 MiB, over the 16 MiB limit"):
        load_scenario(big)


# -- memory and work budgets ------------------------------------------------------


def test_a_tiny_dt_is_refused_in_validate_with_the_estimate():
    # Was: dt = 1e-7 passed validate, then the run failed allocating 5.4 GiB.
    with pytest.raises(
        ScenarioError,
        match=r"time\.dt: the run needs about 25\d GiB \(4 agents in 2-D, 300000001 output "
        r"samples: .*\), over the memory budget of 8 GiB \(FORMSIM_MEMORY_BUDGET\); use a "
        r"larger time\.dt",
    ):
        load_scenario("paper-b", {"time.dt": 1e-7})
    line = _one_line_exit_2(_cli("validate", "paper-b", "--set", "time.dt=1e-7"))
    assert "over the memory budget of 8 GiB" in line


def test_5000_agents_with_a_complete_graph_are_refused_before_allocating(monkeypatch):
    # Was: 9 s of simulation, then the metrics failed to allocate (21, 5000, 5000, 2).
    # The packaging and the metrics now go over blocks of samples, so the pair arrays
    # count once per block (one sample at n = 5000): the estimate is about 2.4 GiB, and a
    # budget below it refuses the scenario before any n x n array exists.
    d = _swarm(5000, time={"t_final": 20.0, "dt": 1.0})
    parts = memory_estimate(5000, 2, 21, 0, "dopri5")
    assert parts["pairwise"] == 8.0 * 7 * 5000**2  # one sample per block
    monkeypatch.setenv("FORMSIM_MEMORY_BUDGET", "2GiB")
    tracemalloc.start()
    try:
        with pytest.raises(ScenarioError, match=r"^agents\.count: the run needs about 2\.4\d GiB"):
            scenario_from_dict(d)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20  # refused before any n x n array


def test_the_memory_budget_is_read_from_the_environment(monkeypatch):
    monkeypatch.setenv("FORMSIM_MEMORY_BUDGET", "1MiB")
    with pytest.raises(ScenarioError, match=r"over the memory budget of 1 MiB"):
        load_scenario("paper-b")
    sc = load_scenario("paper-b", {"time.dt": 1.0})
    with pytest.raises(FormsimError, match=r"^time\.dt: the run needs"):
        sc.with_time(dt=0.001)
    with pytest.raises(FormsimError, match=r"^time\.dt: the run needs"):
        fs.simulate(sc, dt=0.001)
    monkeypatch.setenv("FORMSIM_MEMORY_BUDGET", "lots")
    with pytest.raises(ScenarioError, match=r"FORMSIM_MEMORY_BUDGET \(environment variable\)"):
        load_scenario("paper-b")


def test_a_batch_block_over_the_budget_is_refused(monkeypatch):
    sc = load_scenario("paper-a")
    x0 = np.broadcast_to(sc.positions, (64, 4, 2))
    v0 = np.broadcast_to(sc.velocities, (64, 4, 2))
    monkeypatch.setenv("FORMSIM_MEMORY_BUDGET", "8MiB")
    with pytest.raises(FormsimError, match=r"^block: the run needs .*batch block.*smaller block"):
        fs.simulate_batch(sc, x0, v0, block=64)


def test_the_memory_estimate_bounds_the_measured_peak():
    """The estimate's coefficients are measured: it must stay an upper bound of the peak
    that simulate() allocates, and not a wild one."""
    n, samples = 100, 51
    pts = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0)), -1).reshape(-1, 2) * 2.0
    sc = scenario_from_dict(
        {
            "name": "peak",
            "time": {"t_final": 0.01 * (samples - 1), "dt": 0.01, "method": "rk4"},
            "agents": {"positions": (pts + 0.1).tolist()},
            "graph": {"kind": "ring"},
            "formation": {"template": pts.tolist()},
            "obstacles": [{"center": [-5.0, -5.0], "radius": 1.0, "detection_radius": 2.0}],
        }
    )
    assert output_samples(sc.time.t_final, sc.time.dt) == samples
    estimate = sum(memory_estimate(n, 2, samples, 1, "rk4").values())
    fs.simulate(sc, backend="numpy", t_final=0.02)  # warm: imports and caches
    tracemalloc.start()
    try:
        fs.simulate(sc, backend="numpy")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert 0.5 * estimate < peak <= 1.2 * estimate, (peak, estimate)


def test_numpy_path_hangs_are_refused_up_front():
    # 2,000 agents under the CBF filter, 1,000 with scipy:Radau, 3,000 under Olfati-Saber,
    # each with a scipy method (every protocol and filter is compiled for rk4 and dopri5):
    # each would run for many minutes on the numpy path. Since the pair arrays go over
    # blocks of samples, the work budget (not the memory budget) refuses them.
    scenario_from_dict(_swarm(2000, actuator={"u_max": 5.0}))  # compiled: accepted
    cases = [
        _swarm(2000, protocol={"name": "paper+cbf"}, time={"method": "scipy:RK45"}),
        _swarm(1000, time={"method": "scipy:Radau"}),
        _swarm(3000, protocol={"name": "olfati-saber"}, time={"method": "scipy:RK45"}),
    ]
    for data in cases:
        n = data["agents"]["count"]
        with pytest.raises(ScenarioError) as info:
            scenario_from_dict(data)
        assert str(info.value).startswith(f"agents.count: {n} agents on the numpy path")


def test_numpy_path_hangs_are_refused_by_the_work_budget_when_memory_allows(monkeypatch):
    monkeypatch.setenv("FORMSIM_MEMORY_BUDGET", "10TiB")
    with pytest.raises(
        ScenarioError,
        match=r"^agents\.count: 1000 agents on the numpy path \(the compiled backend does not "
        r"support method 'scipy:Radau'.*over the work budget of 2e\+08 \(FORMSIM_WORK_BUDGET\)",
    ):
        scenario_from_dict(_swarm(1000, time={"method": "scipy:Radau"}))
    with pytest.raises(ScenarioError, match=r"^agents\.count: 3000 agents on the numpy path"):
        scenario_from_dict(
            _swarm(3000, protocol={"name": "olfati-saber"}, time={"method": "scipy:RK45"})
        )
    # The paper's and the rivals' laws are compiled: validation lets them through; asking
    # for numpy is refused.
    for name in ("paper", "olfati-saber"):
        sc = scenario_from_dict(_swarm(2000, protocol={"name": name}))
        with pytest.raises(FormsimError, match=r"^agents\.count: 2000 agents on the numpy path"):
            fs.simulate(sc, backend="numpy")


# -- starts inside a barrier's numerical range --------------------------------------


@pytest.mark.parametrize("eps", [1e-9, 1e-15])
@pytest.mark.parametrize("name", ["paper-b", "octahedron-3d"])
def test_a_start_at_the_surface_of_an_obstacle_is_refused_at_t0(name, eps):
    # Was: the adaptive integrator ground through ever smaller steps.
    sc = load_scenario(name)
    ob = sc.obstacles[0]
    x = np.array(sc.positions)
    i = int(np.argmin(np.linalg.norm(x - ob.center, axis=1)))
    u = (x[i] - ob.center) / np.linalg.norm(x[i] - ob.center)
    x[i] = ob.center + u * ob.radius * (1 + eps)
    with pytest.raises(
        ScenarioError,
        match=rf"^agents\.positions\[{i}\]: agent {i} starts .* m from the surface of "
        r"obstacles\[0\], inside its barrier's numerical range: \|\|∇U\|\| of eq\. \(14\) is",
    ):
        sc.with_state(x, sc.velocities)
    data = sc.to_dict()
    data["agents"]["positions"] = x.tolist()
    with pytest.raises(ScenarioError, match=rf"agent {i} starts"):
        scenario_from_dict(data)


def test_a_start_well_outside_the_barrier_range_is_accepted():
    sc = load_scenario("paper-b")
    ob = sc.obstacles[0]
    x = np.array(sc.positions)
    x[0] = ob.center + np.array([ob.radius * 1.01, 0.0])  # ||∇U|| about 1e7 m/s²
    assert sc.with_state(x, sc.velocities).positions[0, 0] == x[0, 0]


def test_agents_so_close_that_the_formation_potential_overflows_are_refused():
    d = paper_dict()
    d["agents"]["positions"][:2] = [[2.5, 0.0], [2.5, 1e-100]]
    with pytest.raises(
        ScenarioError,
        match=r"^agents\.positions: agents 0 and 1 start 1e-100 m apart \(h = 4 m\), where the "
        r"formation potential of eq\. \(9\) or its gradient overflows",
    ):
        scenario_from_dict(d)
    d["agents"]["positions"][1] = [2.5, 0.0]
    with pytest.raises(ScenarioError, match=r"agents 0 and 1 start at the same point"):
        scenario_from_dict(d)


# -- the API: one FormsimError for every bad argument ----------------------------------


def _calls():
    sc = load_scenario("paper-a", {"time.t_final": 0.2})
    x1, v1 = sc.positions[None], sc.velocities[None]
    return {
        "load_scenario(overrides=list)": lambda: load_scenario("paper-b", overrides=["a=1"]),
        "load_scenario(overrides int key)": lambda: load_scenario("paper-b", {1: 2}),
        "load_scenario(3)": lambda: load_scenario(3),
        "load_scenario(None)": lambda: load_scenario(None),
        "load_scenario(bytes)": lambda: load_scenario(b"paper-b"),
        "scenario_from_dict(list)": lambda: scenario_from_dict([1]),
        "simulate(str)": lambda: fs.simulate("paper-b"),
        "simulate(progress=3)": lambda: fs.simulate(sc, progress=3),
        "simulate(backend=list)": lambda: fs.simulate(sc, backend=["numba"]),
        "simulate(dt='0.1')": lambda: fs.simulate(sc, dt="0.1"),
        "simulate(bogus=1)": lambda: fs.simulate(sc, bogus=1),
        "simulate_batch(None)": lambda: fs.simulate_batch(None, x1, v1),
        "simulate_batch(block='x')": lambda: fs.simulate_batch(sc, x1, v1, block="x"),
        "simulate_batch(block=0)": lambda: fs.simulate_batch(sc, x1, v1, block=0),
        "simulate_batch(empty)": lambda: fs.simulate_batch(sc, x1[:0], v1[:0]),
        "simulate_batch(store=list)": lambda: fs.simulate_batch(sc, x1, v1, store=[]),
        "simulate_batch(x0=str)": lambda: fs.simulate_batch(sc, "x", v1),
        "with_time(bogus=1)": lambda: sc.with_time(bogus=1),
        "with_time(dt=True)": lambda: sc.with_time(dt=True),
        "with_state(bools)": lambda: sc.with_state(np.ones((4, 2), bool), sc.velocities),
        "replace(bogus=1)": lambda: sc.replace(bogus=1),
        "replace_protocol(3)": lambda: sc.replace_protocol(3),
        "replace_protocol(cbf=3)": lambda: sc.replace_protocol("paper+cbf", cbf=3),
        "replace_protocol(nope={})": lambda: sc.replace_protocol("paper", nope={}),
        "Scenario(...)": lambda: fs.Scenario(
            name="x", time=2, positions=3, velocities=4, graph=5, formation=6
        ),
        "Graph('abc')": lambda: fs.Graph("abc"),
        "Graph(None)": lambda: fs.Graph(None),
        "Graph(bools)": lambda: fs.Graph(np.eye(2, dtype=bool)),
        "Graph.from_edges('3', ...)": lambda: fs.Graph.from_edges("3", [(0, 1)]),
        "Graph.from_edges(3, 5)": lambda: fs.Graph.from_edges(3, 5),
        "Graph.from_edges(weight 'x')": lambda: fs.Graph.from_edges(3, [(0, 1, "x")]),
        "Graph.from_networkx(5)": lambda: fs.Graph.from_networkx(5),
        "Graph.kind(weight='x')": lambda: fs.Graph.kind("ring", 3, weight="x"),
        "Graph.kind(list)": lambda: fs.Graph.kind(["ring"], 3),
        "Formation(dim='2')": lambda: fs.Formation([[0, 1], [1, 0]], "2"),
        "Formation(rel_tol='x')": lambda: fs.Formation([[0, 1], [1, 0]], 2, rel_tol="x"),
        "Formation.shape(dim='2')": lambda: fs.Formation.shape("line", 3, dim="2"),
        "Formation.shape(side=None)": lambda: fs.Formation.shape("line", 3, side=None),
        "Formation.from_points('ab')": lambda: fs.Formation.from_points("ab"),
        "Obstacle('ab', ...)": lambda: fs.Obstacle("ab", 1, 2),
        "Obstacle(radius=None)": lambda: fs.Obstacle([0, 0], None, 2),
        "UserKernel(1, 2)": lambda: fs.UserKernel(1, 2),
    }


@pytest.mark.parametrize("call", list(_calls()))
def test_every_bad_argument_raises_one_formsim_error(call):
    with pytest.raises(FormsimError) as info:
        _calls()[call]()
    assert "\n" not in str(info.value)


def test_wrong_types_are_also_type_errors():
    sc = load_scenario("paper-a", {"time.t_final": 0.2})
    with pytest.raises(TypeError, match=r"^progress: expected a callable"):
        fs.simulate(sc, progress=3)
    with pytest.raises(FormsimTypeError, match=r"^scenario: expected a formsim\.Scenario"):
        fs.simulate({"name": "x"})


def test_nesting_too_deep_for_the_toml_parser_names_the_key(tmp_path):
    # Was: RecursionError (exit 3); then a message that named no key.
    text = builtin_text("paper-b")
    deep = "[" * 1000 + "1.0" + "]" * 1000
    text = text.replace("center = [26.0, 16.0]", f"center = {deep}", 1)
    assert deep in text
    path = tmp_path / "deep.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"obstacles\[0\]\.center: arrays or tables are nested"):
        load_scenario(path)


def test_a_vanishing_formation_side_is_blamed_on_the_side():
    # Was: "formation.shape: points 0 and 1 coincide" for formation.side = 1e-300.
    with pytest.raises(
        ScenarioError, match=r"^octahedron-3d \(built-in\): formation\.side \(1e-300\)"
    ):
        load_scenario("octahedron-3d", {"formation.side": 1e-300})
