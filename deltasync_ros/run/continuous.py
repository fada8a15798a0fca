"""The continuous-time engine: scipy.integrate.solve_ivp on the fully coupled network.

This is the accuracy reference for the lock-step scheme. It integrates the paper's protocols
exactly as written (neighbour signals are live, not held, and P_alpha follows alpha(t)) with
the kernel's own right-hand side, at tight tolerances, and samples the solution on the t_k grid.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from deltasync_ros.errors import DivergenceError, RunInterrupted
from deltasync_ros.kernel import AgentState, step_time
from deltasync_ros.run.lockstep import RunResult, RunSetup, Trajectory

RTOL, ATOL = 1e-10, 1e-12


def run_continuous(
    scenario,
    design,
    *,
    t_final: float | None = None,
    rtol: float = RTOL,
    atol: float = ATOL,
    keep_trajectory=True,
    progress=None,
    interrupt=None,
) -> RunResult:
    """Integrate the coupled closed loop with solve_ivp (DOP853) and summarize on the t_k grid.

    Parameters are those of ``run_lockstep``; ``rtol``/``atol`` are solve_ivp's tolerances.
    Once ``interrupt`` is set, a terminal event ends the integration after the current step,
    and the samples reached are summarized (``failure``: RunInterrupted).
    """
    run = RunSetup.build(scenario, design, t_final)
    sim, dt, steps, horizon = run.sim, run.dt, run.steps, run.horizon
    wiring, disturbance, kernel, state0 = run.wiring, run.disturbance, run.kernel, run.state0
    shape = state0.Z.shape
    collaborative = design.kind == "collaborative"
    cache = {"state": state0}
    start = time.perf_counter()

    def live(vector) -> AgentState:
        state = AgentState(vector.reshape(shape), cache["state"].extra)
        if collaborative:  # K at alpha(t) itself, warm-started from the last P_alpha
            state = kernel.with_gain_at(state, state.Z[kernel.alpha_row])
            cache["state"] = state
        return state

    def rhs(t, vector):
        state = live(vector)
        sums = wiring.sums(kernel.outputs(state))
        rates = kernel.derivatives(state, wiring.degree, sums, disturbance.sample_all(t))
        if progress is not None:
            progress(min(int(t / dt), steps), steps, time.perf_counter() - start)
        return rates.ravel()

    noticed = {}

    def interrupted(t, _vector):  # > 0 until the flag is seen, then a root at that t
        if interrupt is None or not interrupt.is_set():
            return 1.0
        noticed.setdefault("t", t)
        return noticed["t"] - t - 1e-12

    interrupted.terminal, interrupted.direction = True, -1
    t_eval = np.array([step_time(k, dt) for k in range(steps + 1)])
    t_eval[-1] = min(t_eval[-1], horizon)
    solution = solve_ivp(
        rhs,
        (0.0, horizon),
        state0.Z.ravel().copy(),
        method="DOP853",
        t_eval=t_eval,
        rtol=rtol,
        atol=atol,
        max_step=max(dt, 1e-3),
        events=None if interrupt is None else interrupted,
    )
    acc = run.accumulator
    trajectory = Trajectory() if keep_trajectory else None
    failure = None
    last = state0
    for k in range(solution.y.shape[1]):
        state = AgentState(solution.y[:, k].reshape(shape), state0.extra)
        bad = kernel.divergence(state, sim.divergence_bound)
        if bad is not None:
            failure = DivergenceError(
                bad[0] + 1, float(solution.t[k]), bad[1], "the continuous engine diverged too"
            )
            break
        outputs = kernel.outputs(state)
        telemetry = kernel.telemetry(state, wiring.degree, wiring.sums(outputs))
        acc.update(k, telemetry)
        if trajectory is not None:
            trajectory.add(float(solution.t[k]), outputs, telemetry)
        last = state
    if failure is None and solution.status == 1:  # the interrupt event ended it
        failure = RunInterrupted(f"at t = {float(solution.t[-1]) if solution.t.size else 0.0:.6g}"
                                 f" s reached (of {horizon:g} s)")
    if failure is None and not solution.success:
        failure = DivergenceError(
            0,
            float(solution.t[-1]) if solution.t.size else 0.0,
            f"solve_ivp failed ({solution.message})",
            "try the lockstep engine",
        )
    wall = time.perf_counter() - start
    summary = acc.summary(
        rho_final=kernel.rho(last), alpha_final=kernel.alpha(last), t_final=horizon, wall_s=wall
    )
    summary["engine"] = "continuous"
    summary["rhs_evaluations"] = int(solution.nfev)
    return RunResult(summary, trajectory, last, failure)
