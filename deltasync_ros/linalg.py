"""Batch-exact small linear algebra for the per-agent step.

Every product is a fixed-order sum of elementwise float64 operations, which round alike for 1
and 121 agents (BLAS ``@`` may reorder sums by operand size). Hot-path arrays are component-major,
(dim, k) for k agents.
"""

from __future__ import annotations

import numpy as np


class LinearMap:
    """y = M v for component-major batches v of shape (c, k), summed in a fixed column order.

    Columns of M that are exactly zero are skipped (adding 0 * v_j changes no bit but the sign
    of a zero); each kept column is stored as an (r, 1) array, so one product is two ufuncs.
    """

    def __init__(self, M: np.ndarray):
        M = np.asarray(M, dtype=np.float64)
        self.shape = M.shape
        self.columns = [(j, M[:, j : j + 1].copy()) for j in range(M.shape[1]) if np.any(M[:, j])]

    def __call__(self, v: np.ndarray) -> np.ndarray:
        if not self.columns:
            return np.zeros((self.shape[0], v.shape[1]))
        j, col = self.columns[0]
        out = col * v[j]  # a fresh array, so accumulating in place is safe (same rounding)
        for j, col in self.columns[1:]:
            out += col * v[j]
        return out


def matvec(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Agent-major ``x @ M.T``: ``out[b] = sum_j M[:, j] x[b, j]`` in column order (k, r)."""
    columns = M.shape[1]
    if columns == 0:
        return np.zeros((x.shape[0], M.shape[0]))
    out = x[:, 0:1] * M[:, 0]
    for j in range(1, columns):
        out = out + x[:, j : j + 1] * M[:, j]
    return out


def batch_matmul(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Return ``X[b] @ Y[b]`` for batches (k, r, s) and (k, s, c), summed in a fixed order.

    Either operand may be a single 2-D matrix, broadcast over the batch.
    """
    if X.ndim == 2:
        X = X[None]
    if Y.ndim == 2:
        Y = Y[None]
    out = X[:, :, 0:1] * Y[:, 0:1, :]
    for j in range(1, X.shape[2]):
        out = out + X[:, :, j : j + 1] * Y[:, j : j + 1, :]
    return out


def colsum(v: np.ndarray) -> np.ndarray:
    """Sum over the component axis of a (c, k) array, rows added in order 0, 1, ..."""
    if v.shape[0] == 0:
        return np.zeros(v.shape[1])
    out = v[0]
    for r in range(1, v.shape[0]):
        out = out + v[r]
    return out


def colnorm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm of every agent's vector in a (c, k) array (shape (k,))."""
    return np.sqrt(colsum(v * v))
