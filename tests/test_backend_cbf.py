"""The CBF filter compiled into the dense right-hand side (backends/filters.py ``cbf_block``).

Against the numpy :class:`~formsim.dynamics.ClosedLoop` with its
:class:`~formsim.protocols.filters.CBFFilter`: right-hand sides on random states of the
``+cbf`` laws (the paper protocol and each rival, with and without the filter's ``u_max``),
infeasible ones included (agents rushing at an obstacle under the bound, coincident
agents), with the same infeasible / unsolved counts; whole rk4 runs with the same counts in
their metrics; the batch against the loop; the bound is the filter's alone.
"""

from __future__ import annotations

import numpy as np
import pytest

import formsim as fs
from formsim import load_scenario
from formsim.backends import compiled_supported, select_backend
from formsim.backends import dense as C
from formsim.backends.filters import CBF_COUNT_INFEASIBLE, CBF_COUNT_UNSOLVED, SAT_NONE
from formsim.dynamics import ClosedLoop
from formsim.scenario import scenario_from_dict

LAWS = ("paper+cbf", "linear-consensus+cbf", "olfati-saber+cbf")


def _crossing(name, bounded=True, **time):
    """``saturated-crossing`` under ``name``; ``bounded``: keep its ``u_max`` (the filter's)."""
    d = load_scenario("saturated-crossing").to_dict()
    d["protocol"]["name"] = name
    if not bounded:
        d.pop("actuator", None)
    d["time"] = {**d["time"], **time}
    return scenario_from_dict(d)


def _states(sc, rng, count):
    """Random states about obstacle 0, velocities towards it; every fifth has agents 0 and
    1 coincident (a pair row no input moves)."""
    ys = []
    for k in range(count):
        x = np.array([29.0, 16.0]) + rng.normal(scale=0.4, size=(sc.n, 2))
        v = rng.normal(scale=4.0, size=(sc.n, 2)) - np.array([6.0, 0.0])
        if k % 5 == 0:
            x[1], v[1] = x[0], v[0]
        ys.append(np.concatenate([x.ravel(), v.ravel()]))
    return ys


def test_compiled_supported_accepts_cbf():
    for name in LAWS:
        sc = _crossing(name)
        assert compiled_supported(sc) is None
        assert select_backend(sc, "auto") == "numba"


@pytest.mark.parametrize("bounded", [True, False])
def test_the_bound_is_the_filters_alone(bounded):
    sc = _crossing("paper+cbf", bounded)
    p = C.params_from_scenario(sc)
    f = ClosedLoop(sc).protocol
    assert p.cbf and p.sat_mode == SAT_NONE  # not saturated twice
    assert (p.cbf_margin, p.cbf_d_min, p.cbf_k0, p.cbf_k1) == (f.margin, f.d_min, f.k0, f.k1)
    assert p.cbf_u_max == (f.u_max if bounded else 0.0)
    assert not C.params_from_scenario(_crossing("paper")).cbf


@pytest.mark.parametrize("bounded", [True, False])
@pytest.mark.parametrize("name", LAWS)
def test_rhs_equals_closed_loop(name, bounded):
    sc = _crossing(name, bounded)
    p = C.params_from_scenario(sc)
    loop = ClosedLoop(sc)
    rng = np.random.default_rng(np.random.SeedSequence(41))
    ws = C._workspace(p)
    out = np.empty(2 * sc.n * sc.dim)
    for k, y in enumerate(_states(sc, rng, 30)):
        t = 0.3 * k
        C._rhs_ws(t, y, p, ws, out)
        want = loop(t, y)
        scale = max(1.0, float(np.abs(want).max()))
        np.testing.assert_allclose(out, want, rtol=0, atol=1e-10 * scale)
        # the threaded right-hand side: the same bits
        np.testing.assert_array_equal(C.rhs(y, p, t=t, nchunks=3), C.rhs(y, p, t=t))
    counts = ws[C.WS_CN]
    assert counts[CBF_COUNT_INFEASIBLE] == loop.protocol.infeasible
    assert loop.protocol.infeasible > 0 or not bounded  # the bound makes some infeasible
    assert counts[CBF_COUNT_UNSOLVED] == loop.protocol.unsolved


@pytest.mark.parametrize("name", LAWS)
def test_whole_runs_equal_numpy_with_the_same_counts(name):
    # A fast start at obstacle 0 (under the bound): the filter is infeasible on the way.
    sc = _crossing(name, True, t_final=6.0, method="rk4")
    x0 = sc.positions + np.array([20.0, 14.0])
    v0 = np.tile([3.0, 0.5], (sc.n, 1))
    sc = sc.with_state(x0, v0)
    a, b = fs.simulate(sc, backend="numba"), fs.simulate(sc, backend="numpy")
    assert a.stats["backend"] == "numba"
    assert (a.status, a.stats["nfev"]) == (b.status, b.stats["nfev"])
    assert a.t.shape == b.t.shape
    for key in ("x", "v", "u", "u_nominal", "lyapunov"):
        want, have = getattr(b, key), getattr(a, key)
        scale = max(1.0, float(np.abs(want).max()))
        if key == "u":  # the QP's answer inherits u_nominal's rounding (tests/test_qp.py)
            scale = max(scale, float(np.abs(b.u_nominal).max()))
        np.testing.assert_allclose(have, want, rtol=0, atol=1e-10 * scale, err_msg=key)
    for key in ("cbf_infeasible_evaluations", "cbf_infeasible_samples"):
        assert a.metrics[key] == b.metrics[key], key
    assert a.metrics.keys() == b.metrics.keys()


def test_counts_are_reported_when_infeasible():
    sc = _crossing("paper+cbf", True, t_final=3.0, method="rk4")
    sc = sc.with_state(sc.positions + np.array([18.0, 14.0]), np.tile([6.0, 0.0], (sc.n, 1)))
    a, b = fs.simulate(sc, backend="numba"), fs.simulate(sc, backend="numpy")
    assert a.metrics["cbf_infeasible_evaluations"] == b.metrics["cbf_infeasible_evaluations"]
    assert a.metrics["cbf_infeasible_samples"] == b.metrics["cbf_infeasible_samples"]
    assert a.metrics["cbf_infeasible_evaluations"] > 0


def test_batch_equals_loop():
    # paper+cbf: the rivals' parameters depend on the initial state (the Olfati-Saber
    # γ-agent's start, linear consensus's aligned offsets), which the batch does not redo
    sc = _crossing("paper+cbf", True, t_final=4.0, method="rk4")
    rng = np.random.default_rng(np.random.SeedSequence(43))
    b = 4
    x0 = sc.positions + np.array([18.0, 14.0]) + rng.normal(scale=0.5, size=(b, sc.n, 2))
    v0 = rng.normal(scale=1.0, size=(b, sc.n, 2)) + np.array([4.0, 0.0])
    batch = fs.simulate_batch(sc, x0, v0, block=3)
    for k in range(b):
        r = fs.simulate(sc.with_state(x0[k], v0[k]))
        assert (batch.status[k], batch.messages[k]) == (r.status, r.message)
        end = r.event
        np.testing.assert_array_equal(batch.x_final[k], end.x if end else r.x[-1])
        for key in ("cbf_infeasible_evaluations", "cbf_infeasible_samples", "control_effort"):
            want = np.array(np.nan if r.metrics[key] is None else r.metrics[key], dtype=float)
            np.testing.assert_array_equal(batch.metrics[key][k], want, err_msg=key)
