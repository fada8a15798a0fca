"""Directed (or undirected) circulant communication graphs on agents 1..n.

Agent ``i`` receives from agents ``i - k`` (mod n) for each offset ``k``; the paper's directed
circulant graph with N = 25 is built here with offsets (1, 2).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import networkx as nx
import numpy as np

from deltasync_ros.errors import GraphError
from deltasync_ros.graphs.edges import _require_bool, _require_int

DEFAULT_OFFSETS = (1, 2)


def circulant_graph(
    n: int, offsets: Sequence[int] = DEFAULT_OFFSETS, directed: bool = True
) -> nx.DiGraph:
    """Circulant graph: edge j -> i whenever i = j + k (mod n, labels 1..n) for k in offsets.

    With labels 1..n this is ``i = ((j - 1 + k) mod n) + 1``: agent ``i`` receives from
    ``i - k`` for each ``k``. The paper's figure of its directed circulant graph (N = 25) is
    lost; the default offsets (1, 2) are our choice (every agent receives from its two
    predecessors on the ring). Offset 1 makes the graph strongly connected; in general it is
    strongly connected iff gcd(n, *offsets) = 1.

    Parameters
    ----------
    n : int
        Number of agents (>= 2).
    offsets : sequence of int, optional
        Distinct integers with 0 < k < n. Default (1, 2).
    directed : bool, optional
        If False each edge is added both ways; offsets k and n - k then describe the same
        edges, so the edge count can be lower than ``2 * n * len(offsets)``.

    Returns
    -------
    networkx.DiGraph
        Nodes 1..n with node attribute ``"pos"`` (on the unit circle, counter-clockwise from
        (1, 0)) and edge weight 1.0; graph attributes ``family="circulant"``, ``offsets``.

    Raises
    ------
    GraphError
        For a bad ``n``, an empty offset list, a non-integer, out-of-range or duplicate offset.
    """
    n = _require_int(n, "graph.n", minimum=2)
    directed = _require_bool(directed, "graph.directed")
    if isinstance(offsets, np.ndarray):
        offsets = offsets.tolist()
    if isinstance(offsets, (str, bytes)) or not isinstance(offsets, Sequence) or not offsets:
        raise GraphError(f"graph.offsets: expected a non-empty list of integers, got {offsets!r}")
    checked: list[int] = []
    for index, offset in enumerate(offsets):
        key = f"graph.offsets[{index}]"
        offset = _require_int(offset, key)
        if not 0 < offset < n:
            raise GraphError(f"{key}: offset {offset} out of range 1..{n - 1}")
        if offset in checked:
            raise GraphError(f"{key}: duplicate offset {offset}")
        checked.append(offset)

    graph = nx.DiGraph(family="circulant", offsets=tuple(checked))
    for node in range(1, n + 1):
        angle = 2.0 * math.pi * (node - 1) / n
        graph.add_node(node, pos=(math.cos(angle), math.sin(angle)))
    for source in range(1, n + 1):
        for offset in checked:
            target = (source - 1 + offset) % n + 1
            graph.add_edge(source, target, weight=1.0)
            if not directed:
                graph.add_edge(target, source, weight=1.0)
    return graph
