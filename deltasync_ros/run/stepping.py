"""The run's clock: the step times t_k and steps dt_k, fixed or adaptive (``StepClock``).

No rclpy: the supervisor (the clock of a distributed run) and the reference engine call the same
``StepClock`` on the same telemetry, so both choose the same dt_k, bit for bit. The adaptive rule
and its derivation are in docs/algorithms.md ("The adaptive communication step").
"""

from __future__ import annotations

import math

import numpy as np

from deltasync_ros.kernel import AgentState
from deltasync_ros.scenario import horizon_steps

STEP_LAG = 8  # dt_k is chosen from the telemetry of t_{k - STEP_LAG} (the supervisor's window)
STABILITY_THETA = 1.0  # dt_k r_k <= theta: the held-sample loop's stability bound
ZETA_TOLERANCE = 0.01  # an agent whose gains rest: its hold error within 1 % of delta


def adaptive_grid(dt_max: float, dt_min: float) -> tuple[int, float]:
    """(J, tick): dt_max / dt_min rounded up to 2^J, and the grid of every t_k, dt_max / 2^J."""
    levels = max(0, int(math.ceil(math.log2(dt_max / dt_min) - 1e-9)))
    return levels, dt_max / (1 << levels)


def own_spectral_radius(kernel, rho: float, degree: float, alpha: float | None = None) -> float:
    """Spectral radius of one agent's own loop at frozen gains (rho, alpha) and in-degree d_i.

    The Jacobian of the agent's field in its plant and protocol states with the neighbour sums
    held (the gains' own rates are left out). The field is linear in those states at frozen
    gains, so unit columns give it exactly: J e_c = f(e_c) - f(0).
    """
    dim = kernel.rho_row  # the states before the gains: x, xi_hat_1 (or x, x_hat)
    cols = dim + 1
    if alpha is None:
        Z = np.zeros((dim + 1, cols))
        Z[:dim, :dim] = np.eye(dim)
        Z[kernel.rho_row] = rho
        state = AgentState(Z)
    else:
        n_plant = kernel.n - getattr(kernel, "n_p", 0)
        base = kernel.initial_state(np.zeros((cols, n_plant)))
        Z = base.Z.copy()
        Z[:dim] = 0.0
        Z[:dim, :dim] = np.eye(dim)
        Z[kernel.rho_row] = rho
        Z[kernel.alpha_row] = alpha
        state = kernel.prepare(AgentState(Z, base.extra))
    sums = {name: np.zeros((cols, kernel.dims[name])) for name in kernel.exchanged}
    F = kernel.derivatives(state, np.full(cols, float(degree)), sums, np.zeros((cols, kernel.q)))
    J = F[:dim, :dim] - F[:dim, dim:]
    return float(np.max(np.abs(np.linalg.eigvals(J))))


GRID_PER_OCTAVE = 8


def _grid(value: float, up: int) -> int | None:
    """The grid point 2^(i/8) at or below value (up = 0) or above it (up = 1); None for 0."""
    if not value > 0:
        return None
    return int(math.floor(math.log2(float(value)) * GRID_PER_OCTAVE)) + up


def _ungrid(i: int | None) -> float:
    return 0.0 if i is None else 2.0 ** (i / GRID_PER_OCTAVE)


class StepClock:
    """Step times and steps of one run: t_k (``t``), dt_k (``dt``) and the last sample.

    Fixed: t_k = k dt, the horizon's steps. Adaptive (``simulation.step: adaptive``): every t_k
    is an integer number of ticks, tick = dt_max / 2^J, and dt_k = dt_max / 2^j_k. dt_k is
    chosen from the telemetry of t_{k - STEP_LAG} (``observe``): the supervisor sends w of step k
    once that telemetry is in. Callers ``observe(k, ...)`` each sample in order, and ``plan``
    through k + STEP_LAG after it.
    """

    def __init__(self, sim, kernel, degree, *, delta: float, t_final: float | None = None):
        horizon = sim.t_final if t_final is None else float(t_final)
        self.adaptive = getattr(sim, "step", "fixed") == "adaptive"
        self.kernel, self.delta = kernel, float(delta)
        self.degree = np.asarray(degree, float)
        if self.adaptive:
            self.dt_max = float(sim.dt)
            self.levels, self.tick = adaptive_grid(self.dt_max, float(sim.dt_min))
            self.tolerance = float(sim.tolerance)
            self.final_tick = horizon_steps(horizon, self.dt_max) << self.levels
        else:
            self.dt_max, self.levels, self.tick = float(sim.dt), 0, float(sim.dt)
            self.tolerance = None
            self.final_tick = horizon_steps(horizon, sim.dt)
        self.horizon = self.final_tick * self.tick
        self.ticks = [0]  # n_k of the planned steps and of the sample after the last one
        self.level = []  # j_k of the planned steps
        self.bounds = {}  # k -> (accuracy bound, stability bound) from the telemetry of k - lag
        self._previous = None  # (sums, dt) of the last observed sample
        self._radius = {}  # spectral radius by gains
        # which bound set the steps planned from telemetry (the summary's dt_limited_by)
        self.limited_by = {"accuracy": 0, "stability": 0, "dt_max": 0, "dt_min": 0}
        # on the steps held at dt_min: dt_min / (the accuracy bound), largest and summed, and
        # how many of them had dt_min above the stability bound too
        self._excess_max, self._excess_sum, self._unstable = 0.0, 0.0, 0

    # -- times --------------------------------------------------------------------------------
    @property
    def dt_min(self) -> float:
        return self.tick

    def t(self, k: int) -> float:
        """t_k (from the integer tick count, never accumulated: every process agrees)."""
        if not self.adaptive:
            return k * self.tick
        return self.ticks[k] * self.tick

    def dt(self, k: int) -> float:
        """dt_k (step k must be planned)."""
        if not self.adaptive:
            return self.tick
        return self.dt_max / (1 << self.level[k])

    def is_last(self, k: int) -> bool:
        """Whether sample k is at the horizon (no step k)."""
        if not self.adaptive:
            return k >= self.final_tick
        return k < len(self.ticks) and self.ticks[k] >= self.final_tick

    @property
    def planned(self) -> int:
        """Steps planned so far (adaptive; fixed: the horizon's steps)."""
        return self.final_tick if not self.adaptive else len(self.level)

    @property
    def max_steps(self) -> int:
        """An upper bound of the steps of the run (every step at dt_min)."""
        return self.final_tick

    def times(self, count: int | None = None) -> np.ndarray:
        """t_0 .. t_{count - 1} (default every sample planned so far)."""
        if not self.adaptive:
            count = self.final_tick + 1 if count is None else count
            return np.arange(count) * self.tick
        ticks = np.asarray(self.ticks if count is None else self.ticks[:count], np.int64)
        return ticks * self.tick

    def tick_of(self, k: int) -> int:
        return k if not self.adaptive else self.ticks[k]

    # -- the rule -----------------------------------------------------------------------------
    def plan(self, through: int) -> None:
        """Plan the steps up to ``through`` (or to the horizon); step m needs the observation
        of sample m - STEP_LAG when m > STEP_LAG."""
        if not self.adaptive:
            return
        while len(self.level) <= through and self.ticks[-1] < self.final_tick:
            m = len(self.level)
            if m <= STEP_LAG:
                j = self.levels  # no telemetry yet: start at dt_min
            else:
                if m not in self.bounds:
                    raise RuntimeError(f"step {m}: the telemetry of t_{m - STEP_LAG} was not "
                                       f"observed")
                accuracy, stability = self.bounds.pop(m)
                limit = min(accuracy, stability)
                j = 0
                while j < self.levels and self.dt_max / (1 << j) > limit:
                    j += 1
                if j == 0:
                    self.limited_by["dt_max"] += 1
                elif self.dt_max / (1 << j) > limit:
                    self.limited_by["dt_min"] += 1
                    excess = self.dt_max / (1 << j) / accuracy
                    self._excess_max = max(self._excess_max, excess)
                    self._excess_sum += excess
                    self._unstable += int(self.dt_max / (1 << j) > stability)
                else:
                    self.limited_by["accuracy" if accuracy <= stability else "stability"] += 1
                j = max(j, self.level[-1] - 1)  # at most doubled from one step to the next
            n = self.ticks[-1]
            while n % (1 << (self.levels - j)):  # a step of 2^(J-j) ticks starts on its grid
                j += 1
            self.level.append(j)
            self.ticks.append(n + (1 << (self.levels - j)))

    def observe(self, k: int, telemetry: dict, sums: dict) -> None:
        """Sample k (in order): its telemetry and neighbour sums give the bounds of step k + lag.

        Accuracy (the hold error): over a step of length h, the held sum s_i = sum_j a_ij y_j
        drifts by about v_i h, v_i = |s_i(t_k) - s_i(t_{k-1})| / dt_{k-1}, and zeta_i with it;
        h v_i <= tolerance * max(|zeta_i|, delta) for every adapting agent, and
        h v_i <= max(tolerance, ZETA_TOLERANCE) * delta for the others. Stability: h r <=
        theta, r the spectral radius of the fastest agent's own loop at its gains.
        """
        if not self.adaptive:
            return
        target = k + STEP_LAG
        C = self.kernel.model.C
        if self._previous is not None and target > STEP_LAG:
            before, dt_before = self._previous
            drift = np.linalg.norm(sums["y"] - before["y"], axis=1)
            scale = np.asarray(telemetry["zeta_norm"], float)
            if "xhat" in sums:
                moved = (sums["xhat"] - before["xhat"]) @ C.T
                drift = np.maximum(drift, np.linalg.norm(moved, axis=1))
                scale = np.maximum(scale, np.asarray(telemetry["czeta_tilde_norm"], float))
            rate = drift / dt_before
            # adapting agents (a gain's law is on): tol relative to max(|zeta_i|, delta); the
            # others only need zeta_i to ZETA_TOLERANCE delta (their gains do not move)
            allowed = np.where(self.adapting(telemetry),
                               self.tolerance * np.maximum(scale, self.delta),
                               max(self.tolerance, ZETA_TOLERANCE) * self.delta)
            # allowed / rate where the sum moves, inf where it does not (no warning, no copy)
            room = np.divide(allowed, rate, out=np.full(rate.shape, np.inf), where=rate > 0)
            accuracy = float(room.min())
            stability = STABILITY_THETA / self.radius(telemetry)
            self.bounds[target] = (accuracy, stability)
        self._previous = ({name: np.array(v, float) for name, v in sums.items()}, self.dt(k)
                          if k < len(self.level) else self.tick)

    def adapting(self, telemetry: dict) -> np.ndarray:
        """Agents whose adaptation law is on at this sample: xi_hat^T P xi_hat >= d
        (protocol); |e~_i|^2 >= d or |C zeta~_i|^2 >= d (protocol2.2)-(protocol2.3)."""
        d = self.kernel.d
        if "level" in telemetry:
            return np.asarray(telemetry["level"], float) >= d
        e = np.asarray(telemetry["e_tilde_norm"], float)
        c = np.asarray(telemetry["czeta_tilde_norm"], float)
        return (e * e >= d) | (c * c >= d)

    def radius(self, telemetry: dict) -> float:
        """The largest own-loop spectral radius over the agents (``own_spectral_radius``).

        At the agent with the largest rho_i d_i (collaborative: also the one with the largest
        alpha_i (1 + d_i)); each gain is rounded up to the grid 2^(i/8) (so that a radius is
        computed once per grid point, not once a step) and the radius is the larger of the two
        grid points around it."""
        rho = np.asarray(telemetry["rho"], float)
        i = int(np.argmax(rho * self.degree))
        if telemetry.get("alpha") is None:
            agents = [(rho[i], self.degree[i], None)]
        else:
            alpha = np.asarray(telemetry["alpha"], float)
            a = int(np.argmax(alpha * (1.0 + self.degree)))
            agents = [(rho[b], self.degree[b], alpha[b]) for b in (i, a)]
        out = 0.0
        for r_i, d_i, a_i in agents:
            for up in (0, 1):
                key = (_grid(r_i, up), float(d_i), None if a_i is None else _grid(a_i, up))
                r = self._radius.get(key)
                if r is None:
                    if len(self._radius) > 4096:
                        self._radius.clear()
                    r = self._radius[key] = own_spectral_radius(
                        self.kernel, _ungrid(key[0]), key[1],
                        None if key[2] is None else _ungrid(key[2]))
                out = max(out, r)
        return max(out, 1e-300)

    def describe(self) -> dict:
        """The summary's step fields. ``dt_min_excess`` (None when dt_min held no step): on the
        steps held at dt_min, ``max`` and ``mean`` of dt_min / h_acc (h_acc the accuracy bound),
        the multiple of the tolerance the hold error reached there to first order (below 1 when
        only the stability bound was below dt_min), and ``stability``: how many of those steps
        had dt_min above the stability bound theta / r as well."""
        count = self.planned
        if not self.adaptive:
            return {"step": "fixed", "dt_min_used": self.tick, "dt_max_used": self.tick}
        used = [self.dt_max / (1 << j) for j in self.level[:count]]
        floor = self.limited_by["dt_min"]
        excess = None if not floor else {"max": self._excess_max,
                                         "mean": self._excess_sum / floor,
                                         "stability": self._unstable}
        return {"step": "adaptive", "dt_min_used": min(used) if used else None,
                "dt_max_used": max(used) if used else None,
                "dt_limited_by": dict(self.limited_by), "dt_min_excess": excess}
