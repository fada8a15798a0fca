"""``launch --realtime``: free-running agents on the wall clock, against the lock-step engine.

A real-time run cannot be bit-exact, so it is held to bounds (README, "Real time"):

- every sample used is at least PHASE dt old (it was taken at t_m <= t_k and used half a period
  after t_k) and, on this loaded 2-core machine at R = RTF, at most MAX_AGE_S old;
- with no added delay, the delta verdict is the lock-step verdict, and every rho_final is
  within the change that the lock-step engine shows when *every* neighbour sample is
  STALE_STEPS steps old for the whole run (a uniform extra hold, computed here), provided the
  run's own p99 age says its samples were no older than that. When no sample was stale at all
  the run is the lock-step run, bit for bit.
"""

from __future__ import annotations

import csv
import json
import subprocess

import numpy as np
import pytest
from conftest import PAPER

from deltasync_ros.cli.common import load_and_design
from deltasync_ros.kernel import step_times
from deltasync_ros.ros.realtime import PHASE
from deltasync_ros.run.lockstep import RunSetup, run_lockstep

RTF = 0.1  # a tenth of real time, so that a loaded 2-core CI machine keeps up ("Real time")
MAX_AGE_S = 0.5  # sim seconds: 50 steps of dt = 0.01
STALE_STEPS = 2
REALTIME_KEYS = {"rtf", "phase", "age_p50_s", "age_p99_s", "age_max_s", "age_min_s",
                 "samples_used", "late_p99_s", "late_max_s", "overruns", "agent_steps",
                 "samples_stale", "samples_missing", "w_sent_late"}


def _held_rho(scenario, design, t_final: float, stale: int) -> np.ndarray:
    """rho_final of the lock-step engine with every neighbour sample ``stale`` steps old."""
    run = RunSetup.build(scenario, design, t_final)
    state, history = run.state0, []
    for k in range(run.steps):
        history.append(run.kernel.outputs(state))
        sums = run.wiring.sums(history[max(0, k - stale)])
        w = run.disturbance.sample_nodes(step_times(k, run.dt, run.sim.substeps))
        _, state = run.kernel.advance(state, run.wiring.degree, sums, w, run.dt,
                                      run.sim.substeps)
    return np.asarray(run.kernel.rho(state))


def _relative(a, b) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = np.maximum(np.abs(b), 1e-9)
    return np.where(b == 0, np.abs(a - b), np.abs(a - b) / scale)


@pytest.mark.parametrize("stem, t_final, extra", [
    ("noncollab_vicsek_n5", 3.0, []),
    ("collab_vicsek_n5", 2.0, []),
    ("noncollab_vicsek_n25", 7.0, []),  # grouped: 2 agent processes
])
def test_realtime_against_lockstep(ros_runner, tmp_path, stem, t_final, extra):
    bag = tmp_path / "rt.mcap"
    result = ros_runner.launch(f"{PAPER}/{stem}.yaml", "--t-final", t_final, "--realtime",
                               "--rtf", RTF, "--out", bag, "--json", "--quiet", *extra,
                               timeout=240)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    rt = summary["realtime"]
    assert set(rt) == REALTIME_KEYS
    scenario, design = load_and_design(f"{PAPER}/{stem}.yaml", "test")
    dt, n = scenario.simulation.dt, scenario.n_agents
    steps = int(round(t_final / dt))
    edges = scenario.build_graph().number_of_edges()
    assert rt["agent_steps"] == n * (steps + 1)
    assert rt["samples_used"] + rt["samples_missing"] == edges * (steps + 1)
    print(f"{stem}: realtime {json.dumps(rt)}")
    # the age statistics: present, ordered, and within what the clock allows
    assert PHASE * dt - 1e-3 <= rt["age_min_s"] <= rt["age_p50_s"]
    assert rt["age_p50_s"] <= rt["age_p99_s"] <= rt["age_max_s"] < MAX_AGE_S
    # the log: one line per used sample (or per agent without neighbours) and step
    with open(tmp_path / "rt.realtime.csv", newline="") as handle:
        log = list(csv.DictReader(handle))
    roots = sum(1 for i in scenario.build_graph().nodes if scenario.build_graph().in_degree(i)
                == 0)
    assert len(log) == (edges + roots) * (steps + 1)
    ages = np.array([float(r["age_s"]) for r in log if r["age_s"]])
    assert ages.size == rt["samples_used"] and float(ages.max()) == rt["age_max_s"]
    # against the lock-step engine
    reference = run_lockstep(scenario, design, t_final=t_final, keep_trajectory=False).summary
    # each horizon is one at which the lock-step run reaches delta with a margin (tail
    # max||zeta||/delta 0.80, 0.28, 0.70), so that an equal verdict says something
    assert reference["coherent"] and reference["max_zeta_tail"] < 0.85 * reference["delta"]
    assert summary["coherent"] == reference["coherent"]
    change = _relative(summary["rho_final"], reference["rho_final"])
    if rt["samples_stale"] == 0 and rt["samples_missing"] == 0:
        assert summary["rho_final"] == reference["rho_final"]  # the lock-step run itself
    assert rt["age_p99_s"] <= (STALE_STEPS + PHASE) * dt + 0.01, \
        "this machine is too loaded for R = 0.1: the samples were older than the bound assumes"
    bound = _relative(_held_rho(scenario, design, t_final, STALE_STEPS),
                      reference["rho_final"]).max()
    print(f"{stem}: rho_final change {change.max():.3g}, bound {bound:.3g} (every sample "
          f"{STALE_STEPS} steps old); stale {rt['samples_stale']}/{rt['samples_used']}")
    assert change.max() <= bound


@pytest.mark.parametrize("args, message", [
    (["--rtf", "0.5"], "--rtf: only with --realtime"),
    (["--realtime", "--rtf", "0"], "--rtf: expected a number > 0"),
    (["--realtime", "--rtf", "nan"], "--rtf: expected a number > 0"),
])
def test_bad_realtime_options_exit_2(ros_runner, args, message):
    result = ros_runner.launch(f"{PAPER}/noncollab_vicsek_n5.yaml", *args)
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_realtime_with_a_network_section(ros_runner, tmp_path):
    # the section's delay comes on top of the real one: every sample is at least that old when
    # used; its loss pattern is the seed's (the bag records it); period: only its steps count
    text = open(f"{PAPER}/noncollab_vicsek_n5.yaml", encoding="utf-8").read()
    scenario = tmp_path / "net.yaml"
    scenario.write_text(text + "\nnetwork: {delay: 0.05, loss: 0.2, period: 0.02, seed: 4}\n")
    bag = tmp_path / "net.mcap"
    result = ros_runner.launch(scenario, "--t-final", 2, "--realtime", "--rtf", RTF, "--out",
                               bag, "--json", "--quiet", timeout=240)
    assert result.returncode == 0, result.stderr
    rt = json.loads(result.stdout)["realtime"]
    dt = 0.01
    print(f"network: realtime {json.dumps(rt)}")
    assert rt["age_min_s"] >= 0.05 + PHASE * dt - 1e-3
    assert rt["samples_stale"] == rt["samples_used"]  # a delay of 5 steps: all are older
    assert rt["age_max_s"] < MAX_AGE_S
    inspected = subprocess.run(ros_runner.command("inspect", bag, "--json"), env=ros_runner.env,
                               capture_output=True, text=True, timeout=120)
    assert inspected.returncode == 0, inspected.stderr
    network = json.loads(inspected.stdout)["network"]
    assert network["pattern_matches_seed"] is True
    assert 0 < network["lost"] < network["samples"]
    # only the period's steps publish: half of the steps, 4 edges each
    assert network["samples"] == 4 * 101
