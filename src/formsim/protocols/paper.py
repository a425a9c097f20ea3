"""Wang & Li 2020, eq. (16): ``u_i = u_i^x + u_i^v + u_i^o`` (+ the optional reference term)."""

from __future__ import annotations

import numpy as np

from .base import Protocol
from .terms import (
    FormationTerm,
    ObstacleAvoidanceTerm,
    ReferenceVelocityTerm,
    VelocityConsensusTerm,
)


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

    def lyapunov(self, x, v):
        """``V(x, v)`` of eq. (17), shape ``(...)`` for states ``(..., n, d)``."""
        kinetic = 0.5 * np.einsum("...ik,...ik->...", v, v)
        return kinetic + self.formation.potential(x) + self.obstacle.potential(x)

    def lyapunov_rate(self, x, v, t=0.0):
        """``dV/dt`` along the closed loop from EQUATIONS.md §9: ``Σ_i v_i · (u_i^v + u_i^r)``.

        Exact when the formation weights are symmetric (``pairs="all"``).
        """
        u = self.velocity(x, v)
        if self.reference is not None:
            u = u + self.reference(x, v, t)
        return np.einsum("...ik,...ik->...", v, u)


class SumProtocol(Protocol):
    """A protocol that is a plain sum of terms, with the paper's V (eq. 17) as its energy.

    Used for the rival protocols so that every protocol is measured by the same ``V``.

    Parameters
    ----------
    name
        The protocol's name.
    terms
        Its terms.
    energy
        A :class:`PaperProtocol` whose ``lyapunov`` gives ``V``.
    """

    def __init__(self, name: str, terms, energy: PaperProtocol):
        self.name, self.terms, self._energy = name, tuple(terms), energy

    def lyapunov(self, x, v):
        return self._energy.lyapunov(x, v)
