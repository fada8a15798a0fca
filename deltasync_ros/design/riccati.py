"""Riccati and Lyapunov solves of the paper: (eq-Riccati), (are0) and the family (are) in alpha.

(eq-Riccati) and the first solve of (are) use scipy.linalg. The collaborative engines need
P_alpha of (are) again whenever an agent's alpha_i has moved, so ``PAlphaSolver`` refines the
agent's previous P_alpha by Newton-Kleinman iterations, batched over agents, exact per agent
whatever the batch (elementwise products plus numpy's per-matrix LAPACK solve).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from deltasync_ros.linalg import batch_matmul

NEWTON_RTOL = 1e-13
NEWTON_MAX_ITER = 50
# Newton-Kleinman's roundoff floor (``PAlphaSolver.refine``): once an agent's relative change is
# at most NEWTON_STAGNATION and has stopped decreasing for NEWTON_FLAT_STEPS steps in a row, each
# step at most NEWTON_FLAT_GROWTH times the smallest change so far (flat, not a jump), the
# iteration stops there, provided the (are) residual of the kept iterate is at most
# NEWTON_RESIDUAL relative; otherwise that agent falls back to scipy's CARE.
NEWTON_STAGNATION = 1e-8
NEWTON_FLAT_STEPS = 2
NEWTON_FLAT_GROWTH = 10.0
NEWTON_RESIDUAL = 1e-9
# refine's stop reasons (stats=True): on the tolerance, on the floor, NEWTON_MAX_ITER solves
# spent (the last iterate returned as is), scipy's CARE (a non-finite iterate, or a floor stop
# whose residual exceeded NEWTON_RESIDUAL)
STOP_TOLERANCE, STOP_FLOOR, STOP_MAXITER, STOP_COLD = 0, 1, 2, 3
STOP_NAMES = ("tolerance", "floor", "maxiter", "cold")


def care(A: np.ndarray, B: np.ndarray, Qw: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Stabilizing solution of A^T P + P A - P B R^{-1} B^T P + Qw = 0 (scipy.linalg)."""
    R = np.eye(B.shape[1]) if R is None else R
    P = sla.solve_continuous_are(A, B, Qw, R)
    return 0.5 * (P + P.T)


def care_residual(A, B, Qw, P, R=None) -> float:
    """Relative Frobenius residual of the CARE at P."""
    R = np.eye(B.shape[1]) if R is None else R
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T) @ P + Qw
    scale = max(1.0, np.linalg.norm(A.T @ P, "fro"), np.linalg.norm(Qw, "fro"))
    return float(np.linalg.norm(res, "fro") / scale)


# Up to this state dimension the batched Lyapunov solve uses the Kronecker form (one gufunc call
# for the whole batch, O(n^6) each); above it, Bartels-Stewart (LAPACK) agent by agent, O(n^3),
# which the augmented agents of Theorem 2a (n ~ 10-20) need. Either is exact per agent.
KRONECKER_MAX_N = 5
_GEES, _TRSYL = sla.lapack.dgees, sla.lapack.dtrsyl


def _lyapunov_schur(F: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Solve F^T X + X F = -W by Bartels-Stewart: LAPACK dgees, then dtrsyl.

    The algorithm of ``scipy.linalg.solve_continuous_lyapunov`` called without its input
    validation, which costs more than the solve at these sizes (2-4x faster at n = 6-17). With
    F = Z T Z^T (real Schur), Y = Z^T X Z solves T^T Y + Y T = -Z^T W Z. A solve LAPACK flags
    (common eigenvalues of F and -F) goes to scipy, which reports it the same way as before.
    """
    T, _, _, _, Z, _, info = _GEES(lambda re, im: None, F, compute_v=1, sort_t=0)
    if info == 0:
        Y, scale, info = _TRSYL(T, T, -(Z.T @ W @ Z), trana="T", tranb="N", isgn=1)
        if info == 0:
            return Z @ (Y if scale == 1.0 else Y / scale) @ Z.T
    return sla.solve_continuous_lyapunov(F.T, -W)


def _lyapunov_batch(F: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Solve F[b]^T X + X F[b] = -W[b] for a batch, each matrix on its own.

    For n <= KRONECKER_MAX_N via the Kronecker form (row-major vec): the operator
    kron(F^T, I) + kron(I, F^T) is assembled with elementwise operations and solved with
    numpy's gufunc, which calls LAPACK on each matrix independently. For larger n by
    Bartels-Stewart (``_lyapunov_schur``) in a loop over the batch.
    """
    k, n, _ = F.shape
    if n > KRONECKER_MAX_N:
        X = np.empty_like(W)
        for b in range(k):
            X[b] = _lyapunov_schur(F[b], W[b])
        return 0.5 * (X + np.swapaxes(X, 1, 2))
    eye = np.eye(n)
    Ft = np.swapaxes(F, 1, 2)
    left = Ft[:, :, None, :, None] * eye[None, None, :, None, :]
    right = eye[None, :, None, :, None] * Ft[:, None, :, None, :]
    op = (left + right).reshape(k, n * n, n * n)
    X = np.linalg.solve(op, -W.reshape(k, n * n, 1)).reshape(k, n, n)
    return 0.5 * (X + np.swapaxes(X, 1, 2))


class PAlphaSolver:
    """P_alpha of (are): A^T P + P A - alpha P B B^T P + 2 eps P + C^T C = 0, for alpha > 0.

    With A_eps = A + eps I this is the standard CARE with input matrix sqrt(alpha) B. The first
    solve of an agent uses scipy.linalg; later ones start Newton-Kleinman from that agent's last
    P_alpha. alpha_i is nondecreasing under (protocol2.3), and a P_alpha' with alpha' <= alpha
    is stabilizing for alpha (A_eps - alpha B B^T P_alpha' has P_alpha' as Lyapunov function),
    so the iteration converges quadratically from there.

    Parameters
    ----------
    A, B, C : ndarray
        The agent model.
    epsilon : float
        The eps > 0 of (are).
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, epsilon: float):
        self.A_eps = np.asarray(A, float) + epsilon * np.eye(A.shape[0])
        self.B = np.asarray(B, float)
        self.BBt = self.B @ self.B.T
        self.CtC = np.asarray(C, float).T @ np.asarray(C, float)
        self.epsilon = float(epsilon)

    def cold(self, alpha: float) -> np.ndarray:
        """P_alpha from scratch (scipy.linalg.solve_continuous_are)."""
        if not alpha > 0:
            raise ValueError(f"P_alpha needs alpha > 0, found {alpha!r}")
        return care(self.A_eps, np.sqrt(alpha) * self.B, self.CtC)

    def d_alpha(self, alpha: np.ndarray, P: np.ndarray) -> np.ndarray:
        """dP_alpha/dalpha for a batch (k,), (k, n, n) at the P_alpha of each alpha: (are)
        differentiated in alpha, F^T P' + P' F = P B B^T P with F = A_eps - alpha B B^T P
        Hurwitz. Exact per agent whatever the batch, as ``refine``."""
        a3 = np.asarray(alpha, float)[:, None, None]
        gain = batch_matmul(self.BBt, P)  # B B^T P
        return _lyapunov_batch(self.A_eps[None] - a3 * gain, -batch_matmul(P, gain))

    def residual(self, alpha: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Relative (are) residual for a batch: max|A_eps^T P + P A_eps - alpha P B B^T P + C^T C|
        / max|P| per agent, shape (k,)."""
        a3 = np.asarray(alpha, float)[:, None, None]
        AtP = np.swapaxes(self.A_eps, 0, 1)[None] @ P
        R = AtP + np.swapaxes(AtP, 1, 2) - a3 * batch_matmul(P, batch_matmul(self.BBt, P))
        R = R + self.CtC[None]
        return np.max(np.abs(R), axis=(1, 2)) / np.max(np.abs(P), axis=(1, 2))

    def refine(self, alpha: np.ndarray, P_start: np.ndarray, stats: bool = False):
        """Newton-Kleinman for a batch: alpha shape (k,), P_start shape (k, n, n).

        Each agent stops on the first of:

        - tolerance: its relative change max|P_k+1 - P_k| / max|P_k+1| is at most NEWTON_RTOL;
          P_k+1 is returned (the rule, and the bits, of the plain iteration);
        - floor: the change is at most NEWTON_STAGNATION and has not decreased for
          NEWTON_FLAT_STEPS consecutive steps, each at most NEWTON_FLAT_GROWTH times the
          smallest change so far (a jump is not a floor: the iteration goes on). The iterate
          with the smallest incoming change is returned, and only if its (are) residual
          (``residual``: max-norm, relative to max|P|) is at most NEWTON_RESIDUAL; otherwise
          the agent's P is scipy's CARE (``cold``) and its reason STOP_COLD;
        - maxiter: NEWTON_MAX_ITER solves; the last iterate is returned as is (no residual is
          guaranteed: a caller that needs one checks the reason);
        - cold: a non-finite iterate, replaced by ``cold``.

        Guaranteed: a tolerance stop's last change is <= NEWTON_RTOL relative; a floor stop's
        returned P satisfies (are) to NEWTON_RESIDUAL relative (checked, not assumed); a cold
        stop is scipy's solve. Nothing is claimed for a maxiter stop. Each agent's iterates
        depend only on its own alpha and P_start, so a batch of one gives the same bits as the
        same agent inside a batch of many. ``stats=True`` also returns, shapes (k,), each
        agent's number of Lyapunov solves, the incoming relative change of the returned iterate
        (0 for a cold stop) and its stop reason (STOP_TOLERANCE ... STOP_COLD, STOP_NAMES).
        """
        alpha = np.asarray(alpha, float)
        P = np.array(P_start, float)
        k = alpha.shape[0]
        active = np.ones(k, dtype=bool)
        last = np.full(k, np.inf)  # each agent's previous relative change
        best = np.full(k, np.inf)  # the smallest relative change so far, that of P_best
        P_best = P.copy()
        flat = np.zeros(k, dtype=int)  # consecutive flat non-decreasing steps below the floor
        count = np.zeros(k, dtype=int)
        reason = np.full(k, STOP_MAXITER)
        a3 = alpha[:, None, None]
        for _ in range(NEWTON_MAX_ITER):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            Pk = P[idx]
            ak = a3[idx]
            gain = batch_matmul(self.BBt, Pk)  # B B^T P
            F = self.A_eps[None] - ak * gain
            W = self.CtC[None] + ak * batch_matmul(Pk, gain)  # C^T C + alpha P B B^T P
            Pn = _lyapunov_batch(F, W)
            change = np.max(np.abs(Pn - Pk), axis=(1, 2))
            scale = np.max(np.abs(Pn), axis=(1, 2))
            P[idx] = Pn
            count[idx] += 1
            relative = change / scale
            prev = last[idx]
            candidate = ((prev <= NEWTON_STAGNATION) & (relative >= prev)
                         & (relative <= NEWTON_FLAT_GROWTH * best[idx]))
            flat[idx] = np.where(candidate, flat[idx] + 1, 0)
            better = relative < best[idx]
            best[idx[better]] = relative[better]
            P_best[idx[better]] = Pn[better]
            last[idx] = relative
            tol = ~(change > NEWTON_RTOL * scale)
            floor = ~tol & (flat[idx] >= NEWTON_FLAT_STEPS)
            bad = ~np.isfinite(scale)
            reason[idx[tol]] = STOP_TOLERANCE
            if np.any(floor):
                f = idx[floor & ~bad]
                P[f] = P_best[f]
                last[f] = best[f]
                reason[f] = STOP_FLOOR
                if f.size:
                    off = f[~(self.residual(alpha[f], P[f]) <= NEWTON_RESIDUAL)]
                    for b in off:
                        P[b] = self.cold(float(alpha[b]))
                    last[off], reason[off] = 0.0, STOP_COLD
            if np.any(bad):
                for b in idx[bad]:
                    P[b] = self.cold(float(alpha[b]))
                last[idx[bad]], reason[idx[bad]] = 0.0, STOP_COLD
            active[idx[tol | floor | bad]] = False
        return (P, count, last, reason) if stats else P
