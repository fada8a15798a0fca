"""An independent reference for the zero structure: the Emami-Naeini-Van Dooren deflation.

The package reads the zero structure from SLICOT (slycot's AG08BD). This hand-written
deflation of the Rosenbrock system matrix (Emami-Naeini and Van Dooren, Automatica 18, 1982;
the algorithm of SLICOT AB08ND) stays here as a cross-check written independently of SLICOT:
the tests compare both on every random bank.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg

from deltasync_ros.model import EPS, RANK_TOLERANCE_FACTOR, _norm2, rank_tolerance


def _system_tolerance(A, B, C, D) -> float:
    """Return the absolute rank tolerance for the deflations of [[A, B], [C, D]]."""
    return rank_tolerance(np.block([[A, B], [C, D]]))


def _row_compression(M: np.ndarray, tolerance: float) -> tuple[np.ndarray, int]:
    """Return an orthogonal U and r = rank M with the rows of U.T @ M below r negligible."""
    if M.size == 0:
        return np.eye(M.shape[0]), 0
    U, singular_values, _ = np.linalg.svd(M)
    return U, int(np.count_nonzero(singular_values > tolerance))


def _column_compression(M: np.ndarray, tolerance: float) -> tuple[np.ndarray, int]:
    """Return an orthogonal V and r = rank M with the first columns of M @ V but r negligible."""
    if M.size == 0:
        return np.eye(M.shape[1]), 0
    _, singular_values, Vt = np.linalg.svd(M)
    rank = int(np.count_nonzero(singular_values > tolerance))
    return np.hstack([Vt[rank:].T, Vt[:rank].T]), rank


class _Deflated(NamedTuple):
    """A deflated system and the rank of its D before each deflation step."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    feedthrough_ranks: tuple[int, ...]


def _deflate(A, B, C, D, tolerance: float) -> _Deflated:
    """Deflate R(s) = [[A - sI, B], [C, D]] until D has full row rank.

    Each step compresses the rows of [C D] to [[C1, D1], [C2, 0]] with D1 of full row rank
    sigma, then the columns of C2 to [0, C2'] with C2' of full column rank rho, and eliminates
    the rho states that C2' pins down: the reduced system (A11, B1, [A21; C11], [B2; D1]) has
    the same finite zeros (the elimination is unimodular) and rho less normal rank and states.
    Rows whose [C2, 0] part is negligible are dropped. For D = 0 the sigma of step j + 1 is the
    number of infinite zeros of order at most j (Emami-Naeini and Van Dooren, 1982).
    """
    ranks = []
    while C.shape[0] > 0:
        n = A.shape[0]
        U, sigma = _row_compression(D, tolerance)
        ranks.append(sigma)
        rotated = U.T @ np.hstack([C, D])
        C_top, D_top, C_bottom = rotated[:sigma, :n], rotated[:sigma, n:], rotated[sigma:, :n]
        if sigma == C.shape[0]:
            break
        V, rho = _column_compression(C_bottom, tolerance)
        if rho == 0:
            C, D = C_top, D_top
            break
        kept = n - rho
        A_rotated, B_rotated, C_rotated = V.T @ A @ V, V.T @ B, C_top @ V
        A, B, C, D = (
            A_rotated[:kept, :kept],
            B_rotated[:kept],
            np.vstack([A_rotated[kept:, :kept], C_rotated[:, :kept]]),
            np.vstack([B_rotated[kept:], D_top]),
        )
    return _Deflated(A, B, C, D, tuple(ranks))



def reference_structure(A, B, C, D=None):
    """(invariant zeros, normal rank, uniform-rank order or None) by the deflation."""
    A, B, C = (np.asarray(M, float) for M in (A, B, C))
    D = np.zeros((C.shape[0], B.shape[1])) if D is None else np.asarray(D, float)
    tolerance = _system_tolerance(A, B, C, D)
    first = _deflate(A, B, C, D, tolerance)
    normal_rank = first.D.shape[0]
    order = None
    if normal_rank:
        ranks = first.feedthrough_ranks
        step = next(k for k, rank in enumerate(ranks) if rank > 0)
        order = step if ranks[step] == normal_rank else None
    A1, B1, C1, D1 = first.A, first.B, first.C, first.D
    At, Ct, Bt, Dt, _ = _deflate(A1.T, C1.T, B1.T, D1.T, tolerance)
    A2, B2, C2, D2 = At.T, Bt.T, Ct.T, Dt.T
    n_f, p_f = A2.shape[0], D2.shape[0]
    if n_f == 0:
        zeros = np.zeros(0, dtype=complex)
    elif p_f == 0:
        zeros = scipy.linalg.eigvals(A2)
    else:
        Q, _ = np.linalg.qr(np.hstack([C2, D2]).T, mode="complete")
        null_basis = Q[:, p_f:]
        pencil_M = np.hstack([A2, B2]) @ null_basis
        pencil_N = null_basis[:n_f, :]
        alpha, beta = scipy.linalg.eigvals(pencil_M, pencil_N, homogeneous_eigvals=True)
        alpha_size = np.abs(alpha) / max(_norm2(pencil_M), np.finfo(float).tiny)
        beta_size = np.abs(beta) / max(_norm2(pencil_N), np.finfo(float).tiny)
        finite = beta_size > RANK_TOLERANCE_FACTOR * n_f * EPS * alpha_size
        zeros = alpha[finite] / beta[finite]
    return np.sort_complex(np.asarray(zeros, dtype=complex)), normal_rank, order
