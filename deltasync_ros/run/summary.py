"""Run summaries: coherence levels, the delta verdict and the final adaptive gains.

The summary keys are a contract (listed in the README). ``SummaryAccumulator`` is fed
one sample time at a time, so that long or large runs need O(N) memory for their verdict.
"""

from __future__ import annotations

import math

import numpy as np

TAIL_FRACTION = 0.2
GAINS_SETTLED_FRACTION = 0.01  # gains_settled: no gain moved more than 1 % over the tail


def tail_start_index(steps: int) -> int:
    """First sample index k with t_k in the last 20 % of the horizon (t_k >= 0.8 t_final).

    With a varying step (``run.stepping``) the same rule on the time grid: ``steps`` is the
    horizon in ticks and the tail holds the samples at tick >= tail_start_index(ticks)."""
    return int(math.ceil((1.0 - TAIL_FRACTION) * steps - 1e-9))


def _number(value):
    """A final gain as a float, or None for an agent that never reported one."""
    return None if value is None else float(value)


class SummaryAccumulator:
    """Streaming δ verdict over samples k = 0..steps (t_k = k dt; with a varying step, fed
    each sample's time t_k and its tick, t_k = tick dt, and ``steps`` is the horizon in ticks).

    Definition 1 (noncollaborative): ||zeta_i|| <= delta. Definition 2 (collaborative): also
    ||C zeta~_i|| <= delta. ``coherent_after`` is the earliest sample time after which every
    agent stays within delta until the end of the run (null if the last sample violates it, or
    if there was no sample). A run that stopped before the last 20 % of its horizon has no tail:
    the tail maxima are null and the verdict ``coherent`` is false.

    ``gains_settled``: over the tail samples, no adaptive gain g (rho_i, and alpha_i when
    collaborative) moved by more than GAINS_SETTLED_FRACTION of its final value:
    max_tail g - min_tail g <= 0.01 |g(t_end)| for every agent and gain (null without a tail).
    ``gains_tail_change`` is the largest such relative move, (max - min) / |g(t_end)|.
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
        self.after_violation = None  # t of the first sample after the last violation
        self.last_t = None
        self.samples = 0
        self.tail_samples = 0
        self.last_k = -1
        self.gain_range = {}  # gain name -> (min over the tail, max over the tail, last), (k,)
        self.network = None  # with a network section: [samples, lost, max age, max used tail]

    def update(self, k: int, telemetry: dict, t: float | None = None,
               tick: int | None = None) -> None:
        """Add sample k, given the telemetry of all N agents at t_k (default t_k = k dt; with a
        varying step its time and tick)."""
        t = k * self.dt if t is None else t
        tick = k if tick is None else tick
        zeta = np.asarray(telemetry["zeta_norm"])
        worst = float(np.max(zeta))
        violated = worst > self.delta
        if self.protocol == "collaborative":
            czeta = float(np.max(telemetry["czeta_tilde_norm"]))
            violated = violated or czeta > self.delta
            if tick >= self.tail_start:
                self.max_czeta_tail = max(self.max_czeta_tail, czeta)
        if tick >= self.tail_start:
            self.max_zeta_tail = max(self.max_zeta_tail, worst)
            self.tail_samples += 1
            for name in ("rho", "alpha"):
                if telemetry.get(name) is None:
                    continue
                value = np.asarray(telemetry[name], float)
                low, high, _ = self.gain_range.get(name, (value, value, value))
                self.gain_range[name] = (np.minimum(low, value), np.maximum(high, value), value)
        if "lost" in telemetry:  # a network section (deltasync_ros.network)
            self._network(k, telemetry)
        if violated:
            self.last_violation = k
            self.after_violation = None
        elif self.last_violation is not None and self.after_violation is None:
            self.after_violation = t
        self.samples += 1
        self.last_k = k
        self.last_t = t

    def _network(self, k: int, telemetry: dict) -> None:
        lost = np.asarray(telemetry["lost"], float)
        age = np.asarray(telemetry["sample_age"], float)
        net = self.network or [0, 0, -1, 0.0]
        net[0] += int(np.count_nonzero(lost == lost))  # not NaN: a sample was sent
        net[1] += int(np.count_nonzero(lost == 1.0))
        oldest = np.max(age, initial=-1.0, where=age == age)
        net[2] = max(net[2], int(oldest))
        if k >= self.tail_start:
            used = np.asarray(telemetry["zeta_used"], float)
            net[3] = max(net[3], float(np.max(np.sqrt(np.sum(used * used, axis=1)))))
        self.network = net

    def network_summary(self, has_tail: bool) -> dict:
        """The ``network`` object of a run with a network section: samples sent (edge and
        publishing step), how many were lost, the oldest sample any agent used (steps; -1:
        none was used) and the largest ||zeta_used|| over the tail (what the agents saw)."""
        samples, lost, age, used = self.network
        return {"samples": samples, "lost": lost,
                "lost_fraction": lost / samples if samples else None,
                "max_sample_age": age, "max_zeta_used_tail": used if has_tail else None}

    def summary(self, *, rho_final, alpha_final, t_final: float, wall_s: float) -> dict:
        """The run summary (the README's keys, plus ``coherent`` and ``samples``)."""
        if self.samples == 0:
            coherent_after = None  # nothing was observed: no claim either way
        elif self.last_violation is None:
            coherent_after = 0.0
        elif self.last_violation >= self.last_k:
            coherent_after = None
        else:
            coherent_after = self.after_violation
        has_tail = self.tail_samples > 0  # a run that stopped early has no tail to judge
        tail_ok = has_tail and self.max_zeta_tail <= self.delta
        if self.protocol == "collaborative":
            tail_ok = tail_ok and self.max_czeta_tail <= self.delta
        steps_done = max(self.last_k, 0)
        change = self.gains_tail_change() if has_tail else None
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
            "gains_settled": None if change is None else bool(change <= GAINS_SETTLED_FRACTION),
            "gains_tail_change": change,
            **({} if self.network is None else {"network": self.network_summary(has_tail)}),
        }

    def gains_tail_change(self) -> float | None:
        """max over agents and gains of (max_tail g - min_tail g) / |g(t_end)| (0 if g is 0)."""
        if not self.gain_range:
            return None
        worst = 0.0
        for low, high, last in self.gain_range.values():
            moved = high - low
            scale = np.abs(last)
            with np.errstate(divide="ignore", invalid="ignore"):
                relative = np.where(moved > 0, moved / np.where(scale > 0, scale, 1.0), 0.0)
            relative = np.where((moved > 0) & ~(scale > 0), np.inf, relative)
            worst = max(worst, float(np.max(relative)) if relative.size else 0.0)
        return worst


DT_CHECK_TOLERANCE = 0.01  # --check-dt: every final gain within 1 % at dt / 2


def _relative_changes(a, b) -> list:
    """|a_i - b_i| / max(|a_i|, |b_i|) per agent (0 where both are 0)."""
    out = []
    for x, y in zip(a or [], b or [], strict=False):
        if x is None or y is None:
            out.append(math.inf)
            continue
        scale = max(abs(x), abs(y))
        out.append(abs(x - y) / scale if scale > 0 else 0.0)
    return out


def compare_dt(summary: dict, half: dict, *, dt_half: float, failure=None,
               half_failure=None) -> dict:
    """The ``dt_check`` object: is the run at dt the same as the one at dt / 2?

    dt-converged means: both runs completed, the verdict ``coherent`` is the same, and every
    rho_final (and alpha_final) of the run at dt is within DT_CHECK_TOLERANCE (relative) of
    the run at dt / 2.
    """
    changes = _relative_changes(summary.get("rho_final"), half.get("rho_final"))
    changes += _relative_changes(summary.get("alpha_final"), half.get("alpha_final"))
    worst = max(changes) if changes else 0.0
    verdict_same = bool(summary.get("coherent")) == bool(half.get("coherent"))
    completed = failure is None and half_failure is None
    return {
        "dt": dt_half,
        "coherent": bool(half.get("coherent")),
        "verdict_unchanged": verdict_same,
        "max_gain_change": worst if math.isfinite(worst) else None,
        "tolerance": DT_CHECK_TOLERANCE,
        "failure": None if half_failure is None else str(half_failure),
        "converged": bool(completed and verdict_same and worst <= DT_CHECK_TOLERANCE),
    }
