"""The compiled rival laws (backends/rivals.py) against their numpy twins.

Linear consensus and Olfati-Saber, every option of ``PROTOCOL_OPTIONS``, both pair
modes, with and without the reference term, d = 2 and 3: the right-hand side, the terms
in the workspace slots of ``TERM_SLOTS``, the energy ``V``, whole rk4 and dopri5 runs on
``saturated-crossing`` without its saturation, and the coincidence event these laws
carry. Each scalar law has its twin test. The first run compiles the rival kernels into
the dense engine (a minute or two on two cores); numba's cache makes later runs fast.
"""

from __future__ import annotations

import numpy as np
import pytest

from formsim import load_scenario, simulate
from formsim.backends import _shared as S
from formsim.backends import compiled_supported, select_backend
from formsim.backends import dense as C
from formsim.backends import rivals as R
from formsim.dynamics import ClosedLoop
from formsim.integrate import solve
from formsim.integrate.driver import output_grid
from formsim.protocols import olfati_saber as osb
from formsim.protocols.build import PROTOCOL_OPTIONS, build_protocol
from formsim.scenario import scenario_from_dict

RIVALS = ("linear-consensus", "olfati-saber")

# Every option of each rival set away from its default (the derived ones given).
OPTIONS = {
    "linear-consensus": {"k_p": 0.7, "k_v": 3.1},
    "olfati-saber": {
        "d": 3.5,
        "ratio": 1.4,
        "beta_ratio": 0.8,
        "eps": 0.2,
        "a": 4.0,
        "b": 6.0,
        "h_alpha": 0.3,
        "h_beta": 0.8,
        "c1_alpha": 2.0,
        "c1_beta": 15.0,
        "c1_gamma": 4.0,
        "c2_alpha": 1.5,
        "c2_beta": 6.0,
        "c2_gamma": 3.0,
    },
}


def test_the_options_cover_protocol_options():
    for name in RIVALS:
        assert set(OPTIONS[name]) == set(PROTOCOL_OPTIONS[name])


def _state(sc) -> np.ndarray:
    return np.concatenate([sc.positions.ravel(), sc.velocities.ravel()])


def _crossing(name, options=False, reference="schedule", pairs="all", obstacles=True, **time):
    """``saturated-crossing`` without its saturation, under the rival ``name``."""
    d = load_scenario("saturated-crossing").to_dict()
    d.pop("actuator", None)
    d["protocol"]["name"] = name
    d["formation"]["pairs"] = pairs
    if options:
        d["protocol"][name] = dict(OPTIONS[name])
    if reference is None:
        d.pop("reference")
    elif reference == "constant":
        d["reference"] = {"velocity": [1.5, 0.8], "gain": 1.5, "agents": [0, 2]}
    if not obstacles:
        d.pop("obstacles")
    if time:
        d["time"] = {**d["time"], **time}
    return scenario_from_dict(d)


def _tetra(name, options=False, schedule=True):
    """3-D: a tetrahedron on a directed ring with a reference schedule (or a constant
    reference) and an obstacle."""
    d = {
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
        "formation": {"shape": "tetrahedron", "side": 3.0, "pairs": "graph"},
        "obstacles": [{"center": [4.0, 1.0, 0.5], "radius": 0.5, "detection_radius": 2.5}],
        "reference": {
            "velocity": [[1.0, 0.0, 0.0], [0.0, 2.0, 0.5], [0.5, 0.5, 0.5]],
            "times": [0.5, 1.2, 2.0],
            "gain": 2.0,
            "agents": [0, 2],
        },
        "protocol": {"name": name},
    }
    if options:
        d["protocol"][name] = dict(OPTIONS[name])
    if not schedule:
        d["reference"] = {"velocity": [1.0, 0.5, 0.25], "gain": 2.0, "agents": [0, 2]}
    return scenario_from_dict(d)


CASES = {
    "paper": lambda: _crossing("paper"),  # TERM_SLOTS of the paper's law, for the series
    "lc": lambda: _crossing("linear-consensus"),
    "lc-options-graph-noref": lambda: _crossing(
        "linear-consensus", options=True, reference=None, pairs="graph"
    ),
    "lc-constant-ref": lambda: _crossing("linear-consensus", reference="constant"),
    "lc-3d": lambda: _tetra("linear-consensus", options=True),
    "os": lambda: _crossing("olfati-saber"),
    "os-options-graph-noref": lambda: _crossing(
        "olfati-saber", options=True, reference=None, pairs="graph"
    ),
    "os-constant-ref": lambda: _crossing("olfati-saber", reference="constant"),
    "os-no-obstacles": lambda: _crossing("olfati-saber", obstacles=False),
    "os-3d": lambda: _tetra("olfati-saber"),
    "os-3d-options": lambda: _tetra("olfati-saber", options=True),
}


def _states(sc, k, rng):
    """``k`` states around the start, the second half around ``obstacles[0]`` (inside
    its detection radius and the β-range), flat ``(k, 2 n d)``."""
    x = sc.positions + 0.8 * rng.standard_normal((k,) + sc.positions.shape)
    v = sc.velocities + rng.standard_normal((k,) + sc.velocities.shape)
    if len(sc.obstacles):
        o = sc.obstacles[0]
        near = rng.standard_normal((k // 2,) + sc.positions.shape)
        near /= np.linalg.norm(near, axis=-1, keepdims=True)
        gap = rng.uniform(0.05, 1.5, near.shape[:-1] + (1,))
        x[k - k // 2 :] = o.center + (o.radius + gap) * near
    return np.concatenate([x.reshape(k, -1), v.reshape(k, -1)], axis=1)


# -- support --------------------------------------------------------------------


def test_rivals_are_compiled_and_auto_picks_numba():
    for name in RIVALS:
        sc = _crossing(name)
        assert compiled_supported(sc) is None
        assert select_backend(sc, "auto") == "numba"
        assert C.params_from_scenario(sc).law == C.LAW_CODES[name]
        assert compiled_supported(sc.replace_protocol(f"{name}+cbf")) is None  # +cbf compiled
    # A saturated rival is compiled too: the law, then the saturation post-pass.
    sat = load_scenario("saturated-crossing").replace_protocol("olfati-saber")
    assert compiled_supported(sat) is None
    p = C.params_from_scenario(sat)
    assert p.law == C.LAW_CODES["olfati-saber"] and p.sat_mode != 0
    assert C.params_from_scenario(_crossing("linear-consensus").replace_protocol("paper+cbf")).cbf


def test_a_saturated_rival_compiled_equals_numpy():
    # Fixed steps: the kinks of the saturation cannot shift an adaptive step sequence.
    over = {"time.t_final": 4.0, "time.method": "rk4", "time.dt": 0.01}
    sc = load_scenario("saturated-crossing", overrides=over)
    for name in RIVALS:
        run = sc.replace_protocol(name)
        a = simulate(run, backend="numba")
        b = simulate(run, backend="numpy")
        assert a.stats["backend"] == "numba" and a.status == b.status
        # The saturation bites: the nominal input exceeds u_max, the applied one does not.
        assert np.linalg.norm(b.u_nominal, axis=-1).max() > sc.actuator.u_max
        assert np.linalg.norm(a.u, axis=-1).max() <= sc.actuator.u_max * (1 + 1e-12)
        scale = max(1.0, float(np.abs(b.x).max()))
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-10 * max(1.0, np.abs(b.u).max()))


def test_paper_params_keep_the_rival_fields_empty():
    p = C.params_from_scenario(load_scenario("paper-b"))
    assert p.law == C.LAW_PAPER and not p.has_coincide_event
    assert p.lc_L.size == p.os_k.size == p.os_tk.size == 0
    ws = C._workspace(p)
    assert ws[S.WS_U].size == ws[S.WS_W].size == 0


def test_coincide_event_flag_follows_closed_loop():
    for name in RIVALS:
        sc = _crossing(name)
        assert C.params_from_scenario(sc).has_coincide_event
        assert [e.name for e in ClosedLoop(sc).events()] == ["obstacle", "agents"]
        d = sc.to_dict()
        d["events"] = {"collision_distance": 0.5}
        p = C.params_from_scenario(scenario_from_dict(d))
        assert p.has_agent_event and not p.has_coincide_event


# -- right-hand side and terms --------------------------------------------------


@pytest.mark.parametrize("case", sorted(CASES))
def test_rhs_and_term_slots_match_the_numpy_twin(case):
    sc = CASES[case]()
    p = C.params_from_scenario(sc)
    loop = ClosedLoop(sc)
    protocol = loop.protocol
    names = [term.name for term in protocol.terms]
    slots = dict(C.TERM_SLOTS[p.law])
    assert set(names) <= set(slots)
    rng = np.random.default_rng(11)
    beta_seen = False
    for t, y in zip((0.0, 0.7, 2.6, 16.0, 40.0, 90.0), _states(sc, 6, rng), strict=True):
        ws, out = C._workspace(p), np.empty_like(y)
        C._rhs_ws(t, y, p, ws, out)
        want = loop(t, y)
        np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
        x, v = loop.unpack(y)
        terms = protocol.control_terms(x, v, t)
        for name in names:
            got = ws[slots[name]]
            if name == "formation":
                got = -got.T
            elif name in ("velocity", "obstacle"):
                got = -got
            elif name == "reference":
                got = -p.ref_gain * (v - got[0]) * p.ref_mask[:, None]
            np.testing.assert_allclose(
                got, terms[name], rtol=1e-12, atol=1e-12 * np.abs(terms[name]).max(), err_msg=name
            )
        if p.law == C.LAW_OLFATI_SABER and len(sc.obstacles):
            beta_seen |= bool(np.abs(protocol.terms[0]._beta(x, v)).max() > 0)
    assert beta_seen or p.law != C.LAW_OLFATI_SABER or not len(sc.obstacles)


def _swarm(name):
    """40 agents on a ring: the thread chunks split the agents unevenly."""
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
            "formation": {"shape": "grid", "side": 2.0},
            "obstacles": [{"center": [5.0, 3.0], "radius": 0.5, "detection_radius": 4.0}],
            "reference": {"velocity": [0.5, 0.2], "gain": 1.0, "agents": [0]},
            "protocol": {"name": name},
        }
    )


@pytest.mark.parametrize("name", RIVALS)
def test_rhs_threads_bit_identical(name):
    sc = _swarm(name)
    p = C.params_from_scenario(sc)
    y = _states(sc, 2, np.random.default_rng(1))[1]
    serial = C.rhs(y, p, t=0.3)
    for chunks in (2, 3, 7):
        np.testing.assert_array_equal(C.rhs(y, p, t=0.3, nchunks=chunks), serial)
    want = ClosedLoop(sc)(0.3, y)
    np.testing.assert_allclose(serial, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


# -- the energy V ----------------------------------------------------------------


@pytest.mark.parametrize(
    "case", ["lc", "lc-options-graph-noref", "lc-3d", "os", "os-options-graph-noref", "os-3d"]
)
@pytest.mark.parametrize("kernel", ["log-inverse-square", "log-inverse"])
def test_compiled_lyapunov_matches_numpy(case, kernel):
    sc = CASES[case]()
    if kernel != sc.protocol.kernel:
        d = sc.to_dict()
        d["protocol"]["kernel"] = kernel
        sc = scenario_from_dict(d)
    p = C.params_from_scenario(sc)
    loop = ClosedLoop(sc)
    Y = _states(sc, 8, np.random.default_rng(5))
    x, v = loop.unpack(Y)
    want = loop.protocol.lyapunov(x, v)
    got = R.lyapunov(Y, p)
    fin = np.isfinite(want)
    assert fin.sum() >= 4
    np.testing.assert_array_equal(np.isfinite(got), fin)
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-10, atol=0)
    assert R.lyapunov(Y[0], p).shape == ()


# -- whole runs ------------------------------------------------------------------


def _pair(sc, method, dt, t_final, y0=None):
    y0 = _state(sc) if y0 is None else y0
    t_eval = output_grid(t_final, dt)
    loop_c, loop_n = ClosedLoop(sc), ClosedLoop(sc)
    comp = C.solve_compiled(sc, t_eval, y0, method, 1e-8, 1e-8, dt, loop=loop_c)
    ref = solve(loop_n, t_eval, y0, method, rtol=1e-8, atol=1e-8, dt=dt, events=loop_n.events())
    return comp, ref


def _assert_same_run(comp, ref, tol=1e-10):
    assert (comp.status, comp.message) == (ref.status, ref.message)
    assert (comp.nfev, comp.nsteps, comp.nrejected) == (ref.nfev, ref.nsteps, ref.nrejected)
    assert comp.scan_capped == ref.scan_capped
    np.testing.assert_array_equal(comp.t, ref.t)
    np.testing.assert_allclose(comp.y, ref.y, rtol=0, atol=tol)
    assert (comp.event is None) == (ref.event is None)
    if ref.event is not None:
        assert comp.event.name == ref.event.name
        assert comp.event.t == pytest.approx(ref.event.t, abs=tol, rel=0)


# Horizons. rk4 takes no step decisions: its runs agree over the whole 60 s of the
# crossing (measured: 0 and 6e-14 m). dopri5 runs are touchy at the kinks of a reference
# schedule, for any two evaluations that differ by rounding: the numpy reference against
# itself, one coordinate of y0 moved by one ulp, parts by 1e-10 m at the tetrahedron's
# knot t = 2 s (both rivals, measured), and started next to obstacles[0] the crossing's
# runs (the paper protocol's too) part by 1e-6 m within 8 s, a step decision flipped.
# Without the schedule the tetrahedron under linear consensus still has a touchy moment,
# at t = 2.49 s: there the ulp-moved reference parts by 5e-12 m, the compiled run by
# 2e-10 m (from 2e-13 m at 1.5 s). So the dopri5 runs here are the first 10 s of the
# crossing, a start next to obstacles[0] and the first 2.2 s of the tetrahedron, those
# two without a schedule. Since dopri5's first step no longer is the output interval
# (the standard estimate: the minima must not depend on dt), the step that straddles the
# crossing's first knot (t = 3 s) flips for Olfati-Saber (2e-9 m after it, measured), so
# the crossing's dopri5 runs stop just before it.


@pytest.mark.parametrize("name", RIVALS)
@pytest.mark.parametrize("method, t_final", [("rk4", 30.0), ("dopri5", 2.9)])
def test_crossing_runs_match(name, method, t_final):
    comp, ref = _pair(_crossing(name), method, 0.01, t_final)
    assert ref.status == "ok" and ref.y.shape[0] == int(round(t_final / 0.01)) + 1
    _assert_same_run(comp, ref)


@pytest.mark.parametrize("name", RIVALS)
def test_start_at_the_obstacle_runs_match(name):
    sc = _crossing(name, reference=None)
    sc = sc.with_state(sc.positions + np.array([19.0, 9.0]), sc.velocities)  # inside R_0
    comp, ref = _pair(sc, "dopri5", 0.01, 8.0)
    assert ref.status == "ok"
    _assert_same_run(comp, ref)


@pytest.mark.parametrize("case", ["lc-options-graph-noref", "os-options-graph-noref"])
def test_crossing_runs_with_options_match(case):
    _assert_same_run(*_pair(CASES[case](), "dopri5", 0.05, 15.0))


@pytest.mark.parametrize("name", RIVALS)
@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_3d_runs_match(name, method):
    rk4 = method == "rk4"
    _assert_same_run(*_pair(_tetra(name, schedule=rk4), method, 0.01, 3.0 if rk4 else 2.2))


def test_coincident_agents_end_the_run_as_in_the_reference():
    # Olfati-Saber's α-term is bounded: agents 0 and 1 started at one point with one
    # velocity feel the same input and stay together; ClosedLoop's coincidence event
    # (no collision distance) fires at once, on both engines, with the same words.
    sc = _crossing("olfati-saber", obstacles=False)
    y0 = _state(sc)
    n, dim = sc.n, sc.dim
    y0[dim : 2 * dim] = y0[:dim]
    y0[n * dim + dim : n * dim + 2 * dim] = y0[n * dim : n * dim + dim]
    for method in ("rk4", "dopri5"):
        comp, ref = _pair(sc, method, 0.1, 2.0, y0=y0)
        assert ref.status == "event" and "coincide" in ref.message
        _assert_same_run(comp, ref, tol=0.0)


@pytest.mark.parametrize("name", RIVALS)
def test_simulate_auto_runs_the_rival_on_numba(name):
    sc = _crossing(name, t_final=2.9)  # before the first knot (see the runs above)
    fast = simulate(sc)
    slow = simulate(sc, backend="numpy")
    assert fast.stats["backend"] == "numba" and slow.stats["backend"] == "numpy"
    assert fast.status == slow.status
    np.testing.assert_allclose(fast.x, slow.x, rtol=0, atol=1e-10)
    np.testing.assert_allclose(fast.v, slow.v, rtol=0, atol=1e-10)


# -- one twin test per scalar law -----------------------------------------------


def _close(got, want):
    np.testing.assert_allclose(got, want, rtol=4e-16, atol=1e-300)


def _map(fn, *cols):
    return np.array([fn(*row) for row in zip(*cols, strict=True)])


def test_scalar_sigma_norm_twin():
    rng = np.random.default_rng(0)
    z, eps = rng.normal(0, 3, (300, 3)), rng.uniform(0.01, 1.0, 300)
    got = _map(R._sigma_norm, (z * z).sum(-1), eps)
    _close(got, [osb.sigma_norm(zi, e) for zi, e in zip(z, eps, strict=True)])


def test_scalar_bump_twin():
    rng = np.random.default_rng(1)
    z = np.concatenate([rng.uniform(-0.5, 1.5, 400), [0.0, 0.2, 1.0, -0.0, np.nan, np.inf]])
    for h in (0.0, 0.2, 0.9):
        got = _map(lambda zi, h=h: R._bump(zi, h), z)
        with np.errstate(invalid="ignore"):  # cos(inf) in the ramp, masked out
            want = osb.bump(z, h)
        _close(got, want)


def test_scalar_sigma1_twin():
    z = np.random.default_rng(2).normal(0, 10, 300)
    _close(_map(R._sigma1, z), osb._sigma1(z))


def test_scalar_phi_twin():
    rng = np.random.default_rng(3)
    z, a, b = rng.normal(0, 5, 300), rng.uniform(0.5, 8, 300), rng.uniform(0.5, 8, 300)
    c = np.abs(a - b) / np.sqrt(4.0 * a * b)
    got = _map(R._phi, z, a, b, c)
    _close(got, [osb.phi(*row) for row in zip(z, a, b, strict=True)])


def _os_term_and_constants():
    sc = _crossing("olfati-saber", options=True)
    return build_protocol(sc).terms[0], C.params_from_scenario(sc).os_k


def test_scalar_phi_alpha_twin():
    term, k = _os_term_and_constants()
    z = np.random.default_rng(4).uniform(-1.0, 1.3 * term.r_alpha, 400)
    _close(_map(lambda zi: R._phi_alpha(zi, k), z), term.phi_alpha(z))


def test_scalar_phi_beta_twin():
    term, k = _os_term_and_constants()
    z = np.random.default_rng(5).uniform(-1.0, 1.3 * term.d_beta, 400)
    _close(_map(lambda zi: R._phi_beta(zi, k), z), term.phi_beta(z))


def test_scalar_reference_displacement_twin():
    ref = build_protocol(_crossing("paper")).reference
    tk, vk, cum, slope = ref.displacement_knots()
    t = np.concatenate([np.random.default_rng(6).uniform(-2.0, 45.0, 300), ref.times, [0.0]])
    want = ref.reference_displacement(t)
    for k in range(2):
        got = _map(lambda ti, k=k: R._ref_displacement(ti, tk, vk, cum, slope, k), t)
        _close(got, want[:, k])


@pytest.mark.parametrize("name", ["log-inverse-square", "log-inverse"])
def test_scalar_kernel_value_twin(name):
    from formsim.model.potentials import KERNEL_CODES, KERNELS

    rng = np.random.default_rng(7)
    s, h = rng.uniform(0.01, 30.0, 300), rng.uniform(0.5, 5.0, 300)
    got = _map(lambda si, hi: R._kernel_value(KERNEL_CODES[name], si, hi), s, h)
    _close(got, KERNELS[name]().value(s, h))


def test_scalar_obstacle_potential_twin():
    from formsim.model.potentials import obstacle_potential

    rng = np.random.default_rng(8)
    r, big_r = rng.uniform(0.5, 2.0, 300), rng.uniform(2.5, 5.0, 300)
    q = np.concatenate([rng.uniform(0.0, 30.0, 297), [np.nan, 0.25, 9.0]])
    r[-2], big_r[-1] = 0.5, 3.0  # on the surface and on the detection sphere
    got = _map(lambda qi, ri, Ri: R._obstacle_potential(2.5, ri * ri, Ri * Ri, qi), q, r, big_r)
    want = obstacle_potential(q, r, big_r, 2.5)
    np.testing.assert_array_equal(np.isfinite(got), np.isfinite(want))
    fin = np.isfinite(want)
    _close(got[fin], want[fin])


@pytest.mark.parametrize("name", RIVALS)
def test_batch_equals_single_runs_bit_for_bit(name):
    sc = _crossing(name)
    rng = np.random.default_rng(2)
    Y0 = _state(sc) + 0.2 * rng.standard_normal((3, 16))
    t_eval = output_grid(3.0, 0.01)
    full = C.solve_batch_compiled(sc, t_eval, Y0, "dopri5", dt=0.01, keep_every=1)
    for b in range(len(Y0)):
        one = C.solve_compiled(sc, t_eval, Y0[b], "dopri5", dt=0.01)
        np.testing.assert_array_equal(full.solution(b).y, one.y)
        assert full.solution(b).nfev == one.nfev


def test_a_rival_batch_from_other_starts_equals_looped_simulate():
    """The rivals' constants depend on the initial state (the γ-agent, the aligned
    offsets): each run of a batch gets its own, as :func:`simulate` gives it."""
    from formsim import simulate_batch

    sc = load_scenario("saturated-crossing", overrides={"time.t_final": 2.0, "time.method": "rk4"})
    rng = np.random.default_rng(np.random.SeedSequence(21))
    x0 = sc.positions + rng.normal(scale=0.5, size=(3, sc.n, sc.dim))
    v0 = sc.velocities + rng.normal(scale=0.2, size=(3, sc.n, sc.dim))
    for name in RIVALS:
        run = sc.replace_protocol(name)
        batch = simulate_batch(run, x0, v0)
        for k in range(3):
            r = simulate(run.with_state(x0[k], v0[k]))
            assert r.stats["backend"] == "numba"
            final = r.event.x if r.event is not None else r.x[-1]
            np.testing.assert_array_equal(batch.x_final[k], final)
            assert batch.metrics["formation_error"][k] == r.metrics["formation_error"]
