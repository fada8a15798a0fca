"""Graph wiring for the kernel: each agent's own adjacency row, as neighbour slots.

An agent only ever gets its own row (in-neighbours sorted by id, and their weights). The
reference engine stacks all rows into padded arrays so that one batched ``weighted_sum`` does
exactly what every agent node does with its own row.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from deltasync_ros.graphs import in_neighbour_rows
from deltasync_ros.kernel import accumulate_slots, in_degree, neighbour_slots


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
        """sum_j a_ij v_j for every exchanged signal (y, and x_hat when collaborative).

        The slot loop of ``weighted_sum`` (what every agent node does with its own row),
        ``accumulate_slots``, so the same bits; here each slot gathers only its own column of
        neighbours, and a slot that is real for every agent needs no selection.
        """
        def terms(v):
            for index, weight, mask in self._slots:
                term = v[index]  # a fresh gather
                term *= weight  # a_is v_j
                yield term, mask

        return {name: accumulate_slots(v.shape[:2], terms(v)) for name, v in values.items()}

    @cached_property
    def _slots(self) -> list:
        """Per neighbour slot: (0-based neighbour of every agent, a_is as (N, 1), the slot's
        mask as (N, 1), or None where every agent has that slot)."""
        out = []
        for s in range(self.index.shape[1]):
            mask = self.mask[:, s : s + 1]
            out.append((np.ascontiguousarray(self.index[:, s]),
                        np.ascontiguousarray(self.weights[:, s : s + 1]),
                        None if mask.all() else np.ascontiguousarray(mask)))
        return out
