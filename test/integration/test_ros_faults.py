"""Fault handling: a foreign publisher, SIGKILL of an agent or of the supervisor, SIGTERM to the
launcher, and the repeatability of a ROS run. Each test prints what it measured."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
from conftest import REPO, _processes_with
from test_ros_runtime import assert_bag_matches, reference

from deltasync_ros.bag import read_bag

SCENARIO_STEM = "noncollab_vicsek_n5"



def _bag_size(bag_path) -> int:
    """Bytes written so far: the bag is RUN.partial-XXXX.mcap until the run ends."""
    for path in [*bag_path.parent.glob(f"{bag_path.stem}.partial-*{bag_path.suffix}"), bag_path]:
        if path.exists():
            return path.stat().st_size
    return 0

def _children(pid: int) -> list:
    """Direct children of pid (from /proc/<pid>/task/*/children)."""
    found = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children", encoding="ascii") as handle:
                found += [int(c) for c in handle.read().split()]
    except OSError:
        pass
    return found


def _cmdline(pid: int) -> list:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as handle:
            return [part.decode(errors="replace") for part in handle.read().split(b"\0")]
    except OSError:
        return []


def _run_children(launcher: subprocess.Popen, timeout: float = 60.0) -> dict:
    """{'supervisor': pid, agent id: pid} of a launch, once every process is up: from the run's
    registry entry (forked agent processes keep the launcher's command line), each pid checked
    to be a live child of the launcher, an agent process named ds-agents-<its first agent>."""
    from deltasync_ros.ros.registry import live_runs

    deadline = time.monotonic() + timeout
    found = {}
    while time.monotonic() < deadline:
        runs = [r for r in live_runs() if r.get("pid") == launcher.pid and r.get("processes")]
        if runs:
            children = set(_children(launcher.pid))
            found = {}
            for entry in runs[0]["processes"]:
                pid = entry["pid"]
                if pid not in children:
                    continue
                if entry["name"] == "supervisor":
                    if "deltasync_ros.ros.supervisor_node" in _cmdline(pid):
                        found["supervisor"] = pid
                elif _comm(pid) == f"ds-agents-{entry['agents'][0]}":  # named once it runs
                    found.update((agent, pid) for agent in entry["agents"])
            if len(found) == 6:
                return found
        time.sleep(0.05)
    raise AssertionError(f"the run's processes did not all start as children of the launcher, "
                         f"named as the registry says: {found}")


def _comm(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/comm", encoding="utf-8") as handle:
            return handle.read().strip()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_running(bag_path, proc, size: int = 150_000, timeout: float = 60.0) -> None:
    """Until the bag has grown (the run is stepping)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        if _bag_size(bag_path) > size:
            return
        time.sleep(0.02)
    raise AssertionError(f"the run did not get going: {proc.poll()}")


def _gone_after(pids, start: float, limit: float = 10.0) -> float:
    """Seconds from start until none of pids is alive (fails after limit)."""
    while any(_alive(p) for p in pids):
        assert time.monotonic() - start < limit, [p for p in pids if _alive(p)]
        time.sleep(0.01)
    return time.monotonic() - start


def _launch(ros_runner, paper, bag_path, *args):
    return ros_runner.start(*ros_runner.command("launch", paper(SCENARIO_STEM), "--out",
                                                bag_path, "--agents-per-process", "1", *args))


# --- 1. a foreign publisher ------------------------------------------------------------------
def test_foreign_publisher_is_dropped_and_logged(ros_runner, paper, tmp_path):
    """A test-only rclpy node in the run's domain and namespace publishes on agent_1/y (step
    samples with wrong values, every step number, and hellos), and on agent_2/telemetry (read
    by the supervisor): nothing of it enters any agent's computation or the log (the bag equals
    the reference bit for bit), and the intrusion is logged (bag events naming the topic and the
    foreign GID, a warning on the launcher's stderr)."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from deltasync_ros.ros.launcher import DomainLock
    from deltasync_ros.wire.cdr import JointStateWire, stamp_ns

    domain = DomainLock()  # a free domain, handed to the launch
    domain_id = domain.domain_id
    domain.release()
    os.environ.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                      FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id)
    bag_path = tmp_path / "run.mcap"
    proc = None
    try:
        node = rclpy.create_node("intruder", context=context, enable_rosout=False,
                                 start_parameter_services=False)
        proc = _launch(ros_runner, paper, bag_path, "--t-final", "3", "--domain-id", domain_id)
        found = {}
        deadline = time.monotonic() + 60
        while len(found) < 2 and time.monotonic() < deadline:
            for name, _types in node.get_topic_names_and_types():
                for suffix in ("/agent_1/y", "/agent_2/telemetry"):  # an agent's, ours
                    if name.startswith("/deltasync/run_") and name.endswith(suffix):
                        found[suffix] = name
            time.sleep(0.05)
        assert len(found) == 2, f"the run's topics never appeared in the graph: {found}"
        qos = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
                         durability=DurabilityPolicy.VOLATILE, depth=0)
        pub = node.create_publisher(JointState, found["/agent_1/y"], qos)
        tel_pub = node.create_publisher(JointState, found["/agent_2/telemetry"], qos)
        wire = JointStateWire(["y1", "y2"])
        sent = 0
        t_first = time.monotonic()
        while proc.poll() is None and time.monotonic() - t_first < 90:
            k = sent % 300
            data = wire.encode(k, stamp_ns(k * 0.01), np.array([1e6, -1e6]))
            pub.publish(data)
            if sent % 10 == 0:
                pub.publish(wire.hello())
                tel_pub.publish(data)
            sent += 1
            time.sleep(0.002)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate()
        rclpy.shutdown(context=context)
        for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                    "FASTDDS_BUILTIN_TRANSPORTS"):
            os.environ.pop(key, None)
    assert proc.returncode == 0, err
    expected, recorder = reference(paper(SCENARIO_STEM), 3.0)
    bag = assert_bag_matches(bag_path, recorder, expected.summary["steps"])
    assert bag.status == "ok"
    intrusions = [e for e in bag.events if e.get("kind") == "intrusion"]
    assert intrusions, f"no intrusion event in the bag (sent {sent} foreign samples)"
    assert {e["topic"] for e in intrusions} == {"agent_1/y", "agent_2/telemetry"}
    assert any(e["reader"] == "supervisor" for e in intrusions)
    assert all(e["gid"] != e["expected"] for e in intrusions)
    warnings = [line for line in err.splitlines() if "warning: intrusion" in line]
    assert all("foreign publisher" in line for line in warnings)
    for topic in ("agent_1/y", "agent_2/telemetry"):
        assert any(f"on {topic} " in line for line in warnings), warnings
    print(f"\nforeign publisher: {sent} samples sent, {len(intrusions)} intrusion events, "
          f"readers {sorted({e['agents'][0] for e in intrusions})}")


def _assert_prefix_matches(bag, recorder, upto: int) -> None:
    """Every signal of bag equals the reference over samples 0..upto (w: steps 0..upto-1)."""
    assert upto >= 0
    for name, data in bag.signals.items():
        want = recorder.series(name)
        rows = upto + 1 if name != "w" else upto
        assert data.values.shape[0] >= rows, name
        assert np.array_equal(data.values[:rows], want[:rows]), f"{name} differs"


# --- 2. SIGKILL of one agent process -----------------------------------------------------------
def test_sigkill_of_an_agent_process(ros_runner, paper, tmp_path):
    """An agent process SIGKILLed from outside mid-run: the run fails within 5 s naming the
    agent, the bag is finalized with a 'lost' event naming it and holds every completed step
    (equal to the reference), the launcher exits 1, and no process of the run is left."""
    bag_path = tmp_path / "run.mcap"
    t_final = 60.0
    proc = _launch(ros_runner, paper, bag_path, "--t-final", t_final)
    try:
        pids = _run_children(proc)
        _wait_running(bag_path, proc)
        t_kill = time.monotonic()
        os.kill(pids[3], signal.SIGKILL)
        supervisor_s = _gone_after([pids["supervisor"]], t_kill)
        _out, err = proc.communicate(timeout=30)
        launcher_s = time.monotonic() - t_kill
        teardown_s = _gone_after(list(pids.values()), t_kill)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("deltasync launch: run failed: agent 3 lost at step k="), last
    assert f"pid {pids[3]}" in last and "SIGKILL" in last
    assert supervisor_s < 5.0 and launcher_s < 5.0 and teardown_s < 5.0
    assert not list(tmp_path.glob("run.partial-*")), "the failed run's bag is not in place"
    bag = read_bag(bag_path)
    assert bag.finished and bag.status == "failed" and "agent 3 lost" in bag.reason
    lost = [e for e in bag.events if e.get("kind") == "lost"]
    assert lost and lost[0]["agents"] == [3]
    assert 0 < bag.complete_step < int(t_final / 0.01)
    _expected, recorder = reference(paper(SCENARIO_STEM), t_final)
    assert_bag_matches(bag_path, recorder, int(t_final / 0.01), upto=bag.complete_step)
    print(f"\nSIGKILL agent 3: run failed (supervisor exited) after {supervisor_s:.3f} s, "
          f"launcher exited after {launcher_s:.3f} s, all gone after {teardown_s:.3f} s; "
          f"bag complete to step {bag.complete_step}")


# --- 3. SIGKILL of the supervisor ----------------------------------------------------------
def test_sigkill_of_the_supervisor(ros_runner, paper, tmp_path):
    """The supervisor SIGKILLed mid-run: the agents exit within 5 s, the launcher exits 1
    naming the supervisor, and ``deltasync inspect`` salvages the cut bag up to a complete step
    (exit 0, a warning naming the step), whose values equal the reference."""
    bag_path = tmp_path / "run.mcap"
    t_final = 60.0
    proc = _launch(ros_runner, paper, bag_path, "--t-final", t_final)
    try:
        pids = _run_children(proc)
        _wait_running(bag_path, proc)
        t_kill = time.monotonic()
        os.kill(pids["supervisor"], signal.SIGKILL)
        agents = [pid for key, pid in pids.items() if key != "supervisor"]
        agents_s = _gone_after(agents, t_kill)
        _out, err = proc.communicate(timeout=30)
        launcher_s = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 1, err
    last = err.strip().splitlines()[-1]
    assert "the supervisor killed by SIGKILL" in last, last
    assert agents_s < 5.0 and launcher_s < 5.0
    inspected = subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", "inspect",
                                str(bag_path), "--json"], capture_output=True, text=True,
                               cwd=REPO)
    assert inspected.returncode == 0, inspected.stderr
    bag = read_bag(bag_path)
    assert not bag.finished and bag.cut_reason is not None and not bag.problems
    assert bag.complete_step > 0
    assert f"salvaged: data complete up to step {bag.complete_step} " in inspected.stderr
    _expected, recorder = reference(paper(SCENARIO_STEM), t_final)
    _assert_prefix_matches(bag, recorder, bag.complete_step)
    print(f"\nSIGKILL supervisor: agents gone after {agents_s:.3f} s, launcher exited after "
          f"{launcher_s:.3f} s; inspect salvaged to step {bag.complete_step}")


# --- 4. SIGTERM to the launcher ------------------------------------------------------------
def test_sigterm_to_the_launcher(ros_runner, paper, tmp_path):
    """SIGTERM to the launcher: every process of the run gone within 5 s, the bag finalized
    ('interrupted', with its summary), exit 130. The RUN.mcap of an earlier run is kept: the
    interrupted run's bag stays under its partial name, which a warning names."""
    bag_path = tmp_path / "run.mcap"
    bag_path.write_bytes(b"an earlier run's bag")
    proc = _launch(ros_runner, paper, bag_path, "--t-final", "60")
    try:
        pids = _run_children(proc)
        _wait_running(bag_path, proc)
        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=30)
        launcher_s = time.monotonic() - t_term
        teardown_s = _gone_after(list(pids.values()), t_term)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("deltasync launch: interrupted at t = ")
    assert launcher_s < 5.0 and teardown_s < 5.0
    assert not _processes_with(ros_runner.token)
    assert bag_path.read_bytes() == b"an earlier run's bag"
    partial = list(tmp_path.glob("run.partial-*.mcap"))
    assert len(partial) == 1 and f"the bag of this run is {partial[0]}" in err, err
    bag = read_bag(partial[0])
    assert bag.finished and bag.status == "interrupted" and bag.complete_step > 0
    assert 0 < bag.stored["summary"]["steps"] <= 6000  # the summary of what ran
    print(f"\nSIGTERM launcher: launcher exited after {launcher_s:.3f} s, every process gone "
          f"after {teardown_s:.3f} s; bag interrupted at step {bag.complete_step}")


# --- 5. repeatability ----------------------------------------------------------------------
def test_two_ros_runs_log_identical_values(ros_runner, paper, tmp_path):
    """The same scenario launched twice: every recorded message (events aside) is the same
    bytes in both bags."""
    from mcap.reader import make_reader

    from deltasync_ros.wire import topics as T

    bags = [tmp_path / f"run{i}.mcap" for i in range(2)]
    for bag_path in bags:
        result = ros_runner.launch(paper("collab_vicsek_n5"), "--t-final", "0.5", "--out",
                                   bag_path)
        assert result.returncode == 0, result.stderr

    def payloads(bag):
        with open(bag, "rb") as handle:
            return sorted((channel.topic, message.log_time, message.data)
                          for _, channel, message in make_reader(handle).iter_messages()
                          if channel.topic != T.EVENTS_TOPIC)

    first, second = payloads(bags[0]), payloads(bags[1])
    assert len(first) > 5 * 50 and first == second
    print(f"\nrepeatability: {len(first)} messages, identical in both runs")
