"""Seeded random agent models with known structure, for the synthesis tests.

Every generator builds the system in coordinates where the property is evident, then hides it
behind random state and output transformations.
"""

from __future__ import annotations

import numpy as np

from deltasync_ros.model import AgentModel


def _hide(rng, A, B, C, E, output_mix=True):
    n, p = A.shape[0], C.shape[0]
    M = rng.standard_normal((n, n)) + 3 * np.eye(n)
    Minv = np.linalg.inv(M)
    To = rng.standard_normal((p, p)) + 3 * np.eye(p) if output_mix else np.eye(p)
    return AgentModel.from_matrices(M @ A @ Minv, M @ B, To @ C @ Minv, M @ E)


def _hurwitz(rng, size, margin=0.5):
    A = rng.standard_normal((size, size))
    shift = np.max(np.linalg.eigvals(A).real) + margin if size else 0.0
    return A - shift * np.eye(size)


def assumption1_system(seed: int) -> AgentModel:
    """A random agent satisfying Assumption 1 (relative degree one, minimum-phase, ...)."""
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 3))
    n = int(rng.integers(m + 1, m + 5))
    p = int(rng.integers(m, min(n, m + 2) + 1))
    n1, p1 = n - m, p - m
    if seed % 2:
        A11 = _hurwitz(rng, n1)  # stable zero dynamics whatever C1 is
    else:
        A11 = rng.standard_normal((n1, n1))  # unstable allowed: (C1, A11) observable
    A = np.block(
        [
            [A11, rng.standard_normal((n1, m))],
            [rng.standard_normal((m, n1)), rng.standard_normal((m, m))],
        ]
    )
    B = np.vstack([np.zeros((n1, m)), rng.standard_normal((m, m)) + 2 * np.eye(m)])
    C1 = rng.standard_normal((p1, n1))
    if seed % 2 == 0 and p1 == 0:
        A11 = _hurwitz(rng, n1)
        A[:n1, :n1] = A11
    C = np.block([[C1, np.zeros((p1, m))], [np.zeros((m, n1)), np.eye(m)]])
    q = int(rng.integers(1, 3))
    E = B @ rng.standard_normal((m, q))
    return _hide(rng, A, B, C, E)


def assumption1_violation(seed: int, item: str) -> AgentModel:
    """A random agent violating exactly the named item of Assumption 1 (and those after it)."""
    rng = np.random.default_rng(1000 + seed)
    base = assumption1_system(seed)
    A, B, C, E = (np.array(M) for M in (base.A, base.B, base.C, base.E))
    n, m, p = base.n, base.m, base.p
    if item == "stabilizable":  # an unstable mode that u cannot reach
        A = np.block([[A, np.zeros((n, 1))], [np.zeros((1, n)), np.ones((1, 1))]])
        B, E = np.vstack([B, np.zeros((1, m))]), np.vstack([E, np.zeros((1, E.shape[1]))])
        C = np.hstack([C, rng.standard_normal((p, 1))])
    elif item == "detectable":  # an unstable mode that y cannot see (it drives nothing)
        A = np.block([[A, np.zeros((n, 1))], [rng.standard_normal((1, n)), np.ones((1, 1))]])
        B = np.vstack([B, rng.standard_normal((1, m))])
        E = B @ rng.standard_normal((m, E.shape[1]))
        C = np.hstack([C, np.zeros((p, 1))])
    elif item == "im_E_in_im_B":
        E = rng.standard_normal((n, 1))
    elif item == "relative_degree_one":  # C B = 0: relative degree two
        C = rng.standard_normal((p, n)) @ (np.eye(n) - B @ np.linalg.pinv(B))
    elif item == "minimum_phase":  # an unstable mode of (C1, A11): an invariant zero at +0.7
        return _unstable_zero_system(rng, 0.7)
    else:
        raise ValueError(item)
    return AgentModel.from_matrices(A, B, C, E)


def _unstable_zero_system(rng, zero: float, with_y1: bool = True) -> AgentModel:
    m, n1 = 1, 3
    A11 = np.block([[_hurwitz(rng, 2), np.zeros((2, 1))], [np.zeros((1, 2)), np.array([[zero]])]])
    A = np.block(
        [
            [A11, rng.standard_normal((n1, m))],
            [rng.standard_normal((m, n1)), rng.standard_normal((m, m))],
        ]
    )
    B = np.vstack([np.zeros((n1, m)), [[1.5]]])
    C1 = np.hstack([rng.standard_normal((1, 2)), np.zeros((1, 1))])
    C = np.block([[C1, np.zeros((1, m))], [np.zeros((m, n1)), np.eye(m)]])
    if not with_y1:  # y = x2 only: square, order 1, zeros = eig(A11)
        C = C[1:]
    return _hide(rng, A, B, C, B.copy())


def assumption2_system(seed: int) -> AgentModel:
    """A random agent satisfying Assumption 2 with uniform rank (order 1, 2, or fat)."""
    rng = np.random.default_rng(5000 + seed)
    kind = seed % 3
    if kind == 0:  # square, order 1: y = x2, stable zero dynamics
        m = int(rng.integers(1, 3))
        n0 = int(rng.integers(1, 4))
        A = np.block(
            [
                [_hurwitz(rng, n0), rng.standard_normal((n0, m))],
                [rng.standard_normal((m, n0)), rng.standard_normal((m, m))],
            ]
        )
        B = np.vstack([np.zeros((n0, m)), rng.standard_normal((m, m)) + 2 * np.eye(m)])
        C = np.hstack([np.zeros((m, n0)), np.eye(m)])
    elif kind == 1:  # square, order 2: y = xi1, xi1' = xi2, xi2' = ... + u
        m = 1
        n0 = int(rng.integers(1, 3))
        n = n0 + 2 * m
        A = np.zeros((n, n))
        A[:n0, :n0] = _hurwitz(rng, n0)
        A[:n0, n0 : n0 + m] = rng.standard_normal((n0, m))
        A[n0 : n0 + m, n0 + m :] = np.eye(m)
        A[n0 + m :, :] = rng.standard_normal((m, n))
        B = np.vstack([np.zeros((n0 + m, m)), np.eye(m)])
        C = np.hstack([np.zeros((m, n0)), np.eye(m), np.zeros((m, m))])
    else:  # fat (p < m): generically no invariant zeros, CB of full row rank
        p = 1
        m = int(rng.integers(2, 4))
        n = int(rng.integers(2, 5))
        A, B, C = (
            rng.standard_normal((n, n)),
            rng.standard_normal((n, m)),
            rng.standard_normal((p, n)),
        )
    E = rng.standard_normal((A.shape[0], int(rng.integers(1, 3))))
    return _hide(rng, A, B, C, E)


def assumption2_violation(seed: int, item: str) -> AgentModel:
    """A random agent violating the named item of Assumption 2 (or uniform rank)."""
    rng = np.random.default_rng(9000 + seed)
    if item == "stabilizable":
        base = assumption2_system(3 * seed)
        A, B, C, E = (np.array(M) for M in (base.A, base.B, base.C, base.E))
        n, m, p = base.n, base.m, base.p
        A = np.block([[A, np.zeros((n, 1))], [np.zeros((1, n)), np.ones((1, 1))]])
        B, E = (
            np.vstack([B, np.zeros((1, m))]),
            np.vstack([E, rng.standard_normal((1, E.shape[1]))]),
        )
        C = np.hstack([C, rng.standard_normal((p, 1))])
        return AgentModel.from_matrices(A, B, C, E)
    if item == "observable":  # a stable but unobservable mode is enough to fail observability
        base = assumption2_system(3 * seed)
        A, B, C, E = (np.array(M) for M in (base.A, base.B, base.C, base.E))
        n, m, p = base.n, base.m, base.p
        A = np.block([[A, np.zeros((n, 1))], [rng.standard_normal((1, n)), -np.ones((1, 1))]])
        B = np.vstack([B, rng.standard_normal((1, m))])
        E = np.vstack([E, np.zeros((1, E.shape[1]))])
        C = np.hstack([C, np.zeros((p, 1))])
        return AgentModel.from_matrices(A, B, C, E)
    if item == "right_invertible":  # tall: more outputs than inputs
        n = int(rng.integers(3, 5))
        A, B, C = (
            rng.standard_normal((n, n)),
            rng.standard_normal((n, 1)),
            rng.standard_normal((2, n)),
        )
        return AgentModel.from_matrices(A, B, C, B.copy())
    if item == "minimum_phase":
        return _unstable_zero_system(rng, 0.5, with_y1=False)
    if item == "uniform_rank":  # two channels of relative degrees 1 and 2
        A = np.array([[0, 1, 0], [0, 0, 0], [0, 0, 0.0]]) + np.diag([-1.0, -2.0, -3.0])
        B = np.array([[0, 0], [1, 0], [0, 1.0]])
        C = np.array([[1, 0, 0], [0, 0, 1.0]])
        return _hide(rng, A, B, C, B.copy(), output_mix=False)
    raise ValueError(item)


def nonuniform_rank_system(seed: int) -> AgentModel:
    """A random agent satisfying Assumption 2 that is not uniform rank (Theorem 2a's case).

    Built in the special coordinate basis of a square invertible system and then hidden
    behind random state, input and output transformations: m = 2 or 3 integrator chains
    y_k = x_k1, x_k1' = x_k2, ..., x_kq' = u_k + F_k x with mixed lengths q (the infinite-zero
    orders), and zero dynamics x_a' = A_aa x_a + L y with A_aa Hurwitz (the invariant zeros).
    F couples every chain end to every state, including the ends of the other chains. A is
    unstable (random F), neutral (chains of pure integrators, F = 0 on them) or Hurwitz.
    """
    rng = np.random.default_rng(20000 + seed)
    m = 2 + seed % 2
    while True:
        orders = sorted(int(q) for q in rng.integers(1, 4, m))
        if len(set(orders)) > 1:
            break
    n_a = int(rng.integers(0, 3))
    n = n_a + sum(orders)
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    C = np.zeros((m, n))
    A[:n_a, :n_a] = _hurwitz(rng, n_a)
    starts = np.cumsum([n_a] + orders[:-1])
    for k, (start, q) in enumerate(zip(starts, orders, strict=True)):
        for j in range(q - 1):
            A[start + j, start + j + 1] = 1.0
        B[start + q - 1, k] = 1.0
        C[k, start] = 1.0
    kind = seed % 3
    ends = [start + q - 1 for start, q in zip(starts, orders, strict=True)]
    if kind == 0:  # random coupling of every chain end: A generically unstable
        A[ends, :] = rng.standard_normal((m, n))
    elif kind == 1:  # neutral: pure integrator chains, fed by the zero dynamics only
        A[ends, :n_a] = rng.standard_normal((m, n_a))
    else:  # chain ends damped: A Hurwitz with some coupling
        A[ends, :] = 0.3 * rng.standard_normal((m, n))
        for start, q in zip(starts, orders, strict=True):
            coefficients = np.poly(-np.arange(1.0, q + 1.0))[1:][::-1]
            A[start + q - 1, start:start + q] -= coefficients
    if n_a and kind != 1:  # (the neutral kind keeps A block triangular: eig 0 and A_aa)
        A[:n_a, n_a:] = rng.standard_normal((n_a, m)) @ C[:, n_a:]  # L y
    E = rng.standard_normal((n, int(rng.integers(1, 3))))
    model = _hide(rng, A, B, C, E)
    Gamma_i = rng.standard_normal((m, m)) + 3 * np.eye(m)
    return AgentModel.from_matrices(model.A, model.B @ Gamma_i, model.C, model.E)


def wide_nonuniform_rank_system(seed: int) -> AgentModel:
    """A random wide agent (p = 2 or 3 outputs, m = p + 1 inputs) that is not uniform rank.

    In the special coordinate basis of a right-invertible system: p integrator chains of mixed
    lengths as in ``nonuniform_rank_system`` (the infinite-zero orders), stable zero dynamics
    x_a, and one state x_c of the right-invertibility structure (a right Kronecker index 1):
    x_c' = a_c x_c + u_{p+1} + ..., which reaches the chain ends. x_c is not a zero: u_{p+1}
    moves it whatever y does. A is unstable, neutral or Hurwitz by the same rule, all hidden
    behind random state, input and output transformations.
    """
    rng = np.random.default_rng(40000 + seed)
    p = 2 + seed % 2
    m = p + 1
    while True:
        orders = sorted(int(q) for q in rng.integers(1, 4, p))
        if len(set(orders)) > 1:
            break
    n_a = int(rng.integers(0, 3))
    n = n_a + sum(orders) + 1
    c = n - 1  # the x_c state
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    C = np.zeros((p, n))
    A[:n_a, :n_a] = _hurwitz(rng, n_a)
    starts = np.cumsum([n_a] + orders[:-1])
    ends = [start + q - 1 for start, q in zip(starts, orders, strict=True)]
    for k, (start, q) in enumerate(zip(starts, orders, strict=True)):
        for j in range(q - 1):
            A[start + j, start + j + 1] = 1.0
        B[start + q - 1, k] = 1.0
        C[k, start] = 1.0
    B[c, p] = 1.0
    kind = seed % 3
    if kind == 0:  # random coupling of every chain end and of x_c: A generically unstable
        A[ends + [c], :] = rng.standard_normal((p + 1, n))
    elif kind == 1:  # neutral: pure integrator chains and x_c' = u_{p+1}, fed by x_a only
        A[ends + [c], :n_a] = rng.standard_normal((p + 1, n_a))
        A[ends, c] = rng.standard_normal(p)  # x_c reaches the chain ends (A stays nilpotent)
    else:  # chain ends damped, x_c stable: A Hurwitz with some coupling
        A[ends + [c], :] = 0.3 * rng.standard_normal((p + 1, n))
        for start, q in zip(starts, orders, strict=True):
            coefficients = np.poly(-np.arange(1.0, q + 1.0))[1:][::-1]
            A[start + q - 1, start:start + q] -= coefficients
        A[c, c] -= 1.0
    if n_a and kind != 1:
        A[:n_a, n_a:] = rng.standard_normal((n_a, p)) @ C[:, n_a:]  # L y
    E = rng.standard_normal((n, int(rng.integers(1, 3))))
    model = _hide(rng, A, B, C, E)
    Gamma_i = rng.standard_normal((m, m)) + 3 * np.eye(m)
    return AgentModel.from_matrices(model.A, model.B @ Gamma_i, model.C, model.E)
