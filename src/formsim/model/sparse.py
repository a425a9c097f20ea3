"""Sparse graphs and formations for large swarms: ``O(N k)`` storage, no ``n x n`` matrix.

A scenario above :data:`formsim.scenario.generators.SPARSE_MIN_AGENTS` agents whose graph
comes from the ``knn`` generator and whose formation law sums over the graph
(``formation.pairs = "graph"``, docs/equations.md §5) stores these instead of
:class:`~formsim.model.graph.Graph` and :class:`~formsim.model.formation.Formation`.
Convention as for :class:`~formsim.model.graph.Graph`: row ``i`` of the CSR arrays lists
the agents ``j`` that agent ``i`` receives from (``a_ij > 0``).
"""

from __future__ import annotations

import warnings
from functools import cached_property

import numpy as np

from ..errors import FormsimError, FormsimWarning

__all__ = ["SparseGraph", "SparseFormation"]


class SparseGraph:
    """A directed weighted graph over ``n`` agents in CSR form.

    Parameters
    ----------
    indptr : ndarray of int64, shape (n + 1,)
    indices : ndarray of int64, shape (nnz,)
        Row ``i`` is ``indices[indptr[i]:indptr[i + 1]]`` (sorted): the agents it receives from.
    weights : ndarray, shape (nnz,)
        ``a_ij > 0``.
    symmetric : bool
        Whether the edge set was made symmetric (``a_ij = a_ji``), as the generator says.
    """

    __slots__ = ("indptr", "indices", "weights", "symmetric", "__dict__")

    def __init__(self, indptr, indices, weights, *, symmetric: bool, field="graph", warn=True):
        self.indptr = np.ascontiguousarray(indptr, dtype=np.int64)
        self.indices = np.ascontiguousarray(indices, dtype=np.int64)
        self.weights = np.ascontiguousarray(weights, dtype=float)
        self.symmetric = bool(symmetric)
        for arr in (self.indptr, self.indices, self.weights):
            arr.setflags(write=False)
        if self.weights.shape != self.indices.shape:
            raise FormsimError(field, "needs one weight per edge")
        if warn and self.n > 1 and not self.has_spanning_tree:
            warnings.warn(
                f"{field}: the graph has no directed spanning tree, so velocity consensus "
                "cannot be reached; add edges so that some agent reaches all others",
                FormsimWarning,
                stacklevel=2,
            )

    @property
    def n(self) -> int:
        """Number of agents."""
        return self.indptr.size - 1

    @property
    def nnz(self) -> int:
        """Number of edges."""
        return int(self.indices.size)

    @cached_property
    def rows(self) -> np.ndarray:
        """The receiving agent of every edge, ``(nnz,)`` (the CSR row index)."""
        r = np.repeat(np.arange(self.n, dtype=np.int64), np.diff(self.indptr))
        r.setflags(write=False)
        return r

    def csr(self):
        """The adjacency as a ``scipy.sparse.csr_matrix`` (``A[i, j] = a_ij``)."""
        from scipy.sparse import csr_matrix

        return csr_matrix((self.weights, self.indices, self.indptr), shape=(self.n, self.n))

    @cached_property
    def has_spanning_tree(self) -> bool:
        """Whether some agent reaches all others (one source strongly connected component)."""
        from scipy.sparse.csgraph import connected_components

        flow = self.csr().T.tocsr()  # flow[j, i]: j sends to i
        n_comp, label = connected_components(flow, directed=True, connection="strong")
        if n_comp == 1:
            return True
        src, dst = flow.nonzero()
        receives = np.zeros(n_comp, dtype=bool)
        cross = label[src] != label[dst]
        receives[label[dst][cross]] = True
        return int((~receives).sum()) == 1

    def __repr__(self) -> str:
        return f"SparseGraph(n={self.n}, edges={self.nnz}, symmetric={self.symmetric})"


class SparseFormation:
    """A formation given by template points, with desired distances on graph edges only.

    ``h_ij = ||p_i - p_j||`` of the template ``p`` for every edge of the graph
    (``formation.pairs = "graph"``: the formation law never reads other pairs). Being the
    template's own distances, they are realisable by construction (the template realises
    them), so the classical-MDS test of :class:`~formsim.model.formation.Formation` is
    replaced by the template-consistency checks of :func:`template_distances`.

    Parameters
    ----------
    points : ndarray, shape (n, d)
        The template (stored centred, like :attr:`Formation.points`).
    edge_distances : ndarray, shape (nnz,)
        ``h`` on the edges of the graph, aligned with its CSR ``indices``.
    """

    __slots__ = ("_points", "edge_distances", "dim")

    def __init__(self, points: np.ndarray, edge_distances: np.ndarray):
        pts = np.asarray(points, dtype=float)
        pts = pts - pts.mean(axis=0)
        h = np.ascontiguousarray(edge_distances, dtype=float)
        pts.setflags(write=False)
        h.setflags(write=False)
        self._points, self.edge_distances, self.dim = pts, h, int(pts.shape[1])

    @property
    def n(self) -> int:
        return self._points.shape[0]

    @property
    def points(self) -> np.ndarray:
        """The centred template, ``(n, d)``."""
        return self._points

    def edge_error(self, x: np.ndarray, graph: SparseGraph) -> float:
        """``max over edges of | ||x_i - x_j|| - h_ij |`` at positions ``x`` ``(n, d)``."""
        if graph.nnz == 0:
            return 0.0
        diff = x[graph.rows] - x[graph.indices]
        return float(np.abs(np.sqrt(np.einsum("ij,ij->i", diff, diff)) - self.edge_distances).max())

    def __repr__(self) -> str:
        return f"SparseFormation(n={self.n}, dim={self.dim}, edges={self.edge_distances.size})"


def template_distances(points: np.ndarray, rows: np.ndarray, cols: np.ndarray, field: str):
    """``||p_i - p_j||`` on the edges ``(rows, cols)``, checked: finite and ``> 0``.

    The template-consistency check that replaces classical MDS above the sparse threshold:
    the desired distances are the template's, so they are realisable; what can go wrong is
    two template points at one place (a zero desired distance) or an overflow.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        diff = points[rows] - points[cols]
        h = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    scale = max(1.0, float(np.abs(points).max())) if points.size else 1.0
    bad = np.flatnonzero(~(h > 1e-12 * scale) | ~np.isfinite(h))
    if bad.size:
        p = int(bad[0])
        raise FormsimError(
            field,
            f"template points {int(rows[p])} and {int(cols[p])} coincide; template points must "
            "differ (a desired distance of 0)",
        )
    return h
