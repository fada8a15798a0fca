"""Communication graphs of the multi-agent system: the paper's families and their analysis.

Agents are nodes 1..N; an edge j -> i with weight a_ij > 0 means agent i receives y_j, so row i
of the adjacency matrix lists the in-neighbours of i. ``build_graph`` turns a scenario's
``graph`` section into a ``networkx.DiGraph``.
"""

from __future__ import annotations

from collections.abc import Mapping

import networkx as nx

from deltasync_ros.errors import GraphError
from deltasync_ros.graphs.analysis import (
    DENSE_LIMIT,
    SVD_LIMIT,
    LaplacianBlocks,
    adjacency_matrix,
    adjacency_sparse,
    basic_bicomponents,
    graph_summary,
    has_directed_spanning_tree,
    in_neighbour_rows,
    in_neighbours,
    laplacian_block_structure,
    laplacian_matrix,
    laplacian_sparse,
    weakly_connected_groups,
    zero_eigenvalue_multiplicity,
)
from deltasync_ros.graphs.circulant import DEFAULT_OFFSETS, circulant_graph
from deltasync_ros.graphs.disconnected import disconnected_graph
from deltasync_ros.graphs.edges import graph_from_edges
from deltasync_ros.graphs.vicsek import vicsek_graph

GRAPH_KINDS = ("vicsek", "circulant", "disconnected", "edges")

__all__ = [
    "DENSE_LIMIT",
    "SVD_LIMIT",
    "DEFAULT_OFFSETS",
    "GRAPH_KINDS",
    "LaplacianBlocks",
    "adjacency_matrix",
    "adjacency_sparse",
    "basic_bicomponents",
    "build_graph",
    "circulant_graph",
    "disconnected_graph",
    "graph_from_edges",
    "graph_summary",
    "has_directed_spanning_tree",
    "in_neighbour_rows",
    "in_neighbours",
    "laplacian_block_structure",
    "laplacian_matrix",
    "laplacian_sparse",
    "vicsek_graph",
    "weakly_connected_groups",
    "zero_eigenvalue_multiplicity",
]


def _required(spec: Mapping, key: str, expected: str):
    """Return ``spec[key]`` or raise a one-line ``GraphError`` for a missing key."""
    if key not in spec:
        raise GraphError(f"graph.{key}: missing; expected {expected}")
    return spec[key]


def build_graph(spec: Mapping) -> nx.DiGraph:
    """Build the communication graph described by a scenario's ``graph`` section.

    Parameters
    ----------
    spec : mapping
        ``spec["kind"]`` selects the family; the other keys are:

        * ``"vicsek"``: ``n`` (5^g, or 5^g - 4 for g >= 2: 5, 21, 25, 121, 125, ...),
          ``directed`` (default True). See :func:`vicsek_graph`.
        * ``"circulant"``: ``n``, ``offsets`` (default [1, 2]), ``directed`` (default True).
          See :func:`circulant_graph`.
        * ``"disconnected"``: ``n`` (default 24; only 24 is supported).
          See :func:`disconnected_graph`.
        * ``"edges"``: ``n``, ``edges`` (``[[from, to], ...]`` or ``[[from, to, weight], ...]``),
          ``directed`` (default True; False adds each edge both ways). See
          :func:`graph_from_edges`.

        Key names are checked by the scenario schema; this function checks values.

    Returns
    -------
    networkx.DiGraph
        Nodes 1..N, edge attribute ``"weight"``.

    Raises
    ------
    GraphError
        For an unknown kind or a bad value (one line, naming ``graph.<key>``).
    """
    if not isinstance(spec, Mapping):
        raise GraphError(f"graph: expected a mapping with a 'kind' key, got {spec!r}")
    kind = _required(spec, "kind", f"one of {', '.join(GRAPH_KINDS)}")
    if kind == "vicsek":
        return vicsek_graph(
            _required(spec, "n", "5**g or 5**g - 4 (5, 25, 121, 125, ...)"),
            directed=spec.get("directed", True),
        )
    if kind == "circulant":
        return circulant_graph(
            _required(spec, "n", "an integer >= 2"),
            offsets=spec.get("offsets", DEFAULT_OFFSETS),
            directed=spec.get("directed", True),
        )
    if kind == "disconnected":
        return disconnected_graph(spec.get("n", 24))
    if kind == "edges":
        return graph_from_edges(
            _required(spec, "n", "an integer >= 1"),
            _required(spec, "edges", "a list of [from, to] or [from, to, weight]"),
            directed=spec.get("directed", True),
        )
    allowed = ", ".join(GRAPH_KINDS)
    raise GraphError(f"graph.kind: unknown kind {kind!r}; expected one of {allowed}")
