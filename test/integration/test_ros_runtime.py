"""The distributed ROS 2 runtime (``deltasync launch``) against the reference engine.

A launch must log, bit for bit, what ``run_lockstep`` computes in-process: zeta_i, ||zeta_i||,
rho_i (and alpha_i, ||C zeta~_i||, x_hat_i), y_i and the injected w_i at every step, and the
same summary. The per-step values are read back from the run's bag. Faults (a lost agent, a
gap, a duplicate, a hung agent, SIGINT) must end the run with the documented exit code, a
message naming the agent and step, and a finalized bag.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO
from example_agents import EXAMPLE1_AGENT

from deltasync_ros.bag import read_bag
from deltasync_ros.cli.common import load_and_design
from deltasync_ros.run.lockstep import run_lockstep

TIMING_KEYS = {"wall_s", "steps_per_s"}

TWO_ROOTS = "name: edges_two_roots\n" + EXAMPLE1_AGENT + """\
graph:                     # agents 1 and 2 are roots (no in-neighbours), weights != 1
  kind: edges
  n: 4
  edges: [[1, 3, 0.5], [2, 3, 2.0], [3, 4, 1.5]]
disturbance:
  kind: sawtooth
simulation:
  t_final: 1.0
  dt: 0.01
  seed: 3
"""


class Recorder:
    """A run_lockstep sink keeping every sample and every injected w (copies)."""

    def __init__(self):
        self.outputs, self.telemetry, self.w = [], [], []

    def sample(self, k, t, outputs, telemetry):
        self.outputs.append({name: np.array(v) for name, v in outputs.items()})
        self.telemetry.append({name: np.array(v) for name, v in telemetry.items()})

    def disturbance(self, k, times, w_nodes):
        self.w.append(np.array(w_nodes))

    def series(self, name: str) -> np.ndarray:
        if name == "w":
            w = np.stack(self.w)
            return w.reshape(w.shape[0], w.shape[1], -1)
        source = self.outputs if name in self.outputs[0] else self.telemetry
        return np.stack([sample[name] for sample in source])



def _bag_size(bag_path) -> int:
    """Bytes written so far: the bag is RUN.partial-XXXX.mcap until the run ends."""
    for path in [*bag_path.parent.glob(f"{bag_path.stem}.partial-*{bag_path.suffix}"), bag_path]:
        if path.exists():
            return path.stat().st_size
    return 0

def reference(path: str, t_final: float):
    scenario, design = load_and_design(path, "test")
    recorder = Recorder()
    result = run_lockstep(scenario, design, t_final=t_final, sink=recorder)
    assert result.failure is None
    return result, recorder


def assert_bag_matches(bag_path: str, recorder: Recorder, steps: int, *, upto: int | None = None):
    """Every signal of the bag equals the reference, bit for bit, over samples 0..upto."""
    bag = read_bag(bag_path)
    assert bag.finished and not bag.problems, bag.problems
    last = steps if upto is None else upto
    assert bag.complete_step >= last
    expected_signals = {"y", "zeta", "zeta_norm", "rho", "w"}
    if "alpha" in recorder.telemetry[0]:
        expected_signals |= {"xhat", "alpha", "czeta_tilde_norm"}
    assert set(bag.signals) == expected_signals
    for name, data in bag.signals.items():
        want = recorder.series(name)
        rows = min(last + 1, len(want)) if name != "w" else min(last, len(want))
        got = data.values[:rows]
        assert got.shape == want[:rows].shape, name
        assert np.array_equal(got, want[:rows]), f"{name} differs from run_lockstep"
    return bag


def assert_summary_matches(summary: dict, expected: dict) -> None:
    for key, value in expected.items():
        if key not in TIMING_KEYS:
            assert summary[key] == value, key


# --- equality with the reference engine ----------------------------------------------------
@pytest.mark.parametrize("stem, t_final, options", [
    # one agent per process: 5 agent processes and the supervisor
    ("noncollab_vicsek_n5", 1.0, ["--agents-per-process", "1"]),
    # the default layout (agents grouped one process per core)
    ("collab_vicsek_n5", 1.0, []),
    # grouped unevenly (7, 7, 7, 4), in-neighbours inside and across processes
    ("noncollab_vicsek_n25", 0.5, ["--agents-per-process", "7"]),
    # the same with x_hat exchanged too (batched y and x_hat samples of each process)
    ("collab_vicsek_n25", 0.3, ["--agents-per-process", "7"]),
])
def test_launch_equals_reference(ros_runner, paper, tmp_path, stem, t_final, options):
    path = paper(stem)
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--t-final", t_final, "--json", "--out", bag_path,
                               *options)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)  # --json: nothing but the JSON on stdout
    expected, recorder = reference(path, t_final)
    assert_summary_matches(summary, expected.summary)
    assert summary["ros"]["status"] == "ok"
    if options:
        assert summary["ros"]["agents_per_process"] == int(options[1])
    bag = assert_bag_matches(bag_path, recorder, expected.summary["steps"])
    assert bag.status == "ok" and bag.metadata["engine"] == "ros2"
    assert bag.stored["summary"]["rho_final"] == expected.summary["rho_final"]


def _with_first_hold(path: str, tmp_path) -> str:
    """The scenario with simulation.hold: first (the exchanged samples carry derivatives)."""
    import yaml

    with open(path, encoding="utf-8") as handle:
        data = yaml.safe_load(handle)
    data["simulation"]["hold"] = "first"
    out = tmp_path / f"{data['name']}_first.yaml"
    out.write_text(yaml.safe_dump(data), encoding="utf-8")
    return str(out)


@pytest.mark.parametrize("stem, t_final, options", [
    ("noncollab_vicsek_n5", 1.0, ["--agents-per-process", "1"]),
    # y and x_hat with their velocities, in-neighbours inside and across processes
    ("collab_vicsek_n5", 1.0, ["--agents-per-process", "2"]),
])
def test_launch_equals_reference_with_first_hold(ros_runner, paper, tmp_path, stem, t_final,
                                                 options):
    """hold first: the derivatives travel in JointState.velocity; launch == simulate still."""
    path = _with_first_hold(paper(stem), tmp_path)
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--t-final", t_final, "--json", "--out", bag_path,
                               *options)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    expected, recorder = reference(path, t_final)
    assert_summary_matches(summary, expected.summary)
    assert_bag_matches(bag_path, recorder, expected.summary["steps"])
    # and the hold made a difference: the zero-hold reference differs
    zero, _ = reference(paper(stem), t_final)
    assert zero.summary["rho_final"] != expected.summary["rho_final"]


def test_two_roots_weighted_edges(ros_runner, tmp_path):
    """A graph with two roots and weights != 1, grouped 3 + 1 (roots share a process)."""
    path = tmp_path / "two_roots.yaml"
    path.write_text(TWO_ROOTS)
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--json", "--out", bag_path, "--agents-per-process", "3")
    assert result.returncode == 0, result.stderr
    expected, recorder = reference(str(path), None)
    assert_summary_matches(json.loads(result.stdout), expected.summary)
    assert_bag_matches(bag_path, recorder, expected.summary["steps"])


def test_concurrent_runs_are_isolated(ros_runner, paper, tmp_path):
    """Two runs of the same scenario at once: separate domains, both exact."""
    path = paper("noncollab_vicsek_n5")
    procs = [ros_runner.start(*ros_runner.command("launch", path, "--t-final", "0.5", "--json",
                                                   "--agents-per-process", "1", "--out",
                                                   tmp_path / f"run{i}.mcap"))
             for i in range(2)]
    outputs = [proc.communicate(timeout=120) for proc in procs]
    assert [proc.returncode for proc in procs] == [0, 0], [err for _out, err in outputs]
    summaries = [json.loads(out) for out, _err in outputs]
    assert summaries[0]["ros"]["domain_id"] != summaries[1]["ros"]["domain_id"]
    assert summaries[0]["ros"]["run_id"] != summaries[1]["ros"]["run_id"]
    expected, recorder = reference(path, 0.5)
    for i, summary in enumerate(summaries):
        assert_summary_matches(summary, expected.summary)
        assert_bag_matches(tmp_path / f"run{i}.mcap", recorder, expected.summary["steps"])


# --- faults --------------------------------------------------------------------------------
@pytest.mark.parametrize("fault, message, transport", [
    ("3:crash@30", "agent 3 lost at step k=30", "udp"),
    # a killed process leaves its shared memory: the launcher removes it (fixture checks)
    ("3:crash@30", "agent 3 lost at step k=30", "shm"),
    ("1:drop@20", "gap on agent_1/y: expected step k=20, found k=21", "udp"),
    ("1:duplicate@20", "duplicate or out-of-order sample on agent_1/y: expected step k=21, "
                       "found k=20", "udp"),
    ("2:hang@15", "no progress for 2 s at step k=15: no telemetry from agents 2", "udp"),
])
def test_fault_fails_the_run_and_finalizes_the_bag(ros_runner, paper, tmp_path, fault, message,
                                                   transport):
    path = paper("noncollab_vicsek_n5")
    bag_path = tmp_path / "run.mcap"
    timeout = "2" if "hang" in fault else "10"  # only the hung agent waits for it
    result = ros_runner.launch(path, "--t-final", "1", "--out", bag_path,
                               "--agents-per-process", "1", "--progress-timeout", timeout,
                               "--inject-fault", fault, "--transport", transport)
    assert result.returncode == 1, result.stderr
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("deltasync launch: run failed: ")
    assert message in last_line
    bag = read_bag(bag_path)
    assert bag.finished and bag.status == "failed" and message in bag.reason
    step = int(fault.split("@")[1])
    assert 0 <= bag.complete_step <= step
    _expected, recorder = reference(path, 1.0)
    assert_bag_matches(bag_path, recorder, 100, upto=bag.complete_step)


def test_divergence_is_reported_like_the_reference(ros_runner, paper, tmp_path):
    """dt = 0.2 makes agent 4 diverge at t = 30: same message, summary and log as simulate."""
    text = open(paper("noncollab_vicsek_n5"), encoding="utf-8").read()
    path = tmp_path / "diverging.yaml"
    path.write_text(text.replace("dt: 0.01", "dt: 0.2").replace("t_final: 100.0",
                                                                "t_final: 200.0"))
    bag_path = tmp_path / "run.mcap"
    result = ros_runner.launch(path, "--json", "--out", bag_path)
    assert result.returncode == 1, result.stderr
    scenario, design = load_and_design(str(path), "test")
    recorder = Recorder()
    expected = run_lockstep(scenario, design, sink=recorder)
    assert expected.failure is not None
    assert result.stderr.strip().splitlines()[-1] == \
        f"deltasync launch: run failed: {expected.failure}"
    assert_summary_matches(json.loads(result.stdout), expected.summary)
    bag = assert_bag_matches(bag_path, recorder, expected.summary["steps"])
    assert bag.status == "failed" and bag.reason == str(expected.failure)
    assert bag.complete_step == expected.summary["steps"]


def test_sigint_interrupts_and_finalizes_the_bag(ros_runner, paper, tmp_path):
    bag_path = tmp_path / "run.mcap"
    proc = ros_runner.start(*ros_runner.command("launch", paper("noncollab_vicsek_n5"),
                                                "--t-final", "1000", "--out", bag_path))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.5)
        if _bag_size(bag_path) > 100_000:  # running for a while
            break
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("deltasync launch: interrupted at t = ")
    bag = read_bag(bag_path)
    assert bag.finished and bag.status == "interrupted" and bag.complete_step > 0
    # the summary of what completed is printed before the exit
    done = re.search(r"N = 5, (\d+) steps of 0.01 s", out)
    assert done is not None, out
    assert int(done.group(1)) == bag.stored["summary"]["steps"]
    assert "verdict: none: the run stopped" in out


# --- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["/no/such/scenario.yaml"], "no such scenario file"),
    (["{paper}", "--agents-per-process", "0"], "--agents-per-process"),
    (["{paper}", "--t-final", "-1"], "--t-final"),
    (["{paper}", "--out", "/no/such/folder/run.mcap"], "--out"),
])
def test_bad_input_exits_2(ros_runner, paper, args, message):
    args = [a.format(paper=paper("noncollab_vicsek_n5")) for a in args]
    result = ros_runner.launch(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("deltasync launch: error: ") and message in lines[-1]
    assert result.stdout == ""


@pytest.mark.parametrize("params, message", [
    (["-p", "agent_id:=0"], "agent_id: expected an integer >= 1"),
    (["-p", "agent_id:=2", "-p", "neighbours:=[1]", "-p", "weights:=[1.0,2.0]"],
     "weights: expected one per neighbour"),
    (["-p", "agent_id:=2", "-p", "neighbours:=[1]", "-p", "weights:=[-1.0]"],
     "weights: expected finite a_ij > 0"),
    (["-p", "agent_id:=9"], "agent id 9 out of range 1..5"),
    (["-p", "agent_id:=2", "-p", "speed:=1"], "unknown parameter 'speed'"),
])
def test_agent_node_bad_parameter_exits_2(ros_runner, paper, params, message):
    from deltasync_ros.ros.launcher import DomainLock

    cmd = [sys.executable, "-m", "deltasync_ros.ros.agent_node", "--ros-args",
           "-p", f"scenario:={paper('noncollab_vicsek_n5')}", *params]
    domain = DomainLock()  # a domain of its own, as a launch would have
    try:
        env = dict(ros_runner.env, ROS_DOMAIN_ID=str(domain.domain_id),
                   ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
        result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60,
                                cwd=REPO)
    finally:
        domain.release()
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("agent_node: error: ") and message in lines[0]


# --- an independent reader on a bag from a real ROS run ----------------------------------
def test_rosbags_decodes_a_ros_run_bag_equal_to_inspect_and_reference(ros_runner, paper,
                                                                       tmp_path):
    """rosbags (no code shared with our writer) reads every message of a launch bag; the values
    equal the reference engine bit for bit and rebuild what ``inspect --json`` reports."""
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    from deltasync_ros.run.summary import SummaryAccumulator
    from deltasync_ros.wire import topics as T

    path = paper("collab_vicsek_n5")
    bag_path = tmp_path / "ros.mcap"
    run = ros_runner.launch(path, "--t-final", "1.0", "--out", bag_path, "--json")
    assert run.returncode == 0, run.stderr
    inspected = subprocess.run(
        [sys.executable, "-m", "deltasync_ros.cli.main", "inspect", str(bag_path), "--json"],
        capture_output=True, text=True, cwd=REPO)
    assert inspected.returncode == 0, inspected.stderr
    summary = json.loads(inspected.stdout)
    result, recorder = reference(path, 1.0)
    got = {}
    with AnyReader([Path(bag_path)]) as reader:
        for connection, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            got.setdefault(connection.topic, []).append((timestamp, msg))
    assert sum(len(v) for v in got.values()) == sum(summary["topics"].values())
    n_agents, steps = 5, 100

    def series(i, name, key):
        return np.array([getattr(m, key) for _, m in got[T.recorded_topic(i, name)]])

    acc = SummaryAccumulator(n_agents=n_agents, protocol="collaborative", steps=steps,
                             dt=0.01, d=summary["d"], delta=summary["delta"])
    zeta_norm = np.stack([series(i, "zeta_norm", "data") for i in range(1, 6)], axis=1)
    czeta = np.stack([series(i, "czeta_tilde_norm", "data") for i in range(1, 6)], axis=1)
    for k in range(steps + 1):
        acc.update(k, {"zeta_norm": zeta_norm[k], "czeta_tilde_norm": czeta[k]})
    rho = np.stack([series(i, "rho", "data") for i in range(1, 6)], axis=1)
    alpha = np.stack([series(i, "alpha", "data") for i in range(1, 6)], axis=1)
    rebuilt = acc.summary(rho_final=rho[-1], alpha_final=alpha[-1], t_final=1.0, wall_s=1.0)
    for key in ("max_zeta_tail", "max_czeta_tilde_tail", "coherent_after", "rho_final",
                "alpha_final", "steps", "coherent"):
        assert rebuilt[key] == summary[key], key
    assert np.array_equal(zeta_norm, recorder.series("zeta_norm"))
    assert np.array_equal(rho, recorder.series("rho"))
    assert np.array_equal(alpha, recorder.series("alpha"))
    for i in range(1, 6):
        assert np.array_equal(series(i, "zeta", "position"), recorder.series("zeta")[:, i - 1])
        assert np.array_equal(series(i, "w", "position"), recorder.series("w")[:, i - 1])
    assert result.summary["rho_final"] == summary["rho_final"]


def test_simulate_and_launch_bags_have_identical_payloads(ros_runner, paper, tmp_path):
    """One format: every recorded message (events aside) is the same bytes from both engines."""
    from mcap.reader import make_reader

    from deltasync_ros.wire import topics as T

    path = paper("noncollab_vicsek_n5")
    ros_bag, sim_bag = tmp_path / "ros.mcap", tmp_path / "sim.mcap"
    assert ros_runner.launch(path, "--t-final", "0.5", "--out", ros_bag).returncode == 0
    sim = subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", "simulate", path,
                          "--t-final", "0.5", "--out", str(sim_bag)], capture_output=True,
                         text=True, cwd=REPO)
    assert sim.returncode == 0, sim.stderr

    def payloads(bag):
        with open(bag, "rb") as handle:
            return sorted((channel.topic, message.log_time, message.data)
                          for _, channel, message in make_reader(handle).iter_messages()
                          if channel.topic != T.EVENTS_TOPIC)

    ros, simulated = payloads(ros_bag), payloads(sim_bag)
    # y, zeta, zeta_norm, rho at 51 samples, w at 50 steps; the latched scenario and design
    assert len(ros) == 5 * (5 * 51 - 1) + 2
    assert ros == simulated


# --- start-up failures: one line, non-zero exit, nothing left behind ------------------------
def test_an_agent_process_that_cannot_start(ros_runner, paper):
    result = ros_runner.launch(paper("noncollab_vicsek_n5"), "--t-final", "0.5",
                               "--agents-per-process", "1", "--inject-fault", "3:nostart@0",
                               "--json")
    assert result.returncode == 1
    last = result.stderr.strip().splitlines()[-1]
    assert "run failed: agent 3 lost at step k=0" in last and "cannot start" in last
    summary = json.loads(result.stdout)
    assert summary["steps"] == 0 and summary["coherent"] is False
    assert summary["coherent_after"] is None and summary["max_zeta_tail"] is None


def test_a_domain_that_cannot_be_opened(ros_runner, paper):
    from deltasync_ros.ros.launcher import DomainLock

    held = DomainLock()  # another run holds this domain
    try:
        for domain in (str(held.domain_id), "300"):
            result = ros_runner.launch(paper("noncollab_vicsek_n5"), "--t-final", "0.5",
                                       "--domain-id", domain)
            assert result.returncode == 2
            assert result.stdout == "" and len(result.stderr.strip().splitlines()) == 1
            assert "--domain-id" in result.stderr
    finally:
        held.release()
