"""Batch-exact small linear algebra for the per-agent step.

Every product is a fixed-order sum of elementwise float64 operations, which round alike for 1
and 121 agents (BLAS ``@`` may reorder sums by operand size). Hot-path arrays are component-major,
(dim, k) for k agents.
"""

from __future__ import annotations

import numpy as np


class LinearMap:
    """y = M v for component-major batches v of shape (c, k), summed in a fixed column order.

    Row r of y is the sum of M[r, j] v_j over the nonzero entries of row r, in increasing j,
    each term one elementwise product (none for an entry 1.0, whose product is v_j itself, or
    -1.0, added as a subtraction) and one addition, and a row equal to an earlier one is copied
    from it: the same operations for 1 and 1000 agents, so the same bits. Skipping the
    zero entries (adding 0 * v_j changes no bit but the sign of an exact zero, or a 0 * inf)
    keeps the sums as they were with every column of M, and halves the work of the sparse
    maps of the protocols.
    """

    def __init__(self, M: np.ndarray):
        M = np.asarray(M, dtype=np.float64)
        self.shape = M.shape
        self.columns = [(j, M[:, j : j + 1].copy()) for j in range(M.shape[1]) if np.any(M[:, j])]
        self.rows = []  # per row: ("copy", an earlier identical row) or its nonzero entries
        for r in range(M.shape[0]):
            entries = [(j, float(M[r, j])) for j in range(M.shape[1]) if M[r, j] != 0.0]
            same = [s for s in range(r) if entries and self.rows[s] == entries]
            self.rows.append(entries if not same else ("copy", same[0]))

    def __call__(self, v, out: np.ndarray | None = None) -> np.ndarray:
        """M v. ``v`` is a (c, k) array or any sequence of c rows of shape (k,) (so that a
        caller can pass the rows of several arrays without concatenating them); ``out``, an
        (r, k) array to write into (rows of the same trailing shape: any batch shape works)."""
        shape = np.shape(v[0])  # (k,), or whatever trailing shape the batch has
        if out is None:
            out = np.empty((self.shape[0],) + shape)
        term = None
        for r, entries in enumerate(self.rows):
            row = out[r]
            if not entries:
                row[...] = 0.0
                continue
            if entries[0] == "copy":  # the same entries as an earlier row: the same bits
                row[...] = out[entries[1]]
                continue
            j, c = entries[0]
            if c == 1.0:
                row[...] = v[j]
            else:
                np.multiply(v[j], c, out=row)
            for j, c in entries[1:]:
                if c == 1.0:
                    row += v[j]
                elif c == -1.0:  # a + (-1) v is a - v, bit for bit
                    row -= v[j]
                else:
                    if term is None:
                        term = np.empty(shape)
                    row += np.multiply(v[j], c, out=term)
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
