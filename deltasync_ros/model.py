"""Structural properties of the agent model x' = A x + B u + E w, y = C x.

These are the checks behind Assumptions 1 and 2 of the paper: stabilizability, detectability,
invertibility, relative degree, invariant zeros (minimum phase), uniform rank and Im E in Im B.
The zero structure (zeros, normal rank, infinite-zero orders, Kronecker indices) comes from
SLICOT through slycot; the PBH tests are ours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from deltasync_ros.errors import ModelError

# Tolerance convention
# --------------------
# A rank decision on a matrix M counts the singular values above
#     RANK_TOLERANCE_FACTOR * max(M.shape) * eps * scale,
# where ``scale`` is sigma_max(M) unless a function says otherwise: the PBH tests use the norm of
# [A B] (or [A; C]); the zeros, normal rank and uniform rank the norm of the whole data
# [[A, B], [C, D]] (D = 0 for the agent model), passed to SLICOT as its relative tolerance; the
# rank of C B the product ||C|| ||B||. The
# factor is a safety margin over numpy's ``max(M.shape) * eps * sigma_max(M)`` for the rounding
# accumulated in transformed data, products and computed eigenvalues.
EPS = float(np.finfo(np.float64).eps)
RANK_TOLERANCE_FACTOR = 1e3
# An eigenvalue or an invariant zero counts as (marginally) unstable when
# Re >= -STABILITY_RTOL * scale, with the same ``scale`` as the rank decision it belongs to.
STABILITY_RTOL = 1e-9
# Computed eigenvalues closer than CLUSTER_FACTOR * eps**(1/k) * ||A|| are grouped and the PBH
# test is repeated at the mean of each group (k = 2..n): the perturbation of a defective
# eigenvalue of index k is of order eps**(1/k), the mean of its group of order eps.
CLUSTER_FACTOR = 100.0


def rank_tolerance(M: np.ndarray, scale: float | None = None) -> float:
    """Return the absolute tolerance of a rank decision on ``M``.

    Parameters
    ----------
    M : ndarray, shape (r, c)
        The matrix whose rank is decided (real or complex).
    scale : float, optional
        The norm the tolerance is relative to; ``sigma_max(M)`` when omitted.

    Returns
    -------
    float
        ``RANK_TOLERANCE_FACTOR * max(r, c) * eps * scale``.
    """
    M = np.asarray(M)
    if scale is None:
        scale = _norm2(M)
    return RANK_TOLERANCE_FACTOR * max(M.shape, default=0) * EPS * float(scale)


def numerical_rank(M: np.ndarray, rtol: float | None = None, scale: float | None = None) -> int:
    """Return the numerical rank of ``M``: its number of singular values above a tolerance.

    Parameters
    ----------
    M : array_like, shape (r, c)
        A real or complex matrix.
    rtol : float, optional
        Relative tolerance; the default is ``RANK_TOLERANCE_FACTOR * max(r, c) * eps``.
    scale : float, optional
        The norm ``rtol`` is relative to; ``sigma_max(M)`` when omitted. Pass the norm of the
        data ``M`` was computed from when ``M`` itself may be pure rounding error.

    Returns
    -------
    int
        The number of singular values strictly greater than ``rtol * scale``.
    """
    M = np.atleast_2d(np.asarray(M))
    if M.size == 0:
        return 0
    singular_values = scipy.linalg.svdvals(M)
    if scale is None:
        scale = singular_values[0]
    if rtol is None:
        tolerance = rank_tolerance(M, scale)
    else:
        tolerance = float(rtol) * float(scale)
    return int(np.count_nonzero(singular_values > tolerance))


@dataclass(frozen=True, eq=False)
class AgentModel:
    """The agent model x' = A x + B u + E w, y = C x, with read-only float64 matrices.

    Build it with :meth:`from_matrices`; direct construction validates the same way.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix.
    C : array_like, shape (p, n)
        Output matrix.
    E : array_like, shape (n, q)
        Disturbance matrix.

    Raises
    ------
    ModelError
        If a matrix is not a 2-D array of finite real numbers or the shapes are inconsistent.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    E: np.ndarray

    def __post_init__(self) -> None:
        A, B, C = _validate_system(self.A, self.B, self.C)
        E = _validate_columns_matrix("E", self.E, A.shape[0], "q")
        for name, value in (("A", A), ("B", B), ("C", C), ("E", E)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def from_matrices(cls, A, B, C, E=None) -> AgentModel:
        """Build and validate an agent model from lists of rows or arrays.

        Parameters
        ----------
        A, B, C : array_like
            State (n, n), input (n, m) and output (p, n) matrices, n, m, p >= 1.
        E : array_like, optional
            Disturbance matrix (n, q), q >= 1; defaults to ``B``.

        Returns
        -------
        AgentModel
            A model holding read-only float64 copies of the matrices.

        Raises
        ------
        ModelError
            If a matrix is not a 2-D array of finite real numbers or the shapes are
            inconsistent; the one-line message names the matrix.
        """
        return cls(A, B, C, B if E is None else E)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    @property
    def q(self) -> int:
        """Number of disturbance channels."""
        return self.E.shape[1]


def is_controllable(A, B) -> bool:
    """Return whether (A, B) is controllable (PBH test at every eigenvalue of A).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)

    Returns
    -------
    bool
        Whether rank [A - lambda I, B] = n for every eigenvalue lambda of A, the tolerance
        relative to ||[A B]||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B = _validate_pair(A, B)
    return _pbh_full_rank(A, B, unstable_only=False)


def is_stabilizable(A, B) -> bool:
    """Return whether (A, B) is stabilizable (PBH test at the eigenvalues with Re >= -tol).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)

    Returns
    -------
    bool
        Whether rank [A - lambda I, B] = n for every eigenvalue lambda of A with
        Re lambda >= -STABILITY_RTOL * ||[A B]||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B = _validate_pair(A, B)
    return _pbh_full_rank(A, B, unstable_only=True)


def is_observable(A, C) -> bool:
    """Return whether (C, A) is observable (PBH test at every eigenvalue of A).

    Parameters
    ----------
    A : array_like, shape (n, n)
    C : array_like, shape (p, n)

    Returns
    -------
    bool
        Whether rank [A - lambda I; C] = n for every eigenvalue lambda of A, the tolerance
        relative to ||[A; C]||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A = _validate_state_matrix(A)
    C = _validate_rows_matrix("C", C, A.shape[0], "p")
    return _pbh_full_rank(A.T, C.T, unstable_only=False)


def is_detectable(A, C) -> bool:
    """Return whether (C, A) is detectable (PBH test at the eigenvalues with Re >= -tol).

    Parameters
    ----------
    A : array_like, shape (n, n)
    C : array_like, shape (p, n)

    Returns
    -------
    bool
        Whether rank [A - lambda I; C] = n for every eigenvalue lambda of A with
        Re lambda >= -STABILITY_RTOL * ||[A; C]||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A = _validate_state_matrix(A)
    C = _validate_rows_matrix("C", C, A.shape[0], "p")
    return _pbh_full_rank(A.T, C.T, unstable_only=True)


@dataclass(frozen=True)
class SystemStructure:
    """The zero structure of (A, B, C, D), as SLICOT's AG08BD computes it.

    Attributes
    ----------
    invariant_zeros : tuple of complex
        The finite invariant zeros with multiplicity, sorted by real then imaginary part.
    normal_rank : int
        The normal rank of G(s) = C (sI - A)^{-1} B + D.
    infinite_zero_orders : tuple of int
        The orders of the infinite zeros of G, ascending (one entry per infinite zero; an
        order-k infinite zero is an infinite elementary divisor of degree k + 1 of the system
        pencil). Empty for D of full rank or G = 0.
    right_kronecker_indices, left_kronecker_indices : tuple of int
        The column and row minimal indices of the system pencil (the singular part).
    """

    invariant_zeros: tuple[complex, ...]
    normal_rank: int
    infinite_zero_orders: tuple[int, ...]
    right_kronecker_indices: tuple[int, ...]
    left_kronecker_indices: tuple[int, ...]


def system_structure(A, B, C, D=None) -> SystemStructure:
    """Return the zero structure of (A, B, C, D) from SLICOT (slycot) AG08BD.

    AG08BD (Varga's algorithm for the system pencil [[A - s E, B], [C, D]], here E = I)
    separates the pencil by orthogonal transformations into its finite, infinite and singular
    parts: a regular pencil (Af, Ef) whose generalized eigenvalues are the invariant zeros, the
    normal rank of the pencil (n + rank G), the degrees of its infinite elementary divisors and
    the Kronecker indices. Rank decisions use the relative tolerance
    ``RANK_TOLERANCE_FACTOR * max(n + p, n + m) * eps`` (AG08BD scales it by the norms of the
    data). The older AB08ND of the same library is not used: slycot 0.7.1's AB08ND reports
    normal rank 1 for diag(1/(s+1), 1/s^2) in any state coordinates (a test keeps that case).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    SystemStructure

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B, C, D = _validate_system_with_feedthrough(A, B, C, D)
    return _structure(A, B, C, D)


def _structure(A, B, C, D) -> SystemStructure:
    from slycot import ag08bd

    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    tol = RANK_TOLERANCE_FACTOR * max(n + p, n + m) * EPS
    Af, Ef, pencil_rank, _, infz, kronr, _, kronl = ag08bd(
        n, n, m, p, np.array(A, order="F"), np.eye(n, order="F"), np.array(B, order="F"),
        np.array(C, order="F"), np.array(D, order="F"), equil="N", tol=tol,
    )
    if Af.size:
        zeros = scipy.linalg.eigvals(Af, Ef)
    else:
        zeros = np.zeros(0, dtype=complex)
    orders = []
    for degree, count in enumerate(np.asarray(infz, int), start=1):
        orders.extend([degree] * int(count))
    return SystemStructure(
        invariant_zeros=tuple(complex(z) for z in np.sort_complex(zeros.astype(complex))),
        normal_rank=int(pencil_rank) - n,
        infinite_zero_orders=tuple(orders),
        right_kronecker_indices=tuple(int(k) for k in kronr),
        left_kronecker_indices=tuple(int(k) for k in kronl),
    )


def invariant_zeros(A, B, C, D=None) -> np.ndarray:
    """Return the finite invariant zeros of (A, B, C, D).

    The invariant zeros are the finite s where the Rosenbrock system matrix
    R(s) = [[A - s I, B], [C, D]] loses rank below its normal rank, counted with multiplicity.
    They are the generalized eigenvalues of the regular pencil that SLICOT AG08BD extracts
    from R(s) by orthogonal transformations (:func:`system_structure`). A plain generalized
    eigenvalue solve on R(s) itself is not used: the infinite eigenvalues of a system of
    relative degree k form Jordan blocks of size k + 1, which rounding turns into spurious
    finite "zeros" of size eps**(-1/(k+1)).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    ndarray of complex, shape (k,)
        The zeros sorted by real part, then imaginary part.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    zeros = system_structure(A, B, C, D).invariant_zeros
    return np.array(zeros, dtype=complex).reshape(-1)


def normal_rank_transfer(A, B, C, D=None) -> int:
    """Return the normal rank of G(s) = C (sI - A)^{-1} B + D.

    It is the normal rank of the system pencil R(s) = [[A - sI, B], [C, D]] minus n, as
    SLICOT AG08BD determines it (:func:`system_structure`).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    int
        The normal rank, between 0 and min(p, m).

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    return system_structure(A, B, C, D).normal_rank


def infinite_zero_orders(A, B, C) -> tuple[int, ...]:
    """Return the orders q_1 <= ... <= q_r of the infinite zeros of (A, B, C) (D = 0).

    For D = 0 there is one infinite zero per unit of normal rank, of order >= 1: for a square
    invertible system these are the relative degrees of the input channels once they are
    decoupled (the lengths of the integrator chains of the special coordinate basis).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)

    Returns
    -------
    tuple of int
        Ascending; empty when G is identically zero.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    return system_structure(A, B, C).infinite_zero_orders


def unstable_zeros(A, B, C, D=None) -> np.ndarray:
    """Return the invariant zeros with Re z >= -STABILITY_RTOL * ||[[A, B], [C, D]]||.

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    ndarray of complex
        The unstable or marginal zeros, sorted as by :func:`invariant_zeros`.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B, C, D = _validate_system_with_feedthrough(A, B, C, D)
    zeros = invariant_zeros(A, B, C, D)
    margin = STABILITY_RTOL * _norm2(np.block([[A, B], [C, D]]))
    return zeros[zeros.real >= -margin]


def is_minimum_phase(A, B, C, D=None) -> bool:
    """Return whether every invariant zero has Re z < -STABILITY_RTOL * ||[[A, B], [C, D]]||.

    A system without finite invariant zeros is minimum-phase.

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    bool

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    return unstable_zeros(A, B, C, D).size == 0


def has_relative_degree_one(B, C) -> bool:
    """Return whether C B has full column rank m (relative degree one, D = 0).

    Parameters
    ----------
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)

    Returns
    -------
    bool
        Whether rank(C B) = m, the tolerance relative to ||C|| ||B||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    B = _as_matrix("B", B)
    n = B.shape[0]
    B = _validate_columns_matrix("B", B, n, "m")
    C = _validate_rows_matrix("C", C, n, "p")
    product = C @ B
    return numerical_rank(product, scale=_norm2(C) * _norm2(B)) == B.shape[1]


def is_left_invertible(A, B, C, D=None) -> bool:
    """Return whether G(s) = C (sI - A)^{-1} B + D has normal rank m (left-invertible).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    bool

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B, C, D = _validate_system_with_feedthrough(A, B, C, D)
    return normal_rank_transfer(A, B, C, D) == B.shape[1]


def is_right_invertible(A, B, C, D=None) -> bool:
    """Return whether G(s) = C (sI - A)^{-1} B + D has normal rank p (right-invertible).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)
    D : array_like, shape (p, m), optional
        Feedthrough; zero when omitted.

    Returns
    -------
    bool

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    A, B, C, D = _validate_system_with_feedthrough(A, B, C, D)
    return normal_rank_transfer(A, B, C, D) == C.shape[0]


def uniform_rank_order(A, B, C) -> int | None:
    """Return the order k of the infinite zeros of (A, B, C) when they all have the same order.

    That is the k >= 1 with C A^j B = 0 for j < k - 1 and rank(C A^{k-1} B) equal to the normal
    rank of G(s) = C (sI - A)^{-1} B (k <= n). It is read off the infinite zero structure of
    :func:`system_structure` rather than from the Markov parameters, whose size relative to
    ||C|| ||A||^j ||B|| collapses in badly scaled coordinates: the system has uniform rank k
    when all of its normal-rank-many infinite zeros have order k.

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)

    Returns
    -------
    int or None
        The order k, or None when the orders differ or G is identically zero.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    return _uniform_order(system_structure(A, B, C))


def _uniform_order(structure: SystemStructure) -> int | None:
    orders = structure.infinite_zero_orders
    if structure.normal_rank == 0 or len(set(orders)) != 1:
        return None
    if len(orders) != structure.normal_rank:
        return None
    return orders[0]


def is_uniform_rank(A, B, C) -> bool:
    """Return whether all infinite zeros of (A, B, C) have the same order (uniform rank).

    Parameters
    ----------
    A : array_like, shape (n, n)
    B : array_like, shape (n, m)
    C : array_like, shape (p, n)

    Returns
    -------
    bool
        Whether :func:`uniform_rank_order` finds an order; False when G is identically zero.

    Raises
    ------
    ModelError
        If the matrices are not finite or their shapes are inconsistent.
    """
    return uniform_rank_order(A, B, C) is not None


def image_contained(E, B) -> bool:
    """Return whether Im E is contained in Im B, i.e. rank [B E] = rank B.

    Parameters
    ----------
    E : array_like, shape (n, q)
    B : array_like, shape (n, m)

    Returns
    -------
    bool
        Both ranks use the same tolerance, relative to ||[B E]||.

    Raises
    ------
    ModelError
        If the matrices are not finite or their row counts differ.
    """
    B = _as_matrix("B", B)
    n = B.shape[0]
    B = _validate_columns_matrix("B", B, n, "m")
    E = _validate_columns_matrix("E", E, n, "q")
    stacked = np.hstack([B, E])
    scale = _norm2(stacked)
    rtol = RANK_TOLERANCE_FACTOR * max(stacked.shape) * EPS
    return numerical_rank(stacked, rtol, scale) == numerical_rank(B, rtol, scale)


@dataclass(frozen=True)
class StructuralReport:
    """The structural properties of an agent model that Assumptions 1 and 2 refer to."""

    stabilizable: bool
    detectable: bool
    controllable: bool
    observable: bool
    left_invertible: bool
    right_invertible: bool
    relative_degree_one: bool
    minimum_phase: bool
    uniform_rank: bool
    im_E_in_im_B: bool
    invariant_zeros: tuple[complex, ...]
    uniform_rank_order: int | None


def analyze(model: AgentModel) -> StructuralReport:
    """Compute every structural property of an agent model.

    Parameters
    ----------
    model : AgentModel
        The agent model (D = 0).

    Returns
    -------
    StructuralReport
        The properties, with the invariant zeros sorted as by :func:`invariant_zeros`.
    """
    A, B, C, E = model.A, model.B, model.C, model.E
    structure = _structure(A, B, C, np.zeros((model.p, model.m)))
    zeros = np.array(structure.invariant_zeros, dtype=complex).reshape(-1)
    margin = STABILITY_RTOL * _norm2(np.block([[A, B], [C, np.zeros((model.p, model.m))]]))
    rank = structure.normal_rank
    order = _uniform_order(structure)
    return StructuralReport(
        stabilizable=is_stabilizable(A, B),
        detectable=is_detectable(A, C),
        controllable=is_controllable(A, B),
        observable=is_observable(A, C),
        left_invertible=rank == model.m,
        right_invertible=rank == model.p,
        relative_degree_one=has_relative_degree_one(B, C),
        minimum_phase=bool(np.all(zeros.real < -margin)),
        uniform_rank=order is not None,
        im_E_in_im_B=image_contained(E, B),
        invariant_zeros=tuple(complex(z) for z in zeros),
        uniform_rank_order=order,
    )


# ---------------------------------------------------------------------------------------------
# PBH tests


def _pbh_full_rank(A: np.ndarray, B: np.ndarray, unstable_only: bool) -> bool:
    """Return whether rank [A - lambda I, B] = n at the PBH test points of A."""
    n = A.shape[0]
    scale = _norm2(np.hstack([A, B]))
    tolerance = RANK_TOLERANCE_FACTOR * (n + B.shape[1]) * EPS * scale
    eigenvalues = scipy.linalg.eigvals(A)
    points = np.concatenate([eigenvalues, _cluster_means(eigenvalues, _norm2(A))])
    if unstable_only:
        points = points[points.real >= -STABILITY_RTOL * scale]
    identity = np.eye(n)
    for value in points:
        singular_values = scipy.linalg.svdvals(np.hstack([A - value * identity, B]))
        if singular_values[n - 1] <= tolerance:
            return False
    return True


def _cluster_means(values: np.ndarray, scale: float) -> np.ndarray:
    """Return the means of the groups of close values, for group radii eps**(1/k), k = 2..len."""
    count = values.size
    distances = np.abs(values[:, None] - values[None, :])
    means = []
    for index in range(2, count + 1):
        reach = distances <= CLUSTER_FACTOR * EPS ** (1.0 / index) * scale
        for _ in range(int(np.ceil(np.log2(count)))):
            reach = (reach.astype(int) @ reach.astype(int)) > 0
        for group in np.unique(reach, axis=0):
            if np.count_nonzero(group) > 1:
                means.append(values[group].mean())
    return np.asarray(means, dtype=complex)


# ---------------------------------------------------------------------------------------------
# Validation


def _norm2(M: np.ndarray) -> float:
    """Return the spectral norm of M, 0 for an empty matrix."""
    return float(scipy.linalg.svdvals(M)[0]) if M.size else 0.0


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(int(k)) for k in shape) + ")"


def _as_matrix(name: str, value) -> np.ndarray:
    """Return a float64 2-D copy of ``value`` with finite entries, or raise ModelError."""
    try:
        raw = np.asarray(value)
    except ValueError as exc:
        raise ModelError(
            f"{name}: expected a 2-D array of real numbers, found ragged rows"
        ) from exc
    if np.iscomplexobj(raw):
        raise ModelError(f"{name}: expected real entries, found complex ones")
    try:
        array = np.array(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(
            f"{name}: expected a 2-D array of real numbers, found entries of type {raw.dtype}"
        ) from exc
    if array.ndim != 2:
        raise ModelError(
            f"{name}: expected a 2-D array, found {array.ndim}-D shape "
            f"{_shape_text(array.shape)}"
        )
    bad = np.argwhere(~np.isfinite(array))
    if bad.size:
        index = tuple(int(k) for k in bad[0])
        raise ModelError(
            f"{name}: expected finite entries, found {array[index]} at {_shape_text(index)}"
        )
    return array


def _validate_state_matrix(A) -> np.ndarray:
    A = _as_matrix("A", A)
    if A.shape[0] != A.shape[1] or A.shape[0] < 1:
        raise ModelError(
            f"A: expected shape (n, n) with n >= 1, found {_shape_text(A.shape)}"
        )
    return A


def _validate_columns_matrix(name: str, value, n: int, width: str) -> np.ndarray:
    """Validate an (n, width) matrix such as B or E."""
    M = _as_matrix(name, value)
    if M.shape[0] != n:
        raise ModelError(
            f"{name}: expected shape ({n}, any), found {_shape_text(M.shape)}"
        )
    if M.shape[1] < 1:
        raise ModelError(
            f"{name}: expected shape ({n}, {width}) with {width} >= 1, found "
            f"{_shape_text(M.shape)}"
        )
    return M


def _validate_rows_matrix(name: str, value, n: int, height: str) -> np.ndarray:
    """Validate a (height, n) matrix such as C."""
    M = _as_matrix(name, value)
    if M.shape[1] != n:
        raise ModelError(
            f"{name}: expected shape (any, {n}), found {_shape_text(M.shape)}"
        )
    if M.shape[0] < 1:
        raise ModelError(
            f"{name}: expected shape ({height}, {n}) with {height} >= 1, found "
            f"{_shape_text(M.shape)}"
        )
    return M


def _validate_pair(A, B) -> tuple[np.ndarray, np.ndarray]:
    A = _validate_state_matrix(A)
    return A, _validate_columns_matrix("B", B, A.shape[0], "m")


def _validate_system(A, B, C) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    A, B = _validate_pair(A, B)
    return A, B, _validate_rows_matrix("C", C, A.shape[0], "p")


def _validate_system_with_feedthrough(A, B, C, D):
    A, B, C = _validate_system(A, B, C)
    shape = (C.shape[0], B.shape[1])
    if D is None:
        return A, B, C, np.zeros(shape)
    D = _as_matrix("D", D)
    if D.shape != shape:
        raise ModelError(
            f"D: expected shape {_shape_text(shape)}, found {_shape_text(D.shape)}"
        )
    return A, B, C, D
