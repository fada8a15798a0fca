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


def _exact_and_fused(path, seed: int, near: int):
    """A random state of the scenario (the first ``near`` agents near agreement, ρ_i > 0) and
    its network field built both ways: the kernel's and the fused one (blas=True)."""
    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, 1.0)
    rng = np.random.default_rng(seed)
    Z = run.state0.Z + 0.5 * rng.standard_normal(run.state0.Z.shape)
    Z[:, :near] *= 1e-3
    Z[run.kernel.rho_row] = 5 * np.abs(Z[run.kernel.rho_row])
    exact = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape)
    fused = NetworkField(run.kernel, run.wiring, run.disturbance, Z.shape, blas=True)
    assert fused.fused is not None
    return run, Z, exact, fused


def test_the_fused_noncollaborative_field_is_the_kernels_up_to_rounding():
    """blas=True builds the noncollaborative network field as a dozen whole-network products:
    the same rates and switching values as the kernel's field, to rounding, for any modes."""
    _, Z, exact, fused = _exact_and_fused(NONCOLLAB, seed=4, near=3)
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


MIXED = "config/examples/collab_mixed_degrees_n4.yaml"  # precompensated: augmented E, QC^T


def _assert_blocks_close(got, want, layout, what):
    """Rates compared per row block (x, x_hat, rho, alpha), each to rtol 1e-13 and atol 1e-13
    times the block's largest entry: the small adaptive-gain rates are not measured against
    the large state rates."""
    for name in ("x", "xhat", "rho", "alpha"):
        block = want[layout[name]]
        np.testing.assert_allclose(got[layout[name]], block, rtol=1e-13,
                                   atol=1e-13 * max(np.max(np.abs(block)), 1e-300),
                                   err_msg=f"{what}: {name}")


@pytest.mark.parametrize("path", [COLLAB, MIXED])
def test_the_fused_collaborative_field_is_the_kernels_up_to_rounding(path):
    """blas=True builds the collaborative network field from the Laplacian of [x; x_hat],
    one product and K_i from the P_alpha table's cubic coefficients: the same rates (per row
    block) and switching values as the kernel's field with that table, to rounding, for any
    modes; with the table's single first node, alpha_i = 0 (K_i = 0), alpha_i over many table
    intervals, alpha_i in two disjoint ranges (the table grows inside the K evaluation), again
    with alpha_i back in the first range, and twice with the same alpha_i (K kept between
    calls while no alpha_i moves). On the paper's N = 5 and on the precompensated example."""
    run, Z, exact, fused = _exact_and_fused(path, seed=5, near=2)
    layout, N = run.kernel.layout, run.state0.Z.shape[1]
    alpha0 = run.kernel.design.alpha0
    cases = ([0.0] + [alpha0] * (N - 1),  # the table's one node: no interval yet
             [0.0, 0.9, 1.0, 1.25, 1.6], [0.0, 0.91, 1.1, 1.25, 1.7],
             [0.95, 20.0, 1.05, 45.0, 30.0],  # two disjoint ranges: the table grows to 45
             [0.0, 0.9, 1.0, 1.25, 1.6], [0.0, 0.9, 1.0, 1.25, 1.6])  # K kept on the last
    mixed_modes = 0
    for case, alpha in enumerate(cases):
        alpha = np.array(alpha[:N], float)
        Z[run.kernel.alpha_row] = alpha
        positive = np.log(alpha[alpha > 0])
        grows = fused.table.u[0] > positive.min() or fused.table.u[-1] < positive.max()
        modes = exact.natural_modes(Z)
        for law in ("rho", "alpha"):
            assert np.array_equal(fused.natural_modes(Z)[law], modes[law])
        mixed_modes += len(set(modes["alpha"])) > 1 and 0 < modes["rho"].sum() < N
        flipped = {"rho": 1 - modes["rho"], "alpha": 2 - modes["alpha"]}
        for m in (None, modes, flipped):
            want = exact.rates(0.7, Z, m)
            _assert_blocks_close(fused.rates(0.7, Z, m), want, layout, f"case {case}, {m}")
        if case == 0:
            assert fused.table.u.size == 1
        if case == 3:  # grown inside the first rates call above, by _gains_of
            assert grows and fused.table.u[-1] >= np.log(45.0)
        np.testing.assert_array_equal(fused.table.u, exact.table.u)  # the same interpolant
        for law in ("rho", "alpha"):
            np.testing.assert_allclose(fused.switching(Z)[law], exact.switching(Z)[law],
                                       rtol=1e-13)
    assert mixed_modes > 0  # the natural modes had agents on each side of a threshold
    assert fused.table.u.size > 10  # the alpha_i above span many table intervals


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


def test_a_radau_trial_that_costs_more_hands_back_to_the_explicit_method(monkeypatch):
    """Collaborative, method auto: the switch to Radau is a trial, judged by right-hand sides
    per simulated second. On this non-stiff run a switch forced by a tiny stability bound
    loses: DOP853 resumes, and the run agrees with DOP853 alone. A noncollaborative run keeps
    Radau for good, as before."""
    from deltasync_ros.run import continuous

    scenario, design = load_and_design(COLLAB, "test")
    explicit = run_continuous(scenario, design, t_final=3.0, keep_trajectory=False,
                              method="DOP853")
    monkeypatch.setattr(continuous, "STABILITY", {"DOP853": 1e-9, "RK45": 1e-9})
    monkeypatch.setattr(continuous, "STIFF_CHECK_EVERY", 20)
    auto = run_continuous(scenario, design, t_final=3.0, keep_trajectory=False).summary
    lost = auto["radau_trials_lost"]
    assert lost and auto["stiff_from"] is None and auto["method"] != "Radau"
    assert all(0 < t_from < t_back < 3.0 and radau >= explicit > 0
               for t_from, t_back, explicit, radau in lost)
    assert auto["method_steps"]["Radau"] >= continuous.RADAU_TRIAL * len(lost)
    assert _rel(auto["rho_final"], explicit.summary["rho_final"]) < 1e-8
    assert _rel(auto["alpha_final"], explicit.summary["alpha_final"]) < 1e-8
    scenario, design = load_and_design(NONCOLLAB, "test")
    plain = run_continuous(scenario, design, t_final=3.0, keep_trajectory=False).summary
    assert plain["method"] == "Radau" and plain["stiff_from"] is not None
    assert plain["radau_trials_lost"] == []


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


def test_illinois_finds_a_known_root_of_a_chebyshev_series():
    from numpy.polynomial import chebyshev, polynomial

    from deltasync_ros.run.continuous import _illinois

    roots = np.array([0.3, 0.7123456789, 0.05])
    power = polynomial.polyfromroots(2 * roots - 1)  # in the argument 2 x - 1
    coef = chebyshev.poly2cheb(power)
    # brackets around each root where the series is < 0 on the left and >= 0 on the right
    cols = []
    for r in roots:
        a, b = r - 0.02, r + 0.03
        fa, fb = chebyshev.chebval(2 * a - 1, coef), chebyshev.chebval(2 * b - 1, coef)
        sign = 1.0 if fb >= 0 else -1.0
        cols.append((sign * coef, a, b, sign * fa, sign * fb))
    C = np.stack([c[0] for c in cols], axis=1)
    x = _illinois(C, [c[1] for c in cols], [c[2] for c in cols], [c[3] for c in cols],
                  [c[4] for c in cols], 1e-14)
    np.testing.assert_allclose(x, roots, rtol=0, atol=2e-14)
    # the corrected steps' Newton roots (series evaluated as cos(j arccos(2 x - 1))): the
    # same roots, and none of these columns falls back to Illinois
    from deltasync_ros.run import continuous

    args = (C, [c[1] for c in cols], [c[2] for c in cols], [c[3] for c in cols],
            [c[4] for c in cols], 1e-14)
    calls = []
    illinois = continuous._illinois
    continuous._illinois = lambda *a, **k: calls.append(a) or illinois(*a, **k)
    try:
        newton = continuous._roots(*args)
    finally:
        continuous._illinois = illinois
    assert calls == []
    np.testing.assert_allclose(newton, roots, rtol=0, atol=2e-14)
    np.testing.assert_allclose(newton, x, rtol=0, atol=2e-14)


def test_the_cosine_vandermonde_is_chebvanders():
    """_vander's T_j(2 x - 1) = cos(j arccos(2 x - 1)) against numpy's recurrence, the ends
    included (where arccos is least accurate), and the derivative matrix against chebder."""
    from numpy.polynomial import chebyshev

    from deltasync_ros.run.continuous import _derivative, _vander

    x = np.concatenate([[0.0, 1e-12, 0.5, 1.0 - 1e-12, 1.0],
                        np.random.default_rng(2).random(200)])
    for degree in (1, 8, 14, 22):
        np.testing.assert_allclose(_vander(x, degree), chebyshev.chebvander(2 * x - 1, degree),
                                   rtol=0, atol=50 * degree ** 2 * np.finfo(float).eps)
        coef = np.random.default_rng(degree).standard_normal((degree + 1, 3))
        expected = 2.0 * chebyshev.chebder(coef, axis=0)
        np.testing.assert_allclose(_derivative(degree + 1) @ coef, expected, rtol=0,
                                   atol=1e-14 * np.max(np.abs(expected)))


def test_the_batched_switching_values_are_those_of_each_state():
    for path in ("config/paper/noncollab_circulant_n25.yaml", COLLAB):
        scenario, design = load_and_design(path, "test")
        run = RunSetup.build(scenario, design, 1.0)
        rng = np.random.default_rng(5)
        states = [run.state0.Z + 0.3 * rng.standard_normal(run.state0.Z.shape)
                  for _ in range(3)]
        field = NetworkField(run.kernel, run.wiring, run.disturbance, states[0].shape)
        agents = [0, 2, 4]
        batch = field.switching_batch(np.stack(states, axis=2), agents)
        for m, Z in enumerate(states):
            one = field.switching_of(Z, agents)
            for law in one:
                np.testing.assert_allclose(batch[law][:, m], one[law], rtol=1e-14, atol=0)


@pytest.mark.parametrize("path", ["config/paper/noncollab_vicsek_n5.yaml",
                                  "config/paper/noncollab_vicsek_n25_sawtooth.yaml"])
def test_the_fields_disturbance_is_sample_all_bit_for_bit(path):
    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, 1.0)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, run.state0.Z.shape,
                         blas=True)
    assert field._chirp is not None or field._sawtooth is not None
    for t in (0.0, 0.37, 12.125, 99.99):
        np.testing.assert_array_equal(field._w(t), run.disturbance.sample_all(t).T)


def _dop853(path: str, horizon: float):
    """The scenario's network field and a DOP853 integrator of it from t = 0 (rtol 1e-10,
    atol 1e-12), stepped by hand."""
    from deltasync_ros.run import continuous

    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, horizon)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, run.state0.Z.shape,
                         blas=True)
    return field, continuous._Integrator(field, "DOP853", 0.0, run.state0.Z.ravel().copy(),
                                         horizon, 1e-10, 1e-12)


@pytest.mark.parametrize("path", ["config/paper/noncollab_circulant_n25.yaml", COLLAB])
def test_the_polynomial_locator_finds_the_crossings_brentq_finds(path):
    """Every switch located on the interpolated switching polynomial is where brentq finds it
    on the full dense output of the same step, to brentq's root tolerance."""
    field, integrator = _dop853(path, 4.0)
    checked = 0
    while integrator.solver.t < 4.0 and checked < 8:
        solver = integrator.solver
        modes = {law: m.copy() for law, m in integrator.modes.items()}
        t_end, _, dense, _ = integrator.step()
        if integrator.solver is solver or t_end >= solver.t:
            continue  # no switch, or one put at the end of the step
        for law in modes:
            for i in np.flatnonzero(modes[law] != integrator.modes[law]):
                old, new = int(modes[law][i]), int(integrator.modes[law][i])
                t_brentq = integrator._crossing(dense, solver.t_old, solver.t, int(i), law,
                                                old, new)
                assert abs(t_brentq - t_end) <= 2e-14 * max(1.0, t_end), (law, i)
                checked += 1
    assert checked > 0


def test_a_crossing_and_return_within_one_step_is_located():
    """A switching value that crosses its threshold and returns inside one step (both ends on
    the same side) is found on its polynomial, at the root brentq finds before the peak."""
    from scipy.optimize import brentq


    field, integrator = _dop853(NONCOLLAB, 2.0)
    shape, agents = field.shape, list(range(field.shape[1]))
    for _ in range(300):  # a step over which some agent's value has an interior maximum
        solver = integrator.solver
        integrator.step()
        dense = solver.dense_output()
        ts = np.linspace(solver.t_old, solver.t, 41)
        values = np.array([field.switching_of(dense(t).reshape(shape), agents)["rho"]
                           for t in ts])
        ends = np.maximum(values[0], values[-1])
        rise = values.max(axis=0) - ends
        if np.max(rise) > 1e-6 * np.max(np.abs(values)):
            break
    agent = int(np.argmax(rise))
    theta = ends[agent] + 0.5 * rise[agent]
    t_peak = float(ts[np.argmax(values[:, agent])])
    field.thresholds = {"rho": (theta,)}
    times, hits = integrator._crossings(dense, solver.t_old, solver.t, [("rho", agent, 0, 1)],
                                        found=True)
    assert hits[0]
    expected = brentq(lambda t: field.switching_of(dense(t).reshape(shape), [agent])["rho"][0]
                      - theta, solver.t_old, t_peak, xtol=1e-15)
    assert abs(times[0] - expected) <= 2e-14 * max(1.0, expected)
    # a threshold above the peak: no crossing at all, and none is reported
    field.thresholds = {"rho": (ends[agent] + 2 * rise[agent],)}
    _, hits = integrator._crossings(dense, solver.t_old, solver.t, [("rho", agent, 0, 1)],
                                    found=True)
    assert not hits[0]


def _circulant(n, t_final):
    from script_modules import load_script

    return load_script("bench_continuous").circulant(n, t_final)


def test_corrected_switches_agree_with_exact_location_and_do_not_end_the_step():
    """switching="corrected" (the large-N default) against every switch located and cut: the
    same final gains within a stated tolerance, while the steps cut at a switch no longer grow
    with N (each agent's switch is accounted for inside the step)."""
    runs = {}
    for n in (30, 60):
        scenario, design = _circulant(n, 2.0)
        for switching in ("located", "corrected"):
            result = run_continuous(scenario, design, keep_trajectory=False,
                                    switching=switching)
            assert result.failure is None
            runs[n, switching] = result.summary
    for n in (30, 60):
        exact, corrected = runs[n, "located"], runs[n, "corrected"]
        assert corrected["switching"] == "corrected" and exact["switching"] == "located"
        # measured 3.2e-9 (N = 30) and 4.8e-9 (N = 60)
        assert _rel(corrected["rho_final"], exact["rho_final"]) < 1e-7
        assert exact["cut_steps"] == exact["mode_switches"] > 30
        assert corrected["switches_corrected"] > 0.7 * corrected["mode_switches"]
        assert corrected["cut_steps"] == corrected["correction_fallbacks"]
        assert corrected["integrator_steps"] < exact["integrator_steps"]
    # twice the agents, about twice the switches: the located run takes one more step per
    # switch (39 -> 72 switches, 113 -> 145 steps measured), the corrected run's steps do not
    # grow (98 -> 97; the chirp's top frequency doubles too)
    grown = {s: runs[60, s]["integrator_steps"] - runs[30, s]["integrator_steps"]
             for s in ("located", "corrected")}
    assert runs[60, "located"]["mode_switches"] > 1.6 * runs[30, "located"]["mode_switches"]
    assert grown["located"] > 20
    assert grown["corrected"] <= 0.5 * grown["located"]


def test_the_stability_cap_keeps_corrected_steps_inside_the_stability_interval(monkeypatch):
    """corrected switches on a network stiff from the start (rho_i(0) = 3000, N = 100): once
    the spectral radius r is estimated, no accepted step exceeds STABLE_CAP times DOP853's
    stability interval over r, the error control rejects fewer steps (fewer right-hand sides
    than the uncapped run), and the final gains are exact location's."""
    import dataclasses

    from deltasync_ros.run import continuous

    scenario, design = _circulant(100, 0.1)
    scenario = dataclasses.replace(scenario, protocol=dataclasses.replace(scenario.protocol,
                                                                          rho0=3000.0))
    steps = []
    step = continuous._Integrator.step

    def watched(self):
        t0 = self.solver.t
        out = step(self)  # the cap of this step was set at its start
        steps.append((t0, out[0], self.h_stable))
        return out

    monkeypatch.setattr(continuous._Integrator, "step", watched)
    capped = run_continuous(scenario, design, keep_trajectory=False).summary
    capped_steps = steps[:]
    monkeypatch.setattr(continuous, "STABLE_CHECK_EVERY", 10 ** 9)
    free = run_continuous(scenario, design, keep_trajectory=False).summary
    monkeypatch.undo()
    exact = run_continuous(scenario, design, keep_trajectory=False, switching="located",
                           method="DOP853").summary
    assert capped["switching"] == "corrected" and capped["mode_switches"] > 50
    assert capped["spectral_radius"] > 10_000 and free["spectral_radius"] is None
    bound = continuous.STABLE_CAP * continuous.STABILITY["DOP853"] / capped["spectral_radius"]
    capped_h = [(t1 - t0) / cap for t0, t1, cap in capped_steps if np.isfinite(cap)]
    assert len(capped_h) > 100 and max(capped_h) <= 1 + 1e-9
    assert abs(capped_steps[-1][2] / bound - 1) < 1e-12
    # measured: 5694 right-hand sides against 6000 (447 and 421 steps)
    assert capped["rhs_evaluations"] < free["rhs_evaluations"]
    for summary in (capped, free):  # measured 2.0e-15 both
        assert _rel(summary["rho_final"], exact["rho_final"]) < 1e-10


def test_a_corrected_step_ends_where_exact_location_ends_it():
    """One step with switches inside it, corrected, against the same step from the same state
    with every switch located and cut at rtol 1e-13: the end states agree to 1e-8 (relative to
    each component's size over the network), where the uncorrected step is off by > 1e-5."""
    from deltasync_ros.run import continuous

    scenario, design = _circulant(60, 0.05)
    checked = []
    original = continuous._Integrator._corrected

    def corrected(self, dense, t_old, t_new, y_new, steps, natural):
        y_old, modes = dense(t_old).copy(), {k: v.copy() for k, v in self.modes.items()}
        out = original(self, dense, t_old, t_new, y_new, steps, natural)
        if out is None or checked:
            return out
        ref = continuous._Integrator(self.field, "DOP853", t_old, y_old, t_new, 1e-13, 1e-15)
        ref.modes = modes
        t, y = t_old, y_old
        while t < t_new:
            t, y, _, _ = ref.step()
        scale = np.max(np.abs(y.reshape(self.field.shape)), axis=1, keepdims=True)
        errors = [float(np.max(np.abs((v - y).reshape(self.field.shape)) / scale))
                  for v in (out[1], y_new)]
        checked.append((errors, ref.cut_steps, self.corrected))
        return out

    continuous._Integrator._corrected = corrected
    try:
        run_continuous(scenario, design, keep_trajectory=False, switching="corrected")
    finally:
        continuous._Integrator._corrected = original
    (err_corrected, err_frozen), cuts, switches = checked[0]
    assert switches > 0 and cuts >= switches
    assert err_frozen > 1e-5
    assert err_corrected < 1e-8


def test_the_switching_flag_is_refused_where_it_has_no_meaning():
    import subprocess
    import sys

    def simulate(*args):
        return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", "simulate",
                               *args], capture_output=True, text=True)

    collab = simulate(COLLAB, "--engine", "continuous", "--switching", "corrected")
    assert collab.returncode == 2 and "--switching corrected" in collab.stderr
    lockstep = simulate(NONCOLLAB, "--switching", "located")
    assert lockstep.returncode == 2 and "--switching" in lockstep.stderr
    with pytest.raises(ValueError, match="noncollaborative"):
        scenario, design = load_and_design(COLLAB, "test")
        run_continuous(scenario, design, t_final=0.1, switching="corrected")


def test_samples_inside_corrected_steps_are_those_of_exact_location():
    """Every t_k sample inside a corrected step carries each switching agent's own correction
    up to that time: the sampled rho, ||zeta|| and y agree with every switch located and cut
    (measured 1.4e-8, 1.1e-8 and 9.9e-9 relative; the end's correction ramped from the first
    crossing instead gave 1.8e-4 for rho)."""
    scenario, design = _circulant(30, 2.0)
    exact = run_continuous(scenario, design, switching="located").trajectory.arrays()
    result = run_continuous(scenario, design, switching="corrected")
    corrected = result.trajectory.arrays()
    assert result.summary["switches_corrected"] > 20
    for name in ("rho", "zeta_norm", "y"):
        assert _rel(corrected[name], exact[name]) < 1e-7, name


SAWTOOTH = "config/paper/noncollab_vicsek_n25_sawtooth.yaml"
SAWTOOTHS = [SAWTOOTH, "config/paper/collab_vicsek_n25_sawtooth.yaml"]


def _recorded(monkeypatch, name: str) -> list:
    """The instances of ``continuous.<name>`` the runs after this call build, in order."""
    from deltasync_ros.run import continuous

    made = []

    class Recorded(getattr(continuous, name)):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(continuous, name, Recorded)
    return made


def _recorded_integrators(monkeypatch):
    """The _Integrator instances the runs after this call build, in order."""
    return _recorded(monkeypatch, "_Integrator")


def test_next_jump_is_the_sawtooths_first_jump_after_t():
    """(w_i2) jumps where i t = k + 1/2: between t and next_jump(t) no agent's round(i t)
    changes, and just after it some agent's does; on the held branch w is smooth there."""
    scenario, design = load_and_design(SAWTOOTH, "test")
    run = RunSetup.build(scenario, design, 1.0)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, run.state0.Z.shape)
    ids = np.arange(1, scenario.n_agents + 1, dtype=float)
    rng = np.random.default_rng(3)
    for t in np.concatenate([rng.uniform(0, 5, 40), [0.0, 0.5, 1.5 / 3]]):
        nxt = field.next_jump(float(t))
        assert t < nxt <= t + 1.0 / ids[-1] + 1e-12  # agent N jumps every 1/N s
        inside = np.linspace(t, nxt, 7)[1:-1]
        rounds = np.round(np.outer(inside, ids))
        assert np.all(rounds == rounds[0])
        assert np.any(np.round((nxt + 1e-9) * ids) != rounds[0])
        field.hold_branch(float(t), nxt)
        for x in (nxt, nxt - 1e-12):  # the left limit at the jump itself
            np.testing.assert_allclose(field._w(x)[0], ids * x - rounds[0], atol=1e-9)
        field.hold_branch(float(t), None)
    # the schedule against the closed form: each agent's first (k + 1/2) / i after t
    for t in np.concatenate([rng.uniform(0, 200, 200), [1000.25, 0.1]]):
        k = np.floor(ids * t - 0.5) + 1.0
        times = (k + 0.5) / ids
        times = np.where(times <= t, (k + 1.5) / ids, times)
        first = float(np.min(times))
        assert field.next_jump(float(t)) == float(np.max(times[times <= first + 1e-12 * first]))
    # far out (where 1e-12 t, the merge of next_jump, is 1e-6 to 1e-3 s) and at the window's
    # last point hi, where the first jump after t' and those merged with it are nearest its end
    for t0 in (1e6 + 0.3, 3e7 + 0.01, 1e9 + 0.1, 0.2):
        field.next_jump(t0)
        lo, hi, _ = field._schedule
        assert lo == t0 < hi
        for t in (t0, hi, 0.5 * (t0 + hi), np.nextafter(hi, -np.inf)):
            k = np.floor(ids * t - 0.5) + 1.0
            times = (k + 0.5) / ids
            times = np.where(times <= t, (k + 1.5) / ids, times)
            first = float(np.min(times))
            tol = 1e-12 * max(1.0, first)
            assert field.next_jump(float(t)) == float(np.max(times[times <= first + tol])), t
            assert field._schedule[0] == t0  # answered from the window built at t0


@pytest.mark.parametrize("path", SAWTOOTHS)
def test_the_rates_across_a_jump_are_those_on_the_new_branch(path):
    """After a step that ended at a jump of w, the rates there on the new branch come from
    those on the old one (E times the jump of w, no right-hand side): the field's own rates
    at that time on the new branch, to rounding (the noncollaborative and the fused
    collaborative field)."""
    scenario, design = load_and_design(path, "test")
    run = RunSetup.build(scenario, design, 1.0)
    field = NetworkField(run.kernel, run.wiring, run.disturbance, run.state0.Z.shape,
                         blas=True)
    rng = np.random.default_rng(6)
    Z = run.state0.Z + 0.5 * rng.standard_normal(run.state0.Z.shape)
    modes = field.natural_modes(Z)
    t0 = field.next_jump(0.37)
    field.hold_branch(0.37, t0)
    before = field.rates(t0, Z, modes).ravel()  # the left limit
    t1 = field.next_jump(t0)
    after = field.across_jump(t0, t1, before)
    want = field.rates(t0, Z, modes).ravel()  # now on the branch over (t0, t1)
    assert not np.allclose(before, want)
    np.testing.assert_allclose(after, want, rtol=0, atol=1e-14 * np.max(np.abs(want)))
    field.hold_branch(0.0, None)


@pytest.mark.parametrize("method", ["RK45", "DOP853"])
@pytest.mark.parametrize("path", SAWTOOTHS)
def test_steps_end_at_the_jumps_of_w_and_agree_with_a_tight_reference(monkeypatch, path, method):
    """Split at the sawtooth's jumps, the default run agrees with rtol 1e-12 to 1e-9
    (measured 7.7e-14 over 1 s, noncollaborative, DOP853); stepping across them costs many
    rejected steps and is further off (measured 1.8e-8 over 1 s, 30x the right-hand sides).
    The tight reference splits too, on the same branches and through the same jump patch
    (``_across_jump``): the run that steps across the jumps, w as defined at every t, is the
    independent check of the branch held between two jumps (measured 5.8e-9 over these
    0.2 s; w on a wrong branch up to a jump is off by 1 there; run with DOP853 only, as it
    has no jump patch to exercise and costs ~6 s). The jumps are crossed by the patch (all
    but those where a switch restarts the solver), for both protocols and both methods."""
    scenario, design = load_and_design(path, "test")
    made = _recorded_integrators(monkeypatch)
    variants = [("split", {}), ("tight", {"rtol": 1e-12, "atol": 1e-14})]
    if method == "DOP853":
        variants.append(("stepped", {"split_jumps": False}))
    runs = {name: run_continuous(scenario, design, t_final=0.2, keep_trajectory=False,
                                 method=method, **kw).summary
            for name, kw in variants}
    ids = np.arange(1, scenario.n_agents + 1)
    jumps = {round((k + 0.5) / i, 9) for i in ids for k in range(int(0.2 * i) + 1)
             if (k + 0.5) / i < 0.2}
    assert runs["split"]["jumps_split"] == len(jumps)
    split, tight = made[:2]
    assert split.method == method and split.method_steps.keys() == {method}
    assert 0.8 * len(jumps) <= split.across <= split.jumps  # the rest: restarts at a switch
    assert tight.across > 0
    assert _rel(runs["split"]["rho_final"], runs["tight"]["rho_final"]) < 1e-9
    if method == "DOP853":
        assert runs["stepped"]["jumps_split"] == 0 and made[2].across == 0
        assert _rel(runs["split"]["rho_final"], runs["stepped"]["rho_final"]) < 1e-7
        assert runs["stepped"]["rhs_evaluations"] > 5 * runs["split"]["rhs_evaluations"]


@pytest.mark.parametrize("method", ["RK45", "DOP853"])
@pytest.mark.parametrize("path", SAWTOOTHS)
def test_the_jump_patch_is_a_restart_up_to_rounding(monkeypatch, path, method):
    """The direct check of ``_across_jump``: the same run with every jump crossed by a full
    restart (``_start``: a new solver, its rates evaluated at the jump) takes the same steps
    and switches and ends at the same rho_i (and alpha_i), to 1e-12 relative (measured
    <= 3.6e-15 over 1 s on both protocols and methods: the two differ only in the rounding of
    the rates after each jump, E times the jump of w added or evaluated anew)."""
    from deltasync_ros.run import continuous

    scenario, design = load_and_design(path, "test")
    made = _recorded_integrators(monkeypatch)
    patched = run_continuous(scenario, design, t_final=1.0, keep_trajectory=False,
                             method=method).summary
    monkeypatch.setattr(continuous._Integrator, "_across_jump", lambda self: self._start(
        self.solver.t, self.solver.y, self._h_free, reuse_jacobian=True))
    restarted = run_continuous(scenario, design, t_final=1.0, keep_trajectory=False,
                               method=method).summary
    first, second = made
    assert first.across > 200 and second.across == 0
    for key in ("jumps_split", "integrator_steps", "mode_switches"):
        assert patched[key] == restarted[key], key
    assert _rel(patched["rho_final"], restarted["rho_final"]) < 1e-12
    assert np.max(patched["rho_final"]) > 0.1  # the gains moved: the comparison has content
    if patched.get("alpha_final") is not None:
        assert _rel(patched["alpha_final"], restarted["alpha_final"]) < 1e-12


def test_a_split_run_leaves_w_as_defined(monkeypatch):
    """The branch a split run holds w on between two jumps ends with the run: afterwards the
    field's w is the sawtooth as defined again (i t - round(i t)) at every t."""
    fields = _recorded(monkeypatch, "NetworkField")
    scenario, design = load_and_design(SAWTOOTH, "test")
    result = run_continuous(scenario, design, t_final=0.05, keep_trajectory=False)
    assert result.summary["jumps_split"] > 0
    (field,) = fields
    ids = np.arange(1, scenario.n_agents + 1, dtype=float)
    for t in (0.3, 0.71, 2.0):  # none on the branch of the run's last step
        np.testing.assert_array_equal(field._w(t)[0], ids * t - np.round(ids * t))


# the attributes scipy 1.17.1's RK45 constructor sets (DOP853's: also K_extended, the stages
# of its dense output, which it computes from K on demand)
_RK_STATE = {"K", "_fun", "atol", "direction", "error_exponent", "f", "fun", "fun_single",
             "fun_vectorized", "h_abs", "h_previous", "max_step", "n", "nfev", "njev", "nlu",
             "rtol", "status", "t", "t_bound", "t_old", "vectorized", "y", "y_old"}


@pytest.mark.parametrize("method", ["RK45", "DOP853"])
def test_continue_explicit_is_a_fresh_solver_bit_for_bit(method):
    """The jump patch writes scipy's private solver state (f, h_abs, max_step with t_bound
    and status): continued at a jump, a solver takes the steps a freshly constructed one
    takes from the same (t, y, f, h), bit for bit (the same floating-point operations on the
    same numbers: any difference means scipy's step reads state the patch does not set). And
    the constructor sets exactly the attributes it set in scipy 1.17.1, so a scipy that keeps
    new state between steps (an error-controller memory, say) fails here."""
    from deltasync_ros.run.continuous import _SOLVERS, _continue_explicit

    rng = np.random.default_rng(11)
    M = rng.standard_normal((6, 6)) - 2.0 * np.eye(6)
    offset = {"w": 0.3}  # a jump of an additive input at t = 0.4, as E w_i's

    def fun(t, y):
        return M @ y + offset["w"] * np.sin(3.0 * t + np.arange(6))

    Solver = _SOLVERS[method]
    old = Solver(fun, 0.0, rng.standard_normal(6), 0.4, rtol=1e-6, atol=1e-9)
    while old.status == "running":
        old.step()
    assert old.t == 0.4 and old.h_previous is not None
    offset["w"] = -0.7
    t0, y0, h = old.t, old.y.copy(), 0.0123
    f = fun(t0, y0)
    fresh = Solver(fun, t0, y0, 1.0, rtol=1e-6, atol=1e-9, first_step=h, max_step=0.02)
    state = _RK_STATE | ({"K_extended"} if method == "DOP853" else set())
    assert set(vars(fresh)) == state and set(vars(old)) == state
    _continue_explicit(old, f, 1.0, h, 0.02)
    np.testing.assert_array_equal(old.f, fresh.f)
    steps = 0
    while fresh.status == "running":
        assert old.status == "running"
        fresh.step()
        old.step()
        steps += 1
        for name in ("t", "y", "f", "h_abs", "t_old"):
            np.testing.assert_array_equal(getattr(old, name), getattr(fresh, name), name)
        mid = 0.5 * (fresh.t_old + fresh.t)
        np.testing.assert_array_equal(old.dense_output()(mid), fresh.dense_output()(mid))
    assert old.status == "finished" and steps >= 30  # max_step 0.02 set: >= 30 steps over 0.6


def test_the_restart_after_a_corrected_step_is_a_new_solvers_start(monkeypatch):
    """``_restart`` (the same explicit solver goes on after a corrected step) against
    ``_start`` (a new solver, as before): the same run bit for bit."""
    from deltasync_ros.run import continuous

    scenario, design = _circulant(30, 1.0)
    kept = run_continuous(scenario, design, keep_trajectory=False, switching="corrected",
                          method="DOP853").summary
    monkeypatch.setattr(continuous._Integrator, "_restart",
                        lambda self, t0, y0, h: self._start(t0, y0, h, reuse_jacobian=True))
    new = run_continuous(scenario, design, keep_trajectory=False, switching="corrected",
                         method="DOP853").summary
    assert kept["switches_corrected"] > 20
    assert kept["rho_final"] == new["rho_final"]
    assert kept["integrator_steps"] == new["integrator_steps"]
