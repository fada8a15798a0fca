"""Boxes (protocol2.1)-(protocol2.4): (are0), eta, eps, P_alpha, and the published example 2."""

import numpy as np
import pytest
from systems import assumption2_system, assumption2_violation

from deltasync_ros.design.collaborative import (
    ETA_MARGIN,
    are0_residual,
    are0_solution,
    smallest_eta,
    synthesize_collaborative,
)
from deltasync_ros.design.riccati import PAlphaSolver
from deltasync_ros.errors import AssumptionError, DesignError
from deltasync_ros.model import invariant_zeros, is_minimum_phase

PAPER = "config/paper/collab_vicsek_n5.yaml"
Q_PRINTED = np.array(
    [[0.4117, 0.1136, 0.0086], [0.1136, 0.2997, 0.0553], [0.0086, 0.0553, 0.1792]]
)
QCT_PRINTED = np.array([[0.4203], [0.1689], [0.1879]])  # (protocol-example2)


@pytest.fixture(scope="module")
def paper(load_paper):
    return load_paper("collab_vicsek_n5")


def test_published_Q_does_not_solve_are0_for_eta_1(paper):
    """Paper discrepancy: no Q > 0 solves (are0) for eta = 1, since A + I/2 is Hurwitz."""
    scenario, design = paper
    A, C = scenario.model.A, scenario.model.C
    assert smallest_eta(A) == pytest.approx(6.0)
    residual = are0_residual(A, C, Q_PRINTED, 1.0)
    assert np.max(np.abs(residual)) > 0.9  # far from a rounding effect of 4 printed decimals
    with pytest.raises(DesignError, match=r"no positive definite solution for eta=1"):
        are0_solution(A, C, 1.0)
    # ...but it satisfies the Riccati inequality that the proof of Lemma lem1col uses
    assert np.max(np.linalg.eigvalsh(residual)) < -0.35
    assert design.Q_source == "override (Riccati inequality)"
    assert any("does not solve (are0)" in w for w in design.warnings)
    assert any("needs eta > 6" in w for w in design.warnings)


def test_published_QCt_follows_from_published_Q(paper):
    _, design = paper
    # 0.1879 printed vs 0.0086 + 0.1792 = 0.1878 from the printed Q: rounding of Q itself
    assert np.max(np.abs(design.QCt - QCT_PRINTED)) <= 1.01e-4
    B = design.model.B
    assert np.array_equal(B @ B.T, np.ones((3, 3)))  # printed B B^T in (protocol-example2)


def test_paper_example2_structure(paper):
    scenario, design = paper
    zeros = np.sort_complex(invariant_zeros(scenario.model.A, scenario.model.B, scenario.model.C))
    assert np.allclose(
        zeros, np.sort_complex(np.array([-9 - 1j * np.sqrt(15), -9 + 1j * np.sqrt(15)]) / 4)
    )
    assert all(design.assumptions.values())
    assert design.delta == pytest.approx(2 * np.sqrt(0.5))
    shifted = scenario.model.A + design.epsilon * np.eye(3)
    assert is_minimum_phase(shifted, scenario.model.B, scenario.model.C)


def test_are0_design_without_published_Q(paper):
    scenario, _ = paper
    design = synthesize_collaborative(scenario.model, d=0.5)
    assert design.eta == pytest.approx(smallest_eta(scenario.model.A) + ETA_MARGIN)
    assert np.all(np.linalg.eigvalsh(design.Q) > 0)
    assert design.are0_residual < 1e-9
    assert design.Q_source == "are0"
    assert design.warnings == ()


def test_eta_given_is_verified(paper):
    scenario, _ = paper
    with pytest.raises(DesignError, match="protocol.eta"):
        synthesize_collaborative(scenario.model, d=0.5, eta=1.0)
    design = synthesize_collaborative(scenario.model, d=0.5, eta=8.0)
    assert design.are0_residual < 1e-9


def test_Q_override_that_violates_the_inequality_is_refused(paper):
    scenario, _ = paper
    with pytest.raises(DesignError, match="Riccati inequality"):
        synthesize_collaborative(scenario.model, d=0.5, eta=20.0, Q=np.eye(3))
    with pytest.raises(DesignError, match="positive definite"):
        synthesize_collaborative(scenario.model, d=0.5, eta=1.0, Q=-np.eye(3))


def test_epsilon_given_is_verified(paper):
    scenario, _ = paper
    # the zeros are at real part -9/4: eps = 3 makes A + eps I non-minimum-phase
    with pytest.raises(DesignError, match="protocol.epsilon"):
        synthesize_collaborative(scenario.model, d=0.5, epsilon=3.0)
    assert synthesize_collaborative(scenario.model, d=0.5, epsilon=0.5).epsilon == 0.5


@pytest.mark.parametrize("alpha", [0.05, 1.0, 7.5, 300.0])
def test_p_alpha_solves_are_and_decreases(paper, alpha):
    scenario, design = paper
    A, B, C = scenario.model.A, scenario.model.B, scenario.model.C
    solver = design.p_alpha_solver()
    P = solver.cold(alpha)
    eps = design.epsilon
    residual = A.T @ P + P @ A - alpha * P @ B @ B.T @ P + 2 * eps * P + C.T @ C
    assert np.max(np.abs(residual)) < 1e-9 * max(1.0, np.max(np.abs(P)))
    assert np.all(np.linalg.eigvalsh(solver.cold(2 * alpha)) <= np.linalg.eigvalsh(P) + 1e-12)
    assert np.all(np.linalg.eigvalsh(P - solver.cold(2 * alpha)) >= -1e-12)


def test_p_alpha_newton_is_exact_and_batch_independent(paper):
    scenario, design = paper
    solver = design.p_alpha_solver()
    alphas = np.linspace(1.0, 1.3, 17)
    start = np.repeat(solver.cold(1.0)[None], alphas.size, axis=0)
    batch = solver.refine(alphas, start)
    single = np.concatenate(
        [solver.refine(alphas[i : i + 1], start[i : i + 1]) for i in range(alphas.size)]
    )
    assert np.array_equal(batch, single)
    for a, P in zip(alphas, batch, strict=True):
        assert np.max(np.abs(P - solver.cold(a))) < 1e-12


@pytest.mark.parametrize("seed", range(54))
def test_random_valid_agents(seed):
    model = assumption2_system(seed)
    design = synthesize_collaborative(model, d=0.2)
    A, B, C = model.A, model.B, model.C
    assert all(design.assumptions.values())
    assert np.all(np.linalg.eigvalsh(design.Q) > 0)
    assert design.are0_residual < 1e-9 * max(1.0, np.linalg.norm(design.Q, 2) ** 2)
    shifted = A + design.epsilon * np.eye(model.n)
    assert design.epsilon > 0 and is_minimum_phase(shifted, B, C)
    solver = PAlphaSolver(A, B, C, design.epsilon)
    for alpha in (0.5, 4.0):
        P = solver.cold(alpha)
        res = A.T @ P + P @ A - alpha * P @ B @ B.T @ P + 2 * design.epsilon * P + C.T @ C
        assert np.max(np.abs(res)) < 1e-9 * max(1.0, np.max(np.abs(P)), np.max(np.abs(A)))
        assert np.all(np.linalg.eigvalsh(P) > 0)
        assert np.max(np.linalg.eigvals(shifted - alpha * B @ B.T @ P).real) < 0


FAMILIES = [
    ("stabilizable", "Assumption 2.1 (stabilizable)"),
    ("observable", "Assumption 2.1 (observable)"),
    ("right_invertible", "Assumption 2.2 (right-invertible)"),
    ("minimum_phase", "Assumption 2.2 (minimum-phase)"),
    ("uniform_rank", "Theorem 2 (uniform rank)"),
]


@pytest.mark.parametrize("item,label", FAMILIES)
@pytest.mark.parametrize("seed", range(8))
def test_random_invalid_agents_are_refused_naming_the_assumption(item, label, seed):
    model = assumption2_violation(seed, item)
    with pytest.raises(AssumptionError) as info:
        synthesize_collaborative(model, d=0.5)
    assert info.value.assumption == label
    assert "\n" not in str(info.value)
    if item == "uniform_rank":
        assert "precompensator" in str(info.value)
    if item == "minimum_phase":
        assert "invariant zero at +0.5" in str(info.value)


def test_the_paper_agents_refine_on_the_tolerance_only(monkeypatch):
    """Newton-Kleinman's floor stop and the P_alpha table's loosening are never reached by the
    paper's collaborative agents: over alpha0 to 100 at the table's steps every refinement
    stops on NEWTON_RTOL (no floor stop, no maxiter, no cold fallback), and the table has the
    same nodes and bits with TABLE_FLOOR off. The config/paper/collab_*.yaml designs share
    one (A_eps, B, C) and alpha0; the test checks that and runs each distinct one."""
    import glob

    from deltasync_ros.design import riccati, synthesize
    from deltasync_ros.run import continuous
    from deltasync_ros.scenario import load_scenario

    paths = sorted(glob.glob("config/paper/collab_*.yaml"))
    assert len(paths) >= 8
    distinct = {}
    for path in paths:
        scenario = load_scenario(path)
        design = synthesize(scenario.model, scenario.protocol)
        solver = design.p_alpha_solver()
        key = (solver.A_eps.tobytes(), solver.B.tobytes(), solver.CtC.tobytes(), design.alpha0)
        distinct.setdefault(key, (path, solver, design.alpha0))
    assert len(distinct) == 1, [v[0] for v in distinct.values()]  # one agent, as said above
    for path, solver, alpha0 in distinct.values():
        reasons, changes = [], []
        refine = solver.refine

        def recording(alpha, P_start, stats=False, refine=refine, reasons=reasons,
                      changes=changes):
            P, count, change, reason = refine(alpha, P_start, stats=True)
            reasons.extend(reason.tolist())
            changes.extend(change.tolist())
            return (P, count, change, reason) if stats else P

        monkeypatch.setattr(solver, "refine", recording)
        # the table's steps, each refined from the previous P_alpha as the table and kernel do
        us = np.arange(np.log(alpha0), np.log(100.0) + 0.02, 0.02)
        P = solver.cold(float(np.exp(us[0])))
        for u in us[1:]:
            P = solver.refine(np.array([np.exp(u)]), P[None])[0]
        table = continuous.PAlphaTable(solver, alpha0)
        table(np.array([100.0]))
        assert reasons and set(reasons) == {riccati.STOP_TOLERANCE}, (path, set(reasons))
        assert max(changes) <= riccati.NEWTON_RTOL
        monkeypatch.setattr(continuous, "TABLE_FLOOR", 0.0)
        plain = continuous.PAlphaTable(solver, alpha0)
        plain(np.array([100.0]))
        monkeypatch.undo()
        assert np.array_equal(table.u, plain.u) and np.array_equal(table.P, plain.P), path
