"""Olfati-Saber's flocking with obstacle avoidance, Algorithm 3 (Olfati-Saber 2006).

α-agents interact through the σ-norm, bump functions and the action function φ_α on a
proximity net of range ``r``; obstacles appear as β-agents (projections of each agent
onto nearby obstacle spheres); a γ-agent (virtual leader ``q_r(t), p_r(t)``) gives
navigational feedback:

    u_i = c1α Σ_{j∈N_i} φ_α(‖q_j − q_i‖_σ) n_ij + c2α Σ_{j∈N_i} a_ij(q) (p_j − p_i)
        + c1β Σ_{k∈N_i^β} φ_β(‖q̂_ik − q_i‖_σ) n̂_ik + c2β Σ_k b_ik(q) (p̂_ik − p_i)
        − c1γ σ_1(q_i − q_r) − c2γ (p_i − p_r)

References
----------
R. Olfati-Saber, "Flocking for multi-agent dynamic systems: algorithms and theory",
IEEE TAC 51(3), 2006, eqs. (8)-(16), (56)-(63) and Algorithm 3.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..model.obstacles import ObstacleField
from ..model.world import centers_at
from .base import Term

__all__ = ["sigma_norm", "sigma_grad", "bump", "phi", "GammaAgent", "OlfatiSaberTerm"]


def sigma_norm(z, eps: float):
    """``‖z‖_σ = (sqrt(1 + ε‖z‖²) − 1)/ε`` over the last axis (eq. 8)."""
    return (np.sqrt(1.0 + eps * (z * z).sum(-1)) - 1.0) / eps


def sigma_grad(z, eps: float):
    """``σ_ε(z) = z / sqrt(1 + ε‖z‖²)``, the gradient of the σ-norm (eq. 9)."""
    return z / np.sqrt(1.0 + eps * (z * z).sum(-1, keepdims=True))


def bump(z, h: float):
    """``ρ_h(z)``: 1 on [0, h), a cosine ramp to 0 on [h, 1], 0 beyond (eq. 10)."""
    z = np.asarray(z, dtype=float)
    ramp = 0.5 * (1.0 + np.cos(np.pi * (z - h) / (1.0 - h)))
    return np.where(z < h, 1.0, np.where(z <= 1.0, ramp, 0.0)) * (z >= 0)


def _sigma1(z):
    return z / np.sqrt(1.0 + z * z)


def phi(z, a: float, b: float):
    """``φ(z) = ½[(a+b) σ1(z+c) + (a−b)]``, ``c = |a−b|/sqrt(4ab)`` (eq. 15)."""
    c = abs(a - b) / np.sqrt(4.0 * a * b)
    return 0.5 * ((a + b) * _sigma1(z + c) + (a - b))


class GammaAgent:
    """The γ-agent (virtual leader) ``t -> (q_r(t), p_r(t))`` of a scenario.

    It starts at ``start`` (the initial centroid) and moves with ``v_ref(t)`` of
    ``reference`` (a :class:`~formsim.protocols.paper.ReferenceVelocityTerm`), or with the
    constant ``velocity`` (the mean initial velocity) when the scenario has none.

    Parameters
    ----------
    start, velocity
        ``(d,)``, in m and m/s.
    reference
        The scenario's reference term, or ``None``.
    """

    def __init__(self, start: np.ndarray, velocity: np.ndarray, reference=None):
        self.start, self.velocity, self.reference = start, velocity, reference

    def __call__(self, t):
        """``(q_r, p_r)``, each of shape ``t.shape + (d,)``."""
        t = np.asarray(t, dtype=float)
        c0, ref = self.start, self.reference
        if ref is None:
            v0 = self.velocity
            return c0 + t[..., None] * v0, np.broadcast_to(v0, t.shape + v0.shape)
        return c0 + ref.reference_displacement(t), ref.reference_velocity(t)


class OlfatiSaberTerm(Term):
    """Algorithm 3 of Olfati-Saber 2006 (α-, β- and γ-terms), for spherical obstacles.

    Parameters
    ----------
    d
        Desired inter-agent distance of the α-lattice (m); ``r = ratio · d`` its range.
    obstacles
        The obstacle field; each is a sphere of radius ``r_k`` (its detection radius is
        not used: β-neighbours lie within ``r' = ratio · d'``, ``d' = beta_ratio · d``).
    leader
        ``t -> (q_r, p_r)``: the γ-agent's position and velocity, each ``(..., d)``.
    """

    name = "olfati-saber"

    def __init__(
        self,
        d: float,
        obstacles: ObstacleField,
        leader: Callable,
        *,
        ratio: float = 1.2,
        beta_ratio: float = 0.6,
        eps: float = 0.1,
        a: float = 5.0,
        b: float = 5.0,
        h_alpha: float = 0.2,
        h_beta: float = 0.9,
        c1_alpha: float = 3.0,
        c1_beta: float = 20.0,
        c1_gamma: float = 5.0,
        c2_alpha: float | None = None,
        c2_beta: float | None = None,
        c2_gamma: float | None = None,
    ):
        self.d, self.r = float(d), float(ratio * d)
        self.eps, self.a, self.b = eps, a, b
        self.h_alpha, self.h_beta = h_alpha, h_beta
        self.d_alpha = float(sigma_norm(np.array([self.d]), eps))
        self.r_alpha = float(sigma_norm(np.array([self.r]), eps))
        self.d_beta = float(sigma_norm(np.array([beta_ratio * self.d]), eps))
        self.field, self.leader = obstacles, leader
        self.moving = any(o.moving for o in obstacles.obstacles)
        self.c1 = (c1_alpha, c1_beta, c1_gamma)
        # Olfati-Saber's choice c2 = 2 sqrt(c1) unless given.
        self.c2 = tuple(
            2.0 * np.sqrt(c1) if c2 is None else c2
            for c1, c2 in zip(self.c1, (c2_alpha, c2_beta, c2_gamma), strict=True)
        )

    def phi_alpha(self, z):
        """``φ_α(z) = ρ_h(z/r_α) φ(z − d_α)`` (eq. 16)."""
        return bump(z / self.r_alpha, self.h_alpha) * phi(z - self.d_alpha, self.a, self.b)

    def phi_beta(self, z):
        """``φ_β(z) = ρ_h(z/d_β)(σ1(z − d_β) − 1)`` (eq. 56)."""
        return bump(z / self.d_beta, self.h_beta) * (_sigma1(z - self.d_beta) - 1.0)

    def __call__(self, x, v, t=0.0):
        n = x.shape[-2]
        off = ~np.eye(n, dtype=bool)
        dq = x[..., None, :, :] - x[..., :, None, :]  # q_j - q_i at [..., i, j]
        dp = v[..., None, :, :] - v[..., :, None, :]
        zs = sigma_norm(dq, self.eps)
        w_grad = np.where(off, self.phi_alpha(zs), 0.0)
        w_vel = np.where(off, bump(zs / self.r_alpha, self.h_alpha), 0.0)
        u = self.c1[0] * np.einsum("...ij,...ijk->...ik", w_grad, sigma_grad(dq, self.eps))
        u = u + self.c2[0] * np.einsum("...ij,...ijk->...ik", w_vel, dp)
        if len(self.field):
            u = u + self._beta(x, v, t)
        q_r, p_r = self.leader(t)
        q_r, p_r = np.asarray(q_r)[..., None, :], np.asarray(p_r)[..., None, :]
        u = u - self.c1[2] * (x - q_r) / np.sqrt(1.0 + ((x - q_r) ** 2).sum(-1, keepdims=True))
        return u - self.c2[2] * (v - p_r)

    def _beta(self, x, v, t=0.0):
        """The β-agents' terms (eqs. 56-59). A moving obstacle (docs/equations.md §11.7)
        places its β-agents on its sphere at ``t``, ``q̂ = O_k(t) + μ (q_i - O_k(t))``;
        their velocity ``p̂ = μ P p_i`` is Olfati-Saber's, for a sphere at rest."""
        f = self.field
        centers = f.centers
        if self.moving:
            centers = centers_at(f.obstacles, t)  # (m, d), or t.shape + (m, d)
            if centers.ndim > 2:
                centers = centers[..., None, :, :]  # one centre set per state
        rel = x[..., :, None, :] - centers  # (..., n, m, d)
        dist = np.sqrt((rel * rel).sum(-1, keepdims=True))
        unit = rel / dist
        mu = f.radius[:, None] / dist
        q_hat = centers + mu * rel  # projection on the sphere
        vv = v[..., :, None, :]
        p_hat = mu * (vv - (unit * vv).sum(-1, keepdims=True) * unit)  # μ P p_i
        dq = q_hat - x[..., :, None, :]
        zs = sigma_norm(dq, self.eps)
        inside = zs < self.d_beta
        w_grad = np.where(inside, self.phi_beta(zs), 0.0)
        w_vel = np.where(inside, bump(zs / self.d_beta, self.h_beta), 0.0)
        u = self.c1[1] * np.einsum("...im,...imk->...ik", w_grad, sigma_grad(dq, self.eps))
        return u + self.c2[1] * np.einsum("...im,...imk->...ik", w_vel, p_hat - vv)
