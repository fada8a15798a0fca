"""Vicsek fractal communication graphs (trees), directed away from the centre or undirected.

n = 5^g by edge steps, and the paper's N = 121 = 5 * 25 - 4 by a final glued step; labels are
breadth-first from the centre. The construction is spelled out in docs/algorithms.md.
"""

from __future__ import annotations

from collections import deque

import networkx as nx
import numpy as np

from deltasync_ros.errors import GraphError
from deltasync_ros.graphs.edges import _require_bool, _require_int

_DIRECTIONS = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)], dtype=np.int64)
_EDGE = "edge"
_GLUED = "glued"


def _vicsek_steps(n: int) -> list[str]:
    """Return the attachment rule of each generation step that produces ``n`` nodes.

    Raises
    ------
    GraphError
        If ``n`` is neither 5^g (g >= 1) nor 5^g - 4 (g >= 2).
    """
    generations, power = 0, 1
    while power < n + 4:
        power *= 5
        generations += 1
        if power == n:
            return [_EDGE] * generations
        if power - 4 == n and generations >= 2:
            return [_EDGE] * (generations - 1) + [_GLUED]
    raise GraphError(
        f"graph.n: {n} is not a Vicsek graph size; expected 5**g (5, 25, 125, ...) "
        "or 5**g - 4 with g >= 2 (21, 121, 621, ...)"
    )


def _facing_corner(positions: np.ndarray, direction: np.ndarray, furthest: bool) -> int:
    """Index of the unique node furthest along (or against) ``direction``."""
    projection = positions @ direction
    extreme = projection.max() if furthest else projection.min()
    (candidates,) = np.nonzero(projection == extreme)
    if len(candidates) != 1:  # cannot happen for a Vicsek cross; guards the construction
        raise RuntimeError(f"Vicsek construction: {len(candidates)} corner candidates")
    return int(candidates[0])


def _vicsek_tree(steps: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Build the undirected Vicsek tree with internal ids 0..N-1 (0 = the global centre).

    Parameters
    ----------
    steps : list of {"edge", "glued"}
        Attachment rule of each generation step, starting from a single node.

    Returns
    -------
    positions : numpy.ndarray, shape (N, 2), int64
        Lattice position of each node.
    edges : numpy.ndarray, shape (N - 1, 2), int64
        Undirected tree edges as internal id pairs.
    """
    positions = np.zeros((1, 2), dtype=np.int64)
    edges = np.zeros((0, 2), dtype=np.int64)
    radius = 0
    for step in steps:
        size = len(positions)
        shift = 2 * radius + (1 if step == _EDGE else 0)
        all_positions = [positions]
        all_edges = [edges]
        next_id = size
        for direction in _DIRECTIONS:
            centre_corner = _facing_corner(positions, direction, furthest=True)
            outer_corner = _facing_corner(positions, direction, furthest=False)
            outer_positions = positions + shift * direction
            if step == _EDGE:
                relabel = next_id + np.arange(size)
                all_edges.append(np.array([[centre_corner, relabel[outer_corner]]]))
            else:
                if not np.array_equal(outer_positions[outer_corner], positions[centre_corner]):
                    raise RuntimeError("Vicsek construction: glued corners do not coincide")
                kept = np.arange(size) != outer_corner
                relabel = np.empty(size, dtype=np.int64)
                relabel[kept] = next_id + np.arange(size - 1)
                relabel[outer_corner] = centre_corner
                outer_positions = outer_positions[kept]
            all_positions.append(outer_positions)
            all_edges.append(relabel[edges])
            next_id += len(outer_positions)
        positions = np.concatenate(all_positions)
        edges = np.concatenate(all_edges).astype(np.int64)
        radius += shift
    return positions, edges


def vicsek_graph(n: int, directed: bool = True) -> nx.DiGraph:
    """Vicsek fractal tree with ``n`` agents, as a weighted ``DiGraph`` (all weights 1).

    Generation 1 is the 5-node star; generation g+1 joins 4 outer copies of generation g to a
    centre copy, each by ONE edge between the facing corner nodes (found geometrically from
    the node positions), giving 5^g nodes (5, 25, 125). The paper's N = 121 is not a power of
    5: it is 5 * 25 - 4, the count obtained at generation 3 when the facing corners of the
    four outer copies are IDENTIFIED with those of the centre copy (glued) instead of joined
    by an edge. The paper's figure is lost, so this reading is ours. In general n = 5^g uses
    g edge steps and n = 5^g - 4 (g >= 2) uses g - 1 edge steps and a final glued step. Both
    are trees (n - 1 undirected edges).

    Parameters
    ----------
    n : int
        Number of agents: 5^g (5, 25, 125, ...) or 5^g - 4 with g >= 2 (21, 121, ...).
    directed : bool, optional
        True (default): each tree edge is oriented away from the centre node 1 (parent -> child
        in BFS order), so node 1 roots a directed spanning tree and every other agent receives
        from exactly one agent, its parent. False: each tree edge is present both ways.

    Returns
    -------
    networkx.DiGraph
        Nodes 1..n in BFS order from the centre (node 1), with node attribute ``"pos"`` (float
        (x, y), lattice units, centre at the origin) and edge attribute ``"weight"`` = 1.0.
        Graph attributes: ``family="vicsek"``, ``construction`` ("edge" or "glued"),
        ``generations``.

    Raises
    ------
    GraphError
        If ``n`` is not a supported size or ``directed`` is not a bool.
    """
    n = _require_int(n, "graph.n", minimum=1)
    directed = _require_bool(directed, "graph.directed")
    steps = _vicsek_steps(n)
    positions, edges = _vicsek_tree(steps)
    if len(positions) != n or len(edges) != n - 1:  # a tree on n nodes
        raise RuntimeError(f"Vicsek construction: {len(positions)} nodes, {len(edges)} edges")

    neighbours: list[list[int]] = [[] for _ in range(n)]
    for u, v in edges.tolist():
        neighbours[u].append(v)
        neighbours[v].append(u)
    label = np.zeros(n, dtype=np.int64)  # internal id -> label 1..n, 0 = not yet visited
    label[0] = 1
    parent_child: list[tuple[int, int]] = []
    queue = deque([0])
    next_label = 2
    while queue:
        node = queue.popleft()
        for neighbour in sorted(neighbours[node]):
            if label[neighbour] == 0:
                label[neighbour] = next_label
                next_label += 1
                parent_child.append((int(label[node]), int(label[neighbour])))
                queue.append(neighbour)
    if next_label != n + 1:
        raise RuntimeError("Vicsek construction: the tree is not connected")

    graph = nx.DiGraph(family="vicsek", construction=steps[-1], generations=len(steps))
    by_label = np.empty(n, dtype=np.int64)
    by_label[label - 1] = np.arange(n)
    for new_label in range(1, n + 1):
        x, y = positions[by_label[new_label - 1]]
        graph.add_node(new_label, pos=(float(x), float(y)))
    for parent, child in parent_child:
        graph.add_edge(parent, child, weight=1.0)
        if not directed:
            graph.add_edge(child, parent, weight=1.0)
    return graph
