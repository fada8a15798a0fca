"""Box (protocol): the paper's example 1 to the printed digits, random valid and invalid agents."""

import numpy as np
import pytest
from systems import assumption1_system, assumption1_violation

from deltasync_ros.design.common import DELTA_SAFETY, is_hurwitz
from deltasync_ros.design.noncollaborative import synthesize_noncollaborative
from deltasync_ros.errors import AssumptionError, DesignError
from deltasync_ros.model import AgentModel

PAPER = "config/paper/noncollab_vicsek_n5.yaml"

# Section 5.1 as printed (4 decimals)
A_TILDE = [[0, 0, 1, 1], [-1, -2, 1, 2], [0, -1, 0, 1], [-1, 0, 1, 0]]
B_TILDE = [[0], [0], [0], [1]]
C_TILDE = [[1, 0, 0, 0], [0, 0, 0, 1]]
E_TILDE = [[0], [0], [0], [1]]
P_PRINTED = [
    [3.0498, -0.7942, 2.0169, 0.8943],
    [-0.7942, 0.9875, -1.7544, -0.7475],
    [2.0169, -1.7544, 4.8899, 2.5890],
    [0.8943, -0.7475, 2.5890, 2.2308],
]
PBBP_PRINTED = [
    [0.7998, -0.6685, 2.3154, 1.9950],
    [-0.6685, 0.5588, -1.9353, -1.6676],
    [2.3154, -1.9353, 6.7030, 5.7756],
    [1.9950, -1.6676, 5.7756, 4.9766],
]
BTP_PRINTED = [[0.8943, -0.7475, 2.5890, 2.2308]]
A11_PRINTED = [[0, 0, 1], [-1, -2, 1], [0, -1, 0]]  # (protocol-example)
A12_PRINTED = [[1], [2], [1]]


@pytest.fixture(scope="module")
def paper_design(load_paper):
    return load_paper("noncollab_vicsek_n5")[1]


def test_paper_example_matrices_to_printed_digits(paper_design):
    d = paper_design
    half_ulp = 0.5e-4 + 1e-12  # printed with 4 decimals
    for name, got, want in [
        ("A_tilde", d.A_tilde, A_TILDE),
        ("B_tilde", d.B_tilde, B_TILDE),
        ("C_tilde", d.C_tilde, C_TILDE),
        ("E_tilde", d.E_tilde, E_TILDE),
        ("P", d.P, P_PRINTED),
        ("P B B^T P", d.PBBtP, PBBP_PRINTED),
        ("B^T P", d.BtP, BTP_PRINTED),
        ("A11", d.A11, A11_PRINTED),
        ("A12", d.A12, A12_PRINTED),
    ]:
        assert np.max(np.abs(np.asarray(got) - np.asarray(want, float))) <= half_ulp, name


def test_paper_example_observer_and_riccati(paper_design):
    d = paper_design
    poles = np.sort_complex(np.linalg.eigvals(d.A11 + d.H1 @ d.C1))
    assert np.allclose(poles, [-1 - 1j, -1, -1 + 1j])
    residual = (
        d.A_tilde.T @ d.P + d.P @ d.A_tilde - d.P @ d.B_tilde @ d.B_tilde.T @ d.P + np.eye(4)
    )
    assert np.max(np.abs(residual)) < 1e-12
    assert np.all(np.linalg.eigvalsh(d.P) > 0)


def test_paper_delta_from_d(paper_design):
    d = paper_design
    assert d.norm_CSinv == pytest.approx(1.0, abs=1e-12)
    assert d.delta == pytest.approx(np.sqrt(0.5 / np.linalg.eigvalsh(d.P)[0]), rel=1e-12)
    assert d.delta == pytest.approx(1.46734, abs=1e-5)


def test_delta_bound_is_tight_over_the_ellipsoid(paper_design):
    """max ||C S^-1 xi|| over xi^T P xi <= d is ||C S^-1 P^-1/2|| sqrt(d) <= delta."""
    d = paper_design
    w, V = np.linalg.eigh(d.P)
    P_inv_half = V @ np.diag(w**-0.5) @ V.T
    C_Sinv = d.model.C @ np.linalg.inv(d.S)
    worst = np.linalg.norm(C_Sinv @ P_inv_half, 2) * np.sqrt(d.d)
    assert worst <= d.delta * (1 + 1e-12)
    rng = np.random.default_rng(0)
    xi = rng.standard_normal((4, 2000))
    xi *= np.sqrt(d.d / np.einsum("ik,ij,jk->k", xi, d.P, xi))
    assert np.max(np.linalg.norm(C_Sinv @ xi, axis=0)) <= worst * (1 + 1e-12)


def test_delta_given_chooses_d_with_margin(paper_design):
    model = paper_design.model
    design = synthesize_noncollaborative(model, delta=1.0)
    assert design.delta == pytest.approx(DELTA_SAFETY * 1.0, rel=1e-12)
    assert design.delta_requested == 1.0
    assert design.d < design.lambda_min_P * (1.0 / design.norm_CSinv) ** 2


@pytest.mark.parametrize("seed", range(60))
def test_random_valid_agents(seed):
    model = assumption1_system(seed)
    design = synthesize_noncollaborative(model, d=0.3)
    n, m = model.n, model.m
    n1, p1 = n - m, model.p - m
    tol = 1e-8 * max(1.0, np.linalg.norm(design.S, 2) * np.linalg.norm(model.B, 2))
    SB = design.S @ model.B
    assert np.max(np.abs(SB[:n1]), initial=0.0) < tol
    assert np.linalg.matrix_rank(SB[n1:]) == m
    SE = design.S @ model.E
    assert np.max(np.abs(SE[:n1]), initial=0.0) < tol
    Ct = design.T @ model.C @ np.linalg.inv(design.S)
    assert np.allclose(Ct[p1:, n1:], np.eye(m), atol=1e-8)
    assert np.max(np.abs(Ct[:p1, n1:]), initial=0.0) < 1e-8
    assert np.max(np.abs(Ct[p1:, :n1]), initial=0.0) < 1e-8
    assert is_hurwitz(design.A11 + design.H1 @ design.C1)
    assert design.riccati_residual < 1e-9
    assert np.all(np.linalg.eigvalsh(design.P) > 0)
    assert all(design.assumptions.values())


FAMILIES = [
    ("stabilizable", "Assumption 1.1 (stabilizable)"),
    ("detectable", "Assumption 1.1 (detectable)"),
    ("im_E_in_im_B", "Assumption 1.2 (Im E in Im B)"),
    ("relative_degree_one", "Assumption 1.3 (relative degree one)"),
    ("minimum_phase", "Assumption 1.5 (minimum-phase)"),
]


@pytest.mark.parametrize("item,label", FAMILIES)
@pytest.mark.parametrize("seed", range(8))
def test_random_invalid_agents_are_refused_naming_the_assumption(item, label, seed):
    model = assumption1_violation(seed, item)
    with pytest.raises(AssumptionError) as info:
        synthesize_noncollaborative(model, d=0.5)
    assert info.value.assumption == label
    assert "\n" not in str(info.value)
    if item == "minimum_phase":
        assert "invariant zero at +0.7" in str(info.value)


def test_left_invertibility_is_implied_by_relative_degree_one():
    """Assumption 1.4 cannot fail alone: C B of full column rank gives normal rank m."""
    for seed in range(20):
        model = assumption1_violation(seed, "relative_degree_one")
        with pytest.raises(AssumptionError) as info:
            synthesize_noncollaborative(model, d=0.5)
        assert info.value.assumption.startswith("Assumption 1.3")


def test_non_minimum_phase_model_is_refused_naming_the_zero():
    # (s - 0.5) / ((s + 1)(s + 2)) with relative degree one in the y2 = x2 structure
    A = np.array([[0.5, 1.0], [1.0, -1.0]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, 1.0]])
    model = AgentModel.from_matrices(A, B, C, B)
    with pytest.raises(
        AssumptionError,
        match=r"^Assumption 1.5 \(minimum-phase\) fails: "
        r"invariant zero at \+0.5$",
    ):
        synthesize_noncollaborative(model, d=0.5)


def test_overrides_are_verified(paper_design):
    model = paper_design.model
    with pytest.raises(DesignError, match="protocol.S"):
        synthesize_noncollaborative(model, d=0.5, S=np.eye(4), T=np.eye(2))
    with pytest.raises(DesignError, match="protocol.H1: expected A11 \\+ H1 C1 Hurwitz"):
        synthesize_noncollaborative(
            model, d=0.5, S=paper_design.S, T=paper_design.T, H1=np.array([[1.0], [0.0], [1.0]])
        )
    singular = paper_design.S.copy()
    singular[3] = singular[1]
    with pytest.raises(DesignError, match="invertible"):
        synthesize_noncollaborative(model, d=0.5, S=singular, T=np.eye(2))


def test_default_transformations_match_paper_structure(paper_design):
    design = synthesize_noncollaborative(paper_design.model, d=0.5)
    assert design.delta == pytest.approx(
        design.norm_CSinv * np.sqrt(0.5 / design.lambda_min_P), rel=1e-12
    )
    assert design.riccati_residual < 1e-12
