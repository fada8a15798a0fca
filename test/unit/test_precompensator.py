"""Theorem 2a: the precompensator that makes an agent uniform rank, verified on random banks.

Every construction is read back from SLICOT: the augmented agent is uniform rank of order
q_max + 1, satisfies Assumption 2, keeps the agent's invariant zeros, and the collaborative
synthesis for it has small residuals; square (p = m) and wide (p < m) agents. Given
precompensators are refused naming what fails.
"""

import math

import numpy as np
import pytest
from bank import (
    UnstableFrozenNetwork,
    bank_scenario,
    frozen_run,
    quasi_static_level,
    run_bank_agent,
)
from systems import assumption2_system, nonuniform_rank_system, wide_nonuniform_rank_system

from deltasync_ros.design import precompensator as precomp
from deltasync_ros.design import riccati, synthesize
from deltasync_ros.design.collaborative import (
    ETA_MARGIN,
    LOOP_ETA_FACTOR,
    LOOP_ETA_Q_SAFETY,
    Q_EIG_MAX,
    Q_EIG_MIN,
    are0_solution,
    loop_eta,
    smallest_eta,
    synthesize_collaborative,
)
from deltasync_ros.design.riccati import NEWTON_RTOL, PAlphaSolver
from deltasync_ros.errors import AssumptionError, DesignError
from deltasync_ros.model import AgentModel, analyze, system_structure
from deltasync_ros.scenario import ScenarioError, load_scenario, parse_scenario

BANK_SIZE = 50
WIDE_BANK_SIZE = 20


@pytest.fixture(scope="module")
def bank():
    return [nonuniform_rank_system(seed) for seed in range(BANK_SIZE)]


def test_bank_is_valid_and_not_uniform_rank(bank):
    kinds = {"unstable": 0, "neutral": 0, "stable": 0}
    inputs = set()
    for model in bank:
        report = analyze(model)
        assert report.stabilizable and report.observable
        assert report.right_invertible and report.minimum_phase
        assert not report.uniform_rank
        orders = system_structure(model.A, model.B, model.C).infinite_zero_orders
        assert len(set(orders)) > 1 and len(orders) == model.m
        top = np.max(np.linalg.eigvals(model.A).real)
        # a chain of k integrators has computed eigenvalues of size eps**(1/k)
        kinds["unstable" if top > 1e-4 else "neutral" if top > -1e-4 else "stable"] += 1
        inputs.add(model.m)
    assert inputs == {2, 3}
    assert min(kinds.values()) >= 10, kinds


@pytest.mark.parametrize("seed", range(BANK_SIZE))
def test_precompensator_exists_verifies_and_the_synthesis_is_accurate(bank, seed):
    model = bank[seed]
    before = system_structure(model.A, model.B, model.C)
    orders = before.infinite_zero_orders
    pre = precomp.build(model)
    assert pre.orders_before == orders and all(pre.checks.values())
    _check_construction(model, pre)
    augmented = precomp.augment(model, pre.A_p, pre.B_p, pre.C_p)
    np.testing.assert_array_equal(augmented.C[:, model.n:], 0.0)  # y = C x
    design = synthesize_collaborative(model, d=0.2, precompensator="auto")
    assert design.precompensator is not None and design.model.n == model.n + pre.n_p
    assert design.agent is model and not design.assumptions["uniform_rank"]
    Q = design.Q
    assert np.all(np.linalg.eigvalsh(Q) > 0)
    assert design.are0_residual < 1e-9 * max(1.0, np.linalg.norm(Q, 2) ** 2)
    A, B, C = design.model.A, design.model.B, design.model.C
    solver = PAlphaSolver(A, B, C, design.epsilon)
    shifted = A + design.epsilon * np.eye(A.shape[0])
    for alpha in (1.0, 10.0):
        P = solver.cold(alpha)
        res = A.T @ P + P @ A - alpha * P @ B @ B.T @ P + 2 * design.epsilon * P + C.T @ C
        assert np.max(np.abs(res)) < 1e-8 * max(1.0, np.max(np.abs(P)), np.max(np.abs(A)))
        assert np.max(np.linalg.eigvals(shifted - alpha * B @ B.T @ P).real) < 0


def _coupled_chains():
    """Orders (1, 3) where the order-1 channel sees the end of the order-3 chain.

    y1 = x1, x1' = u1 + x4; y2 = x2, x2' = x3, x3' = x4, x4' = u2. Plain integrators
    diag(1/s^3, 1/s) in front of the channels are not enough here: v2 reaches y1 after three
    integrations, so the orders of the cascade are not all equal. The decoupling input
    transformation of each delay step is what makes it work.
    """
    A = np.zeros((4, 4))
    A[0, 3] = A[1, 2] = A[2, 3] = 1.0
    B = np.array([[1.0, 0], [0, 0], [0, 0], [0, 1]])
    C = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0]])
    return AgentModel.from_matrices(A, B, C, B)


def test_plain_integrators_fail_where_the_decoupling_succeeds():
    model = _coupled_chains()
    assert system_structure(model.A, model.B, model.C).infinite_zero_orders == (1, 3)
    A_p = np.zeros((4, 4))
    A_p[0, 1] = A_p[1, 2] = 1.0  # 1/s^3 in front of u1, 1/s in front of u2
    B_p = np.zeros((4, 2))
    B_p[2, 0] = B_p[3, 1] = 1.0
    C_p = np.zeros((2, 4))
    C_p[0, 0] = C_p[1, 3] = 1.0
    with pytest.raises(DesignError, match="not uniform rank"):
        precomp.verify(model, A_p, B_p, C_p, "given")
    pre = precomp.build(model)
    assert pre.orders_after == (4, 4) and pre.n_p == 4


def _given(pre):
    return pre.A_p, pre.B_p, pre.C_p


def test_a_given_precompensator_is_verified_and_used():
    model = nonuniform_rank_system(3)
    pre = precomp.build(model)
    design = synthesize_collaborative(model, d=0.2, precompensator=_given(pre))
    assert design.precompensator.source == "given"
    np.testing.assert_array_equal(design.model.A, precomp.augment(model, *_given(pre)).A)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda A_p, B_p, C_p: (A_p, B_p, C_p[:, :-1]), r"C_p: expected shape"),
        (lambda A_p, B_p, C_p: (A_p[:, :-1], B_p, C_p), r"A_p: expected a square"),
        (lambda A_p, B_p, C_p: (A_p, B_p[:-1], C_p), r"B_p: expected shape"),
        # one integrator on every channel keeps the orders apart
        (lambda A_p, B_p, C_p: (np.zeros((C_p.shape[0],) * 2), np.eye(C_p.shape[0]),
                                np.eye(C_p.shape[0])), r"not uniform rank \(infinite-zero"),
    ],
)
def test_a_bad_given_precompensator_is_refused_naming_what_fails(change, message):
    model = nonuniform_rank_system(3)
    given = change(*_given(precomp.build(model)))
    with pytest.raises(DesignError, match=r"^protocol\.precompensator.*" + message) as info:
        synthesize_collaborative(model, d=0.2, precompensator=given)
    assert "\n" not in str(info.value)


def test_a_given_precompensator_with_an_unstable_zero_is_refused():
    # P (s - 1)/(s + 1): the same orders, plus m invariant zeros at +1
    model = nonuniform_rank_system(4)
    A_p, B_p, C_p = _given(precomp.build(model))
    n_p, m = A_p.shape[0], B_p.shape[1]
    A_bad = np.block([[A_p, -2 * B_p], [np.zeros((m, n_p)), -np.eye(m)]])
    B_bad = np.vstack([B_p, np.eye(m)])
    C_bad = np.hstack([C_p, np.zeros((C_p.shape[0], m))])
    with pytest.raises(DesignError, match=r"invariant zero at \+1"):
        synthesize_collaborative(model, d=0.2, precompensator=(A_bad, B_bad, C_bad))


def test_none_is_allowed_with_a_warning_and_default_refuses():
    model = nonuniform_rank_system(5)
    design = synthesize_collaborative(model, d=0.2, precompensator="none")
    assert design.precompensator is None and design.uniform_rank_order is None
    assert any("Theorem 2 does not cover" in w for w in design.warnings)
    with pytest.raises(AssumptionError, match="Theorem 2a's precompensator"):
        synthesize_collaborative(model, d=0.2)


def test_uniform_rank_agents_get_no_precompensator():
    for seed in range(6):
        design = synthesize_collaborative(assumption2_system(seed), d=0.2,
                                          precompensator="auto")
        assert design.precompensator is None and design.plant is None


def _check_construction(model, pre):
    """The checks of every construction, read back from SLICOT on the augmented agent."""
    before = system_structure(model.A, model.B, model.C)
    orders = before.infinite_zero_orders
    # q_max - q_k + 1 lags in front of channel k, plus one on each of the m - p extra inputs
    assert pre.n_p == sum(orders[-1] - q for q in orders) + model.m
    augmented = precomp.augment(model, pre.A_p, pre.B_p, pre.C_p)
    after = system_structure(augmented.A, augmented.B, augmented.C)
    assert after.infinite_zero_orders == (orders[-1] + 1,) * model.p == pre.orders_after
    assert precomp.same_zeros(before.invariant_zeros, after.invariant_zeros)
    report = analyze(augmented)
    assert report.stabilizable and report.observable and report.minimum_phase
    assert report.right_invertible and report.uniform_rank
    # the lags: A_p Hurwitz, no pole faster than the spread allows, P(0) orthogonal (unit DC gain)
    poles = np.linalg.eigvals(pre.A_p)
    a = precomp.lag_pole(model)
    assert np.all(np.abs(poles.imag) == 0) and np.all(poles.real <= -a * (1 - 1e-12))
    P0 = pre.C_p @ np.linalg.solve(-pre.A_p, pre.B_p)
    np.testing.assert_allclose(P0.T @ P0, np.eye(model.m), atol=1e-12)


@pytest.mark.parametrize("seed", range(WIDE_BANK_SIZE))
def test_a_wide_agent_gets_a_verified_precompensator(seed):
    model = wide_nonuniform_rank_system(seed)
    assert model.p < model.m and not analyze(model).uniform_rank
    assert analyze(model).right_invertible and analyze(model).minimum_phase
    pre = precomp.build(model)
    _check_construction(model, pre)
    assert len(set(np.round(np.linalg.eigvals(pre.A_p).real, 9))) == pre.n_p  # distinct poles
    design = synthesize_collaborative(model, d=0.2, precompensator="auto")
    assert design.model.n == model.n + pre.n_p and design.model.m == model.m
    assert design.are0_residual < 1e-9 * max(1.0, np.linalg.norm(design.Q, 2) ** 2)


def test_equal_lag_poles_lose_observability_on_a_wide_agent(monkeypatch):
    """Why a wide agent's lags have distinct poles: a pole of A_p whose eigenvectors reach more
    than p input directions meets the right kernel of G at that pole, a mode y cannot see."""
    model = wide_nonuniform_rank_system(0)
    monkeypatch.setattr(precomp, "LAG_SPREAD", 0.0)
    with pytest.raises(DesignError, match=r"\(C~, A~\) is not observable"):
        precomp.build(model)


def test_the_lag_pole_avoids_a_zero_of_the_agent():
    """y1 = x1, x1' = u1 + x0, x0' = -5 x0 - x1; y2 = x2, x2' = x3, x3' = u2: orders (1, 2),
    A's fastest mode -4.79 and an invariant zero at -5, where a lag at -LAG_POLE would cancel
    it."""
    A = np.zeros((4, 4))
    A[0, 1] = 1.0  # x1' = x0 + u1
    A[1, 1], A[1, 0] = -precomp.LAG_POLE, -1.0  # x0' = -5 x0 - x1
    A[2, 3] = 1.0
    B = np.array([[1.0, 0], [0, 0], [0, 0], [0, 1]])
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0]])
    model = AgentModel.from_matrices(A, B, C, B)
    assert precomp.same_zeros(system_structure(A, B, C).invariant_zeros, [-precomp.LAG_POLE])
    assert precomp.lag_pole(model) == precomp.LAG_POLE * precomp.LAG_POLE_STEP
    _check_construction(model, precomp.build(model))


def test_the_example_scenario():
    scenario = load_scenario("config/examples/collab_mixed_degrees_n4.yaml")

    design = synthesize(scenario.model, scenario.protocol)
    pre = design.precompensator
    assert pre.orders_before == (1, 2) and pre.orders_after == (3, 3)
    assert pre.zeros_after == pytest.approx((-2.0 + 0j,))
    json = design.to_json()
    assert json["infinite_zero_orders"] == [1, 2]
    assert json["invariant_zeros"] == [[pytest.approx(-2.0), 0.0]]
    assert json["precompensator"]["infinite_zero_orders"] == [3, 3]
    assert np.array(json["Q"]).shape == (7, 7)


def test_p_alpha_refinement_of_an_augmented_agent_is_exact_and_batch_independent():
    # n > KRONECKER_MAX_N: Bartels-Stewart agent by agent
    design = synthesize_collaborative(nonuniform_rank_system(1), d=0.2, precompensator="auto")
    solver = design.p_alpha_solver()
    assert design.model.n > 5
    alphas = np.linspace(1.0, 1.3, 5)
    start = np.repeat(solver.cold(1.0)[None], alphas.size, axis=0)
    batch = solver.refine(alphas, start)
    single = np.concatenate([solver.refine(alphas[i:i + 1], start[i:i + 1])
                             for i in range(alphas.size)])
    assert np.array_equal(batch, single)
    for a, P in zip(alphas, batch, strict=True):
        assert np.max(np.abs(P - solver.cold(a))) < 1e-9 * np.max(np.abs(P))


def _ill_conditioned_refinement():
    """Bank agent 33 without the precompensator: its P_alpha(20) has cond 1.8e6 and the
    Lyapunov solves of Newton-Kleinman a roundoff floor of 1e-11 to 1e-10 in relative change,
    above NEWTON_RTOL (before the floor stop the refinement ran all NEWTON_MAX_ITER solves)."""
    design = synthesize_collaborative(nonuniform_rank_system(33), d=1.0, alpha0=20.0,
                                      precompensator="none")
    return design, design.p_alpha_solver()


def test_newton_kleinman_stops_on_its_roundoff_floor():
    design, solver = _ill_conditioned_refinement()
    P0 = solver.cold(20.0)
    alphas = 20.0 * np.exp(np.array([0.001, 0.01, 0.02]))  # the table's step is 0.02 in u
    P, count, change, reason = solver.refine(alphas, np.repeat(P0[None], alphas.size, axis=0),
                                             stats=True)
    # measured: 11-12 solves (quadratic phase, then NEWTON_FLAT_STEPS flat steps), was 50
    assert np.all(reason == riccati.STOP_FLOOR) and np.all(count <= 14), (reason, count)
    assert np.all(change > NEWTON_RTOL)  # the tolerance alone was never met here
    residual = solver.residual(alphas, P)
    assert np.all(residual <= riccati.NEWTON_RESIDUAL), residual  # (are), checked in refine
    for a, Pa in zip(alphas, P, strict=True):
        Pa_scale = np.max(np.abs(Pa))
        residual_here = solver.A_eps.T @ Pa + Pa @ solver.A_eps - a * Pa @ solver.BBt @ Pa
        # the same residual evaluated in another order (itself at roundoff: a factor ~2 apart)
        assert np.max(np.abs(residual_here + solver.CtC)) <= riccati.NEWTON_RESIDUAL * Pa_scale
        # scipy's CARE agrees to the agent's conditioning (cond 1.8e6): measured <= 1.3e-10
        assert np.max(np.abs(Pa - solver.cold(a))) < 1e-9 * Pa_scale
    # a well-conditioned agent still stops on the tolerance, with the plain iteration's bits
    design6 = synthesize_collaborative(nonuniform_rank_system(6), d=1.0, alpha0=20.0,
                                       precompensator="none")
    solver6 = design6.p_alpha_solver()
    start6 = np.repeat(solver6.cold(20.0)[None], alphas.size, axis=0)
    P6, count6, change6, reason6 = solver6.refine(alphas, start6, stats=True)
    assert np.all(reason6 == riccati.STOP_TOLERANCE) and np.all(change6 <= NEWTON_RTOL)
    assert np.all(count6 <= 6)


def test_a_floor_stop_whose_residual_is_too_large_falls_back_to_the_cold_solve(monkeypatch):
    _, solver = _ill_conditioned_refinement()
    alphas = 20.0 * np.exp(np.array([0.001, 0.01]))
    start = np.repeat(solver.cold(20.0)[None], alphas.size, axis=0)
    monkeypatch.setattr(riccati, "NEWTON_RESIDUAL", 1e-16)  # no iterate can meet it
    P, count, change, reason = solver.refine(alphas, start, stats=True)
    assert np.all(reason == riccati.STOP_COLD) and np.all(change == 0.0)
    for a, Pa in zip(alphas, P, strict=True):
        assert np.array_equal(Pa, solver.cold(a))


def test_one_flat_step_or_a_jump_does_not_stop_on_the_floor(monkeypatch):
    # with one flat step allowed (the rule this replaces) agent 33 stops a solve earlier than
    # with two; with a growth bound below 1 a non-decreasing step is never flat: no floor stop
    _, solver = _ill_conditioned_refinement()
    alphas = 20.0 * np.exp(np.array([0.001, 0.01, 0.02]))
    start = np.repeat(solver.cold(20.0)[None], alphas.size, axis=0)
    _, count2, _, _ = solver.refine(alphas, start, stats=True)
    monkeypatch.setattr(riccati, "NEWTON_FLAT_STEPS", 1)
    _, count1, _, reason1 = solver.refine(alphas, start, stats=True)
    assert np.all(count1 < count2), (count1, count2)
    monkeypatch.setattr(riccati, "NEWTON_FLAT_GROWTH", 0.5)  # a non-decrease is a "jump"
    _, count0, _, reason0 = solver.refine(alphas, start, stats=True)
    assert not np.any(reason0 == riccati.STOP_FLOOR)
    assert np.all(count0 == riccati.NEWTON_MAX_ITER)


def test_p_alpha_table_of_an_ill_conditioned_agent_resolves_only_its_roundoff():
    # the continuous engine's table: its midpoint test at TABLE_RTOL = 1e-10 chased the
    # roundoff of the exact solves (745 nodes on [20, 23] instead of 8, ~4 s of CPU)
    from deltasync_ros.run.continuous import PAlphaTable

    design, solver = _ill_conditioned_refinement()
    table = PAlphaTable(solver, 20.0)
    table(np.array([23.0]))
    assert table.u.size <= 16, table.u.size
    for a in (20.3, 21.7, 22.95):
        exact = solver.cold(a)
        assert np.max(np.abs(table(np.array([a]))[0] - exact)) < 1e-8 * np.max(np.abs(exact))


def test_p_alpha_table_loosens_only_on_a_floor_stop(monkeypatch):
    # a refinement that runs out of solves gives the table scipy's CARE and no loosening
    from deltasync_ros.run import continuous

    _, solver = _ill_conditioned_refinement()
    colds = []
    cold = solver.cold
    monkeypatch.setattr(solver, "cold", lambda a: colds.append(a) or cold(a))
    monkeypatch.setattr(riccati, "NEWTON_MAX_ITER", 2)
    table = continuous.PAlphaTable(solver, 20.0, step=0.002)
    P, D, noise = table._exact(math.log(20.04), table.P[0])
    assert noise == 0.0 and colds[-1] == pytest.approx(20.04)
    assert np.array_equal(P, cold(20.04))
    monkeypatch.setattr(riccati, "NEWTON_MAX_ITER", 50)
    colds.clear()
    P, D, noise = table._exact(math.log(20.04), table.P[0])
    assert not colds and 0 < noise <= riccati.NEWTON_STAGNATION  # a floor stop
    # the loosened midpoint tolerance is capped at TABLE_FLOOR_CAP whatever the floor: with a
    # factor that would accept 1e-2, and steps of 1 in log(alpha) to alpha = 60, the table still
    # meets the cap between its nodes (measured 7.8e-9 with 24 nodes; uncapped 2.5e-5 with 3)
    monkeypatch.setattr(continuous, "TABLE_FLOOR", 1e9)
    table = continuous.PAlphaTable(solver, 20.0, step=1.0)
    table(np.array([60.0]))
    mids = np.exp(0.5 * (table.u[1:] + table.u[:-1]))
    for a, Pa in zip(mids, table(mids), strict=True):
        exact = cold(a)
        assert np.max(np.abs(Pa - exact)) < 3 * continuous.TABLE_FLOOR_CAP * np.max(np.abs(exact))


def _dc_gain(design, alpha=20.0):
    """max over the graph gains g = 1, 2, 3 of ||C (A - g B K)^{-1} E|| with K of (are) at alpha:
    the attenuation of a constant disturbance under the (protocol2.4) feedback."""
    A, B, C, E = design.model.A, design.model.B, design.model.C, design.model.E
    K = alpha * B.T @ design.p_alpha_solver().cold(alpha)
    return max(np.linalg.norm(C @ np.linalg.solve(A - g * B @ K, E), 2) for g in (1, 2, 3))


def _integrators(model):
    """The construction with every lag a / (s + a) replaced by 1 / s (the first version's)."""
    A_p, B_p, C_p = precomp.construct(model)
    a = precomp.lag_pole(model)
    np.testing.assert_allclose(np.diag(A_p), -a)  # square agent: equal poles
    return (A_p + a * np.eye(A_p.shape[0])) / a, B_p / a, C_p


def test_lags_attenuate_better_than_integrators_at_the_starting_gain():
    """Why the delays are lags: at alpha = 20 the integrators' DC gain from w to y is larger,
    the plain design's (no precompensator) smaller (README, Theorem 2a)."""
    for seed in (0, 1, 6):
        model = nonuniform_rank_system(seed)
        lags = synthesize_collaborative(model, d=1.0, precompensator="auto")
        integrators = synthesize_collaborative(model, d=1.0,
                                               precompensator=_integrators(model))
        plain = synthesize_collaborative(model, d=1.0, precompensator="none")
        assert integrators.precompensator.orders_after == lags.precompensator.orders_after
        assert _dc_gain(plain) < _dc_gain(lags) < _dc_gain(integrators) / 1.5, seed


# One agent of each structure that the frozen-gain analysis (bank.quasi_static_level) puts well
# below delta at the starting gains: m = 2 stable (6), m = 3 unstable (3), m = 2 unstable (18,
# max Re lambda(A) = 2.79, which diverged in the lock-step engine at dt = 0.002), m = 3 neutral
# (1), m = 2 neutral (4).
@pytest.mark.parametrize("seed", [6, 3, 18, 1, 4])
def test_bank_agents_reach_delta_with_the_precompensator(seed):
    """N = 3 on a directed graph, chirp disturbance, 3 s, the continuous engine (the closed loop
    of the theorem; bank.py; the whole bank and the conjecture are in
    scripts/bench_precompensator): delta reached over the last 20 %, no failure."""
    record = run_bank_agent(seed, engine="continuous")
    assert record["designed"] and record["failure"] is None, record
    assert record["coherent"], record
    assert record["max_zeta_tail"] <= record["delta"], record
    assert record["max_czeta_tilde_tail"] <= record["delta"], record
    if seed == 18:  # unstable A: it reaches delta with the gains it starts with
        assert record["rho_max"] < 2.0 and record["gains_settled"], record


def test_a_bank_agent_reaches_delta_in_the_lock_step_engine():
    """The reference engine (held samples over dt = 0.002) on agent 6, which it passes too."""
    record = run_bank_agent(6, engine="lockstep")
    assert record["designed"] and record["failure"] is None, record
    assert record["coherent"] and record["max_zeta_tail"] <= record["delta"], record


def test_a_bank_miss_is_the_level_the_frozen_gains_predict():
    """Agent 23 (m = 3, orders (2, 3, 3) -> (4, 4, 4), A stable, ||C E|| = 11.6) misses delta.
    With rho_i and alpha_i frozen the network is LTI: the level a slowly varying disturbance
    drives zeta to, over the last 20 % of 3 s, is above delta at every alpha a 3 s run reaches
    (alpha_i(0) = 20, rate <= 1), whatever rho is; on the chirp's first period (63 s) it is above
    delta/2 (where (protocol2.3) would stop alpha) even at alpha = 10^6 (README, "Why the
    misses miss")."""
    scenario = bank_scenario(23)
    design = synthesize(scenario.model, scenario.protocol)
    tail, period = np.linspace(2.4, 3.0, 61), np.linspace(0.0, 63.0, 631)
    level = quasi_static_level(design, scenario, 23.0, tail)
    assert level > 2 * design.delta
    # rho only scales the observer injection: the level is the alpha loop's
    for rho in (0.3, 100.0):
        assert quasi_static_level(design, scenario, 23.0, tail, rho=rho) == pytest.approx(
            level, rel=0.03)
    assert quasi_static_level(design, scenario, 1e6, period) > design.delta / 2
    # with the observer off (rho = 0) an unstable agent's frozen network is not Hurwitz: refused
    unstable = bank_scenario(18)
    with pytest.raises(UnstableFrozenNetwork, match="frozen network unstable"):
        quasi_static_level(synthesize(unstable.model, unstable.protocol), unstable, 20.0, tail,
                           rho=0.0)
    # the quasi-static level is the frozen network's response within 15 %
    times, zeta = frozen_run(design, scenario, 23.0, 3.0)
    assert np.max(zeta[times >= 2.4]) == pytest.approx(level, rel=0.15)


def test_the_bench_refuses_a_bad_agent_list_in_one_line():
    import os
    import subprocess
    import sys

    script = os.path.join(os.path.dirname(__file__), "..", "..", "scripts",
                          "bench_precompensator")
    result = subprocess.run([sys.executable, script, "--seeds", "12,x"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2 and result.stdout == ""
    assert "--seeds: expected comma-separated integers, found '12,x'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    for bad, message in ((["--frozen", "100"], "--frozen: only with --quasi-static"),
                         (["--quasi-static", "--frozen", "1"], "--frozen: expected a horizon"),
                         (["--eta-margin", "nan"], "--eta-margin: expected a positive number"),
                         (["--eta-margin", "3", "--eta-rule", "loop"],
                          "--eta-margin: only with --eta-rule margin"),
                         (["--against", "a.jsonl", "b.jsonl"], "--against: only with --readme"),
                         (["--engine", "lockstep", "--method", "Radau"],
                          "--method: only with --engine continuous")):
        result = subprocess.run([sys.executable, script, *bad], capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 2 and result.stdout == "", bad
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1, bad


def _paper_agent():
    """Example 2's agent (agent-g-noise-Example2), the collaborative paper scenarios'."""
    A = np.array([[-1.0, 1, 0], [0, -2, 1], [0, 0, -3]])
    B = np.ones((3, 1))
    C = np.array([[1.0, 0, 1]])
    return AgentModel.from_matrices(A, B, C, np.array([[1.0], [0], [1]]))


@pytest.mark.parametrize("model, way, alpha0, limited_by", [
    (nonuniform_rank_system(6), "auto", 20.0, "loop"),
    (nonuniform_rank_system(0), "auto", 20.0, "conditioning"),
    (nonuniform_rank_system(44), "auto", 20.0, "floor"),
    (nonuniform_rank_system(24), "none", 20.0, "conditioning"),
    (_paper_agent(), None, 1.0, "loop"),
])
def test_the_loop_eta_rule(model, way, alpha0, limited_by):
    """collaborative.loop_eta, the candidate rule that is not the default (README, "The eta
    rule"): the observer A - Q C^T C has the modes -(lambda_i(A) + eta); the rule puts its
    slowest LOOP_ETA_FACTOR times as fast as the fastest mode of the (are) loop at alpha0, or
    stops at the largest eta that keeps Q inside the guard's range shrunk by LOOP_ETA_Q_SAFETY,
    and never goes below the design's rule."""
    design = synthesize_collaborative(model, d=1.0, alpha0=alpha0, precompensator=way)
    A, B, C = design.model.A, design.model.B, design.model.C
    rule = loop_eta(A, B, C, design.epsilon, alpha0)
    assert rule.limited_by == limited_by
    floor = smallest_eta(A) + ETA_MARGIN
    low, high = Q_EIG_MIN * LOOP_ETA_Q_SAFETY, Q_EIG_MAX / LOOP_ETA_Q_SAFETY

    def eigs_of_q(eta):
        return np.linalg.eigvalsh(are0_solution(A, C, eta))

    # the identity the rule rests on (the observer's modes are clustered like A's, so computed
    # eigenvalues of A - Q C^T C carry errors of order eps^(1/k) times ||Q C^T C||)
    Q = are0_solution(A, C, rule.eta)
    slowest = rule.eta + float(np.min(np.linalg.eigvals(A).real))
    observer = np.linalg.eigvals(A - Q @ C.T @ C)
    assert float(np.min(-observer.real)) == pytest.approx(slowest, rel=1e-3)
    loop = np.linalg.eigvals(A + design.epsilon * np.eye(A.shape[0])
                             - alpha0 * B @ B.T @ design.p_alpha_solver().cold(alpha0))
    assert rule.loop_speed == pytest.approx(np.max(np.abs(loop)))
    if limited_by == "floor":  # even the design's rule is outside the safe range: kept as is
        eigs = eigs_of_q(floor)
        assert rule.eta == floor and not low <= eigs[0] <= eigs[-1] <= high
        return
    eigs = eigs_of_q(rule.eta)
    assert low <= eigs[0] and eigs[-1] <= high and rule.eta >= floor
    if limited_by == "loop":
        assert slowest >= LOOP_ETA_FACTOR * rule.loop_speed * (1 - 1e-9)
        assert rule.eta == rule.target
    else:  # the largest eta below the target that keeps Q inside (to the bisection's 0.2 %)
        assert rule.eta < rule.target and slowest < LOOP_ETA_FACTOR * rule.loop_speed
        assert eigs_of_q(rule.eta * 1.002)[-1] > high


def test_protocol_eta_loop_selects_the_loop_rule():
    """protocol.eta: loop designs with collaborative.loop_eta for the agent as designed (the
    augmented one here), at the design's eps and alpha0; the default stays the margin rule and
    its design --json (hence its bags) has no eta_rule key; bad values are refused."""
    import os

    import yaml

    path = os.path.join(os.path.dirname(__file__), "..", "..", "config", "examples",
                        "collab_mixed_degrees_n4.yaml")
    with open(path) as handle:
        data = yaml.safe_load(handle)
    default = load_scenario(path)
    plain = synthesize(default.model, default.protocol)
    data["protocol"]["eta"] = "loop"
    scenario = parse_scenario(data, name="loop")
    assert scenario.protocol.eta == "loop"
    design = synthesize(scenario.model, scenario.protocol)
    A, B, C = design.model.A, design.model.B, design.model.C
    rule = loop_eta(A, B, C, design.epsilon, design.alpha0)
    assert design.eta == rule.eta > plain.eta == smallest_eta(A) + ETA_MARGIN
    assert design.eta_rule == "loop" and design.eta_loop == rule
    assert design.epsilon == plain.epsilon and design.model.n == plain.model.n
    out = design.to_json()
    assert out["eta_rule"] == "loop" and out["eta_loop"]["limited_by"] == rule.limited_by
    assert "eta_rule" not in plain.to_json() and plain.eta_rule == "margin"
    for bad, message in (("fast", "protocol.eta: expected a number > 0 or loop, found"),
                         (-1.0, "protocol.eta: expected a number > 0")):
        data["protocol"]["eta"] = bad
        with pytest.raises(ScenarioError, match=message):
            parse_scenario(data, name="bad")
    data["protocol"].update(eta="loop", Q=np.eye(4).tolist())
    with pytest.raises(ScenarioError, match="protocol.Q: an override of Q needs a numeric"):
        parse_scenario(data, name="bad")
    with pytest.raises(DesignError, match="protocol.eta: expected a number > 0 or loop"):
        synthesize_collaborative(_paper_agent(), d=1.0, eta="fast")


def test_a_failure_inside_loop_eta_names_protocol_eta_loop(monkeypatch):
    # loop_eta runs before the design's own alpha0 checks: a CARE failure in it (A_eps,
    # sqrt(alpha0) B not stabilizable, say) is reported as the loop rule's, not as a bare CARE
    def failing(self, alpha):
        raise np.linalg.LinAlgError("Failed to find a finite solution.")

    monkeypatch.setattr(PAlphaSolver, "cold", failing)
    with pytest.raises(DesignError, match="^protocol.eta: loop: Failed to find a finite"):
        synthesize_collaborative(_paper_agent(), d=1.0, eta="loop")


def test_the_bench_prints_the_pass_count(tmp_path):
    """scripts/bench_precompensator on one short agent (32: m = 2, orders (1, 2), A stable; the
    continuous engine, 3 s): its line, its --out record, and the pass count they give."""
    import json
    import os
    import subprocess
    import sys

    script = os.path.join(os.path.dirname(__file__), "..", "..", "scripts",
                          "bench_precompensator")
    out = tmp_path / "records.jsonl"
    result = subprocess.run([sys.executable, script, "--seeds", "32", "--out", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    (record,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert record["designed"] and record["coherent"], record
    assert record["max_zeta_tail"] <= record["delta"], record
    lines = result.stdout.splitlines()
    assert any(line.startswith("  agent  32") and "delta reached" in line for line in lines)
    assert any(line.startswith("precompensator auto: 1 agents, designed 1, delta reached 1/1")
               for line in lines), result.stdout
