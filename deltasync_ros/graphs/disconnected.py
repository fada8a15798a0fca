"""The 24-agent directed graph with three weakly connected components (no spanning tree).

It stands in for the paper's figure "Disconnected directed graph" (lost): each component has
one basic bi-component, so the agents can only synchronize within their own component.
"""

from __future__ import annotations

import networkx as nx

from deltasync_ros.errors import GraphError
from deltasync_ros.graphs.edges import _require_int

COMPONENTS = 3
COMPONENT_SIZE = 8

# Edges of one component, in local ids 1..8 (node 8c + local id in component c = 0, 1, 2).
_CORE_EDGES = ((1, 2), (2, 3), (3, 1))
_FOLLOWER_EDGES = ((1, 4), (2, 5), (4, 6), (5, 7), (6, 8), (7, 8))

# Plotting layout of one component: the core triangle on the left, the followers to the right.
_LOCAL_POS = {
    1: (0.0, 0.0),
    2: (0.0, 2.0),
    3: (-1.0, 1.0),
    4: (1.0, 0.0),
    5: (1.0, 2.0),
    6: (2.0, 0.0),
    7: (2.0, 2.0),
    8: (3.0, 1.0),
}
_COMPONENT_SPACING = 5.0


def disconnected_graph(n: int = 24) -> nx.DiGraph:
    """Directed graph of 24 agents in three weakly connected components of 8 agents each.

    The paper's figure is lost; our construction: component c (c = 0, 1, 2) uses nodes
    8c+1..8c+8, with

    * a core directed cycle 8c+1 -> 8c+2 -> 8c+3 -> 8c+1: strongly connected and without
      incoming edges from outside, i.e. the component's only basic bi-component;
    * five followers fed from the core along a directed tree, 8c+1 -> 8c+4, 8c+2 -> 8c+5,
      8c+4 -> 8c+6, 8c+5 -> 8c+7, 8c+6 -> 8c+8, plus one extra edge 8c+7 -> 8c+8, so that
      agent 8c+8 has two in-neighbours.

    That is 3 + 6 = 9 edges per component, 27 in total, all of weight 1. The whole graph has 3
    basic bi-components and hence no directed spanning tree; the Laplacian has a zero
    eigenvalue of multiplicity 3.

    Parameters
    ----------
    n : int, optional
        Must be 24 (the only supported size).

    Returns
    -------
    networkx.DiGraph
        Nodes 1..24 with node attributes ``"component"`` (c + 1, for one plot panel per
        component) and ``"pos"`` (float (x, y), components side by side); edge weight 1.0;
        graph attribute ``family="disconnected"``.

    Raises
    ------
    GraphError
        If ``n`` is not 24.
    """
    n = _require_int(n, "graph.n")
    expected = COMPONENTS * COMPONENT_SIZE
    if n != expected:
        raise GraphError(
            f"graph.n: the disconnected graph supports only n = {expected} "
            f"({COMPONENTS} components of {COMPONENT_SIZE} nodes), got {n}"
        )
    graph = nx.DiGraph(family="disconnected")
    for component in range(COMPONENTS):
        first = COMPONENT_SIZE * component
        for local, (x, y) in _LOCAL_POS.items():
            graph.add_node(
                first + local, component=component + 1, pos=(x + _COMPONENT_SPACING * component, y)
            )
        for source, target in _CORE_EDGES + _FOLLOWER_EDGES:
            graph.add_edge(first + source, first + target, weight=1.0)
    return graph
