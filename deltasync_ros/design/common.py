"""Pieces shared by both syntheses: tolerances, rank helpers and the d <-> delta margin."""

from __future__ import annotations

import numpy as np

# Given a target delta, d is chosen so that the guaranteed level is this fraction of it: the
# theorems hold for every d strictly inside the bound, and 10 % keeps clear of the boundary.
DELTA_SAFETY = 0.9


def relative_tol(*matrices: np.ndarray) -> float:
    """Tolerance for identities among the given matrices: 1e-9 relative to their largest norm."""
    scale = max([1.0] + [float(np.linalg.norm(M, 2)) for M in matrices if M.size])
    return 1e-9 * scale


def max_real_eig(M: np.ndarray) -> float:
    """Largest real part of the eigenvalues of M (-inf for an empty matrix)."""
    if M.size == 0:
        return float("-inf")
    return float(np.max(np.linalg.eigvals(M).real))


def is_hurwitz(M: np.ndarray) -> bool:
    """True if all eigenvalues of M are in the open left half plane (or M is empty)."""
    return max_real_eig(M) < 0


def null_space_rows(M: np.ndarray, rank: int) -> np.ndarray:
    """Orthonormal rows spanning the left null space of M (M has the given rank)."""
    U, _, _ = np.linalg.svd(M, full_matrices=True)
    return U[:, rank:].T.copy()


def as_list(M) -> list:
    """A matrix (or scalar) as JSON-ready nested lists of floats."""
    return np.asarray(M, dtype=float).tolist()
