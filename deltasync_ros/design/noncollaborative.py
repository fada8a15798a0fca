"""Synthesis of the noncollaborative adaptive protocol, box (protocol), Section 3.

From (A, B, C, E) satisfying Assumption 1 it builds S and T of the box (S B = [0; B2],
T C S^-1 = blkdiag(C1, I), S E = [0; E2]), the blocks A11, A12 of (eq6), an H1 with
A11 + H1 C1 Hurwitz, P of (eq-Riccati), and the coherence level delta that d guarantees.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deltasync_ros.design.common import (
    DELTA_SAFETY,
    as_list,
    is_hurwitz,
    max_real_eig,
    null_space_rows,
    relative_tol,
)
from deltasync_ros.design.riccati import care, care_residual
from deltasync_ros.errors import AssumptionError, DesignError
from deltasync_ros.model import AgentModel, analyze, system_structure, unstable_zeros


@dataclass(frozen=True, eq=False)
class NoncollaborativeDesign:
    """Everything the noncollaborative protocol (protocol) needs, plus what it guarantees.

    Coordinates: (x1; x2) = S x and (y1; y2) = T y as in (STT); x1 has n1 = n - m entries,
    y1 has p1 = p - m. ``P`` solves (eq-Riccati); ``BtP`` is B~^T P and ``PBBtP`` is
    P B~ B~^T P, the matrices printed in (protocol-example).
    """

    model: AgentModel
    S: np.ndarray
    T: np.ndarray
    A_tilde: np.ndarray
    B_tilde: np.ndarray
    C_tilde: np.ndarray
    E_tilde: np.ndarray
    A11: np.ndarray
    A12: np.ndarray
    C1: np.ndarray
    H1: np.ndarray
    P: np.ndarray
    BtP: np.ndarray
    PBBtP: np.ndarray
    d: float
    delta: float
    lambda_min_P: float
    norm_CSinv: float
    riccati_residual: float
    assumptions: dict
    warnings: tuple = field(default=())
    delta_requested: float | None = None

    kind = "noncollaborative"

    @property
    def n1(self) -> int:
        """Dimension of x1 (and of the observer state xi_hat_1), n - m."""
        return self.A11.shape[0]

    @property
    def p1(self) -> int:
        """Dimension of y1 = C1 x1, p - m."""
        return self.C1.shape[0]

    def to_json(self) -> dict:
        """The ``design --json`` object (a contract: its keys are listed in the README)."""
        out = {
            "protocol": self.kind,
            "assumptions": dict(self.assumptions),
            "S": as_list(self.S),
            "T": as_list(self.T),
            "A_tilde": as_list(self.A_tilde),
            "B_tilde": as_list(self.B_tilde),
            "C_tilde": as_list(self.C_tilde),
            "H1": as_list(self.H1),
            "P": as_list(self.P),
            "d": self.d,
            "delta": self.delta,
            "E_tilde": as_list(self.E_tilde),
            "A11": as_list(self.A11),
            "A12": as_list(self.A12),
            "C1": as_list(self.C1),
            "BtP": as_list(self.BtP),
            "PBBtP": as_list(self.PBBtP),
            "lambda_min_P": self.lambda_min_P,
            "norm_CSinv": self.norm_CSinv,
            "riccati_residual": self.riccati_residual,
            "observer_poles": _eig_list(self.A11 + self.H1 @ self.C1),
            "warnings": list(self.warnings),
        }
        structure = system_structure(self.model.A, self.model.B, self.model.C)
        out["infinite_zero_orders"] = list(structure.infinite_zero_orders)
        out["invariant_zeros"] = [[float(z.real), float(z.imag)]
                                  for z in structure.invariant_zeros]
        out["precompensator"] = None
        if self.delta_requested is not None:
            out["delta_requested"] = self.delta_requested
        return out


def _eig_list(M: np.ndarray) -> list:
    eigs = np.linalg.eigvals(M) if M.size else np.array([])
    return [[float(z.real), float(z.imag)] for z in sorted(eigs, key=lambda z: (z.real, z.imag))]


def noncollaborative_assumptions(model: AgentModel) -> dict:
    """Assumption 1.1-1.5 as booleans, under the ``design --json`` key names."""
    report = analyze(model)
    return {
        "stabilizable": report.stabilizable,
        "detectable": report.detectable,
        "im_E_in_im_B": report.im_E_in_im_B,
        "relative_degree_one": report.relative_degree_one,
        "left_invertible": report.left_invertible,
        "minimum_phase": report.minimum_phase,
    }, report


def check_assumption_1(model: AgentModel) -> tuple[dict, object]:
    """Raise ``AssumptionError`` for the first violated item of Assumption 1."""
    flags, report = noncollaborative_assumptions(model)
    if not flags["stabilizable"]:
        raise AssumptionError("Assumption 1.1 (stabilizable)", "(A, B) is not stabilizable")
    if not flags["detectable"]:
        raise AssumptionError("Assumption 1.1 (detectable)", "(C, A) is not detectable")
    if not flags["im_E_in_im_B"]:
        raise AssumptionError("Assumption 1.2 (Im E in Im B)", "Im E is not contained in Im B")
    if not flags["relative_degree_one"]:
        raise AssumptionError(
            "Assumption 1.3 (relative degree one)", "C B does not have full column rank"
        )
    if not flags["left_invertible"]:
        raise AssumptionError(
            "Assumption 1.4 (left-invertible)", "the transfer matrix has normal rank below m"
        )
    if not flags["minimum_phase"]:
        bad = unstable_zeros(model.A, model.B, model.C)
        raise AssumptionError(
            "Assumption 1.5 (minimum-phase)", f"invariant zero at {_format_zero(bad[-1])}"
        )
    return flags, report


def _format_zero(z: complex) -> str:
    if abs(z.imag) < 1e-12:
        return f"{z.real:+.6g}"
    return f"{z.real:+.6g}{z.imag:+.6g}j"


def default_transformations(model: AgentModel) -> tuple[np.ndarray, np.ndarray]:
    """S and T of the box, for any agent with B and C B of full column rank.

    T = [N; (CB)^+] with N spanning the left null space of C B, so T C B = [0; I]. Then
    x2 = (CB)^+ C x, and x1 = V x with V spanning the left null space of B. S = [V; (CB)^+ C]
    is invertible, S B = [0; I] (B2 = I), and T C S^-1 = blkdiag(C1, I) because the rows of
    N C annihilate B and hence lie in the row space of V. Im E in Im B gives S E = [0; E2].
    """
    B, C = model.B, model.C
    m = model.m
    CB = C @ B
    N = null_space_rows(CB, m)  # (p - m) x p
    CB_pinv = np.linalg.pinv(CB)  # m x p
    T = np.vstack([N, CB_pinv])
    V = null_space_rows(B, m)  # (n - m) x n
    S = np.vstack([V, CB_pinv @ C])
    return S, T


def verify_transformations(model: AgentModel, S: np.ndarray, T: np.ndarray) -> dict:
    """Check the box's identities for S and T; raise ``DesignError`` naming the first failure.

    Returns the blocks: S^-1, B2, C1, E2.
    """
    n, m, p = model.n, model.m, model.p
    n1, p1 = n - m, p - m
    tol = relative_tol(model.A, model.B, model.C, model.E, S, T)
    if np.linalg.matrix_rank(S) < n or np.linalg.cond(S) > 1e12:
        raise DesignError("protocol.S: expected an invertible matrix, found a singular one")
    if np.linalg.matrix_rank(T) < p or np.linalg.cond(T) > 1e12:
        raise DesignError("protocol.T: expected an invertible matrix, found a singular one")
    S_inv = np.linalg.inv(S)
    SB = S @ model.B
    if np.max(np.abs(SB[:n1]), initial=0.0) > tol:
        raise DesignError(f"protocol.S: expected S B = [0; B2], found nonzero top {n1} rows")
    B2 = SB[n1:]
    if np.linalg.matrix_rank(B2) < m:
        raise DesignError(
            "protocol.S: expected S B = [0; B2] with B2 invertible, found singular B2"
        )
    SE = S @ model.E
    if np.max(np.abs(SE[:n1]), initial=0.0) > tol:
        raise DesignError(f"protocol.S: expected S E = [0; E2], found nonzero top {n1} rows")
    Ct = T @ model.C @ S_inv
    expected_I = Ct[p1:, n1:]
    if (
        np.max(np.abs(Ct[:p1, n1:]), initial=0.0) > tol
        or np.max(np.abs(Ct[p1:, :n1]), initial=0.0) > tol
        or np.max(np.abs(expected_I - np.eye(m))) > tol
    ):
        raise DesignError("protocol.T: expected T C S^-1 = blkdiag(C1, I), found other blocks")
    return {"S_inv": S_inv, "B2": B2, "C1": Ct[:p1, :n1], "E2": SE[n1:]}


def default_H1(A11: np.ndarray, C1: np.ndarray) -> np.ndarray:
    """An observer gain H1 with A11 + H1 C1 Hurwitz: H1 = -Y C1^T, Y from the dual CARE.

    Y solves A11 Y + Y A11^T - Y C1^T C1 Y + I = 0 (a Kalman-filter Riccati equation), whose
    stabilizing solution exists because (C1, A11) is detectable (minimum-phase, left-invertible).
    With p1 = 0 there is nothing to inject and A11 (the zero dynamics) is already Hurwitz.
    """
    n1, p1 = A11.shape[0], C1.shape[0]
    if p1 == 0 or n1 == 0:
        return np.zeros((n1, p1))
    Y = care(A11.T, C1.T, np.eye(n1))
    return -Y @ C1.T


def synthesize_noncollaborative(
    model: AgentModel,
    *,
    d: float | None = None,
    delta: float | None = None,
    S=None,
    T=None,
    H1=None,
) -> NoncollaborativeDesign:
    """Synthesize box (protocol) for an agent satisfying Assumption 1.

    Parameters
    ----------
    model : AgentModel
    d, delta : float
        Exactly one: the adaptation threshold d of (protocol), or the coherence level delta
        from which d is chosen (d = lambda_min(P) (0.9 delta / ||C S^-1||)^2).
    S, T, H1 : ndarray, optional
        Overrides, verified against the box's identities and A11 + H1 C1 Hurwitz.

    Returns
    -------
    NoncollaborativeDesign

    Raises
    ------
    AssumptionError
        When Assumption 1 fails (naming the item).
    DesignError
        When an override does not have its defining property.

    Notes
    -----
    The printed (dchoice) is garbled. The guarantee used here follows the proof of Theorem 1:
    rho_i stops adapting below xi_hat^T P xi_hat = d, so eventually xi^T P xi <= delta_bar for
    any delta_bar > d, and ||zeta_i|| = ||C S^-1 xi_i|| <= ||C S^-1|| sqrt(delta_bar /
    lambda_min(P)). The reported delta is ||C S^-1|| sqrt(d / lambda_min(P)).
    """
    if (d is None) == (delta is None):
        raise DesignError("protocol: expected exactly one of d and delta")
    flags, _ = check_assumption_1(model)
    n, m = model.n, model.m
    n1 = n - m
    if S is None and T is None:
        S, T = default_transformations(model)
    elif S is None or T is None:
        S0, T0 = default_transformations(model)
        S = S0 if S is None else np.asarray(S, float)
        T = T0 if T is None else np.asarray(T, float)
    S, T = np.asarray(S, float), np.asarray(T, float)
    blocks = verify_transformations(model, S, T)
    S_inv = blocks["S_inv"]
    A_tilde = S @ model.A @ S_inv
    B_tilde = S @ model.B
    C_tilde = T @ model.C @ S_inv
    E_tilde = S @ model.E
    A11, A12 = A_tilde[:n1, :n1], A_tilde[:n1, n1:]
    C1 = blocks["C1"]
    warnings = []
    if H1 is None:
        H1 = default_H1(A11, C1)
    else:
        H1 = np.asarray(H1, float)
    if H1.shape != (n1, C1.shape[0]):
        raise DesignError(f"protocol.H1: expected shape {(n1, C1.shape[0])}, found {H1.shape}")
    if not is_hurwitz(A11 + H1 @ C1):
        raise DesignError(
            "protocol.H1: expected A11 + H1 C1 Hurwitz, found an eigenvalue with real part "
            f"{max_real_eig(A11 + H1 @ C1):+.6g}"
        )
    P = care(A_tilde, B_tilde, np.eye(n))  # (eq-Riccati)
    residual = care_residual(A_tilde, B_tilde, np.eye(n), P)
    lambda_min = float(np.linalg.eigvalsh(P)[0])
    norm_CSinv = float(np.linalg.norm(model.C @ S_inv, 2))
    delta_requested = None
    if d is None:
        delta_requested = float(delta)
        d = lambda_min * (DELTA_SAFETY * delta / norm_CSinv) ** 2
    delta_guaranteed = norm_CSinv * np.sqrt(d / lambda_min)
    BtP = B_tilde.T @ P
    return NoncollaborativeDesign(
        model=model,
        S=S,
        T=T,
        A_tilde=A_tilde,
        B_tilde=B_tilde,
        C_tilde=C_tilde,
        E_tilde=E_tilde,
        A11=A11,
        A12=A12,
        C1=C1,
        H1=H1,
        P=P,
        BtP=BtP,
        PBBtP=BtP.T @ BtP,
        d=float(d),
        delta=float(delta_guaranteed),
        lambda_min_P=lambda_min,
        norm_CSinv=norm_CSinv,
        riccati_residual=residual,
        assumptions=flags,
        warnings=tuple(warnings),
        delta_requested=delta_requested,
    )
