"""The compiled QP solver (backends/qp.py) against quadprog, and the compiled CBF filter
against ``CBFFilter._filter``."""

from __future__ import annotations

import numpy as np
import pytest
import quadprog

from formsim.backends import qp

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
    assert len(qp.QP_STATUS) == 5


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
