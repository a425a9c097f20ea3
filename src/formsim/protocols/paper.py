"""Wang & Li 2020: the laws of eqs. (10), (11), (15) and the protocol of eq. (16).

``u_i = u_i^x + u_i^v + u_i^o`` (+ the optional reference term, a departure for
formation tracking). Every term broadcasts over leading axes: ``x`` and ``v`` have
shape ``(..., n, d)``.
"""

from __future__ import annotations

import numpy as np

from ..model.obstacles import ObstacleField
from ..model.potentials import Kernel, obstacle_potential, obstacle_potential_ds, velocity_adjust
from ..model.world import centers_at
from .base import Protocol, Term

__all__ = [
    "FormationTerm",
    "VelocityConsensusTerm",
    "ObstacleAvoidanceTerm",
    "ReferenceVelocityTerm",
    "PaperProtocol",
    "obstacle_offsets",
]


def _pair_diff(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x_i - x_j`` of shape ``(..., n, n, d)`` and its squared norm ``(..., n, n)``."""
    diff = x[..., :, None, :] - x[..., None, :, :]
    return diff, np.einsum("...k,...k->...", diff, diff)


class FormationTerm(Term):
    """Formation law ``u_i^x = -Σ_j w_ij ∇_{x_i} Θ(x_ij)``, ``Θ = a φ`` (eqs. 9-10).

    ``∇_{x_i} Θ = 2 a φ'(s_ij) (x_i - x_j)`` with ``s_ij = ||x_i - x_j||^2``.
    With ``pairs="all"`` (the paper) ``w_ij = 1`` for ``j != i``; with
    ``pairs="graph"`` ``w_ij = a_ij`` (agent i uses only what it receives).

    Parameters
    ----------
    a
        Formation control coefficient, ``a > 0``.
    kernel
        The kernel ``φ``.
    distances
        ``(n, n)`` desired distances ``h``.
    weights
        ``(n, n)`` pair weights ``w`` with zero diagonal.
    """

    name = "formation"

    def __init__(self, a: float, kernel: Kernel, distances: np.ndarray, weights: np.ndarray):
        n = distances.shape[0]
        self.a, self.kernel = float(a), kernel
        self._off = ~np.eye(n, dtype=bool)
        # On the diagonal, evaluate φ at (s, h) = (1, 1) and weight it by 0: this
        # keeps 0/0 out of the arithmetic without a per-call mask copy.
        self._h = np.where(self._off, distances, 1.0)
        self.weights = np.where(self._off, weights, 0.0)
        self._pair = self.weights != 0
        self._sparse = not self._pair[self._off].all()

    def _s(self, x):
        diff, s = _pair_diff(x)
        return diff, np.where(self._off, s, 1.0)

    def __call__(self, x, v, t=0.0):
        diff, s = self._s(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            coef = (2.0 * self.a) * self.weights * self.kernel.ds(s, self._h)
        if self._sparse:
            # Pairs that do not interact stay out even where φ' is infinite (0·∞).
            coef = np.where(self._pair, coef, 0.0)
        return -np.einsum("...ij,...ijk->...ik", coef, diff)

    def potential(self, x):
        """``1/2 Σ_i Σ_{j≠i} w_ij Θ(x_ij)``, the second term of eq. (17)."""
        _, s = self._s(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            theta = self.a * self.weights * self.kernel.value(s, self._h)
        if self._sparse:
            theta = np.where(self._pair, theta, 0.0)
        return 0.5 * theta.sum(axis=(-1, -2))


class VelocityConsensusTerm(Term):
    """Velocity law ``u_i^v = -Σ_j a_ij Ψ(v_i - v_j)``, ``Ψ(e) = β e/(1+||e||^2)`` (eqs. 11-12).

    The minus sign, lost by the OCR of eq. (11), is required by eq. (21).
    """

    name = "velocity"

    def __init__(self, beta: float, adjacency: np.ndarray):
        self.beta = float(beta)
        self.adjacency = np.asarray(adjacency, dtype=float)

    def __call__(self, x, v, t=0.0):
        e = v[..., :, None, :] - v[..., None, :, :]
        psi = velocity_adjust(e, self.beta)
        return -np.einsum("ij,...ijk->...ik", self.adjacency, psi)


def obstacle_offsets(x, field: ObstacleField, t=0.0, moving: bool | None = None) -> np.ndarray:
    """``x_i - O_k(t)``, shape ``(..., n, m, d)``, for positions ``x`` ``(..., n, d)``;
    for an obstacle with a shape, ``x_i - O_k(t) - p*``, from the core's closest point.

    Still obstacles (``moving`` False, or no obstacle of ``field`` moves): ``x_i - O_k``
    with the fixed centres, the arithmetic of a fixed world bit for bit. Moving ones
    (docs/equations.md §11.7): the centres at ``t``, a float or an array of shape ``(...)``
    (one time per state, as a result's samples).
    """
    if moving is None:
        moving = any(o.moving for o in field.obstacles)
    if not moving:
        rel = x[..., :, None, :] - field.centers
    else:
        c = centers_at(field.obstacles, t)  # (m, d), or t.shape + (m, d)
        if c.ndim > 2:
            c = c[..., None, :, :]  # against x[..., :, None, :]: one centre set per state
        rel = x[..., :, None, :] - c
    for k, o in enumerate(field.obstacles):
        if o.shape is not None:  # from the core's closest point (docs/equations.md §7)
            part = rel[..., k, :]
            flat = part.reshape(-1, part.shape[-1])
            p, _ = o.shape.closest(flat)
            rel[..., k, :] = (flat - p).reshape(part.shape)
    return rel


class ObstacleAvoidanceTerm(Term):
    """Obstacle law ``u_i^o = -Σ_k ∇_{x_i} U_k(x_i)`` (eqs. 13-15), summed over obstacles.

    ``∇_{x_i} U_k = -4γ (R_k^2 - r_k^2)(R_k^2 - δ^2)/(δ^2 - r_k^2)^3 (x_i - O_k)``
    for ``r_k < δ <= R_k`` and zero beyond ``R_k``. The paper writes one obstacle;
    several are summed. A moving obstacle (docs/equations.md §11.7) enters with its centre
    ``O_k(t)``: ``U_k(x_i, t)`` is eq. (14) with ``δ = ||x_i - O_k(t)||``.
    """

    name = "obstacle"

    def __init__(self, gamma: float, field: ObstacleField):
        self.gamma, self.field = float(gamma), field
        self.moving = any(o.moving for o in field.obstacles)

    def __call__(self, x, v, t=0.0):
        f = self.field
        if len(f) == 0:
            return np.zeros_like(x)
        diff = obstacle_offsets(x, f, t, self.moving)  # (..., n, m, d)
        q = np.einsum("...k,...k->...", diff, diff)
        coef = 2.0 * obstacle_potential_ds(q, f.radius, f.detection_radius, self.gamma)
        return -np.einsum("...im,...imk->...ik", coef, diff)

    def potential(self, x, t=0.0):
        """``Σ_i Σ_k U_k(x_i, t)``, the third term of eq. (17) (``t`` matters only for
        moving obstacles, §11.7)."""
        f = self.field
        if len(f) == 0:
            return np.zeros(x.shape[:-2])
        diff = obstacle_offsets(x, f, t, self.moving)
        q = np.einsum("...k,...k->...", diff, diff)
        u = obstacle_potential(q, f.radius, f.detection_radius, self.gamma)
        return u.sum(axis=(-1, -2))


class ReferenceVelocityTerm(Term):
    """Departure from eq. (16): ``u_i^r = -k_r (v_i - v_ref(t))`` on a chosen set of agents.

    The paper's protocol has no reference: with zero mean initial velocity the
    group never travels to its obstacles. This term lets chosen agents (leaders)
    track ``v_ref``, which the velocity consensus spreads to the rest, for
    formation tracking.

    Parameters
    ----------
    gain
        ``k_r >= 0``.
    velocity
        ``(d,)`` constant reference velocity in m/s, or ``(K, d)`` knots of a
        piecewise-linear schedule at ``times``.
    mask
        ``(n,)`` booleans: which agents apply the term.
    times
        ``(K,)`` increasing knot times in s for a schedule; ``v_ref`` is held
        constant before the first and after the last knot.
    """

    name = "reference"

    def __init__(
        self, gain: float, velocity: np.ndarray, mask: np.ndarray, times: np.ndarray | None = None
    ):
        self.gain = float(gain)
        self.velocity = np.asarray(velocity, dtype=float)
        self.times = None if times is None else np.asarray(times, dtype=float)
        self.mask = np.asarray(mask, dtype=bool)

    def reference_velocity(self, t) -> np.ndarray:
        """``v_ref(t)``, shape ``t.shape + (d,)``."""
        if self.times is None:
            return np.broadcast_to(self.velocity, np.shape(t) + self.velocity.shape[-1:])
        cols = [
            np.interp(t, self.times, self.velocity[:, k]) for k in range(self.velocity.shape[1])
        ]
        return np.stack(cols, axis=-1)

    def reference_displacement(self, t) -> np.ndarray:
        """``∫_0^t v_ref(τ) dτ``, shape ``t.shape + (d,)`` (exact for the schedule)."""
        t = np.asarray(t, dtype=float)
        if self.times is None:
            return t[..., None] * self.velocity
        tk, vk, cum, slope = self.displacement_knots()
        k = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, tk.size - 1)
        tau = (t - tk[k])[..., None]
        out = cum[k] + vk[k] * tau + 0.5 * slope[k] * tau**2
        before = (t < tk[0])[..., None]
        return np.where(before, t[..., None] * vk[0], out)

    def displacement_knots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The schedule's tables for :meth:`reference_displacement` (``times`` given).

        Returns knot times ``tk`` ``(K',)`` (``t = 0`` prepended when the first knot is
        later: ``v_ref`` is constant before it), their velocities ``vk``, the integral
        ``cum`` of ``v_ref`` up to each knot and the slope of ``v_ref`` after it, each
        ``(K', d)``. The compiled backends read the same tables.
        """
        tk, vk = self.times, self.velocity
        if tk[0] > 0:
            tk, vk = np.concatenate([[0.0], tk]), np.vstack([vk[:1], vk])
        seg = np.diff(tk)[:, None] * 0.5 * (vk[1:] + vk[:-1])
        cum = np.vstack([np.zeros((1, vk.shape[1])), np.cumsum(seg, axis=0)])
        slope = np.zeros_like(vk)
        slope[:-1] = np.diff(vk, axis=0) / np.diff(tk)[:, None]
        return tk, vk, cum, slope

    def __call__(self, x, v, t=0.0):
        vref = self.reference_velocity(t)[..., None, :]
        return -self.gain * (v - vref) * self.mask[:, None]


class PaperProtocol(Protocol):
    """The paper's consensus protocol, eq. (16), as a sum of its three laws.

    Parameters
    ----------
    formation, velocity, obstacle
        The terms of eqs. (10), (11) and (15).
    reference
        Optional departure term for formation tracking (not in the paper).

    Notes
    -----
    The Lyapunov candidate is eq. (17),
    ``V = 1/2 Σ ||v_i||^2 + 1/2 Σ_i Σ_{j≠i} Θ(x_ij) + Σ_i Σ_k U_k(x_i)``.
    With ``pairs="all"`` and no reference term, along solutions
    ``dV/dt = -Σ_i v_i · Σ_j a_ij Ψ(v_i - v_j)`` exactly (:meth:`lyapunov_rate`).
    """

    name = "paper"

    def __init__(
        self,
        formation: FormationTerm,
        velocity: VelocityConsensusTerm,
        obstacle: ObstacleAvoidanceTerm,
        reference: ReferenceVelocityTerm | None = None,
    ):
        self.formation, self.velocity, self.obstacle = formation, velocity, obstacle
        self.reference = reference
        terms = (formation, velocity, obstacle)
        self.terms = terms + ((reference,) if reference is not None else ())

    def lyapunov(self, x, v, t=0.0):
        """``V(x, v)`` of eq. (17), shape ``(...)`` for states ``(..., n, d)``; ``t`` (a
        float or ``(...)``) places moving obstacles (§11.7) and is not read otherwise."""
        kinetic = 0.5 * np.einsum("...ik,...ik->...", v, v)
        return kinetic + self.formation.potential(x) + self.obstacle.potential(x, t)

    def lyapunov_rate(self, x, v, t=0.0):
        """``dV/dt`` along the closed loop from docs/equations.md §9: ``Σ_i v_i · (u_i^v + u_i^r)``.

        Exact when the formation weights are symmetric (``pairs="all"``).
        """
        u = self.velocity(x, v)
        if self.reference is not None:
            u = u + self.reference(x, v, t)
        return np.einsum("...ik,...ik->...", v, u)
