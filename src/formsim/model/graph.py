"""Directed, weighted communication graphs (Wang & Li 2020, Section 2).

Convention: ``a_ij > 0`` iff agent ``i`` *receives* information from agent ``j``
(the edge ``j -> i``). The Laplacian is ``L = D - A`` with ``D`` the in-degrees
(row sums of ``A``).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from functools import cached_property

import numpy as np

from ..checks import describe, integer, real_scalar, square_matrix
from ..errors import FormsimError, FormsimTypeError, FormsimWarning

__all__ = ["Graph"]

KINDS = ("ring", "undirected-ring", "complete", "path", "star")


class Graph:
    """A directed weighted graph over ``n`` agents.

    Parameters
    ----------
    adjacency
        ``(n, n)`` non-negative weights; ``adjacency[i, j] > 0`` means agent
        ``i`` receives from agent ``j``. The diagonal must be zero.
    field
        Name used in error messages.

    Raises
    ------
    FormsimError
        For a non-square, non-finite or negative matrix, or a self-loop.

    Warns
    -----
    FormsimWarning
        If the graph has no directed spanning tree (consensus cannot be reached).
    """

    __slots__ = ("adjacency", "__dict__")

    def __init__(self, adjacency, *, field: str = "graph.adjacency", warn: bool = True):
        a = square_matrix(field, adjacency)
        if a.shape[0] < 1:
            raise FormsimError(field, "needs at least one agent")
        neg = np.argwhere(a < 0)
        if len(neg):
            i, j = neg[0]
            raise FormsimError(field, f"entry [{i}][{j}] is {a[i, j]:g}; weights must be >= 0")
        diag = np.flatnonzero(np.diag(a))
        if len(diag):
            i = diag[0]
            raise FormsimError(
                field, f"entry [{i}][{i}] is a self-loop ({a[i, i]:g}); set the diagonal to 0"
            )
        a.setflags(write=False)
        self.adjacency = a
        if warn and self.n > 1 and not self.has_spanning_tree:
            warnings.warn(
                f"{field}: the graph has no directed spanning tree, so velocity consensus "
                "cannot be reached; add edges so that some agent reaches all others",
                FormsimWarning,
                stacklevel=2,
            )

    # -- constructors -------------------------------------------------------
    @classmethod
    def from_edges(
        cls, n: int, edges: Iterable, *, field: str = "graph.edges", warn: bool = True
    ) -> Graph:
        """Build from ``(j, i)`` or ``(j, i, weight)`` edges: ``j -> i``, i receives from j.

        Agents are numbered from 0.
        """
        n = integer("n", n, minimum=1)
        if isinstance(edges, str | bytes | dict) or not isinstance(edges, Iterable):
            raise FormsimTypeError(
                field, f"must be a list of [from, to(, weight)], got {describe(edges)}"
            )
        a = np.zeros((n, n))
        for k, e in enumerate(edges):
            if not isinstance(e, list | tuple | np.ndarray) or len(e) not in (2, 3):
                raise FormsimError(f"{field}[{k}]", "each edge is [from, to] or [from, to, weight]")
            e = tuple(e)
            src, dst = e[0], e[1]
            w = real_scalar(f"{field}[{k}] weight", e[2]) if len(e) == 3 else 1.0
            for name, node in (("from", src), ("to", dst)):
                if isinstance(node, bool) or not isinstance(node, int | np.integer):
                    raise FormsimError(f"{field}[{k}]", f"'{name}' ({node!r}) must be an integer")
                if not 0 <= node < n:
                    raise FormsimError(f"{field}[{k}]", f"agent {node} is out of range 0..{n - 1}")
            a[dst, src] = w
        return cls(a, field=field, warn=warn)

    @classmethod
    def from_networkx(cls, g, *, weight: str = "weight", warn: bool = True) -> Graph:
        """Build from a ``networkx.DiGraph`` whose edge ``u -> v`` means v receives from u.

        Nodes are ordered as ``sorted(g.nodes)``.
        """
        import networkx as nx

        if not isinstance(g, nx.Graph):
            raise FormsimTypeError("graph", f"expected a networkx graph, got {type(g).__name__}")
        if not isinstance(weight, str):
            raise FormsimTypeError(
                "weight", f"expected an edge attribute name, got {describe(weight)}"
            )
        try:
            nodes = sorted(g.nodes)
        except TypeError:
            raise FormsimError(
                "graph", "node labels must be sortable (all numbers or all strings)"
            ) from None
        # nx gives A[u, v] for edge u -> v; formsim wants a[v, u].
        a = nx.to_numpy_array(g, nodelist=nodes, weight=weight).T
        return cls(a, field="graph", warn=warn)

    @classmethod
    def kind(cls, name: str, n: int, *, weight: float = 1.0, warn: bool = True) -> Graph:
        """A named topology.

        ``ring``: directed ring, agent i receives from i-1 (the paper's eq. 25);
        ``undirected-ring``; ``complete``; ``path``: i receives from i-1, rooted
        at agent 0; ``star``: every agent receives from agent 0.
        """
        if not isinstance(name, str) or name not in KINDS:
            raise FormsimError(
                "graph.kind", f"unknown kind {describe(name)}; choose one of {KINDS}"
            )
        n = integer("graph.kind", n)
        if n < 1:
            raise FormsimError("graph.kind", f"agent count ({n!r}) must be a positive integer")
        weight = real_scalar("graph.weight", weight, positive=True)
        a = np.zeros((n, n))
        idx = np.arange(n)
        if n > 1:
            if name == "ring":
                a[idx, (idx - 1) % n] = weight
            elif name == "undirected-ring":
                a[idx, (idx - 1) % n] = weight
                a[idx, (idx + 1) % n] = weight
            elif name == "complete":
                a[:] = weight
            elif name == "path":
                a[idx[1:], idx[:-1]] = weight
            elif name == "star":
                a[1:, 0] = weight
        np.fill_diagonal(a, 0.0)
        return cls(a, warn=warn)

    # -- properties ---------------------------------------------------------
    @property
    def n(self) -> int:
        """Number of agents."""
        return self.adjacency.shape[0]

    @cached_property
    def laplacian(self) -> np.ndarray:
        """``L = D - A`` with ``D = diag(sum_j a_ij)`` (in-degrees), shape ``(n, n)``."""
        lap = np.diag(self.adjacency.sum(axis=1)) - self.adjacency
        lap.setflags(write=False)
        return lap

    @cached_property
    def roots(self) -> tuple[int, ...]:
        """Agents from which information reaches every agent (roots of spanning trees).

        Information flows ``j -> i`` where ``a_ij > 0``. Roots exist iff the
        condensation into strongly connected components has exactly one source
        component; its members are the roots.
        """
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components

        flow = csr_matrix(self.adjacency.T > 0)  # flow[j, i]: j sends to i
        n_comp, label = connected_components(flow, directed=True, connection="strong")
        src, dst = flow.nonzero()
        receives = np.zeros(n_comp, dtype=bool)
        cross = label[src] != label[dst]
        receives[label[dst][cross]] = True
        sources = np.flatnonzero(~receives)
        if sources.size != 1:
            return ()
        return tuple(int(i) for i in np.flatnonzero(label == sources[0]))

    @property
    def has_spanning_tree(self) -> bool:
        """Whether a directed spanning tree exists (some agent reaches all others)."""
        return len(self.roots) > 0

    @property
    def is_balanced(self) -> bool:
        """Whether every agent's weighted in-degree equals its out-degree."""
        a = self.adjacency
        return bool(np.allclose(a.sum(axis=1), a.sum(axis=0), rtol=1e-12, atol=1e-12))

    @property
    def is_symmetric(self) -> bool:
        """Whether ``A = A^T`` (an undirected graph)."""
        return bool(np.array_equal(self.adjacency, self.adjacency.T))

    def to_networkx(self):
        """The graph as a ``networkx.DiGraph`` with edges ``j -> i`` weighted ``a_ij``."""
        import networkx as nx

        return nx.from_numpy_array(self.adjacency.T, create_using=nx.DiGraph)

    def __eq__(self, other) -> bool:
        return isinstance(other, Graph) and np.array_equal(self.adjacency, other.adjacency)

    __hash__ = None

    def __repr__(self) -> str:
        m = int((self.adjacency > 0).sum())
        return f"Graph(n={self.n}, edges={m}, spanning_tree={self.has_spanning_tree})"
