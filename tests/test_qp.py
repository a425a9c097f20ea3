"""The compiled QP solver (backends/qp.py) against quadprog, and the compiled CBF filter
against ``CBFFilter._filter``."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import quadprog

from formsim.backends import qp
from formsim.model.obstacles import Obstacle, ObstacleField
from formsim.protocols import CBFFilter
from formsim.protocols.build import build_protocol
from formsim.scenario import load_scenario

TOL = 1e-9  # relative to max(1, |x|)


def _quadprog(H, q, G, h):
    """quadprog's answer to ``min ½ xᵀHx + qᵀx, G x <= h`` (its form: ``Cᵀx >= b``), or
    None where it raises "constraints are inconsistent"."""
    try:
        if G.shape[0] == 0:
            return quadprog.solve_qp(H, -q)[0]
        return quadprog.solve_qp(H, -q, -G.T, -h)[0]
    except ValueError as exc:
        assert "constraints are inconsistent" in str(exc)
        return None


def _spd(rng, nv, identity):
    if identity:
        return np.eye(nv)
    a = rng.standard_normal((nv, nv))
    return a @ a.T / nv + rng.uniform(0.1, 1.0) * np.eye(nv)


def _problem(rng, kind):
    """One random QP ``(H, q, G, h, x_star)`` of the given kind (2-40 variables, 0-80 rows,
    a few more for the degenerate kind); ``x_star`` is the known minimiser, or None."""
    nv = int(rng.integers(2, 41))
    m = int(rng.integers(0, 81))
    H = _spd(rng, nv, identity=rng.random() < 0.4)
    G = rng.standard_normal((m, nv)) * rng.uniform(0.3, 3.0, size=(m, 1))
    if kind == "random":
        return H, rng.standard_normal(nv) * 3, G, rng.standard_normal(m) * 3, None
    # A known minimiser x*: rows active there (h = G x*) or slack, and q from the KKT
    # conditions H x* + q + Gᵀλ = 0 with λ >= 0 on some active rows (degenerate: many
    # active rows, more than nv, some with λ = 0).
    x_star = rng.standard_normal(nv)
    h = G @ x_star
    slack = rng.random(m) < 0.3
    h[slack] += rng.uniform(0.1, 2.0, slack.sum())
    lam = np.where(~slack & (rng.random(m) < 0.6), rng.uniform(0.0, 2.0, m), 0.0)
    if kind == "degenerate" and m:
        # duplicated rows, positive multiples, dependent combinations (consistent: they
        # are active at x* too, or slack), zero rows with h >= 0
        extra_g, extra_h = [], []
        for _ in range(int(rng.integers(1, 12))):
            pick = rng.integers(0, 4)
            if pick == 0:
                i = rng.integers(m)
                extra_g.append(G[i]), extra_h.append(h[i])
            elif pick == 1:
                i, c = rng.integers(m), rng.uniform(0.1, 5.0)
                extra_g.append(c * G[i]), extra_h.append(c * h[i])
            elif pick == 2:
                w = rng.uniform(0.0, 1.0, m) * (rng.random(m) < 0.3)
                extra_g.append(w @ G), extra_h.append(w @ h + rng.choice([0.0, 0.5]))
            else:
                extra_g.append(np.zeros(nv)), extra_h.append(rng.choice([0.0, 1.0]))
        G = np.vstack([G, extra_g])
        h = np.concatenate([h, extra_h])
        lam = np.concatenate([lam, np.zeros(len(extra_h))])
        order = rng.permutation(h.size)
        G, h, lam = G[order], h[order], lam[order]
    q = -H @ x_star - G.T @ lam
    if kind == "infeasible" and m:
        # a contradiction: g x <= c and -g x <= -c - gap (or a zero row with h < 0)
        i = rng.integers(m)
        if rng.random() < 0.8:
            alpha = rng.uniform(0.5, 2.0)  # -alpha g x <= -alpha c - gap: g x >= c + gap/alpha
            G = np.vstack([G, -alpha * G[i]])
            h = np.append(h, -alpha * h[i] - rng.uniform(0.1, 2.0))
        else:
            G = np.vstack([G, np.zeros(nv)])
            h = np.append(h, -rng.uniform(0.1, 1.0))
        return H, q, G, h, None
    return H, q, G, h, x_star


@pytest.mark.parametrize("kind", ["random", "active", "degenerate", "infeasible"])
def test_qp_matches_quadprog(kind):
    """Same minimiser as quadprog to 1e-9, infeasible exactly when quadprog says so; on
    problems with a known minimiser (feasible by construction, many rows active there,
    duplicated, dependent and zero rows) the minimiser, where quadprog may report
    "constraints are inconsistent" for rounding (then only x* is checked)."""
    kinds = ["random", "active", "degenerate", "infeasible"]
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, kinds.index(kind)]))
    counts = {"solved": 0, "infeasible": 0, "quadprog_false_infeasible": 0}
    for _ in range(300):
        H, q, G, h, x_star = _problem(rng, kind)
        ref = _quadprog(H, q, G, h)
        x, status = qp.solve_dense_qp(H, q, G, h)
        if x_star is not None:
            assert status == qp.QP_SOLVED, qp.QP_STATUS[status]
            assert np.abs(x - x_star).max() <= TOL * max(1.0, np.abs(x_star).max())
            counts["quadprog_false_infeasible"] += ref is None
        if ref is None:
            if x_star is None:
                assert status == qp.QP_INFEASIBLE, qp.QP_STATUS[status]
                assert np.isnan(x).all()
                counts["infeasible"] += 1
            continue
        assert status == qp.QP_SOLVED, qp.QP_STATUS[status]
        assert np.isfinite(x).all()
        assert np.abs(x - ref).max() <= TOL * max(1.0, np.abs(ref).max())
        counts["solved"] += 1
    # each kind exercises what it is named for
    if kind == "infeasible":
        assert counts["infeasible"] >= 250
    elif kind == "random":
        assert min(counts["solved"], counts["infeasible"]) >= 100
    else:
        assert counts["solved"] >= 150


def test_qp_solves_an_equality_written_as_two_inequalities():
    """``g·x <= c`` and ``-g·x <= -c`` with more rows through the minimiser: a feasible,
    degenerate problem."""
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, 10]))
    solved = 0
    for _ in range(50):
        nv = int(rng.integers(2, 10))
        x_star = rng.standard_normal(nv)
        g = rng.standard_normal((nv + 3, nv))
        G = np.vstack([g, -g])
        h = np.concatenate([g @ x_star, -(g @ x_star)])
        q = -x_star + rng.standard_normal(nv)  # pulls away: the rows hold x at x*
        x, status = qp.solve_dense_qp(np.eye(nv), q, G, h)
        assert status == qp.QP_SOLVED, qp.QP_STATUS[status]
        assert np.abs(x - x_star).max() <= TOL * max(1.0, np.abs(x_star).max())
        solved += 1
    assert solved == 50


def test_qp_statuses_for_bad_inputs():
    H, q, G, h = np.eye(3), np.ones(3), np.ones((2, 3)), np.zeros(2)
    not_pd = np.diag([1.0, -1.0, 1.0])
    for args, status in [
        ((not_pd, q, G, h), qp.QP_NOT_PD),
        ((np.full((3, 3), np.nan), q, G, h), qp.QP_NOT_PD),
        ((H, q, np.full((2, 3), np.nan), h), qp.QP_NONFINITE),
        ((H, q, G, np.array([0.0, np.inf])), qp.QP_NONFINITE),
        ((H, np.array([1.0, np.nan, 0.0]), G, h), qp.QP_NONFINITE),
        ((H, q, np.zeros((1, 3)), np.array([-1.0])), qp.QP_INFEASIBLE),
    ]:
        x, got = qp.solve_dense_qp(*args)
        assert got == status, qp.QP_STATUS[got]
        assert np.isnan(x).all()
    assert len(qp.QP_STATUS) == 6


def test_qp_unconstrained_and_zero_rows():
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, 11]))
    H = _spd(rng, 6, identity=False)
    q = rng.standard_normal(6)
    x, status = qp.solve_dense_qp(H, q, np.zeros((0, 6)), np.zeros(0))
    assert status == qp.QP_SOLVED
    np.testing.assert_allclose(x, -np.linalg.solve(H, q), rtol=1e-12, atol=1e-12)
    x2, status = qp.solve_dense_qp(H, q, np.zeros((3, 6)), np.array([0.0, 1.0, 0.0]))
    assert status == qp.QP_SOLVED
    np.testing.assert_array_equal(x2, x)


def test_qp_work_arrays_may_hold_anything_and_g_any_layout():
    """The kernel initialises what it reads: a dirty workspace, reused, gives the same
    answer, and a strided view of G the same as a copy."""
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, 12]))
    H, q, G, h, _ = _problem(rng, "active")
    x_ref, status = qp.solve_dense_qp(H, q, G, h)
    assert status == qp.QP_SOLVED
    nf, ni = qp.qp_work_size(q.size, h.size)
    work = rng.standard_normal(nf + 7) * 1e3
    iwork = rng.integers(-5, 5, ni + 3)
    wide = np.zeros((G.shape[0], 2 * G.shape[1]))
    wide[:, ::2] = G
    for _ in range(2):
        x = np.empty(q.size)
        assert qp.qp_solve(H, q, wide[:, ::2], h, x, work, iwork) == qp.QP_SOLVED
        np.testing.assert_array_equal(x, x_ref)


# -- the CBF filter ------------------------------------------------------------------


def _compiled(f, x, v, u_nom, ws=None):
    """``cbf_filter`` with the options of the CBFFilter ``f``: ``(u, status)``."""
    n, d = x.shape
    field = f.field
    if ws is None:
        ws = qp.cbf_workspace(n, d, field.centers.shape[0], f.d_min, f.u_max, f.mode)
    out = np.empty_like(u_nom)
    bound = qp.cbf_bound_code(f.u_max, f.mode)
    u_max = 0.0 if f.u_max is None else f.u_max
    args = (
        field.centers,
        np.zeros_like(field.centers),
        field.radius,
        f.margin,
        f.d_min,
        f.k0,
        f.k1,
        u_max,
        bound,
    )
    status = qp.cbf_filter(x, v, u_nom, *args, out, *ws)
    return out, status


def _reference(f, x, v, u_nom):
    """``CBFFilter._filter`` and the changes of its ``infeasible`` and ``unsolved``."""
    infeasible, unsolved = f.infeasible, f.unsolved
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # qpsolvers warns where quadprog finds no solution
        u = f._filter(x, v, u_nom)
    return u, f.infeasible - infeasible, f.unsolved - unsolved


def _scale(ref, u_nom):
    """The filter's answer is a function of ``u_nom``, whose rounding (``u_nom`` reaches
    1e10 m/s² for an agent inside an obstacle) it inherits: 1e-9 is relative to both."""
    return max(1.0, np.abs(ref).max(), np.abs(u_nom).max())


CBF_SCENARIOS = [
    ("saturated-crossing", {"protocol.name": "paper+cbf"}),
    ("saturated-crossing", {"protocol.name": "linear-consensus+cbf"}),
    ("saturated-crossing", {"protocol.name": "olfati-saber+cbf"}),
    ("saturated-crossing", {"protocol.name": "paper+cbf", "events.collision_distance": 1.0}),
    ("saturated-crossing", {"protocol.name": "paper+cbf", "actuator.saturation": "component"}),
    ("paper-b-tracking", {"protocol.name": "paper+cbf", "events.collision_distance": 1.0}),
    ("octahedron-3d", {"protocol.name": "paper+cbf", "actuator.u_max": 3.0}),
]


def _states(rng, scenario, count):
    """Random states around the scenario's obstacles: the formation, scaled and jittered,
    near an obstacle's surface and flying at it, plus a random nominal time."""
    pts = scenario.formation.points - scenario.formation.points.mean(axis=0)
    centers = np.array([o.center for o in scenario.obstacles])
    radius = np.array([o.radius for o in scenario.obstacles])
    d = scenario.dim
    for _ in range(count):
        k = rng.integers(len(radius))
        way = rng.standard_normal(d)
        way /= np.linalg.norm(way)
        far = rng.random() < 0.25  # then mostly clear of every condition: the shortcut
        gap = rng.uniform(4.0, 8.0) if far else rng.uniform(-0.5, 3.0)
        middle = centers[k] + way * (radius[k] + gap + np.abs(pts).max())
        x = middle + pts * rng.uniform(0.2, 1.2) + rng.normal(0, 0.3, pts.shape)
        v = -way * rng.uniform(0.0, 0.3 if far else 3.0) + rng.normal(0, 0.5, pts.shape)
        yield x, v, rng.uniform(0.0, scenario.time.t_final)


@pytest.mark.parametrize("name, overrides", CBF_SCENARIOS)
def test_cbf_filter_matches_the_numpy_filter(name, overrides):
    scenario = load_scenario(name, overrides)
    f = build_protocol(scenario)
    assert isinstance(f, CBFFilter)
    n, d = scenario.n, scenario.dim
    ws = qp.cbf_workspace(n, d, len(scenario.obstacles), f.d_min, f.u_max, f.mode)
    rng = np.random.default_rng(
        np.random.SeedSequence([13, 3, 20, CBF_SCENARIOS.index((name, overrides))])
    )
    flags = {"infeasible": 0, "changed": 0}
    for x, v, t in _states(rng, scenario, 150):
        # the nominal input, and a hundredth of it (which the bounds and, away from the
        # obstacles, the conditions let through: the shortcut)
        for u_nom in f.inner.control(x, v, t) * np.array([1.0, 0.01])[:, None, None]:
            ref, infeasible, unsolved = _reference(f, x, v, u_nom)
            u, status = _compiled(f, x, v, u_nom, ws)
            assert (status != qp.CBF_OK) == infeasible
            assert (status == qp.CBF_UNSOLVED) == unsolved
            assert np.abs(u - ref).max() <= TOL * _scale(ref, u_nom)
            flags["infeasible"] += infeasible
            flags["changed"] += not np.array_equal(u, u_nom)
    assert 50 <= flags["changed"] <= 280


class Fixed:
    """A nominal protocol that returns a set input."""

    name, terms = "fixed", ()

    def control(self, x, v, t=0.0):
        raise AssertionError("the tests pass u_nom to _filter themselves")


def _infeasible_states(rng, d):
    """States no input in the bounds can make safe, ``(x, v, u_nom, field, d_min)``.

    An agent at ``s`` = 1.5-3.5 m/s towards an obstacle (r = 1, margin 0.1) from 1.15-1.4
    m of its centre: the condition ``-2 x u_x <= 2 s² - 8 x s + 4 h`` needs ``u_x`` beyond
    2 m/s² (at higher speeds the ECBF's ``2 s²`` makes it feasible again). An agent on
    the axis between two obstacles closer than their margins, nearly at rest: the two
    conditions contradict each other. Coincident agents, and an agent at an obstacle's centre,
    nearly at rest: a failing condition no input moves.
    """
    e = np.eye(d)[0]
    one = ObstacleField([Obstacle(np.zeros(d), 1.0, 2.0)], d)
    two = ObstacleField([Obstacle(-e, 0.95, 2.0), Obstacle(e, 0.95, 2.0)], d)
    far = np.full(d, 5.0)
    for _ in range(10):
        u_nom = rng.normal(0, 2.0, (3, d))
        x = np.stack([e * rng.uniform(1.15, 1.4), far, -far])
        v = np.stack([-e * rng.uniform(1.5, 3.5), np.zeros(d), np.zeros(d)])
        yield x, v, u_nom, one, 0.0
        x = np.stack([e * rng.normal(0, 0.02), far, -far])  # on the axis: no way round
        yield x, e * rng.normal(0, 0.05, (3, 1)), u_nom, two, 0.0
        x = np.stack([far, far, -far + rng.normal(0, 0.3, d)])
        yield x, rng.normal(0, 0.2, (3, d)), u_nom, one, 0.5
        x = np.stack([np.zeros(d), far, -far + rng.normal(0, 0.3, d)])
        yield x, rng.normal(0, 0.3, (3, d)), u_nom, one, 0.5


@pytest.mark.parametrize(
    "d, u_max, mode", [(2, 2.0, "norm"), (2, 2.0, "component"), (3, 2.0, "norm"), (2, None, "norm")]
)
def test_cbf_filter_matches_the_numpy_filter_where_infeasible(d, u_max, mode):
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, 30, d, u_max is None, len(mode)]))
    infeasible = 0
    for x, v, u_nom, field, d_min in _infeasible_states(rng, d):
        f = CBFFilter(Fixed(), field, d_min=d_min, u_max=u_max, mode=mode)
        ref, flag, unsolved = _reference(f, x, v, u_nom)
        u, status = _compiled(f, x, v, u_nom)
        assert (status != qp.CBF_OK) == flag and not unsolved and status != qp.CBF_UNSOLVED
        assert np.abs(u - ref).max() <= TOL * _scale(ref, u_nom)
        infeasible += flag
        if u_max is not None:  # the applied input never leaves the bounds
            reach = np.linalg.norm(u, axis=-1) if mode == "norm" else np.abs(u)
            assert reach.max() <= u_max * (1 + 1e-15)
    # the squeezed, coincident and centred states are infeasible with or without a bound,
    # the fast approach only against one (the box |u_k| <= 2 lets one of them through)
    assert infeasible >= (30 if u_max is None else 39)


def test_cbf_filter_statuses_unsolved_and_small_work():
    """NaN in ``u_nom`` fails both QPs: the last resort, counted ``unsolved`` as
    CBFFilter counts it; work arrays smaller than cbf_work_size are refused."""
    field = ObstacleField([Obstacle([0.0, 0.0], 1.0, 2.0)], 2)
    x, v = np.array([[1.2, 0.0], [3.0, 0.0]]), np.array([[-3.0, 0.0], [0.0, 0.0]])
    u_nom = np.array([[np.nan, 0.0], [0.0, 0.0]])
    for u_max, mode in [(2.0, "norm"), (2.0, "component"), (None, "norm")]:
        f = CBFFilter(Fixed(), field, d_min=0.5, u_max=u_max, mode=mode)
        ref, flag, unsolved = _reference(f, x, v, u_nom)
        u, status = _compiled(f, x, v, u_nom)
        assert flag == unsolved == 1 and status == qp.CBF_UNSOLVED
        np.testing.assert_array_equal(u, ref)  # NaN where numpy has NaN
    work, iwork = qp.cbf_workspace(2, 2, 1, 0.5, 2.0, "norm")
    out = np.zeros((2, 2))
    args = (
        field.centers,
        np.zeros_like(field.centers),
        field.radius,
        0.1,
        0.5,
        4.0,
        4.0,
        2.0,
        qp.CBF_BOUND_NORM,
        out,
    )
    assert qp.cbf_filter(x, v, u_nom, *args, work[:-1], iwork) == qp.CBF_SMALL_WORK
    assert qp.cbf_filter(x, v, u_nom, *args, work, iwork[:-1]) == qp.CBF_SMALL_WORK
    assert (out == 0).all() and len(qp.CBF_STATUS) == 4


def test_cbf_filter_single_rows_and_no_obstacles():
    """One condition and no bound: the closed-form projection (one agent and one obstacle,
    or a pair and no obstacle); a pair that coincides, alone: nothing to solve, infeasible."""
    rng = np.random.default_rng(np.random.SeedSequence([13, 3, 40]))
    for d in (2, 3):
        one = ObstacleField([Obstacle(np.zeros(d), 1.0, 2.0)], d)
        none = ObstacleField([], d)
        projected = 0
        for _ in range(40):
            u_nom = rng.normal(0, 2.0, (2, d))
            x = rng.normal(0, 1.5, (1, d))
            v = rng.normal(0, 1.0, (1, d))
            cases = [(one, 0.0, x, v, u_nom[:1]), (none, 1.0, rng.normal(0, 0.8, (2, d)), v, u_nom)]
            cases.append((none, 1.0, np.zeros((2, d)), rng.normal(0, 0.2, (2, d)), u_nom))
            for field, d_min, xs, vs, us in cases:
                vs = np.broadcast_to(vs, xs.shape).copy()
                f = CBFFilter(Fixed(), field, d_min=d_min)
                ref, flag, unsolved = _reference(f, xs, vs, us)
                u, status = _compiled(f, xs, vs, us)
                assert (status != qp.CBF_OK) == flag and not unsolved
                assert np.abs(u - ref).max() <= TOL * _scale(ref, us)
                projected += not np.array_equal(u, us) and not flag
                if (xs[0] == xs[-1]).all() and xs.shape[0] == 2:
                    assert flag == 1  # coincident: 2 dv² - k0 d_min² < 0 fails, stuck
        assert projected >= 10
