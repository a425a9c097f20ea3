"""Graph (model/graph.py): adjacency conventions, kinds, Laplacian, roots, networkx, errors."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from formsim import FormsimError, FormsimWarning, Graph
from helpers import RING4


def test_graph_paper_ring():
    g = Graph(RING4)
    assert g.n == 4
    assert g.roots == (0, 1, 2, 3)
    assert g.has_spanning_tree and g.is_balanced and not g.is_symmetric
    assert g == Graph.kind("ring", 4)
    assert np.array_equal(g.laplacian, np.diag([1.0] * 4) - np.array(RING4))


def test_graph_from_edges_direction_and_weights():
    # Edge (j, i) means j -> i: agent i receives from j, so a_ij > 0.
    g = Graph.from_edges(3, [(0, 1), (1, 2, 2.5)])
    expect = np.zeros((3, 3))
    expect[1, 0], expect[2, 1] = 1.0, 2.5
    assert np.array_equal(g.adjacency, expect)
    assert g.roots == (0,)
    assert Graph.from_edges(3, [(0, 1), (1, 2)]) == Graph.kind("path", 3)


@pytest.mark.parametrize("name", ["ring", "undirected-ring", "complete", "path", "star"])
@pytest.mark.parametrize("n", [2, 5])
def test_graph_kinds(name, n):
    g = Graph.kind(name, n, weight=0.5)
    a = g.adjacency
    assert a.shape == (n, n) and np.all(np.diag(a) == 0)
    assert set(np.unique(a)) <= {0.0, 0.5}
    assert np.allclose(g.laplacian.sum(axis=1), 0.0, atol=1e-15)
    assert g.has_spanning_tree
    expected_roots = {
        "ring": tuple(range(n)),
        "undirected-ring": tuple(range(n)),
        "complete": tuple(range(n)),
        "path": (0,),
        "star": (0,),
    }[name]
    assert g.roots == expected_roots
    symmetric = name in ("undirected-ring", "complete") or (n == 2 and name == "ring")
    assert g.is_symmetric == symmetric
    assert g.is_balanced == (name in ("ring", "undirected-ring", "complete"))


def test_graph_path_and_star_edges():
    assert np.array_equal(Graph.kind("path", 3).adjacency, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert np.array_equal(Graph.kind("star", 3).adjacency, [[0, 0, 0], [1, 0, 0], [1, 0, 0]])


def test_laplacian_rows_sum_to_zero_random_digraph():
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 3, size=(7, 7)) * (rng.uniform(size=(7, 7)) < 0.5)
    np.fill_diagonal(a, 0)
    a[np.arange(1, 7), np.arange(6)] += 1.0  # a path rooted at 0 guarantees a tree
    g = Graph(a)
    assert np.allclose(g.laplacian.sum(axis=1), 0.0, atol=1e-13)
    assert np.allclose(np.diag(g.laplacian), a.sum(axis=1))
    assert 0 in g.roots


def test_graph_networkx_round_trip():
    rng = np.random.default_rng(1)
    a = rng.uniform(0.5, 2, size=(5, 5)) * (rng.uniform(size=(5, 5)) < 0.6)
    np.fill_diagonal(a, 0)
    a[np.arange(1, 5), np.arange(4)] = 1.0
    g = Graph(a)
    nxg = g.to_networkx()
    assert isinstance(nxg, nx.DiGraph)
    # Edge j -> i in networkx carries a_ij.
    for j, i, w in nxg.edges(data="weight"):
        assert a[i, j] == w
    assert Graph.from_networkx(nxg) == g


def test_graph_from_networkx_convention():
    dg = nx.DiGraph()
    dg.add_edge("a", "b", weight=2.0)  # b receives from a
    dg.add_edge("b", "c")
    g = Graph.from_networkx(dg)
    assert g.adjacency[1, 0] == 2.0 and g.adjacency[2, 1] == 1.0
    assert g.adjacency.sum() == 3.0
    assert g.roots == (0,)


def test_graph_without_spanning_tree_warns():
    # Two agents that both listen to nobody: no agent reaches all others.
    with pytest.warns(FormsimWarning, match="no directed spanning tree"):
        g = Graph([[0, 0, 0], [1, 0, 0], [0, 0, 0]])
    assert g.roots == () and not g.has_spanning_tree
    with pytest.warns(FormsimWarning, match="graph.edges: the graph has no directed"):
        Graph.from_edges(4, [(0, 1), (2, 3)])
    assert Graph([[0, 0], [0, 0]], warn=False).roots == ()


def test_graph_is_balanced():
    assert Graph.kind("ring", 5).is_balanced
    assert Graph([[0, 2, 0], [0, 0, 2], [2, 0, 0]]).is_balanced
    assert not Graph([[0, 2, 0], [0, 0, 1], [1, 0, 0]]).is_balanced
    assert not Graph.kind("star", 4).is_balanced


@pytest.mark.parametrize(
    "adjacency, match",
    [
        ([[0, 1], [1, 0], [0, 0]], r"graph\.adjacency: must be square, got shape \(3, 2\)"),
        ([[1, 0], [1, 0]], r"graph\.adjacency: entry \[0\]\[0\] is a self-loop"),
        ([[0, -1], [1, 0]], r"graph\.adjacency: entry \[0\]\[1\] is -1; weights must be >= 0"),
        ([[0, np.nan], [1, 0]], r"graph\.adjacency: entry \[0\]\[1\] is nan"),
        ([[0, np.inf], [1, 0]], r"graph\.adjacency: entry \[0\]\[1\] is inf"),
        ([1, 0], r"graph\.adjacency: expected a list of equal-length rows"),
        ([[0, 1], [1]], r"graph\.adjacency: expected a \(nested\) list of numbers"),
    ],
)
def test_graph_rejects_bad_adjacency(adjacency, match):
    with pytest.raises(FormsimError, match=match):
        Graph(adjacency)


def test_graph_constructor_errors():
    with pytest.raises(FormsimError, match=r"graph\.kind: unknown kind 'rng'"):
        Graph.kind("rng", 3)
    with pytest.raises(FormsimError, match=r"graph\.kind: agent count \(0\)"):
        Graph.kind("ring", 0)
    with pytest.raises(FormsimError, match=r"graph\.edges\[1\]: agent 3 is out of range 0\.\.2"):
        Graph.from_edges(3, [(0, 1), (1, 3)])
    with pytest.raises(FormsimError, match=r"graph\.edges\[0\]: each edge is \[from, to\]"):
        Graph.from_edges(3, [(0, 1, 2, 3)])
    with pytest.raises(FormsimError, match=r"graph\.edges\[0\]: 'from' \(0\.5\) must be an int"):
        Graph.from_edges(3, [(0.5, 1)])
    with pytest.raises(FormsimError, match=r"graph\.edges: entry \[1\]\[1\] is a self-loop"):
        Graph.from_edges(3, [(1, 1)])
