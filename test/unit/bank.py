"""Runs of the Theorem 2a bank: one agent of ``systems.nonuniform_rank_system`` in a short
collaborative scenario, with or without the precompensator.

Shared by the tests (a few agents) and by ``scripts/bench_precompensator`` (the whole bank,
both modes; the conjecture experiment is its ``--precompensator none``).
"""

from __future__ import annotations

import time

import numpy as np
from systems import nonuniform_rank_system

from deltasync_ros.design import synthesize
from deltasync_ros.design.riccati import PAlphaSolver
from deltasync_ros.errors import InputError
from deltasync_ros.model import system_structure
from deltasync_ros.run.continuous import run_continuous
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.scenario import parse_scenario

# A small directed graph with a directed spanning tree (root 1) and two paths into agent 3.
GRAPH = {"kind": "edges", "n": 3, "edges": [[1, 2], [2, 3], [1, 3]], "directed": True}
D = 1.0  # delta = 2 sqrt(d) = 2
DT = 0.002
T_FINAL = 3.0
ALPHA0 = 20.0  # alpha_i(0): the adaptation of alpha (rate <= 1) is slow on short horizons
ENGINE = "continuous"  # the bench's default: the protocol of the theorem, without held samples
ENGINES = ("lockstep", "continuous")  # the reference engine (held samples) or live sums
STEPS = ("fixed", "adaptive")  # simulation.step of the lock-step engine


def bank_scenario(seed: int, precompensator: str = "auto", t_final: float = T_FINAL,
                  dt: float = DT, d: float = D, alpha0: float = ALPHA0, step: str = "fixed"):
    """The scenario of bank agent ``seed``: chirp disturbance, x_i(0) ~ N(0, I) from ``seed``.

    ``step: adaptive`` makes dt the largest step dt_max (dt_min its default, dt_max / 512)."""
    model = nonuniform_rank_system(seed)
    data = {
        "model": {key: getattr(model, key).tolist() for key in "ABCE"},
        "protocol": {"kind": "collaborative", "d": d, "alpha0": alpha0,
                     "precompensator": precompensator},
        "graph": dict(GRAPH),
        "disturbance": {"kind": "chirp"},
        "simulation": {"t_final": t_final, "dt": dt, "seed": seed},
    }
    if step != "fixed":
        data["simulation"]["step"] = step
    return parse_scenario(data, name=f"bank_{seed}_{precompensator}")


def structure_label(model) -> str:
    """'m=2 orders 1,3 unstable' and the like."""
    orders = system_structure(model.A, model.B, model.C).infinite_zero_orders
    top = float(np.max(np.linalg.eigvals(model.A).real))
    kind = "unstable" if top > 1e-4 else "neutral" if top > -1e-4 else "stable"
    return f"m={model.m} orders {','.join(str(q) for q in orders)} {kind}"


def synthesis_residual(design) -> float:
    """max of the relative (are0) residual and the (are) residuals at alpha = 1 and 10."""
    A, B, C = design.model.A, design.model.B, design.model.C
    worst = design.are0_residual / max(1.0, np.linalg.norm(design.Q, 2) ** 2)
    solver = PAlphaSolver(A, B, C, design.epsilon)
    for alpha in (1.0, 10.0):
        P = solver.cold(alpha)
        res = A.T @ P + P @ A - alpha * P @ B @ B.T @ P + 2 * design.epsilon * P + C.T @ C
        worst = max(worst, float(np.max(np.abs(res))) / max(1.0, np.max(np.abs(P)),
                                                              np.max(np.abs(A))))
    return worst


def run_bank_agent(seed: int, precompensator: str = "auto", t_final: float = T_FINAL,
                   dt: float = DT, d: float = D, alpha0: float = ALPHA0,
                   engine: str = "lockstep", step: str = "fixed") -> dict:
    """Design and simulate bank agent ``seed``; a dict of what happened (never raises).

    ``engine``: "lockstep" (the reference engine: the neighbours' samples held over each step
    of ``dt``, ``step`` fixed or adaptive) or "continuous" (the continuous-time closed loop
    with live sums, summarized on the same t_k grid; ``dt`` is then only that grid)."""
    if engine not in ENGINES or step not in STEPS:
        raise ValueError(f"engine/step: unknown {engine!r}/{step!r}")
    start = time.perf_counter()
    scenario = bank_scenario(seed, precompensator, t_final, dt, d, alpha0, step)
    record = {"seed": seed, "structure": structure_label(scenario.model),
              "precompensator": precompensator, "t_final": t_final, "dt": dt, "d": d,
              "alpha0": alpha0, "engine": engine, "step": step}
    try:
        design = synthesize(scenario.model, scenario.protocol)
    except InputError as exc:
        record.update(designed=False, error=str(exc), coherent=False,
                      wall_s=time.perf_counter() - start)
        return record
    record.update(designed=True, n=design.model.n, residual=synthesis_residual(design),
                  orders_after=(None if design.precompensator is None
                                else design.precompensator.orders_after))
    run = run_continuous if engine == "continuous" else run_lockstep
    result = run(scenario, design, keep_trajectory=False)
    summary = result.summary
    record.update(
        coherent=bool(summary["coherent"]) and result.failure is None,
        failure=None if result.failure is None else str(result.failure),
        coherent_after=summary["coherent_after"],
        max_zeta_tail=summary["max_zeta_tail"],
        max_czeta_tilde_tail=summary["max_czeta_tilde_tail"],
        delta=design.delta,
        rho_max=float(np.max(summary["rho_final"])),
        alpha_max=float(np.max(summary["alpha_final"])),
        gains_settled=summary["gains_settled"],
        gains_tail_change=summary["gains_tail_change"],
        wall_s=time.perf_counter() - start,
    )
    return record
