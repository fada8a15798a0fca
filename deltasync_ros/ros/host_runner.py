"""``deltasync host PLAN --host NAME``: one host's share of a run across hosts.

It writes the run's scenario, each agent process's parameters and Fast DDS profile (its fixed
participant id, its host's address, its peers) into a private folder, starts the host's agent
processes and watches them as the launcher does locally. Events go to stdout as JSON lines
(``host_started``, ``lost`` when an agent process exits early, ``host_done``), which the
launcher reads when it started this command itself (over ssh, in an emulated host, or on its
own machine). With the plan on stdin (``-``), EOF of stdin means the launcher is gone: the
agents are stopped. Pure Python (no rclpy).
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time

from deltasync_ros.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, InputError
from deltasync_ros.ros import hosts as H
from deltasync_ros.ros.forking import die_with_parent, fork_agent, preload
from deltasync_ros.ros.launcher import (
    KILL_GRACE_S,
    POLL_S,
    SHUTDOWN_GRACE_S,
    DomainLock,
    _describe_exit,
    _tail,
    write_params,
)

# An emulated host's agent processes share this machine's cores with the supervisor and with
# every other emulated host's; on hosts of their own they would not. At the start the
# supervisor's participant is the one every agent process must discover (2 endpoints per agent
# process, each announced to every one of them), and at equal priority with 150 agent
# processes (~900 DDS threads) its discovery thread fell behind: its socket queued 8 MB and
# dropped most datagrams, the agents' retransmissions grew, and N = 150 in one process per
# agent took ~110 s to start. Niced, so that the supervisor gets the cores when it needs them,
# it starts in ~35 s (README, "Running across machines"). Real hosts are not niced.
EMULATED_AGENT_NICE = 19


def _start_child(parent: int, nice: int) -> None:  # between fork and exec
    die_with_parent(parent)
    os.nice(nice)


def _emit(event: str, **fields) -> None:
    try:
        sys.stdout.write(json.dumps({"event": event, **fields}) + "\n")
        sys.stdout.flush()
    except (BrokenPipeError, OSError, ValueError):
        pass


def _ids(agents) -> str:
    agents = list(agents)
    if len(agents) > 2 and agents == list(range(agents[0], agents[-1] + 1)):
        return f"{agents[0]}-{agents[-1]}"
    return ",".join(map(str, agents))


class HostRun:
    """The agent processes of one host of a plan."""

    def __init__(self, plan: dict, entry: dict, *, watch_stdin: bool = False,
                 keep_logs: bool = False, python: str | None = None, fork: bool = True):
        self.plan, self.entry = plan, entry
        self.fork = fork
        self.name = entry["name"]
        self.watch_stdin, self.keep_logs = watch_stdin, keep_logs
        self.python = python or sys.executable
        self.domain = None
        # the launcher holds the domain on its own machine (and for its emulated hosts)
        if not plan.get("emulated") and not H.is_local(plan["launcher"]["address"]):
            try:
                self.domain = DomainLock(int(plan["domain_id"]))
            except InputError:
                raise InputError(f"host {self.name}: ROS domain {plan['domain_id']} is in use "
                                 f"by another deltasync run on this machine") from None
        if not H.is_local(entry["address"]):
            self.release()
            raise InputError(f"host {self.name}: address {entry['address']} is not an address "
                             f"of this machine (run 'deltasync host' on that host)")

    def release(self) -> None:
        if self.domain is not None:
            self.domain.release()
            self.domain = None

    def _files(self, folder: str) -> list:
        """(agents, params file, profile file) of each agent process."""
        scenario = os.path.join(folder, "scenario.yaml")
        with open(scenario, "w", encoding="utf-8") as handle:
            handle.write(self.plan["scenario"]["text"])
        namespace, domain = self.plan["namespace"], int(self.plan["domain_id"])
        from deltasync_ros.ros.params import format_groups
        from deltasync_ros.wire import topics

        groups = format_groups(H.plan_groups(self.plan))  # the run's layout, as the launcher's
        # this host's agents: their w comes on one topic and their telemetry goes to one
        # (topics.host_prefix), so that the supervisor's endpoints do not grow with processes
        here = format_groups([[i for proc in self.entry["processes"] for i in proc["agents"]]])
        files = []
        for proc in self.entry["processes"]:
            sections = {}
            agents = proc["agents"]
            if len(agents) > 1:  # one node for the process: its own parameter is the layout
                sections[f"{namespace}/{topics.group_prefix(agents)}"] = {"groups": groups,
                                                                          "host_agents": here}
            for i in agents:
                params = {"agent_id": i, **proc["params"][str(i)], "scenario": scenario,
                          "steps": int(self.plan["steps"])}
                if len(agents) == 1:
                    params.update(groups=groups, host_agents=here)
                sections[f"{namespace}/{topics.agent_prefix(i)}"] = params
            tag = f"p{proc['participant']}"
            params_path = os.path.join(folder, f"{tag}.yaml")
            write_params(params_path, sections)
            profile = os.path.join(folder, f"{tag}.xml")
            with open(profile, "w", encoding="utf-8") as handle:
                handle.write(H.fastdds_profile(self.entry["address"], proc["participant"],
                                               domain, [tuple(p) for p in proc["peers"]]))
            files.append((proc["agents"], params_path, profile))
        return files

    @staticmethod
    def _preload(scenario: str) -> bool:
        """Load what every agent process needs once, here, before forking them; False (each
        process is started afresh, and reports what is wrong itself) when that fails."""
        why = preload(scenario)
        if why is not None:
            print(f"deltasync host: note: agent processes started afresh ({why})",
                  file=sys.stderr, flush=True)
        return why is None

    def run(self) -> int:
        folder = tempfile.mkdtemp(prefix=f"deltasync-{self.plan['run_id']}-{self.name}-")
        state = {"signal": None}
        previous = {}

        def on_signal(signum, frame):
            state["signal"] = signum

        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, on_signal)
        if self.watch_stdin:
            def eof():
                try:
                    while sys.stdin.readline():
                        pass
                except (OSError, ValueError):
                    pass
                state["signal"] = state["signal"] or "eof"

        children = []
        try:
            namespace, domain = self.plan["namespace"], int(self.plan["domain_id"])
            files = self._files(folder)
            forking = self.fork and self._preload(os.path.join(folder, "scenario.yaml"))
            nice = EMULATED_AGENT_NICE if self.plan.get("emulated") else 0
            for agents, params, profile in files:
                env = H.participant_env(os.environ, domain, profile)
                log = os.path.join(folder, f"agents_{agents[0]}.log")
                args = ["--agents", ",".join(map(str, agents)), "--ros-args", "-r",
                        f"__ns:={namespace}", "--params-file", params]
                if forking:
                    popen = fork_agent(["agent_node", *args], env, log, nice=nice)
                else:
                    with open(log, "wb") as handle:
                        popen = subprocess.Popen(
                            [self.python, "-m", "deltasync_ros.ros.agent_node", *args],
                            env=env, stdin=subprocess.DEVNULL, stdout=handle, stderr=handle,
                            preexec_fn=functools.partial(_start_child, os.getpid(), nice),
                            close_fds=True)
                children.append({"agents": agents, "popen": popen, "log": log,
                                 "reported": False})
            if self.watch_stdin:  # after the forks: a forked child gets no reader thread
                threading.Thread(target=eof, daemon=True).start()
            processes = len(children)
            agents = [i for c in children for i in c["agents"]]
            print(f"deltasync host: {self.name} ({self.entry['address']}): run "
                  f"{self.plan['run_id']}, agents {_ids(agents)} in {processes} process"
                  f"{'es' if processes != 1 else ''}", file=sys.stderr, flush=True)
            _emit("host_started", host=self.name,
                  pids=[c["popen"].pid for c in children])
            code = self._watch(children, state)
        finally:
            self._reap(children)
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            self.release()
            if self.keep_logs:
                print(f"deltasync host: logs kept in {folder}", file=sys.stderr)
            else:
                shutil.rmtree(folder, ignore_errors=True)
        _emit("host_done", host=self.name, exit=code)
        return code

    def _watch(self, children: list, state) -> int:
        forwarded = False
        while True:
            if state["signal"] is not None and not forwarded:
                forwarded = True
                for child in children:
                    self._send(child, signal.SIGINT)
            for child in children:
                code = child["popen"].poll()
                if code is None or child["reported"]:
                    continue
                child["reported"] = True
                if code not in (0, EXIT_INTERRUPTED) or not forwarded:
                    tail = _tail(child["log"], 1)
                    detail = (f"host {self.name}: its process (pid {child['popen'].pid}) "
                              f"{_describe_exit(code)}")
                    if tail and code > 0:
                        detail += f" ({tail[-1].strip()[:200]})"
                    if code != 0:
                        _emit("lost", host=self.name, agents=child["agents"], detail=detail)
            if all(c["popen"].poll() is not None for c in children):
                break
            time.sleep(POLL_S)
        codes = [c["popen"].returncode for c in children]
        if state["signal"] is not None:
            return EXIT_INTERRUPTED
        return EXIT_OK if all(c == 0 for c in codes) else EXIT_FAILED

    @staticmethod
    def _send(child, signum) -> None:
        if child["popen"].poll() is None:
            try:
                child["popen"].send_signal(signum)
            except ProcessLookupError:
                pass

    def _reap(self, children: list) -> None:
        deadline = time.monotonic() + SHUTDOWN_GRACE_S
        for stage in (None, signal.SIGTERM, signal.SIGKILL):
            if stage is not None:
                for child in children:
                    self._send(child, stage)
                deadline = time.monotonic() + KILL_GRACE_S
            while time.monotonic() < deadline:
                if all(c["popen"].poll() is not None for c in children):
                    return
                time.sleep(POLL_S)
