"""Synthesis of the collaborative adaptive protocol, boxes (protocol2.1)-(protocol2.4), Section 4.

It checks Assumption 2 and the uniform rank of Theorem 2; an agent that is not uniform rank gets
the precompensator of Theorem 2a (``precompensator.py``) and the protocol is designed for the
augmented agent. It picks eta and Q > 0 of (are0), picks eps of (are) and sets up the fast
P_alpha solver. A published Q that does not solve (are0) can
still be used as an explicit override, if it satisfies the Riccati inequality that the proof of
Lemma (lem1col) actually uses; a warning says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg as sla

from deltasync_ros.design import precompensator as precomp
from deltasync_ros.design.common import DELTA_SAFETY, as_list, max_real_eig, relative_tol
from deltasync_ros.design.riccati import PAlphaSolver, care_residual
from deltasync_ros.errors import AssumptionError, DesignError
from deltasync_ros.model import (
    AgentModel,
    analyze,
    infinite_zero_orders,
    is_minimum_phase,
    is_stabilizable,
    system_structure,
    unstable_zeros,
)

# eta is chosen this far above the smallest admissible value 2 max_i(-Re lambda_i(A)).
ETA_MARGIN = 1.0
# eps is this fraction of the distance to the nearest obstruction (a zero or an uncontrollable
# mode of A + eps I reaching the imaginary axis), and at most EPSILON_MAX.
EPSILON_FRACTION = 0.5
EPSILON_MAX = 0.1
# Numeric guards: the eigenvalues of Q must lie in [Q_EIG_MIN, Q_EIG_MAX] (a Q of 1e-300 I
# "solves" anything to an absolute tolerance), and (are0) residuals are judged relative to the
# size of its terms, ARE0_RTOL.
Q_EIG_MIN, Q_EIG_MAX = 1e-12, 1e12
ARE0_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class CollaborativeDesign:
    """Everything the collaborative protocol needs: Q and eta of (are0), eps of (are), d.

    ``model`` is the agent the protocol runs on: the scenario's agent, or the augmented agent
    (A~, B~, C~, E~) of Theorem 2a when ``precompensator`` is set; ``plant`` is always the
    scenario's agent and ``assumptions`` its checks.
    """

    model: AgentModel
    Q: np.ndarray
    eta: float
    epsilon: float
    QCt: np.ndarray
    d: float
    delta: float
    are0_residual: float
    are0_residual_max_eig: float
    assumptions: dict
    uniform_rank_order: int | None
    plant: AgentModel | None = None
    precompensator: precomp.Precompensator | None = None
    infinite_zero_orders: tuple = ()
    invariant_zeros: tuple = ()
    rho0: float = 0.0
    alpha0: float = 1.0
    warnings: tuple = field(default=())
    Q_source: str = "are0"
    delta_requested: float | None = None
    # how eta was chosen: "margin" (smallest_eta + ETA_MARGIN), "given" or "loop" (loop_eta,
    # whose outcome is then eta_loop)
    eta_rule: str = "margin"
    eta_loop: LoopEta | None = None

    kind = "collaborative"

    @property
    def agent(self) -> AgentModel:
        """The scenario's agent (``plant``), the same as ``model`` without precompensator."""
        return self.model if self.plant is None else self.plant

    def p_alpha_solver(self) -> PAlphaSolver:
        """A solver for P_alpha of (are) with this design's eps."""
        return PAlphaSolver(self.model.A, self.model.B, self.model.C, self.epsilon)

    def to_json(self) -> dict:
        """The ``design --json`` object (a contract: its keys are listed in the README)."""
        solver = self.p_alpha_solver()
        sample = {}
        for alpha in (self.alpha0 if self.alpha0 > 0 else 1.0, 10.0):
            P = solver.cold(alpha)
            sample[f"{alpha:g}"] = as_list(P)
        out = {
            "protocol": self.kind,
            "assumptions": dict(self.assumptions),
            "Q": as_list(self.Q),
            "eta": self.eta,
            "epsilon": self.epsilon,
            "d": self.d,
            "delta": self.delta,
            "QCt": as_list(self.QCt),
            "Q_source": self.Q_source,
            "are0_residual": self.are0_residual,
            "are0_residual_max_eig": self.are0_residual_max_eig,
            "uniform_rank_order": self.uniform_rank_order,
            "infinite_zero_orders": list(self.infinite_zero_orders),
            "invariant_zeros": precomp.complex_pairs(self.invariant_zeros),
            "precompensator": (None if self.precompensator is None
                               else self.precompensator.to_json()),
            "rho0": self.rho0,
            "alpha0": self.alpha0,
            "P_alpha_samples": sample,
            "warnings": list(self.warnings),
        }
        if self.delta_requested is not None:
            out["delta_requested"] = self.delta_requested
        if self.eta_loop is not None:  # only then: bags of the other designs keep their bytes
            out["eta_rule"] = self.eta_rule
            out["eta_loop"] = {"target": self.eta_loop.target,
                               "loop_speed": self.eta_loop.loop_speed,
                               "limited_by": self.eta_loop.limited_by,
                               "q_range": list(self.eta_loop.q_range)}
        return out


def collaborative_assumptions(model: AgentModel):
    """Assumption 2.1-2.2 and uniform rank, under the ``design --json`` key names."""
    report = analyze(model)
    return {
        "stabilizable": report.stabilizable,
        "observable": report.observable,
        "right_invertible": report.right_invertible,
        "minimum_phase": report.minimum_phase,
        "uniform_rank": report.uniform_rank,
    }, report


def check_assumption_2(model: AgentModel, uniform_rank: bool = True):
    """Raise ``AssumptionError`` for the first violated item of Assumption 2 / Theorem 2.

    With ``uniform_rank=False`` the uniform rank of Theorem 2 is not required (Theorem 2a's
    precompensator, or the conjecture's plain protocol, takes care of it).
    """
    flags, report = collaborative_assumptions(model)
    if not flags["stabilizable"]:
        raise AssumptionError("Assumption 2.1 (stabilizable)", "(A, B) is not stabilizable")
    if not flags["observable"]:
        raise AssumptionError("Assumption 2.1 (observable)", "(C, A) is not observable")
    if not flags["right_invertible"]:
        raise AssumptionError(
            "Assumption 2.2 (right-invertible)", "the transfer matrix has normal rank below p"
        )
    if not flags["minimum_phase"]:
        z = unstable_zeros(model.A, model.B, model.C)[0]
        text = f"{z.real:+.6g}" if abs(z.imag) < 1e-12 else f"{z.real:+.6g}{z.imag:+.6g}j"
        raise AssumptionError("Assumption 2.2 (minimum-phase)", f"invariant zero at {text}")
    if uniform_rank and not flags["uniform_rank"]:
        raise AssumptionError(
            "Theorem 2 (uniform rank)",
            f"the agent is not uniform rank (infinite-zero orders "
            f"{', '.join(str(k) for k in infinite_zero_orders(model.A, model.B, model.C))}); "
            f"Theorem 2a's precompensator makes it so (protocol.precompensator: auto)",
        )
    return flags, report


def smallest_eta(A: np.ndarray) -> float:
    """The infimum of the eta for which (are0) has a solution Q > 0: 2 max_i(-Re lambda_i(A)).

    With X = Q^-1, (are0) is (A + eta/2 I)^T X + X (A + eta/2 I) = C^T C. For (C, A)
    observable it has a solution X > 0 exactly when A + eta/2 I is anti-stable (every
    eigenvalue in the open right half plane), i.e. eta > 2 max_i(-Re lambda_i(A)).
    """
    return max(0.0, -2.0 * float(np.min(np.linalg.eigvals(A).real)))


# A candidate rule that chooses eta from the loop the observer serves (``loop_eta``). It is
# evaluated on the Theorem 2a bank and the paper's agents (README, "Theorem 2a on a random bank",
# "The eta rule") and is NOT the design's default, which stays smallest_eta(A) + ETA_MARGIN.
# The observer's slowest mode is placed this many times faster than the fastest mode of the
# (are) loop at alpha0 (the low end of the usual 2-6x separation of observer and state feedback),
LOOP_ETA_FACTOR = 2.0
# with Q's eigenvalues kept this factor inside the guard [Q_EIG_MIN, Q_EIG_MAX].
LOOP_ETA_Q_SAFETY = 1e3


@dataclass(frozen=True)
class LoopEta:
    """The outcome of ``loop_eta``: eta, and what chose it."""

    eta: float
    target: float  # the eta the loop asks for (before the conditioning cap)
    loop_speed: float  # max |lambda| of A_eps - alpha0 B B^T P_alpha0
    limited_by: str  # "loop" (target reached), "conditioning" (capped) or "floor" (the rule's)
    q_range: tuple  # (min, max) eigenvalue of Q at eta


def loop_eta(A, B, C, epsilon: float, alpha0: float, factor: float = LOOP_ETA_FACTOR,
             safety: float = LOOP_ETA_Q_SAFETY, iterations: int = 40,
             grid_points: int = 64) -> LoopEta:
    """eta of (are0) chosen from the loop the observer serves, within Q's conditioning.

    The observer of (protocol2.1) with rho_i times the in-degree equal to 1 is A - Q C^T C,
    whose eigenvalues are -(lambda_i(A) + eta) (with X = Q^-1, (are0) reads
    (A + eta/2 I)^T X + X (A + eta/2 I) = C^T C, so Q C^T C = A + eta I + Q A^T X): its
    slowest mode is at -(eta + min Re lambda(A)). The loop it serves is the (are) feedback at
    the starting gain, taken as (are) poses it, on the shifted A_eps = A + eps I:
    A_eps - alpha0 B B^T P_alpha0 (alpha0 = 1 when it is 0), whose fastest mode has speed
    w = max |lambda| (the plant's own loop A - alpha0 B B^T P_alpha0 is faster by at most
    eps <= 0.1). Target: eta* = factor * w - min Re lambda(A), and never
    below the design's rule smallest_eta(A) + ETA_MARGIN. When Q(eta*) has an eigenvalue
    outside [Q_EIG_MIN * safety, Q_EIG_MAX / safety], or (are0) cannot be solved accurately
    there, eta is the largest value between the rule's and eta* that keeps Q inside (bisection;
    Q's largest eigenvalue grows with eta). When the rule's eta itself is outside (Q's smallest
    eigenvalue can be the one out of range there), ``grid_points`` values up to eta* are tried
    and the bisection starts from the largest one inside; if none is, the rule's eta.
    """
    A, B, C = (np.asarray(M, float) for M in (A, B, C))
    floor = smallest_eta(A) + ETA_MARGIN
    alpha = float(alpha0) if alpha0 > 0 else 1.0
    solver = PAlphaSolver(A, B, C, epsilon)
    loop = np.linalg.eigvals(solver.A_eps - alpha * B @ B.T @ solver.cold(alpha))
    speed = float(np.max(np.abs(loop)))
    target = max(floor, factor * speed - float(np.min(np.linalg.eigvals(A).real)))
    low, high = Q_EIG_MIN * safety, Q_EIG_MAX / safety

    def q_range(eta):
        """Q's eigenvalue range at eta, or None when (are0) is refused or Q is out of range."""
        try:
            eigs = np.linalg.eigvalsh(are0_solution(A, C, eta))
        except DesignError:
            return None
        return (float(eigs[0]), float(eigs[-1])) if low <= eigs[0] and eigs[-1] <= high else None

    found = q_range(target)
    if found is not None:
        return LoopEta(target, target, speed, "loop", found)
    found = q_range(floor)
    good, bad = floor, target
    if found is None:  # Q's smallest eigenvalue may be what is out of range: search upward
        grid = np.linspace(floor, target, grid_points + 1)[1:-1]
        inside = [(eta, q) for eta, q in ((eta, q_range(eta)) for eta in grid) if q is not None]
        if not inside:
            eigs = np.linalg.eigvalsh(are0_solution(A, C, floor))
            return LoopEta(floor, target, speed, "floor", (float(eigs[0]), float(eigs[-1])))
        good, found = inside[-1]
        bad = grid[np.searchsorted(grid, good) + 1] if good < grid[-1] else target
    for _ in range(iterations):
        middle = 0.5 * (good + bad)
        inside = q_range(middle)
        if inside is None:
            bad = middle
        else:
            good, found = middle, inside
        if bad - good <= 1e-3 * good:
            break
    return LoopEta(good, target, speed, "conditioning", found)


def are0_solution(A: np.ndarray, C: np.ndarray, eta: float) -> np.ndarray:
    """Q > 0 of (are0), A Q + Q A^T - Q C^T C Q + eta Q = 0, via its Lyapunov form.

    Raises
    ------
    DesignError
        When eta is not above ``smallest_eta(A)``, so that no positive definite Q exists.
    """
    bound = smallest_eta(A)
    if not eta > bound:
        raise DesignError(
            f"protocol.eta: (are0) has no positive definite solution for eta={eta:g}; expected "
            f"eta > {bound:.6g} (A + eta/2 I must be anti-stable)"
        )
    M = A + 0.5 * eta * np.eye(A.shape[0])
    X = sla.solve_continuous_lyapunov(-M.T, -C.T @ C)  # (-M)^T X + X (-M) = -C^T C
    X = 0.5 * (X + X.T)
    Q = np.linalg.inv(X)
    Q = 0.5 * (Q + Q.T)
    # numeric guard: a large eta makes X nearly singular; refuse a Q that does not solve (are0)
    _check_q_range(Q, "protocol.eta", f"the Q of (are0) at eta={eta:g}")
    # The guard is for a Q that is wrong (a nearly singular X gives relative residuals of order
    # one); a well-posed but ill-conditioned (are0), e.g. of a precompensated agent of order 7,
    # legitimately leaves ~1e-6.
    relative = are0_relative_residual(A, C, Q, eta)
    if not relative <= 1e-4:
        raise DesignError(
            f"protocol.eta: (are0) cannot be solved accurately at eta={eta:g} (relative "
            f"residual {relative:.3g}); expected a smaller eta"
        )
    return Q


def _check_q_range(Q: np.ndarray, key: str, what: str) -> None:
    """Numeric guard: the eigenvalues of Q within [Q_EIG_MIN, Q_EIG_MAX]."""
    eigs = np.linalg.eigvalsh(0.5 * (Q + Q.T))
    if not (eigs[0] >= Q_EIG_MIN and eigs[-1] <= Q_EIG_MAX):
        raise DesignError(
            f"{key}: expected {what} to have eigenvalues in [{Q_EIG_MIN:g}, {Q_EIG_MAX:g}], "
            f"found [{eigs[0]:.3g}, {eigs[-1]:.3g}]"
        )


def are0_scale(A, C, Q, eta) -> float:
    """The size of the terms of (are0) at Q, that its residual is judged against."""
    QCt = Q @ C.T
    return float(2 * np.linalg.norm(A @ Q, 2) + np.linalg.norm(QCt @ QCt.T, 2)
                 + abs(eta) * np.linalg.norm(Q, 2))


def are0_relative_residual(A, C, Q, eta) -> float:
    """max |(are0) at Q| relative to the size of its terms."""
    scale = are0_scale(A, C, Q, eta)
    return float(np.max(np.abs(are0_residual(A, C, Q, eta)))) / scale if scale > 0 else np.inf


def are0_residual(A, C, Q, eta) -> np.ndarray:
    """The left-hand side of (are0) at Q."""
    return A @ Q + Q @ A.T - Q @ C.T @ C @ Q + eta * Q


def choose_epsilon(model: AgentModel, zeros) -> float:
    """eps of (are): (A + eps I, B, C) stays minimum-phase and right-invertible.

    The invariant zeros of (A + eps I, B, C) are those of (A, B, C) shifted by +eps, and the
    normal rank (hence right-invertibility) does not change, so eps must stay below the
    distance of the zeros to the imaginary axis; (A + eps I, B) must also stay stabilizable
    for P_alpha to exist. Rule: eps = min(EPSILON_MAX, EPSILON_FRACTION * that distance),
    halved until (A + eps I, B) is stabilizable.
    """
    distance = min([-z.real for z in zeros], default=np.inf)
    epsilon = float(min(EPSILON_MAX, EPSILON_FRACTION * distance))
    for _ in range(60):
        if is_stabilizable(model.A + epsilon * np.eye(model.n), model.B):
            return epsilon
        epsilon *= 0.5
    raise DesignError("protocol.epsilon: no eps > 0 keeps (A + eps I, B) stabilizable")


def _validate_epsilon(model: AgentModel, epsilon: float) -> None:
    shifted = model.A + epsilon * np.eye(model.n)
    if not is_minimum_phase(shifted, model.B, model.C):
        worst = max(z.real for z in unstable_zeros(shifted, model.B, model.C))
        raise DesignError(
            f"protocol.epsilon: expected (A + eps I, B, C) minimum-phase, found an invariant "
            f"zero at real part {worst:+.6g} for eps={epsilon:g}"
        )
    if not is_stabilizable(shifted, model.B):
        raise DesignError(
            f"protocol.epsilon: expected (A + eps I, B) stabilizable, found it is not for "
            f"eps={epsilon:g}"
        )


def synthesize_collaborative(
    model: AgentModel,
    *,
    d: float | None = None,
    delta: float | None = None,
    eta: float | None = None,
    epsilon: float | None = None,
    Q=None,
    rho0: float = 0.0,
    alpha0: float = 1.0,
    precompensator=None,
) -> CollaborativeDesign:
    """Synthesize boxes (protocol2.1)-(protocol2.4) for an agent satisfying Assumption 2.

    Parameters
    ----------
    model : AgentModel
    d, delta : float
        Exactly one; (dchoice2) 0 < 4 d < delta^2, and delta = 2 sqrt(d) is reported. Given
        delta, d = (0.9 delta / 2)^2.
    eta : float or "loop", optional
        eta of (are0). Default: smallest_eta(A) + 1, the rule documented in ``smallest_eta``.
        ``"loop"``: chosen by :func:`loop_eta` for the agent as designed (augmented when it
        has a precompensator), at this design's eps and alpha0.
    epsilon : float, optional
        eps of (are), validated; default from ``choose_epsilon``.
    Q : ndarray, optional
        A published Q, used as given when symmetric positive definite and satisfying the
        Riccati inequality A Q + Q A^T - Q C^T C Q + eta Q <= 0 (a warning says whether it
        solves (are0) itself).
    rho0, alpha0 : float
        Initial adaptive gains; alpha0 = 0 needs A + eps I Hurwitz (P_0 then is a Lyapunov
        solution, and the input is zero until alpha grows).
    precompensator : None, "auto", "none" or (A_p, B_p, C_p)
        None (the default): Theorem 2 alone, an agent that is not uniform rank is refused.
        Theorem (theorem2a), the scenario's default ``"auto"``: an agent that is not uniform
        rank gets the precompensator of :func:`precompensator.construct`, verified, and the
        protocol is designed for the augmented agent; a uniform-rank agent gets none.
        ``"none"``: the plain protocol even for an agent that is not uniform rank, with a
        warning (the paper's conjecture; Theorem 2 does not cover it). Given matrices are
        verified by :func:`precompensator.verify` and used for any agent.

    Raises
    ------
    AssumptionError, DesignError
    """
    if (d is None) == (delta is None):
        raise DesignError("protocol: expected exactly one of d and delta")
    plant = model
    flags, report = check_assumption_2(plant, uniform_rank=precompensator is None)
    structure = system_structure(plant.A, plant.B, plant.C)
    warnings = []
    pre = None
    if precompensator is None:
        pass
    elif isinstance(precompensator, str):
        if precompensator not in ("auto", "none"):
            raise DesignError(
                f"protocol.precompensator: expected auto, none or a mapping with A_p, B_p, "
                f"C_p, found {precompensator!r}"
            )
        if not flags["uniform_rank"]:
            if precompensator == "auto":
                pre = precomp.build(plant)
            else:
                warnings.append(
                    f"the agent is not uniform rank (infinite-zero orders "
                    f"{', '.join(str(k) for k in structure.infinite_zero_orders)}) and "
                    f"protocol.precompensator is none: Theorem 2 does not cover this agent "
                    f"(the paper conjectures that the protocol still works)"
                )
    else:
        pre = precomp.verify(plant, *precompensator, source="given")
    if pre is not None:
        if Q is not None:
            raise DesignError(
                "protocol.Q: with a precompensator the protocol is designed for the augmented "
                f"agent ({plant.n + pre.n_p} states); an override of Q is not supported there"
            )
        model = precomp.augment(plant, pre.A_p, pre.B_p, pre.C_p)
    A, C = model.A, model.C
    zeros = list(report.invariant_zeros if pre is None else pre.zeros_after)
    if epsilon is None:
        epsilon = choose_epsilon(model, zeros)
    else:
        _validate_epsilon(model, float(epsilon))
    source = "are0"
    eta_rule, eta_loop = ("margin" if eta is None else "given"), None
    if isinstance(eta, str):
        if eta != "loop":
            raise DesignError(f"protocol.eta: expected a number > 0 or loop, found {eta!r}")
        if Q is not None:
            raise DesignError("protocol.Q: an override of Q needs a numeric protocol.eta")
        try:
            eta_loop = loop_eta(A, model.B, C, float(epsilon), float(alpha0))
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            raise DesignError(f"protocol.eta: loop: {exc}") from exc
        eta_rule = "loop"
        eta = eta_loop.eta
    if Q is None:
        if eta is None:
            eta = smallest_eta(A) + ETA_MARGIN
        Q = are0_solution(A, C, float(eta))
    else:
        Q = np.asarray(Q, float)
        if eta is None:
            raise DesignError("protocol.Q: an override of Q needs protocol.eta")
        tol = relative_tol(A, Q)
        if np.max(np.abs(Q - Q.T)) > tol:
            raise DesignError("protocol.Q: expected a symmetric matrix, found an asymmetric one")
        if np.linalg.eigvalsh(0.5 * (Q + Q.T))[0] <= 0:
            raise DesignError(
                "protocol.Q: expected a positive definite matrix, found one that is not"
            )
        _check_q_range(Q, "protocol.Q", "Q")
        # numeric guard: both tests below are relative to the size of the terms of (are0)
        tol = ARE0_RTOL * are0_scale(A, C, Q, eta)
        res = are0_residual(A, C, Q, eta)
        top = float(np.linalg.eigvalsh(0.5 * (res + res.T))[-1])
        if top > tol:
            raise DesignError(
                f"protocol.Q: expected a solution of (are0), or of the Riccati inequality "
                f"A Q + Q A^T - Q C^T C Q + eta Q <= 0 that Lemma lem1col needs, found the "
                f"largest eigenvalue of the left-hand side {top:+.4g} for eta={eta:g}"
            )
        if np.max(np.abs(res)) > tol:
            source = "override (Riccati inequality)"
            warnings.append(
                f"protocol.Q is an override that does not solve (are0) for eta={eta:g} "
                f"(largest residual entry {np.max(np.abs(res)):.3g}); it satisfies the Riccati "
                f"inequality (largest eigenvalue {top:+.4g}), which the proof of Lemma lem1col "
                f"uses, so it is used as given"
            )
            bound = smallest_eta(A)
            if not eta > bound:
                warnings.append(
                    f"(are0) has no positive definite solution at all for eta={eta:g}: that "
                    f"needs eta > {bound:.6g}"
                )
        else:
            source = "override (solves are0)"
    res = are0_residual(A, C, Q, eta)
    res_max_eig = float(np.linalg.eigvalsh(0.5 * (res + res.T))[-1])
    if alpha0 == 0 and max_real_eig(A + epsilon * np.eye(model.n)) >= 0:
        raise DesignError(
            "protocol.alpha0: alpha0 = 0 needs A + eps I Hurwitz (P_0 of (are) is then a Lyapunov "
            "solution); expected alpha0 > 0 for this agent"
        )
    delta_requested = None
    if d is None:
        delta_requested = float(delta)
        d = (DELTA_SAFETY * delta / 2.0) ** 2
    design = CollaborativeDesign(
        model=model,
        Q=Q,
        eta=float(eta),
        epsilon=float(epsilon),
        QCt=Q @ C.T,
        d=float(d),
        delta=float(2.0 * np.sqrt(d)),
        are0_residual=float(np.max(np.abs(res))),
        are0_residual_max_eig=res_max_eig,
        assumptions=flags,
        uniform_rank_order=(report.uniform_rank_order if pre is None
                            else int(pre.orders_after[0])),
        plant=None if pre is None else plant,
        precompensator=pre,
        infinite_zero_orders=structure.infinite_zero_orders,
        invariant_zeros=structure.invariant_zeros,
        rho0=float(rho0),
        alpha0=float(alpha0),
        warnings=tuple(warnings),
        Q_source=source,
        delta_requested=delta_requested,
        eta_rule=eta_rule,
        eta_loop=eta_loop,
    )
    if alpha0 > 0:  # the first P_alpha must exist: (A + eps I, sqrt(alpha) B) stabilizable
        solver = design.p_alpha_solver()
        P = solver.cold(alpha0)
        if care_residual(solver.A_eps, np.sqrt(alpha0) * model.B, solver.CtC, P) > 1e-8:
            raise DesignError(f"protocol.alpha0: P_alpha of (are) is inaccurate at {alpha0:g}")
    return design
