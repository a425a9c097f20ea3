"""The imperfect network (docs/equations.md §11.1-11.4) against closed forms (issue 14, item 5).

Every reference here is computed in the test from numpy and scipy only, never from
formsim's internals: the runs are :func:`formsim.simulate` on linear second-order
consensus (``protocol.name = "linear-consensus"``, no obstacles), whose closed loop with
known states is linear, so that

* a delay ``τ`` on every link gives the characteristic equation
  ``det(s² I + (k_v s + k_p)(D - A e^{-sτ})) = 0``, mode by mode over the eigenvalues
  ``λ`` of ``A`` (``D = I`` on a ring): the critical delay ``τ*`` where a root first
  reaches the imaginary axis, checked on the quasi-polynomial itself (Padé roots refined
  by Newton); runs at ``0.9 τ*`` and ``1.1 τ*`` decay and grow at the rate of its
  rightmost root;
* sampled links (§11.2-11.4) between two arrivals are a linear ODE with the held packets
  constant: the exact propagator is a matrix exponential, driven by the plan's own loss
  and noise draws (the draws are the model's input, read from
  ``network_plan(sc).lost / .noise``);
* packet losses (§11.3) are Bernoulli or a two-state Markov chain: binomial intervals,
  and the chain's exact variance for its correlated mean;
* packet and actuator noise (§11.4) make the sample-to-sample map an AR(1) process: its
  stationary covariance on the disagreement subspace (the consensus mode random-walks)
  solves the discrete Lyapunov equation; one long run, batch means;
* the delay differential equation (§11.1) with constant history is solved exactly by the
  method of steps (a block-bidiagonal linear ODE per delay interval, matrix exponentials);
  with a delay per link, by the method of steps with scipy's DOP853 between the
  propagated breakpoints.

The graph is the directed ring (``graph.kind = "ring"``: agent ``i`` receives from
``i - 1``, the paper's eq. 25), so that ``A`` is a circulant with eigenvalues the 4th roots
of unity and every mode has ``|λ| = 1``. The agents start in the formation's template
(so the displacement law's offsets, the Procrustes fit of the template to the start, are
the template itself up to rounding) with disagreeing velocities.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import solve_ivp
from scipy.linalg import expm, null_space, orthogonal_procrustes, solve_discrete_lyapunov
from scipy.optimize import brentq

import formsim as fs
from formsim.model.network import GilbertElliott, Network, network_plan
from formsim.scenario import scenario_from_dict

N, DIM = 4, 2
SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
V0 = np.array([[0.3, 0.0], [-0.2, 0.1], [0.0, -0.3], [0.1, 0.2]])
#: The directed ring of ``graph.kind = "ring"``: a_ij = 1 when i receives from j = i - 1.
RING = np.roll(np.eye(N), -1, axis=1)


def with_network(sc, **kw):
    """``sc`` with ``[network]`` set to ``kw``."""
    return dataclasses.replace(sc, network=Network(**kw))


def with_actuator_noise(sc, noise: float, period: float):
    """``sc`` with ``[actuator] noise, period``."""
    act = dataclasses.replace(sc.actuator, noise=noise, period=period)
    return dataclasses.replace(sc, actuator=act)


def scenario(k_p, k_v, t_final, dt, method="dopri5", tol=1e-10, v0=V0, collision=0.0):
    """Linear consensus of the square on the directed ring, no obstacles."""
    sc = scenario_from_dict(
        {
            "name": "network-theory",
            "time": {"t_final": t_final, "dt": dt, "method": method, "rtol": tol, "atol": tol},
            "agents": {"positions": SQUARE.tolist(), "velocities": np.asarray(v0).tolist()},
            "graph": {"kind": "ring"},
            "formation": {"template": SQUARE.tolist()},
            "protocol": {"name": "linear-consensus", "linear-consensus": {"k_p": k_p, "k_v": k_v}},
            "events": {"collision_distance": collision},
        }
    )
    np.testing.assert_array_equal(sc.graph.adjacency, RING)
    return sc


def offsets(sc) -> np.ndarray:
    """The displacement law's offsets ``p`` (n, d): the template rotated onto the start
    by orthogonal Procrustes (the convention of the linear-consensus protocol)."""
    p = SQUARE - SQUARE.mean(axis=0)
    rot, _ = orthogonal_procrustes(p, sc.positions - sc.positions.mean(axis=0))
    return p @ rot


def blocks(k_p, k_v, a=RING):
    """``y' = M0 y + M1 ŷ`` per coordinate, ``y = [e, v]`` (2n), ``e = x - p``, ``ŷ`` the
    neighbours' known ``[e, v]``: ``v_i' = -Σ_j a_ij [k_p (e_i - ê_ij) + k_v (v_i - v̂_ij)]``."""
    n = a.shape[0]
    deg, eye, zero = np.diag(a.sum(axis=1)), np.eye(n), np.zeros((n, n))
    m0 = np.block([[zero, eye], [-k_p * deg, -k_v * deg]])
    m1 = np.block([[zero, zero], [k_p * a, k_v * a]])
    return m0, m1


def disagreement(r, p) -> np.ndarray:
    """``sqrt(Σ_i |e_i - ē|² + |v_i - v̄|²)`` per sample, ``e = x - p``."""
    e = r.x - p
    e = e - e.mean(axis=1, keepdims=True)
    w = r.v - r.v.mean(axis=1, keepdims=True)
    return np.sqrt((e**2).sum(axis=(1, 2)) + (w**2).sum(axis=(1, 2)))


# ----------------------------------------------------------------------------------
# 1. the critical delay of linear consensus on the ring (§11.1)
# ----------------------------------------------------------------------------------

K_P, K_V = 4.0, 3.0  # k_v² / k_p = 2.25 > 0.5: stable without delay; τ* ≈ 0.244 s


def chi(s, lam, tau, k_p=K_P, k_v=K_V):
    """The mode-``λ`` factor of the characteristic quasi-polynomial (``D = I``)."""
    return s**2 + (k_v * s + k_p) * (1 - lam * np.exp(-s * tau))


def dchi(s, lam, tau, k_p=K_P, k_v=K_V):
    e = lam * np.exp(-s * tau)
    return 2 * s + k_v * (1 - e) + (k_v * s + k_p) * tau * e


def critical_delay(k_p=K_P, k_v=K_V, a=RING):
    """``(τ*, ω*, λ*)``: the smallest delay with a root ``s = iω``, ``ω > 0``.

    ``s = iω`` solves mode ``λ`` iff ``λ e^{-iωτ} = 1 - ω²/c``, ``c = k_p + i k_v ω``:
    ``|1 - ω²/c| = |λ|`` fixes ``ω`` (root-bracketed on a grid), the phase fixes ``τ``
    modulo ``2π/ω``. The consensus mode's root ``s = 0`` (``ω = 0``) is left out.
    """
    assert np.allclose(a.sum(axis=1), 1.0)  # D = I: the modes decouple over eig(A)
    best = (np.inf, None, None)
    for lam in np.linalg.eigvals(a):

        def g(w, lam=lam):
            return abs(1 - w**2 / (k_p + 1j * k_v * w)) - abs(lam)

        grid = np.linspace(1e-3, 100.0, 100_001)
        vals = np.array([g(w) for w in grid])
        for i in np.flatnonzero(np.sign(vals[:-1]) * np.sign(vals[1:]) < 0):
            w = brentq(g, grid[i], grid[i + 1], xtol=1e-15, rtol=1e-15)
            z = 1 - w**2 / (k_p + 1j * k_v * w)
            tau = np.mod(np.angle(lam) - np.angle(z), 2 * np.pi) / w
            if tau < best[0]:
                best = (tau, w, lam)
    return best


def pade_exp(order: int, tau: float):
    """Numerator and denominator of the diagonal Padé approximant of ``e^{-sτ}``."""
    c = [
        math.factorial(2 * order - k)
        * math.factorial(order)
        / (math.factorial(2 * order) * math.factorial(k) * math.factorial(order - k))
        for k in range(order + 1)
    ]
    num = np.poly1d([c[k] * (-tau) ** k for k in range(order, -1, -1)])
    den = np.poly1d([c[k] * tau**k for k in range(order, -1, -1)])
    return num, den


def rightmost_root(tau: float, k_p=K_P, k_v=K_V, a=RING):
    """The rightmost root over every mode but the consensus mode's ``s = 0``: the roots of
    the Padé-[12/12] polynomial ``s² q + (k_v s + k_p)(q - λ p)``, each refined by Newton
    on the exact quasi-polynomial (kept when it converges there)."""
    num, den = pade_exp(12, tau)
    lin = np.poly1d([k_v, k_p])
    best = -np.inf
    for lam in np.linalg.eigvals(a):
        for s in (np.poly1d([1.0, 0.0, 0.0]) * den + lin * (den - lam * num)).roots:
            for _ in range(60):
                s = s - chi(s, lam, tau, k_p, k_v) / dchi(s, lam, tau, k_p, k_v)
            if abs(chi(s, lam, tau, k_p, k_v)) < 1e-10 and abs(s) > 1e-6:
                best = s if np.real(best) < s.real else best
    return complex(best)


def test_critical_delay_is_where_the_rightmost_root_crosses():
    tau_s, w_s, lam_s = critical_delay()
    # the closed form on the ring: ω* = sqrt(2 k_p), on the modes λ = ±i
    assert w_s == pytest.approx(math.sqrt(2 * K_P), rel=1e-12)
    assert abs(abs(lam_s.imag) - 1.0) < 1e-12
    phi = math.atan(K_V * w_s / K_P)
    assert tau_s == pytest.approx((2 * phi - math.pi / 2) / w_s, rel=1e-12)
    assert 0.2 < tau_s < 1.0
    assert abs(chi(1j * w_s, lam_s, tau_s)) < 1e-12  # a root on the imaginary axis
    assert rightmost_root(0.0).real < -0.1  # stable without delay
    assert rightmost_root(tau_s).real == pytest.approx(0.0, abs=1e-10)
    assert rightmost_root(0.9 * tau_s).real < -0.05
    assert rightmost_root(1.1 * tau_s).real > 0.04


@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_delay_below_the_critical_one_decays_above_it_grows(factor):
    """The disagreement's envelope (max per oscillation period) grows at the rate of the
    rightmost root: measured ``-0.0599885`` and ``+0.0474930`` 1/s against predicted
    ``-0.0599887`` and ``+0.0474930`` (a 60 s run, fitted from 10 s on); the last 6 s's
    peak is 0.022 and 9.7 times the first 6 s's."""
    tau_s, _, _ = critical_delay()
    root = rightmost_root(factor * tau_s)
    sc = with_network(scenario(K_P, K_V, 60.0, 0.01, tol=1e-8), delay=factor * tau_s)
    r = fs.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    e = disagreement(r, offsets(sc))
    period = 2 * math.pi / abs(root.imag)
    tops, logs = [], []
    for start in np.arange(10.0, r.t[-1] - period, period):
        win = (r.t >= start) & (r.t < start + period)
        k = int(np.argmax(e[win]))
        tops.append(r.t[win][k])
        logs.append(math.log(e[win][k]))
    rate = np.polyfit(tops, logs, 1)[0]
    assert rate == pytest.approx(root.real, rel=1e-3)
    if factor < 1:
        assert root.real < 0 and e[-600:].max() < 0.05 * e[:600].max()
    else:
        assert root.real > 0 and e[-600:].max() > 5 * e[:600].max()


# ----------------------------------------------------------------------------------
# 2. sampled links (§11.2): the exact discrete-time map
# ----------------------------------------------------------------------------------

K_P2, K_V2 = 1.0, 1.5
T_S = 0.1


def held_propagator(k_p, k_v, h):
    """``[e, v](t + h)`` from ``[e, v, H_e, H_v](t)`` with the held sums constant,
    ``H_e[i] = Σ_j a_ij ê_ij``: the first 2n rows of ``expm(M h)`` (per coordinate)."""
    n = N
    m0, _ = blocks(k_p, k_v)
    big = np.zeros((4 * n, 4 * n))
    big[: 2 * n, : 2 * n] = m0
    big[n : 2 * n, 2 * n : 3 * n] = k_p * np.eye(n)
    big[n : 2 * n, 3 * n :] = k_v * np.eye(n)
    return expm(big * h)[: 2 * n]


RUNS = {
    "dopri5": {"method": "dopri5", "tol": 1e-12, "dt": T_S / 2},
    "rk4": {"method": "rk4", "tol": 1e-8, "dt": T_S / 10},
}


@pytest.mark.parametrize("method", sorted(RUNS))
def test_sampled_links_follow_the_exact_discrete_map(method):
    """Measured: 1.8e-12 (dopri5 at 1e-12) and 2.0e-11 (rk4, dt = T_s/10)."""
    run = RUNS[method]
    sc = scenario(K_P2, K_V2, 5.0, run["dt"], method=run["method"], tol=run["tol"])
    sc = with_network(sc, period=T_S)
    r = fs.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    p = offsets(sc)
    step = round(T_S / run["dt"])
    phi = held_propagator(K_P2, K_V2, T_S)
    # each receiver holds its neighbour's state of the last instant: H = A y_k
    f = phi[:, : 2 * N] + phi[:, 2 * N :] @ np.kron(np.eye(2), RING)
    y = np.concatenate([sc.positions - p, sc.velocities])  # (2n, d)
    ks = range(0, r.t.size, step)
    for k in ks:
        assert r.t[k] == pytest.approx(k // step * T_S, abs=1e-12)
        np.testing.assert_allclose(r.x[k] - p, y[:N], rtol=0, atol=1e-9)
        np.testing.assert_allclose(r.v[k], y[N:], rtol=0, atol=1e-9)
        y = f @ y
    assert len(ks) == 51


def sampled_reference(sc, tau, loss_draws, noise_draws, times):
    """The exact state at ``times`` of sampled links with delay ``τ``, from the draws.

    Broadcast ``k`` at ``k T_s``; it reaches every receiver at ``k T_s + τ`` (unless
    ``loss_draws[i, j, k]``) with ``noise_draws[i, j, k]`` added; between events the held
    sums are constant and the state moves by matrix exponentials.
    """
    k_p, k_v = K_P2, K_V2
    p = offsets(sc)
    y = np.concatenate([sc.positions - p, sc.velocities])  # (2n, d) in e = x - p
    held = np.broadcast_to(y.reshape(2, N, DIM).transpose(1, 0, 2)[None], (N, N, 2, DIM)).copy()
    t_final = sc.time.t_final
    sends = np.arange(0, int(t_final / T_S + 1e-9) + 1) * T_S
    events = sorted(
        [(t, 0, k) for k, t in enumerate(sends)]
        + [(t + tau, 1, k) for k, t in enumerate(sends) if t + tau <= t_final + 1e-12]
        + [(t, 2, -1) for t in times]
    )
    sent, t, out = {}, 0.0, []
    for te, kind, k in events:  # broadcasts first, then arrivals, then samples
        hs = np.einsum("ij,ijab->iab", RING, held)  # (n, 2, d): Σ_j a_ij [ê_ij, v̂_ij]
        y = held_propagator(k_p, k_v, te - t) @ np.concatenate([y, hs[:, 0], hs[:, 1]])
        t = te
        if kind == 0:
            sent[k] = y.copy()
        elif kind == 1:
            for i in range(N):
                for j in range(N):
                    if i != j and not loss_draws[i, j, k]:
                        held[i, j, 0] = sent[k][j] + noise_draws[i, j, k, :DIM]
                        held[i, j, 1] = sent[k][N + j] + noise_draws[i, j, k, DIM:]
        else:
            out.append(y.copy())
    return np.array(out), p


@pytest.mark.parametrize("tau", [0.0, 0.03, 0.25])
@pytest.mark.parametrize("method", sorted(RUNS))
def test_sampled_links_with_delay_loss_and_noise_follow_the_exact_propagator(method, tau):
    """Every stored sample (between the instants too) against the exact piecewise
    propagator driven by the run's own draws: measured 1.0e-12 to 1.5e-12 (dopri5) and
    2.5e-11 to 4.5e-11 (rk4, dt = T_s/10; for τ = 0.03 it steps onto the arrivals
    between its grid points)."""
    run = RUNS[method]
    sc = scenario(K_P2, K_V2, 5.0, run["dt"], method=run["method"], tol=run["tol"])
    sc = with_network(
        sc, period=T_S, delay=tau, loss=0.3, noise_position=0.05, noise_velocity=0.05, seed=7
    )
    r = fs.simulate(sc)
    assert r.status == "ok"
    plan = network_plan(sc)
    assert 0 < plan.lost[~np.eye(N, dtype=bool)].mean() < 0.6  # losses do happen
    ref, p = sampled_reference(sc, tau, plan.lost, plan.noise, r.t)
    np.testing.assert_allclose(r.x - p, ref[:, :N], rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.v, ref[:, N:], rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------
# 3. packet loss (§11.3)
# ----------------------------------------------------------------------------------

OFF = ~np.eye(N, dtype=bool)


def loss_plan(loss, t_final=100.0, period=0.01, **kw):
    return network_plan(
        with_network(scenario(1.0, 1.5, t_final, 0.1), period=period, loss=loss, **kw)
    )


def test_bernoulli_loss_fraction_is_binomial():
    plan = loss_plan(0.2, seed=11)
    lost = plan.lost[OFF]  # 12 links x 10,001 broadcasts
    lo, hi = stats.binom.interval(0.999, lost.size, 0.2)
    assert lost.size == 12 * 10_001 and lo <= lost.sum() <= hi
    for link in lost:  # each link on its own, too (Bonferroni over the 12)
        lo, hi = stats.binom.interval(1 - 1e-3 / 12, link.size, 0.2)
        assert lo <= link.sum() <= hi
    # no two links share their draws
    corr = np.corrcoef(lost.astype(float))[np.triu_indices(12, 1)]
    assert np.abs(corr).max() < 4.5 / math.sqrt(lost.shape[1])


def test_gilbert_elliott_loss_rate_and_transitions():
    """The chain's stationary rate within 3.29 of its exact standard deviation (variance
    ``N π (1 - π) [1 + 2 Σ_k (1 - k/N) ρ^k]`` per link, ``ρ = 1 - p_fail - p_recover``);
    the transitions given the previous state are Bernoulli: binomial intervals."""
    ge = GilbertElliott(p_fail=0.05, p_recover=0.2)
    lost = loss_plan(ge, seed=11).lost[OFF]
    pi, rho, P = ge.loss_rate, 1 - ge.p_fail - ge.p_recover, lost.shape[1]
    k = np.arange(1, P)
    var = P * pi * (1 - pi) * (1 + 2 * np.sum((1 - k / P) * rho**k))
    z = (lost.sum() - lost.size * pi) / math.sqrt(lost.shape[0] * var)
    assert abs(z) < stats.norm.ppf(0.9995)
    prev, nxt = lost[:, :-1], lost[:, 1:]
    for given, turned, p in ((~prev, nxt & ~prev, ge.p_fail), (prev, ~nxt & prev, ge.p_recover)):
        lo, hi = stats.binom.interval(0.999, int(given.sum()), p)
        assert lo <= turned.sum() <= hi
    # bursts: a lost packet follows a lost one far more often than the mean rate
    assert (nxt & prev).sum() / prev.sum() > 2 * pi


def _pentagon(n=5):
    ang = 2 * np.pi * np.arange(n) / n
    pts = 4 * np.c_[np.cos(ang), np.sin(ang)]
    return scenario_from_dict(
        {
            "name": "pentagon",
            "time": {"t_final": 100.0, "dt": 0.1},
            "agents": {"positions": pts.tolist(), "velocities": np.zeros((n, 2)).tolist()},
            "graph": {"kind": "ring"},
            "formation": {"template": pts.tolist()},
            "protocol": {"name": "linear-consensus"},
        }
    )


@pytest.mark.parametrize("loss", [0.2, GilbertElliott(0.05, 0.2)], ids=["bernoulli", "ge"])
def test_a_link_s_losses_are_its_own_stream(loss):
    base = loss_plan(loss, seed=5)
    tau = np.zeros((N, N))
    tau[0, 1] = 0.05  # another link's delay (a new lag, new arrivals)
    variants = {
        "noise": loss_plan(loss, seed=5, noise_position=0.1, noise_velocity=0.2),
        "per-link delay": loss_plan(loss, seed=5, delay=tau),
        "longer run": loss_plan(loss, seed=5, t_final=150.0),
    }
    for name, plan in variants.items():
        np.testing.assert_array_equal(plan.lost[:, :, : base.lost.shape[2]], base.lost, name)
    # a fifth agent: the four agents' links keep their draws
    five = network_plan(with_network(_pentagon(), period=0.01, loss=loss, seed=5))
    np.testing.assert_array_equal(five.lost[:N, :N], base.lost)
    # and the noise stream does not move with the loss
    noisy = loss_plan(loss, seed=5, noise_position=0.1)
    noisy_other = loss_plan(0.5, seed=5, noise_position=0.1)
    np.testing.assert_array_equal(noisy.noise, noisy_other.noise)
    assert not np.array_equal(loss_plan(loss, seed=6).lost, base.lost)


# ----------------------------------------------------------------------------------
# 4. noise (§11.4): the stationary covariance
# ----------------------------------------------------------------------------------


def _disagreement_moments(r, p, burn: float, batches: int = 20):
    """Batch means of ``(Σ|e - ē|², Σ|v - v̄|², Σ (e - ē)·(v - v̄))`` over the samples from
    ``burn`` on: their mean and the half-width of the 99.9% t interval."""
    e = r.x - p
    e = e - e.mean(axis=1, keepdims=True)
    w = r.v - r.v.mean(axis=1, keepdims=True)
    q = np.stack([(e**2).sum(axis=(1, 2)), (w**2).sum(axis=(1, 2)), (e * w).sum(axis=(1, 2))], 1)
    q = q[r.t >= burn]
    size = q.shape[0] // batches
    means = q[: size * batches].reshape(batches, size, 3).mean(axis=1)
    half = stats.t.ppf(0.9995, batches - 1) * means.std(axis=0, ddof=1) / math.sqrt(batches)
    return means.mean(axis=0), half


def _lyapunov_moments(f, q):
    """The same moments of the stationary law of ``y_{k+1} = F y_k + w_k``, ``cov w = Q``
    (per coordinate, ``y = [e, v]``), on the disagreement subspace ``1^⊥`` (which ``F``
    keeps: ``A`` is circulant), summed over the d = 2 coordinates."""
    u = np.kron(np.eye(2), null_space(np.ones((1, N))))
    cov = solve_discrete_lyapunov(u.T @ f @ u, u.T @ q @ u)
    m = N - 1
    return DIM * np.array([np.trace(cov[:m, :m]), np.trace(cov[m:, m:]), np.trace(cov[:m, m:])])


def test_packet_noise_has_the_lyapunov_covariance():
    """Measured (seed 3, 2000 s): 2.784e-3, 5.865e-3, 7.6e-6 against 2.781e-3, 5.900e-3,
    7.4e-6 (m², m²/s², m²/s), half-widths 1.4e-4, 3.4e-4, 1.2e-5."""
    sx, sv = 0.05, 0.1
    phi = held_propagator(K_P2, K_V2, T_S)
    f = phi[:, : 2 * N] + phi[:, 2 * N :] @ np.kron(np.eye(2), RING)
    # H_e = A e_k + Σ_j a_ij ξ_ij: one link per receiver, each with its own noise
    cov_w = np.diag(np.r_[sx**2 * (RING**2).sum(axis=1), sv**2 * (RING**2).sum(axis=1)])
    q = phi[:, 2 * N :] @ cov_w @ phi[:, 2 * N :].T
    pred = _lyapunov_moments(f, q)
    sc = scenario(K_P2, K_V2, 2000.0, T_S, tol=1e-8, v0=np.zeros((N, DIM)))
    sc = with_network(sc, period=T_S, noise_position=sx, noise_velocity=sv, seed=3)
    r = fs.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    mean, half = _disagreement_moments(r, offsets(sc), burn=20.0)
    np.testing.assert_array_less(np.abs(mean - pred), half)
    assert half[0] < 0.1 * pred[0] and half[1] < 0.1 * pred[1]  # the check has teeth


def test_actuator_noise_has_the_lyapunov_covariance():
    """Measured (seed 0, 2000 s): 4.068e-3, 8.052e-3 against 4.088e-3, 8.147e-3."""
    su, tu = 0.2, 0.1
    m0, m1 = blocks(K_P2, K_V2)
    big = np.zeros((3 * N, 3 * N))
    big[: 2 * N, : 2 * N] = m0 + m1  # continuous, ideal links
    big[N : 2 * N, 2 * N :] = np.eye(N)  # u_i += ζ_i, held over the period
    prop = expm(big * tu)[: 2 * N]
    f, g = prop[:, : 2 * N], prop[:, 2 * N :]
    pred = _lyapunov_moments(f, su**2 * g @ g.T)
    sc = scenario(K_P2, K_V2, 2000.0, tu, tol=1e-8, v0=np.zeros((N, DIM)))
    r = fs.simulate(with_actuator_noise(sc, su, tu))
    assert r.status == "ok" and r.stats["backend"] == "numba"
    mean, half = _disagreement_moments(r, offsets(sc), burn=20.0)
    np.testing.assert_array_less(np.abs(mean - pred), half)
    assert half[0] < 0.1 * pred[0] and half[1] < 0.1 * pred[1]


# ----------------------------------------------------------------------------------
# 5. the delay differential equation (§11.1)
# ----------------------------------------------------------------------------------

TAU = 0.5


def method_of_steps(y0, tau, times, k_p=K_P2, k_v=K_V2):
    """The exact solution of ``y' = M0 y + M1 y(t - τ)``, ``y(s) = y0`` for ``s <= 0``.

    On the j-th delay interval ``z_j(s) = y(j τ + s)``, ``s in [0, τ]``, solves
    ``z_j' = M0 z_j + M1 z_{j-1}`` (``z_{-1} = y0``), ``z_j(0) = z_{j-1}(τ)``: the stack
    ``[z_j, ..., z_0, y0]`` is one linear ODE with a block-bidiagonal matrix.
    ``y0`` is ``(2n, d)``; returns ``(len(times), 2n, d)``.
    """
    m0, m1 = blocks(k_p, k_v)
    m = m0.shape[0]
    times = np.asarray(times, dtype=float)
    count = int(np.floor(times.max() / tau)) + 1
    starts = [y0]
    out = np.empty((times.size, *y0.shape))
    for j in range(count):
        size = (j + 2) * m
        big = np.zeros((size, size))
        for b in range(j + 1):
            big[b * m : (b + 1) * m, b * m : (b + 1) * m] = m0
            big[b * m : (b + 1) * m, (b + 1) * m : (b + 2) * m] = m1
        w0 = np.concatenate([starts[j - b] for b in range(j + 1)] + [y0])
        here = (times >= j * tau) & ((times < (j + 1) * tau) | (j == count - 1))
        for k in np.flatnonzero(here):
            out[k] = (expm(big * (times[k] - j * tau)) @ w0)[:m]
        starts.append((expm(big * tau) @ w0)[:m])
    return out


def _dde_error(method, dt, tol=1e-8):
    sc = with_network(scenario(K_P2, K_V2, 5.0, dt, method=method, tol=tol), delay=TAU)
    r = fs.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    p = offsets(sc)
    ref = method_of_steps(np.concatenate([sc.positions - p, sc.velocities]), TAU, r.t)
    err = max(np.abs(r.x - p - ref[:, :N]).max(), np.abs(r.v - ref[:, N:]).max())
    return r, err


def test_delayed_runs_match_the_method_of_steps():
    """Measured: dopri5 at 1e-11, 2.0e-11; rk4 at dt 0.01 and 0.005, 5.3e-11 and
    3.3e-12 (ratio 16.0: fourth order through the delay's derivative jumps)."""
    r5, err5 = _dde_error("dopri5", 0.05, tol=1e-11)
    r4, err4 = _dde_error("rk4", 0.01)
    _, err4b = _dde_error("rk4", 0.005)
    assert err5 < 2e-10
    assert err4 < 1e-9 and 10 < err4 / err4b < 25
    # dopri5 against rk4 on the shared samples
    np.testing.assert_allclose(r4.t[::5], r5.t, rtol=0, atol=1e-12)
    assert np.abs(r5.x - r4.x[::5]).max() < 1e-9


#: Per-link delays on the ring: ``LINK_TAU[i]`` on link ``(i, i - 1)`` (s).
LINK_TAU = np.array([0.3, 0.5, 0.3, 0.7])


def per_link_reference(y0, times, t_final=5.0, k_p=K_P2, k_v=K_V2):
    """The DDE with a delay per link, ``y(s) = y0`` for ``s <= 0``, by the method of steps
    with a numerical ODE: scipy's DOP853 (rtol = atol = 1e-13) between consecutive
    propagated breakpoints ``Σ_m k_m τ_m`` (each interval shorter than every delay, so
    the delayed states come from the dense output of earlier intervals)."""
    m0, _ = blocks(k_p, k_v)
    level, marks = {0.0}, {0.0, t_final}
    while level:
        level = {a + b for a in level for b in np.unique(LINK_TAU) if a + b < t_final}
        marks |= level
    marks = np.array(sorted(marks))
    assert np.diff(marks).max() <= LINK_TAU.min()
    pieces = []

    def past(t):
        if t <= 0:
            return y0
        for a, sol in reversed(pieces):
            if t >= a:
                return sol(t).reshape(y0.shape)
        raise AssertionError(t)

    def rhs(t, y):
        out = m0 @ y.reshape(y0.shape)
        for i in range(N):
            yd, j = past(t - LINK_TAU[i]), (i - 1) % N
            out[N + i] += k_p * yd[j] + k_v * yd[N + j]
        return out.ravel()

    y = y0.ravel()
    for a, b in zip(marks[:-1], marks[1:], strict=True):
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
        pieces.append((a, sol.sol))
        y = sol.y[:, -1]
    return np.array([past(t) for t in times])


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_per_link_delays_match_the_method_of_steps(method):
    """Three distinct delays (sums of them up to DISCONTINUITY_ORDER are stepped onto).
    Measured: 2.2e-11 (dopri5 at 1e-11) and 3.5e-12 (rk4, dt = 0.005)."""
    tau = np.zeros((N, N))
    tau[np.arange(N), (np.arange(N) - 1) % N] = LINK_TAU
    dt, tol = (0.05, 1e-11) if method == "dopri5" else (0.005, 1e-8)
    sc = with_network(scenario(K_P2, K_V2, 5.0, dt, method=method, tol=tol), delay=tau)
    r = fs.simulate(sc)
    assert r.status == "ok" and r.stats["backend"] == "numba"
    p = offsets(sc)
    ref = per_link_reference(np.concatenate([sc.positions - p, sc.velocities]), r.t)
    np.testing.assert_allclose(r.x - p, ref[:, :N], rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.v, ref[:, N:], rtol=0, atol=1e-9)


@pytest.mark.parametrize("method", ["dopri5", "rk4"])
def test_a_delayed_collision_is_located(method):
    """Agents 0 and 1 close at 8 m/s; agent 1 (which receives from agent 0) brakes on
    its own velocity: they meet 1.5 m apart at t = 0.53755 s, just after the delay's
    first derivative jump at τ = 0.5 s. Measured: the event time within 5e-12 (dopri5)
    and 7e-11 (rk4, dt = 0.01) of the exact root."""
    c = 1.5
    v0 = V0.copy()
    v0[0], v0[1] = [2.0, 0.0], [-6.0, 0.0]
    tol, dt = (1e-11, 0.05) if method == "dopri5" else (1e-8, 0.01)
    sc = scenario(K_P2, K_V2, 5.0, dt, method=method, tol=tol, v0=v0, collision=c)
    sc = with_network(sc, delay=TAU)
    r = fs.simulate(sc)
    assert r.status == "collision" and r.event.kind == "agents" and r.event.agents == (0, 1)
    assert abs(np.linalg.norm(r.event.x[0] - r.event.x[1]) - c) < 1e-8
    p = offsets(sc)
    y0 = np.concatenate([sc.positions - p, sc.velocities])

    def gap(t):
        e = method_of_steps(y0, TAU, [t])[0]
        return np.linalg.norm(e[0] + p[0] - e[1] - p[1]) - c

    grid = np.linspace(0.0, 1.0, 101)
    first = int(np.flatnonzero(np.array([gap(t) for t in grid]) <= 0)[0])
    t_hit = brentq(gap, grid[first - 1], grid[first], xtol=1e-14)
    assert TAU < t_hit < 2 * TAU
    assert abs(r.event.t - t_hit) < 1e-8
    assert r.t[-1] < r.event.t
