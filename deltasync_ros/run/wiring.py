"""Graph wiring for the kernel: each agent's own adjacency row, as neighbour slots.

An agent only ever gets its own row (in-neighbours sorted by id, and their weights). The
reference engine stacks all rows into padded arrays so that one batched ``weighted_sum`` does
exactly what every agent node does with its own row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deltasync_ros.graphs import in_neighbour_rows
from deltasync_ros.kernel import in_degree, neighbour_slots, weighted_sum


@dataclass(frozen=True, eq=False)
class Wiring:
    """Padded neighbour slots: index (N, s) of 0-based neighbour rows, weights, mask."""

    index: np.ndarray
    weights: np.ndarray
    mask: np.ndarray
    degree: np.ndarray
    rows: tuple  # per agent: tuple of (neighbour id 1..N, weight)

    @classmethod
    def from_graph(cls, graph) -> Wiring:
        rows = tuple(tuple(row) for row in in_neighbour_rows(graph))
        index, weights, mask = neighbour_slots(rows)
        return cls(index, weights, mask, in_degree(weights, mask), rows)

    def network_hold(self, spec, dims: dict, dt: float, steps: int, timed: bool = False):
        """The ``NetworkHold`` of all N agents (slots padded to the graph's largest in-degree,
        the width every agent node uses as well); adaptive: dt the tick, steps in ticks,
        ``timed``."""
        from deltasync_ros.network import NetworkHold

        agents = list(range(1, len(self.rows) + 1))
        return NetworkHold(spec, agents, self.rows, dims, dt, steps,
                           slots=max([len(r) for r in self.rows] + [1]), timed=timed)

    def sums(self, values: dict) -> dict:
        """sum_j a_ij v_j for every exchanged signal (y, and x_hat when collaborative)."""
        return {
            name: weighted_sum(self.weights, v[self.index], self.mask)
            for name, v in values.items()
        }
