"""The zero structure from SLICOT (slycot AG08BD), checked against independent references.

The references: the hand-written Emami-Naeini-Van Dooren deflation (deflation_reference.py),
exact integer Markov parameters, and systems built in the special coordinate basis, where the
infinite-zero orders are the chain lengths by construction.
"""

import numpy as np
import pytest
import scipy.linalg
import slycot
from deflation_reference import reference_structure
from systems import (
    assumption1_system,
    assumption1_violation,
    assumption2_system,
    assumption2_violation,
    nonuniform_rank_system,
)
from test_model import assert_same_zeros

from deltasync_ros.model import (
    infinite_zero_orders,
    system_structure,
    uniform_rank_order,
)

BANK = (
    [assumption1_system(seed) for seed in range(20)]
    + [assumption2_system(seed) for seed in range(24)]
    + [assumption1_violation(seed, item) for seed in range(3)
       for item in ("stabilizable", "detectable", "relative_degree_one", "minimum_phase")]
    + [assumption2_violation(seed, item) for seed in range(3)
       for item in ("stabilizable", "observable", "right_invertible", "minimum_phase",
                    "uniform_rank")]
    + [nonuniform_rank_system(seed) for seed in range(20)]
)


@pytest.mark.parametrize("index", range(len(BANK)))
def test_slycot_agrees_with_the_deflation_on_the_random_banks(index):
    model = BANK[index]
    structure = system_structure(model.A, model.B, model.C)
    zeros, normal_rank, order = reference_structure(model.A, model.B, model.C)
    assert structure.normal_rank == normal_rank
    assert uniform_rank_order(model.A, model.B, model.C) == order
    assert_same_zeros(structure.invariant_zeros, zeros, rtol=1e-6)
    assert sum(structure.infinite_zero_orders) + len(zeros) + sum(
        structure.right_kronecker_indices) + sum(structure.left_kronecker_indices) == model.n


def _chains(orders, rng):
    """A square system of decoupled integrator chains with random couplings at the ends."""
    n, m = sum(orders), len(orders)
    A, B, C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
    start = 0
    for k, q in enumerate(orders):
        A[start:start + q - 1, start + 1:start + q] = np.eye(q - 1)
        A[start + q - 1] = rng.standard_normal(n)
        B[start + q - 1, k] = 1.0
        C[k, start] = 1.0
        start += q
    T = rng.standard_normal((n, n)) + 3 * np.eye(n)
    return T @ A @ np.linalg.inv(T), T @ B, C @ np.linalg.inv(T)


@pytest.mark.parametrize("orders", [(1, 2), (1, 3), (2, 3), (1, 1, 2), (1, 2, 3), (2, 2, 4)])
def test_infinite_zero_orders_are_the_chain_lengths(orders):
    A, B, C = _chains(orders, np.random.default_rng(sum(orders)))
    assert infinite_zero_orders(A, B, C) == orders
    assert system_structure(A, B, C).invariant_zeros == ()
    assert uniform_rank_order(A, B, C) is None


def test_kronecker_indices_of_a_wide_and_a_tall_system():
    # y = x1 + x2 with x_k' = u_k: one right (column) index 0; the dual has a left index 0
    A, B, C = np.zeros((2, 2)), np.eye(2), np.array([[1.0, 1.0]])
    wide = system_structure(A, B, C)
    assert wide.normal_rank == 1 and wide.infinite_zero_orders == (1,)
    assert wide.right_kronecker_indices == (1,) and wide.left_kronecker_indices == ()
    tall = system_structure(A.T, C.T, B.T)
    assert tall.left_kronecker_indices == (1,) and tall.right_kronecker_indices == ()


def test_slycot_ab08nd_gets_the_normal_rank_of_mixed_channels_wrong():
    """Why AG08BD and not AB08ND: diag(1/(s+1), 1/s^2) has normal rank 2.

    slycot 0.7.1's AB08ND returns rank 1 for it, in every orthogonal state coordinates tried;
    AG08BD (the engine) and the deflation agree on 2. If this test fails, AB08ND was fixed.
    """
    A = np.array([[-1.0, 0, 0], [0, 0, 1], [0, 0, 0]])
    B = np.array([[1.0, 0], [0, 0], [0, 1]])
    C = np.array([[1.0, 0, 0], [0, 1, 0]])
    Q = scipy.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    A, B, C = Q @ A @ Q.T, Q @ B, C @ Q.T
    rank_ab08nd = slycot.ab08nd(3, 2, 2, A.copy(), B.copy(), C.copy(), np.zeros((2, 2)))[1]
    assert rank_ab08nd == 1
    assert system_structure(A, B, C).normal_rank == 2 == reference_structure(A, B, C)[1]
    assert infinite_zero_orders(A, B, C) == (1, 2)
