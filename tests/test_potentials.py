"""Potentials, kernels and the gradient-based protocol terms (docs/equations.md §4-§9)."""

from __future__ import annotations

import numpy as np
import pytest

from formsim.errors import FormsimError
from formsim.model.obstacles import Obstacle, ObstacleField
from formsim.model.potentials import (
    KERNEL_CODES,
    KERNELS,
    LogInverse,
    LogInverseSquare,
    UserKernel,
    get_kernel,
    obstacle_potential,
    obstacle_potential_ds,
    velocity_adjust,
)
from formsim.protocols import (
    FormationTerm,
    ObstacleAvoidanceTerm,
    PaperProtocol,
    VelocityConsensusTerm,
)


def _quartic_kernel() -> UserKernel:
    """A user kernel ``φ = (s - h^2)^2 / h^4`` with its exact derivative."""
    return UserKernel(
        lambda s, h: (s - h * h) ** 2 / h**4,
        lambda s, h: 2.0 * (s - h * h) / h**4,
        name="quartic",
    )


KERNEL_CASES = [LogInverseSquare(), LogInverse(), _quartic_kernel()]
KERNEL_IDS = ["log-inverse-square", "log-inverse", "user-quartic"]


def fd_gradient(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central finite-difference gradient of a scalar function of an array."""
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[idx] += eps
        xm[idx] -= eps
        g[idx] = (fun(xp) - fun(xm)) / (2.0 * eps)
    return g


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def random_formation(rng, n: int, d: int):
    """Desired distances of a random template and a random configuration."""
    template = rng.normal(size=(n, d)) * 2.0
    h = np.sqrt(((template[:, None] - template[None]) ** 2).sum(-1))
    x = rng.normal(size=(n, d)) * 2.0
    return h, x


# -- kernels ---------------------------------------------------------------


@pytest.mark.parametrize("kernel", KERNEL_CASES, ids=KERNEL_IDS)
def test_kernel_ds_matches_finite_differences(kernel):
    rng = np.random.default_rng(1)
    h = rng.uniform(0.5, 5.0, size=50)
    s = h * h * rng.uniform(0.05, 20.0, size=50)
    eps = 1e-6 * s
    fd = (kernel.value(s + eps, h) - kernel.value(s - eps, h)) / (2 * eps)
    ds = kernel.ds(s, h)
    scale = np.maximum(np.abs(ds), 1e-3 * np.abs(ds).max())
    assert np.all(np.abs(fd - ds) / scale < 1e-6)


@pytest.mark.parametrize("kernel", [LogInverseSquare(), LogInverse()], ids=KERNEL_IDS[:2])
@pytest.mark.parametrize("h", [0.3, 1.0, 4.0, 4 * np.sqrt(2)])
def test_kernel_meets_definition_1(kernel, h):
    # Θ >= 0 everywhere, = 0 at s = h^2, decreasing below h^2 and increasing above.
    s = h * h * np.logspace(-8, 12, 2001)
    phi = kernel.value(s, h)
    assert np.all(phi >= 0.0)
    assert kernel.value(h * h, h) == pytest.approx(0.0, abs=1e-15)
    assert kernel.ds(h * h, h) == pytest.approx(0.0, abs=1e-15)
    below, above = s < h * h, s > h * h
    assert np.all(np.diff(phi[below]) < 0)
    assert np.all(np.diff(phi[above]) > 0)
    assert np.all(kernel.ds(s[below], h) < 0) and np.all(kernel.ds(s[above], h) > 0)
    # Θ -> inf as s -> 0 (a barrier) and as s -> inf (unbounded, log growth).
    near = kernel.value(h * h * np.array([1e-2, 1e-4, 1e-8]), h)
    assert np.all(np.diff(near) > 0) and near[-1] > 1e3
    far = kernel.value(h * h * np.array([1e4, 1e8, 1e16, 1e32]), h)
    assert np.all(np.diff(far) > 0) and far[-1] > 30.0
    # Log growth: each factor 1e8 in s adds a constant, so no finite bound exists.
    steps = np.diff(far[1:])
    assert np.all(steps > 0.9 * steps[0])


def test_log_inverse_square_closed_form():
    # docs/equations.md §4: Θ/a = ln(s/h^2) + h^2/s - 1 and ∂/∂s = (s - h^2)/s^2.
    k = LogInverseSquare()
    s, h = 2.0, 4.0
    assert k.value(s, h) == pytest.approx(np.log(s / 16) + 16 / s - 1, rel=1e-15)
    assert k.ds(s, h) == pytest.approx((s - 16) / s**2, rel=1e-15)
    li = LogInverse()
    r = np.sqrt(s)
    assert li.value(s, h) == pytest.approx(np.log(r / h) + h / r - 1, rel=1e-15)


def test_get_kernel_and_user_kernel():
    assert set(KERNELS) == {"log-inverse-square", "log-inverse"}
    assert isinstance(get_kernel("log-inverse"), LogInverse)
    uk = _quartic_kernel()
    assert get_kernel(uk) is uk
    with pytest.raises(FormsimError, match=r"protocol\.kernel: unknown kernel 'tanner'"):
        get_kernel("tanner")
    with pytest.raises(TypeError, match="two callables"):
        UserKernel(1.0, lambda s, h: s)


def test_kernel_codes_is_one_code_per_named_kernel():
    # The compiled backends' table: every named kernel, distinct small integer codes.
    assert set(KERNEL_CODES) == set(KERNELS)
    assert sorted(KERNEL_CODES.values()) == list(range(len(KERNELS)))
    assert KERNEL_CODES == {"log-inverse-square": 0, "log-inverse": 1}


def test_velocity_adjust_is_bounded_with_peak_beta_over_2():
    beta = 15.0
    norms = np.linspace(0.0, 50.0, 5001)
    e = norms[:, None] * np.array([0.6, 0.8])
    psi = np.linalg.norm(velocity_adjust(e, beta), axis=-1)
    assert psi.max() == pytest.approx(beta / 2, rel=1e-12)
    assert norms[np.argmax(psi)] == pytest.approx(1.0)
    # Ψ is parallel to e.
    out = velocity_adjust(np.array([[3.0, -4.0]]), beta)
    assert np.allclose(out, beta * np.array([[3.0, -4.0]]) / 26.0)


# -- formation term --------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("kernel", KERNEL_CASES, ids=KERNEL_IDS)
@pytest.mark.parametrize("pairs", ["all", "weighted"])
def test_formation_force_is_minus_gradient_of_potential(d, kernel, pairs):
    rng = np.random.default_rng(10 * d + len(pairs))
    n = 5
    h, x = random_formation(rng, n, d)
    if pairs == "all":
        w = np.ones((n, n))
    else:  # symmetric weights (an undirected weighted graph, some pairs absent)
        w = rng.uniform(0.2, 2.0, size=(n, n)) * (rng.uniform(size=(n, n)) < 0.7)
        w = w + w.T
    term = FormationTerm(1.7, kernel, h, w)
    u = term(x, np.zeros_like(x))
    grad = fd_gradient(term.potential, x)
    assert rel_err(u, -grad) < 1e-6


def test_formation_force_with_directed_weights_is_gradient_of_symmetrised_potential():
    # For non-symmetric w the potential 1/2 Σ w_ij Θ_ij has gradient from (w + w^T)/2:
    # documents why eq. (17) is not the energy of the pairs="graph" law on a digraph.
    rng = np.random.default_rng(3)
    n, d = 4, 2
    h, x = random_formation(rng, n, d)
    w = np.roll(np.eye(n), -1, axis=1)  # directed ring: a[i, i-1] = 1
    k = LogInverseSquare()
    directed = FormationTerm(2.5, k, h, w)
    sym = FormationTerm(2.5, k, h, 0.5 * (w + w.T))
    grad = fd_gradient(directed.potential, x)
    assert rel_err(sym(x, x), -grad) < 1e-6
    assert rel_err(directed(x, x), -grad) > 1e-2


def test_formation_forces_sum_to_zero_only_for_all_pairs():
    rng = np.random.default_rng(4)
    n, d = 4, 2
    h, x = random_formation(rng, n, d)
    ring = np.roll(np.eye(n), -1, axis=1)
    u_all = FormationTerm(2.5, LogInverseSquare(), h, np.ones((n, n)))(x, x)
    u_graph = FormationTerm(2.5, LogInverseSquare(), h, ring)(x, x)
    assert np.abs(u_all.sum(axis=0)).max() < 1e-12 * np.abs(u_all).max()
    assert np.abs(u_graph.sum(axis=0)).max() > 1e-3 * np.abs(u_graph).max()


def test_formation_term_closed_form_gradient():
    # ∇_{x_i} Θ(x_ij) = 2a (s - h^2)/s^2 (x_i - x_j), docs/equations.md §4.
    a = 2.5
    x = np.array([[0.0, 0.0], [3.0, 4.0]])
    h = np.array([[0.0, 4.0], [4.0, 0.0]])
    u = FormationTerm(a, LogInverseSquare(), h, np.ones((2, 2)))(x, x)
    s = 25.0
    grad0 = 2 * a * (s - 16) / s**2 * (x[0] - x[1])
    assert np.allclose(u[0], -grad0, rtol=1e-14) and np.allclose(u[1], grad0, rtol=1e-14)


def test_formation_term_broadcasts_over_leading_axes():
    rng = np.random.default_rng(5)
    n, d = 4, 3
    h, _ = random_formation(rng, n, d)
    xs = rng.normal(size=(3, 2, n, d)) * 2
    term = FormationTerm(1.0, LogInverse(), h, np.ones((n, n)))
    batch_u, batch_p = term(xs, xs), term.potential(xs)
    assert batch_u.shape == xs.shape and batch_p.shape == (3, 2)
    for idx in np.ndindex(3, 2):
        assert np.allclose(batch_u[idx], term(xs[idx], xs[idx]), rtol=1e-14, atol=0)
        assert batch_p[idx] == pytest.approx(term.potential(xs[idx]), rel=1e-14)


@pytest.mark.parametrize("d", [2, 3])
def test_lemma_1_identity(d):
    # 1/2 Σ_i Σ_{j≠i} ∇_{x_i}Θ(x_ij)·(v_i - v_j) = Σ_i v_i · Σ_{j≠i} ∇_{x_i}Θ(x_ij).
    rng = np.random.default_rng(20 + d)
    n, a = 6, 2.5
    k = LogInverseSquare()
    for _ in range(5):
        h, x = random_formation(rng, n, d)
        v = rng.normal(size=(n, d))
        diff = x[:, None] - x[None]
        s = (diff**2).sum(-1)
        off = ~np.eye(n, dtype=bool)
        coef = np.zeros((n, n))
        coef[off] = 2 * a * k.ds(s[off], h[off])
        grad = coef[..., None] * diff  # grad[i, j] = ∇_{x_i} Θ(x_ij)
        assert np.allclose(grad, -grad.transpose(1, 0, 2), rtol=1e-13, atol=1e-13)
        lhs = 0.5 * np.einsum("ijk,ijk->", grad, v[:, None] - v[None])
        rhs = np.einsum("ik,ik->", v, grad.sum(axis=1))
        assert lhs == pytest.approx(rhs, rel=1e-12)
        # ... and it is d/dt of the formation potential along x + t v, i.e. -Σ v·u^x.
        term = FormationTerm(a, k, h, np.ones((n, n)))
        assert -np.einsum("ik,ik->", v, term(x, v)) == pytest.approx(rhs, rel=1e-12)
        eps = 1e-6
        dphi = (term.potential(x + eps * v) - term.potential(x - eps * v)) / (2 * eps)
        assert dphi == pytest.approx(rhs, rel=1e-6)


# -- obstacle potential ----------------------------------------------------


def _points_in_zones(rng, obstacles, per: int) -> np.ndarray:
    pts = []
    for ob in obstacles:
        d = ob.dim
        for _ in range(per):
            u = rng.normal(size=d)
            u /= np.linalg.norm(u)
            r, big_r = ob.radius, ob.detection_radius
            delta = rng.uniform(r + 0.1 * (big_r - r), big_r - 0.02 * (big_r - r))
            pts.append(ob.center + delta * u)
    return np.array(pts)


@pytest.mark.parametrize("d", [2, 3])
def test_obstacle_force_is_minus_gradient_of_potential(d):
    rng = np.random.default_rng(30 + d)
    # Two overlapping detection zones, so some points feel both obstacles.
    obstacles = [
        Obstacle(np.zeros(d), 1.0, 3.0),
        Obstacle(np.r_[2.5, np.zeros(d - 1)], 0.5, 2.0),
    ]
    x = _points_in_zones(rng, obstacles, per=4)
    x = np.vstack([x, np.r_[10.0, np.zeros(d - 1)]])  # one agent outside every zone
    term = ObstacleAvoidanceTerm(4.0, ObstacleField(obstacles, d))
    u = term(x, np.zeros_like(x))
    grad = fd_gradient(term.potential, x, eps=1e-7)
    assert rel_err(u, -grad) < 1e-6
    assert np.all(u[-1] == 0.0)
    assert np.all(np.linalg.norm(u[:-1], axis=1) > 0)
    # The force points away from the nearer obstacle for points in one zone only.
    dist = ObstacleField(obstacles, d).distances(x[:4])
    only_first = dist[:, 1] > obstacles[1].detection_radius
    radial = np.einsum("ik,ik->i", u[:4], x[:4] - obstacles[0].center)
    assert np.all(radial[only_first] > 0)


def test_obstacle_gradient_closed_form():
    # ∇U = -4γ (R^2 - r^2)(R^2 - δ^2)/(δ^2 - r^2)^3 (x - O), docs/equations.md §7.
    gamma, r, big_r = 4.0, 2.5, 5.5
    ob = Obstacle([26.0, 16.0], r, big_r)
    x = np.array([[26.0 + 3.0, 16.0 + 1.0]])
    q = 10.0
    grad = -4 * gamma * (big_r**2 - r**2) * (big_r**2 - q) / (q - r**2) ** 3 * (x[0] - ob.center)
    u = ObstacleAvoidanceTerm(gamma, ObstacleField([ob], 2))(x, x)
    assert np.allclose(u[0], -grad, rtol=1e-14)
    u_val = gamma * ((big_r**2 - r**2) / (q - r**2) - 1) ** 2
    assert obstacle_potential(q, r, big_r, gamma) == pytest.approx(u_val, rel=1e-14)


def test_obstacle_ds_matches_finite_differences():
    gamma, r, big_r = 3.0, 1.0, 2.5
    q = np.linspace((r + 0.05) ** 2, big_r**2 - 1e-3, 200)
    eps = 1e-7 * q
    fd = (
        obstacle_potential(q + eps, r, big_r, gamma) - obstacle_potential(q - eps, r, big_r, gamma)
    ) / (2 * eps)
    ds = obstacle_potential_ds(q, r, big_r, gamma)
    assert np.all(np.abs(fd - ds) <= 1e-6 * np.maximum(np.abs(ds), 1e-6 * np.abs(ds).max()))


@pytest.mark.parametrize("r, big_r", [(2.5, 5.5), (1.0, 2.5), (2.0, 4.0)])
def test_obstacle_potential_and_gradient_continuous_at_detection_radius(r, big_r):
    gamma = 4.0
    for eps in (1e-4, 1e-6, 1e-8):
        inside, outside = (big_r * (1 - eps)) ** 2, (big_r * (1 + eps)) ** 2
        u_in = obstacle_potential(inside, r, big_r, gamma)
        u_out = obstacle_potential(outside, r, big_r, gamma)
        g_in = obstacle_potential_ds(inside, r, big_r, gamma)
        g_out = obstacle_potential_ds(outside, r, big_r, gamma)
        assert u_out == 0.0 and g_out == 0.0
        # Inside, U = O(eps^2) and ∂U/∂δ² = O(eps): both one-sided limits are 0.
        assert 0.0 < u_in < 100 * gamma * eps**2 * (big_r**2 / (big_r**2 - r**2)) ** 2
        assert 0.0 > g_in > -100 * gamma * eps * big_r**2 / (big_r**2 - r**2) ** 2
    assert obstacle_potential(big_r**2, r, big_r, gamma) == 0.0
    assert obstacle_potential_ds(big_r**2, r, big_r, gamma) == 0.0


def test_obstacle_potential_is_a_barrier_at_radius():
    gamma, r, big_r = 1.0, 1.0, 2.0
    q = (r + np.array([1e-1, 1e-3, 1e-6])) ** 2
    u = obstacle_potential(q, r, big_r, gamma)
    assert np.all(np.diff(u) > 0) and u[-1] > 1e10
    # Inside the obstacle the potential is undefined: reported as inf.
    assert np.isinf(obstacle_potential(0.25, r, big_r, gamma))


def test_obstacle_term_without_obstacles_is_zero():
    term = ObstacleAvoidanceTerm(4.0, ObstacleField([], 2))
    x = np.ones((3, 4, 2))
    assert np.all(term(x, x) == 0) and term(x, x).shape == x.shape
    assert np.all(term.potential(x) == 0) and term.potential(x).shape == (3,)


# -- velocity term and Lyapunov rate ---------------------------------------


def test_velocity_consensus_closed_form():
    beta = 15.0
    a = np.array([[0, 0, 2.0], [1.0, 0, 0], [0, 1.0, 0]])
    v = np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 1.0]])
    u = VelocityConsensusTerm(beta, a)(v, v)
    expect = np.zeros_like(v)
    for i in range(3):
        for j in range(3):
            e = v[i] - v[j]
            expect[i] -= a[i, j] * beta * e / (1 + e @ e)
    assert np.allclose(u, expect, rtol=1e-14, atol=1e-15)


def test_lyapunov_rate_nonpositive_for_symmetric_graph():
    # For symmetric A: dV/dt = -1/2 Σ a_ij (v_i - v_j)·Ψ(v_i - v_j) <= 0 (docs/equations.md §9).
    rng = np.random.default_rng(7)
    n, d, beta = 5, 2, 15.0
    a = rng.uniform(0, 1, size=(n, n))
    a = a + a.T
    np.fill_diagonal(a, 0)
    h, _ = random_formation(rng, n, d)
    proto = PaperProtocol(
        FormationTerm(2.5, LogInverseSquare(), h, np.ones((n, n))),
        VelocityConsensusTerm(beta, a),
        ObstacleAvoidanceTerm(4.0, ObstacleField([], d)),
    )
    x = rng.normal(size=(50, n, d))
    v = rng.normal(size=(50, n, d)) * 2
    rate = proto.lyapunov_rate(x, v)
    e = v[:, :, None] - v[:, None]
    psi = velocity_adjust(e, beta)
    expect = -0.5 * np.einsum("ij,tijk,tijk->t", a, e, psi)
    assert np.allclose(rate, expect, rtol=1e-12)
    assert np.all(rate <= 0)
