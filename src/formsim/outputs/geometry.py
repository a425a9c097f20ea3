"""Geometry the figures and the replay page share: formation outlines, the fit of the
desired shape to the agents, and obstacle outlines (numpy and scipy, no matplotlib)."""

from __future__ import annotations

import numpy as np

__all__ = ["formation_edges", "fit_rotation", "shape_outline"]


def formation_edges(distances: np.ndarray, rtol: float = 0.01) -> np.ndarray:
    """The pairs that outline the desired formation: each agent to its nearest neighbours.

    A pair ``(i, j)`` is an edge if ``h_ij`` is within ``rtol`` of the smallest
    desired distance of ``i`` or of ``j``: the sides of a square (not its
    diagonals), all six edges of a tetrahedron, the neighbours of a grid.

    Parameters
    ----------
    distances : ndarray, shape (n, n)
        The desired distances ``h``.

    Returns
    -------
    ndarray of int, shape (E, 2)
        Pairs ``i < j`` (from 0).
    """
    h = np.asarray(distances, dtype=float)
    n = h.shape[0]
    if n < 2:
        return np.zeros((0, 2), dtype=int)
    off = np.where(np.eye(n, dtype=bool), np.inf, h)
    near = off <= (1.0 + rtol) * off.min(axis=1, keepdims=True)
    i, j = np.nonzero(np.triu(near | near.T, 1))
    return np.column_stack([i, j])


def fit_rotation(p: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The orthogonal ``R`` ``(..., d, d)`` and the shift ``c`` ``(..., d)`` that place the
    centred points ``p`` ``(n, d)`` on the positions ``x`` ``(..., n, d)`` by least squares
    (orthogonal Procrustes): ``p @ R + c`` is the fitted formation."""
    c = x.mean(axis=-2)
    u, _, vt = np.linalg.svd(np.swapaxes(p, -1, -2) @ (x - c[..., None, :]))
    return u @ vt, c


def shape_outline(ob, c, dims, radius: float) -> np.ndarray:
    """The outline ``(K, 2)`` in the plane ``dims`` of an obstacle's core (a shape, §7)
    at centre ``c`` (already in ``dims``) grown by ``radius``: the convex hull of the
    projected vertices, each with a 48-gon of that radius (the Minkowski sum, to within
    0.2 % of the radius)."""
    from scipy.spatial import ConvexHull, QhullError

    pts = ob.shape.vertices[:, list(dims)] + np.asarray(c)
    if radius > 0:
        ang = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
        ring = radius * np.c_[np.cos(ang), np.sin(ang)]
        pts = (pts[:, None, :] + ring[None, :, :]).reshape(-1, 2)
    try:
        return pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # a bare segment, or a flat projection: its points
        return pts
