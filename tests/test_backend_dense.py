"""The compiled (numba) backend against the numpy reference.

Every run here is paired with ``formsim.integrate.solve`` on ``ClosedLoop`` (the
reference). Compile cost dominates a cold run of this file (about a minute on two
cores); numba's cache makes later runs a few seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formsim import load_scenario
from formsim.backends import dense as C
from formsim.dynamics import ClosedLoop
from formsim.integrate import solve
from formsim.integrate.driver import output_grid
from formsim.model.potentials import UserKernel
from formsim.scenario import scenario_from_dict


def _state(sc) -> np.ndarray:
    return np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])


def _pair(sc, method, dt, t_final, y0=None, rtol=1e-8, atol=1e-8, max_steps=10_000_000):
    """(compiled, reference) Solutions and their two ClosedLoops."""
    y0 = _state(sc) if y0 is None else y0
    t_eval = output_grid(t_final, dt)
    loop_c, loop_n = ClosedLoop(sc), ClosedLoop(sc)
    comp = C.solve_compiled(sc, t_eval, y0, method, rtol, atol, dt, max_steps, loop=loop_c)
    ref = solve(
        loop_n,
        t_eval,
        y0,
        method,
        rtol=rtol,
        atol=atol,
        dt=dt,
        events=loop_n.events(),
        max_steps=max_steps,
    )
    return comp, ref, loop_c, loop_n


def _assert_same_run(comp, ref, tol=1e-10):
    assert comp.status == ref.status
    assert comp.message == ref.message
    assert (comp.nfev, comp.nsteps, comp.nrejected) == (ref.nfev, ref.nsteps, ref.nrejected)
    np.testing.assert_array_equal(comp.t, ref.t)
    assert comp.y.shape == ref.y.shape
    np.testing.assert_allclose(comp.y, ref.y, rtol=0, atol=tol)
    assert np.isfinite(comp.y).all()
    assert (comp.event is None) == (ref.event is None)
    if ref.event is not None:
        assert comp.event.name == ref.event.name
        assert comp.event.t == pytest.approx(ref.event.t, abs=tol, rel=0)
        np.testing.assert_allclose(comp.event.y, ref.event.y, rtol=0, atol=1e3 * tol)


def _paper(name="paper-a", **changes):
    d = load_scenario(name).to_dict()
    for key, value in changes.items():
        section, field = key.split("__")
        d.setdefault(section, {})[field] = value
    return scenario_from_dict(d)


@pytest.fixture(scope="module")
def tetra():
    """3-D: tetrahedron on a directed ring, with a piecewise-linear reference schedule."""
    return scenario_from_dict(
        {
            "name": "tetra",
            "time": {"t_final": 3.0, "dt": 0.01},
            "agents": {
                "count": 4,
                "dim": 3,
                "seed": 2,
                "positions": {"around": "formation", "noise": 0.3},
                "velocities": {"box": [[-1, -1, -1], [1, 1, 1]]},
            },
            "graph": {"kind": "ring"},
            "formation": {"shape": "tetrahedron", "side": 3.0},
            "obstacles": [{"center": [4.0, 1.0, 0.5], "radius": 0.5, "detection_radius": 2.5}],
            "reference": {
                "velocity": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [0.5, 0.5, 0.5]],
                "times": [0.5, 1.2, 2.0],
                "gain": 2.0,
                "agents": [0, 2],
            },
        }
    )


@pytest.fixture(scope="module")
def grid40():
    """40 agents: the vectorised pair loop, split into thread chunks."""
    return scenario_from_dict(
        {
            "name": "grid40",
            "time": {"t_final": 0.5, "dt": 0.01},
            "agents": {
                "count": 40,
                "seed": 4,
                "positions": {"around": "formation", "noise": 0.2},
                "velocities": {"box": [[-1, -1], [1, 1]]},
            },
            "graph": {"kind": "ring"},
            "formation": {"shape": "grid", "side": 2.0, "pairs": "graph"},
            "obstacles": [{"center": [5.0, 3.0], "radius": 0.5, "detection_radius": 4.0}],
            "reference": {"velocity": [0.5, 0.2], "gain": 1.0, "agents": [0]},
        }
    )


# -- parameters ---------------------------------------------------------------


def test_params_layout():
    sc = load_scenario("paper-b")
    p = C.params_from_scenario(sc)
    assert (p.n, p.d, p.kernel) == (4, 2, 0)
    np.testing.assert_array_equal(p.weights, 1.0 - np.eye(4))
    np.testing.assert_array_equal(p.adjacency, sc.graph.adjacency)
    assert p.centers.shape == (3, 2) and p.has_obstacle_event and not p.has_agent_event
    assert p.ref_gain == 0.0 and not p.ref_mask.any()
    sc = _paper(formation__pairs="graph", protocol__kernel="log-inverse")
    p = C.params_from_scenario(sc)
    assert p.kernel == 1
    np.testing.assert_array_equal(p.weights, sc.graph.adjacency)


def test_unsupported_raise_not_implemented():
    sc = load_scenario("paper-a")
    # A user kernel numba cannot compile (saturation and compilable user kernels are
    # compiled: tests/test_backend_filters.py).
    user = dataclasses.replace(
        sc,
        protocol=dataclasses.replace(
            sc.protocol, kernel=UserKernel(lambda s, h: s, lambda s, h: repr(s) and s)
        ),
    )
    with pytest.raises(NotImplementedError):
        C.params_from_scenario(user)
    # Every protocol and filter is compiled now (+cbf too: tests/test_backend_cbf.py).
    assert C.params_from_scenario(_paper(protocol__name="linear-consensus+cbf")).cbf
    with pytest.raises(NotImplementedError):
        C.solve_compiled(sc, output_grid(1.0, 0.1), _state(sc), "scipy:RK45", dt=0.1)


# -- right-hand side ----------------------------------------------------------


def _random_states(sc, k, rng, spread=1.0):
    x = sc.positions + spread * rng.standard_normal((k,) + sc.positions.shape)
    v = sc.velocities + spread * rng.standard_normal((k,) + sc.velocities.shape)
    return np.concatenate([x.reshape(k, -1), v.reshape(k, -1)], axis=1)


@pytest.mark.parametrize("case", ["paper-b", "near-obstacles", "tetra", "graph-log", "grid40"])
def test_rhs_matches_closed_loop(case, tetra, grid40):
    rng = np.random.default_rng(7)
    if case == "paper-b":
        sc = load_scenario("paper-b")
    elif case == "near-obstacles":  # agents inside the detection radius of obstacles[0]
        sc = load_scenario("paper-b")
        sc = sc.with_state(sc.positions + np.array([20.0, 12.0]), sc.velocities)
    elif case == "tetra":
        sc = tetra
    elif case == "graph-log":
        sc = _paper(formation__pairs="graph", protocol__kernel="log-inverse")
    else:
        sc = grid40
    p = C.params_from_scenario(sc)
    loop = ClosedLoop(sc)
    for t, y in zip((0.0, 0.7, 1.5, 2.6, 9.0), _random_states(sc, 5, rng, 0.3), strict=True):
        got = C.rhs(y, p, t=t)
        want = loop(t, y)
        scale = np.abs(want).max()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * scale)
    if case == "near-obstacles":
        assert np.abs(loop.protocol.obstacle(*loop.unpack(y))).max() > 0


def test_rhs_threads_bit_identical(grid40):
    p = C.params_from_scenario(grid40)
    y = _random_states(grid40, 1, np.random.default_rng(1), 0.2)[0]
    serial = C.rhs(y, p, t=0.3)
    for chunks in (2, 3):
        np.testing.assert_array_equal(C.rhs(y, p, t=0.3, nchunks=chunks), serial)


# -- whole runs ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["paper-a", "paper-b"])
@pytest.mark.parametrize("method, t_final", [("rk4", 3.0), ("dopri5", 30.0)])
def test_paper_runs_match(name, method, t_final):
    comp, ref, _, _ = _pair(load_scenario(name), method, 0.01, t_final)
    assert ref.status == "ok" and comp.y.shape == (int(round(t_final / 0.01)) + 1, 16)
    _assert_same_run(comp, ref)
    np.testing.assert_allclose(comp.y[-1], ref.y[-1], rtol=0, atol=1e-10)


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_tetra_3d_with_reference_schedule(tetra, method):
    comp, ref, _, _ = _pair(tetra, method, 0.01, 3.0)
    # The schedule's knots are kinks of u. With dopri5's first step from the standard
    # estimate (no longer the output interval), the steps that straddle the knot at
    # t = 2 s carry the engines' rounding difference to 1.4e-9 (same step counts,
    # measured); the numpy reference moved by one ulp parts by as much at a knot
    # (tests/test_backend_rivals.py). Away from knots the runs agree to 1e-10.
    _assert_same_run(comp, ref, tol=1e-10 if method == "rk4" else 5e-9)


def test_graph_pairs_rk4_and_log_inverse_dopri5():
    sc = _paper(formation__pairs="graph")
    _assert_same_run(*_pair(sc, "rk4", 0.01, 3.0)[:2])
    sc = _paper(protocol__kernel="log-inverse")
    _assert_same_run(*_pair(sc, "dopri5", 0.01, 10.0)[:2])


def test_constant_reference_and_hairer_first_step():
    sc = _paper(reference__velocity=[1.0, 0.5], reference__gain=1.5)
    y0, t_eval = _state(sc), output_grid(5.0, 0.05)
    loop = ClosedLoop(sc)
    comp = C.solve_compiled(sc, t_eval, y0, "dopri5", 1e-9, 1e-9, None)  # dt=None: Hairer
    ref = solve(loop, t_eval, y0, "dopri5", rtol=1e-9, atol=1e-9, events=loop.events())
    _assert_same_run(comp, ref)


# -- events and failures ------------------------------------------------------


def _into_obstacle(gamma=1e-6):
    """A square formation flying at 3 m/s straight into a large obstacle."""
    d = load_scenario("paper-a").to_dict()
    d["agents"] = {
        "positions": [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]],
        "velocities": [[3.0, 0.0]] * 4,
    }
    d["protocol"]["gamma"] = gamma
    d["obstacles"] = [{"center": [14.0, 2.0], "radius": 3.0, "detection_radius": 3.5}]
    return scenario_from_dict(d)


@pytest.mark.parametrize("dt", [0.25, 0.1])
def test_obstacle_event_coarse_rk4(dt):
    comp, ref, loop_c, loop_n = _pair(_into_obstacle(), "rk4", dt, 10.0)
    assert ref.status == "event" and ref.event.name == "obstacle"
    _assert_same_run(comp, ref)
    assert loop_c.obstacle_contact(comp.event.y) == loop_n.obstacle_contact(ref.event.y)


def test_agent_event_dopri5_and_rk4():
    d = load_scenario("paper-a").to_dict()
    d["events"] = {"collision_distance": 1.5}
    d["agents"] = {
        "positions": [[0.0, 0.0], [6.0, 0.0], [3.0, 4.0], [3.0, -4.0]],
        "velocities": [[3.0, 0.0], [-3.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
    }
    d["protocol"] = {"a": 0.01, "beta": 0.01}
    sc = scenario_from_dict(d)
    comp, ref, loop_c, loop_n = _pair(sc, "dopri5", 0.01, 5.0)
    assert ref.status == "event" and ref.event.name == "agents"
    _assert_same_run(comp, ref, tol=1e-9)
    assert loop_c.agent_contact(comp.event.y) == loop_n.agent_contact(ref.event.y) == (0, 1)
    _assert_same_run(*_pair(sc, "rk4", 0.5, 5.0)[:2])


def _two(pos, vel, h, obstacles=()):
    return scenario_from_dict(
        {
            "name": "two",
            "time": {"t_final": 2.0, "dt": 0.5, "method": "rk4"},
            "agents": {"positions": pos, "velocities": vel},
            "graph": {"adjacency": [[0, 1], [1, 0]]},
            "formation": {"distances": [[0, h], [h, 0]]},
            "obstacles": list(obstacles),
        }
    )


def test_event_on_the_chord_of_a_failed_step():
    # RK4 stage 1 lands exactly on the obstacle surface: f = inf there, the step fails,
    # and the driver finds the contact on the chord to that stage.
    sc = _two(
        [[7.0, 0.0], [7.0, 5.0]],
        [[2.0, 0.0], [2.0, 0.0]],
        5.0,
        [{"center": [10.0, 0.0], "radius": 2.5, "detection_radius": 3.5}],
    )
    comp, ref, _, _ = _pair(sc, "rk4", 0.5, 2.0)
    assert ref.status == "event" and "chord" in ref.message
    _assert_same_run(comp, ref, tol=0.0)


def test_fixed_step_failure_and_diagnosis():
    sc = _two([[0.0, 0.0], [1.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]], 0.7)  # meet at stage 1
    comp, ref, loop_c, loop_n = _pair(sc, "rk4", 0.5, 2.0)
    assert ref.status == "failed"
    _assert_same_run(comp, ref, tol=0.0)
    t_c, y_c = loop_c.last_nonfinite
    t_n, y_n = loop_n.last_nonfinite
    assert t_c == t_n and np.array_equal(y_c, y_n)
    assert loop_c.diagnose(comp.t[-1], comp.y[-1]) == loop_n.diagnose(ref.t[-1], ref.y[-1])


def test_initial_nonfinite_and_max_steps():
    sc = _two([[0.0, 0.0], [1.0, 0.0]], [[2.0, 0.0], [-2.0, 0.0]], 0.7)
    y0 = np.zeros(8)  # both agents at one point: f(t0, y0) is not finite
    _assert_same_run(*_pair(sc, "dopri5", 0.5, 2.0, y0=y0)[:2], tol=0.0)
    comp, ref, _, _ = _pair(load_scenario("paper-b"), "dopri5", 0.01, 3.0, max_steps=7)
    assert ref.status == "failed" and "gave up" in ref.message
    _assert_same_run(comp, ref)


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_grazing_event_scan_budget_is_mirrored(method):
    # A triangle of side h = collision_distance, translating at 1 m/s: its pairs converge
    # onto the threshold from above, so the agent event's scan runs out of its budget in
    # many steps (43 of 400 with rk4, measured); both engines stop at the same midpoint.
    sc = scenario_from_dict(
        {
            "name": "graze",
            "time": {"t_final": 20.0, "dt": 0.05, "method": method},
            "agents": {"positions": [[0.0, 0.0], [2.0, 0.0], [1.0, 1.8]]},
            "graph": {"kind": "complete"},
            "formation": {"shape": "polygon", "side": 1.5},
            "events": {"collision_distance": 1.5},
            "reference": {"velocity": [1.0, 0.0], "gain": 1.0},
        }
    )
    comp, ref, _, _ = _pair(sc, method, 0.05, 20.0)
    assert ref.scan_capped > 10 and comp.scan_capped == ref.scan_capped
    _assert_same_run(comp, ref)


# -- batch and threads --------------------------------------------------------


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_batch_equals_loop_bit_for_bit(method):
    sc = load_scenario("paper-b")
    rng = np.random.default_rng(0)
    Y0 = _state(sc) + 0.3 * rng.standard_normal((5, 16))
    Y0[3, :8] += np.tile([21.0, 12.5], 4)  # this one meets obstacles[0]
    t_eval = output_grid(5.0, 0.01)
    full = C.solve_batch_compiled(sc, t_eval, Y0, method, dt=0.01, keep_every=1)
    assert full.status_name[3] == "event"
    for b in range(len(Y0)):
        one = C.solve_compiled(sc, t_eval, Y0[b], method, dt=0.01)
        got = full.solution(b)
        np.testing.assert_array_equal(got.y, one.y)
        assert (got.status, got.message, got.nfev, got.nsteps, got.nrejected) == (
            one.status,
            one.message,
            one.nfev,
            one.nsteps,
            one.nrejected,
        )
        final = one.y[-1] if one.event is None else one.event.y
        np.testing.assert_array_equal(full.y_final[b], final)
        assert full.t_final[b] == (one.t[-1] if one.event is None else one.event.t)
    some = C.solve_batch_compiled(sc, t_eval, Y0, method, dt=0.01, keep_every=3)
    np.testing.assert_array_equal(some.trajectories, full.trajectories[:, ::3])
    bare = C.solve_batch_compiled(sc, t_eval, Y0, method, dt=0.01)
    assert bare.trajectories is None
    np.testing.assert_array_equal(bare.y_final, full.y_final)
    np.testing.assert_array_equal(bare.nfev, full.nfev)


def test_threaded_single_run_bit_identical(grid40):
    y0, t_eval = _state(grid40), output_grid(0.3, 0.01)
    serial = C.solve_compiled(grid40, t_eval, y0, "rk4", dt=0.01, parallel=False)
    threaded = C.solve_compiled(grid40, t_eval, y0, "rk4", dt=0.01, parallel=True)
    np.testing.assert_array_equal(threaded.y, serial.y)
    ref = solve(ClosedLoop(grid40), t_eval, y0, "rk4", dt=0.01, events=ClosedLoop(grid40).events())
    np.testing.assert_allclose(serial.y, ref.y, rtol=0, atol=1e-10)


def test_pair_loop_compiles_to_packed_vector_code(tmp_path):
    """The all-pairs kernel vectorises (error_model='numpy'): its machine code holds packed
    double divisions (``divpd``, any vector width), not only scalar ones (``divsd``).

    Numba disables inspection of code loaded from its cache, so this compiles afresh in a
    subprocess with an empty cache directory.
    """
    import os
    import subprocess
    import sys

    code = (
        "import re, numpy as np, formsim\n"
        "from formsim.backends import dense as c\n"
        "sc = formsim.load_scenario('paper-b')\n"
        "p = c.params_from_scenario(sc)\n"
        "c.rhs(np.concatenate([sc.positions.ravel(), sc.velocities.ravel()]), p)\n"
        "asm = c._rhs_ws.inspect_asm(c._rhs_ws.signatures[0])\n"
        "print(len(re.findall(r'\\bv?divpd\\b', asm)))\n"
    )
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert int(res.stdout.split()[-1]) > 0


# -- one spelling per law, one table per vocabulary ---------------------------


def _backend_dispatchers(module) -> list:
    """The module's own compiled functions, with those its factories return in tuples."""
    import inspect

    from numba.core.dispatcher import Dispatcher

    found = []
    for obj in vars(module).values():
        for o in obj if isinstance(obj, tuple) else (obj,):
            if isinstance(o, Dispatcher) and inspect.getsourcefile(o.py_func) == module.__file__:
                found.append(o)
    return found


def test_every_cached_kernel_in_backends_is_keyed_on_all_compiled_sources():
    """numba stamps a cache with its function's own file only; backends._cache adds the
    hash of every compiled source, so an edit to a callee or a constant in another file
    recompiles (see the backends' module notes)."""
    import importlib
    import pkgutil

    import formsim.backends as pkg
    from formsim.backends._cache import sources_stamp

    counts = {}
    for info in pkgutil.iter_modules(pkg.__path__):
        module = importlib.import_module(f"{pkg.__name__}.{info.name}")
        dispatchers = _backend_dispatchers(module)
        counts[info.name] = len(dispatchers)
        for disp in dispatchers:
            own, key = disp._cache._cache_file._source_stamp
            assert key == sources_stamp(), (info.name, disp.__name__)
    assert counts["dense"] >= 30 and counts["sparse"] >= 9  # the check saw the kernels


def test_the_sources_stamp_changes_with_any_compiled_source(tmp_path, monkeypatch):
    from formsim.backends import _cache

    pkg = tmp_path / "formsim"
    for entry in _cache.SOURCES:
        src = _cache._PACKAGE / entry
        files = sorted(src.glob("*.py")) if src.is_dir() else [src]
        for f in files:
            dst = pkg / f.relative_to(_cache._PACKAGE)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(f.read_bytes())
    monkeypatch.setattr(_cache, "_PACKAGE", pkg)
    stamps = []
    for edit in (None, "integrate/rk.py", "model/potentials.py", "backends/sparse.py"):
        if edit is not None:
            with open(pkg / edit, "a", encoding="utf-8") as fh:
                fh.write("\n# edited\n")
        _cache.sources_stamp.cache_clear()
        stamps.append(_cache.sources_stamp())
    _cache.sources_stamp.cache_clear()
    assert len(set(stamps)) == 4


@pytest.mark.parametrize("name", ["log-inverse-square", "log-inverse"])
def test_scalar_kernel_law_is_the_numpy_kernel_bit_for_bit(name):
    """Under its code in KERNEL_CODES, the compiled ∂φ/∂s is the kernel's ``ds`` (same
    operations, so the same bits)."""
    from formsim.model.potentials import KERNEL_CODES, KERNELS

    rng = np.random.default_rng(3)
    s, h = rng.uniform(0.01, 30.0, 200), rng.uniform(0.5, 5.0, 200)
    got = np.array([C._kernel_ds(KERNEL_CODES[name], si, hi) for si, hi in zip(s, h, strict=True)])
    np.testing.assert_array_equal(got, KERNELS[name]().ds(s, h))


def test_scalar_velocity_and_obstacle_laws_equal_the_numpy_laws():
    """Ψ (eq. 12) and the obstacle gradient factor (eq. 14) against formsim.model.potentials."""
    from formsim.model.potentials import obstacle_potential_ds, velocity_adjust

    rng = np.random.default_rng(4)
    e = rng.normal(size=(50, 3))
    ee = (e * e).sum(-1)
    got = np.array(
        [[C._velocity_adjust(2.5, ek, q) for ek in ei] for ei, q in zip(e, ee, strict=True)]
    )
    np.testing.assert_allclose(got, velocity_adjust(e, 2.5), rtol=1e-15, atol=0)
    r, big_r, gamma = 0.5, 2.0, 4.0
    q = rng.uniform(0.3, 4.0, 100)
    c = -2.0 * gamma * (big_r**2 - r**2)
    got = np.array([C._obstacle_ds2(c, r * r, big_r * big_r, qi) for qi in q])
    want = 2.0 * obstacle_potential_ds(q, r, big_r, gamma)
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


def test_status_codes_and_messages_come_from_the_outcomes_table():
    from formsim.integrate.outcomes import CHORD_NOTE, Outcome

    assert C.STATUS_NAMES == {
        C.OK: "ok",
        C.EVENT_OBSTACLE: "event",
        C.EVENT_AGENTS: "event",
        C.EVENT_COINCIDE: "event",
        **{code: "failed" for code in range(C.FAIL_FIXED, C.FAIL_INIT + 1)},
        C.FAIL_HISTORY: "failed",
        C.FAIL_GRAPHLOG: "failed",
    }
    sc = load_scenario("paper-b")
    ii, ff = np.zeros(C._NI, dtype=np.int64), np.array([1.25, 0.5, 3.75, 0.0])
    ii[C.I_EVA], ii[C.I_EVB] = 3, 1
    want = {
        C.OK: "",
        C.EVENT_OBSTACLE: Outcome.EVENT_OBSTACLE.message(
            t=1.25, agent=3, obstacle=1, radius=sc.obstacles[1].radius
        ),
        C.EVENT_AGENTS: Outcome.EVENT_AGENTS.message(
            t=1.25, i=3, j=1, distance=sc.collision_distance
        ),
        C.EVENT_COINCIDE: Outcome.EVENT_COINCIDE.message(t=1.25, i=3, j=1),
        C.FAIL_FIXED: "non-finite state in the fixed step from t=0.5 to t=3.75",
        C.FAIL_UNDERFLOW: "step size fell below 0.5 s at t=3.75",
        C.FAIL_MAXSTEPS: "gave up after 12 steps at t=0.5 s",
        C.FAIL_NONFINITE: "non-finite state in the step from t=0.5 s",
        C.FAIL_ENDED: "integration ended before the last output time",
        C.FAIL_INIT: "non-finite right-hand side at the initial state (t=0.5 s)",
        C.FAIL_HISTORY: "the delay history (4 steps) ran out at t=0.5 s: the steps within "
        "the longest network.delay outnumber it; loosen time.rtol or shorten network.delay",
        C.FAIL_GRAPHLOG: "the graph changed more than 4 times by t=0.5 s (links chattering "
        "at graph.range?): widen graph.hysteresis or shorten time.t_final",
    }
    for code, text in want.items():
        for chord in (0, 1):
            ii[C.I_STATUS], ii[C.I_CHORD] = code, chord
            events = (C.EVENT_OBSTACLE, C.EVENT_AGENTS, C.EVENT_COINCIDE)
            note = CHORD_NOTE if chord and code in events else ""
            assert C._message(sc, ii, ff, 12) == text + note


def test_event_outcomes_word_events_as_the_closed_loop_does():
    """The numpy path words its collision events in ClosedLoop.events; the table's text
    (which the compiled path uses) must be the same."""
    from formsim.integrate.outcomes import Outcome

    d = load_scenario("paper-b").to_dict()
    d["events"] = {"collision_distance": 0.75}
    sc = scenario_from_dict(d)
    loop = ClosedLoop(sc)
    y = _state(sc)
    obstacle, agents = loop.events()
    i, k = loop.obstacle_contact(y)
    assert obstacle.describe(2.5, y) == Outcome.EVENT_OBSTACLE.message(
        t=2.5, agent=i, obstacle=k, radius=sc.obstacles[k].radius
    )
    i, j = loop.agent_contact(y)
    assert agents.describe(2.5, y) == Outcome.EVENT_AGENTS.message(t=2.5, i=i, j=j, distance=0.75)
