"""Run summaries: coherence levels, the delta verdict and the final adaptive gains.

The summary keys are a contract (listed in the README). ``SummaryAccumulator`` is fed
one sample time at a time, so that long or large runs need O(N) memory for their verdict.
"""

from __future__ import annotations

import math

import numpy as np

TAIL_FRACTION = 0.2


def tail_start_index(steps: int) -> int:
    """First sample index k with t_k in the last 20 % of the horizon (t_k >= 0.8 t_final)."""
    return int(math.ceil((1.0 - TAIL_FRACTION) * steps - 1e-9))


def _number(value):
    """A final gain as a float, or None for an agent that never reported one."""
    return None if value is None else float(value)


class SummaryAccumulator:
    """Streaming δ verdict over samples k = 0..steps (t_k = k dt).

    Definition 1 (noncollaborative): ||zeta_i|| <= delta. Definition 2 (collaborative): also
    ||C zeta~_i|| <= delta. ``coherent_after`` is the earliest sample time after which every
    agent stays within delta until the end of the run (null if the last sample violates it, or
    if there was no sample). A run that stopped before the last 20 % of its horizon has no tail:
    the tail maxima are null and the verdict ``coherent`` is false.
    """

    def __init__(
        self, *, n_agents: int, protocol: str, steps: int, dt: float, d: float, delta: float
    ):
        self.n_agents, self.protocol, self.steps, self.dt = n_agents, protocol, steps, dt
        self.d, self.delta = d, delta
        self.tail_start = tail_start_index(steps)
        self.max_zeta_tail = 0.0
        self.max_czeta_tail = 0.0
        self.last_violation = None
        self.samples = 0
        self.tail_samples = 0
        self.last_k = -1

    def update(self, k: int, telemetry: dict) -> None:
        """Add sample k, given the telemetry of all N agents at t_k."""
        zeta = np.asarray(telemetry["zeta_norm"])
        worst = float(np.max(zeta))
        violated = worst > self.delta
        if self.protocol == "collaborative":
            czeta = float(np.max(telemetry["czeta_tilde_norm"]))
            violated = violated or czeta > self.delta
            if k >= self.tail_start:
                self.max_czeta_tail = max(self.max_czeta_tail, czeta)
        if k >= self.tail_start:
            self.max_zeta_tail = max(self.max_zeta_tail, worst)
            self.tail_samples += 1
        if violated:
            self.last_violation = k
        self.samples += 1
        self.last_k = k

    def summary(self, *, rho_final, alpha_final, t_final: float, wall_s: float) -> dict:
        """The run summary (the README's keys, plus ``coherent`` and ``samples``)."""
        if self.samples == 0:
            coherent_after = None  # nothing was observed: no claim either way
        elif self.last_violation is None:
            coherent_after = 0.0
        elif self.last_violation >= self.last_k:
            coherent_after = None
        else:
            coherent_after = (self.last_violation + 1) * self.dt
        has_tail = self.tail_samples > 0  # a run that stopped early has no tail to judge
        tail_ok = has_tail and self.max_zeta_tail <= self.delta
        if self.protocol == "collaborative":
            tail_ok = tail_ok and self.max_czeta_tail <= self.delta
        steps_done = max(self.last_k, 0)
        return {
            "N": self.n_agents,
            "protocol": self.protocol,
            "t_final": t_final,
            "dt": self.dt,
            "steps": steps_done,
            "d": self.d,
            "delta": self.delta,
            "max_zeta_tail": self.max_zeta_tail if has_tail else None,
            "coherent_after": coherent_after,
            "max_czeta_tilde_tail": (
                self.max_czeta_tail if self.protocol == "collaborative" and has_tail else None
            ),
            "rho_final": [_number(v) for v in rho_final],
            "alpha_final": None if alpha_final is None else [_number(v) for v in alpha_final],
            "wall_s": wall_s,
            "steps_per_s": (steps_done / wall_s) if wall_s > 0 else None,
            "coherent": bool(tail_ok and coherent_after is not None),
        }
