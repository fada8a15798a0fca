"""Communication graphs given as explicit edge lists, plus the value checks shared by all builders.

An edge ``[j, i]`` (or ``[j, i, a_ij]``) means agent ``i`` receives from agent ``j``; agents are
numbered 1..n and default weights are 1.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import networkx as nx
import numpy as np

from deltasync_ros.errors import GraphError


def _require_int(value, key: str, minimum: int | None = None) -> int:
    """Return ``value`` as an ``int`` or raise a one-line ``GraphError`` naming ``key``.

    Booleans are rejected even though they subclass ``int``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise GraphError(f"{key}: expected an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise GraphError(f"{key}: expected an integer >= {minimum}, got {value}")
    return value


def _require_bool(value, key: str) -> bool:
    """Return ``value`` if it is a ``bool``, else raise a ``GraphError`` naming ``key``."""
    if not isinstance(value, bool):
        raise GraphError(f"{key}: expected true or false, got {value!r}")
    return value


def _require_weight(value, key: str) -> float:
    """Return ``value`` as a finite positive ``float`` or raise a ``GraphError`` naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise GraphError(f"{key}: weight must be a finite number > 0, got {value!r}")
    weight = float(value)
    if not math.isfinite(weight) or weight <= 0.0:
        raise GraphError(f"{key}: weight must be a finite number > 0, got {weight!r}")
    return weight


def graph_from_edges(n: int, edges: Sequence, directed: bool = True) -> nx.DiGraph:
    """Build a weighted communication graph from an explicit edge list.

    Parameters
    ----------
    n : int
        Number of agents; the nodes are labelled 1..n (all of them exist, even without edges).
    edges : sequence of [from, to] or [from, to, weight]
        ``[j, i, a_ij]`` adds the edge j -> i: agent ``i`` receives ``y_j`` with weight
        ``a_ij > 0`` (default 1). Node ids must be integers in 1..n.
    directed : bool, optional
        If False every listed edge is added both ways (j -> i and i -> j, same weight).

    Returns
    -------
    networkx.DiGraph
        Nodes 1..n, each edge carrying a float attribute ``"weight"``.

    Raises
    ------
    GraphError
        For a malformed edge, a node out of range, a self-loop, a duplicate edge (for
        ``directed=False``, ``[i, j]`` duplicates ``[j, i]``) or a weight that is not finite
        and positive.
    """
    n = _require_int(n, "graph.n", minimum=1)
    directed = _require_bool(directed, "graph.directed")
    if isinstance(edges, np.ndarray):
        edges = edges.tolist()
    if isinstance(edges, (str, bytes)) or not isinstance(edges, Sequence):
        raise GraphError(
            f"graph.edges: expected a list of [from, to] or [from, to, weight], got {edges!r}"
        )
    graph = nx.DiGraph(family="edges")
    graph.add_nodes_from(range(1, n + 1))
    first_seen: dict[tuple[int, int], int] = {}
    for index, edge in enumerate(edges):
        key = f"graph.edges[{index}]"
        well_formed = (
            isinstance(edge, Sequence)
            and not isinstance(edge, (str, bytes))
            and len(edge) in (2, 3)
        )
        if not well_formed:
            raise GraphError(f"{key}: expected [from, to] or [from, to, weight], got {edge!r}")
        source = _require_int(edge[0], key)
        target = _require_int(edge[1], key)
        for node in (source, target):
            if not 1 <= node <= n:
                raise GraphError(f"{key}: node {node} out of range 1..{n}")
        if source == target:
            raise GraphError(f"{key}: self-loop {source} -> {target}; expected distinct nodes")
        weight = _require_weight(edge[2], key) if len(edge) == 3 else 1.0
        pair = (source, target) if directed else (min(source, target), max(source, target))
        if pair in first_seen:
            arrow = "->" if directed else "--"
            raise GraphError(
                f"{key}: duplicate edge {source} {arrow} {target} "
                f"(already given as graph.edges[{first_seen[pair]}])"
            )
        first_seen[pair] = index
        graph.add_edge(source, target, weight=weight)
        if not directed:
            graph.add_edge(target, source, weight=weight)
    return graph
