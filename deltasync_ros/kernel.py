"""Per-agent kernel: one agent's plant and protocol state, and the lock-step step t_k -> t_k+1.

The single step function of the project, called by the agent nodes and by the reference engine;
batch-exact (``linalg``), so both give the same bits. Neighbour samples are held at t_k within a
step (``hold`` zero), or extrapolated linearly from their exchanged derivatives (``hold``
first), RK4 with ``substeps`` sub-steps for the rest (docs/architecture.md, the lock-step
contract).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deltasync_ros.linalg import LinearMap, batch_matmul, colnorm, colsum


def step_time(k: int, dt: float) -> float:
    """t_k = k dt (computed from k, never accumulated, so that every process agrees)."""
    return k * dt


def step_times(k: int, dt: float, substeps: int) -> np.ndarray:
    """The 2 substeps + 1 RK4 nodes of step k: t_k + j dt / (2 substeps), j = 0..2 substeps."""
    return node_times(k * dt, dt, substeps)


def node_times(t: float, dt: float, substeps: int) -> np.ndarray:
    """The RK4 nodes of a step of length dt from t (a varying step: ``run.stepping``)."""
    half = dt / (2 * substeps)
    return np.array([t + j * half for j in range(2 * substeps + 1)])


def weighted_sum(weights: np.ndarray, samples: np.ndarray, mask: np.ndarray | None = None):
    """sum_j a_ij v_j over the in-neighbours, in the order of the neighbour slots.

    Parameters
    ----------
    weights : ndarray, shape (k, s)
        a_ij of each agent's neighbour slots, sorted by neighbour id.
    samples : ndarray, shape (k, s, dim)
        The neighbours' samples v_j in the same slots.
    mask : ndarray of bool, shape (k, s), optional
        Which slots are real (agents with fewer in-neighbours are padded); all by default.

    Returns
    -------
    ndarray, shape (k, dim)
    """
    k, slots = weights.shape
    return accumulate_slots((k, samples.shape[2]), (
        (weights[:, s : s + 1] * samples[:, s, :], None if mask is None else mask[:, s : s + 1])
        for s in range(slots)))


def accumulate_slots(shape: tuple, terms) -> np.ndarray:
    """The one slot loop of every neighbour sum (``weighted_sum``, the reference engine's
    ``Wiring.sums``): acc = 0, then for each slot in order acc + a_is v_j(i,s), kept where the
    slot is real. ``terms`` yields (a_is v_j as a fresh (k, dim) array, which is overwritten,
    and the slot's (k, 1) mask or None when every agent has the slot)."""
    acc = np.zeros(shape)
    for term, mask in terms:
        term += acc  # acc + a_is v_j (addition commutes bit for bit)
        acc = term if mask is None else np.where(mask, term, acc)
    return acc


def neighbour_slots(rows) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Padded neighbour slots of agents' own adjacency rows, each [(j, a_ij), ...] in id order:
    (index of 0-based j, weights, mask), each (agents, max(1, longest row))."""
    slots = max([len(row) for row in rows] + [1])
    index = np.zeros((len(rows), slots), dtype=np.int64)
    weights = np.zeros((len(rows), slots))
    mask = np.zeros((len(rows), slots), dtype=bool)
    for i, row in enumerate(rows):
        for s, (j, a) in enumerate(row):
            index[i, s], weights[i, s], mask[i, s] = j - 1, a, True
    return index, weights, mask


def in_degree(weights: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """d_i = sum_j a_ij, accumulated in slot order (shape (k,))."""
    return weighted_sum(weights, np.ones(weights.shape + (1,)), mask)[:, 0]


@dataclass
class AgentState:
    """State of a batch of k agents: Z (dim, k) and, collaborative, the held gain."""

    Z: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def k(self) -> int:
        return self.Z.shape[1]


HOLDS = ("zero", "first")


def _rk4(rhs, Z: np.ndarray, w_nodes: np.ndarray, dt: float, substeps: int,
         first=None) -> np.ndarray:
    """Classical RK4 with ``substeps`` sub-steps; w_nodes is (2 substeps + 1, q, k).

    ``rhs(Z, w, tau)`` gets the node's offset tau = j dt / (2 substeps) into the step (node j,
    as ``step_times``). ``first``, when given, is rhs(Z, w_nodes[0], 0) already evaluated (by
    ``advance``).
    """
    h = dt / substeps
    half, sixth = 0.5 * h, h / 6.0
    for j in range(substeps):
        k1 = first if (j == 0 and first is not None) else rhs(Z, w_nodes[2 * j], 2 * j * half)
        k2 = rhs(Z + half * k1, w_nodes[2 * j + 1], (2 * j + 1) * half)
        k3 = rhs(Z + half * k2, w_nodes[2 * j + 1], (2 * j + 1) * half)
        k4 = rhs(Z + h * k3, w_nodes[2 * j + 2], (2 * j + 2) * half)
        Z = Z + sixth * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return Z


class _Field:
    """The right-hand side within one step: ``signals(Z, tau)`` (the linear maps, shared with
    the telemetry; tau is the offset into the step at which the neighbour sums are taken) and
    ``rates(Z, w, signals)``; ``rhs(Z, w, tau)`` composes them."""

    def __init__(self, signals, rates):
        self.signals, self.rates = signals, rates

    def rhs(self, Z, w, tau=0.0):
        return self.rates(Z, w, self.signals(Z, tau))


def _held(value, slope, tau):
    """A neighbour term within the step: held (``slope`` None or tau = 0), or extrapolated
    linearly, value + tau slope (hold first)."""
    return value if slope is None or tau == 0.0 else value + tau * slope


def _sums_T(sums: dict, name: str):
    return np.ascontiguousarray(np.asarray(sums[name], float).T)


class _KernelBase:
    kind = ""
    exchanged = ("y",)

    def __init__(self, model, hold: str = "zero"):
        if hold not in HOLDS:
            raise ValueError(f"hold: expected one of {', '.join(HOLDS)}, found {hold!r}")
        self.model = model
        self.hold = hold
        self.n, self.m, self.p, self.q = model.n, model.m, model.p, model.q
        self.out_C = LinearMap(model.C)
        self.dims = {"y": model.p}

    def _w(self, w_nodes: np.ndarray) -> np.ndarray:
        """Agent-major (k, nodes, q) disturbance samples to component-major (nodes, q, k)."""
        return np.ascontiguousarray(np.transpose(np.asarray(w_nodes, float), (1, 2, 0)))

    def outputs(self, state: AgentState) -> dict:
        """What the agent publishes at t_k: y_i = C x_i (agent-major, (k, p))."""
        return {"y": self.out_C(state.Z[: self.n]).T.copy()}

    def output_rates(self, state: AgentState) -> dict:
        """The time derivatives of ``outputs`` at t_k that hold first publishes with them.

        y_i' = C x_i' and (collaborative) x_hat_i', from the agent's own right-hand side at
        t_k = t_k-1 + dt: the field of the step that ended there (its neighbour terms
        extrapolated to t_k, its w_i(t_k) the last RK4 node), evaluated by ``step`` at the new
        state. Zero before the first step (nothing is known of the neighbours at t_0 yet).
        """
        rates = state.extra.get("rates")
        if rates is not None:
            return {name: value.copy() for name, value in rates.items()}
        return {name: np.zeros((state.k, self.dims[name])) for name in self.exchanged}

    def _check_rates(self, rate_sums):
        if (rate_sums is None) != (self.hold == "zero"):
            raise ValueError("rate_sums: expected the neighbour sums of the output rates with "
                             "hold first, and none with hold zero")

    def _ended(self, state: AgentState, field, Z: np.ndarray, w, dt: float,
               rebuild) -> AgentState:
        """The stepped state; with hold first it carries its output rates at t_k+1.

        They come from the step's field at tau = dt (the neighbour terms extrapolated to
        t_k+1) with w_i(t_k+1), and with the gains refreshed at t_k+1 (``prepare``):
        ``rebuild(new_state)`` is the field again when the refresh changed them."""
        if self.hold == "zero":
            return AgentState(Z, state.extra)
        new = self.prepare(AgentState(Z, self._base_extra(state.extra)))
        if new.extra is not state.extra:
            field = rebuild(new)
        dZ = field.rhs(Z, w[-1], dt)
        return AgentState(Z, {**new.extra, **self._own_rates(new, dZ),
                              "rates": self._rates_of(dZ)})

    def _base_extra(self, extra: dict) -> dict:
        return extra

    def _own_rates(self, state: AgentState, dZ: np.ndarray) -> dict:
        """Hold first: the rates of the agent's own held quantities at t_k+1 (none here)."""
        return {}

    def _rates_of(self, dZ: np.ndarray) -> dict:
        return {"y": self.out_C(dZ[: self.n]).T.copy()}

    def step(
        self, state: AgentState, degree, sums: dict, w_nodes, dt: float, substeps: int,
        rate_sums: dict | None = None,
    ) -> AgentState:
        """Advance the batch from t_k to t_k+1 with the neighbour sums of t_k held (hold zero)
        or extrapolated linearly, sum_j a_ij (y_j + tau y_j') (hold first).

        Parameters
        ----------
        state : AgentState
        degree : ndarray (k,)
            d_i = sum_j a_ij.
        sums : dict
            sum_j a_ij y_j(t_k) (k, p), and sum_j a_ij x_hat_j(t_k) (k, n) when collaborative.
        w_nodes : ndarray (k, 2 substeps + 1, q)
            w_i at ``step_times(k, dt, substeps)``.
        rate_sums : dict, hold first only
            The same sums of the neighbours' ``output_rates`` at t_k.
        """
        self._check_rates(rate_sums)
        state = self.prepare(state)
        degree = np.asarray(degree, float)
        field = self._field(state, degree, sums, rate_sums)
        w = self._w(w_nodes)
        return self._ended(state, field, _rk4(field.rhs, state.Z, w, dt, substeps), w, dt,
                           lambda new: self._field(new, degree, sums, rate_sums))

    def advance(self, state: AgentState, degree, sums: dict, w_nodes, dt: float,
                substeps: int, rate_sums: dict | None = None):
        """``(telemetry(state, ...), step(state, ...))`` in one go, bit for bit the same.

        The telemetry at t_k and the first RK4 stage share their linear maps, which saves the
        engine a fifth of its work per step.
        """
        self._check_rates(rate_sums)
        state = self.prepare(state)
        degree = np.asarray(degree, float)
        field = self._field(state, degree, sums, rate_sums)
        w = self._w(w_nodes)
        signals = field.signals(state.Z)
        first = field.rates(state.Z, w[0], signals)
        stepped = _rk4(field.rhs, state.Z, w, dt, substeps, first=first)
        return self._telemetry(state, signals), self._ended(
            state, field, stepped, w, dt, lambda new: self._field(new, degree, sums, rate_sums))

    def telemetry(self, state: AgentState, degree, sums: dict) -> dict:
        """Signals logged at t_k, agent-major (see the subclasses for the keys)."""
        field = self._field(state, np.asarray(degree, float), sums)
        return self._telemetry(state, field.signals(state.Z))

    def derivatives(self, state: AgentState, degree, sums: dict, w) -> np.ndarray:
        """dZ/dt (dim, k) with the given neighbour sums and w (k, q) (continuous engine)."""
        field = self._field(state, np.asarray(degree, float), sums)
        return field.rhs(state.Z, np.ascontiguousarray(np.asarray(w, float).T))

    def prepare(self, state: AgentState) -> AgentState:
        return state

    def rho(self, state: AgentState) -> np.ndarray:
        return state.Z[self.rho_row].copy()

    def alpha(self, state: AgentState):
        return None

    def divergence(self, state: AgentState, bound: float):
        """(agent index, detail) of the first agent whose state is non-finite or > bound."""
        Z = state.Z
        largest = np.max(np.abs(Z))  # nan when any entry is
        if largest <= bound and largest < np.inf:
            return None
        wrong = ~np.all(np.isfinite(Z), axis=0) | np.any(np.abs(Z) > bound, axis=0)
        i = int(np.flatnonzero(wrong)[0])
        finite = bool(np.all(np.isfinite(Z[:, i])))
        for name, rows in self.layout.items():
            block = Z[rows, i]
            if not np.all(np.isfinite(block)) or (finite and np.any(np.abs(block) > bound)):
                return i, (f"{name} exceeds {bound:g}" if finite else f"{name} is not finite")
        return i, "state is not finite"

    def state_dict(self, state: AgentState) -> dict:
        """The dynamic state as agent-major arrays by name (x, xi1 / xhat, rho, alpha)."""
        return {name: state.Z[rows].T.copy() for name, rows in self.layout.items()}


class NoncollaborativeKernel(_KernelBase):
    """Plant (agent-g-noise) with protocol (protocol): state x_i, xi_hat_1i and rho_i.

    Published samples: y_i. Within a step zeta_i(t) = d_i y_i(t) - sum_j a_ij y_j(t_k).
    With xs = d_i x_i and V = [xs; xi_hat_1], everything linear in the protocol is one map:
    xi_hat, P xi_hat, B~^T P xi_hat and the linear part of xi_hat_1' are rows of W V - c,
    where c collects the held neighbour sums (once per step).
    """

    kind = "noncollaborative"

    def __init__(self, design, rho0: float = 0.0, hold: str = "zero"):
        super().__init__(design.model, hold)
        self.design = design
        n, m, p = self.n, self.m, self.p
        n1, p1 = design.n1, design.p1
        self.n1, self.p1, self.d, self.rho0 = n1, p1, design.d, float(rho0)
        TC = design.T @ design.model.C
        T1C, T2C = TC[:p1], TC[p1:]
        # xi_hat = [xi1; zeta2] with zeta = T (C xs - s): G V - [0; T2 s]
        G = np.zeros((n, n + n1))
        G[:n1, n:] = np.eye(n1)
        G[n1:, :n] = T2C
        H1C1 = design.H1 @ design.C1
        xi1_lin = np.hstack([design.A12 @ T2C - design.H1 @ T1C, design.A11 + H1C1])
        zeta_rows = np.hstack([design.model.C, np.zeros((p, n1))])  # zeta = C xs - s
        W = np.vstack([zeta_rows, G, design.P @ G, design.BtP @ G, xi1_lin])
        self.W = LinearMap(W)
        # the same rows applied to the held sums: c = Wc s (zeta: s itself; the rest via T s)
        Gc = np.zeros((n, p))
        Gc[n1:, p1:] = np.eye(m)
        xi1_c = np.hstack([-design.H1, design.A12])  # acts on T s = [T1 s; T2 s]
        via_T = np.vstack([Gc, design.P @ Gc, design.BtP @ Gc, xi1_c]) @ design.T
        self.Wc = LinearMap(np.vstack([np.eye(p), via_T]))
        self.rows = {
            "zeta": slice(0, p),
            "xi_hat": slice(p, p + n),
            "Pxi": slice(p + n, p + 2 * n),
            "g": slice(p + 2 * n, p + 2 * n + m),
            "xi1_dot": slice(p + 2 * n + m, p + 2 * n + m + n1),
        }
        self.AB = LinearMap(np.hstack([design.model.A, design.model.B, design.model.E]))
        self.layout = {"x": slice(0, n), "xi1": slice(n, n + n1), "rho": slice(n + n1, n + n1 + 1)}
        self.rho_row = n + n1

    def initial_state(self, x0: np.ndarray) -> AgentState:
        """x_i(0) = x0 (k, n), xi_hat_1i(0) = 0, rho_i(0) = rho0."""
        x0 = np.asarray(x0, float)
        k = x0.shape[0]
        Z = np.vstack([x0.T, np.zeros((self.n1, k)), np.full((1, k), self.rho0)])
        return AgentState(np.ascontiguousarray(Z))

    def _field(self, state, degree, sums, rate_sums=None) -> _Field:
        n, n1 = self.n, self.n1
        held = self.Wc(_sums_T(sums, "y"))  # once a step
        slope = None if rate_sums is None else self.Wc(_sums_T(rate_sums, "y"))
        rows, W, AB, d = self.rows, self.W, self.AB, self.d

        def signals(Z, tau=0.0):
            # V = [xs; xi_hat_1] passed as its rows (LinearMap reads V[j]: no concatenation)
            L = W([*(degree * Z[:n]), *Z[n : n + n1]])
            L -= _held(held, slope, tau)
            level = colsum(L[rows["xi_hat"]] * L[rows["Pxi"]])  # xi_hat^T P xi_hat
            return L, level

        def rates(Z, w, sig):
            L, level = sig
            g = L[rows["g"]]  # B~^T P xi_hat
            dZ = np.empty(Z.shape)
            u = -Z[n + n1] * g  # u_i = -rho_i B~^T P xi_hat_i
            AB([*Z[:n], *u, *w], out=dZ[:n])  # x_i' = A x + B u + E w
            dZ[n : n + n1] = L[rows["xi1_dot"]]
            dZ[n + n1] = np.where(level >= d, colsum(g * g), 0.0)  # (protocol): rho_i'
            return dZ

        return _Field(signals, rates)

    def _telemetry(self, state: AgentState, signals) -> dict:
        """Logged at t_k (agent-major): zeta_i, ||zeta_i||, rho_i, xi_hat_i^T P xi_hat_i."""
        L, level = signals
        zeta = L[self.rows["zeta"]]
        return {"zeta": zeta.T.copy(), "zeta_norm": colnorm(zeta), "rho": self.rho(state),
                "level": level}


class CollaborativeKernel(_KernelBase):
    """Plant with protocol (protocol2.1)-(protocol2.4): state x_i, x_hat_i, rho_i, alpha_i.

    Published samples: y_i and x_hat_i. The feedback gain K_i = alpha_i B^T P_alpha_i of
    (protocol2.4) is refreshed at each step boundary from alpha_i(t_k), only for the agents
    whose alpha_i moved, and held within the step like the neighbours' samples.
    """

    kind = "collaborative"
    exchanged = ("y", "xhat")

    def __init__(self, design, hold: str = "zero"):
        super().__init__(design.model, hold)
        self.design = design
        model = design.model
        n, p = self.n, self.p
        self.d = design.d
        self.Bt = model.B.T.copy()
        self.solver = design.p_alpha_solver()
        self.dims = {"y": p, "xhat": n}
        self._P0 = self.solver.cold(design.alpha0) if design.alpha0 > 0 else None
        # [zeta; C zeta~; e~] = [[C, 0], [0, C], [-C, C]] [xs; xhat_s]
        #                       - [s_y; C s_x; C s_x - s_y]
        zero_pn, zero_pp = np.zeros((p, n)), np.zeros((p, p))
        self.E_map = LinearMap(np.block([[model.C, zero_pn], [zero_pn, model.C],
                                         [-model.C, model.C]]))
        self.E_held = LinearMap(np.block([[np.eye(p), np.zeros((p, n))], [zero_pp, model.C],
                                          [-np.eye(p), model.C]]))
        self.QCt = LinearMap(design.QCt)
        self.A_map = LinearMap(model.A)
        self.B_map = LinearMap(model.B)
        self.AE = LinearMap(np.hstack([model.A, model.E]))
        # Theorem 2a: the plant state is x~ = [x; x_p] with the precompensator state last
        self.n_p = 0 if design.precompensator is None else design.precompensator.n_p
        self.layout = {
            "x": slice(0, n),
            "xhat": slice(n, 2 * n),
            "rho": slice(2 * n, 2 * n + 1),
            "alpha": slice(2 * n + 1, 2 * n + 2),
        }
        self.rho_row, self.alpha_row = 2 * n, 2 * n + 1

    def initial_state(self, x0: np.ndarray) -> AgentState:
        """x_i(0) = x0, x_hat_i(0) = 0, rho_i(0) = rho0, alpha_i(0) = alpha0.

        With Theorem 2a's precompensator the plant state is x~ = [x; x_p] and x0 gives x
        alone: the precompensator starts at x_p(0) = 0.
        """
        x0 = np.asarray(x0, float)
        n = self.n
        if x0.shape[1] != n:
            x0 = np.hstack([x0, np.zeros((x0.shape[0], n - x0.shape[1]))])
        k = x0.shape[0]
        Z = np.vstack(
            [
                x0.T,
                np.zeros((n, k)),
                np.full((1, k), self.design.rho0),
                np.full((1, k), self.design.alpha0),
            ]
        )
        extra = {
            "gain_alpha": np.full(k, np.nan),
            "P": np.full((k, n, n), np.nan),
            "K": np.zeros((self.m, n, k)),
        }
        return self.prepare(AgentState(np.ascontiguousarray(Z), extra))

    def alpha(self, state: AgentState) -> np.ndarray:
        return state.Z[self.alpha_row].copy()

    def _rates_of(self, dZ: np.ndarray) -> dict:
        out = super()._rates_of(dZ)
        out["xhat"] = dZ[self.layout["xhat"]].T.copy()
        return out

    def _base_extra(self, extra: dict) -> dict:
        return {name: value for name, value in extra.items() if name != "K_rate"}

    def _own_rates(self, state: AgentState, dZ: np.ndarray) -> dict:
        """Hold first: K_i' = alpha_i' B^T (P_alpha + alpha dP_alpha/dalpha) at t_k+1, so that
        the gain is extrapolated over the step like the neighbours' samples (held, the gain
        alone would leave the scheme first order while alpha_i moves). Differentiating (are)
        in alpha: F^T P' + P' F = P B B^T P, F = A_eps - alpha B B^T P_alpha, one batched
        Lyapunov solve for the agents whose alpha_i moves (exact per agent, as ``refine``)."""
        alpha, alpha_dot = state.Z[self.alpha_row], dZ[self.alpha_row]
        K_rate = np.zeros_like(state.extra["K"])
        moving = np.flatnonzero((alpha_dot != 0.0) & (alpha > 0))
        if moving.size:
            P = state.extra["P"][moving]
            a3 = alpha[moving][:, None, None]
            dP = self.solver.d_alpha(alpha[moving], P)
            rate = alpha_dot[moving][:, None, None] * batch_matmul(self.Bt, P + a3 * dP)
            K_rate[:, :, moving] = np.transpose(rate, (1, 2, 0))
        return {"K_rate": K_rate}

    def outputs(self, state: AgentState) -> dict:
        """What the agent publishes at t_k: y_i = C x_i and x_hat_i (agent-major)."""
        out = super().outputs(state)
        out["xhat"] = state.Z[self.layout["xhat"]].T.copy()
        return out

    def gains(self, alpha: np.ndarray, P_prev: np.ndarray):
        """P_alpha and K = alpha B^T P_alpha for a batch, warm-started from P_prev (k, n, n).

        alpha = 0 gives K = 0 (u_i = 0) and keeps P_prev; an agent without a previous P_alpha
        (nan) starts from scipy's solve, the one for alpha0 being shared by all agents.
        """
        P = P_prev.copy()
        positive = np.flatnonzero(alpha > 0)
        warm = [i for i in positive if np.isfinite(P[i, 0, 0])]
        for i in positive:
            if not np.isfinite(P[i, 0, 0]):
                same = self._P0 is not None and alpha[i] == self.design.alpha0
                P[i] = self._P0 if same else self.solver.cold(float(alpha[i]))
        if warm:
            warm = np.array(warm)
            P[warm] = self.solver.refine(alpha[warm], P[warm])
        K = np.zeros((alpha.shape[0], self.m, self.n))
        if positive.size:
            K[positive] = alpha[positive][:, None, None] * batch_matmul(self.Bt, P[positive])
        return P, K

    def prepare(self, state: AgentState) -> AgentState:
        """Refresh P_alpha_i and K_i where alpha_i moved since the last refresh."""
        alpha = state.Z[self.alpha_row]
        stale = np.flatnonzero(~(state.extra["gain_alpha"] == alpha))
        if stale.size == 0:
            return state
        extra = {name: value.copy() for name, value in state.extra.items()}
        P, K = self.gains(alpha[stale], extra["P"][stale])
        extra["P"][stale] = P
        extra["K"][:, :, stale] = np.transpose(K, (1, 2, 0))
        extra["gain_alpha"][stale] = alpha[stale]
        return AgentState(state.Z, extra)

    def with_gain_at(self, state: AgentState, alpha: np.ndarray) -> AgentState:
        """The state with K evaluated at the given alpha (continuous engine; not held)."""
        P, K = self.gains(np.maximum(alpha, 0.0), state.extra["P"])
        extra = dict(state.extra)
        extra["P"], extra["K"] = P, np.transpose(K, (1, 2, 0)).copy()
        return AgentState(state.Z, extra)

    def _field(self, state, degree, sums, rate_sums=None) -> _Field:
        n = self.n
        s_y, s_x = _sums_T(sums, "y"), _sums_T(sums, "xhat")
        held_e = self.E_held(np.concatenate([s_y, s_x]))  # once a step
        slope_e = slope_x = None
        if rate_sums is not None:  # hold first: the same maps of the rates' sums
            slope_x = _sums_T(rate_sums, "xhat")
            slope_e = self.E_held(np.concatenate([_sums_T(rate_sums, "y"), slope_x]))
        K = state.extra["K"]  # (m, n, k), held within the step (hold first: extrapolated)
        K_rate = state.extra.get("K_rate") if rate_sums is not None else None
        p, d = self.p, self.d
        E_map, QCt, A_map, B_map, AE = self.E_map, self.QCt, self.A_map, self.B_map, self.AE

        def signals(Z, tau=0.0):
            xhat_s = degree * Z[n : 2 * n]
            L = E_map(np.concatenate([degree * Z[:n], xhat_s])) - _held(held_e, slope_e, tau)
            return L, xhat_s, _held(s_x, slope_x, tau), _held(K, K_rate, tau)

        def rates(Z, w, sig):
            L, xhat_s, s_x_tau, K = sig
            x, xhat = Z[:n], Z[n : 2 * n]
            c_zeta_tilde, e_tilde = L[p : 2 * p], L[2 * p :]
            v = xhat + (xhat_s - s_x_tau)  # x_hat_i + zeta~_i
            u = K[:, 0] * v[0]  # K_i v_i, summed over the state components in order
            for j in range(1, n):
                u = u + K[:, j] * v[j]
            u = -u  # (protocol2.4): u_i = -alpha_i B^T P_alpha_i (x_hat_i + zeta~_i)
            Bu = B_map(u)
            xhat_dot = A_map(xhat) + Bu - Z[2 * n] * QCt(e_tilde)  # (protocol2.1)
            ee = colsum(e_tilde * e_tilde)
            rho_dot = np.where(ee >= d, ee, 0.0)  # (protocol2.2)
            cc = colsum(c_zeta_tilde * c_zeta_tilde)
            alpha_dot = np.where(cc >= 1.0, 1.0, np.where(cc >= d, cc, 0.0))  # (protocol2.3)
            x_dot = AE(np.concatenate([x, w])) + Bu
            return np.concatenate([x_dot, xhat_dot, rho_dot[None], alpha_dot[None]])

        return _Field(signals, rates)

    def _telemetry(self, state: AgentState, signals) -> dict:
        """Logged at t_k: zeta_i, ||zeta_i||, ||C zeta~_i||, ||e~_i||, rho_i, alpha_i, and the
        precompensator state x_p,i of Theorem 2a when there is one."""
        L = signals[0]
        p = self.p
        zeta = L[:p]
        out = {"zeta": zeta.T.copy(), "zeta_norm": colnorm(zeta),
               "czeta_tilde_norm": colnorm(L[p : 2 * p]), "e_tilde_norm": colnorm(L[2 * p :]),
               "rho": self.rho(state), "alpha": self.alpha(state)}
        if self.n_p:
            out["xp"] = state.Z[self.n - self.n_p : self.n].T.copy()
        return out


def make_kernel(design, rho0: float = 0.0, hold: str = "zero"):
    """The kernel for a synthesized design (either protocol), with ``simulation.hold``."""
    if design.kind == "noncollaborative":
        return NoncollaborativeKernel(design, rho0=rho0, hold=hold)
    return CollaborativeKernel(design, hold=hold)
