"""Issue 12, the engine side: bounded work, no non-finite output, bounded memory, Ctrl-C.

Each test is built from a reproducer of the issue: an agent started 1e-9 of a radius off
an obstacle's surface, gains near overflow (``protocol.a = 1e160``, ``reference.gain =
1e300``), speeds near overflow, an obstacle at 1e200 m, 2,000 agents' pair arrays, and
SIGINT during a compiled run. The step-size collapse outcomes are pinned between the
numpy driver and the compiled loop as ``tests/test_backend_dense.py`` pins the others.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc

import numpy as np
import pytest

import formsim as fs
from formsim import checks, load_scenario
from formsim.backends import dense as C
from formsim.dynamics import ClosedLoop
from formsim.errors import FormsimError
from formsim.integrate import solve
from formsim.integrate.driver import STALL_WINDOW, output_grid
from formsim.integrate.outcomes import Outcome
from formsim.integrate.rk import step_floor
from formsim.outputs.files import write_run
from formsim.scenario import budget, scenario_from_dict
from formsim.scenario import model as scenario_model

metrics = importlib.import_module("formsim.metrics")
simulate_module = importlib.import_module("formsim.simulate")


@pytest.fixture
def lifted_limits(monkeypatch):
    """Validation's start limits lifted, so that the engine meets what validation now
    refuses (a start inside a barrier's numerical range, coordinates beyond 1e150): the
    engine must still end such runs cleanly, as it must a state reached during a run."""
    monkeypatch.setattr(scenario_model, "START_GRADIENT_LIMIT", np.inf)
    monkeypatch.setattr(checks, "COORDINATE_LIMIT", np.inf)


def _near_surface(name: str, agent: int, obstacle: int, eps: float, **overrides):
    """``name`` with ``agent`` at ``r (1 + eps)`` from the centre of ``obstacle``."""
    sc = load_scenario(name)
    x = np.array(sc.positions, dtype=float)
    ob = sc.obstacles[obstacle]
    x[agent] = np.asarray(ob.center) + np.eye(sc.dim)[0] * ob.radius * (1 + eps)
    return load_scenario(name, overrides={"agents.positions": x.tolist(), **overrides})


def _pair(sc, y0=None, max_steps=10_000_000):
    """(compiled, numpy) Solutions of ``sc`` and their ClosedLoops."""
    tc = sc.time
    t_eval = output_grid(tc.t_final, tc.dt)
    loop_c, loop_n = ClosedLoop(sc), ClosedLoop(sc)
    y0 = loop_n.pack(sc.positions, sc.velocities) if y0 is None else y0
    args = (tc.method, tc.rtol, tc.atol, tc.dt, max_steps)
    comp = C.solve_compiled(sc, t_eval, y0, *args, loop=loop_c)
    ref = solve(
        loop_n,
        t_eval,
        y0,
        tc.method,
        rtol=tc.rtol,
        atol=tc.atol,
        dt=tc.dt,
        events=loop_n.events(),
        max_steps=max_steps,
    )
    return comp, ref, loop_c, loop_n


def _assert_same(comp, ref, state_rtol=1e-10):
    assert (comp.status, comp.message) == (ref.status, ref.message)
    assert (comp.nfev, comp.nsteps, comp.nrejected) == (ref.nfev, ref.nsteps, ref.nrejected)
    np.testing.assert_array_equal(comp.t, ref.t)
    np.testing.assert_allclose(comp.y, ref.y, rtol=0, atol=1e-10)
    assert (comp.failure is None) == (ref.failure is None)
    if ref.failure is not None:
        assert comp.failure[0] == pytest.approx(ref.failure[0], rel=state_rtol, abs=1e-300)
        np.testing.assert_allclose(comp.failure[1], ref.failure[1], rtol=state_rtol, atol=1e-10)


def _assert_finite(r: fs.Result):
    for arr in (r.t, r.x, r.v, r.u, r.u_nominal, r.lyapunov, *r.u_terms.values()):
        assert np.isfinite(arr).all()


# -- deliverable 2: step-size collapse -------------------------------------------------


def test_step_floor_is_ten_spacings_of_the_end_time():
    assert step_floor(0.0, 30.0) == 10 * (np.nextafter(30.0, np.inf) - 30.0)
    assert step_floor(29.0, 30.0) == step_floor(1e-30, 30.0)  # not scipy's 10 spacing(t)
    assert step_floor(-64.0, 30.0) == 10 * (np.nextafter(64.0, np.inf) - 64.0)


@pytest.mark.parametrize(
    ("name", "agent", "obstacle"), [("paper-b", 1, 2), ("octahedron-3d", 0, 1)]
)
@pytest.mark.parametrize("eps", [1e-9, 1e-13])  # 1e-15 rounds onto the surface on this axis
def test_agent_at_the_surface_ends_at_once_as_diverged(name, agent, obstacle, eps, lifted_limits):
    # Before: dopri5 crept at steps of 1e-33 s near t = 0 (114,000 steps for paper-b,
    # agent ejected at 3e17 m/s; the numpy path took minutes). Now the first trial steps
    # fall below ten float spacings of t_final.
    sc = _near_surface(name, agent, obstacle, eps)
    for backend in ("numba", "numpy"):
        r = fs.simulate(sc, backend=backend)
        assert r.status == "diverged" and r.stats["nsteps"] + r.stats["nrejected"] < 100
        assert "step size fell below" in r.message
        assert f"agent {agent} has the largest input" in r.message
        assert f"from the surface of obstacles[{obstacle}]" in r.message and "at t=" in r.message
        assert r.event.kind == "nonfinite" and r.event.agents[0] == agent
        _assert_finite(r)


def test_collapse_is_the_same_in_both_engines(lifted_limits):
    comp, ref, loop_c, loop_n = _pair(_near_surface("paper-b", 1, 2, 1e-9))
    assert ref.status == Outcome.STEP_UNDERFLOW.status and "step size fell below" in ref.message
    _assert_same(comp, ref)
    assert loop_c.stiffest(*comp.failure) == loop_n.stiffest(*ref.failure)


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper-b", {"protocol.a": 1e160}),
        ("paper-b", {"protocol.a": 1e200}),
        ("octahedron-3d", {"reference.gain": 1e300}),
    ],
)
def test_gains_near_overflow_end_at_once_as_diverged(name, overrides):
    # Before: 1e7 steps of ~1e-81 s each (max_steps), then max_control = Infinity.
    sc = load_scenario(name, overrides=overrides)
    for backend in ("numba", "numpy", "scipy:RK45", "scipy:Radau"):
        if backend.startswith("scipy:"):
            r = fs.simulate(sc, backend="numpy", method=backend)
        else:
            r = fs.simulate(sc, backend=backend)
        assert r.status == "diverged" and r.stats["nsteps"] < 100, backend
        assert "agent 0 has the largest input" in r.message and "obstacles[0]" in r.message
        if backend != "scipy:Radau":
            assert "step size fell below" in r.message
        else:  # Radau's LU of the non-finite Jacobian gives up first, in scipy's words
            assert "scipy solver failed at t=0 s: ValueError" in r.message
        assert r.metrics["max_control"] is not None  # finite (~1e160), not Infinity
        _assert_finite(r)


def _stiff_pair(a: float):
    return scenario_from_dict(
        {
            "name": "stiff",
            "time": {"t_final": 30.0, "dt": 0.01, "method": "dopri5"},
            "agents": {"positions": [[0.0, 0.0], [3.0, 0.0]], "velocities": [[0, 0], [0, 0]]},
            "graph": {"adjacency": [[0, 1], [1, 0]]},
            "formation": {"distances": [[0, 1.0], [1.0, 0]]},
            "protocol": {"a": a},
        }
    )


def test_stall_is_the_same_in_both_engines():
    # a = 1e12: steps of ~3e-7 s, so 30 s would take 1e8 steps. After one window of
    # STALL_WINDOW steps the pace says max_steps cannot reach the end: stop there.
    comp, ref, loop_c, loop_n = _pair(_stiff_pair(1e12))
    assert ref.status == "failed" and ref.nsteps == STALL_WINDOW
    assert ref.message.startswith("step size collapsed: from t=0 s to t=")
    assert "cannot reach the end within max_steps = 10000000" in ref.message
    # 10,000 steps on a stiff oscillation amplify the engines' rounding (1e-16 per call)
    # to ~2e-8 in the state they stopped at; the samples and the message agree exactly.
    _assert_same(comp, ref, state_rtol=1e-6)
    assert loop_c.stiffest(*comp.failure) == loop_n.stiffest(*ref.failure)


def test_stall_of_the_numpy_driver_on_a_stiff_linear_system():
    def fun(t, y):
        return -1e8 * y  # dopri5's stability bound: h ~ 3.3e-8 s, 3e7 steps to t = 1

    sol = solve(fun, np.array([0.0, 1.0]), np.array([1.0]), "dopri5", max_steps=1_000_000)
    assert sol.status == "failed" and sol.nsteps == STALL_WINDOW
    assert sol.message.startswith("step size collapsed")
    t_fail, y_fail = sol.failure
    assert 0 < t_fail < 1e-2 and np.isfinite(y_fail).all()
    # A stiff stretch that max_steps can finish goes on past the window.
    sol = solve(fun, np.array([0.0, 5e-4]), np.array([1.0]), "dopri5", max_steps=1_000_000)
    assert sol.status == "ok" and sol.nsteps > STALL_WINDOW


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_max_steps_is_still_reported(backend):
    for method in ("dopri5", "rk4"):
        sc = load_scenario("paper-b", overrides={"time.max_steps": 50, "time.method": method})
        r = fs.simulate(sc, backend=backend)
        assert r.status == "diverged" and r.stats["nsteps"] == 50
        assert "gave up after 50 steps" in r.message and "has the largest input" in r.message
        assert r.t[-1] > 0


# -- deliverable 4: nothing non-finite is written -------------------------------------


def test_speed_of_1e30_ends_within_a_step_budget():
    # Finite throughout: the agent leaves at 1e30 m/s (the velocity law is bounded).
    v = [[1e30, 0.3], [-0.5, 0.3], [0.5, -0.3], [-0.5, -0.3]]
    sc = load_scenario("paper-b", overrides={"agents.velocities": v})
    for backend in ("numba", "numpy"):
        r = fs.simulate(sc, backend=backend)
        assert r.stats["nsteps"] < 1000
        _assert_finite(r)
        assert all(
            m is None or np.isfinite(m)
            for m in r.metrics.values()
            if not isinstance(m, (dict, list))
        )


def test_overflow_of_v_at_a_stored_sample_ends_the_run_as_diverged():
    # A leader pulled to 1e155 m/s: the right-hand side stays finite, V = |v|^2/2 does not.
    # RK4 steps the first dt: dopri5's own first-step estimate (1e-30 s for an input of
    # 1e157) is below the step floor, so that run ends at t=0 as a collapsed step instead.
    ov = {"reference.velocity": [1e155, 0.0, 0.0], "reference.gain": 100.0, "time.method": "rk4"}
    sc = load_scenario("octahedron-3d", overrides=ov)
    for backend in ("numba", "numpy"):
        r = fs.simulate(sc, backend=backend)
        assert r.status == "diverged" and r.event.kind == "nonfinite" and r.event.agents == (0,)
        assert "V of eq. (17) (the kinetic energy of agent(s) [0]) is not finite" in r.message
        assert "at the sample t=0.02 s" in r.message
        assert r.t.size == 1
        _assert_finite(r)


def test_overflow_at_the_initial_state_is_refused(lifted_limits):
    sc = load_scenario("paper-b", overrides={"agents.velocities": [[1e160, 0]] + [[0, 0]] * 3})
    with pytest.raises(FormsimError, match=r"kinetic energy of agent\(s\) \[0\].*initial state"):
        fs.simulate(sc)


def test_far_obstacle_clearance_is_null_and_json_is_strict(tmp_path, lifted_limits):
    with np.errstate(over="ignore"):  # the start check squares 1e200 too
        sc = load_scenario(
            "paper-b",
            overrides={
                "obstacles": [{"center": [1e200, 0.0], "radius": 1.0, "detection_radius": 2.0}],
                "time.t_final": 1.0,
            },
        )
    for backend in ("numba", "numpy"):
        r = fs.simulate(sc, backend=backend)
        assert r.status == "ok" and r.metrics["min_obstacle_clearance"] == [None]
        assert "min_obstacle_clearance[0] overflowed: reported as null" in r.message
    write_run(r, tmp_path, plots=False)
    text = (tmp_path / "summary.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    assert json.loads(text)["metrics"]["min_obstacle_clearance"] == [None]
    # The last guard: a non-finite number that reached the summary raises, not writes.
    bad = dataclasses.replace(r, metrics={**r.metrics, "control_effort": float("inf")})
    with pytest.raises(ValueError, match="JSON"):
        write_run(bad, tmp_path / "bad", plots=False)


def test_metric_overflow_is_null():
    sc = load_scenario("paper-a", overrides={"time.t_final": 0.1})
    r = fs.simulate(sc)
    x = r.x.copy()
    x[-1] *= 1e300  # squares of the final pair distances overflow
    lost = []
    with np.errstate(over="ignore"):
        m = metrics.compute_metrics(sc, r.t, x, r.v, r.u * 1e160, r.lyapunov, "ok", overflowed=lost)
    assert m["formation_error"] is None and m["control_effort"] is None
    assert m["max_control"] == pytest.approx(1e160 * metrics._max_norm(r.u), rel=1e-12)
    assert set(lost) >= {"formation_error", "control_effort"}
    assert m["claims"]["C1"]["value"] is None and m["claims"]["C1"]["holds"] is False


# -- memory: pairwise arrays in chunks ------------------------------------------------


@pytest.mark.parametrize("name", ["paper-b", "octahedron-3d", "swarm-24", "saturated-crossing"])
def test_chunked_packaging_and_metrics_are_bit_identical(name, monkeypatch):
    sc = load_scenario(name, overrides={"time.t_final": 2.0})
    ref = fs.simulate(sc)
    n, d = sc.n, sc.dim
    for package, pair in [(1, 1), (8 * n * n * d * 7, 8 * n * d * 3)]:
        monkeypatch.setattr(budget, "PAIR_BLOCK_BYTES", package)
        monkeypatch.setattr(metrics, "PAIR_BUDGET", pair)
        r = fs.simulate(sc)
        for key in ("t", "x", "v", "u", "u_nominal", "lyapunov"):
            np.testing.assert_array_equal(getattr(r, key), getattr(ref, key))
        for key, arr in ref.u_terms.items():
            np.testing.assert_array_equal(r.u_terms[key], arr)
        assert (r.metrics, r.message) == (ref.metrics, ref.message)


def test_pair_metrics_memory_is_bounded():
    # (21, 2000, 2000, 2) float64 pair differences would take 1.3 GB at once.
    rng = np.random.default_rng(np.random.SeedSequence(12))
    x = rng.uniform(-50.0, 50.0, (21, 2000, 2))
    h = np.full((2000, 2000), 3.0)
    tracemalloc.start()
    try:
        err = metrics.formation_error_series(x, h)
        dmin = metrics._min_pair_distance(x)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 6 * metrics.PAIR_BUDGET + h.nbytes
    # the same values as one pass over a few samples
    diff = x[:2, :, None, :] - x[:2, None, :, :]
    np.testing.assert_array_equal(
        err[:2], np.abs(np.sqrt(np.einsum("...k,...k->...", diff, diff)) - h).max(axis=(1, 2))
    )
    i, j = np.triu_indices(2000, 1)
    assert dmin <= float(np.linalg.norm(x[:2, i] - x[:2, j], axis=-1).min())
    assert dmin > 0


# -- deliverable 8: Ctrl-C stops a compiled run ---------------------------------------

LONG = {"time.t_final": 1e6, "time.dt": 100.0}  # ~1e6 dopri5 steps, 1e4 samples


def test_compiled_run_is_interruptible_and_reports_progress():
    sc = load_scenario("paper-a", overrides=LONG)
    fs.simulate(sc, backend="numba", t_final=1.0, dt=0.1)  # compiled or loaded
    seen = []
    fired = []

    def interrupt():  # a real SIGINT, delivered to this (timer) thread
        fired.append(time.perf_counter())
        signal.raise_signal(signal.SIGINT)

    timer = threading.Timer(2.5, interrupt)
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            fs.simulate(sc, backend="numba", progress=seen.append)
        stopped = time.perf_counter()
    finally:
        timer.cancel()
    assert stopped - fired[0] < 1.0
    assert seen and all(b > a for a, b in zip(seen, seen[1:], strict=False)) and seen[-1] < 1e6
    # the kernel is free again: a short run afterwards is normal
    assert fs.simulate(sc, backend="numba", t_final=1.0, dt=0.1).status == "ok"


def test_a_progress_callback_that_raises_stops_a_compiled_run():
    sc = load_scenario("paper-a", overrides=LONG)

    def progress(t):
        if t < 1e6:
            raise RuntimeError(f"stop at {t}")

    start = time.perf_counter()
    with pytest.raises(RuntimeError, match="stop at"):
        fs.simulate(sc, backend="numba", progress=progress)
    assert time.perf_counter() - start < 10.0  # the run alone takes about a minute


def _spawn(args, **kw):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.Popen(
        [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, **kw
    )


def _reader(stream, buf):
    def read():
        while chunk := stream.read1(4096):
            buf.append(chunk)

    th = threading.Thread(target=read, daemon=True)
    th.start()
    return th


def _interrupt_when(proc, buf, marker: bytes, after: float = 0.5, wait: float = 120.0):
    """SIGINT once ``marker`` shows on the stream; returns (exit code, seconds to exit)."""
    deadline = time.perf_counter() + wait
    while marker not in b"".join(buf):
        assert proc.poll() is None, b"".join(buf).decode(errors="replace")
        assert time.perf_counter() < deadline, "the run did not start"
        time.sleep(0.05)
    time.sleep(after)
    assert proc.poll() is None
    sent = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(30)
    return rc, time.perf_counter() - sent


@pytest.mark.parametrize("method", ["dopri5", "scipy:RK45"])
def test_cli_run_exits_130_on_sigint_and_writes_nothing(tmp_path, method):
    # dopri5: the compiled loop (before: still running 30 s after SIGINT); scipy:RK45:
    # the numpy path, which already stopped at once.
    fs.simulate(load_scenario("paper-a"), backend="numba", t_final=1.0, dt=0.1)
    out = tmp_path / "out"
    sets = [f"--set={k}={v}" for k, v in {**LONG, "time.method": method}.items()]
    proc = _spawn(["-m", "formsim", "run", "paper-a", "--no-plots", "--out", str(out), *sets])
    buf = []
    _reader(proc.stderr, buf)
    rc, took = _interrupt_when(proc, buf, b"simulating paper-a")  # the progress bar
    assert rc == 130 and took < 2.5, (rc, took, b"".join(buf)[-300:])  # ~2 s, loaded CPUs
    assert not out.exists()


def test_batch_is_interruptible():
    sc = load_scenario("paper-a", overrides={"time.t_final": 1.0, "time.dt": 0.1})
    x0 = np.stack([sc.positions] * 2)
    fs.simulate_batch(sc, x0, np.zeros_like(x0), backend="numba")  # compiled or loaded
    code = (
        "import sys, time, numpy as np, formsim as fs\n"
        "sc = fs.load_scenario('paper-a', overrides={'time.t_final': 1e6, 'time.dt': 100.0})\n"
        "x0 = np.stack([sc.positions] * 2)\n"
        "print('ready', flush=True)\n"
        "try:\n"
        "    fs.simulate_batch(sc, x0, np.zeros_like(x0), backend='numba')\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n"
        "    sys.exit(130)\n"
    )
    proc = _spawn(["-c", code])
    buf = []
    _reader(proc.stdout, buf)
    rc, took = _interrupt_when(proc, buf, b"ready", after=3.0)
    assert rc == 130 and b"interrupted" in b"".join(buf) and took < 2.0, (rc, took)
