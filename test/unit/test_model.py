"""Property tests of deltasync_ros.model on systems whose structure is known analytically.

Every property is checked both where it holds and where it fails; the random systems are
seeded so the whole file is deterministic.
"""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.signal

from deltasync_ros.errors import ModelError
from deltasync_ros.model import (
    AgentModel,
    StructuralReport,
    analyze,
    has_relative_degree_one,
    image_contained,
    invariant_zeros,
    is_controllable,
    is_detectable,
    is_left_invertible,
    is_minimum_phase,
    is_observable,
    is_right_invertible,
    is_stabilizable,
    is_uniform_rank,
    normal_rank_transfer,
    numerical_rank,
    rank_tolerance,
    uniform_rank_order,
    unstable_zeros,
)

# --------------------------------------------------------------------------------------------
# Analytic systems

DOUBLE_INTEGRATOR = ([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0]])

# Paper, example 1 (Assumption 1) and example 2 (Assumption 2).
EXAMPLE_1 = dict(
    A=[[0, 1, 1, 0], [-1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, -2]],
    B=[[0], [1], [0], [1]],
    C=[[1, 0, 0, 0], [0, 1, 0, 0]],
    E=[[0], [1], [0], [1]],
)
EXAMPLE_2 = dict(
    A=[[-1, 1, 0], [0, -2, 1], [0, 0, -3]],
    B=[[1], [1], [1]],
    C=[[1, 0, 1]],
    E=[[1], [0], [1]],
)
# G(s) = C (sI - A)^{-1} B = (2 s^2 + 9 s + 12) / ((s + 1)(s + 2)(s + 3)) for example 2.
EXAMPLE_2_ZEROS = [(-9 - 1j * np.sqrt(15)) / 4, (-9 + 1j * np.sqrt(15)) / 4]

# y1 = (s + 3) / ((s + 1)(s + 2)) u and y2 = y1 / (s + 4): common zero at -3.
TALL_WITH_ZERO = (
    [[0.0, 1.0, 0.0], [-2.0, -3.0, 0.0], [3.0, 1.0, -4.0]],
    [[0.0], [1.0], [0.0]],
    [[3.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
)


def siso_canonical(numerator, denominator):
    """Controllable canonical form of numerator / denominator (coefficients, highest first)."""
    denominator = np.asarray(denominator, float)
    numerator = np.asarray(numerator, float)
    n = denominator.size - 1
    A = np.zeros((n, n))
    A[:-1, 1:] = np.eye(n - 1)
    A[-1, :] = -denominator[::-1][:-1] / denominator[0]
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    C = np.zeros((1, n))
    C[0, : numerator.size] = numerator[::-1] / denominator[0]
    return A, B, C


def block_diagonal(*systems):
    """Parallel, decoupled composition of (A, B, C) systems."""
    A = scipy.linalg.block_diag(*[np.asarray(s[0], float) for s in systems])
    B = scipy.linalg.block_diag(*[np.asarray(s[1], float) for s in systems])
    C = scipy.linalg.block_diag(*[np.asarray(s[2], float) for s in systems])
    return A, B, C


def random_transformation(rng, n):
    """A random state transformation with a modest condition number."""
    while True:
        T = rng.standard_normal((n, n))
        if np.linalg.cond(T) < 50:
            return T


def transformed(system, T):
    A, B, C = (np.asarray(M, float) for M in system)
    T_inverse = np.linalg.inv(T)
    return T @ A @ T_inverse, T @ B, C @ T_inverse


def assert_same_zeros(actual, expected, rtol=1e-8, label=""):
    """Assert two multisets of complex numbers agree, each pair within rtol (1 + |z|)."""
    actual = np.asarray(actual, complex)
    expected = np.asarray(expected, complex)
    assert actual.shape == expected.shape, (label, actual, expected)
    if actual.size == 0:
        return
    distance = np.abs(actual[:, None] - expected[None, :])
    rows, columns = scipy.optimize.linear_sum_assignment(distance)
    error = distance[rows, columns] / (1.0 + np.abs(expected[columns]))
    assert np.all(error <= rtol), (label, actual, expected, error)


# --------------------------------------------------------------------------------------------
# AgentModel and validation


def test_from_matrices_converts_rows_to_read_only_float_arrays():
    model = AgentModel.from_matrices(**{k: EXAMPLE_1[k] for k in "ABC"})
    assert (model.n, model.m, model.p, model.q) == (4, 1, 2, 1)
    for matrix in (model.A, model.B, model.C, model.E):
        assert matrix.dtype == np.float64 and matrix.ndim == 2
        assert not matrix.flags.writeable
        with pytest.raises(ValueError):
            matrix[0, 0] = 7.0
    np.testing.assert_array_equal(model.E, model.B)  # E defaults to B


def test_from_matrices_copies_its_inputs():
    B = np.array([[0.0], [1.0]])
    model = AgentModel.from_matrices(DOUBLE_INTEGRATOR[0], B, DOUBLE_INTEGRATOR[2])
    B[1, 0] = 5.0
    assert model.B[1, 0] == 1.0 and model.E[1, 0] == 1.0
    assert B.flags.writeable


def test_agent_model_is_frozen_and_validates_direct_construction():
    model = AgentModel.from_matrices(**EXAMPLE_2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.A = np.eye(3)
    with pytest.raises(ModelError, match="^C: "):
        AgentModel(EXAMPLE_2["A"], EXAMPLE_2["B"], [[1, 0]], EXAMPLE_2["E"])


def test_model_error_message_matches_the_scenario_loader_style():
    with pytest.raises(ModelError) as info:
        AgentModel.from_matrices(EXAMPLE_1["A"], [[0], [1], [0]], EXAMPLE_1["C"])
    assert str(info.value) == "B: expected shape (4, any), found (3, 1)"
    assert isinstance(info.value, ValueError)


A2 = [[0.0, 1.0], [-1.0, 0.0]]
B2 = [[0.0], [1.0]]
C2 = [[1.0, 0.0]]


@pytest.mark.parametrize(
    "matrices, fragments",
    [
        ((A2, B2, C2, [[1.0]]), ["E: ", "expected shape (2, any)", "found (1, 1)"]),
        (([[0.0, 1.0, 2.0], [0.0, 0.0, 1.0]], B2, C2, None), ["A: ", "found (2, 3)"]),
        (([[]], [[]], [[]], None), ["A: ", "n >= 1", "found (1, 0)"]),
        ((A2, np.zeros((2, 0)), C2, None), ["B: ", "m >= 1", "found (2, 0)"]),
        ((A2, B2, [[1.0, 0.0, 0.0]], None), ["C: ", "expected shape (any, 2)", "(1, 3)"]),
        ((A2, B2, np.zeros((0, 2)), None), ["C: ", "p >= 1", "found (0, 2)"]),
        ((A2, [0.0, 1.0], C2, None), ["B: ", "2-D", "1-D"]),
        ((A2, B2, [[np.nan, 0.0]], None), ["C: expected finite entries", "nan", "(0, 0)"]),
        (([[0.0, np.inf], [0.0, 0.0]], B2, C2, None), ["A: expected finite entries", "inf"]),
        ((A2, B2, C2, [[1.0], [-np.inf]]), ["E: expected finite entries", "(1, 0)"]),
        ((A2, [[0.0], [1.0, 2.0]], C2, None), ["B: ", "ragged"]),
        ((A2, [["a"], ["b"]], C2, None), ["B: ", "real numbers"]),
        ((A2, [[1j], [0]], C2, None), ["B: ", "complex"]),
    ],
)
def test_model_errors_name_the_matrix_in_one_line(matrices, fragments):
    with pytest.raises(ModelError) as info:
        AgentModel.from_matrices(*matrices)
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


@pytest.mark.parametrize(
    "call, fragment",
    [
        (lambda: is_stabilizable(A2, [[1.0]]), "^B: "),
        (lambda: is_detectable(A2, [[1.0]]), "^C: "),
        (lambda: is_observable([[1.0, 2.0]], C2), "^A: "),
        (lambda: invariant_zeros(A2, B2, C2, [[0.0, 0.0]]), "^D: expected shape (1, 1)"),
        (lambda: normal_rank_transfer(A2, B2, [[np.nan, 1.0]]), "^C: "),
        (lambda: has_relative_degree_one(B2, [[1.0]]), "^C: "),
        (lambda: image_contained([[1.0]], B2), "^E: "),
        (lambda: uniform_rank_order(A2, B2, [[1.0, 2.0, 3.0]]), "^C: "),
    ],
)
def test_structural_functions_validate_their_arguments(call, fragment):
    with pytest.raises(ModelError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        call()


# --------------------------------------------------------------------------------------------
# Rank helper


def test_numerical_rank_counts_singular_values_above_the_relative_tolerance():
    assert numerical_rank(np.zeros((3, 2))) == 0
    assert numerical_rank(np.zeros((0, 3))) == 0
    assert numerical_rank(np.eye(3)) == 3
    assert numerical_rank([[1.0, 2.0], [2.0, 4.0]]) == 1
    assert numerical_rank([[1.0, 1j], [1j, -1.0]]) == 1
    assert numerical_rank(np.diag([1.0, 1e-20])) == 1
    assert numerical_rank(np.diag([1.0, 1e-6]), rtol=1e-3) == 1
    assert numerical_rank(np.diag([1.0, 1e-6]), rtol=1e-9) == 2


def test_numerical_rank_scale_judges_rounding_against_the_data():
    # Relative to itself a pure rounding residue has full rank; relative to its data it is 0.
    residue = np.array([[3e-17]])
    assert numerical_rank(residue) == 1
    assert numerical_rank(residue, scale=1.0) == 0
    assert rank_tolerance(np.eye(3)) == pytest.approx(rank_tolerance(np.zeros((3, 1)), 1.0))


# --------------------------------------------------------------------------------------------
# Controllability, stabilizability and their duals

UNSTABLE_SADDLE = np.diag([1.0, -1.0])


def test_uncontrollable_unstable_mode_is_not_stabilizable():
    assert not is_stabilizable(UNSTABLE_SADDLE, [[0.0], [1.0]])
    assert not is_controllable(UNSTABLE_SADDLE, [[0.0], [1.0]])


def test_uncontrollable_stable_mode_is_stabilizable_but_not_controllable():
    assert is_stabilizable(UNSTABLE_SADDLE, [[1.0], [0.0]])
    assert not is_controllable(UNSTABLE_SADDLE, [[1.0], [0.0]])


def test_input_reaching_both_modes_is_controllable():
    assert is_controllable(UNSTABLE_SADDLE, [[1.0], [1.0]])
    assert is_stabilizable(UNSTABLE_SADDLE, [[1.0], [1.0]])


def test_detectability_and_observability_are_the_duals():
    assert not is_detectable(UNSTABLE_SADDLE, [[0.0, 1.0]])
    assert not is_observable(UNSTABLE_SADDLE, [[0.0, 1.0]])
    assert is_detectable(UNSTABLE_SADDLE, [[1.0, 0.0]])
    assert not is_observable(UNSTABLE_SADDLE, [[1.0, 0.0]])
    assert is_observable(UNSTABLE_SADDLE, [[1.0, 1.0]])


def test_double_integrator_is_observable_from_position_only():
    A, B, C = DOUBLE_INTEGRATOR
    assert is_controllable(A, B) and is_stabilizable(A, B)
    assert is_observable(A, C) and is_detectable(A, C)
    assert not is_observable(A, [[0.0, 1.0]]) and not is_detectable(A, [[0.0, 1.0]])
    assert not is_stabilizable(A, [[1.0], [0.0]])


def test_marginal_uncontrollable_mode_is_not_stabilizable():
    A = np.diag([0.0, -1.0])  # the uncontrollable mode sits on the imaginary axis
    assert not is_stabilizable(A, [[0.0], [1.0]])
    assert is_stabilizable(A, [[1.0], [0.0]])


@pytest.mark.parametrize("seed", range(5))
def test_pbh_handles_a_defective_eigenvalue_in_random_coordinates(seed):
    # Rounding splits the double eigenvalue 0 of a Jordan block by ~1e-8; the PBH test must
    # still see that the input B = e1 does not reach the chain, nor the output e2^T see it.
    T = random_transformation(np.random.default_rng(seed), 2)
    A, B, C = transformed((DOUBLE_INTEGRATOR[0], [[1.0], [0.0]], [[0.0, 1.0]]), T)
    assert not is_controllable(A, B) and not is_stabilizable(A, B)
    assert not is_observable(A, C) and not is_detectable(A, C)
    A, B, C = transformed(DOUBLE_INTEGRATOR, T)
    assert is_controllable(A, B) and is_observable(A, C)


# --------------------------------------------------------------------------------------------
# Invariant zeros

NON_MINIMUM_PHASE_SISO = siso_canonical([1.0, -0.5], [1.0, 3.0, 2.0])  # (s - 0.5)/((s+1)(s+2))
MINIMUM_PHASE_SISO = siso_canonical([1.0, 0.5], [1.0, 3.0, 2.0])  # (s + 0.5)/((s+1)(s+2))


def test_siso_zero_in_the_right_half_plane_is_not_minimum_phase():
    assert_same_zeros(invariant_zeros(*NON_MINIMUM_PHASE_SISO), [0.5])
    assert_same_zeros(unstable_zeros(*NON_MINIMUM_PHASE_SISO), [0.5])
    assert not is_minimum_phase(*NON_MINIMUM_PHASE_SISO)


def test_siso_zero_in_the_left_half_plane_is_minimum_phase():
    assert_same_zeros(invariant_zeros(*MINIMUM_PHASE_SISO), [-0.5])
    assert unstable_zeros(*MINIMUM_PHASE_SISO).size == 0
    assert is_minimum_phase(*MINIMUM_PHASE_SISO)


def test_zero_at_the_origin_is_not_minimum_phase():
    system = siso_canonical([1.0, 0.0], [1.0, 3.0, 2.0])  # s / ((s+1)(s+2))
    assert_same_zeros(invariant_zeros(*system), [0.0])
    assert not is_minimum_phase(*system)


def test_double_integrator_has_no_zeros_and_is_minimum_phase():
    zeros = invariant_zeros(*DOUBLE_INTEGRATOR)
    assert zeros.shape == (0,) and zeros.dtype == complex
    assert is_minimum_phase(*DOUBLE_INTEGRATOR)


def test_multiple_zero_is_counted_with_multiplicity():
    system = siso_canonical([1.0, 2.0, 1.0], [1.0, 6.0, 12.0, 8.0])  # (s+1)^2/(s+2)^3
    assert_same_zeros(invariant_zeros(*system), [-1.0, -1.0], rtol=1e-6)


def test_feedthrough_moves_the_zero():
    # 1/(s+1) + 1 = (s+2)/(s+1)
    assert_same_zeros(invariant_zeros([[-1.0]], [[1.0]], [[1.0]], [[1.0]]), [-2.0])
    assert_same_zeros(invariant_zeros([[-1.0]], [[1.0]], [[1.0]]), [])


def test_input_decoupling_zero_is_an_invariant_zero():
    # The unstable mode 1 is not reached by the input, so R(s) drops rank at s = 1.
    system = (UNSTABLE_SADDLE, [[0.0], [1.0]], [[1.0, 1.0]])
    assert_same_zeros(invariant_zeros(*system), [1.0])
    assert not is_minimum_phase(*system)


def test_block_diagonal_square_system_collects_the_channel_zeros():
    second = siso_canonical([1.0, 4.0], [1.0, 4.0, 3.0])  # (s + 4)/((s + 1)(s + 3))
    system = block_diagonal(NON_MINIMUM_PHASE_SISO, second)
    assert_same_zeros(invariant_zeros(*system), [-4.0, 0.5])
    assert_same_zeros(unstable_zeros(*system), [0.5])


def test_tall_system_with_a_common_output_zero():
    assert_same_zeros(invariant_zeros(*TALL_WITH_ZERO), [-3.0])
    assert is_minimum_phase(*TALL_WITH_ZERO)
    assert is_left_invertible(*TALL_WITH_ZERO) and not is_right_invertible(*TALL_WITH_ZERO)


def test_tall_system_with_a_common_unstable_output_zero():
    # Same structure with the common factor (s - 2) in both outputs.
    A = [[0.0, 1.0, 0.0], [-2.0, -3.0, 0.0], [-2.0, 1.0, -4.0]]
    C = [[-2.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    assert_same_zeros(invariant_zeros(A, TALL_WITH_ZERO[1], C), [2.0])
    assert not is_minimum_phase(A, TALL_WITH_ZERO[1], C)


def test_tall_system_without_a_common_zero_has_none():
    # y1 = u/(s+1) and y2 = u/(s+2) share no zero.
    A, B, C = np.diag([-1.0, -2.0]), [[1.0], [1.0]], np.eye(2)
    assert invariant_zeros(A, B, C).size == 0
    # The sum y1 + y2 = (2s + 3) u/((s+1)(s+2)) has a zero, which the output y1 removes.
    assert_same_zeros(invariant_zeros(A, B, [[1.0, 1.0]]), [-1.5])
    assert invariant_zeros(A, B, [[1.0, 1.0], [1.0, 0.0]]).size == 0


def test_wide_system_zero_equals_that_of_the_dual():
    A, B, C = (np.asarray(M, float) for M in TALL_WITH_ZERO)
    assert_same_zeros(invariant_zeros(A.T, C.T, B.T), [-3.0])
    assert is_right_invertible(A.T, C.T, B.T) and not is_left_invertible(A.T, C.T, B.T)


def test_identically_zero_transfer_matrix():
    # Mode -1 is controllable but unobservable, mode -2 observable but uncontrollable: G = 0.
    system = (np.diag([-1.0, -2.0]), [[1.0], [0.0]], [[0.0, 1.0]])
    assert normal_rank_transfer(*system) == 0
    assert invariant_zeros(*system).size == 0
    assert not is_left_invertible(*system) and not is_right_invertible(*system)
    assert uniform_rank_order(*system) is None and not is_uniform_rank(*system)


@pytest.mark.parametrize("seed", range(20))
def test_siso_zeros_are_the_roots_of_the_numerator(seed):
    rng = np.random.default_rng(seed)
    n = 1 + seed % 6
    A, B, C = rng.standard_normal((n, n)), rng.standard_normal((n, 1)), rng.standard_normal((1, n))
    numerator = scipy.signal.ss2tf(A, B, C, np.zeros((1, 1)))[0][0]
    leading = np.argmax(np.abs(numerator) > 1e-9 * np.abs(numerator).max())
    expected = np.roots(numerator[leading:])
    assert expected.size == n - 1
    assert_same_zeros(invariant_zeros(A, B, C), expected, rtol=1e-8)


def _equivalent_systems(system, rng):
    """Systems with the same invariant zeros: coordinates, feedback, injection, I/O changes."""
    A, B, C = (np.asarray(M, float) for M in system)
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    F, K = rng.standard_normal((m, n)), rng.standard_normal((n, p))
    P, Q = random_transformation(rng, p), random_transformation(rng, m)
    return {
        "state transformation": transformed(system, random_transformation(rng, n)),
        "state feedback": (A + B @ F, B, C),
        "output injection": (A + K @ C, B, C),
        "input and output changes": (A, B @ Q, P @ C),
    }


@pytest.mark.parametrize("seed", range(4))
def test_zeros_of_random_square_systems_are_invariant(seed):
    rng = np.random.default_rng(100 + seed)
    system = rng.standard_normal((4, 4)), rng.standard_normal((4, 2)), rng.standard_normal((2, 4))
    zeros = invariant_zeros(*system)
    assert zeros.size == 2  # n - m zeros when C B is invertible
    for name, equivalent in _equivalent_systems(system, rng).items():
        assert_same_zeros(invariant_zeros(*equivalent), zeros, label=name)


@pytest.mark.parametrize("seed", range(4))
def test_zeros_of_non_square_systems_are_invariant(seed):
    rng = np.random.default_rng(200 + seed)
    A, B, C = (np.asarray(M, float) for M in TALL_WITH_ZERO)
    for system in ((A, B, C), (A.T, C.T, B.T)):
        for name, equivalent in _equivalent_systems(system, rng).items():
            assert_same_zeros(invariant_zeros(*equivalent), [-3.0], label=name)


@pytest.mark.parametrize("relative_degree", [1, 2, 3, 4, 5])
def test_high_relative_degree_in_random_coordinates_has_no_spurious_zeros(relative_degree):
    # (s + 1)(s + 2) / d(s) with deg d = relative_degree + 2; the infinite zeros must not
    # leak out as huge finite ones.
    n = relative_degree + 2
    denominator = np.poly(-np.arange(1.0, n + 1.0) / 2.0)
    system = siso_canonical([1.0, 3.0, 2.0], denominator)
    for seed in range(3):
        equivalent = transformed(system, random_transformation(np.random.default_rng(seed), n))
        assert_same_zeros(invariant_zeros(*equivalent), [-2.0, -1.0], rtol=1e-7)
        assert uniform_rank_order(*equivalent) == relative_degree
        assert has_relative_degree_one(equivalent[1], equivalent[2]) == (relative_degree == 1)


# --------------------------------------------------------------------------------------------
# Invertibility, relative degree and uniform rank

TWO_INPUTS_ONE_OUTPUT = (np.diag([-1.0, -2.0]), np.eye(2), [[1.0, 1.0]])
ONE_INPUT_TWO_OUTPUTS = (np.diag([-1.0, -2.0]), [[1.0], [1.0]], np.eye(2))
# diag(1/(s+1), 1/s^2): channel relative degrees 1 and 2.
MIXED_RELATIVE_DEGREES = block_diagonal(([[-1.0]], [[1.0]], [[1.0]]), DOUBLE_INTEGRATOR)


def test_two_inputs_one_output_is_right_but_not_left_invertible():
    assert normal_rank_transfer(*TWO_INPUTS_ONE_OUTPUT) == 1
    assert is_right_invertible(*TWO_INPUTS_ONE_OUTPUT)
    assert not is_left_invertible(*TWO_INPUTS_ONE_OUTPUT)


def test_one_input_two_outputs_is_left_but_not_right_invertible():
    assert normal_rank_transfer(*ONE_INPUT_TWO_OUTPUTS) == 1
    assert is_left_invertible(*ONE_INPUT_TWO_OUTPUTS)
    assert not is_right_invertible(*ONE_INPUT_TWO_OUTPUTS)


def test_rank_deficient_square_system_is_not_invertible():
    # Two outputs measuring the same state: G = [1; 1] [1 1] / (s + 1) has normal rank 1.
    system = ([[-1.0]], [[1.0, 1.0]], [[1.0], [1.0]])
    assert normal_rank_transfer(*system) == 1
    assert not is_left_invertible(*system) and not is_right_invertible(*system)
    assert uniform_rank_order(*system) == 1


def test_relative_degree_one_needs_full_column_rank_of_cb():
    assert has_relative_degree_one(MINIMUM_PHASE_SISO[1], MINIMUM_PHASE_SISO[2])
    assert not has_relative_degree_one(DOUBLE_INTEGRATOR[1], DOUBLE_INTEGRATOR[2])
    assert has_relative_degree_one(ONE_INPUT_TWO_OUTPUTS[1], ONE_INPUT_TWO_OUTPUTS[2])
    assert not has_relative_degree_one(TWO_INPUTS_ONE_OUTPUT[1], TWO_INPUTS_ONE_OUTPUT[2])
    assert not has_relative_degree_one(MIXED_RELATIVE_DEGREES[1], MIXED_RELATIVE_DEGREES[2])


def test_double_integrator_has_uniform_rank_two():
    assert uniform_rank_order(*DOUBLE_INTEGRATOR) == 2
    assert is_uniform_rank(*DOUBLE_INTEGRATOR)
    assert uniform_rank_order(*block_diagonal(DOUBLE_INTEGRATOR, DOUBLE_INTEGRATOR)) == 2


def test_mixed_relative_degrees_are_not_uniform_rank():
    assert normal_rank_transfer(*MIXED_RELATIVE_DEGREES) == 2
    assert uniform_rank_order(*MIXED_RELATIVE_DEGREES) is None
    assert not is_uniform_rank(*MIXED_RELATIVE_DEGREES)


def _markov_reference(A, B, C):
    """Normal rank and uniform rank order from exact integer Markov parameters.

    rank T_k - rank T_{k-1} of the block Toeplitz matrix of C A^j B counts the infinite zeros
    of order < k, which is the normal rank once k > n.
    """
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    markov = [C @ np.linalg.matrix_power(A, j) @ B for j in range(n + 1)]

    def toeplitz_rank(k):
        T = np.zeros((k * p, k * m), dtype=np.int64)
        for row in range(k):
            for column in range(row + 1):
                T[row * p:(row + 1) * p, column * m:(column + 1) * m] = markov[row - column]
        return np.linalg.matrix_rank(T.astype(float)) if k else 0

    normal_rank = toeplitz_rank(n + 1) - toeplitz_rank(n)
    order = None
    if normal_rank:
        first = next(j for j in range(n) if markov[j].any())
        if np.linalg.matrix_rank(markov[first].astype(float)) == normal_rank:
            order = first + 1
    return normal_rank, order


def test_normal_rank_and_uniform_rank_agree_with_markov_parameters():
    rng = np.random.default_rng(7)
    checked = 0
    while checked < 30:
        n, m, p = rng.integers(2, 6), rng.integers(1, 4), rng.integers(1, 4)
        A = rng.integers(-2, 3, (n, n))
        B = rng.integers(-1, 2, (n, m)) * (rng.random((n, m)) < 0.4)
        C = rng.integers(-1, 2, (p, n)) * (rng.random((p, n)) < 0.4)
        if not B.any(axis=0).all() or not C.any(axis=1).all():
            continue
        normal_rank, order = _markov_reference(A, B, C)
        assert normal_rank_transfer(A, B, C) == normal_rank, (A, B, C)
        assert uniform_rank_order(A, B, C) == order, (A, B, C)
        checked += 1


# --------------------------------------------------------------------------------------------
# Im E in Im B


def test_image_contained():
    B = [[1.0], [0.0], [1.0]]
    assert image_contained([[2.0], [0.0], [2.0]], B)
    assert image_contained(B, B)
    assert not image_contained([[1.0], [0.0], [0.0]], B)
    B2 = [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
    assert image_contained([[1.0, 2.0, 0.0], [-1.0, 3.0, 0.0], [0.0, 0.0, 0.0]], B2)
    assert not image_contained([[0.0], [0.0], [1.0]], B2)
    assert image_contained(np.zeros((3, 1)), B)


# --------------------------------------------------------------------------------------------
# The paper's example agents


def test_example_1_satisfies_assumption_1():
    report = analyze(AgentModel.from_matrices(**EXAMPLE_1))
    assert report.stabilizable and report.detectable
    assert report.im_E_in_im_B and report.relative_degree_one
    assert report.left_invertible and report.minimum_phase
    # No invariant zeros: C x = 0 forces x1 = x2 = 0, then x3 = u = x4 = 0.
    assert report.invariant_zeros == ()
    assert report.controllable and report.observable and not report.right_invertible
    assert report.uniform_rank and report.uniform_rank_order == 1


def test_example_2_satisfies_assumption_2():
    report = analyze(AgentModel.from_matrices(**EXAMPLE_2))
    assert report.stabilizable and report.observable
    assert report.right_invertible and report.minimum_phase and report.uniform_rank
    assert report.uniform_rank_order == 1
    assert_same_zeros(report.invariant_zeros, EXAMPLE_2_ZEROS, rtol=1e-12)
    assert report.controllable and report.detectable and report.left_invertible
    assert not report.im_E_in_im_B  # E = [1, 0, 1]^T is not a multiple of B = [1, 1, 1]^T


def test_report_holds_plain_python_values():
    report = analyze(AgentModel.from_matrices(*MIXED_RELATIVE_DEGREES))
    assert isinstance(report, StructuralReport)
    flags = dataclasses.asdict(report)
    zeros, order = flags.pop("invariant_zeros"), flags.pop("uniform_rank_order")
    assert all(type(value) is bool for value in flags.values())
    assert isinstance(zeros, tuple) and all(type(z) is complex for z in zeros)
    assert order is None and not report.uniform_rank and not report.relative_degree_one
    report = analyze(AgentModel.from_matrices(*NON_MINIMUM_PHASE_SISO))
    assert not report.minimum_phase and report.invariant_zeros == pytest.approx((0.5 + 0j,))
    assert type(report.invariant_zeros[0]) is complex
