"""The continuous-time reference: P_alpha table, frozen-mode field, located switches, Radau."""

import numpy as np
import pytest

from deltasync_ros.cli.common import load_and_design
from deltasync_ros.design.riccati import care_residual
from deltasync_ros.run.continuous import (
    NetworkField,
    PAlphaTable,
    SparseJacobian,
    run_continuous,
)
from deltasync_ros.run.lockstep import RunSetup

NONCOLLAB = "config/paper/noncollab_vicsek_n5.yaml"
COLLAB = "config/paper/collab_vicsek_n5.yaml"


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def test_p_alpha_table_matches_the_exact_care_solution():
    _, design = load_and_design(COLLAB, "test")
    solver = design.p_alpha_solver()
    table = PAlphaTable(solver, 1.0)
    alphas = np.array([0.6, 0.99, 1.0, 1.37, 2.5, 8.0])
    P = table(alphas)
    for alpha, P_alpha in zip(alphas, P, strict=True):
        exact = solver.cold(float(alpha))
        assert _rel(P_alpha, exact) < 1e-9, alpha
        # the interpolant itself solves (are): a Riccati residual, not just a distance
        residual = care_residual(solver.A_eps, np.sqrt(alpha) * solver.B, solver.CtC, P_alpha)
        assert residual < 1e-8, alpha
    assert table.u[0] <= np.log(0.6) and table.u[-1] >= np.log(8.0)


@pytest.mark.parametrize("path", [NONCOLLAB, COLLAB])
def test_the_field_with_its_own_modes_is_the_kernels_field(path):
    """Frozen modes that the state itself implies give the kernel's right-hand side."""
    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, 1.0)
    rng = np.random.default_rng(3)
    Z = run.state0.Z + 0.5 * rng.standard_normal(run.state0.Z.shape)
    Z[:, :2] *= 1e-3  # two agents near consensus (their laws off), the others not
    Z[run.kernel.rho_row] = np.abs(Z[run.kernel.rho_row])
    field = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape, "exact", run.state0)
    modes = field.natural_modes(Z)
    assert any(np.any(m > 0) for m in modes.values()) and any(np.any(m == 0)
                                                             for m in modes.values())
    state = field.state(Z)
    sums = run.wiring.sums(run.kernel.outputs(state))
    expected = run.kernel.derivatives(state, run.wiring.degree, sums,
                                      run.disturbance.sample_all(0.3))
    rates = field.rates(0.3, Z, modes)
    if design.kind == "noncollaborative":
        np.testing.assert_array_equal(rates, expected)
    else:  # two warm-started Newton-Kleinman refinements of P_alpha may differ in an ulp
        np.testing.assert_allclose(rates, expected, rtol=1e-13, atol=1e-15)
    flipped = {law: 1 - np.minimum(m, 1) for law, m in modes.items()}
    assert not np.array_equal(field.rates(0.3, Z, flipped), expected)


def test_the_fused_noncollaborative_field_is_the_kernels_up_to_rounding():
    """blas=True builds the noncollaborative network field as a dozen whole-network products:
    the same rates and switching values as the kernel's field, to rounding, for any modes."""
    scenario, design = load_and_design(NONCOLLAB, "test")
    run = RunSetup.build(scenario, design, 1.0)
    rng = np.random.default_rng(4)
    Z = run.state0.Z + 0.5 * rng.standard_normal(run.state0.Z.shape)
    Z[:, :3] *= 1e-3
    Z[run.kernel.rho_row] = 5 * np.abs(Z[run.kernel.rho_row])
    exact = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape)
    fused = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape, blas=True)
    assert fused.fused is not None
    modes = exact.natural_modes(Z)
    assert np.array_equal(fused.natural_modes(Z)["rho"], modes["rho"])
    assert 0 < modes["rho"].sum() < Z.shape[1]
    flipped = {"rho": 1 - modes["rho"]}
    for m in (None, modes, flipped):
        want = exact.rates(0.7, Z, m)
        np.testing.assert_allclose(fused.rates(0.7, Z, m), want, rtol=0,
                                   atol=1e-13 * np.max(np.abs(want)))
    np.testing.assert_allclose(fused.switching(Z)["rho"], exact.switching(Z)["rho"],
                               rtol=1e-13)


@pytest.mark.parametrize("path", [NONCOLLAB, COLLAB])
def test_located_switches_and_the_table_agree_with_the_first_version(path):
    """New engine (switches located, P_alpha table) vs DOP853 on the kernel's field."""
    scenario, design = load_and_design(path, "test")
    new = run_continuous(scenario, design, t_final=3.0, keep_trajectory=False)
    old = run_continuous(scenario, design, t_final=3.0, keep_trajectory=False,
                         method="DOP853", switching="stepped", p_alpha="exact", blas=False)
    assert new.failure is None and old.failure is None
    assert new.summary["mode_switches"] > 0
    assert _rel(new.summary["rho_final"], old.summary["rho_final"]) < 1e-6
    if new.summary["alpha_final"] is not None:
        assert _rel(new.summary["alpha_final"], old.summary["alpha_final"]) < 1e-6
    assert abs(new.summary["max_zeta_tail"] - old.summary["max_zeta_tail"]) < 1e-6
    assert new.summary["rhs_evaluations"] < old.summary["rhs_evaluations"]


def test_radau_with_the_sparse_jacobian_agrees_with_dop853():
    scenario, design = load_and_design("config/paper/noncollab_circulant_n25.yaml", "test")
    explicit = run_continuous(scenario, design, t_final=0.5, keep_trajectory=False,
                              method="DOP853")
    implicit = run_continuous(scenario, design, t_final=0.5, keep_trajectory=False,
                              method="Radau")
    assert implicit.summary["method"] == "Radau"
    assert _rel(implicit.summary["rho_final"], explicit.summary["rho_final"]) < 1e-6


def test_the_sparsity_pattern_covers_the_finite_difference_jacobian():
    scenario, design = load_and_design("config/paper/collab_circulant_n25.yaml", "test")
    run = RunSetup.build(scenario, design, 1.0)
    Z = run.state0.Z.copy()
    field = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape)
    modes = {law: np.ones_like(m) for law, m in field.natural_modes(Z).items()}
    y = Z.ravel()
    f0 = field.rates(0.1, Z, modes).ravel()
    pattern = field.sparsity().toarray() > 0
    rng = np.random.default_rng(0)
    for c in rng.choice(y.size, 40, replace=False):
        bumped = y.copy()
        bumped[c] += 1e-6
        column = field.rates(0.1, bumped.reshape(Z.shape), modes).ravel() - f0
        assert np.all(column[~pattern[:, c]] == 0), c


def test_the_grouped_jacobian_equals_column_by_column_differences():
    scenario, design = load_and_design("config/paper/collab_circulant_n25.yaml", "test")
    run = RunSetup.build(scenario, design, 1.0)
    Z = run.state0.Z + 0.3 * np.random.default_rng(1).standard_normal(run.state0.Z.shape)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape)
    modes = {law: np.ones_like(m) for law, m in field.natural_modes(Z).items()}

    def fun(t, y):
        return field.rates(t, y.reshape(Z.shape), modes).ravel()

    jacobian = SparseJacobian(field)
    assert len(jacobian.groups) < Z.size / 5
    grouped = jacobian(fun, 0.1, Z.ravel()).toarray()
    y, f0 = Z.ravel(), fun(0.1, Z.ravel())
    for c in range(y.size):
        bumped = y.copy()
        bumped[c] += 1.4901161193847656e-08 * max(1.0, abs(y[c]))
        column = (fun(0.1, bumped) - f0) / (bumped[c] - y[c])
        np.testing.assert_allclose(grouped[:, c], column, rtol=0, atol=1e-5)


@pytest.mark.parametrize("path", ["config/paper/noncollab_circulant_n25.yaml",
                                  "config/paper/collab_vicsek_n25.yaml"])
def test_the_switching_values_of_a_few_agents_are_those_of_the_whole_network(path):
    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, 1.0)
    Z = run.state0.Z + 0.3 * np.random.default_rng(2).standard_normal(run.state0.Z.shape)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape)
    whole = field.switching(Z)
    agents = [0, 7, 24]
    some = field.switching_of(Z, agents)
    for law in whole:
        np.testing.assert_array_equal(some[law], whole[law][agents])
