"""Matrices and structural facts of a communication graph (nodes 1..N, edge j -> i = a_ij).

Row i of the adjacency matrix lists the in-neighbours of agent i, so the Laplacian
L = diag(A 1) - A gives zeta_i = sum_j a_ij (y_i - y_j). Also: basic bi-components, the
directed spanning tree test, and the block decomposition (Lstruc) of the paper.

Everything that scales with N is sparse (scipy.sparse, networkx): a graph of 10^5 agents is
summarized in seconds. Dense N x N matrices are built only on request and only up to
DENSE_LIMIT nodes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import networkx as nx
import numpy as np
import scipy.sparse as sp

from deltasync_ros.errors import GraphError

# Singular values of L below ZERO_TOLERANCE * max(1, sigma_max) count as zero.
ZERO_TOLERANCE = 1e-9
# Dense N x N matrices (adjacency_matrix, laplacian_matrix) are refused above this N.
DENSE_LIMIT = 5000
# graph_summary's zero-eigenvalue multiplicity is a dense SVD up to this N; above it, it is
# the number of basic bi-components, which equals it for every Laplacian (Lstruc).
SVD_LIMIT = 2000


def _as_digraph(graph: nx.Graph) -> nx.DiGraph:
    """Return ``graph`` as a DiGraph (an undirected graph has each edge both ways)."""
    return graph if graph.is_directed() else graph.to_directed()


def _is_label(value, n: int) -> bool:
    """Whether ``value`` is an integer node label in 1..n (booleans excluded)."""
    is_integer = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    return is_integer and 1 <= value <= n


def _check_labels(graph: nx.Graph) -> int:
    """Return N after checking that the nodes are exactly 1..N."""
    n = graph.number_of_nodes()
    if n == 0:
        raise GraphError("graph: no nodes; expected nodes labelled 1..N with N >= 1")
    for node in graph.nodes:
        if not _is_label(node, n):
            raise GraphError(f"graph: node {node!r} is not in 1..{n}; expected labels 1..N")
    return n


def _edges(graph: nx.Graph, n: int):
    """(targets, sources, weights) of every edge, 0-based, after checking each edge."""
    edges = list(_as_digraph(graph).edges(data="weight", default=1.0))
    targets = np.empty(len(edges), dtype=np.int64)
    sources = np.empty(len(edges), dtype=np.int64)
    weights = np.empty(len(edges), dtype=np.float64)
    for e, (source, target, weight) in enumerate(edges):
        if source == target:
            raise GraphError(f"graph: self-loop at node {source}; expected none")
        weight = float(weight)
        if not math.isfinite(weight) or weight <= 0.0:
            raise GraphError(
                f"graph: edge {source} -> {target} has weight {weight!r}; expected finite > 0"
            )
        targets[e], sources[e], weights[e] = target - 1, source - 1, weight
    return targets, sources, weights


def adjacency_sparse(graph: nx.Graph) -> sp.csr_array:
    """The adjacency matrix of :func:`adjacency_matrix` as a scipy.sparse CSR array."""
    n = _check_labels(graph)
    targets, sources, weights = _edges(graph, n)
    return sp.csr_array((weights, (targets, sources)), shape=(n, n))


def laplacian_sparse(graph: nx.Graph) -> sp.csr_array:
    """The Laplacian of :func:`laplacian_matrix` as a scipy.sparse CSR array."""
    adjacency = adjacency_sparse(graph)
    return (sp.diags_array(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()


def _refuse_dense(n: int, what: str) -> None:
    if n > DENSE_LIMIT:
        raise GraphError(
            f"graph: a dense {what} of {n} x {n} would take {8 * n * n / 1e9:.3g} GB; dense "
            f"matrices are limited to N <= {DENSE_LIMIT} (use the sparse form)"
        )


def adjacency_matrix(graph: nx.Graph) -> np.ndarray:
    """Weighted adjacency matrix in the paper's convention.

    Parameters
    ----------
    graph : networkx.DiGraph
        Nodes 1..N; edge ``(j, i)`` with attribute ``"weight"`` (default 1) is a_ij.
        An undirected ``nx.Graph`` is read as having each edge both ways.

    Returns
    -------
    numpy.ndarray, shape (N, N), float64
        ``A[i - 1, j - 1] = a_ij`` = weight of the edge j -> i (agent i receives from j);
        zero where there is no edge, zero diagonal.

    Raises
    ------
    GraphError
        For labels other than 1..N, a self-loop, a weight that is not finite and positive, or
        N above DENSE_LIMIT.
    """
    n = _check_labels(graph)
    _refuse_dense(n, "adjacency matrix")
    targets, sources, weights = _edges(graph, n)
    adjacency = np.zeros((n, n), dtype=np.float64)
    adjacency[targets, sources] = weights
    return adjacency


def laplacian_matrix(graph: nx.Graph) -> np.ndarray:
    """Laplacian ``L = diag(A 1) - A`` (in-degree Laplacian; every row sums to zero).

    Parameters
    ----------
    graph : networkx.DiGraph
        Nodes 1..N, see :func:`adjacency_matrix`.

    Returns
    -------
    numpy.ndarray, shape (N, N), float64
        ``(L y)_i = sum_j a_ij (y_i - y_j)``.
    """
    adjacency = adjacency_matrix(graph)
    return np.diag(adjacency.sum(axis=1)) - adjacency


def in_neighbours(graph: nx.Graph, agent: int) -> list[tuple[int, float]]:
    """The in-neighbours of ``agent`` with their weights: row ``agent`` of the adjacency matrix.

    This is the only graph knowledge an agent gets.

    Parameters
    ----------
    graph : networkx.DiGraph
        Nodes 1..N.
    agent : int
        Agent id in 1..N.

    Returns
    -------
    list of (int, float)
        ``(j, a_ij)`` for every edge j -> agent, sorted by ``j``.
    """
    n = _check_labels(graph)
    if not _is_label(agent, n):
        raise GraphError(f"agent: {agent!r} is not an agent id; expected an integer in 1..{n}")
    digraph = _as_digraph(graph)
    return sorted(
        (int(source), float(digraph.edges[source, agent].get("weight", 1.0)))
        for source in digraph.predecessors(agent)
    )


def in_neighbour_rows(graph: nx.Graph) -> list[list[tuple[int, float]]]:
    """``in_neighbours`` of agents 1..N in one pass (O(N + edges), not O(N^2))."""
    n = _check_labels(graph)
    digraph = _as_digraph(graph)
    return [
        sorted((int(source), float(data.get("weight", 1.0)))
               for source, data in digraph.pred[agent].items())
        for agent in range(1, n + 1)
    ]


def basic_bicomponents(graph: nx.Graph) -> list[list[int]]:
    """Strongly connected components that receive no edge from outside themselves.

    A single node without in-neighbours (e.g. an isolated node) is a basic bi-component.

    Parameters
    ----------
    graph : networkx.DiGraph
        Nodes 1..N.

    Returns
    -------
    list of list of int
        Each component sorted, the list sorted by smallest member.
    """
    _check_labels(graph)
    condensed = nx.condensation(_as_digraph(graph))
    members = condensed.graph["mapping"]  # node -> component index
    groups: dict[int, list[int]] = {}
    for node, component in members.items():
        if condensed.in_degree(component) == 0:
            groups.setdefault(component, []).append(int(node))
    return sorted(sorted(group) for group in groups.values())


def has_directed_spanning_tree(graph: nx.Graph) -> bool:
    """Whether some agent has a directed path to every other agent.

    Equivalent to the condensation of the graph having exactly one source, i.e. exactly one
    basic bi-component.
    """
    return len(basic_bicomponents(graph)) == 1


def weakly_connected_groups(graph: nx.Graph) -> list[list[int]]:
    """Weakly connected components, each sorted, the list sorted by smallest member."""
    _check_labels(graph)
    return sorted(
        sorted(int(node) for node in group)
        for group in nx.weakly_connected_components(_as_digraph(graph))
    )


class LaplacianBlocks(NamedTuple):
    """Node permutation and block boundaries of the paper's decomposition (Lstruc).

    Attributes
    ----------
    order : list of int
        Node labels in block order: the non-basic nodes (sorted), then each basic
        bi-component (as returned by :func:`basic_bicomponents`).
    boundaries : list of int
        ``[0, n0, n0 + n1, ..., N]``: block r (r = 0 for the non-basic nodes, r = 1..k for
        the basic bi-components) is ``order[boundaries[r]:boundaries[r + 1]]``. Block 0 is
        always present and may be empty (``boundaries[0] == boundaries[1] == 0``).
    """

    order: list[int]
    boundaries: list[int]

    def permute(self, matrix: np.ndarray) -> np.ndarray:
        """Return ``P matrix P^T``: rows and columns of an N x N matrix in block order."""
        index = np.asarray(self.order, dtype=np.intp) - 1
        return np.asarray(matrix)[np.ix_(index, index)]

    def block(self, matrix: np.ndarray, row: int, column: int) -> np.ndarray:
        """Block (``row``, ``column``) of the permuted ``matrix`` (e.g. L0 = block(L, 0, 0))."""
        permuted = self.permute(matrix)
        bounds = self.boundaries
        return permuted[bounds[row] : bounds[row + 1], bounds[column] : bounds[column + 1]]


def laplacian_block_structure(graph: nx.Graph) -> LaplacianBlocks:
    """Permutation that puts the Laplacian in the paper's block form (Lstruc).

    With the returned ordering,

    ``L = [[L0, L01, ..., L0k], [0, L1, 0, ..., 0], ..., [0, ..., 0, Lk]]``

    where L1..Lk are the Laplacians of the k basic bi-components (each strongly connected,
    so each has a simple zero eigenvalue; no edge enters them from outside, hence the zero
    off-diagonal blocks in their rows) and L0, on the non-basic nodes, is a grounded
    Laplacian: every non-basic node is reached from some basic bi-component, so L0 is a
    nonsingular M-matrix with all eigenvalues in the open right half plane.

    Parameters
    ----------
    graph : networkx.DiGraph
        Nodes 1..N.

    Returns
    -------
    LaplacianBlocks
        ``(order, boundaries)``; ``blocks.permute(laplacian_matrix(graph))`` is the block form.
    """
    basic = basic_bicomponents(graph)
    in_basic = {node for group in basic for node in group}
    non_basic = sorted(int(node) for node in graph.nodes if node not in in_basic)
    order = list(non_basic)
    boundaries = [0, len(non_basic)]
    for group in basic:
        order.extend(group)
        boundaries.append(len(order))
    return LaplacianBlocks(order=order, boundaries=boundaries)


def zero_eigenvalue_multiplicity(laplacian: np.ndarray) -> int:
    """Multiplicity of the eigenvalue 0 of a Laplacian, computed numerically.

    Counted as the number of singular values below ``ZERO_TOLERANCE * max(1, sigma_max)``,
    i.e. N - rank(L). That is the geometric multiplicity; for a Laplacian the zero eigenvalue
    is semisimple, so it is also the algebraic one (and equals the number of basic
    bi-components). The SVD is used because repeated nonzero eigenvalues of directed
    Laplacians (Jordan blocks) make eigenvalues inaccurate, singular values are not.
    """
    if sp.issparse(laplacian):
        _refuse_dense(laplacian.shape[0], "Laplacian SVD")
        laplacian = laplacian.toarray()
    singular_values = np.linalg.svd(np.asarray(laplacian, dtype=np.float64), compute_uv=False)
    threshold = ZERO_TOLERANCE * max(1.0, float(singular_values.max(initial=0.0)))
    return int(np.count_nonzero(singular_values <= threshold))


def graph_summary(graph: nx.Graph) -> dict:
    """Structural facts of a graph, for logs and reports.

    Returns
    -------
    dict
        ``N`` (int), ``edges`` (number of directed edges), ``directed`` (bool: the adjacency
        matrix is not symmetric), ``has_directed_spanning_tree`` (bool),
        ``basic_bicomponents`` (list of lists of int) and ``zero_eigenvalue_multiplicity``
        (int; equals the number of basic bi-components), with ``zero_eigenvalue_method``:
        ``"svd"`` (numerically from the Laplacian, N <= SVD_LIMIT) or ``"structure"`` (the
        count of basic bi-components, larger N).
    """
    adjacency = adjacency_sparse(graph)
    basic = basic_bicomponents(graph)
    n = int(adjacency.shape[0])
    asymmetric = (adjacency - adjacency.T).count_nonzero() > 0
    if n <= SVD_LIMIT:
        dense = adjacency.toarray()
        multiplicity = zero_eigenvalue_multiplicity(np.diag(dense.sum(axis=1)) - dense)
        method = "svd"
    else:
        multiplicity, method = len(basic), "structure"
    return {
        "N": n,
        "edges": int(adjacency.count_nonzero()),
        "directed": bool(asymmetric),
        "has_directed_spanning_tree": len(basic) == 1,
        "basic_bicomponents": basic,
        "zero_eigenvalue_multiplicity": multiplicity,
        "zero_eigenvalue_method": method,
    }
