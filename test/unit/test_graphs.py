"""Unit tests of deltasync_ros.graphs: the paper's graph families and their analysis.

Checks node/edge counts, Laplacian properties, spanning trees, basic bi-components and the
block decomposition (Lstruc), plus the one-line errors of the builders.
"""

import math

import networkx as nx
import numpy as np
import pytest

from deltasync_ros.errors import GraphError
from deltasync_ros.graphs import (
    GRAPH_KINDS,
    adjacency_matrix,
    basic_bicomponents,
    build_graph,
    circulant_graph,
    disconnected_graph,
    graph_from_edges,
    graph_summary,
    has_directed_spanning_tree,
    in_neighbours,
    laplacian_block_structure,
    laplacian_matrix,
    vicsek_graph,
    weakly_connected_groups,
)


def _two_roots_graph():
    # 1 -> 3 <- 2, 3 -> 4: agents 1 and 2 are both roots, nobody reaches both.
    return graph_from_edges(4, [[1, 3], [2, 3, 2.0], [3, 4]])


def _mixed_graph():
    # Two basic bi-components ({1, 2} a 2-cycle and {5} alone) feeding non-basic 3, 4, 6, 7,
    # with a cycle 3 <-> 4 among the followers and a weighted edge.
    return graph_from_edges(
        7,
        [[1, 2], [2, 1], [2, 3], [3, 4], [4, 3, 0.5], [5, 4], [4, 6], [6, 7], [7, 6], [1, 7]],
    )


GRAPHS = {
    "vicsek5": lambda: vicsek_graph(5),
    "vicsek25_undirected": lambda: vicsek_graph(25, directed=False),
    "vicsek121": lambda: vicsek_graph(121),
    "circulant25": lambda: circulant_graph(25),
    "disconnected": disconnected_graph,
    "two_roots": _two_roots_graph,
    "mixed": _mixed_graph,
}


# ----------------------------------------------------------------------------- families


@pytest.mark.parametrize(("n", "edges"), [(5, 4), (25, 24), (121, 120), (125, 124)])
def test_vicsek_counts(n, edges):
    directed = vicsek_graph(n)
    undirected = vicsek_graph(n, directed=False)
    assert sorted(directed.nodes) == list(range(1, n + 1))
    assert directed.number_of_edges() == edges
    assert undirected.number_of_edges() == 2 * edges
    assert nx.is_tree(directed.to_undirected())  # the glued 121 is still a tree
    assert np.array_equal(adjacency_matrix(undirected), adjacency_matrix(undirected).T)
    assert not np.array_equal(adjacency_matrix(directed), adjacency_matrix(directed).T)


@pytest.mark.parametrize("n", [5, 25, 121, 125])
def test_vicsek_directed_tree_rooted_at_centre(n):
    graph = vicsek_graph(n)
    assert graph.nodes[1]["pos"] == (0.0, 0.0)
    assert graph.in_degree(1) == 0
    assert all(graph.in_degree(node) == 1 for node in range(2, n + 1))
    assert nx.descendants(graph, 1) == set(range(2, n + 1))
    assert has_directed_spanning_tree(graph)
    assert basic_bicomponents(graph) == [[1]]
    # BFS labelling: each parent has a smaller label, and labels follow BFS depth.
    depth = nx.shortest_path_length(graph, 1)
    assert all(parent < child for parent, child in graph.edges)
    assert [depth[node] for node in range(1, n + 1)] == sorted(depth.values())
    # Geometry: edges join lattice neighbours, positions are distinct.
    positions = [graph.nodes[node]["pos"] for node in graph.nodes]
    assert len(set(positions)) == n
    for u, v in graph.edges:
        assert math.dist(graph.nodes[u]["pos"], graph.nodes[v]["pos"]) == 1.0


def test_vicsek_star_and_constructions():
    star = vicsek_graph(5)
    assert sorted(star.edges) == [(1, 2), (1, 3), (1, 4), (1, 5)]
    assert [star.nodes[i]["pos"] for i in range(2, 6)] == [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0),
                                                          (0.0, -1.0)]
    assert vicsek_graph(125).graph["construction"] == "edge"
    glued = vicsek_graph(121)
    assert glued.graph["construction"] == "glued"
    # The glued corners are lattice points shared by two 25-node copies: degree 2 at (+-4, 0).
    corners = [node for node in glued if glued.nodes[node]["pos"] in ((4.0, 0.0), (0.0, -4.0))]
    assert len(corners) == 2
    assert all(glued.to_undirected().degree(node) == 2 for node in corners)
    # The classical shift 3^(g-1): the 125-node tree reaches x = 13 = 1 + 3 + 9.
    assert max(p[0] for _, p in vicsek_graph(125).nodes(data="pos")) == 13.0
    assert max(p[0] for _, p in glued.nodes(data="pos")) == 12.0


def test_vicsek_is_deterministic():
    assert list(vicsek_graph(121).edges) == list(vicsek_graph(121).edges)


def test_circulant_counts_and_directions():
    graph = circulant_graph(25, offsets=(1, 2))
    assert graph.number_of_nodes() == 25
    assert graph.number_of_edges() == 50
    assert graph.has_edge(1, 2) and graph.has_edge(1, 3) and graph.has_edge(25, 1)
    assert not graph.has_edge(2, 1)
    assert in_neighbours(graph, 1) == [(24, 1.0), (25, 1.0)]
    assert nx.is_strongly_connected(graph)
    assert has_directed_spanning_tree(graph)
    assert basic_bicomponents(graph) == [list(range(1, 26))]
    undirected = circulant_graph(25, directed=False)
    assert undirected.number_of_edges() == 100
    assert graph_summary(undirected)["directed"] is False


def test_disconnected_structure():
    graph = disconnected_graph()
    assert graph.number_of_nodes() == 24
    assert graph.number_of_edges() == 27
    assert not has_directed_spanning_tree(graph)
    assert basic_bicomponents(graph) == [[1, 2, 3], [9, 10, 11], [17, 18, 19]]
    groups = weakly_connected_groups(graph)
    assert groups == [list(range(8 * c + 1, 8 * c + 9)) for c in range(3)]
    assert [graph.nodes[node]["component"] for node in (1, 8, 9, 16, 17, 24)] == [1, 1, 2, 2, 3, 3]
    assert in_neighbours(graph, 16) == [(14, 1.0), (15, 1.0)]
    assert in_neighbours(graph, 1) == [(3, 1.0)]


def test_edges_graph_two_roots():
    graph = _two_roots_graph()
    assert not has_directed_spanning_tree(graph)
    assert basic_bicomponents(graph) == [[1], [2]]
    assert adjacency_matrix(graph)[2, 1] == 2.0  # a_32: agent 3 receives from 2


def test_edges_graph_undirected_and_isolated_node():
    graph = graph_from_edges(3, [[1, 2, 0.5]], directed=False)
    assert graph.number_of_edges() == 2
    assert graph[2][1]["weight"] == 0.5
    # The isolated node 3 is a basic bi-component of its own.
    assert basic_bicomponents(graph) == [[1, 2], [3]]
    assert graph_summary(graph)["zero_eigenvalue_multiplicity"] == 2


# ----------------------------------------------------------------------------- analysis


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_laplacian_rows_sum_to_zero(name):
    graph = GRAPHS[name]()
    adjacency = adjacency_matrix(graph)
    laplacian = laplacian_matrix(graph)
    assert adjacency.shape == laplacian.shape == (graph.number_of_nodes(),) * 2
    assert np.all(np.diag(adjacency) == 0.0)
    assert np.allclose(laplacian.sum(axis=1), 0.0, atol=1e-12)
    assert np.all(laplacian - np.diag(np.diag(laplacian)) <= 0.0)


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_in_neighbours_match_adjacency_rows(name):
    graph = GRAPHS[name]()
    adjacency = adjacency_matrix(graph)
    for agent in graph.nodes:
        row = adjacency[agent - 1]
        expected = [(j + 1, float(row[j])) for j in np.flatnonzero(row)]
        assert in_neighbours(graph, agent) == expected


def test_adjacency_convention():
    graph = graph_from_edges(3, [[1, 2, 3.0]])  # agent 2 receives from agent 1
    adjacency = adjacency_matrix(graph)
    assert adjacency[1, 0] == 3.0 and adjacency[0, 1] == 0.0
    laplacian = laplacian_matrix(graph)
    y = np.array([1.0, 5.0, 0.0])
    assert (laplacian @ y)[1] == 3.0 * (5.0 - 1.0)  # zeta_2 = a_21 (y_2 - y_1)


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_zero_eigenvalue_multiplicity_counts_basic_bicomponents(name):
    graph = GRAPHS[name]()
    summary = graph_summary(graph)
    basic = basic_bicomponents(graph)
    assert summary["N"] == graph.number_of_nodes()
    assert summary["edges"] == graph.number_of_edges()
    assert summary["basic_bicomponents"] == basic
    assert summary["zero_eigenvalue_multiplicity"] == len(basic)
    assert summary["has_directed_spanning_tree"] is (len(basic) == 1)
    # Cross-check with eigenvalues on the small graphs.
    if graph.number_of_nodes() <= 30:
        eigenvalues = np.linalg.eigvals(laplacian_matrix(graph))
        assert np.count_nonzero(np.abs(eigenvalues) < 1e-8) == len(basic)
        assert np.all(eigenvalues.real > -1e-9)


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_laplacian_block_structure(name):
    graph = GRAPHS[name]()
    n = graph.number_of_nodes()
    blocks = laplacian_block_structure(graph)
    order, bounds = blocks
    assert sorted(order) == list(range(1, n + 1))
    assert bounds[0] == 0 and bounds[-1] == n and bounds == sorted(bounds)
    basic = basic_bicomponents(graph)
    assert len(bounds) == len(basic) + 2
    laplacian = laplacian_matrix(graph)
    permuted = blocks.permute(laplacian)
    assert np.array_equal(permuted, laplacian[np.ix_(np.array(order) - 1, np.array(order) - 1)])
    for r, group in enumerate(basic, start=1):
        rows = slice(bounds[r], bounds[r + 1])
        assert order[rows] == group
        # Zero blocks beside L_r in its rows (nothing enters a basic bi-component).
        outside = np.ones(n, dtype=bool)
        outside[rows] = False
        assert np.all(permuted[rows][:, outside] == 0.0)
        block = blocks.block(laplacian, r, r)
        # L_r is the Laplacian of the bi-component on its own.
        alone = nx.relabel_nodes(graph.subgraph(group), {v: k + 1 for k, v in enumerate(group)})
        assert np.array_equal(block, laplacian_matrix(alone))
        eigenvalues = np.linalg.eigvals(block)
        assert np.count_nonzero(np.abs(eigenvalues) < 1e-9) == 1  # simple zero eigenvalue
        assert np.linalg.matrix_rank(block) == len(group) - 1
        assert np.all(eigenvalues[np.abs(eigenvalues) >= 1e-9].real > 0.0)
    l0 = blocks.block(laplacian, 0, 0)
    if l0.size:
        assert np.all(np.linalg.eigvals(l0).real > 1e-9)  # grounded Laplacian: open RHP
    else:
        assert bounds[1] == 0


def test_block_structure_of_disconnected_graph():
    blocks = laplacian_block_structure(disconnected_graph())
    assert blocks.boundaries == [0, 15, 18, 21, 24]
    assert blocks.order[15:] == [1, 2, 3, 9, 10, 11, 17, 18, 19]


def test_summary_of_directed_vicsek():
    summary = graph_summary(vicsek_graph(25))
    assert summary == {
        "N": 25,
        "edges": 24,
        "directed": True,
        "has_directed_spanning_tree": True,
        "basic_bicomponents": [[1]],
        "zero_eigenvalue_multiplicity": 1,
        "zero_eigenvalue_method": "svd",
    }


# ----------------------------------------------------------------------------- build_graph


def test_build_graph_dispatch():
    assert GRAPH_KINDS == ("vicsek", "circulant", "disconnected", "edges")
    assert build_graph({"kind": "vicsek", "n": 121}).number_of_edges() == 120
    assert build_graph({"kind": "vicsek", "n": 25, "directed": False}).number_of_edges() == 48
    assert build_graph({"kind": "circulant", "n": 25, "offsets": [1, 2]}).number_of_edges() == 50
    assert build_graph({"kind": "circulant", "n": 25}).number_of_edges() == 50
    assert build_graph({"kind": "disconnected", "n": 24}).number_of_edges() == 27
    graph = build_graph({"kind": "edges", "n": 3, "edges": [[1, 2], [2, 3, 0.5]]})
    assert sorted(graph.edges(data="weight")) == [(1, 2, 1.0), (2, 3, 0.5)]
    both = build_graph({"kind": "edges", "n": 3, "edges": [[1, 2]], "directed": False})
    assert sorted(both.edges) == [(1, 2), (2, 1)]


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"kind": "grid", "n": 4}, "graph.kind: unknown kind 'grid'; expected one of vicsek"),
        ({"n": 4}, "graph.kind: missing"),
        ({"kind": "vicsek", "n": 30}, "graph.n: 30 is not a Vicsek graph size"),
        ({"kind": "vicsek", "n": 1}, "graph.n: 1 is not a Vicsek graph size"),
        ({"kind": "vicsek", "n": 25.0}, "graph.n: expected an integer"),
        ({"kind": "vicsek", "n": 25, "directed": "yes"}, "graph.directed: expected true or false"),
        ({"kind": "vicsek"}, "graph.n: missing"),
        ({"kind": "circulant", "n": 25, "offsets": [1, 25]}, "graph.offsets[1]: offset 25 out"),
        ({"kind": "circulant", "n": 25, "offsets": [0]}, "graph.offsets[0]: offset 0 out"),
        ({"kind": "circulant", "n": 25, "offsets": [2, 2]}, "graph.offsets[1]: duplicate"),
        ({"kind": "circulant", "n": 25, "offsets": [1.5]}, "graph.offsets[0]: expected an int"),
        ({"kind": "circulant", "n": 25, "offsets": []}, "graph.offsets: expected a non-empty"),
        ({"kind": "disconnected", "n": 25}, "graph.n: the disconnected graph supports only"),
        ({"kind": "edges", "n": 25, "edges": [[1, 2], [3, 27]]},
         "graph.edges[1]: node 27 out of range 1..25"),
        ({"kind": "edges", "n": 3, "edges": [[2, 2]]}, "graph.edges[0]: self-loop 2 -> 2"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2], [1, 2, 3.0]]},
         "graph.edges[1]: duplicate edge 1 -> 2 (already given as graph.edges[0])"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2], [2, 1]], "directed": False},
         "graph.edges[1]: duplicate edge 2 -- 1"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, 0.0]]}, "graph.edges[0]: weight must be"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, -1]]}, "graph.edges[0]: weight must be"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, float("nan")]]}, "graph.edges[0]: weight"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, float("inf")]]}, "graph.edges[0]: weight"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, True]]}, "graph.edges[0]: weight"),
        ({"kind": "edges", "n": 3, "edges": [[1]]}, "graph.edges[0]: expected [from, to]"),
        ({"kind": "edges", "n": 3, "edges": [[1, 2, 1, 1]]}, "graph.edges[0]: expected [from"),
        ({"kind": "edges", "n": 3, "edges": ["12"]}, "graph.edges[0]: expected [from, to]"),
        ({"kind": "edges", "n": 3, "edges": [[1.0, 2]]}, "graph.edges[0]: expected an integer"),
        ({"kind": "edges", "n": 3, "edges": "1-2"}, "graph.edges: expected a list"),
        ({"kind": "edges", "n": 0, "edges": []}, "graph.n: expected an integer >= 1"),
        ({"kind": "edges", "n": 3}, "graph.edges: missing"),
    ],
)
def test_build_graph_errors(spec, message):
    with pytest.raises(GraphError) as caught:
        build_graph(spec)
    text = str(caught.value)
    assert text.startswith(message), text
    assert "\n" not in text
    assert isinstance(caught.value, ValueError)


def test_analysis_rejects_bad_labels_and_agents():
    graph = nx.DiGraph()
    graph.add_edge(0, 1)
    with pytest.raises(GraphError, match=r"graph: node 0 is not in 1\.\.2"):
        adjacency_matrix(graph)
    with pytest.raises(GraphError, match=r"agent: 9 is not an agent id"):
        in_neighbours(vicsek_graph(5), 9)


# ----------------------------------------------------------------------------- sparse analysis
@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_sparse_forms_equal_the_dense_ones(name):
    from deltasync_ros.graphs import adjacency_sparse, in_neighbour_rows, laplacian_sparse

    graph = GRAPHS[name]()
    assert np.array_equal(adjacency_sparse(graph).toarray(), adjacency_matrix(graph))
    assert np.array_equal(laplacian_sparse(graph).toarray(), laplacian_matrix(graph))
    rows = in_neighbour_rows(graph)
    assert rows == [in_neighbours(graph, i) for i in range(1, graph.number_of_nodes() + 1)]


def test_large_graphs_are_summarized_without_dense_matrices():
    from deltasync_ros.graphs import DENSE_LIMIT, SVD_LIMIT

    graph = circulant_graph(SVD_LIMIT + 1, offsets=[1])
    summary = graph_summary(graph)
    assert summary["zero_eigenvalue_method"] == "structure"
    assert summary["zero_eigenvalue_multiplicity"] == 1 and summary["edges"] == SVD_LIMIT + 1
    big = graph_from_edges(DENSE_LIMIT + 1, [[1, 2], [3, 4]])
    assert graph_summary(big)["zero_eigenvalue_multiplicity"] == DENSE_LIMIT + 1 - 2
    with pytest.raises(GraphError, match=r"dense adjacency matrix of 5001 x 5001"):
        adjacency_matrix(big)
