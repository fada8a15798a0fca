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
from deltasync_ros.kernel import in_degree, neighbour_slots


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

        The same operations as ``weighted_sum(weights, v[index], mask)`` (what every agent
        node does with its own row), in the same order, so the same bits: slot by slot,
        acc + a_is v_j(i,s), kept where the slot is real. A slot that is real for every agent
        needs no selection, and each slot gathers only its own column of neighbours.
        """
        slots = self._slots
        out = {}
        for name, v in values.items():
            acc = np.zeros((v.shape[0], v.shape[1]))
            for index, weight, mask in slots:
                term = v[index]
                term *= weight  # a_is v_j, then acc + a_is v_j (both operations commute)
                term += acc
                acc = term if mask is None else np.where(mask, term, acc)
            out[name] = acc
        return out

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
