"""The precompensator of Theorem 2a: unit-DC-gain lags in front of the agent, to uniform rank.

The proof of Theorem (theorem2a) puts a preliminary dynamic feedback x_p' = A_p x_p + B_p v,
u = C_p x_p in front of the agent, so that the agent seen from v has uniform rank and keeps
Assumption 2, and then designs the collaborative protocol of Theorem 2 for the augmented agent
A~ = [[A, B C_p], [0, A_p]], B~ = [0; B_p], C~ = [C, 0], E~ = [E; 0]. This module builds such
a precompensator numerically for an agent in arbitrary coordinates, verifies every
construction, and verifies a given one the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from deltasync_ros.design.common import as_list
from deltasync_ros.errors import DesignError
from deltasync_ros.model import (
    STABILITY_RTOL,
    AgentModel,
    _norm2,
    is_observable,
    is_stabilizable,
    system_structure,
)

# A construction step delays the input directions of the lowest-order infinite zeros. They are
# the dominant right singular vectors of the first nonzero Markov parameter; a step is refused
# when the singular value gap that separates them is below this ratio (a numerically ambiguous
# direction count).
DIRECTION_GAP = 1e6
# Two zero sets agree when every zero has a partner within this tolerance relative to
# 1 + |z| (zeros of multiplicity k are only accurate to about eps**(1/k)).
ZERO_MATCH_RTOL = 1e-6
# Every delay of the construction is the lag a / (s + a) (unit DC gain) with a = the larger of
# LAG_POLE and the fastest stable mode |Re lambda| of A. A lag is transparent below a: the
# slower a, the more the precompensated agent differs from the agent in the band where the
# protocol acts (on the random bank at alpha = 20, the DC gain from w to y under the (are)
# feedback was 1.2-3.9x, median 1.9x, larger with a -> 0, pure integrators, than with a = 5).
# A faster a costs a larger eta of (are0) (eta > 2 a) and so a larger Q; with a no faster than
# A's own fastest mode, eta is the one of the agent alone.
LAG_POLE = 5.0
# a is moved up by this factor while it is within ZERO_MATCH_RTOL (1 + a) of minus an invariant
# zero of the agent (a pole there would cancel the zero and lose observability).
LAG_POLE_STEP = 1.25
# A wide agent (p < m) gets distinct lag poles, a (1 + LAG_SPREAD j) for its j-th lag state: a
# pole lambda of A_p whose eigenvectors map (through C_p) onto more than p input directions
# meets the (m - p)-dimensional right kernel of G(lambda), and y cannot see that mode.
LAG_SPREAD = 0.1


@dataclass(frozen=True, eq=False)
class Precompensator:
    """x_p' = A_p x_p + B_p v, u = C_p x_p, and what its verification found.

    ``orders_before``/``orders_after`` are the infinite-zero orders of the agent and of the
    augmented agent; ``checks`` the Assumption 2 items and uniform rank of the augmented
    agent; ``source`` is ``"auto"`` (built here) or ``"given"`` (protocol.precompensator).
    """

    A_p: np.ndarray
    B_p: np.ndarray
    C_p: np.ndarray
    source: str
    orders_before: tuple
    orders_after: tuple
    zeros_before: tuple
    zeros_after: tuple
    checks: dict

    @property
    def n_p(self) -> int:
        """Number of precompensator states."""
        return self.A_p.shape[0]

    def to_json(self) -> dict:
        """The ``precompensator`` object of ``design --json``."""
        return {
            "A_p": as_list(self.A_p),
            "B_p": as_list(self.B_p),
            "C_p": as_list(self.C_p),
            "infinite_zero_orders": list(self.orders_after),
            "infinite_zero_orders_before": list(self.orders_before),
            "invariant_zeros": complex_pairs(self.zeros_after),
            "assumptions": dict(self.checks),
            "source": self.source,
            "states": self.n_p,
        }


def complex_pairs(values) -> list:
    """Complex numbers as JSON-ready [re, im] pairs."""
    return [[float(np.real(z)), float(np.imag(z))] for z in values]


def augment(model: AgentModel, A_p, B_p, C_p) -> AgentModel:
    """The augmented agent of the proof of Theorem (theorem2a).

    A~ = [[A, B C_p], [0, A_p]], B~ = [0; B_p], C~ = [C, 0], E~ = [E; 0]; its state is
    x~ = [x; x_p], and its output C~ x~ = C x is the agent's own.
    """
    A_p, B_p, C_p = (np.asarray(M, float) for M in (A_p, B_p, C_p))
    n, n_p = model.n, A_p.shape[0]
    A = np.block([[model.A, model.B @ C_p], [np.zeros((n_p, n)), A_p]])
    B = np.vstack([np.zeros((n, B_p.shape[1])), B_p])
    C = np.hstack([model.C, np.zeros((model.p, n_p))])
    E = np.vstack([model.E, np.zeros((n_p, model.q))])
    return AgentModel.from_matrices(A, B, C, E)


def construct(model: AgentModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Build (A_p, B_p, C_p) that make a square invertible agent uniform rank.

    The algorithm equalizes the infinite-zero orders one delay at a time (the column version of
    the Wolovich-Falb interactor, in the special coordinate basis of Sannuti and Saberi, 1987,
    and Sannuti, Saberi and Zhang, Automatica 50, 2014, in which the infinite zeros are
    integrator chains of lengths q_1 <= ... <= q_p). A delay is the lag l(s) = a / (s + a),
    a = :func:`lag_pole`: at infinity it is a / s, so it raises an infinite-zero order exactly
    like an integrator, and l(0) = 1. With the current cascade G(s) P(s),
    P(s) = C_p (sI - A_p)^{-1} B_p + D_p (starting from P = I):

    1. read its infinite-zero orders from SLICOT; stop when they are all equal;
    2. let k be the lowest order and r its multiplicity. Then C A^j B = 0 for j < k - 1 and
       M = C A^{k-1} B has rank r. Its r dominant right singular vectors V1 are the input
       directions of the order-k channels (the decoupling input transformation); V2 spans
       the rest, and M V2 = 0;
    3. put one lag in front of the V1 directions: P <- P V diag(l(s) I_r, I). The Markov
       parameters of orders below k + 1 then vanish, so the lowest order grows, and each pass
       adds r to the sum of the orders.

    For a square agent with decoupled channels this puts q_p - q_k lags in front of channel k.
    A last lag in front of every channel (P <- P l(s)) removes D_p, as the form u = C_p x_p of
    the proof requires, so that every order of the augmented agent is q_p + 1: a strictly
    proper P raises every order by at least one, so q_p itself cannot be reached.

    The lags add no finite invariant zeros (the cascade's zeros are those of G and of P, and
    P(s) = product of orthogonal matrices and diag(l(s) I, I) has none: det P = l(s)^{n_p}),
    their modes at s = -a are stable, and they stay observable and controllable unless G has
    an invariant zero at -a, which :func:`lag_pole` avoids. P(0) is orthogonal: at low
    frequencies the agent seen from v is the agent itself, up to an orthogonal input change.
    The verification checks all of it anyway.

    Parameters
    ----------
    model : AgentModel
        A square agent (p = m) with an invertible transfer matrix.

    Returns
    -------
    A_p, B_p, C_p : ndarray
        Shapes (n_p, n_p), (n_p, m) and (m, n_p).

    Raises
    ------
    DesignError
        When the agent is not square, a direction count is numerically ambiguous or the
        orders do not equalize within m n steps.
    """
    n, m = model.n, model.m
    if model.p > m:
        raise DesignError(
            f"protocol.precompensator: the construction needs a right-invertible agent (p <= m), "
            f"found m = {m}, p = {model.p}"
        )
    pole = lag_pole(model)
    spread = 0.0 if model.p == m else LAG_SPREAD
    A_p, B_p, C_p, D_p = np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.eye(m)
    for _ in range(m * n + 1):
        cascade = _cascade(model, A_p, B_p, C_p, D_p)
        orders = system_structure(cascade.A, cascade.B, cascade.C).infinite_zero_orders
        if len(set(orders)) <= 1:
            break
        k, count = orders[0], orders.count(orders[0])
        markov = cascade.C @ np.linalg.matrix_power(cascade.A, k - 1) @ cascade.B
        _, singular_values, Vt = np.linalg.svd(markov)
        top = singular_values[count - 1]
        next_value = singular_values[count] if count < singular_values.size else 0.0
        if not top > DIRECTION_GAP * next_value:
            raise DesignError(
                f"protocol.precompensator: the {count} input direction(s) of the order-{k} "
                f"infinite zeros are numerically ambiguous (singular values {top:.3g} and "
                f"{next_value:.3g} of C A^{k - 1} B); give A_p, B_p, C_p explicitly"
            )
        V1, V2 = Vt[:count].T, Vt[count:].T
        poles = pole * (1.0 + spread * np.arange(A_p.shape[0], A_p.shape[0] + count))
        A_p, B_p, C_p, D_p = _delay(A_p, B_p, C_p, D_p, V1, V2, poles)
    else:
        raise DesignError(
            f"protocol.precompensator: the infinite-zero orders did not equalize within "
            f"{m * n} delays"
        )
    # u = C_p x_p has no feedthrough: one lag in front of every channel
    n_p = A_p.shape[0]
    poles = pole * (1.0 + spread * np.arange(n_p, n_p + m))
    A_p = np.block([[A_p, B_p], [np.zeros((m, n_p)), -np.diag(poles)]])
    C_p = np.hstack([C_p, D_p])
    B_p = np.vstack([np.zeros((n_p, m)), np.diag(poles)])
    return A_p, B_p, C_p


def lag_pole(model: AgentModel) -> float:
    """The a > 0 of the construction's lags a / (s + a).

    a = max(LAG_POLE, fastest stable mode |Re lambda| of A), moved up by LAG_POLE_STEP while
    -a is (within ZERO_MATCH_RTOL (1 + a)) an invariant zero of the agent.
    """
    eigenvalues = np.linalg.eigvals(model.A)
    pole = max(LAG_POLE, float(np.max(-eigenvalues.real, initial=0.0)))
    zeros = np.asarray(system_structure(model.A, model.B, model.C).invariant_zeros, complex)
    while np.any(np.abs(zeros + pole) <= ZERO_MATCH_RTOL * (1.0 + pole)):
        pole *= LAG_POLE_STEP
    return pole


def _cascade(model, A_p, B_p, C_p, D_p) -> AgentModel:
    """The agent driven through P(s) = C_p (sI - A_p)^{-1} B_p + D_p (E unused)."""
    n, n_p = model.n, A_p.shape[0]
    A = np.block([[model.A, model.B @ C_p], [np.zeros((n_p, n)), A_p]])
    B = np.vstack([model.B @ D_p, B_p])
    C = np.hstack([model.C, np.zeros((model.p, n_p))])
    return AgentModel.from_matrices(A, B, C, B)


def _delay(A_p, B_p, C_p, D_p, V1, V2, poles):
    """P(s) V diag(a_j / (s + a_j), I): r new lag states z, z' = -diag(a) (z - v1), before V1.

    The new input is v = [v1; v2] and the old one V1 z + V2 v2.
    """
    n_p, r, m = A_p.shape[0], V1.shape[1], V1.shape[0]
    A_new = np.block([[A_p, B_p @ V1], [np.zeros((r, n_p)), -np.diag(poles)]])
    B_new = np.block([[np.zeros((n_p, r)), B_p @ V2], [np.diag(poles), np.zeros((r, m - r))]])
    C_new = np.hstack([C_p, D_p @ V1])
    D_new = np.hstack([np.zeros((m, r)), D_p @ V2])
    return A_new, B_new, C_new, D_new


def verify(model: AgentModel, A_p, B_p, C_p, source: str) -> Precompensator:
    """Verify a precompensator and return it with what was checked.

    The augmented agent must be uniform rank (all its infinite-zero orders equal, read back
    from SLICOT) and satisfy Assumption 2 (stabilizable, observable, right-invertible,
    minimum-phase). A constructed one must also keep the agent's finite invariant zeros
    exactly; a given one may add zeros, but none in the closed right half plane (minimum
    phase).

    Raises
    ------
    DesignError
        One line naming the first check that fails.
    """
    where = "protocol.precompensator"
    A_p, B_p, C_p = (np.asarray(M, float) for M in (A_p, B_p, C_p))
    n_p = A_p.shape[0]
    if A_p.shape != (n_p, n_p) or n_p < 1:
        raise DesignError(f"{where}.A_p: expected a square matrix, found shape {A_p.shape}")
    if B_p.shape[0] != n_p or B_p.shape[1] < 1:
        raise DesignError(f"{where}.B_p: expected shape ({n_p}, any), found {B_p.shape}")
    if C_p.shape != (model.m, n_p):
        raise DesignError(f"{where}.C_p: expected shape ({model.m}, {n_p}), found {C_p.shape}")
    before = system_structure(model.A, model.B, model.C)
    augmented = augment(model, A_p, B_p, C_p)
    after = system_structure(augmented.A, augmented.B, augmented.C)
    margin = STABILITY_RTOL * _norm2(np.block([[augmented.A, augmented.B],
                                               [augmented.C, np.zeros((model.p, B_p.shape[1]))]]))
    zeros = np.array(after.invariant_zeros, dtype=complex).reshape(-1)
    orders = after.infinite_zero_orders
    checks = {
        "stabilizable": is_stabilizable(augmented.A, augmented.B),
        "observable": is_observable(augmented.A, augmented.C),
        "right_invertible": after.normal_rank == model.p,
        "minimum_phase": bool(np.all(zeros.real < -margin)),
        "uniform_rank": len(set(orders)) == 1 and len(orders) == after.normal_rank,
    }
    failures = {
        "uniform_rank": f"the augmented agent is not uniform rank (infinite-zero orders "
                        f"{_orders_text(orders)})",
        "stabilizable": "the augmented agent (A~, B~) is not stabilizable",
        "observable": "the augmented agent (C~, A~) is not observable",
        "right_invertible": f"the augmented agent is not right-invertible (normal rank "
                            f"{after.normal_rank}, expected {model.p})",
        "minimum_phase": "the augmented agent has an invariant zero at "
                         f"{_zero_text(zeros[np.argmax(zeros.real)]) if zeros.size else ''}",
    }
    for key in ("uniform_rank", "stabilizable", "observable", "right_invertible",
                "minimum_phase"):
        if not checks[key]:
            raise DesignError(f"{where}: {failures[key]}")
    if source == "auto" and not same_zeros(before.invariant_zeros, after.invariant_zeros):
        raise DesignError(
            f"{where}: the constructed precompensator changed the invariant zeros "
            f"({len(before.invariant_zeros)} before, {len(after.invariant_zeros)} after)"
        )
    return Precompensator(A_p=A_p, B_p=B_p, C_p=C_p, source=source,
                          orders_before=before.infinite_zero_orders, orders_after=orders,
                          zeros_before=before.invariant_zeros,
                          zeros_after=after.invariant_zeros, checks=checks)


def build(model: AgentModel) -> Precompensator:
    """Construct the precompensator for ``model`` (:func:`construct`) and verify it."""
    A_p, B_p, C_p = construct(model)
    return verify(model, A_p, B_p, C_p, "auto")


def same_zeros(first, second) -> bool:
    """Whether two multisets of zeros agree within ZERO_MATCH_RTOL (1 + |z|)."""
    first, second = list(first), list(second)
    if len(first) != len(second):
        return False
    remaining = list(second)
    for z in first:
        distances = [abs(z - w) / (1.0 + abs(z)) for w in remaining]
        best = int(np.argmin(distances))
        if distances[best] > ZERO_MATCH_RTOL:
            return False
        remaining.pop(best)
    return True


def _orders_text(orders) -> str:
    return ", ".join(str(k) for k in orders) if orders else "none"


def _zero_text(z: complex) -> str:
    return f"{z.real:+.6g}" if abs(z.imag) < 1e-12 else f"{z.real:+.6g}{z.imag:+.6g}j"
