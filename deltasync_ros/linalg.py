"""Batch-exact small linear algebra for the per-agent step.

Every product is a fixed-order sum of elementwise float64 operations, which round alike for 1
and 121 agents (BLAS ``@`` may reorder sums by operand size). Hot-path arrays are component-major,
(dim, k) for k agents.
"""

from __future__ import annotations

import math

import numpy as np

# A numpy call costs about as much as this many elementwise operations (a speed heuristic
# only: which way a LinearMap sums changes no bit, see LinearMap)
CALL_COST_ELEMENTS = 300


class LinearMap:
    """y = M v for component-major batches v of shape (c, k), summed in a fixed order.

    Row r of y is the sum of M[r, j] v_j over the nonzero entries of row r, in increasing j
    (adding 0 * v_j changes no bit of a finite sum but the sign of an exact zero), and every
    zero of the result is +0 (y + 0.0). Two ways compute exactly that, chosen by the batch size
    for speed: column by column over whole (r, k) arrays (few numpy calls: small batches, one
    agent node), or row by row over the nonzero entries only (an entry 1.0 is no product, -1.0
    a subtraction, and a row equal to an earlier one is copied from it: least arithmetic, for
    large batches). A partial sum that differs between the two only by the sign of a zero gives
    the same sum once a nonzero term is added, so for finite inputs both give the same bits:
    the same for 1 and 1000 agents. (A non-finite input, a diverged state, may leave a NaN
    where 0 * inf was skipped.)
    """

    def __init__(self, M: np.ndarray):
        M = np.asarray(M, dtype=np.float64)
        self.shape = M.shape
        self.columns = [(j, M[:, j : j + 1].copy()) for j in range(M.shape[1]) if np.any(M[:, j])]
        self.rows = []  # per row: ("copy", an earlier identical row) or its nonzero entries
        row_calls = 1  # numpy calls of the row way (the last: y + 0.0), each over k elements
        for r in range(M.shape[0]):
            entries = [(j, float(M[r, j])) for j in range(M.shape[1]) if M[r, j] != 0.0]
            same = [s for s in range(r) if entries and self.rows[s] == entries]
            self.rows.append(entries if not same else ("copy", same[0]))
            row_calls += 1 if same or not entries else 1 + sum(
                1 if c in (1.0, -1.0) else 2 for _, c in entries[1:])
        # the batch size from which the row way is the cheaper: the column way makes
        # 2 columns numpy calls over r k elements each
        rows = M.shape[0]
        col_calls = 2 * max(len(self.columns), 1)
        saved = col_calls * rows - (row_calls - 1 + rows)  # elements per agent
        self.row_batch = (math.inf if saved <= 0 else
                          max(row_calls - col_calls, 0) * CALL_COST_ELEMENTS / saved)

    def __call__(self, v, out: np.ndarray | None = None) -> np.ndarray:
        """M v. ``v`` is a (c, k) array or any sequence of c rows of shape (k,) (so that a
        caller can pass the rows of several arrays without concatenating them); ``out``, an
        (r, k) array to write into. Rows of any one trailing shape of one or more axes work in
        both ways, e.g. (k1, k2) with y of shape (r, k1, k2)."""
        shape = v[0].shape  # (k,), or whatever trailing shape the batch has
        if math.prod(shape) < self.row_batch:
            return self._by_columns(v, shape, out)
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
        out += 0.0  # -0 to +0, nothing else
        return out

    def _by_columns(self, v, shape, out):
        if not self.columns:
            if out is None:
                return np.zeros((self.shape[0],) + shape)
            out[...] = 0.0
            return out
        # each column (r, 1) broadcast against rows of shape (k,); (r, 1, 1) against (k1, k2)
        # (as (r, 1) it would pair r with k1: wrong, and silently so when r == k1)
        columns = self.columns if len(shape) == 1 else [
            (j, col.reshape((-1,) + (1,) * len(shape))) for j, col in self.columns]
        j, col = columns[0]
        out = np.multiply(col, v[j], out=out)  # a fresh array (or the caller's)
        for j, col in columns[1:]:
            out += col * v[j]
        out += 0.0  # -0 to +0, nothing else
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
