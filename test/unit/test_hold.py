"""simulation.hold: the observed order of the zero and first holds against the continuous
reference, and the key itself."""

import dataclasses
import math
import os

import numpy as np
import pytest
import yaml

from deltasync_ros.design import synthesize
from deltasync_ros.run.continuous import run_continuous
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.scenario import load_scenario, loads_scenario

PAPER = os.path.join(os.path.dirname(__file__), "..", "..", "config", "paper")


def _scenario(stem: str, **protocol):
    with open(os.path.join(PAPER, f"{stem}.yaml"), encoding="utf-8") as handle:
        data = yaml.safe_load(handle)
    data["protocol"].update(protocol)
    scenario = loads_scenario(yaml.safe_dump(data), name=stem)
    return scenario, synthesize(scenario.model, scenario.protocol)


def _errors(scenario, design, t_final, hold, dts, Z_ref):
    errors = []
    for dt in dts:
        sim = dataclasses.replace(scenario.simulation, dt=dt, hold=hold)
        run = run_lockstep(dataclasses.replace(scenario, simulation=sim), design,
                           t_final=t_final, keep_trajectory=False)
        assert run.failure is None
        errors.append(float(np.max(np.abs(run.final_state.Z - Z_ref))))
    return errors


@pytest.mark.parametrize("stem, protocol", [
    # a fixed gain (d so large that rho_i' = 0): the linear sampled-data loop
    ("noncollab_vicsek_n5", {"d": 1e6, "rho0": 5.0}),
    # the gains adapt throughout (d tiny: rho_i' and alpha_i' never switch off), so the
    # extrapolated gain K_i = alpha_i B^T P_alpha_i is part of what is measured
    ("collab_vicsek_n5", {"d": 1e-7}),
])
def test_observed_order_is_one_for_zero_and_two_for_first_hold(stem, protocol):
    """The whole state at t_final against the continuous reference at dt, dt/2, dt/4."""
    scenario, design = _scenario(stem, **protocol)
    t_final, dts = 2.0, (0.04, 0.02, 0.01)
    reference = run_continuous(scenario, design, t_final=t_final, keep_trajectory=False)
    assert reference.failure is None
    Z_ref = reference.final_state.Z
    for hold, expected in (("zero", 1.0), ("first", 2.0)):
        errors = _errors(scenario, design, t_final, hold, dts, Z_ref)
        orders = [math.log2(a / b) for a, b in zip(errors, errors[1:], strict=False)]
        assert all(abs(order - expected) < 0.2 for order in orders), (hold, errors, orders)
    # and the first hold is the more accurate at every dt
    assert errors[-1] < 0.1 * _errors(scenario, design, t_final, "zero", dts[-1:], Z_ref)[0]


def test_hold_defaults_to_zero_and_reads_first():
    assert load_scenario(os.path.join(PAPER, "noncollab_vicsek_n5.yaml")).simulation.hold == \
        "zero"
    scenario, _ = _scenario("noncollab_vicsek_n5")
    with open(os.path.join(PAPER, "noncollab_vicsek_n5.yaml"), encoding="utf-8") as handle:
        data = yaml.safe_load(handle)
    data["simulation"]["hold"] = "first"
    assert loads_scenario(yaml.safe_dump(data), name="x").simulation.hold == "first"
    assert scenario.simulation.hold == "zero"


def test_first_hold_with_a_network_section_is_refused():
    from deltasync_ros.errors import ScenarioError

    with open(os.path.join(PAPER, "noncollab_vicsek_n5.yaml"), encoding="utf-8") as handle:
        data = yaml.safe_load(handle)
    data["simulation"]["hold"] = "first"
    data["network"] = {"delay": 0.02}
    with pytest.raises(ScenarioError, match="^simulation.hold: first is not available with a "
                       "network section; use hold: zero$"):
        loads_scenario(yaml.safe_dump(data), name="x")
