"""The network section over DDS: ``launch`` equals ``simulate`` bit for bit with delay, loss and
period together (every sample still travels at every step; the agents' inboxes apply the
network), one agent per process and grouped (7/7/7/4 and 13/12), for both protocols. Every
layout records the loss pattern of the reference engine, so the pattern is the same in all."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import TimedRecorder
from test_ros_runtime import assert_summary_matches, reference

from deltasync_ros.bag import read_bag, rebuild_summary

NETWORK = ("network: {delay: 0.03, loss: 0.25, period: 0.02, seed: 9, edges: "
           "[{from: 1, to: 2, delay: 0.05, loss: 0.5}]}\n")


@pytest.mark.parametrize("stem, t_final, options", [
    ("noncollab_vicsek_n5", 0.5, ["--agents-per-process", "1"]),
    ("collab_vicsek_n5", 0.5, ["--agents-per-process", "1"]),
    ("noncollab_vicsek_n25", 0.3, ["--agents-per-process", "7"]),
    ("collab_vicsek_n25", 0.3, ["--agents-per-process", "13"]),
])
def test_launch_equals_simulate_under_a_network(ros_runner, paper, tmp_path, stem, t_final,
                                                options):
    path = tmp_path / f"{stem}_network.yaml"
    with open(paper(stem)) as handle:
        path.write_text(handle.read() + NETWORK)
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--t-final", t_final, "--json", "--out", bag_path,
                               *options)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    expected, recorder = reference(str(path), t_final)
    assert_summary_matches(summary, expected.summary)
    assert summary["ros"]["agents_per_process"] == int(options[1])
    bag = read_bag(bag_path)
    assert bag.finished and not bag.problems, bag.problems
    assert {"zeta_used", "sample_age", "lost"} <= set(bag.signals)
    steps = expected.summary["steps"]
    for name, data in bag.signals.items():
        want = recorder.series(name)
        rows = steps if name == "w" else steps + 1
        assert np.array_equal(data.values[:rows], want[:rows], equal_nan=True), name
    # the network acted: samples were lost and delayed, and what was used is not the truth
    report = rebuild_summary(bag)["network"]
    assert report["pattern_matches_seed"] and 0 < report["lost"] < report["samples"]
    age = bag.signals["sample_age"].values
    assert np.nanmax(age) >= 5 and np.nanmin(age) == -1
    assert not np.array_equal(bag.signals["zeta_used"].values, bag.signals["zeta"].values)


@pytest.mark.parametrize("stem, options", [
    ("noncollab_vicsek_n5", ["--agents-per-process", "1"]),
    ("collab_vicsek_n5", ["--agents-per-process", "2"]),
])
def test_launch_equals_simulate_under_a_network_with_an_adaptive_step(ros_runner, paper,
                                                                      tmp_path, stem, options):
    """Delays and period in ticks of the step times, the supervisor's clock fed the true sums
    like the reference engine's: the same dt_k, ages and losses, bit for bit."""
    import yaml

    from deltasync_ros.cli.common import load_and_design
    from deltasync_ros.run.lockstep import run_lockstep

    with open(paper(stem)) as handle:
        data = yaml.safe_load(handle)
    data["simulation"] = {"t_final": 0.4, "step": "adaptive", "tolerance": 0.005, "seed": 1}
    data["network"] = yaml.safe_load(NETWORK)["network"]
    path = tmp_path / f"{stem}_network_adaptive.yaml"
    path.write_text(yaml.safe_dump(data))
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--json", "--out", bag_path, *options, timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    scenario, design = load_and_design(str(path), "test")
    recorder = TimedRecorder()
    expected = run_lockstep(scenario, design, sink=recorder)
    assert expected.failure is None and len(set(recorder.dt)) >= 3  # the step did vary
    for key, value in expected.summary.items():
        if key not in {"wall_s", "steps_per_s"}:
            assert summary[key] == value, key
    bag = read_bag(bag_path)
    assert bag.finished and not bag.problems, bag.problems
    assert np.array_equal(bag.step_times, recorder.t) and list(bag.step_sizes) == recorder.dt
    for name, values in bag.signals.items():
        if name == "w":
            continue
        want = np.stack([sample[name] for sample in recorder.samples])
        assert np.array_equal(values.values, want, equal_nan=True), name
    report = rebuild_summary(bag)["network"]
    assert report["pattern_matches_seed"] and 0 < report["lost"] < report["samples"]
    age = bag.signals["sample_age"].values
    assert np.nanmin(age) == -1 and np.nanmax(age) >= 5
