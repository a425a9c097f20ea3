"""Integrators: convergence orders, adaptive error control, dense output, events, failures."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm

from formsim.integrate import RK4, DormandPrince, Event, output_grid, solve

# A damped, coupled pair of oscillators y' = M y (exact solution via expm).
M = np.array(
    [
        [0.0, 1.0, 0.0, 0.0],
        [-4.0, -0.3, 0.5, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.5, 0.0, -9.0, -0.2],
    ]
)
Y0 = np.array([1.0, 0.0, -0.5, 1.0])
T = 2.0


def linear(t, y):
    return M @ y


def exact(t) -> np.ndarray:
    return np.array([expm(M * tk) @ Y0 for tk in np.atleast_1d(t)])


def fitted_order(method: str, steps, **kw) -> tuple[float, list[float]]:
    errs, hs = [], []
    y_end = exact(T)[0]
    for n in steps:
        h = T / n
        sol = solve(linear, h * np.arange(n + 1), Y0, method, dt=h, **kw)
        assert sol.status == "ok" and sol.nsteps == n
        errs.append(np.abs(sol.y[-1] - y_end).max())
        hs.append(h)
    return float(np.polyfit(np.log(hs), np.log(errs), 1)[0]), errs


def test_rk4_convergence_order():
    slope, errs = fitted_order("rk4", (10, 20, 40, 80))
    assert slope == pytest.approx(4.0, abs=0.2)
    assert errs[-1] < 1e-5


def test_dopri5_fixed_step_convergence_order():
    slope, errs = fitted_order("dopri5", (20, 40, 80, 160), adaptive=False)
    assert slope == pytest.approx(5.0, abs=0.3)
    assert errs[-1] < 1e-9


def test_fixed_step_cost_and_grid():
    n = 40
    h = T / n
    rk4 = solve(linear, h * np.arange(n + 1), Y0, "rk4", dt=h)
    dp = solve(linear, h * np.arange(n + 1), Y0, "dopri5", dt=h, adaptive=False)
    # RK4: 4 evaluations a step; DP5 (FSAL): 6 a step; plus the initial evaluation.
    assert rk4.nfev == 1 + 4 * n and dp.nfev == 1 + 6 * n
    assert np.array_equal(rk4.t, h * np.arange(n + 1)) and rk4.nrejected == 0


def test_rk4_single_step_is_classical_rk4():
    h, y = 0.1, Y0.copy()
    k1 = M @ y
    k2 = M @ (y + h / 2 * k1)
    k3 = M @ (y + h / 2 * k2)
    k4 = M @ (y + h * k3)
    expect = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    st = RK4(linear, 0.0, y, 1.0, dt=h)
    st.step()
    assert st.t == pytest.approx(h) and np.allclose(st.y, expect, rtol=1e-15, atol=1e-16)


@pytest.mark.parametrize("tol", [1e-6, 1e-9, 1e-12])
def test_dopri5_adaptive_meets_tolerance_within_budget(tol):
    t_eval = np.linspace(0.0, T, 5)
    sol = solve(linear, t_eval, Y0, "dopri5", rtol=tol, atol=tol)
    assert sol.status == "ok"
    ref = exact(t_eval)
    scaled = np.abs(sol.y - ref) / (tol + tol * np.abs(ref))
    assert scaled.max() < 5.0
    # Cost budget: DP5 work grows like tol^(-1/5); scipy's RK45 needs 134, 512 and
    # 2012 evaluations here.
    budget = {1e-6: 200, 1e-9: 700, 1e-12: 2600}[tol]
    assert sol.nfev <= budget
    # FSAL: six evaluations per attempted step, plus the start and the first-step probe.
    assert sol.nfev <= 2 + 6 * (sol.nsteps + sol.nrejected)


def test_dopri5_adaptive_error_falls_with_tolerance():
    errs = []
    for tol in (1e-5, 1e-7, 1e-9, 1e-11):
        sol = solve(linear, np.array([0.0, T]), Y0, "dopri5", rtol=tol, atol=tol)
        errs.append(np.abs(sol.y[-1] - exact(T)[0]).max())
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False))
    assert errs[-1] < 1e-10


def test_dopri5_dense_output_between_steps():
    tol = 1e-8
    t_eval = np.linspace(0.0, T, 801)
    sol = solve(linear, t_eval, Y0, "dopri5", rtol=tol, atol=tol)
    assert sol.status == "ok" and sol.nsteps < 100  # many outputs per step
    ref = exact(t_eval)
    scaled = np.abs(sol.y - ref) / (tol + tol * np.abs(ref))
    assert scaled.max() < 5.0
    assert np.array_equal(sol.t, t_eval)


def test_dopri5_dense_output_is_fourth_order_within_a_step():
    # The continuous extension has local error O(h^5): halving h cuts it ~32x.
    errs = []
    for h in (0.2, 0.1, 0.05):
        st = DormandPrince(linear, 0.0, Y0, 10.0, dt=h, adaptive=False)
        st.step()
        dense = st.dense_output()
        assert np.allclose(dense(0.0), Y0, rtol=0, atol=1e-15)
        assert np.allclose(dense(h), st.y, rtol=0, atol=1e-14)
        thetas = np.linspace(0.1, 0.9, 9) * h
        errs.append(max(np.abs(dense(t) - exact(t)[0]).max() for t in thetas))
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 4.5)


def test_rk4_hermite_dense_output():
    h = 0.1
    st = RK4(linear, 0.0, Y0, 1.0, dt=h)
    st.step()
    dense = st.dense_output()
    assert np.allclose(dense(0.0), Y0, atol=1e-15) and np.allclose(dense(h), st.y, atol=1e-15)
    assert np.abs(dense(h / 2) - exact(h / 2)[0]).max() < 1e-4


def test_scipy_method_agrees_with_dopri5():
    t_eval = np.linspace(0.0, T, 11)
    ours = solve(linear, t_eval, Y0, "dopri5", rtol=1e-11, atol=1e-11)
    theirs = solve(linear, t_eval, Y0, "scipy:DOP853", rtol=1e-11, atol=1e-11)
    assert ours.status == theirs.status == "ok"
    assert np.abs(ours.y - theirs.y).max() < 1e-9
    assert np.abs(theirs.y - exact(t_eval)).max() < 1e-9


def test_unknown_methods_and_missing_dt():
    with pytest.raises(ValueError, match="unknown method 'euler'"):
        solve(linear, np.array([0.0, 1.0]), Y0, "euler")
    with pytest.raises(ValueError, match="unknown scipy method 'Nope'"):
        solve(linear, np.array([0.0, 1.0]), Y0, "scipy:Nope")
    with pytest.raises(ValueError, match="a fixed-step run needs dt"):
        solve(linear, np.array([0.0, 1.0]), Y0, "rk4")
    with pytest.raises(ValueError, match="RK4 has no error estimator"):
        RK4(linear, 0.0, Y0, 1.0, dt=0.1, adaptive=True)


def test_output_grid():
    assert np.allclose(output_grid(1.0, 0.25), [0, 0.25, 0.5, 0.75, 1.0])
    g = output_grid(1.0, 0.3)
    assert np.allclose(g, [0, 0.3, 0.6, 0.9, 1.0]) and g[-1] == 1.0
    g = output_grid(30.0, 0.01)
    assert g.size == 3001 and g[-1] == 30.0


# -- events and failures ---------------------------------------------------


def _threshold_event(level: float) -> Event:
    return Event("low", lambda t, y: y[0] - level, lambda t, y: f"y0 reached {level} at t={t}")


@pytest.mark.parametrize(
    "method, kw",
    [
        ("dopri5", {"rtol": 1e-12, "atol": 1e-12}),
        ("scipy:DOP853", {"rtol": 1e-12, "atol": 1e-12}),
        ("rk4", {"dt": 1e-3}),
    ],
)
def test_event_located_on_exact_solution(method, kw):
    # y0(t) = cos(t) for y'' = -y: the event y0 = 0.5 happens at t = pi/3.
    fun = lambda t, y: np.array([y[1], -y[0]])  # noqa: E731
    t_eval = output_grid(3.0, 0.1)
    sol = solve(fun, t_eval, np.array([1.0, 0.0]), method, events=[_threshold_event(0.5)], **kw)
    assert sol.status == "event" and sol.event.name == "low"
    assert sol.event.t == pytest.approx(np.pi / 3, abs=1e-9)
    assert sol.event.y[0] == pytest.approx(0.5, abs=1e-9)
    assert "y0 reached 0.5" in sol.message
    # Only samples strictly before the event are stored.
    assert sol.t[-1] < sol.event.t and sol.t.size == int(np.floor(sol.event.t / 0.1)) + 1
    assert np.isfinite(sol.y).all()


def test_event_inside_one_step_is_found_by_probes():
    # g dips below zero and back within one long step: the interior probes catch it.
    fun = lambda t, y: np.array([1.0])  # noqa: E731  y = t
    ev = Event("dip", lambda t, y: (y[0] - 0.5) ** 2 - 0.01, lambda t, y: "dip")
    sol = solve(fun, np.array([0.0, 1.0]), np.array([0.0]), "rk4", dt=1.0, events=[ev])
    assert sol.status == "event"
    assert sol.event.t == pytest.approx(0.4, abs=1e-12)


def _grazing(dip: bool):
    """y = t over one rk4 step of 1 s; g = (y - 0.5)² + 1e-12 grazes 0 at t = 0.5 (the
    rate-bound scan cannot prove it positive near there), and with ``dip`` also falls
    below 0 from t = (3 - sqrt(2.4)) / 2 on, which the probe at 0.75 sees."""
    rates = [0]

    def g(t, y):
        return (y[0] - 0.5) ** 2 + 1e-12 - (2.0 * max(0.0, y[0] - 0.7) if dip else 0.0)

    def rate(t, y):  # |dg/dt| <= 2 |t - 0.5| + 2 <= 3 on [0, 1]
        rates[0] += 1
        return 3.0

    ev = Event("graze", g, lambda t, y: "graze", rate)
    fun = lambda t, y: np.array([1.0])  # noqa: E731
    return solve(fun, np.array([0.0, 1.0]), np.array([0.0]), "rk4", dt=1.0, events=[ev]), rates


def test_grazing_scan_is_bounded_per_step_and_reported():
    from formsim.integrate.driver import SCAN_BUDGET

    sol, rates = _grazing(dip=False)
    assert sol.status == "ok" and sol.scan_capped == 1
    assert rates[0] == 3 * SCAN_BUDGET  # three rates per midpoint checked, no more


def test_grazing_scan_out_of_budget_still_sees_a_probed_crossing():
    sol, _ = _grazing(dip=True)
    assert sol.status == "event" and sol.scan_capped == 1
    assert sol.event.t == pytest.approx((3 - np.sqrt(2.4)) / 2, abs=1e-12)


def test_nonfinite_fixed_step_fails_cleanly():
    # y = 2t until the right-hand side turns infinite at y = 0.95 (t = 0.475).
    def fun(t, y):
        return np.where(y < 0.95, np.array([2.0]), np.inf)

    sol = solve(fun, output_grid(1.0, 0.1), np.array([0.0]), "rk4", dt=0.1)
    assert sol.status == "failed"
    assert "non-finite state in the fixed step from t=0.4" in sol.message
    assert np.isfinite(sol.y).all() and sol.t[-1] == pytest.approx(0.4)


def test_nonfinite_adaptive_fails_cleanly():
    def fun(t, y):
        return np.where(y < 0.95, np.array([2.0]), np.inf)

    sol = solve(fun, output_grid(1.0, 0.1), np.array([0.0]), "dopri5", dt=0.1)
    assert sol.status == "failed"
    assert "step size fell below" in sol.message
    assert np.isfinite(sol.y).all() and sol.t[-1] == pytest.approx(0.4)


def test_max_steps():
    sol = solve(linear, np.array([0.0, T]), Y0, "rk4", dt=0.01, max_steps=10)
    assert sol.status == "failed" and "gave up after 10 steps" in sol.message
    assert sol.nsteps == 10


# -- the fixed-step grid and the outcomes table ----------------------------


@pytest.mark.parametrize(
    "t_final, dt", [(1.0, 0.3), (30.0, 0.01), (0.3, 0.1), (1.0, 1 / 3), (7.0, 0.7), (0.337, 0.01)]
)
def test_fixed_step_grid_is_one_rule(t_final, dt):
    """output_grid, the RK4 stepper's step ends and fixed_step_count agree exactly."""
    from formsim.integrate.rk import LAST_STEP_SLACK, fixed_step_count, fixed_step_end

    n = fixed_step_count(t_final, dt)
    ends = [fixed_step_end(0.0, k, dt, t_final) for k in range(n + 1)]
    np.testing.assert_array_equal(output_grid(t_final, dt), ends)
    assert ends[-1] == t_final and t_final - ends[-2] > LAST_STEP_SLACK * dt
    sol = solve(lambda t, y: -y, output_grid(t_final, dt), np.array([1.0]), "rk4", dt=dt)
    assert sol.nsteps == n and sol.t[-1] == t_final


def test_fixed_step_end_drops_a_sliver_of_a_last_step():
    from formsim.integrate.rk import fixed_step_count, fixed_step_end

    dt = 0.1
    assert fixed_step_end(0.0, 3, dt, 0.3 + 1e-12) == 0.3 + 1e-12  # within 1e-9 dt: the bound
    assert fixed_step_end(0.0, 3, dt, 0.3 + 1e-6) == 3 * dt  # beyond it: a short last step
    assert fixed_step_count(0.3 + 1e-12, dt) == 3 and fixed_step_count(0.3 + 1e-6, dt) == 4
    assert fixed_step_end(1.0, 5, dt, 9.0) == 1.0 + 5 * dt  # t0 + k dt, not a running sum


def test_outcomes_table():
    from formsim.integrate.outcomes import RESULT_STATUS, Outcome

    assert {o.status for o in Outcome} == {"ok", "event", "failed"}
    assert len({o.template for o in Outcome}) == len(Outcome)  # no aliased members
    assert {o.status: o.result_status for o in Outcome} == RESULT_STATUS
    fields = dict(t=0.5, t0=0.25, t1=0.75, agent=1, obstacle=2, i=3, j=4, radius=1.5)
    fields.update(distance=2.5, min_step=1e-15, max_steps=9, reason="why", capacity=4096)
    for o in Outcome:
        assert "{" not in o.message(**fields)
    assert Outcome.MAX_STEPS.message(max_steps=9, t=0.5) == "gave up after 9 steps at t=0.5 s"


def test_driver_messages_are_the_outcomes_messages():
    from formsim.integrate.outcomes import Outcome

    def fun(t, y):
        return np.where(y < 0.95, np.array([2.0]), np.inf)

    sol = solve(fun, output_grid(1.0, 0.1), np.array([0.0]), "rk4", dt=0.1)
    assert sol.message == Outcome.FIXED_STEP_NONFINITE.message(t0=0.4, t1=0.5)
    assert sol.status == Outcome.FIXED_STEP_NONFINITE.status
    sol = solve(linear, np.array([0.0, T]), Y0, "rk4", dt=0.01, max_steps=10)
    assert sol.message == Outcome.MAX_STEPS.message(max_steps=10, t=0.1)
    bad = solve(
        lambda t, y: np.array([np.inf]), np.array([0.0, 1.0]), np.array([1.0]), "rk4", dt=0.1
    )
    assert (bad.status, bad.message) == ("failed", Outcome.INITIAL_NONFINITE.message(t=0.0))
    ok = solve(linear, output_grid(T, 0.1), Y0, "rk4", dt=0.1)
    assert (ok.status, ok.message) == (Outcome.OK.status, Outcome.OK.message())
