"""The continuous-time engine: the fully coupled network as one ODE, the accuracy reference.

Live neighbour signals and P_alpha(t), the kernel's own field, sampled on the t_k grid. Switches
of the adaptation laws are located, P_alpha is a shared table in log alpha, and the method turns
implicit (Radau, sparse Jacobian) when stability limits the step: see docs/algorithms.md.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sparse
from numpy.polynomial import chebyshev
from scipy.integrate import DOP853, RK45, Radau
from scipy.integrate._ivp.radau import RadauDenseOutput
from scipy.integrate._ivp.rk import Dop853DenseOutput, RkDenseOutput
from scipy.optimize import brentq

from deltasync_ros.design.riccati import STOP_FLOOR, STOP_MAXITER
from deltasync_ros.errors import DivergenceError, RunInterrupted
from deltasync_ros.kernel import AgentState, step_time, weighted_sum
from deltasync_ros.linalg import colsum
from deltasync_ros.run.lockstep import RunResult, RunSetup, Trajectory

RTOL, ATOL = 1e-10, 1e-12
METHODS = ("auto", "DOP853", "RK45", "Radau")
TABLE_RTOL = 1e-10  # PAlphaTable: Hermite interpolant vs exact P_alpha at interval midpoints
# PAlphaTable: where the exact P_alpha is only known to a roundoff r > TABLE_RTOL (Newton-Kleinman
# stopped on its floor, riccati.STOP_FLOOR, residual checked), the midpoint test accepts
# min(TABLE_FLOOR * r, TABLE_FLOOR_CAP) instead: it cannot resolve less. No other stop loosens it
TABLE_FLOOR = 10.0
TABLE_FLOOR_CAP = 1e-8
STIFF_CHECK_EVERY = 200  # DOP853 steps between two spectral-radius estimates (method auto)
STABILITY = {"DOP853": 6.0, "RK45": 3.3}  # stability intervals on the negative real axis
# method auto, collaborative: the switch to Radau is a trial of this many Radau steps; Radau stays
# only if its right-hand sides per simulated second (its Jacobians' included) are fewer than the
# explicit method's over its last stiffness-check window, else the explicit method resumes, and a
# new trial waits until the spectral radius is RADAU_RETRY times the one that lost
RADAU_TRIAL = 50
RADAU_RETRY = 2.0
SWITCH_WINDOW = 40  # method auto: RK45 while more than half of the last 40 steps ended in a switch
_SOLVERS = {"DOP853": DOP853, "RK45": RK45, "Radau": Radau}
SWITCHING = ("auto", "located", "corrected", "stepped")
CORRECT_FROM = 100  # switching auto: per-agent corrected switches from this many agents on
SWITCH_RTOL = 1e-8  # corrected switches: the bound on the correction's estimated remainder
CORRECTION_TERMS = 3  # corrected switches: delta1 .. delta_K of the Picard series
CAP_RELAX = 1.2  # corrected switches: the step cap grows by this after every accepted step
VARIATION_CHECK = False  # corrected switches: estimate J's variation over the step (delta2)
# corrected switches (explicit throughout): every STABLE_CHECK_EVERY steps the Jacobian's spectral
# radius r is estimated and the step capped at STABLE_CAP times the method's stability interval
# over r. At the stability limit the error control otherwise overshoots it and rejects ~1 step
# in 3 (12 right-hand sides each, for DOP853)
STABLE_CHECK_EVERY = 100
STABLE_CAP = 0.95


class PAlphaTable:
    """P_alpha of (are) as a function of alpha > 0, by cubic Hermite interpolation in log alpha.

    At each node u_k = log alpha_k the table holds P and dP/du = alpha dP/dalpha. Differentiating
    (are), A_eps^T P + P A_eps - alpha P B B^T P + C^T C = 0, in alpha gives
    F^T P' + P' F = P B B^T P with F = A_eps - alpha B B^T P Hurwitz, one Lyapunov solve per node.
    The interpolant is C^1 in alpha (an implicit integrator needs a smooth field), and every
    interval is split until its midpoint value is within ``rtol`` of the exact P_alpha.

    Parameters
    ----------
    solver : PAlphaSolver
        The design's P_alpha solver (scipy's CARE for each node).
    alpha0 : float
        The first node.
    """

    def __init__(self, solver, alpha0: float, rtol: float = TABLE_RTOL, step: float = 0.02):
        self.solver, self.rtol, self.step = solver, rtol, step
        u0 = math.log(alpha0 if alpha0 > 0 else 1.0)
        P, D, _ = self._exact(u0)
        self.u = np.array([u0])
        self.P = P[None]
        self.D = D[None]
        self.exact_solves = 1

    def _exact(self, u: float, below=None):
        """P_alpha, dP/du and P_alpha's relative roundoff at u: Newton-Kleinman from the
        P_alpha' of a node below (alpha' <= alpha, so stabilizing, as in the kernel), else
        scipy's CARE. The roundoff is the last relative change of a floor stop only; any other
        stop gives 0, and a maxiter stop (no residual guaranteed) is replaced by scipy's CARE."""
        alpha = math.exp(u)
        if below is None:
            P, noise = self.solver.cold(alpha), 0.0
        else:
            P, _, change, reason = self.solver.refine(np.array([alpha]), below[None],
                                                      stats=True)
            P, noise = P[0], 0.0
            if reason[0] == STOP_FLOOR:
                noise = float(change[0])
            elif reason[0] == STOP_MAXITER:
                P = self.solver.cold(alpha)
        F = self.solver.A_eps - alpha * self.solver.BBt @ P
        X = sla.solve_continuous_lyapunov(F.T, P @ self.solver.BBt @ P)
        return P, alpha * 0.5 * (X + X.T), noise

    @staticmethod
    def _hermite(s, width, P0, D0, P1, D1):
        s2, s3 = s * s, s * s * s
        h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
        h01, h11 = -2 * s3 + 3 * s2, s3 - s2
        return h00 * P0 + (h10 * width) * D0 + h01 * P1 + (h11 * width) * D1

    def _interval(self, ua: float, Pa, Da, ub: float, Pb, Db, depth: int = 0) -> list:
        """Nodes strictly after ua up to ub, splitting [ua, ub] until the midpoint is exact."""
        um = 0.5 * (ua + ub)
        Pm, Dm, noise = self._exact(um, Pa)
        self.exact_solves += 1
        guess = self._hermite(0.5, ub - ua, Pa, Da, Pb, Db)
        rtol = max(self.rtol, min(TABLE_FLOOR * noise, TABLE_FLOOR_CAP))
        if np.max(np.abs(guess - Pm)) <= rtol * np.max(np.abs(Pm)) or depth > 30:
            return [(ub, Pb, Db)]
        return (self._interval(ua, Pa, Da, um, Pm, Dm, depth + 1)
                + self._interval(um, Pm, Dm, ub, Pb, Db, depth + 1))

    def _extend(self, lo: float, hi: float) -> None:
        u, P, D = list(self.u), list(self.P), list(self.D)
        while u[-1] < hi:
            ub = u[-1] + self.step
            Pb, Db, _ = self._exact(ub, P[-1])
            self.exact_solves += 1
            for node in self._interval(u[-1], P[-1], D[-1], ub, Pb, Db):
                u.append(node[0])
                P.append(node[1])
                D.append(node[2])
        while u[0] > lo:
            ua = u[0] - self.step
            Pa, Da, _ = self._exact(ua)
            self.exact_solves += 1
            nodes = [(ua, Pa, Da)] + self._interval(ua, Pa, Da, u[0], P[0], D[0])[:-1]
            u[:0] = [n[0] for n in nodes]
            P[:0] = [n[1] for n in nodes]
            D[:0] = [n[2] for n in nodes]
        self.u, self.P, self.D = np.array(u), np.array(P), np.array(D)

    def gain_coefficients(self, Bt: np.ndarray):
        """The nodes u and, per interval, the coefficients (intervals, 4, m, n) of B^T times
        the Hermite cubic in s = (u - u_k) / (u_k+1 - u_k), lowest power first: B^T P_alpha
        in a few products per evaluation (``_FusedCollaborative``), rebuilt when the table
        grew."""
        if getattr(self, "_coef_nodes", None) is not self.u:
            width = np.diff(self.u)[:, None, None]
            P0, P1 = self.P[:-1], self.P[1:]
            D0, D1 = width * self.D[:-1], width * self.D[1:]
            coef = np.stack([P0, D0, -3 * P0 - 2 * D0 + 3 * P1 - D1,
                             2 * P0 + D0 - 2 * P1 + D1], axis=1)
            self._coef = np.einsum("mn,kcnj->kcmj", Bt, coef)
            self._coef_nodes = self.u
        return self.u, self._coef

    def __call__(self, alpha: np.ndarray) -> np.ndarray:
        """P_alpha for every alpha (k,) > 0, shape (k, n, n)."""
        u = np.log(np.asarray(alpha, float))
        lo, hi = float(np.min(u)), float(np.max(u))
        if lo < self.u[0] or hi > self.u[-1]:
            self._extend(lo, hi)
        if self.u.size == 1:
            return np.repeat(self.P, u.size, axis=0)
        k = np.clip(np.searchsorted(self.u, u) - 1, 0, self.u.size - 2)
        width = (self.u[k + 1] - self.u[k])[:, None, None]
        s = ((u - self.u[k]) / width[:, 0, 0])[:, None, None]
        return self._hermite(s, width, self.P[k], self.D[k], self.P[k + 1], self.D[k + 1])


class _DenseMap:
    """A ``LinearMap`` as one BLAS product: the continuous engine needs no batch-exactness,
    and at N = 100 this makes the field ~3x cheaper."""

    def __init__(self, linear_map):
        self.M = np.zeros(linear_map.shape)
        for j, column in linear_map.columns:
            self.M[:, j] = column[:, 0]

    def __call__(self, v, out=None):
        # v: an array or a sequence of rows, as LinearMap takes it
        return np.matmul(self.M, v if isinstance(v, np.ndarray) else np.array(v), out=out)


def blas_kernel(kernel):
    """A copy of ``kernel`` whose linear maps are BLAS products (same field up to rounding)."""
    import copy

    from deltasync_ros.linalg import LinearMap

    fast = copy.copy(kernel)
    for name, value in vars(kernel).items():
        if isinstance(value, LinearMap):
            setattr(fast, name, _DenseMap(value))
    return fast


class _FusedNoncollaborative:
    """The noncollaborative network field in a dozen numpy calls: every agent's linear maps as
    one dense product over all agents (component-major (dim, N)), the neighbour sums as one
    sparse product, the gain terms vectorized. The same field as the kernel's up to rounding
    (``NetworkField(blas=False)`` is the kernel's own)."""

    def __init__(self, kernel, wiring, degree):
        n, n1 = kernel.n, kernel.n1
        W, Wc = _dense(kernel.W), _dense(kernel.Wc)
        rows = kernel.rows
        keep = [rows["zeta"], rows["xi_hat"], rows["Pxi"], rows["g"], rows["xi1_dot"]]
        self.Wx, self.W1, self.Wc = W[:, :n].copy(), W[:, n:].copy(), Wc
        self.C = np.asarray(kernel.model.C, float)
        # the neighbour sums as one gather per padded slot (cheaper than scipy.sparse's
        # per-call overhead at these sizes, and than one 3-operand einsum at N = 1000):
        # sum_s a_i,s y_index(i,s)
        self.index = wiring.index
        self.slot_weights = np.where(wiring.mask, wiring.weights, 0.0)
        self.slots = [(np.ascontiguousarray(self.index[:, k]),
                       np.ascontiguousarray(self.slot_weights[:, k]))
                      for k in range(self.index.shape[1])]
        self.degree = degree
        self.rows = dict(zip(("zeta", "xi_hat", "Pxi", "g", "xi1_dot"), keep, strict=True))
        AB = _dense(kernel.AB)
        m, q = kernel.m, kernel.q
        self.A, self.B, self.E = AB[:, :n], AB[:, n : n + m], AB[:, n + m : n + m + q]
        self.n, self.n1, self.d = n, n1, kernel.d
        # one product each: L = [W_x, W_1, -W_c] [d_i x_i; xi_hat_1i; s_i] and
        # x_i' = [A, -B, E] [x_i; rho_i g_i; w_i], through stacked operands kept between calls
        self.W_all = np.hstack([self.Wx, self.W1, -self.Wc])
        self.ABE = np.hstack([self.A, -self.B, self.E])
        self._V = np.empty((n + n1 + self.C.shape[0], degree.size))
        self._U = np.empty((n + m + q, degree.size))

    def signals(self, Z):
        # np.dot, ndarray.take and ufunc.reduce: the cheapest calls for these small operands
        # (numpy's per-call overhead is most of a right-hand side up to N ~ 100)
        n, n1, V = self.n, self.n1, self._V
        y = np.dot(self.C, Z[:n])
        index, weights = self.slots[0]
        s = V[n + n1 :]  # sum_j a_ij y_j, slot by slot
        np.multiply(y.take(index, axis=1), weights, out=s)
        for index, weights in self.slots[1:]:
            term = y.take(index, axis=1)
            term *= weights
            s += term
        np.multiply(Z[:n], self.degree, out=V[:n])
        V[n : n + n1] = Z[n : n + n1]
        L = np.dot(self.W_all, V)
        r = self.rows
        return L, np.add.reduce(L[r["xi_hat"]] * L[r["Pxi"]], axis=0)

    def rates(self, Z, w, signals, modes=None):
        L, level = signals
        n, n1, U = self.n, self.n1, self._U
        g = L[self.rows["g"]]
        on = (level >= self.d) if modes is None else (modes["rho"] > 0)
        m = g.shape[0]
        U[:n] = Z[:n]
        np.multiply(Z[n + n1], g, out=U[n : n + m])  # rho_i g_i: u_i = -rho_i g_i
        U[n + m :] = w
        out = np.empty_like(Z)
        np.dot(self.ABE, U, out=out[:n])
        out[n : n + n1] = L[self.rows["xi1_dot"]]
        np.multiply(on, np.add.reduce(g * g, axis=0), out=out[n + n1])
        self.values = {"rho": level}  # the switching value (NetworkField._switching)
        return out


class _FusedCollaborative:
    """The collaborative network field of (protocol2.1)-(protocol2.4) in a few dozen numpy
    calls, as ``_FusedNoncollaborative`` is the noncollaborative one: the neighbour terms as
    the Laplacian of [x; x_hat] slot by slot, everything linear in the state as one product,
    and K_i = alpha_i B^T P_alpha_i from ``PAlphaTable.gain_coefficients`` (the table's
    Hermite cubic, B^T applied to its coefficients). The same field as the kernel's with that
    table, up to rounding.

    With X~ = d_i x_i - sum_j a_ij x_j and H~ = d_i x_hat_i - sum_j a_ij x_hat_j: zeta = C X~,
    C zeta~ = C H~, e~ = C H~ - C X~ and x_hat_i + zeta~_i = x_hat_i + H~_i; one product
    [zeta; C zeta~; e~; A x; A x_hat; Q C^T e~] of [x; x_hat; X~; H~] gives the signals and
    the linear part of the rates.
    """

    def __init__(self, kernel, wiring, degree, table):
        model, design = kernel.model, kernel.design
        n, m, p = kernel.n, kernel.m, kernel.p
        A, B, C, E = (np.asarray(M, float) for M in (model.A, model.B, model.C, model.E))
        QCtC = np.asarray(design.QCt, float) @ C
        self.n, self.m, self.p, self.d = n, m, p, kernel.d
        self.B, self.E, self.table = B, E, table
        self.Bt = B.T.copy()
        self.degree = degree
        self.slots = [(np.ascontiguousarray(wiring.index[:, k]),
                       np.ascontiguousarray(np.where(wiring.mask[:, k], wiring.weights[:, k],
                                                     0.0)))
                      for k in range(wiring.index.shape[1])]
        zero = np.zeros
        # columns: x, x_hat, X~, H~
        self.W = np.block([
            [zero((p, 2 * n)), C, zero((p, n))],
            [zero((p, 3 * n)), C],
            [zero((p, 2 * n)), -C, C],
            [A, zero((n, 3 * n))],
            [zero((n, n)), A, zero((n, 2 * n))],
            [zero((n, 2 * n)), -QCtC, QCtC],
        ])
        self.rows = {"x": slice(3 * p, 3 * p + n), "xhat": slice(3 * p + n, 3 * p + 2 * n),
                     "QCte": slice(3 * p + 2 * n, 3 * p + 3 * n)}
        self._gains = None  # (alpha, K, -K^T as (m, n, N)) of the last call
        self._modes = None  # (modes, _branches(modes)) of the last call

    def gains(self, alpha):
        """K_i = alpha_i B^T P_alpha_i, (N, m, n); 0 where alpha_i <= 0. The last result is
        kept: once no alpha_i moves (alpha_i' = 0 on every agent's branch), K is a constant."""
        last = self._gains
        if last is not None and not (alpha != last[0]).any():
            return last[1]
        K = self._gains_of(alpha)
        self._gains = (alpha.copy(), K, np.ascontiguousarray(np.transpose(-K, (1, 2, 0))))
        return K

    def _gains_of(self, alpha):
        if not np.all(alpha > 0):
            K = np.zeros((alpha.size, self.m, self.n))
            positive = alpha > 0
            if np.any(positive):
                K[positive] = self._gains_of(alpha[positive])
            return K
        table = self.table
        u = np.log(alpha)
        lo, hi = float(u.min()), float(u.max())
        if lo < table.u[0] or hi > table.u[-1]:
            table._extend(lo, hi)
        if table.u.size == 1:
            return alpha[:, None, None] * (self.Bt @ table.P[0])
        nodes, coef = table.gain_coefficients(self.Bt)
        k = np.clip(np.searchsorted(nodes, u) - 1, 0, nodes.size - 2)
        s = ((u - nodes[k]) / (nodes[k + 1] - nodes[k]))[:, None, None]
        c = coef[k]  # (N, 4, m, n): the cubic in s on each agent's interval
        return alpha[:, None, None] * (((c[:, 3] * s + c[:, 2]) * s + c[:, 1]) * s + c[:, 0])

    def signals(self, Z):
        n = self.n
        V = np.empty((4 * n, Z.shape[1]))
        Y = Z[: 2 * n]  # [x; x_hat]
        V[: 2 * n] = Y
        lap = V[2 * n :]  # [X~; H~]
        np.multiply(Y, self.degree, out=lap)
        for index, weights in self.slots:
            term = Y.take(index, axis=1)
            term *= weights
            lap -= term
        G = self.W @ V
        return G[: 3 * self.p], G, V[3 * n :]

    def rates(self, Z, w, signals, modes=None):
        n, p, rows = self.n, self.p, self.rows
        L, G, H = signals
        c_zeta_tilde, e_tilde = L[p : 2 * p], L[2 * p :]
        self.gains(Z[2 * n + 1])
        # (protocol2.4): u_i = -K_i (x_hat_i + zeta~_i), K_i^T as (m, n, N)
        u = np.add.reduce(self._gains[2] * (Z[n : 2 * n] + H), axis=1)
        Bu = self.B * u if self.m == 1 else np.dot(self.B, u)
        out = np.empty_like(Z)
        np.add(G[rows["x"]], Bu, out=out[:n])
        out[:n] += self.E * w if self.E.shape[1] == 1 else np.dot(self.E, w)
        xhat_dot = out[n : 2 * n]
        np.add(G[rows["xhat"]], Bu, out=xhat_dot)
        xhat_dot -= Z[2 * n] * G[rows["QCte"]]  # (protocol2.1)
        ee = np.add.reduce(e_tilde * e_tilde, axis=0)
        cc = np.add.reduce(c_zeta_tilde * c_zeta_tilde, axis=0)
        self.values = {"rho": ee, "alpha": cc}  # the switching values (NetworkField._switching)
        if modes is None:  # (protocol2.2), (protocol2.3) as the state implies
            out[2 * n] = np.where(ee >= self.d, ee, 0.0)
            out[2 * n + 1] = np.where(cc >= 1.0, 1.0, np.where(cc >= self.d, cc, 0.0))
        else:
            rho_on, alpha_rate, alpha_one = self._branches(modes)
            np.multiply(rho_on, ee, out=out[2 * n])
            np.multiply(alpha_rate, cc, out=out[2 * n + 1])
            out[2 * n + 1] += alpha_one
        return out

    def _branches(self, modes):
        """Per agent, as floats: rho_i' on; alpha_i' = ||C zeta~_i||^2; alpha_i' = 1. Kept for
        the modes dict last seen (the integrator replaces its modes, never writes into them
        once they are in use)."""
        if self._modes is None or self._modes[0] is not modes:
            a = modes["alpha"]
            self._modes = (modes, ((modes["rho"] > 0).astype(float), (a == 1).astype(float),
                                   (a == 2).astype(float)))
        return self._modes[1]


def _dense(linear_map) -> np.ndarray:
    M = np.zeros(linear_map.shape)
    for j, column in linear_map.columns:
        M[:, j] = column[:, 0]
    return M


class NetworkField:
    """The coupled network's right-hand side, with every agent's switching mode frozen.

    ``modes`` holds, per switching law, each agent's active branch: the number of the law's
    thresholds at or below its switching value (noncollaborative: rho_i' is on while
    xi_hat_i^T P xi_hat_i >= d; collaborative: rho_i' is on while ||e~_i||^2 >= d, and
    alpha_i' is 0, ||C zeta~_i||^2 or 1 below min(d, 1), below 1, and from 1 on). With the
    modes that the state itself implies, ``rates`` is exactly the kernel's field.
    """

    def __init__(self, kernel, wiring, disturbance, shape: tuple, p_alpha: str = "table",
                 state0=None, blas: bool = False):
        self.exact_kernel = kernel
        if blas:
            kernel = blas_kernel(kernel)
        self.kernel, self.wiring, self.disturbance = kernel, wiring, disturbance
        self.blas = blas
        rows = [i for i, row in enumerate(wiring.rows) for _ in row]
        cols = [j - 1 for row in wiring.rows for j, _ in row]
        data = [a for row in wiring.rows for _, a in row]
        self.adjacency = sparse.csr_matrix((data, (rows, cols)), shape=(shape[1], shape[1]))
        self.degree = np.asarray(wiring.degree, float)
        self.fused = None
        if blas and kernel.kind == "noncollaborative":
            self.fused = _FusedNoncollaborative(self.exact_kernel, wiring, self.degree)
        self._agents = np.arange(1, shape[1] + 1, dtype=np.int64)
        from deltasync_ros.disturbances import ChirpDisturbance, SawtoothDisturbance

        ids = self._agents.astype(np.float64)
        self._chirp = 0.1 * ids if type(disturbance) is ChirpDisturbance else None
        self._chirp_last = (None, None)  # _w: (t, w(t)) of the last call
        self._sawtooth = ids if type(disturbance) is SawtoothDisturbance else None
        self._branch = None  # split jumps: round(i t) of the sawtooth between two of its jumps
        self._schedule = (math.inf, -math.inf, None)  # next_jump's window of jump times
        self._E = np.asarray(kernel.model.E, float)
        self._x_rows = kernel.layout["x"]
        self._w_shape = (getattr(disturbance, "q", 1), shape[1])
        self.shape = shape
        self.n_agents = shape[1]
        self.collaborative = kernel.kind == "collaborative"
        d = kernel.d
        self.thresholds = (
            {"rho": (d,), "alpha": (min(d, 1.0), 1.0)} if self.collaborative else {"rho": (d,)}
        )
        self.table = None
        if self.collaborative and p_alpha == "table":
            self.table = PAlphaTable(kernel.solver, kernel.design.alpha0)
            if blas:
                self.fused = _FusedCollaborative(self.exact_kernel, wiring, self.degree,
                                                 self.table)
        self._last = state0  # p_alpha "exact": the last state, whose P_alpha warm-starts
        self._last_values = None  # last_switching's, once computed
        self.evaluations = 0

    def state(self, Z: np.ndarray) -> AgentState:
        if not self.collaborative:
            return AgentState(Z)
        if self.table is None:  # Newton-Kleinman to 1e-13 at alpha(t), from the last P_alpha
            self._last = self.kernel.with_gain_at(AgentState(Z, self._last.extra),
                                                  Z[self.kernel.alpha_row])
            return self._last
        alpha = Z[self.kernel.alpha_row]
        positive = alpha > 0
        K = np.zeros((self.n_agents, self.kernel.m, self.kernel.n))
        if np.any(positive):
            P = self.table(alpha[positive])
            K[positive] = alpha[positive][:, None, None] * np.einsum("mn,knj->kmj",
                                                                     self.kernel.Bt, P)
        return AgentState(Z, {"K": np.ascontiguousarray(np.transpose(K, (1, 2, 0)))})

    def _sums(self, outputs: dict) -> dict:
        if not self.blas:
            return self.wiring.sums(outputs)
        return {name: self.adjacency @ v for name, v in outputs.items()}

    def _field(self, Z):
        if self.fused is not None:
            return None, self.fused, self.fused.signals(Z)
        state = self.state(Z)
        sums = self._sums(self.kernel.outputs(state))
        field = self.kernel._field(state, self.degree, sums)
        return state, field, field.signals(Z)

    def _switching(self, signals) -> dict:
        """The value each switching law compares with its thresholds, per agent (k,)."""
        if not self.collaborative:
            return {"rho": signals[1]}
        L, p = signals[0], self.kernel.p
        e_tilde, c_zeta_tilde = L[2 * p :], L[p : 2 * p]
        return {"rho": colsum(e_tilde * e_tilde), "alpha": colsum(c_zeta_tilde * c_zeta_tilde)}

    def switching_batch(self, Z: np.ndarray, agents, gains: bool = False) -> dict:
        """``switching_of`` at several states at once: Z is (dim, N, M), the result per law
        (len(agents), M). Each (agent, state) pair is one column of one kernel call. With
        ``gains`` (noncollaborative), also "g": B~^T P xi_hat_i, (m, len(agents), M)."""
        idx = np.asarray(agents, dtype=np.int64)
        dim, _, M = Z.shape
        wiring, kernel = self.wiring, self.kernel
        index = wiring.index[idx]  # (k, s)
        k, slots = index.shape
        own = Z[:, idx, :].reshape(dim, k * M)
        # sources[:, a, m, s] = Z[:, index[a, s], m]
        sources = np.transpose(Z[:, index, :], (0, 1, 3, 2)).reshape(dim, k * M * slots)
        extra = {}
        if self.collaborative:  # the switching values do not involve the gain
            extra = {"K": np.zeros((kernel.m, kernel.n, k * M))}
        outputs = kernel.outputs(AgentState(sources))
        weights = np.repeat(wiring.weights[idx], M, axis=0)
        mask = np.repeat(wiring.mask[idx], M, axis=0)
        sums = {name: weighted_sum(weights, v.reshape((k * M, slots, -1)), mask)
                for name, v in outputs.items()}
        degree = np.repeat(self.degree[idx], M)
        field = kernel._field(AgentState(own, extra), degree, sums)
        signals = field.signals(own)
        values = {law: v.reshape(k, M) for law, v in self._switching(signals).items()}
        if gains:
            g = signals[0][kernel.rows["g"]]
            values["g"] = g.reshape(g.shape[0], k, M)
        return values

    def switching_pairs(self, Zc: np.ndarray, cols: np.ndarray, agents) -> dict:
        """The switching value of agents[r] at state r, for every r at once: Zc (dim, len(cols),
        R) holds the states' components of the agents ``cols`` (sorted, which must include
        each agent and its in-neighbours); the result per law (R,)."""
        idx = np.asarray(agents, dtype=np.int64)
        wiring, kernel = self.wiring, self.kernel
        dim, R = Zc.shape[0], idx.size
        index = wiring.index[idx]  # (R, s)
        slots = index.shape[1]
        at = np.arange(R)
        own = Zc[:, np.searchsorted(cols, idx), at]  # (dim, R)
        where = np.clip(np.searchsorted(cols, index), 0, cols.size - 1)  # padding: masked
        sources = Zc[:, where, at[:, None]].reshape(dim, R * slots)
        extra = {}
        if self.collaborative:  # the switching values do not involve the gain
            extra = {"K": np.zeros((kernel.m, kernel.n, R))}
        outputs = kernel.outputs(AgentState(sources))
        sums = {name: weighted_sum(wiring.weights[idx], v.reshape((R, slots, -1)),
                                   wiring.mask[idx])
                for name, v in outputs.items()}
        field = kernel._field(AgentState(own, extra), self.degree[idx], sums)
        return self._switching(field.signals(own))

    def switching(self, Z: np.ndarray) -> dict:
        return self._switching(self._field(Z)[2])

    def switching_of(self, Z: np.ndarray, agents) -> dict:
        """``switching(Z)`` for some agents only, from their own and their in-neighbours'
        states (the cost of locating a switch does not grow with N)."""
        idx = np.asarray(agents, dtype=np.int64)
        wiring, kernel = self.wiring, self.kernel
        index = wiring.index[idx]
        extra = {}
        if self.collaborative:  # the switching values do not involve the gain
            extra = {"K": np.zeros((kernel.m, kernel.n, idx.size))}
        sources = kernel.outputs(AgentState(Z[:, index.ravel()]))
        sums = {name: weighted_sum(wiring.weights[idx], v.reshape(index.shape + (-1,)),
                                   wiring.mask[idx])
                for name, v in sources.items()}
        field = kernel._field(AgentState(Z[:, idx], extra), self.degree[idx], sums)
        return self._switching(field.signals(Z[:, idx]))

    def natural_modes(self, Z: np.ndarray) -> dict:
        return self.modes_of(self.switching(Z))

    def modes_of(self, values: dict) -> dict:
        modes = {}
        for law, thresholds in self.thresholds.items():
            value = values[law]
            mode = (value >= thresholds[0]).astype(np.int64)
            for threshold in thresholds[1:]:
                mode += value >= threshold
            modes[law] = mode
        return modes

    def rates(self, t: float, Z: np.ndarray, modes: dict | None) -> np.ndarray:
        """dZ/dt with the given modes (None: the modes the state implies, the kernel's field)."""
        self.evaluations += 1
        _, field, signals = self._field(Z)
        self.last_signals = signals
        w = self._w(t)
        if self.fused is not None:
            rates = field.rates(Z, w, signals, modes)
            self._last_values = field.values
            return rates
        self._last_values = None
        rates = field.rates(Z, w, signals)
        kernel = self.kernel
        if modes is None:
            return rates
        if not self.collaborative:
            g = signals[0][kernel.rows["g"]]
            rates[kernel.rho_row] = np.where(modes["rho"] > 0, colsum(g * g), 0.0)
            return rates
        values = self._switching(signals)
        rates[kernel.rho_row] = np.where(modes["rho"] > 0, values["rho"], 0.0)
        a = modes["alpha"]
        rates[kernel.alpha_row] = np.where(a == 2, 1.0, np.where(a == 1, values["alpha"], 0.0))
        return rates

    def last_switching(self) -> dict:
        """``_switching`` of the last ``rates`` call's signals (the fused fields computed it)."""
        if self._last_values is None:
            self._last_values = self._switching(self.last_signals)
        return self._last_values

    def _components(self, values: np.ndarray) -> np.ndarray:
        """The same value on each of the q components, (q, N)."""
        if self._w_shape[0] == 1:
            return values[None]
        return np.broadcast_to(values, self._w_shape)

    def _w(self, t: float) -> np.ndarray:
        """w_i(t) of every agent, (q, N): sample_all's values without its per-call bookkeeping
        (a non-finite sample still raises, from sample_all). The paper's chirp and sawtooth
        are evaluated directly, with the same floating-point operations as their
        ``_evaluate`` (so the same values, bit for bit)."""
        t = float(t)
        if self._chirp is not None:  # (w_i): sin(0.1 i t + 0.01 t^2)
            # the last time's values are kept: a corrected step's J products all evaluate
            # the field at one time (callers do not write into the array)
            if self._chirp_last[0] != t:
                values = self._components(np.sin(self._chirp * t + 0.01 * (t * t)))
                values.setflags(write=False)  # shared between calls: a write would fail loudly
                self._chirp_last = (t, values)
            return self._chirp_last[1]
        if self._sawtooth is not None:  # (w_i2): i t - round(i t)
            it = self._sawtooth * t
            return self._components(it - (np.round(it) if self._branch is None
                                          else self._branch))
        with np.errstate(all="ignore"):
            values = self.disturbance._evaluate(self._agents, np.array([float(t)]))[0]
        if not np.isfinite(values).all():
            self.disturbance.sample_all(t)
        return np.asarray(values, float).T

    def next_jump(self, t: float) -> float:
        """The first time after t at which w jumps, or inf (w continuous). The sawtooth (w_i2)
        jumps where i t = k + 1/2; jumps of several agents within 1e-12 s count as one. The
        times (k + 1/2) / i of all agents come sorted from a schedule that covers a window
        ahead of t (one search per call: a jump-split run asks at every jump)."""
        if self._sawtooth is None:
            return math.inf
        lo, hi, times = self._schedule
        if not lo <= t <= hi:
            lo, hi, times = self._schedule = self._jump_schedule(t)
        first = float(times[np.searchsorted(times, t, side="right")])
        return float(times[np.searchsorted(times, first + 1e-12 * max(1.0, first),
                                           side="right") - 1])

    def _jump_schedule(self, t: float):
        """(lo, hi, times): every (k + 1/2) / i from t to beyond end, sorted, for queries at
        lo <= t' <= hi: the first jump after t' (within 1 / N) and those within
        1e-12 max(1, first) s of it (``next_jump``'s merge) are in the list, at any t, twice
        over: reach covers both, and each agent's times run one jump past end. The window
        [t, hi] is never empty (span > 2 reach). A rebuild sorts
        the ~2e5 jump times of the window (a few ms); at N = 1000 the window is ~0.4 s of sim
        time, so a rebuild every ~0.4 s. (next_jump itself needs 1e-12 t < 1 / N, i.e.
        t < 1e12 / N s: beyond, its merge would join two jumps of one agent.)"""
        i = self._sawtooth
        rate = float(np.sum(i))  # jumps per second
        first = 1.0 / float(np.max(i))  # agent N jumps within 1 / N of any t'
        span = max(4.0 * first, 2e5 / rate, 8e-12 * max(1.0, abs(t)))
        end = t + span
        reach = first + 2e-12 * max(1.0, end)  # the first jump after t' <= hi, and its merge
        k = [np.arange(math.floor(a * t - 0.5), math.ceil(a * end - 0.5) + 1, dtype=float)
             for a in i]
        times = np.sort(np.concatenate([(kk + 0.5) / a for kk, a in zip(k, i, strict=True)]))
        return t, end - reach, times[times > t - 1e-9]

    def hold_branch(self, t0: float, t1: float | None) -> None:
        """Between two jumps w is smooth: from now on evaluate it on its branch over (t0, t1),
        so that a step ending at a jump sees its left limit and the next one its right limit
        (None: w as defined, at every t)."""
        if self._sawtooth is not None:
            self._branch = (None if t1 is None or not math.isfinite(t1)
                            else np.round(self._sawtooth * (0.5 * (t0 + t1))))

    def across_jump(self, t0: float, t1: float, f: np.ndarray) -> np.ndarray:
        """``hold_branch(t0, t1)`` after a step that ended at the jump t0 on the branch before
        it, and the rates there on the new branch from those on the old one, f (raveled): w
        enters the field only as E w_i in x_i' (agent-g-noise), so they differ by E times
        the jump of w (up to rounding, the rates at t0 on the new branch)."""
        before = self._branch
        self.hold_branch(t0, t1)
        if before is None or self._branch is None:  # not on a held branch: evaluate w
            raise ValueError("across_jump: w is not held on a branch")
        out = f.reshape(self.shape).copy()
        out[self._x_rows] += self._E @ self._components(before - self._branch)
        return out.ravel()

    def sparsity(self) -> sparse.csc_matrix:
        """Jacobian pattern of the raveled component-major state (index c N + i): agent i's
        rows depend on all of its own state and on the exchanged states of its in-neighbours."""
        dim, N = self.shape
        exchanged = range(self.kernel.n) if not self.collaborative else range(2 * self.kernel.n)
        rows, cols = [], []
        for i, row in enumerate(self.wiring.rows):
            own = [c * N + i for c in range(dim)]
            inputs = own + [c * N + (j - 1) for j, _ in row for c in exchanged]
            for r in own:
                rows.extend([r] * len(inputs))
                cols.extend(inputs)
        data = np.ones(len(rows))
        return sparse.csc_matrix((data, (rows, cols)), shape=(dim * N, dim * N))


class SparseJacobian:
    """Grouped finite differences of the field on the graph-structured pattern.

    Columns that share no row are perturbed together (Curtis-Powell-Reid): the own-state
    components that no neighbour reads (xi_hat_1, rho, alpha) of all agents at once, and each
    exchanged component of a colour class of agents, no two of which feed a common agent.
    That is dim_private + dim_exchanged * colours right-hand sides per Jacobian (20 for the
    N = 1000 directed circulant with offsets 1, 2: 4 colours).
    """

    def __init__(self, field):
        self.field = field
        dim, N = field.shape
        exchanged = list(range(field.kernel.n if not field.collaborative else 2 * field.kernel.n))
        private = [c for c in range(dim) if c not in exchanged]
        readers = [{j} for j in range(N)]  # readers[j]: agents whose rows read agent j's output
        for i, row in enumerate(field.wiring.rows):
            for j, _ in row:
                readers[j - 1].add(i)
        colour = np.full(N, -1)
        for j in range(N):  # greedy: j and j' conflict when some agent reads both
            taken = {colour[m] for i in readers[j] for m in self._inputs(field, i)
                     if colour[m] >= 0}
            colour[j] = next(c for c in range(N + 1) if c not in taken)
        self.groups = [[c * N + j for j in range(N)] for c in private]
        for c in exchanged:
            for value in range(int(colour.max()) + 1):
                self.groups.append([c * N + j for j in np.flatnonzero(colour == value)])
        self.pattern = field.sparsity().tocsc()
        self.evaluations = 0

    @staticmethod
    def _inputs(field, i):
        return [i] + [j - 1 for j, _ in field.wiring.rows[i]]

    def __call__(self, fun, t, y, f0=None):
        f0 = fun(t, y) if f0 is None else f0
        pattern = self.pattern
        data = np.zeros(pattern.nnz)
        for group in self.groups:
            group = np.asarray(group)
            h = 1.4901161193847656e-08 * np.maximum(1.0, np.abs(y[group]))
            bumped = y.copy()
            bumped[group] += h
            h = bumped[group] - y[group]  # the step actually taken
            df = fun(t, bumped) - f0
            self.evaluations += 1
            for col, step in zip(group, h, strict=True):
                lo, hi = pattern.indptr[col], pattern.indptr[col + 1]
                data[lo:hi] = df[pattern.indices[lo:hi]] / step
        return sparse.csc_matrix((data, pattern.indices, pattern.indptr), shape=pattern.shape)


def _spectral_radius(fun, t, y, f0, iterations: int = 12) -> float:
    """|lambda|max of the Jacobian at y, by power iteration on finite-difference products."""
    rng = np.random.default_rng(0)
    v = rng.standard_normal(y.size)
    v /= np.linalg.norm(v)
    scale = 1e-7 * max(1.0, float(np.linalg.norm(y)))
    radius = 0.0
    for _ in range(iterations):
        Jv = (fun(t, y + scale * v) - f0) / scale
        radius = float(np.linalg.norm(Jv))
        if not radius > 0 or not math.isfinite(radius):
            return 0.0
        v = Jv / radius
    return radius


def _restrict(dense, rows):
    """A step's dense output restricted to the components ``rows``, and its degree in x."""
    if isinstance(dense, Dop853DenseOutput):
        part = Dop853DenseOutput(dense.t_old, dense.t, dense.y_old[rows], dense.F[:, rows])
        return part, dense.F.shape[0]
    if isinstance(dense, RkDenseOutput):
        part = RkDenseOutput(dense.t_old, dense.t, dense.y_old[rows], dense.Q[rows])
        return part, dense.Q.shape[1]
    if isinstance(dense, RadauDenseOutput):
        part = RadauDenseOutput(dense.t_old, dense.t, dense.y_old[rows], dense.Q[rows])
        return part, dense.Q.shape[1]
    raise TypeError(f"no restriction for a {type(dense).__name__}")


_CHEBYSHEV = {}
GRID_PER_NODE = 4  # the crossing bracket's grid: this many intervals per interpolation node


def _chebyshev(degree: int):
    """Chebyshev-Lobatto nodes on [0, 1] (both ends included) for a polynomial of ``degree``,
    the inverse of their Chebyshev-Vandermonde matrix, a bracketing grid and its matrix."""
    if degree not in _CHEBYSHEV:
        nodes = 0.5 - 0.5 * np.cos(np.pi * np.arange(degree + 1) / degree)
        nodes[0], nodes[-1] = 0.0, 1.0
        inverse = np.linalg.inv(chebyshev.chebvander(2 * nodes - 1, degree))
        grid = np.linspace(0.0, 1.0, GRID_PER_NODE * degree + 1)
        _CHEBYSHEV[degree] = (nodes, inverse, grid, chebyshev.chebvander(2 * grid - 1, degree))
    return _CHEBYSHEV[degree]


def _clenshaw(coef: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Chebyshev series at 2 x - 1, column by column: coef (M, k), x (k,) (Clenshaw's
    recurrence, elementwise, so each column's value is that of the scalar recurrence)."""
    s2 = 2.0 * (2.0 * x - 1.0)
    b1 = np.zeros_like(x)
    b2 = np.zeros_like(x)
    for ck in coef[:0:-1]:
        b1, b2 = ck + s2 * b1 - b2, b1
    return coef[0] + 0.5 * s2 * b1 - b2


_DERIVATIVE = {}


def _derivative(size: int) -> np.ndarray:
    """The (size - 1, size) matrix taking a Chebyshev series in 2 x - 1 to that of its
    derivative in x."""
    if size not in _DERIVATIVE:
        _DERIVATIVE[size] = 2.0 * chebyshev.chebder(np.eye(size), axis=0)
    return _DERIVATIVE[size]


def _vander(x: np.ndarray, degree: int) -> np.ndarray:
    """T_j(2 x - 1), j = 0..degree, for x in [0, 1] of any shape (degree last), as
    cos(j arccos(2 x - 1)): one vectorized call where chebyshev.chebvander loops over the
    degree (the same values to a few ulps; near x = 0 and 1 to ~degree^2 ulps)."""
    theta = np.arccos(np.clip(2.0 * np.asarray(x, float) - 1.0, -1.0, 1.0))
    return np.cos(theta[..., None] * np.arange(degree + 1))


def _illinois(coef, a, b, fa, fb, xtol, iterations: int = 100):
    """Roots of the Chebyshev series ``coef`` (M, k) in x on [0, 1] (argument 2 x - 1), column
    by column, from brackets [a, b] with fa < 0 <= fb: Illinois iterations (regula falsi that
    halves the stale end's value) until the bracket is below ``xtol``. Returns the end of each
    bracket where the series is >= 0. All columns at once (a step of a large network has
    hundreds of crossings); each column's arithmetic is the scalar iteration's, elementwise."""
    coef = np.asarray(coef, float)
    lo, hi = np.array(a, float, ndmin=1), np.array(b, float, ndmin=1)
    f_lo, f_hi = np.array(fa, float, ndmin=1), np.array(fb, float, ndmin=1)
    moved = np.zeros(lo.shape, dtype=np.int8)
    for _ in range(iterations):
        active = np.flatnonzero(hi - lo > xtol)
        if active.size == 0:
            break
        l, u, fl, fu, m = lo[active], hi[active], f_lo[active], f_hi[active], moved[active]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (l * fu - u * fl) / (fu - fl)
        x = np.where((fu != fl) & (l < x) & (x < u), x, 0.5 * (l + u))
        fx = _clenshaw(coef[:, active], x)
        right = fx >= 0  # the root is at or left of x
        lo[active] = np.where(right, l, x)
        hi[active] = np.where(right, x, u)
        f_lo[active] = np.where(right, np.where(m == 1, fl * 0.5, fl), fx)
        f_hi[active] = np.where(right, fx, np.where(m == -1, fu * 0.5, fu))
        moved[active] = np.where(right, 1, -1)
    return hi


def _roots(coef, a, b, fa, fb, xtol, iterations: int = 8):
    """``_illinois``'s roots by safeguarded Newton iterations, for the many crossings of a
    corrected step: from the secant point of each bracket, x -= f / f' (f' from the
    derivative's series) while the iterate stays in its bracket; then a bracket of width
    ``xtol`` around each converged iterate is checked to hold the sign change, and its end
    where the series is >= 0 is the root. Columns where that fails go to ``_illinois``. The
    polynomials are smooth on the grid's brackets, so two or three iterations converge.
    The series and its derivative are evaluated from one T_j(2 x - 1) = cos(j arccos(2 x - 1))
    matrix per iteration (``_vander``: ~5 numpy calls where Clenshaw's recurrence takes ~3 per
    degree; the roots agree with Clenshaw's to ~1e-16 of the step)."""
    coef = np.asarray(coef, float)
    a, b = np.array(a, float, ndmin=1), np.array(b, float, ndmin=1)
    fa, fb = np.array(fa, float, ndmin=1), np.array(fb, float, ndmin=1)
    degree = coef.shape[0] - 1
    der = _derivative(coef.shape[0]) @ coef  # d/dx of the series in 2 x - 1
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.where(fb != fa, (a * fb - b * fa) / (fb - fa), 0.5 * (a + b))
        x = np.where((a < x) & (x < b), x, 0.5 * (a + b))
        good = np.ones(x.shape, dtype=bool)
        for _ in range(iterations):
            T = _vander(x, degree).T  # (M, k)
            step = (coef * T).sum(axis=0) / (der * T[:-1]).sum(axis=0)
            x = x - np.where(np.isfinite(step), step, 0.0)
            good &= np.isfinite(step) & (a <= x) & (x <= b)
            if not np.any(good & (np.abs(step) > 0.25 * xtol)):
                break
    lo, hi = np.maximum(a, x - 0.5 * xtol), np.minimum(b, x + 0.5 * xtol)
    ends = (np.concatenate([coef, coef], axis=1)
            * _vander(np.concatenate([lo, hi]), degree).T).sum(axis=0)
    f_lo, f_hi = ends[: lo.size], ends[lo.size :]
    ok = good & (f_hi >= 0) & ((f_lo < 0) | (lo == a))
    out = hi.copy()
    bad = np.flatnonzero(~ok)
    if bad.size:
        out[bad] = _illinois(coef[:, bad], a[bad], b[bad], fa[bad], fb[bad], xtol)
    return out


_NOTHING = object()  # _corrected: no crossing inside the step after all


class _Lazy:
    """A step's dense output, built only if a sample falls inside the step."""

    def __init__(self, solver):
        self.solver, self.dense = solver, None

    def __call__(self, t):
        if self.dense is None:
            self.dense = self.solver.dense_output()
        return self.dense(t)


_GAUSS = {}
_ANTIDERIVATIVE = {}


def _antiderivative(size: int) -> np.ndarray:
    """The (size + 1, size) matrix taking a Chebyshev series in 2 x - 1 to that of its integral
    over [0, x] in x."""
    if size not in _ANTIDERIVATIVE:
        _ANTIDERIVATIVE[size] = 0.5 * chebyshev.chebint(np.eye(size), lbnd=-1, axis=0)
    return _ANTIDERIVATIVE[size]



def _gauss_legendre(count: int):
    """Gauss-Legendre nodes and weights on [0, 1]."""
    if count not in _GAUSS:
        x, w = np.polynomial.legendre.leggauss(count)
        _GAUSS[count] = (0.5 * (x + 1.0), 0.5 * w)
    return _GAUSS[count]


class _Switchers:
    """The agents that switch inside a corrected step, and the integrals of their correction.

    Per agent c: the Chebyshev series (in 2 x - 1) of g_c(x) = B~^T P xi_hat_c (``coef_g``,
    (k, M, m)) and of int_0^x |g_c|^2 (``antider``, (M + 1, k)), its crossings in time order
    (``roots``, (k, R), inf after its last), the side of its threshold at x = 0
    (``side0``) and its frozen mode (``frozen``). ``moments`` integrates any of them to any
    x, all at once, by Gauss-Legendre quadrature on the pieces between the crossings.
    """

    def __init__(self, coef_g, antider, roots, side0, frozen, nodes: int):
        self.coef_g, self.antider, self.roots = coef_g, antider, roots
        self.side0, self.frozen = side0, frozen
        self.gl_x, self.gl_w = _gauss_legendre(nodes)
        # on each piece [0, r1], [r1, r2], ..., [r_R, x]: sigma_c - sigma_c^frozen
        on = side0[:, None] != (np.arange(roots.shape[1] + 1) % 2 == 1)[None, :]
        self.jump = on.astype(float) - frozen.astype(float)[:, None]

    def moments(self, c, upto, count: int):
        """For agents c (P,) up to x = upto (P,): (int_0^upto (sigma - sigma_frozen) g^2 dx,
        [int_0^upto (upto - x)^k / k! P0(x) g(x) dx for k < count]), shapes (P,), (P, count,
        m), with P0(x) = int_0^x (sigma - sigma_frozen) g^2."""
        c = np.asarray(c, dtype=np.int64)
        upto = np.asarray(upto, float)
        clipped = np.minimum(self.roots[c], upto[:, None])  # no crossing: a piece of width 0
        edges = np.concatenate([np.zeros((c.size, 1)), clipped, upto[:, None]], axis=1)
        a, b = edges[:, :-1], edges[:, 1:]  # (P, R + 1)
        width, jump = b - a, self.jump[c]
        xs = a[..., None] + width[..., None] * self.gl_x  # (P, R + 1, n)
        top = self.antider.shape[0] - 1
        V = chebyshev.chebvander(2 * np.concatenate([xs, a[..., None], b[..., None]], axis=2)
                                 - 1, top)  # (P, R + 1, n + 2, top + 1)
        G = np.einsum("pqnt,tp->pqn", V, self.antider[:, c])
        inc = jump * (G[..., -1] - G[..., -2])  # each piece's share of P0
        before = np.zeros_like(inc)  # P0 at each piece's start (the loop's sums, in order)
        np.cumsum(inc[:, :-1], axis=1, out=before[:, 1:])
        P0 = before[..., None] + jump[..., None] * (G[..., :-2] - G[..., -2:-1])
        gx = np.einsum("pqnt,ptm->pqnm", V[..., :-2, :top], self.coef_g[c])
        weights = width[..., None] * self.gl_w * P0  # (P, R + 1, n)
        lever = upto[:, None, None] - xs
        I = np.empty((c.size, count, gx.shape[-1]))
        factorial = 1.0
        for k in range(count):
            I[:, k] = np.einsum("pqn,pqnm->pm", weights * lever ** k / factorial, gx)
            factorial *= k + 1
        return before[:, -1] + inc[:, -1], I


class _Corrected:
    """A corrected step's dense output: the frozen step's plus, at each time, every switching
    agent's own correction up to that time (delta0 and delta1 of ``_Integrator._corrected``,
    by the same quadratures to that time), and the J terms (third order in the time since
    the first crossing) scaled by the cube of the fraction of the step since then. The
    step's end, where the next step starts, is corrected in full."""

    def __init__(self, dense, t_old, t_first, t_end, y_end, local, coupled):
        self.dense, self.t_old, self.t_first, self.t_end = dense, t_old, t_first, t_end
        self.y_end, self.local, self.coupled = y_end, local, coupled

    def __call__(self, t):
        if t >= self.t_end:
            return self.y_end
        x = (t - self.t_old) / (self.t_end - self.t_old)
        share = (t - self.t_first) / (self.t_end - self.t_first)
        if share <= 0.0:
            return self.dense(t)
        return self.dense(t) + self.local(x) + share ** 3 * self.coupled


def _continue_explicit(solver, f, t_bound, h_abs, max_step) -> None:
    """Make a scipy explicit Runge-Kutta solver (RK45, DOP853) that stands at (t, y) the one
    its constructor would give for (t, y, t_bound, first_step=h_abs, max_step) with the rates
    f at (t, y), without the constructor's right-hand side. Its ``_step_impl`` reads, of what
    the constructor sets, only t, y, f, h_abs, max_step, rtol, atol, direction and K (whose
    rows it rewrites, K[0] = f); ``step`` reads t_bound and status. Checked against scipy
    1.17.1 (the pin in requirements.lock) by
    test_continue_explicit_is_a_fresh_solver_bit_for_bit, which fails when the constructor
    sets other state."""
    solver.f = f
    solver.t_bound = t_bound
    solver.status = "running"
    solver.h_abs = h_abs
    solver.max_step = max_step


class _Integrator:
    """Steps the frozen-mode field with a scipy one-step method, locating every mode switch."""

    def __init__(self, field, method, t0, y0, horizon, rtol, atol, locate=True,
                 locator="polynomial", correct=False, switch_rtol=SWITCH_RTOL, split=True):
        self.field, self.horizon, self.rtol, self.atol = field, horizon, rtol, atol
        self.split = split  # stop at the known jumps of w (``NetworkField.next_jump``)
        self.jumps = 0  # restarts at a jump of w
        self.across = 0  # of those, crossed without a new solver (``_across_jump``)
        self._h_free = None  # the last step size that no jump cut short
        self.locate, self.locator = locate, locator
        self.correct = correct and locate and not field.collaborative
        self.h_cap = np.inf  # corrected: the step cap after a correction that was not trusted
        self.h_stable = np.inf  # corrected: STABLE_CAP x the stability interval / r
        self.radius = None  # corrected: the last estimate of the spectral radius r
        self._since_radius = 0
        self.lu_reused = 0  # Radau restarts that kept the last step's factorizations
        self.switch_rtol = switch_rtol
        self.corrected = 0  # switches accounted for inside a step (no cut)
        self.cut_steps = 0  # steps ended early at a located switch
        self.fallbacks = 0  # corrected: steps whose correction was too uncertain (then cut)
        self.worst_remainder = 0.0  # corrected: the largest accepted remainder estimate
        self.uncorrectable = 0  # corrected: fallbacks for crossings that could not be placed
        self.shifts = 0  # corrected: crossings moved for the switches they read
        self.modes = field.natural_modes(y0.reshape(field.shape)) if locate else None
        self.method = "DOP853" if method == "auto" else method
        self.auto = method == "auto"
        self.cuts = []  # the last SWITCH_WINDOW steps: did each end at a switch?
        self.method_steps = {}
        self.switches = 0
        self.steps = 0
        self.rejected_switch_checks = 0
        self.switched_at = None
        self.trial = None  # method auto, collaborative: the Radau trial under way (a dict)
        # [t_switch, t_back, explicit, Radau right-hand sides per simulated second] of the
        # Radau trials that lost to the explicit method
        self.trials_lost = []
        self._window = (t0, field.evaluations)  # (t, right-hand sides) at the last stiff check
        self._retry_radius = 0.0  # a new Radau trial only from this spectral radius on
        self._jacobian = None
        self._last_jac = None
        self._reuse = False
        self.jacobians = 0
        self._since_check = 0
        self._last = None  # (y, signals, switching values or None) of the last right-hand side
        self._seen = None
        self._seen_any = False  # a stage of this step saw some law on another branch
        self.returns = 0  # switches found between stages (a crossing and return in one step)
        self._start(t0, y0, None)

    def fun(self, t, y):
        field = self.field
        out = field.rates(t, y.reshape(field.shape), self.modes).ravel()
        if self._seen is not None:  # which agents' laws a stage of this step saw switched
            stage = field.modes_of(field.last_switching())
            for law, mode in stage.items():
                differs = mode != self.modes[law]
                if differs.any():
                    self._seen[law] = np.where(differs, mode, self._seen[law])
                    self._seen_any = True
        self._last = (y, field.last_signals, field._last_values)
        return out

    def _natural(self, y):
        """The modes y implies; from the signals of the last right-hand side when it was at y
        (an explicit step's last stage is at its end point)."""
        if self._last is not None and self._last[0] is y:
            y, signals, values = self._last
            return self.field.modes_of(self.field._switching(signals) if values is None
                                       else values)
        return self.field.natural_modes(y.reshape(self.field.shape))

    def _jac(self, t, y):
        """Radau's Jacobian: after a restart at a mode switch the last one is reused (one
        agent's branch changed; Radau re-evaluates it anyway if its Newton iteration stalls)."""
        if self._reuse and self._last_jac is not None:
            self._reuse = False
            return self._last_jac
        self._last_jac = self._jacobian(self.fun, t, y)
        self.jacobians += 1
        return self._last_jac

    def _start(self, t0, y0, first_step, reuse_jacobian=False):
        options = {}
        if self.method == "Radau":
            if self._jacobian is None:
                self._jacobian = SparseJacobian(self.field)
            self._reuse = reuse_jacobian
            options["jac"] = self._jac
        bound = self.horizon
        last = getattr(self, "bound", None)
        if self.split and last is not None and last < self.horizon and t0 >= last:
            # a restart at the jump the last step ended at (from here, a switch handled
            # there, or a change of method): every jump reached counts once
            self.jumps += 1
        if self.split:  # w jumps there: the step ends at the jump, the next starts after it
            bound = min(self.horizon, self.field.next_jump(t0))
            self.field.hold_branch(t0, bound)
        self.bound = bound
        if first_step is not None:
            first_step = min(first_step, bound - t0, self._max_step())
        old = getattr(self, "solver", None)
        self.solver = _SOLVERS[self.method](
            self.fun, t0, y0, bound, rtol=self.rtol, atol=self.atol,
            first_step=first_step, **options,
        )
        self.solver.max_step = self._max_step()
        if (reuse_jacobian and isinstance(old, Radau) and self.method == "Radau"
                and old.LU_real is not None and self.solver.h_abs == old.h_abs):
            # Radau after a restart at a switch: the last step's factorizations are those of
            # this step size and (reused) Jacobian; its simplified Newton iteration refactors
            # if they no longer converge. A new LU per restart dominated at N = 1000.
            new = self.solver
            new.LU_real, new.LU_complex, new.current_jac = old.LU_real, old.LU_complex, False
            new.h_abs_old, new.error_norm_old = old.h_abs_old, old.error_norm_old
            self.lu_reused += 1

    def _restart(self, t0, y0, first_step):
        """``_start(t0, y0, first_step, reuse_jacobian=True)`` after a corrected step: an
        explicit solver that stands inside its jump interval goes on from (t0, y0) with the
        rates there (one right-hand side, as the constructor's) without a new solver
        (``_continue_explicit``: the constructor's validation cost ~0.5 ms a step at N = 1000,
        where every step is corrected)."""
        solver = self.solver
        if self.method == "Radau" or solver.status != "running" or not t0 < self.bound:
            self._start(t0, y0, first_step, reuse_jacobian=True)
            return
        solver.t, solver.y = t0, y0
        cap = self._max_step()
        _continue_explicit(solver, self.fun(t0, y0), self.bound,
                           min(first_step, self.bound - t0, cap), cap)

    def _across_jump(self):
        """``_start`` at the jump of w the last step ended at, without a new solver: the
        explicit method's state there is the step's end (y, and the rates that its last stage
        evaluated there, on the branch before the jump), so the same solver goes on with the
        rates on the new branch (``NetworkField.across_jump``: the last ones plus E times the
        jump of w, no right-hand side) up to the next jump, from the step size ``_start``
        would give it, and its step cap (``_continue_explicit``: a restart without the
        constructor's validation and first right-hand side, one of the ~7 per step between two
        jumps)."""
        solver = self.solver
        t0 = solver.t
        self.jumps += 1
        self.across += 1
        self.bound = min(self.horizon, self.field.next_jump(t0))
        _continue_explicit(solver, self.field.across_jump(t0, self.bound, solver.f),
                           self.bound, min(self._h_free, self.bound - t0, self._max_step()),
                           self._max_step())

    def _crossing(self, dense, t_old, t_new, agent, law, old, new) -> float:
        """The first version's locator (``locator="brentq"``): brentq on the switching value of
        the full dense output, a root in (t_old, t_new] at which agent's law leaves ``old``."""
        thresholds = self.field.thresholds[law]
        theta = thresholds[old] if new > old else thresholds[old - 1]
        shape = self.field.shape

        def gap(t):
            Z = dense(t).reshape(shape)
            return float(self.field.switching_of(Z, [agent])[law][0] - theta)

        g_old, g_new = gap(t_old), gap(t_new)
        if g_old == 0.0 or g_new == 0.0 or (g_old > 0) == (g_new > 0):
            return t_new  # grazing or exactly on a threshold: switch at the end of the step
        return brentq(gap, t_old, t_new, xtol=1e-14 * max(1.0, abs(t_new)), rtol=1e-15)

    def _crossings(self, dense, t_old, t_new, changed, found=False):
        """The first crossing time of every changed (law, agent, old, new), all at once.

        Over the step the dense output is a polynomial of degree q in x = (t - t_old) / h, so
        each switching value, a quadratic form of a linear function of the state, is one of
        degree 2q in x. It is evaluated at 2q + 1 Chebyshev points from the dense output
        restricted to the components it reads (the agent's own and its in-neighbours'),
        interpolated exactly, and its first threshold crossing is bracketed on a fine grid and
        refined by vectorized Illinois (regula falsi) iterations to the root tolerance of the
        first version's brentq. A crossing that the polynomial does not show (grazing, or
        rounding at the step's end) is put at the end of the step, as before; with
        ``found=True`` the result is (times, which crossings the polynomial shows).
        """
        field = self.field
        dim, N = field.shape
        agents = np.array([c[1] for c in changed], dtype=np.int64)
        wiring = field.wiring
        cols = np.unique(np.concatenate([agents, wiring.index[agents][wiring.mask[agents]]]))
        rows = (np.arange(dim)[:, None] * N + cols[None, :]).ravel()
        restricted, degree = _restrict(dense, rows)
        nodes, inverse, grid, grid_vander = _chebyshev(2 * degree)
        values = restricted(t_old + nodes * (t_new - t_old))  # (len(rows), M)
        Z = np.zeros((dim, N, nodes.size))
        Z[:, cols, :] = values.reshape(dim, cols.size, nodes.size)
        unique = np.unique(agents)
        where = np.searchsorted(unique, agents)
        batch = field.switching_batch(Z, unique)
        gaps = np.empty((len(changed), nodes.size))
        up = np.empty(len(changed), dtype=bool)
        for c, (law, _, old, new) in enumerate(changed):
            thresholds = field.thresholds[law]
            theta = thresholds[old] if new > old else thresholds[old - 1]
            gaps[c] = batch[law][where[c]] - theta
            up[c] = new > old
        sign = np.where(up, 1.0, -1.0)[:, None]
        coef = inverse @ (sign * gaps).T  # (M, k): the crossing is where it turns >= 0
        on_grid = grid_vander @ coef  # (G, k)
        hit = on_grid >= 0
        hit[0] = False
        hits = hit.any(axis=0)
        first = np.argmax(hit, axis=0)
        x = np.ones(len(changed))
        if np.any(hits):
            k = np.flatnonzero(hits)
            x[k] = _illinois(coef[:, k], grid[first[k] - 1], grid[first[k]],
                             on_grid[first[k] - 1, k], on_grid[first[k], k],
                             1e-14 * max(1.0, abs(t_new)) / (t_new - t_old))
        times = np.where(x >= 1.0, t_new, t_old + x * (t_new - t_old))
        return (times, hits) if found else times

    def step(self):
        """One accepted step; returns (t_end, y_end, dense or None, message or None)."""
        if self.solver.status == "finished" and self.solver.t < self.horizon:
            # the last step ended at a jump of w: go on from its other side, at the step size
            # the error control had before the jump cut its step short
            method = self.method
            if (self.auto and not self.correct and self.method != "Radau"
                    and len(self.cuts) == SWITCH_WINDOW):
                # jumps (and switches), not accuracy, set the step: RK45's cheaper stages
                self.method = "RK45" if 2 * sum(self.cuts) > SWITCH_WINDOW else "DOP853"
            if self.method == method and self.method != "Radau" and self._h_free is not None:
                self._across_jump()
            else:
                self._start(self.solver.t, self.solver.y, self._h_free, reuse_jacobian=True)
        if self.correct and self.method in STABILITY:
            self._cap_stable()
        solver = self.solver
        watch = self.locate and self.locator == "polynomial" and self.method != "Radau"
        # (fun replaces, never writes into, the arrays of _seen: no copies needed)
        self._seen = dict(self.modes) if watch else None
        self._seen_any = False
        message = solver.step()
        seen, self._seen = self._seen, None
        if solver.status == "failed":
            return solver.t, solver.y, None, message
        self.steps += 1
        self.method_steps[self.method] = self.method_steps.get(self.method, 0) + 1
        t_old, t_new, y_new = solver.t_old, solver.t, solver.y
        if t_new < self.bound:
            self._h_free = solver.h_abs
        if not self.locate:
            self._maybe_go_stiff(t_new, y_new)
            return t_new, y_new, _Lazy(solver), None
        natural = self._natural(y_new)
        changed = []
        for law, mode in natural.items():
            differs = mode != self.modes[law]
            if differs.any():
                changed += [(law, int(i)) for i in np.flatnonzero(differs)]
        # a stage saw the other side but the end did not: a crossing and return within the
        # step, if the switching polynomial shows one (otherwise the stage was only near it)
        returns = [] if seen is None or not self._seen_any else [
            (law, int(i), int(self.modes[law][i]), int(seen[law][i])) for law in seen
            for i in np.flatnonzero((seen[law] != self.modes[law])
                                    & (natural[law] == self.modes[law]))]
        dense = None
        candidates = returns
        if returns and not self.correct:  # corrected: _corrected searches them anyway
            dense = solver.dense_output()
            returns = self._returns(dense, t_old, t_new, returns)
        at_jump = self.bound < self.horizon and t_new >= self.bound
        self.cuts = (self.cuts + [bool(changed or returns or at_jump)])[-SWITCH_WINDOW:]
        if self.correct and (changed or returns):
            dense = solver.dense_output()
            steps = [(law, i, int(self.modes[law][i]), int(natural[law][i]))
                     for law, i in changed] + returns
            done = self._corrected(dense, t_old, t_new, y_new, steps, natural)
            if done is _NOTHING and changed:
                # a change at the step's end only: nothing to correct inside the step, and no
                # cut; the next step starts in the modes of its start
                return self._at_end(t_new, y_new, dense, natural, len(changed))
            if done is not None and done is not _NOTHING:
                return done
            if done is None:
                self.fallbacks += 1
                returns = self._returns(dense, t_old, t_new, candidates)
            else:  # no crossing inside: the stages only came near the threshold
                returns = []
        if not changed and not returns:
            if self.h_cap < np.inf:
                self._relax_cap()
                solver.max_step = self._max_step()
            dense = _Lazy(solver)
            self._maybe_go_stiff(t_new, y_new)
            return t_new, y_new, dense, None
        if (self.auto and not self.correct and self.method != "Radau"
                and len(self.cuts) == SWITCH_WINDOW):
            # switches, not accuracy, set the step: the cheaper stages of RK45 (order 5, free
            # dense output) beat DOP853's (order 8, 12 stages + 3 for its dense output)
            self.method = "RK45" if 2 * sum(self.cuts) > SWITCH_WINDOW else "DOP853"
        if dense is None:
            dense = solver.dense_output()
        steps = [(law, i, int(self.modes[law][i]), int(natural[law][i])) for law, i in changed]
        steps += returns
        self.cut_steps += 1
        if self.locator == "brentq":
            times = np.array([self._crossing(dense, t_old, t_new, i, law, old, new)
                              for law, i, old, new in steps])
        else:
            times = self._crossings(dense, t_old, t_new, steps)
        t_cross = float(np.min(times))
        # the crossings within the root tolerance of the first one switch together, one cut
        together = np.flatnonzero(times <= t_cross + 1e-14 * max(1.0, abs(t_new)))
        if t_cross <= t_old:
            t_cross = t_new
        y_cross = y_new if t_cross == t_new else dense(t_cross)
        self.modes = {name: value.copy() for name, value in self.modes.items()}
        for c in together:
            law, i, old, new = steps[c]
            self.modes[law][i] = old + (1 if new > old else -1)
            self.switches += 1
            self.returns += int(c >= len(changed))
        if t_cross < self.horizon:
            self._start(t_cross, y_cross, t_new - t_old, reuse_jacobian=True)
        return t_cross, y_cross, dense, None

    def _at_end(self, t_new, y_new, dense, natural, changes):
        """corrected: the step as taken, where the only switches are at its end (a zero
        correction): the modes become the natural ones there and the integrator restarts."""
        self.modes = {"rho": natural["rho"].copy()}
        self.switches += changes
        self.corrected += changes
        if self.cuts:
            self.cuts[-1] = False
        self._relax_cap()
        if t_new < self.horizon:
            self._restart(t_new, y_new, self.solver.h_abs)
        return t_new, y_new, dense, None

    def _returns(self, dense, t_old, t_new, returns):
        """The crossings and returns within the step among the candidates (agents that a
        stage saw on the other side) that the switching polynomial shows."""
        if not returns:
            return []
        _, found = self._crossings(dense, t_old, t_new, returns, found=True)
        return [r for r, hit in zip(returns, found, strict=True) if hit]

    def _corrected(self, dense, t_old, t_new, y_new, steps, natural):
        """The step as taken, with every switch inside it accounted for by a local correction
        (noncollaborative); None where that is not trusted (then the step is cut at the first
        crossing, as with exact location).

        Over the step the frozen-mode solution Y is known (the dense output). The true
        solution X = Y + delta differs from it only because rho_i' = sigma_i(t) ||g_i||^2 of
        (protocol) follows agent i's own switching value, where the step held sigma_i frozen:
        delta' = J(t) delta + b(t) + O(|delta|^2), with b = (sigma_i(t) - sigma_i) ||g_i(t)||^2
        in the rho_i row only. With x = (t - t_old) / h and J taken constant over the step,
        delta(1) = delta0 + delta1 + delta2 + ... (Picard iterates):

        - delta0 = h P0(1), rho_i's own error, P0(x) = int_0^x (sigma_i - sigma_i^frozen) g_i^2;
        - delta1 = -B h^2 int_0^1 P0 g_i dx, its error in x_i (rho_i enters only through
          u_i = -rho_i g_i, and rho_i' does not depend on rho_i): exact, no J needed;
        - delta_k = J^(k-1) w_k, k >= 2, w_k = -B h^(k+1) int_0^1 (1 - x)^(k-1) / (k-1)! P0 g_i dx
          (the (k-1)-fold integral of delta1), each J product one right-hand-side difference
          for all switching agents at once, at the state Y(t*) where the terms weigh most
          (3/4 of the way from the mean crossing to the step's end). They reach x_i, xi_hat_i,
          rho_i and, hop by hop, the out-neighbours.

        sigma_i(x), g_i(x) and ||g_i||^2 are polynomials on the step (the switching value of
        degree 2q, from the Chebyshev interpolation ``_crossings`` uses), so P0 and the w_k are
        exact Gauss-Legendre quadratures. The truncation of the series (J frozen at Y(t*)) is
        estimated as |delta_K|^2 / |delta_(K-1)| (geometric), each component relative to
        atol + switch_rtol times that component's largest magnitude over the network; above
        1, the correction is not used. Nothing estimates J's variation over the step or the
        O(|delta|^2) terms: those are measured instead, against exact location (the tests,
        and docs/benchmarks.md: final gains within 1.4e-8 at N = 100 over 30 s).

        A crossing that follows another switch it reads (the agent's own earlier crossing in
        the step, a return, or an in-neighbour's: the switching value reads x_j of both) is a
        crossing of X, which Y's switching value misplaces by O(|delta1| / |value'|): it is
        moved by -(value(Y + delta1) - value(Y)) / value' at the crossing (Newton), with delta1
        of those agents at that time. An agent may cross any number of times in the step (each
        piece between two crossings is one quadrature). A moved crossing that leaves the step
        or passes another is not corrected (and the next step is halved).
        """
        field, solver = self.field, self.solver
        dim, N = field.shape
        h = t_new - t_old
        agents = np.unique(np.array([c[1] for c in steps], dtype=np.int64))
        wiring = field.wiring
        cols = np.unique(np.concatenate([agents, wiring.index[agents][wiring.mask[agents]]]))
        rows = (np.arange(dim)[:, None] * N + cols[None, :]).ravel()
        restricted, degree = _restrict(dense, rows)
        nodes, inverse, grid, grid_vander = _chebyshev(2 * degree)
        values = restricted(t_old + nodes * h)
        Z = np.zeros((dim, N, nodes.size))
        Z[:, cols, :] = values.reshape(dim, cols.size, nodes.size)
        batch = field.switching_batch(Z, agents, gains=True)
        d = field.thresholds["rho"][0]
        coef_gap = inverse @ (batch["rho"] - d).T  # (M, k): >= 0 where rho_i' is on
        coef_g = np.einsum("ab,mkb->kam", inverse, batch["g"])  # (k, M, m)
        coef_g2 = inverse @ np.sum(batch["g"] ** 2, axis=0).T  # (M, k)
        on_grid = grid_vander @ coef_gap  # (G, k)
        K = CORRECTION_TERMS
        kernel = field.kernel
        B = field.fused.B if field.fused is not None else _dense(kernel.AB)[
            :, kernel.n : kernel.n + kernel.m]
        n, rho_row = kernel.n, kernel.rho_row
        frozen = self.modes["rho"][agents] > 0
        # every crossing of every agent at once: one root per sign change on the grid
        side = on_grid >= 0
        changes = side[1:] != side[:-1]  # (G - 1, k)
        count = changes.sum(axis=0)
        c_of, j_of = np.nonzero(changes.T)  # by agent, then in time
        sign = np.where(side[j_of + 1, c_of], 1.0, -1.0)  # the root where sign * gap turns >= 0
        found = _roots(sign * coef_gap[:, c_of], grid[j_of], grid[j_of + 1],
                          sign * on_grid[j_of, c_of], sign * on_grid[j_of + 1, c_of],
                          1e-14 * max(1.0, abs(t_new)) / h)
        rank = np.arange(c_of.size) - np.searchsorted(c_of, c_of)  # 0: first root, 1: second..
        roots = np.full((agents.size, max(1, int(count.max(initial=0)))), np.inf)
        roots[c_of, rank] = found
        side0 = side[0]
        # the agents with a crossing, or on the other side from the step's start (else: a
        # change at the end only, which the next step's modes take up)
        keep = np.flatnonzero((count > 0) | (side0 != frozen))
        if keep.size == 0:  # no crossing inside the step: the caller goes on as without one
            return _NOTHING
        sw = _Switchers(coef_g[keep], _antiderivative(coef_g2.shape[0]) @ coef_g2[:, keep],
                        roots[keep], side0[keep], frozen[keep], (3 * degree + K + 2) // 2 + 1)
        # A crossing after another switch that it reads (agent i's own earlier crossing, or
        # an in-neighbour's) is one of X = Y + delta: shift it by -delta gap / gap', with
        # delta1 (x_j of those agents) at the crossing. Switching values read x_j directly.
        # All such crossings at once, each from the unshifted crossings of the step.
        ids = agents[keep]
        # where each one's correction begins: its first switch, or x = 0 for one that starts
        # the step on the other side from its frozen mode (sigma - sigma_frozen != 0 from 0)
        first = np.where(sw.side0 == sw.frozen, roots[keep, 0], 0.0)
        at = np.flatnonzero(np.isfinite(sw.roots.ravel()))
        s_c, s_rank = np.divmod(at, sw.roots.shape[1])  # (S,) the crossing's agent, rank
        s_r = sw.roots[s_c, s_rank]
        index, mask = wiring.index[ids[s_c]], wiring.mask[ids[s_c]]  # (S, slots)
        where = np.clip(np.searchsorted(ids, index), 0, ids.size - 1)
        reads = (mask & (ids[where] == index) & (index != ids[s_c][:, None])
                 & (first[where] < s_r[:, None]))
        own = (s_rank > 0) | (sw.side0[s_c] != sw.frozen[s_c])
        pair_s = np.concatenate([np.nonzero(reads)[0], np.flatnonzero(own)])
        pair_c = np.concatenate([where[reads], s_c[own]])
        moving = np.unique(pair_s)
        if moving.size:
            local = np.searchsorted(moving, pair_s)
            _, I = sw.moments(pair_c, s_r[pair_s], 1)
            d1 = -(B @ (h * h * I[:, 0]).T).T  # (P, n): delta1 in x_j at the crossing
            Yr = restricted(t_old + s_r[moving] * h).reshape(dim, cols.size, moving.size)
            moved = Yr.copy()
            view = moved[:n].transpose(1, 2, 0)  # (cols, S', n)
            np.add.at(view, (np.searchsorted(cols, ids[pair_c]), local), d1)
            who = ids[s_c[moving]]
            both = field.switching_pairs(np.concatenate([moved, Yr], axis=2), cols,
                                         np.concatenate([who, who]))["rho"]
            change = both[: moving.size] - both[moving.size :]
            slope_coef = _derivative(coef_gap.shape[0]) @ coef_gap[:, keep[s_c[moving]]]
            slope = np.einsum("st,ts->s", _vander(s_r[moving], slope_coef.shape[0] - 1),
                              slope_coef)
            with np.errstate(divide="ignore", invalid="ignore"):
                shifted = np.where(slope != 0, s_r[moving] - change / slope, s_r[moving])
            self.shifts += moving.size
            sw.roots[s_c[moving], s_rank[moving]] = shifted
            r = sw.roots
            with np.errstate(invalid="ignore"):  # inf - inf: no crossing there
                disorder = np.any(np.diff(r, axis=1) < 0)
            if np.any(~((r > 0.0) & (r < 1.0)) & np.isfinite(r)) or disorder:
                self.uncorrectable += 1
                self.h_cap = min(self.h_cap, 0.5 * h)  # fewer crossings in the next step
                return None
        delta = np.zeros((dim, N))
        w = np.zeros((K + 1, dim, N))  # w[k], k = 1..K
        crossings = int(np.isfinite(sw.roots).sum())
        starts = np.where(np.isfinite(sw.roots[:, 0]), sw.roots[:, 0], 0.0)
        acc, I = sw.moments(np.arange(ids.size), np.ones(ids.size), K)
        delta[rho_row, ids] += h * acc
        for k in range(1, K + 1):
            w[k, :n, ids] = -(B @ (h ** (k + 1) * I[:, k - 1]).T).T  # (P, n): ids first
        delta[:n] += w[1, :n]
        modes = {"rho": natural["rho"].copy()}
        shape = field.shape
        x_star = 1.0
        if starts.size:
            x_star = float(np.mean(starts)) + 0.75 * (1.0 - float(np.mean(starts)))
        t_star = t_old + x_star * h
        y_star = (y_new if x_star >= 1.0 else dense(t_star)).reshape(shape)
        f_star = None
        terms = [w[1]]
        for k in range(2, K + 1):  # delta_k = J^(k-1) w_k
            v = w[k]
            for _ in range(k - 1):
                moved = y_star + v
                if np.array_equal(moved, y_star):
                    # v vanishes next to Y(t*) in floating point: the difference would be
                    # rates(Y(t*)) - rates(Y(t*)) = 0 exactly, without its right-hand side
                    # (near coherence at N = 1000 the later terms mostly do)
                    v = np.zeros_like(v)
                    break
                if f_star is None:
                    f_star = field.rates(t_star, y_star, modes)
                v = field.rates(t_star, moved, modes) - f_star
            terms.append(v)
        scale = self.atol + self.switch_rtol * np.max(np.abs(y_new.reshape(shape)), axis=1,
                                                      keepdims=True)
        last, before = (float(np.max(np.abs(t) / scale)) for t in terms[-1:-3:-1])
        remainder = last * last / before if before > 0 else last
        if VARIATION_CHECK and remainder <= 1.0 and K >= 2:
            # J's variation over the step: delta2 with J at a second point, nearer the
            # crossings; their difference bounds what freezing J at Y(t*) costs delta2
            x_b = float(np.mean(starts)) + 0.25 * (1.0 - float(np.mean(starts)))
            t_b = t_old + x_b * h
            y_b = dense(t_b).reshape(shape)
            f_b = field.rates(t_b, y_b, modes)
            moved = field.rates(t_b, y_b + w[2], modes) - f_b
            remainder = max(remainder, float(np.max(np.abs(moved - terms[1]) / scale)))
        if remainder > 1.0:
            # the terms converge like (h |J|)^k: a shorter step next (delta_3^2 / delta_2 goes
            # like h^5), relaxed again by each accepted step
            self.h_cap = h * min(0.5, 0.9 * remainder ** -0.2)
            return None
        self.worst_remainder = max(self.worst_remainder, remainder)
        self._relax_cap()
        y_corr = y_new + (delta + sum(terms[1:])).ravel()
        self.modes = modes
        self.switches += crossings
        self.corrected += crossings
        if self.cuts:
            self.cuts[-1] = False
        if t_new < self.horizon:
            self._restart(t_new, y_corr, solver.h_abs)
            self._maybe_go_stiff(t_new, y_corr)
        begins = np.where(sw.side0 == sw.frozen, starts, 0.0)  # as ``first``, moved roots
        t_first = t_old + h * (float(np.min(begins)) if begins.size else 0.0)
        everyone = np.arange(ids.size)

        def local(x):
            """delta0 + delta1 of every switching agent at x in the step (raveled)."""
            out = np.zeros((dim, N))
            acc_x, I_x = sw.moments(everyone, np.full(ids.size, x), 1)
            out[rho_row, ids] = h * acc_x
            out[:n, ids] = -(B @ (h * h * I_x[:, 0]).T)
            return out.ravel()

        coupled = sum(terms[1:]).ravel()
        return t_new, y_corr, _Corrected(dense, t_old, t_first, t_new, y_corr, local,
                                         coupled), None

    def _max_step(self) -> float:
        return min(self.h_cap, self.h_stable)

    def _cap_stable(self):
        """corrected: every STABLE_CHECK_EVERY steps, the step cap STABLE_CAP x the method's
        stability interval over the Jacobian's spectral radius r at the solver's point (power
        iteration, 12 right-hand sides). Near coherence at N = 1000 DOP853's step sits at its
        stability limit (h r ~ 6); without the cap its error control steps beyond it after
        each accepted step and rejects. The cap only removes those rejections: the error
        control still decides every step, and an r estimated low costs a rejection again."""
        self._since_radius += 1
        if self._since_radius < STABLE_CHECK_EVERY:
            return
        self._since_radius = 0
        solver = self.solver
        self.radius = _spectral_radius(self.fun, solver.t, solver.y, solver.f)
        self.h_stable = (STABLE_CAP * STABILITY[self.method] / self.radius if self.radius > 0
                         else np.inf)
        solver.max_step = self._max_step()
        if solver.h_abs > solver.max_step:
            solver.h_abs = solver.max_step

    def _relax_cap(self):
        """The step cap grows by CAP_RELAX per accepted step; beyond the horizon it is gone."""
        self.h_cap = self.h_cap * CAP_RELAX if self.h_cap < self.horizon else np.inf

    def _maybe_go_stiff(self, t, y):
        if not self.auto or self.correct:
            # corrected (large N) stays explicit: at rtol 1e-10 scipy's Radau takes steps far
            # below DOP853's stability-limited ones (N = 1000, t = 17.7 s: 4.6e-5 s against
            # 5.5e-4 s, at ~8x the cost per step), set by its own third-order error estimate
            # (the step grows as rtol^(1/4); the same with the modes frozen and w = 0)
            return
        if self.method == "Radau":
            if self.trial is not None:
                self._judge_trial(t, y)
            return
        self._since_check += 1
        if self._since_check < STIFF_CHECK_EVERY:
            return
        self._since_check = 0
        h = self.solver.step_size or self.solver.h_abs  # a restarted solver: its first step
        evaluations = self.field.evaluations
        radius = _spectral_radius(self.fun, t, y, self.fun(t, y))
        t_window, e_window = self._window
        self._window = (t, self.field.evaluations)
        if h * radius > 0.5 * STABILITY[self.method] and radius >= self._retry_radius:
            if self.field.collaborative:  # a trial: Radau stays only where it is cheaper
                self.trial = {"t": t, "evaluations": self.field.evaluations,
                              "rate": ((evaluations - e_window) / (t - t_window)
                                       if t > t_window else math.inf),
                              "steps": self.method_steps.get("Radau", 0), "h": h,
                              "radius": radius, "method": self.method}
            self.method = "Radau"
            self.switched_at = t
            if t < self.horizon:
                self._start(t, y, h)

    def _judge_trial(self, t, y):
        """A Radau trial after RADAU_TRIAL steps: Radau stays (for good) where its right-hand
        sides per simulated second are fewer than the explicit method's before the switch;
        otherwise the explicit method resumes at its last step size (collaborative agents with
        a large Q: Radau's step at rtol 1e-10 fell below DOP853's stability-limited one)."""
        trial = self.trial
        if self.method_steps.get("Radau", 0) - trial["steps"] < RADAU_TRIAL or t <= trial["t"]:
            return
        self.trial = None
        rate = (self.field.evaluations - trial["evaluations"]) / (t - trial["t"])
        if rate < trial["rate"]:
            return
        self.trials_lost.append([trial["t"], t, trial["rate"], rate])
        self.method, self.switched_at = trial["method"], None
        self._h_free = trial["h"]  # not Radau's last step: the explicit method resumes at its own
        self._retry_radius = RADAU_RETRY * trial["radius"]
        self._window, self._since_check = (t, self.field.evaluations), 0
        if t < self.horizon:
            self._start(t, y, trial["h"])


def run_continuous(
    scenario,
    design,
    *,
    t_final: float | None = None,
    rtol: float = RTOL,
    atol: float = ATOL,
    method: str = "auto",
    switching: str = "auto",
    locator: str = "polynomial",
    switch_rtol: float = SWITCH_RTOL,
    p_alpha: str = "table",
    blas: bool = True,
    split_jumps: bool = True,
    keep_trajectory=True,
    progress=None,
    on_time=None,
    interrupt=None,
) -> RunResult:
    """Integrate the coupled closed loop and summarize it on the t_k grid.

    Parameters are those of ``run_lockstep``, plus:

    rtol, atol : float
        The integrator's tolerances.
    method : "auto", "DOP853", "RK45" or "Radau"
        auto (default): DOP853, or RK45 while switches set the step, until the step is
        limited by stability, then Radau.
    switching : "auto", "located", "corrected" or "stepped"
        located: modes frozen over a step, every switch located and the step cut there
        (module docstring); corrected (noncollaborative): every switch located, and accounted
        for inside the step by a local correction of the switching agent's gain and state
        (``_Integrator._corrected``), so a switch of one agent does not end the step of all N;
        stepped: the kernel's field as is, switches left to the step-size control. auto
        (default): corrected for a noncollaborative network of at least ``CORRECT_FROM``
        agents, located otherwise.
    switch_rtol : float
        corrected: the relative bound on the correction's estimated remainder (the step is
        cut as with located where it is exceeded).
    locator : "polynomial" or "brentq"
        How a located switch is found within a step: polynomial (default): every changed
        agent's switching value interpolated exactly as the polynomial it is on the dense
        output, all roots at once (``_Integrator._crossings``); brentq: the previous locator,
        brentq on the switching value of the full dense output, one agent at a time. Both find
        the same crossing to the same root tolerance.
    p_alpha : "table" or "exact"
        table (default): ``PAlphaTable``; exact: Newton-Kleinman at alpha(t) in every call.
    blas : bool
        True (default): the kernel's linear maps as BLAS products and the neighbour sums as a
        sparse product (``blas_kernel``): the same field up to rounding, ~3x cheaper.
        ``method="DOP853", switching="stepped", p_alpha="exact", blas=False,
        split_jumps=False`` is the engine's first version, which ``scripts/bench_continuous``
        compares against.
    split_jumps : bool
        True (default): every step ends at the next jump of w (the sawtooth's, whose times
        are known from its definition, ``NetworkField.next_jump``) and the next starts on its
        other side, w evaluated on its smooth branch in between; False: the integrator steps
        across the jumps (its error control then crosses each with rejected steps).
    on_time : callable, optional
        ``on_time(t, horizon, wall_seconds)`` after every integrator step (the sim time
        reached), for progress displays.
    interrupt : object with ``is_set()``, optional
        Once set, the integration ends after the current step, and the samples reached are
        summarized (``failure``: RunInterrupted).
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, found {method!r}")
    if getattr(scenario, "network", None) is not None:
        from deltasync_ros.errors import InputError
        from deltasync_ros.network import CONTINUOUS_REFUSAL

        raise InputError(CONTINUOUS_REFUSAL)
    run = RunSetup.build(scenario, design, t_final)
    sim, dt, steps, horizon = run.sim, run.dt, run.steps, run.horizon
    kernel, state0 = run.kernel, run.state0
    shape = state0.Z.shape
    if switching not in SWITCHING or p_alpha not in ("table", "exact"):
        raise ValueError(f"switching/p_alpha: unknown {switching!r}/{p_alpha!r}")
    if switching == "auto":
        large = shape[1] >= CORRECT_FROM and kernel.kind == "noncollaborative"
        switching = "corrected" if large else "located"
    if switching == "corrected" and kernel.kind != "noncollaborative":
        raise ValueError("switching: corrected is for the noncollaborative protocol")
    if locator not in ("polynomial", "brentq"):
        raise ValueError(f"locator: expected polynomial or brentq, found {locator!r}")
    field = NetworkField(kernel, run.wiring, run.disturbance, shape, p_alpha, state0,
                         blas=blas)
    start = time.perf_counter()
    acc = run.accumulator
    trajectory = Trajectory() if keep_trajectory else None
    grid = np.array([step_time(k, dt) for k in range(steps + 1)])
    grid[-1] = min(grid[-1], horizon)
    failure = None
    last = state0

    def sample(k, Z) -> bool:
        nonlocal failure, last
        # the logged signals do not involve the gains: from the fused field's signals where
        # there is one (the same up to rounding), else the kernel's at the state with its K
        state = AgentState(Z) if field.fused is not None else field.state(Z)
        bad = kernel.divergence(state, sim.divergence_bound)
        if bad is not None:
            failure = DivergenceError(bad[0] + 1, float(grid[k]), bad[1],
                                      "the continuous engine diverged too")
            return False
        if field.fused is not None:
            telemetry = kernel._telemetry(state, field.fused.signals(Z))
        else:
            telemetry = kernel.telemetry(state, run.wiring.degree,
                                         run.wiring.sums(kernel.outputs(state)))
        acc.update(k, telemetry)
        if trajectory is not None:
            trajectory.add(float(grid[k]), kernel.outputs(state), telemetry)
        last = AgentState(Z, state0.extra)
        return True

    try:
        y0 = state0.Z.ravel().copy()
        next_k = 1 if sample(0, state0.Z.copy()) else steps + 1
        integrator = _Integrator(field, method, 0.0, y0, horizon, rtol, atol,
                                 locate=switching in ("located", "corrected"), locator=locator,
                                 correct=switching == "corrected", switch_rtol=switch_rtol,
                                 split=split_jumps)
        t = 0.0
        while failure is None and next_k <= steps:
            t_end, y_end, dense, message = integrator.step()
            if message is not None:
                failure = DivergenceError(0, float(t_end), f"the integrator failed ({message})",
                                          "try the lockstep engine")
                break
            while next_k <= steps and (grid[next_k] <= t_end or next_k == steps and
                                       t_end >= horizon):
                Z = y_end if grid[next_k] >= t_end else dense(grid[next_k])
                if not sample(next_k, np.asarray(Z).reshape(shape).copy()):
                    break
                next_k += 1
                if progress is not None:
                    progress(next_k - 1, steps, time.perf_counter() - start)
            if not np.all(np.isfinite(y_end)) or np.max(np.abs(y_end)) > sim.divergence_bound:
                if failure is None:
                    state = field.state(y_end.reshape(shape))
                    bad = kernel.divergence(state, sim.divergence_bound) or (0, "state")
                    failure = DivergenceError(bad[0] + 1, float(t_end), bad[1],
                                              "the continuous engine diverged too")
                break
            t = t_end
            if on_time is not None:
                on_time(t, horizon, time.perf_counter() - start)
            if interrupt is not None and interrupt.is_set() and next_k <= steps:
                failure = RunInterrupted(f"at t = {t:.6g} s reached (of {horizon:g} s)")
                break
    finally:  # the field's w as defined again, for any later use of it
        field.hold_branch(0.0, None)
    wall = time.perf_counter() - start
    summary = acc.summary(rho_final=kernel.rho(last),
                          alpha_final=kernel.alpha(last), t_final=horizon, wall_s=wall)
    summary["engine"] = "continuous"
    summary["method"] = integrator.method
    summary["method_steps"] = dict(integrator.method_steps)
    summary["stiff_from"] = integrator.switched_at
    summary["radau_trials_lost"] = [list(map(float, trial)) for trial in integrator.trials_lost]
    summary["rhs_evaluations"] = int(field.evaluations)
    summary["integrator_steps"] = int(integrator.steps)
    summary["mode_switches"] = int(integrator.switches)
    summary["returns_located"] = int(integrator.returns)
    summary["switching"] = switching
    summary["cut_steps"] = int(integrator.cut_steps)
    summary["switches_corrected"] = int(integrator.corrected)
    summary["correction_fallbacks"] = int(integrator.fallbacks)
    summary["worst_remainder"] = float(integrator.worst_remainder)
    summary["crossings_shifted"] = int(integrator.shifts)
    summary["jacobians"] = int(integrator.jacobians)
    summary["spectral_radius"] = integrator.radius
    summary["jumps_split"] = int(integrator.jumps)
    if field.table is not None:
        summary["p_alpha_nodes"] = int(field.table.u.size)
    return RunResult(summary, trajectory, last, failure)
