"""The compiled filters and user kernels (backends/filters.py) against the numpy reference.

Saturation (:func:`formsim.protocols.filters.saturate`, :class:`Saturated`) and user
kernels (:class:`~formsim.model.potentials.UserKernel`) run inside the compiled
right-hand side of :mod:`formsim.backends.dense`; these tests pin them to
:class:`~formsim.dynamics.ClosedLoop` to 1e-10, on right-hand sides and whole runs.

Whole dopri5 runs are compared where the saturated law stays smooth (every input
saturated, or none): where an input crosses ``u_max`` the right-hand side has a kink,
and a step across it makes the solution sensitive to the step size itself; the
compiled and numpy step controllers then round apart (their error norms agree to about
1e-10 relative, not bit for bit) and the runs drift apart by more than 1e-10 (about
1e-5 over 20 s on paper-a with ``u_max = 1.5``), both within the tolerance asked for.
Fixed-step rk4 runs through the kinks agree to 1e-10.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest

import formsim as fs
from formsim import load_scenario
from formsim.backends import compiled_supported, select_backend
from formsim.backends import dense as C
from formsim.backends import filters as Fl
from formsim.dynamics import ClosedLoop
from formsim.errors import FormsimError
from formsim.integrate import solve
from formsim.integrate.driver import output_grid
from formsim.model.potentials import LogInverse, UserKernel
from formsim.scenario import Actuator, scenario_from_dict

SRC = Path(__file__).resolve().parent.parent / "src"


def _state(sc) -> np.ndarray:
    return np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])


def _paper(name="paper-a", **changes):
    d = load_scenario(name).to_dict()
    for key, value in changes.items():
        section, field = key.split("__")
        d.setdefault(section, {})[field] = value
    return scenario_from_dict(d)


def _with_kernel(sc, kernel):
    return dataclasses.replace(sc, protocol=dataclasses.replace(sc.protocol, kernel=kernel))


def _lis_ds(s, h):
    """``∂φ/∂s`` of log-inverse-square, written by a user (twice the named kernel's)."""
    return 2.0 * (s - h * h) / (s * s)


def _python_only(s, h):
    """A plain Python helper: numba cannot call it from compiled code."""
    return _lis_ds(s, h)


def _lis_value(s, h):
    return 2.0 * (np.log(s / (h * h)) + h * h / s - 1.0)


def _pair(sc, method, dt, t_final):
    y0 = _state(sc)
    t_eval = output_grid(t_final, dt)
    loop_c, loop_n = ClosedLoop(sc), ClosedLoop(sc)
    comp = C.solve_compiled(sc, t_eval, y0, method, 1e-8, 1e-8, dt, loop=loop_c)
    ref = solve(loop_n, t_eval, y0, method, rtol=1e-8, atol=1e-8, dt=dt, events=loop_n.events())
    return comp, ref, loop_n


def _assert_same_run(comp, ref, tol=1e-10):
    assert comp.status == ref.status
    assert comp.message == ref.message
    assert (comp.nfev, comp.nsteps, comp.nrejected) == (ref.nfev, ref.nsteps, ref.nrejected)
    np.testing.assert_array_equal(comp.t, ref.t)
    np.testing.assert_allclose(comp.y, ref.y, rtol=0, atol=tol)


def _random_states(sc, k, rng, spread=2.0):
    x = sc.positions + spread * rng.standard_normal((k,) + sc.positions.shape)
    v = sc.velocities + spread * rng.standard_normal((k,) + sc.velocities.shape)
    return np.concatenate([x.reshape(k, -1), v.reshape(k, -1)], axis=1)


@pytest.fixture(scope="module")
def grid40():
    """40 agents in 3-D on a ring, pairs over the graph: the generic pair loop, threads."""
    return scenario_from_dict(
        {
            "name": "grid40",
            "time": {"t_final": 0.5, "dt": 0.01},
            "agents": {
                "count": 40,
                "dim": 3,
                "seed": 4,
                "positions": {"around": "formation", "noise": 0.2},
                "velocities": {"box": [[-1, -1, -1], [1, 1, 1]]},
            },
            "graph": {"kind": "ring"},
            "formation": {"shape": "grid", "side": 2.0, "pairs": "graph"},
            "obstacles": [{"center": [5.0, 3.0, 0.0], "radius": 0.5, "detection_radius": 4.0}],
            "reference": {"velocity": [0.5, 0.2, 0.0], "gain": 1.0, "agents": [0]},
        }
    )


# -- support ------------------------------------------------------------------


def test_saturation_and_user_kernels_are_compiled():
    sat = load_scenario("saturated-crossing")
    assert compiled_supported(sat) is None and select_backend(sat, "auto") == "numba"
    user = _with_kernel(sat, UserKernel(_lis_value, _lis_ds, name="twice"))
    assert compiled_supported(user) is None
    p = C.params_from_scenario(user)
    assert (p.kernel, p.sat_mode, p.u_max) == (Fl.USER_KERNEL, Fl.SAT_NORM, 2.0)
    named = C.params_from_scenario(_with_kernel(sat, LogInverse()))  # a named instance
    assert named.kernel == 1 and compiled_supported(_with_kernel(sat, LogInverse())) is None
    # One numba type for every kernel: the cached kernels serve them all.
    assert numba.typeof(p) == numba.typeof(named)
    assert numba.typeof(p) == numba.typeof(C.params_from_scenario(load_scenario("paper-a")))


def test_uncompilable_user_kernel_falls_back_with_its_reason():
    sc = _paper("paper-a", time__t_final=0.2)
    bad = _with_kernel(sc, UserKernel(_lis_value, lambda s, h: _python_only(s, h), "python"))
    why = compiled_supported(bad)
    assert why.startswith("user kernel 'python': numba cannot compile its ds(s, h)")
    with pytest.raises(NotImplementedError, match="numba cannot compile"):
        C.params_from_scenario(bad)
    with pytest.raises(FormsimError) as info:
        fs.simulate(bad, backend="numba")
    assert "\n" not in str(info.value)
    assert str(info.value).startswith(
        "backend: the numba backend does not support user kernel 'python': numba cannot"
    )
    r = fs.simulate(bad)
    assert r.stats["backend"] == "numpy" and r.stats["fallback"] == why
    ok = fs.simulate(_with_kernel(sc, UserKernel(_lis_value, _lis_ds)))
    assert ok.stats["backend"] == "numba" and ok.stats["fallback"] is None


def test_a_user_kernel_whose_compiled_values_differ_is_refused():
    # Compiles (np.where of scalars), but .sum() of numba's 0-d result is not numpy's.
    sc = _with_kernel(
        load_scenario("paper-a"), UserKernel(_lis_value, lambda s, h: np.where(s > h, s, h))
    )
    assert compiled_supported(sc) is None  # same values: compiled
    odd = _with_kernel(
        load_scenario("paper-a"), UserKernel(_lis_value, lambda s, h: np.sum(s) + 0 * h)
    )
    why = compiled_supported(odd)
    assert why is not None and "differs from the callable's" in why


def test_a_numba_function_is_a_user_kernel():
    ds = numba.njit(_lis_ds)
    sc = _with_kernel(load_scenario("paper-b"), UserKernel(_lis_value, ds))
    p = C.params_from_scenario(sc)
    y = _random_states(sc, 1, np.random.default_rng(3))[0]
    np.testing.assert_allclose(C.rhs(y, p, t=0.5), ClosedLoop(sc)(0.5, y), rtol=1e-12, atol=1e-10)


# -- right-hand side ----------------------------------------------------------


@pytest.mark.parametrize("mode", ["norm", "component"])
@pytest.mark.parametrize("u_max", [0.5, 3.0])
def test_saturated_rhs_matches_closed_loop(mode, u_max, grid40):
    rng = np.random.default_rng(7)
    for sc in (
        _paper("paper-b-tracking", actuator__u_max=u_max, actuator__saturation=mode),
        dataclasses.replace(grid40, actuator=Actuator(u_max, mode)),
    ):
        p = C.params_from_scenario(sc)
        loop = ClosedLoop(sc)
        clipped = 0
        for y in _random_states(sc, 40, rng):
            t = float(rng.uniform(0.0, 40.0))
            got, want = C.rhs(y, p, t=t), loop(t, y)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
            u = got[sc.n * sc.dim :].reshape(sc.n, sc.dim)
            lim = np.sqrt((u * u).sum(-1)) if mode == "norm" else np.abs(u)
            assert (lim <= u_max * (1 + 1e-15)).all()
            clipped += int(np.isclose(lim, u_max).any())
        assert clipped > 0  # the bound was active


def test_saturated_and_user_kernel_rhs_threads_bit_identical(grid40):
    sc = _with_kernel(
        dataclasses.replace(grid40, actuator=Actuator(1.0, "norm")),
        UserKernel(_lis_value, _lis_ds),
    )
    p = C.params_from_scenario(sc)
    loop = ClosedLoop(sc)
    for y in _random_states(sc, 5, np.random.default_rng(1), spread=0.3):
        serial = C.rhs(y, p, t=0.3)
        np.testing.assert_array_equal(C.rhs(y, p, t=0.3, nchunks=7), serial)
        np.testing.assert_allclose(serial, loop(0.3, y), rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("case", ["paper-b", "grid40"])
def test_user_kernel_rhs_matches_closed_loop(case, grid40):
    base = grid40 if case == "grid40" else load_scenario(case)
    kernels = [
        UserKernel(_lis_value, _lis_ds),
        UserKernel(lambda s, h: s, lambda s, h: (1.0 - h / np.sqrt(s)) / (2.0 * s)),
    ]
    rng = np.random.default_rng(5)
    for kernel in kernels:
        sc = _with_kernel(base, kernel)
        p = C.params_from_scenario(sc)
        loop = ClosedLoop(sc)
        for y in _random_states(sc, 10, rng, spread=0.5):
            np.testing.assert_allclose(C.rhs(y, p, t=0.2), loop(0.2, y), rtol=1e-12, atol=1e-10)


def test_unsaturated_named_path_unchanged():
    sc = load_scenario("paper-b")
    p = C.params_from_scenario(sc)
    assert p.sat_mode == Fl.SAT_NONE and p.user_ds is Fl.no_user_kernel()


# -- whole runs ---------------------------------------------------------------


@pytest.mark.parametrize(
    "name, u_max, mode, method, t_final",
    [
        ("paper-a", 0.3, "norm", "dopri5", 5.0),  # every input saturated: smooth
        ("paper-b", 0.5, "norm", "dopri5", 5.0),
        ("paper-a", 1.5, "norm", "rk4", 5.0),  # through the kinks
        ("paper-a", 0.3, "component", "rk4", 5.0),
        ("paper-b", 1.5, "component", "rk4", 3.0),
    ],
)
def test_saturated_runs_match(name, u_max, mode, method, t_final):
    sc = _paper(name, actuator__u_max=u_max, actuator__saturation=mode)
    comp, ref, _ = _pair(sc, method, 0.01, t_final)
    _assert_same_run(comp, ref)


def test_saturated_dopri5_through_the_kinks_agrees_to_the_tolerance():
    sc = _paper("paper-a", actuator__u_max=1.5, actuator__saturation="norm")
    comp, ref, _ = _pair(sc, "dopri5", 0.01, 10.0)
    assert comp.status == ref.status == "ok" and comp.message == ref.message
    np.testing.assert_allclose(comp.y, ref.y, rtol=0, atol=1e-3)


def test_saturated_collision_matches(tmp_path):
    # Under saturation the obstacle barrier is finite: an agent driven into an obstacle.
    sc = scenario_from_dict(
        {
            "name": "into",
            "time": {"t_final": 3.0, "dt": 0.01, "method": "rk4"},
            "agents": {"positions": [[0.0, 0.0], [0.0, 3.0]], "velocities": [[4.0, 0], [4.0, 0]]},
            "graph": {"adjacency": [[0, 1], [1, 0]]},
            "formation": {"distances": [[0, 3.0], [3.0, 0]]},
            "obstacles": [{"center": [6.0, 0.0], "radius": 1.0, "detection_radius": 3.0}],
            "actuator": {"u_max": 1.0},
        }
    )
    comp, ref, _ = _pair(sc, "rk4", 0.01, 3.0)
    assert ref.status == "event" and ref.event.name == "obstacle"
    _assert_same_run(comp, ref)


@pytest.mark.parametrize("method, t_final", [("rk4", 3.0), ("dopri5", 20.0)])
def test_user_kernel_runs_match(method, t_final):
    sc = _with_kernel(load_scenario("paper-b"), UserKernel(_lis_value, _lis_ds))
    comp, ref, _ = _pair(sc, method, 0.01, t_final)
    _assert_same_run(comp, ref)


def test_simulate_runs_saturation_compiled():
    sc = _paper("paper-a", actuator__u_max=0.3, time__t_final=3.0)
    r_c, r_n = fs.simulate(sc), fs.simulate(sc, backend="numpy")
    assert r_c.stats["backend"] == "numba" and r_n.stats["backend"] == "numpy"
    assert r_c.status == r_n.status and r_c.message == r_n.message
    np.testing.assert_allclose(r_c.x, r_n.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(r_c.u, r_n.u, rtol=0, atol=1e-10)
    assert np.sqrt((r_c.u**2).sum(-1)).max() <= 0.3 * (1 + 1e-15)


# -- numba's cache and user kernels ---------------------------------------------

_CHILD = """
import sys, numpy as np, dataclasses, formsim as fs
from formsim.model.potentials import UserKernel
k = float(sys.argv[1])
sc = fs.load_scenario("paper-b").with_time(t_final=1.0, dt=0.1, method="rk4")
def ds(s, h):
    return k * (s - h * h) / (s * s)
def value(s, h):
    return k * (np.log(s / (h * h)) + h * h / s - 1.0)
protocol = dataclasses.replace(sc.protocol, kernel=UserKernel(value, ds))
sc = dataclasses.replace(sc, protocol=protocol)
rc, rn = fs.simulate(sc), fs.simulate(sc, backend="numpy")
diff = float(np.abs(rc.x - rn.x).max())
print(rc.stats["backend"], rc.stats["compiled"], diff, float(rc.x[-1, 0, 0]))
"""


def test_a_second_process_loads_the_cache_and_runs_its_own_kernel():
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    seen = []
    for k in ("1.0", "3.0", "1.0"):
        out = subprocess.run(
            [sys.executable, "-c", _CHILD, k], env=env, capture_output=True, text=True, timeout=600
        )
        assert out.returncode == 0, out.stderr
        backend, compiled, diff, x_end = out.stdout.split()
        assert backend == "numba" and float(diff) <= 1e-10
        seen.append((compiled, float(x_end)))
    # The later processes load the kernels the first one compiled or loaded, ...
    assert seen[1][0] == seen[2][0] == "loaded"
    # ... and each runs its own kernel: a stronger one moves the agents elsewhere.
    assert seen[0][1] == seen[2][1] != seen[1][1]
