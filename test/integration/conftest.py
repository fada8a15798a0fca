"""Fixtures of the ROS 2 runtime tests: each run isolated, nothing left behind.

Every ``deltasync launch`` started through ``launch`` gets its own namespace and ROS domain
(the launcher's own isolation: a flock-ed domain per run) and carries a token in its
environment, inherited by every process it spawns. After the test the fixture checks that no
process with that token is alive and that no /dev/shm/fastdds_* file appeared that no live
process uses (i.e. one left by this test's dead processes); it removes such files after failing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PAPER = os.path.join(REPO, "config", "paper")
TOKEN_VARIABLE = "DELTASYNC_TEST_TOKEN"


# The README's test command (scripts/test) runs the suite in two phases: first everything else on
# two pytest-xdist workers, then the tests marked ``serial`` alone, one at a time: those whose
# bounds are wall-clock times (real time, fault-detection and start-up times, interrupting a
# run once it steps) or that load the whole machine (emulated hosts, one process per agent).
SERIAL_MODULES = {"test_ros_realtime.py", "test_ros_faults.py", "test_ros_hosts.py"}
SERIAL_TESTS = {"test_sigint_interrupts_and_finalizes_the_bag"}


@pytest.hookimpl(tryfirst=True)  # before ``-m`` selects by marker
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in SERIAL_MODULES or item.originalname in SERIAL_TESTS:
            item.add_marker(pytest.mark.serial)


class TimedRecorder:
    """A run_lockstep sink keeping the sample times, every step's dt and a copy of every
    sample (outputs and telemetry): the reference of the adaptive-step and network tests."""

    def __init__(self):
        self.t, self.dt, self.samples = [], [], []

    def sample(self, k, t, outputs, telemetry):
        import numpy as np

        self.t.append(t)
        self.samples.append({**{n: np.array(v) for n, v in outputs.items()},
                             **{n: np.array(v) for n, v in telemetry.items()}})

    def disturbance(self, k, times, w_nodes, dt=None):
        self.dt.append(dt)


def _ros_available() -> bool:
    try:
        import rclpy  # noqa: F401
        import sensor_msgs.msg  # noqa: F401
    except ImportError:
        return False
    return True


if not _ros_available():  # pragma: no cover - the ROS wheels are part of the README setup
    pytest.skip("rclpy and sensor_msgs are not installed", allow_module_level=True)


def _processes_with(token: str) -> list:
    found = []
    needle = f"{TOKEN_VARIABLE}={token}".encode()
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            with open(f"/proc/{pid}/environ", "rb") as handle:
                if needle in handle.read().split(b"\0"):
                    found.append(int(pid))
        except OSError:
            continue
    return found


class Runner:
    """Starts ``deltasync launch`` (or other commands) tagged with this test's token."""

    def __init__(self, token: str):
        self.token = token
        self.env = dict(os.environ, **{TOKEN_VARIABLE: token})
        self.env.pop("ROS_DOMAIN_ID", None)

    def command(self, *args) -> list:
        return [sys.executable, "-m", "deltasync_ros.cli.main", *map(str, args)]

    def launch(self, *args, timeout: float = 120.0) -> subprocess.CompletedProcess:
        """Run ``deltasync launch ARGS`` to completion."""
        return subprocess.run(self.command("launch", *args), env=self.env, capture_output=True,
                              text=True, timeout=timeout, cwd=REPO)

    def start(self, *args, **kwargs) -> subprocess.Popen:
        """Start a command line (a list) in the background."""
        return subprocess.Popen(list(args), env=self.env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=REPO, **kwargs)

    @staticmethod
    def summary(result: subprocess.CompletedProcess) -> dict:
        return json.loads(result.stdout)


def _fastdds_files() -> set:
    from deltasync_ros.ros.launcher import shm_snapshot

    return shm_snapshot()


@pytest.fixture
def ros_runner():
    """A Runner; afterwards: no process of this test alive, no stale /dev/shm/fastdds_* file."""
    from deltasync_ros.ros.launcher import stale_shm

    before = _fastdds_files()
    runner = Runner(uuid.uuid4().hex)
    yield runner
    deadline = time.monotonic() + 15.0
    alive = _processes_with(runner.token)
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = _processes_with(runner.token)
    for pid in alive:  # our own processes only (they carry the token)
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    stale = stale_shm(before)
    deadline = time.monotonic() + 8.0
    while stale and time.monotonic() < deadline:
        # a concurrent run (another session) may be ending: its launcher removes its own files
        time.sleep(0.5)
        stale = stale_shm(before)
    for name in stale:  # ours: new since the test started and used by no live process
        try:
            os.unlink(os.path.join("/dev/shm", name))
        except OSError:
            pass
    assert not alive, f"processes left running: {alive}"
    assert not stale, f"/dev/shm files left behind: {stale}"
