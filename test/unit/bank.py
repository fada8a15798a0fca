"""Runs of the Theorem 2a bank: one agent of ``systems.nonuniform_rank_system`` in a short
collaborative scenario, with or without the precompensator.

Shared by the tests (a few agents) and by ``scripts/bench_precompensator`` (the whole bank,
both modes; the conjecture experiment is its ``--precompensator none``).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as sla
from systems import nonuniform_rank_system

from deltasync_ros.design import precompensator as precomp
from deltasync_ros.design import synthesize
from deltasync_ros.design.collaborative import (
    LOOP_ETA_FACTOR,
    loop_eta,
    smallest_eta,
    synthesize_collaborative,
)
from deltasync_ros.design.riccati import PAlphaSolver
from deltasync_ros.errors import InputError
from deltasync_ros.graphs.analysis import laplacian_matrix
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
ETA_RULES = ("margin", "loop")  # the design's rule (smallest + margin), or collaborative.loop_eta
# the run summary's cost counters copied into a record (those the engine reports)
ENGINE_COUNTERS = ("method", "stiff_from", "radau_trials_lost", "method_steps",
                   "rhs_evaluations", "integrator_steps", "mode_switches", "jacobians",
                   "p_alpha_nodes")


def bank_scenario(seed: int, precompensator: str = "auto", t_final: float = T_FINAL,
                  dt: float = DT, d: float = D, alpha0: float = ALPHA0, step: str = "fixed",
                  eta_margin: float | None = None, eta_rule: str = "margin",
                  eta_factor: float = LOOP_ETA_FACTOR):
    """The scenario of bank agent ``seed``: chirp disturbance, x_i(0) ~ N(0, I) from ``seed``.

    ``step: adaptive`` makes dt the largest step dt_max (dt_min its default, dt_max / 512).
    ``eta_margin``: protocol.eta = smallest_eta(A~) + eta_margin for the agent as designed
    (with its precompensator or without); None keeps the design's rule (margin ETA_MARGIN).
    ``eta_rule="loop"``: protocol.eta from ``collaborative.loop_eta`` (the candidate rule that
    chooses eta from the loop it serves) for the agent as designed, at its eps and alpha0, with
    the observer ``eta_factor`` times as fast as the loop."""
    if eta_rule not in ETA_RULES or (eta_rule == "loop" and eta_margin is not None):
        raise ValueError(f"eta_rule/eta_margin: {eta_rule!r}/{eta_margin!r}")
    model = nonuniform_rank_system(seed)
    protocol = {"kind": "collaborative", "d": d, "alpha0": alpha0,
                "precompensator": precompensator}
    if eta_margin is not None:
        A = (model.A if precompensator == "none"
             else precomp.augment(model, *precomp.construct(model)).A)
        protocol["eta"] = smallest_eta(A) + eta_margin
    if eta_rule == "loop":
        design = synthesize_collaborative(model, d=d, alpha0=alpha0,
                                          precompensator=precompensator)
        A, B, C = design.model.A, design.model.B, design.model.C
        protocol["eta"] = loop_eta(A, B, C, design.epsilon, alpha0, factor=eta_factor).eta
    data = {
        "model": {key: getattr(model, key).tolist() for key in "ABCE"},
        "protocol": protocol,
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
                   engine: str = ENGINE, step: str = "fixed",
                   eta_margin: float | None = None, eta_rule: str = "margin",
                   eta_factor: float = LOOP_ETA_FACTOR, method: str = "auto") -> dict:
    """Design and simulate bank agent ``seed``; a dict of what happened (never raises).

    ``engine``: "lockstep" (the reference engine: the neighbours' samples held over each step
    of ``dt``, ``step`` fixed or adaptive) or "continuous" (the continuous-time closed loop
    with live sums, summarized on the same t_k grid; ``dt`` is then only that grid).
    ``method``: the continuous engine's integrator (``run_continuous``'s; auto by default)."""
    if engine not in ENGINES or step not in STEPS:
        raise ValueError(f"engine/step: unknown {engine!r}/{step!r}")
    if method != "auto" and engine != "continuous":
        raise ValueError(f"method {method!r}: only for the continuous engine")
    start, cpu = time.perf_counter(), time.process_time()
    record = {"seed": seed, "structure": structure_label(nonuniform_rank_system(seed)),
              "precompensator": precompensator, "t_final": t_final, "dt": dt, "d": d,
              "alpha0": alpha0, "engine": engine, "step": step}
    if eta_margin is not None:
        record["eta_margin"] = eta_margin
    if eta_rule != "margin":
        record.update(eta_rule=eta_rule, eta_factor=eta_factor)
    if method != "auto":
        record["method_requested"] = method
    try:
        scenario = bank_scenario(seed, precompensator, t_final, dt, d, alpha0, step, eta_margin,
                                 eta_rule, eta_factor)
        design = synthesize(scenario.model, scenario.protocol)
    except InputError as exc:
        record.update(designed=False, error=str(exc), coherent=False,
                      wall_s=time.perf_counter() - start)
        return record
    record.update(designed=True, n=design.model.n, eta=design.eta,
                  residual=synthesis_residual(design),
                  orders_after=(None if design.precompensator is None
                                else design.precompensator.orders_after))
    if engine == "continuous":
        result = run_continuous(scenario, design, keep_trajectory=False, method=method)
    else:
        result = run_lockstep(scenario, design, keep_trajectory=False)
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
        cpu_s=time.process_time() - cpu,  # this process's CPU: the cost on a loaded machine
    )
    for key in ENGINE_COUNTERS:  # what the run cost, in the engine's own counters
        if key in summary:
            record[key] = summary[key]
    return record


# The frozen-gain analysis of a bank run (README, "Why the misses miss"). The root agent 1 has
# no neighbours: x_hat_1 = 0 and u_1 = 0 throughout, and it enters the others only through y_1.
# In the coordinates r_i = x_i - x_1 of the other agents F, zeta_i = sum_{j in F} l_ij C r_j,
# zeta~_i = sum_{j in F} l_ij x_hat_j, and r_i' = A r_i + B u_i + E (w_i - w_1): with rho_i and
# alpha_i frozen, an LTI system driven by the disturbances' differences, which stays
# nonsingular when the root itself is unstable or neutral.


def frozen_network(design, scenario, alphas, rhos):
    """(M, W, Z): s' = M s + W w, zeta_F = Z s, for s = [r_F; x_hat_F] and w = [w_1; ...; w_N].

    The closed loop of (protocol2.1)-(protocol2.4) with every rho_i, alpha_i > 0 frozen (one
    value per agent of F, the agents with neighbours), in the coordinates relative to the root.
    """
    A, B, C, E = (getattr(design.model, key) for key in "ABCE")
    Q = design.Q
    L = laplacian_matrix(scenario.build_graph())
    roots = np.flatnonzero(np.diag(L) == 0)
    if roots.size != 1:
        raise ValueError(f"frozen_network: expected one root, found {roots.size}")
    F = np.flatnonzero(np.diag(L) > 0)
    k, n = F.size, A.shape[0]
    L_F, I = L[np.ix_(F, F)], np.eye(F.size)
    solver = PAlphaSolver(A, B, C, design.epsilon)
    K = sla.block_diag(*(a * B.T @ solver.cold(float(a)) for a in np.broadcast_to(alphas, k)))
    BU = -np.kron(I, B) @ K @ np.kron(I + L_F, np.eye(n))  # B u_i, u_i = -K_i (x_hat_i + zeta~_i)
    R = np.kron(np.diag(np.broadcast_to(rhos, k)), Q @ C.T)
    CL = np.kron(L_F, C)  # zeta_F = CL r_F, C zeta~_F = CL x_hat_F
    A_F = np.kron(I, A)
    M = np.block([[A_F, BU], [R @ CL, A_F + BU - R @ CL]])  # e~ = C zeta~ - zeta
    D = -np.ones((k, 1)) @ np.eye(L.shape[0])[roots] + np.eye(L.shape[0])[F]  # w_i - w_root
    W = np.vstack([np.kron(D, E), np.zeros((k * n, D.shape[1] * E.shape[1]))])
    Z = np.hstack([CL, np.zeros((CL.shape[0], k * n))])
    return M, W, Z


class UnstableFrozenNetwork(ValueError):
    """The frozen-gain network is not Hurwitz: its DC gain and steady level mean nothing."""


def _require_stable(M):
    """Raise UnstableFrozenNetwork unless every eigenvalue of M has Re < 0 (a singular M, a
    neutral mode, is refused the same way)."""
    top = float(np.max(np.linalg.eigvals(M).real))
    if not top < 0:
        raise UnstableFrozenNetwork(f"frozen network unstable (max Re lambda = {top:.3g})")


def _disturbance(scenario, times):
    """w at ``times``, shape (len(times), N q), agent-major."""
    values = scenario.build_disturbance().sample_nodes(np.asarray(times, float))  # (N, T, q)
    return np.transpose(values, (1, 0, 2)).reshape(len(times), -1)


def quasi_static_level(design, scenario, alpha, times, rho=1.0) -> float:
    """max over ``times`` and agents of ||zeta_i|| for zeta = G(0) w(t), G the frozen network's
    transfer matrix from w to zeta: the level a slowly varying disturbance drives zeta to.

    The chirp's frequencies 0.1 i + 0.02 t are at most 0.36 rad/s on the bank's 3 s. Raises
    UnstableFrozenNetwork when the frozen network is not Hurwitz."""
    M, W, Z = frozen_network(design, scenario, alpha, rho)
    _require_stable(M)
    G0 = -Z @ np.linalg.solve(M, W)
    zeta = (G0 @ _disturbance(scenario, times).T).reshape(-1, design.model.p, len(times))
    return float(np.max(np.linalg.norm(zeta, axis=1)))


def frozen_run(design, scenario, alpha, t_final, h=0.01, rho=1.0):
    """(t, max_i ||zeta_i(t)||) of the frozen network from rest (s(0) = 0), w interpolated
    linearly over each step of ``h`` and the LTI system integrated exactly (matrix
    exponential)."""
    M, W, Z = frozen_network(design, scenario, alpha, rho)
    _require_stable(M)
    nx, nw = M.shape[0], W.shape[1]
    big = np.zeros((nx + 2 * nw, nx + 2 * nw))
    big[:nx, :nx], big[:nx, nx:nx + nw] = M * h, W * h
    big[nx:nx + nw, nx + nw:] = np.eye(nw)
    step = sla.expm(big)
    Ad, G0, G1 = step[:nx, :nx], step[:nx, nx:nx + nw], step[:nx, nx + nw:]
    times = np.arange(int(round(t_final / h)) + 1) * h
    w = _disturbance(scenario, times)
    forced = w[:-1] @ G0.T + np.diff(w, axis=0) @ G1.T
    state, zeta = np.zeros(nx), np.zeros((times.size, Z.shape[0]))
    for k in range(times.size - 1):
        state = Ad @ state + forced[k]
        zeta[k + 1] = Z @ state
    zeta = zeta.reshape(times.size, -1, design.model.p)
    return times, np.max(np.linalg.norm(zeta, axis=2), axis=1)
