"""The reference engine in lock-step mode: all N kernels in one process, stepped together.

At each t_k it follows the exchange rule of the ROS runtime (docs/architecture.md): outputs,
neighbour sums from each agent's own row, the w of step k, one ``kernel.step`` for all agents.
Because the kernel is batch-exact, this equals the distributed run bit for bit.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from deltasync_ros.errors import DivergenceError, RunInterrupted
from deltasync_ros.kernel import make_kernel, node_times
from deltasync_ros.network import network_telemetry
from deltasync_ros.run.stepping import STEP_LAG, StepClock
from deltasync_ros.run.summary import SummaryAccumulator
from deltasync_ros.run.wiring import Wiring

DIVERGENCE_HINT = ("the held samples at this dt may be unstable for the gains reached: try "
                   "simulation.step: adaptive (dt_k follows the gains) or a smaller "
                   "simulation.dt, or --engine continuous for the continuous-time reference")


@dataclass
class Trajectory:
    """Per-sample records kept in memory (for figures and tests): arrays of shape (K+1, N, ...)."""

    t: list = field(default_factory=list)
    zeta: list = field(default_factory=list)
    zeta_norm: list = field(default_factory=list)
    rho: list = field(default_factory=list)
    alpha: list = field(default_factory=list)
    czeta_tilde_norm: list = field(default_factory=list)
    y: list = field(default_factory=list)

    def add(self, t: float, outputs: dict, telemetry: dict) -> None:
        self.t.append(t)
        self.zeta.append(telemetry["zeta"])
        self.zeta_norm.append(telemetry["zeta_norm"])
        self.rho.append(telemetry["rho"])
        if "alpha" in telemetry:
            self.alpha.append(telemetry["alpha"])
            self.czeta_tilde_norm.append(telemetry["czeta_tilde_norm"])
        self.y.append(outputs["y"])

    def arrays(self) -> dict:
        out = {"t": np.asarray(self.t)}
        for name in ("zeta", "zeta_norm", "rho", "alpha", "czeta_tilde_norm", "y"):
            values = getattr(self, name)
            out[name] = np.asarray(values) if values else None
        return out


@dataclass
class RunResult:
    """What an engine run returns: the summary, and the trajectory when it was kept."""

    summary: dict
    trajectory: Trajectory | None
    final_state: dict
    failure: Exception | None = None


class Progress:
    """Calls ``report(k, steps, wall)`` at most every ``interval`` seconds."""

    def __init__(self, report, interval: float = 0.5):
        self.report, self.interval = report, interval
        self.last = 0.0

    def __call__(self, k: int, steps: int, wall: float) -> None:
        if self.report is not None and (wall - self.last >= self.interval or k == steps):
            self.last = wall
            self.report(k, steps, wall)


@dataclass
class RunSetup:
    """What every engine builds before its first step: grid, wiring, kernel, initial state."""

    sim: object
    dt: float
    steps: int
    horizon: float
    wiring: Wiring
    disturbance: object
    kernel: object
    state0: object
    accumulator: SummaryAccumulator
    clock: StepClock
    network: object = None  # deltasync_ros.network.NetworkHold of all N agents, or None

    @classmethod
    def build(cls, scenario, design, t_final: float | None) -> RunSetup:
        """The run of ``scenario``; t_final (or simulation.t_final) rounded to whole steps."""
        sim = scenario.simulation
        kernel = make_kernel(design, rho0=scenario.protocol.rho0, hold=sim.hold)
        wiring = Wiring.from_graph(scenario.build_graph())
        clock = StepClock(sim, kernel, wiring.degree, delta=design.delta, t_final=t_final)
        steps = clock.max_steps
        accumulator = SummaryAccumulator(n_agents=scenario.n_agents, protocol=design.kind,
                                         steps=steps, dt=clock.tick, d=design.d,
                                         delta=design.delta)
        # adaptive: delays and period in ticks, the hold sized by the shortest step (one tick)
        network = None if scenario.network is None else wiring.network_hold(
            scenario.network, kernel.dims, clock.tick, steps, timed=clock.adaptive)
        return cls(sim, clock.tick, steps, clock.horizon, wiring, scenario.build_disturbance(),
                   kernel, kernel.initial_state(scenario.initial_states()), accumulator, clock,
                   network)


def run_lockstep(
    scenario,
    design,
    *,
    t_final: float | None = None,
    keep_trajectory=True,
    sink=None,
    progress=None,
    interrupt=None,
) -> RunResult:
    """Run the scenario in the lock-step reference engine.

    Parameters
    ----------
    scenario : Scenario
    design : NoncollaborativeDesign or CollaborativeDesign
    t_final : float, optional
        Overrides simulation.t_final (rounded to a whole number of steps).
    keep_trajectory : bool
        Keep per-sample arrays in memory (figures, tests).
    sink : object, optional
        Gets ``sample(k, t, outputs, telemetry)`` at every t_k and ``disturbance(k, times,
        w_nodes)`` for every step (the bag recorder).
    progress : callable, optional
        ``progress(k, steps, wall_seconds)``.
    interrupt : threading.Event-like, optional
        Checked at every step boundary: once set, the run stops there (a SIGINT handler sets
        it, so that the summary and the bag end at the same completed step).

    Returns
    -------
    RunResult
        With ``failure`` set (and the summary of what completed) when an agent diverged
        (DivergenceError) or the run was interrupted (RunInterrupted).
    """
    run = RunSetup.build(scenario, design, t_final)
    sim, substeps, horizon, clock = run.sim, run.sim.substeps, run.horizon, run.clock
    wiring, disturbance, kernel, state, acc = (run.wiring, run.disturbance, run.kernel,
                                               run.state0, run.accumulator)
    network = run.network
    trajectory = Trajectory() if keep_trajectory else None
    ticker = Progress(progress)
    start = time.perf_counter()
    failure = None
    k = 0
    clock.plan(STEP_LAG - 1)  # what the supervisor sends before any telemetry
    while True:
        t = clock.t(k)
        last = clock.is_last(k)
        outputs = kernel.outputs(state)
        sums = wiring.sums(outputs)
        degree = wiring.degree
        if network is not None:  # the protocol gets the held samples (deltasync_ros.network)
            used = network.step(k, outputs, wiring.index,
                                tick=clock.tick_of(k) if clock.adaptive else None)
            degree, sums, true_sums = used.degree, used.sums, sums
        if not last:
            dt = clock.dt(k)
            times = node_times(t, dt, substeps)
            w_nodes = disturbance.sample_nodes(times)  # (N, nodes, q)
            # hold first: the sums of the neighbours' published derivatives too
            rate_sums = None if sim.hold == "zero" else wiring.sums(kernel.output_rates(state))
            # telemetry at t_k and the step share their first RK4 stage (same bits as
            # kernel.telemetry followed by kernel.step, which the agent node may call)
            telemetry, stepped = kernel.advance(state, degree, sums, w_nodes, dt, substeps,
                                                rate_sums)
        else:
            telemetry = kernel.telemetry(state, degree, sums)
        if network is not None:  # logged and judged: the true zeta_i(t_k), plus what was used
            telemetry = network_telemetry(kernel, state, wiring.degree, true_sums, telemetry,
                                          used)
        acc.update(k, telemetry, t=t, tick=clock.tick_of(k))
        # the clock's hold-error rule reads the true neighbour sums (with a network too: the
        # supervisor of a distributed run has only the true outputs; docs/algorithms.md)
        clock.observe(k, telemetry, sums if network is None else true_sums)
        clock.plan(k + STEP_LAG)
        if trajectory is not None:
            trajectory.add(t, outputs, telemetry)
        if sink is not None:
            sink.sample(k, t, outputs, telemetry)
        if last:
            break
        if sink is not None:
            if clock.adaptive:
                sink.disturbance(k, times, w_nodes, dt=dt)
            else:
                sink.disturbance(k, times, w_nodes)
        bad = kernel.divergence(stepped, sim.divergence_bound)
        if bad is not None:
            # the diverged state is neither logged nor summarized: the run ends at t_k
            agent, detail = bad
            failure = DivergenceError(agent + 1, clock.t(k + 1), detail, DIVERGENCE_HINT)
            break
        if interrupt is not None and interrupt.is_set():
            # like a divergence: the run ends at t_k, the last sample taken
            where = (f"step {k}, t_final {horizon:g} s" if clock.adaptive else
                     f"step {k} of {run.steps}")
            failure = RunInterrupted(f"at t = {t:.6g} s ({where})")
            break
        state = stepped
        k += 1
        ticker(clock.tick_of(k), clock.final_tick, time.perf_counter() - start)
    wall = time.perf_counter() - start
    summary = acc.summary(
        rho_final=kernel.rho(state), alpha_final=kernel.alpha(state), t_final=horizon, wall_s=wall
    )
    if clock.adaptive:
        summary.update(clock.describe(), t_reached=acc.last_t)
    return RunResult(summary, trajectory, state, failure)
