"""The distributed runtime with simulation.step: adaptive, and launch --check-dt.

The supervisor is the run's clock: it chooses dt_k from the telemetry with the rule of the
reference engine and sends it with w of step k. The bag of a launch must equal, bit for bit,
what ``run_lockstep`` computes in-process, dt_k included.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from conftest import REPO, TimedRecorder

from deltasync_ros.bag import read_bag
from deltasync_ros.cli.common import load_and_design
from deltasync_ros.run.lockstep import run_lockstep

TIMING_KEYS = {"wall_s", "steps_per_s"}


def _adaptive(tmp_path, stem: str, **graph) -> str:
    data = yaml.safe_load(open(f"{REPO}/config/paper/{stem}.yaml"))
    data["graph"].update(graph)
    data["simulation"] = {"t_final": 0.5, "step": "adaptive", "tolerance": 0.005, "seed": 1}
    path = tmp_path / f"{stem}_adaptive.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


@pytest.mark.parametrize("stem, graph, options", [
    ("noncollab_circulant_n25", {"n": 6}, ["--agents-per-process", "2"]),
    ("collab_vicsek_n5", {}, []),
])
def test_launch_equals_reference_with_an_adaptive_step(ros_runner, tmp_path, stem, graph,
                                                       options):
    path = _adaptive(tmp_path, stem, **graph)
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--json", "--out", bag_path, *options, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    scenario, design = load_and_design(path, "test")
    recorder = TimedRecorder()
    expected = run_lockstep(scenario, design, sink=recorder)
    assert expected.failure is None and len(set(recorder.dt)) >= 3  # the step did vary
    for key, value in expected.summary.items():
        if key not in TIMING_KEYS:
            assert summary[key] == value, key
    bag = read_bag(bag_path)
    assert bag.finished and not bag.problems, bag.problems
    assert bag.metadata["engine"] == "ros2" and bag.metadata["step"] == "adaptive"
    assert np.array_equal(bag.step_times, recorder.t) and list(bag.step_sizes) == recorder.dt
    for name, data in bag.signals.items():
        if name == "w":
            continue
        want = np.stack([sample[name] for sample in recorder.samples])
        assert np.array_equal(data.values, want), f"{name} differs from run_lockstep"


def test_launch_check_dt_on_a_converged_run_and_on_one_that_is_not(ros_runner, tmp_path):
    data = yaml.safe_load(open(f"{REPO}/config/paper/noncollab_vicsek_n5.yaml"))
    data["simulation"].update(t_final=5.0)
    fine = tmp_path / "fine.yaml"
    fine.write_text(yaml.safe_dump(data))
    result = ros_runner.launch(fine, "--check-dt", "--json", timeout=300)
    assert result.returncode == 0, result.stderr
    check = json.loads(result.stdout)["dt_check"]
    assert check["converged"] and check["dt"] == 0.005 and check["max_gain_change"] < 0.01
    data["simulation"].update(dt=0.1)
    coarse = tmp_path / "coarse.yaml"
    coarse.write_text(yaml.safe_dump(data))
    result = ros_runner.launch(coarse, "--check-dt", timeout=300)
    assert result.returncode == 0, result.stderr
    line = [t for t in result.stdout.splitlines() if "dt check" in t][0]
    assert "not dt-converged" in line and "step: adaptive" in line, line
