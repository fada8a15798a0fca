"""Reference engines: run summaries, the 16 paper scenarios, accuracy against solve_ivp."""

import dataclasses
import glob
import math

import numpy as np
import pytest

from deltasync_ros.cli.common import load_and_design
from deltasync_ros.run.continuous import run_continuous
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.run.summary import SummaryAccumulator, tail_start_index


@pytest.mark.parametrize("path", sorted(glob.glob("config/paper/*.yaml")))
def test_every_paper_scenario_runs_a_short_horizon(path, summary_keys):
    scenario, design = load_and_design(path, "test")
    result = run_lockstep(scenario, design, t_final=0.5, keep_trajectory=False)
    summary = result.summary
    assert result.failure is None
    assert summary_keys <= set(summary)
    assert summary["N"] == scenario.n_agents and summary["steps"] == 50
    assert len(summary["rho_final"]) == scenario.n_agents
    assert all(r >= 0 for r in summary["rho_final"])
    assert (summary["alpha_final"] is None) == (design.kind == "noncollaborative")
    assert math.isfinite(summary["max_zeta_tail"])


def _feed(acc, norms, czeta=None):
    for k, value in enumerate(norms):
        telemetry = {"zeta_norm": np.array([value, 0.0])}
        if czeta is not None:
            telemetry["czeta_tilde_norm"] = np.array([czeta[k], 0.0])
        acc.update(k, telemetry)


def test_coherent_after_is_the_first_time_after_the_last_violation():
    acc = SummaryAccumulator(
        n_agents=2, protocol="noncollaborative", steps=9, dt=0.5, d=0.1, delta=1.0
    )
    _feed(acc, [3, 2, 0.5, 1.5, 0.9, 0.2, 0.1, 0.1, 0.1, 0.1])
    s = acc.summary(rho_final=[0, 0], alpha_final=None, t_final=4.5, wall_s=1.0)
    assert s["coherent_after"] == 2.0  # last violation at k = 3 (t = 1.5)
    assert s["max_zeta_tail"] == 0.1 and s["coherent"]
    assert tail_start_index(9) == 8


def test_coherent_after_is_null_when_the_last_sample_violates():
    acc = SummaryAccumulator(
        n_agents=2, protocol="noncollaborative", steps=4, dt=1.0, d=0.1, delta=1.0
    )
    _feed(acc, [0.1, 0.1, 0.1, 0.1, 2.0])
    s = acc.summary(rho_final=[0, 0], alpha_final=None, t_final=4.0, wall_s=1.0)
    assert s["coherent_after"] is None and not s["coherent"]


def test_collaborative_verdict_needs_both_levels():
    acc = SummaryAccumulator(
        n_agents=2, protocol="collaborative", steps=4, dt=1.0, d=0.1, delta=1.0
    )
    _feed(acc, [0.1] * 5, czeta=[0.1, 0.1, 3.0, 0.1, 0.1])
    s = acc.summary(rho_final=[0, 0], alpha_final=[1, 1], t_final=4.0, wall_s=1.0)
    assert s["coherent_after"] == 3.0 and s["max_czeta_tilde_tail"] == 0.1


def _zeta_error(scenario, design, dt, reference, t_final, stride):
    sim = dataclasses.replace(scenario.simulation, dt=dt)
    run = run_lockstep(dataclasses.replace(scenario, simulation=sim), design, t_final=t_final)
    lock = run.trajectory.arrays()["zeta"]
    return float(np.max(np.abs(lock - reference[::stride])))


def test_lockstep_converges_at_first_order_to_the_continuous_solution():
    """The hold of neighbour samples over a step is a first-order scheme (README: accuracy)."""
    scenario, design = load_and_design("config/paper/noncollab_vicsek_n5.yaml", "test")
    t_final, fine = 2.0, 0.0025
    sim = dataclasses.replace(scenario.simulation, dt=fine)
    cont = run_continuous(dataclasses.replace(scenario, simulation=sim), design, t_final=t_final)
    reference = cont.trajectory.arrays()["zeta"]
    errors = [
        _zeta_error(scenario, design, dt, reference, t_final, round(dt / fine))
        for dt in (0.02, 0.01)
    ]
    order = math.log2(errors[0] / errors[1])
    assert 0.8 < order < 1.3, errors
    assert errors[1] < 5e-3


def test_a_run_without_a_tail_claims_nothing():
    """A run that stopped before the last 20 % (or before step 0) has no verdict."""
    acc = SummaryAccumulator(n_agents=2, protocol="collaborative", steps=10, dt=1.0, d=0.1,
                             delta=1.0)
    s = acc.summary(rho_final=[None, None], alpha_final=None, t_final=10.0, wall_s=0.1)
    assert s["coherent_after"] is None and s["max_zeta_tail"] is None and not s["coherent"]
    _feed(acc, [0.1, 0.1, 0.1], czeta=[0.1, 0.1, 0.1])  # stopped at t = 2 of 10
    s = acc.summary(rho_final=[0, 0], alpha_final=[1, 1], t_final=10.0, wall_s=0.1)
    assert s["coherent_after"] == 0.0 and s["max_zeta_tail"] is None
    assert s["max_czeta_tilde_tail"] is None and not s["coherent"]
