"""Displacement-based second-order consensus formation (Ren & Beard 2008).

    u_i = -Σ_j a_ij [ k_p ((x_i - x_j) - (p_i - p_j)) + k_v (v_i - v_j) ]

with offsets ``p`` from the formation template. On a directed graph with a spanning
tree it reaches ``x_i - x_j -> p_i - p_j`` when ``k_v^2 / k_p`` exceeds
``max Im(μ)^2 / (Re(μ) |μ|^2)`` over the Laplacian's non-zero eigenvalues μ
(Ren & Atkins 2007; Yu, Chen & Cao 2010). For fairness it is combined with the
paper's obstacle term.

References
----------
W. Ren and R. W. Beard, *Distributed Consensus in Multi-vehicle Cooperative Control*,
Springer, 2008, ch. 4.
"""

from __future__ import annotations

import numpy as np

from .base import Term

__all__ = ["LinearConsensusTerm", "consensus_gain_margin"]


class LinearConsensusTerm(Term):
    """``u_i = -Σ_j a_ij [k_p ((x_i - x_j) - (p_i - p_j)) + k_v (v_i - v_j)]``.

    Parameters
    ----------
    adjacency
        ``(n, n)``, ``a_ij > 0``: i receives from j.
    offsets
        ``(n, d)`` template positions ``p`` (any translation of the formation).
    k_p, k_v
        Position and velocity gains, > 0.
    """

    name = "consensus"

    def __init__(self, adjacency: np.ndarray, offsets: np.ndarray, k_p: float, k_v: float):
        a = np.asarray(adjacency, dtype=float)
        self.laplacian = np.diag(a.sum(axis=1)) - a
        self.offsets = np.asarray(offsets, dtype=float)
        self.k_p, self.k_v = float(k_p), float(k_v)

    def __call__(self, x, v, t=0.0):
        # -Σ_j a_ij (z_i - z_j) = -(L z)_i
        ex = x - self.offsets
        return -(
            self.k_p * np.einsum("ij,...jk->...ik", self.laplacian, ex)
            + self.k_v * np.einsum("ij,...jk->...ik", self.laplacian, v)
        )


def consensus_gain_margin(adjacency: np.ndarray) -> float:
    """The smallest ``k_v^2 / k_p`` for which the linear protocol reaches consensus.

    ``max Im(μ)^2 / (Re(μ) |μ|^2)`` over the non-zero Laplacian eigenvalues ``μ``.
    """
    a = np.asarray(adjacency, dtype=float)
    mu = np.linalg.eigvals(np.diag(a.sum(axis=1)) - a)
    mu = mu[np.abs(mu) > 1e-9]
    if mu.size == 0:
        return 0.0
    return float(np.max(mu.imag**2 / (mu.real * np.abs(mu) ** 2)))
