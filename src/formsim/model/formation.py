"""Desired formations: the matrix ``h`` of inter-agent distances (Wang & Li 2020, Section 2).

A formation is realisable in ``R^d`` iff ``h`` is a Euclidean distance matrix of
embedding dimension ``<= d``: the Gram matrix ``G = -1/2 J (h∘h) J`` (``J`` the
centring matrix) is positive semidefinite with rank ``<= d`` (classical MDS).
"""

from __future__ import annotations

import numpy as np

from ..checks import COORDINATE_LIMIT, bounded, integer, real_array, real_scalar, square_matrix
from ..errors import FormsimError

__all__ = ["Formation"]

SHAPES = ("polygon", "line", "grid", "wedge", "tetrahedron", "octahedron", "cube")
#: The solid shapes and the number of agents each fixes (they need 3-D agents).
SOLIDS = {"tetrahedron": 4, "octahedron": 6, "cube": 8}


class Formation:
    """A desired formation given by its distance matrix.

    Parameters
    ----------
    distances
        ``(n, n)`` symmetric matrix ``h`` with zero diagonal and ``h_ij > 0``.
    dim
        Dimension of the space the agents live in; ``h`` must be realisable there.
    rel_tol
        Tolerance of the realisability test, relative to the largest Gram eigenvalue.

    Raises
    ------
    FormsimError
        If ``h`` is non-square, non-symmetric, has a non-zero diagonal, a negative
        or zero off-diagonal entry, or is not realisable in ``R^dim``.
    """

    __slots__ = ("distances", "dim", "_points")

    def __init__(
        self, distances, dim: int, *, field: str = "formation.distances", rel_tol: float = 1e-8
    ):
        h = square_matrix(field, distances)
        n = h.shape[0]
        if n < 1:
            raise FormsimError(field, "needs at least one agent")
        dim = integer("dim", dim)
        if dim < 1:
            raise FormsimError("dim", f"({dim!r}) must be a positive integer")
        rel_tol = real_scalar("rel_tol", rel_tol, positive=True)
        bounded(field, h)
        diag = np.flatnonzero(np.diag(h))
        if len(diag):
            i = diag[0]
            raise FormsimError(field, f"entry [{i}][{i}] is {h[i, i]:g}; the diagonal must be 0")
        asym = np.argwhere(~np.isclose(h, h.T, rtol=1e-12, atol=1e-12))
        if len(asym):
            i, j = asym[0]
            raise FormsimError(
                field,
                f"entries [{i}][{j}] ({h[i, j]:g}) and [{j}][{i}] ({h[j, i]:g}) differ; "
                "h must be symmetric",
            )
        off = ~np.eye(n, dtype=bool)
        bad = np.argwhere(off & (h <= 0))
        if len(bad):
            i, j = bad[0]
            raise FormsimError(
                field, f"entry [{i}][{j}] is {h[i, j]:g}; desired distances must be > 0"
            )
        h = 0.5 * (h + h.T)
        points = _embed(h, dim, rel_tol, field)
        h.setflags(write=False)
        points.setflags(write=False)
        self.distances = h
        self.dim = int(dim)
        self._points = points

    # -- constructors -------------------------------------------------------
    @classmethod
    def from_points(cls, points, *, field: str = "formation.template") -> Formation:
        """Formation whose ``h`` is the pairwise distances of template ``points`` ``(n, d)``."""
        p = real_array(field, points, ndim=2)
        if p.shape[0] < 1 or p.shape[1] < 1:
            raise FormsimError(field, f"needs at least one point of dimension >= 1, got {p.shape}")
        bounded(field, p, COORDINATE_LIMIT / 2)
        h = np.sqrt(((p[:, None, :] - p[None, :, :]) ** 2).sum(-1))
        close = np.argwhere(np.triu(h <= 1e-12 * max(1.0, h.max()), 1))
        if len(close):
            i, j = close[0]
            raise FormsimError(field, f"points {i} and {j} coincide; template points must differ")
        # Points realise their own distances: no realisability test is needed, and the
        # template itself (centred) is the realisation.
        obj = cls.__new__(cls)
        h.setflags(write=False)
        pts = p - p.mean(axis=0)
        pts.setflags(write=False)
        obj.distances, obj.dim, obj._points = h, int(p.shape[1]), pts
        return obj

    @classmethod
    def shape(
        cls,
        name: str,
        n: int,
        *,
        dim: int = 2,
        side: float = 1.0,
        columns: int | None = None,
        angle: float = 90.0,
    ) -> Formation:
        """A named shape, scaled so that neighbouring agents are ``side`` apart.

        ``polygon`` (regular n-gon), ``line``, ``grid`` (``columns`` per row,
        default ``ceil(sqrt(n))``), ``wedge`` (a V of opening ``angle`` degrees,
        agent 0 at the tip), ``tetrahedron`` (n=4), ``octahedron`` (n=6), ``cube`` (n=8).
        ``dim`` pads 2-D shapes with zeros for use in 3-D.
        """
        pts = shape_points(name, n, side=side, columns=columns, angle=angle)
        dim = integer("dim", dim, minimum=1)
        if dim < pts.shape[1]:
            raise FormsimError("formation.shape", f"{name!r} needs dim >= {pts.shape[1]}")
        pts = np.pad(pts, ((0, 0), (0, dim - pts.shape[1])))
        return cls.from_points(pts, field="formation.shape")

    # -- properties ---------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of agents."""
        return self.distances.shape[0]

    @property
    def points(self) -> np.ndarray:
        """A realisation of ``h`` in ``R^dim`` (centred, from classical MDS), ``(n, dim)``."""
        return self._points

    def error(self, x: np.ndarray) -> np.ndarray:
        """Max over pairs of ``| ||x_i - x_j|| - h_ij |`` for positions ``(..., n, d)``."""
        diff = x[..., :, None, :] - x[..., None, :, :]
        dist = np.sqrt((diff**2).sum(-1))
        return np.abs(dist - self.distances).max(axis=(-1, -2))

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Formation)
            and self.dim == other.dim
            and np.array_equal(self.distances, other.distances)
        )

    __hash__ = None

    def __repr__(self) -> str:
        return f"Formation(n={self.n}, dim={self.dim})"


def _embed(h: np.ndarray, dim: int, rel_tol: float, field: str) -> np.ndarray:
    """Classical MDS: points realising ``h`` in ``R^dim``, or raise if none exist."""
    n = h.shape[0]
    if n == 1:
        return np.zeros((1, dim))
    j = np.eye(n) - 1.0 / n
    # h is bounded by COORDINATE_LIMIT (checked above), so h**2 and g are finite.
    g = -0.5 * j @ (h**2) @ j
    try:
        w, q = np.linalg.eigh(g)
    except np.linalg.LinAlgError:
        raise FormsimError(
            field,
            "the realisability test (classical MDS) did not converge; check the entries, or "
            "give formation.template points instead",
        ) from None
    w, q = w[::-1], q[:, ::-1]
    scale = max(w[0], np.finfo(float).tiny)
    tol = rel_tol * scale
    if w[-1] < -tol:
        tri = _triangle_violation(h)
        why = (
            (
                f"entries break the triangle inequality: h[{tri[0]}][{tri[2]}] > "
                f"h[{tri[0]}][{tri[1]}] + h[{tri[1]}][{tri[2]}]"
            )
            if tri
            else (f"its Gram matrix has a negative eigenvalue ({w[-1]:.3g})")
        )
        raise FormsimError(
            field,
            f"no point set realises these distances: {why}; "
            "fix the entries or give formation.template points instead",
        )
    rank = int((w > tol).sum())
    if rank > dim:
        raise FormsimError(
            field,
            f"these distances need {rank} dimensions but agents live in {dim}-D "
            f"(Gram eigenvalue {w[dim]:.3g} > 0); give distances realisable in {dim}-D",
        )
    pts = q[:, :dim] * np.sqrt(np.clip(w[:dim], 0.0, None))
    return pts


def _triangle_violation(h: np.ndarray):
    n = h.shape[0]
    for i in range(n):
        for k in range(n):
            for j in range(n):
                if h[i, j] > h[i, k] + h[k, j] + 1e-9 * h.max():
                    return (i, k, j)
    return None


def shape_points(
    name: str, n: int, *, side: float = 1.0, columns: int | None = None, angle: float = 90.0
) -> np.ndarray:
    """Template points of a named shape (see :meth:`Formation.shape`)."""
    field = "formation.shape"
    if name not in SHAPES:
        raise FormsimError(field, f"unknown shape {name!r}; choose one of {SHAPES}")
    side = real_scalar("formation.side", side, positive=True)
    n = integer(field, n)
    if n < 1:
        raise FormsimError(field, f"agent count ({n!r}) must be a positive integer")
    if name in SOLIDS and n != SOLIDS[name]:
        raise FormsimError(field, f"a {name} has {SOLIDS[name]} agents, not {n}")
    if name == "polygon":
        if n < 3:
            raise FormsimError(field, f"a polygon needs at least 3 agents, got {n}")
        radius = side / (2 * np.sin(np.pi / n))
        th = 2 * np.pi * np.arange(n) / n
        return radius * np.column_stack([np.cos(th), np.sin(th)])
    if name == "line":
        return np.column_stack([side * np.arange(n), np.zeros(n)])
    if name == "grid":
        cols = columns if columns is not None else int(np.ceil(np.sqrt(n)))
        cols = integer("formation.columns", cols)
        if cols < 1:
            raise FormsimError("formation.columns", f"({cols!r}) must be a positive integer")
        k = np.arange(n)
        return side * np.column_stack([k % cols, k // cols]).astype(float)
    if name == "wedge":
        half = np.deg2rad(real_scalar("formation.angle", angle, positive=True)) / 2
        if not half < np.pi / 2:
            raise FormsimError("formation.angle", f"({angle:g}) must be below 180 degrees")
        k = np.arange(n)
        arm = (k + 1) // 2
        sign = np.where(k % 2 == 1, 1.0, -1.0)
        return side * np.column_stack([-arm * np.cos(half), sign * arm * np.sin(half)])
    if name == "tetrahedron":
        p = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
        return p * side / (2 * np.sqrt(2))
    if name == "octahedron":
        p = np.vstack([np.eye(3), -np.eye(3)])
        return p * side / np.sqrt(2)
    # cube
    p = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    return p * side
