"""Launcher of a distributed run: spawns the supervisor and the agent processes, watches them.

It plans the process layout (one process per agent up to ONE_PROCESS_PER_AGENT_MAX agents, then
one per core), isolates the run (its own namespace and ROS domain, UDP-only Fast DDS), claims
its run id in the machine's registry of live runs, forwards signals, reports lost processes to
the supervisor and removes what dead processes left behind. See docs/architecture.md.
"""

from __future__ import annotations

import fcntl
import functools
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

from deltasync_ros.errors import EXIT_FAILED, EXIT_INTERRUPTED, InputError
from deltasync_ros.ros.forking import die_with_parent, fork_agent
from deltasync_ros.ros.forking import preload as preload_agents
from deltasync_ros.scenario import horizon_steps
from deltasync_ros.wire import topics

MAX_AGENT_PROCESSES = 32
# Up to this N every agent gets its own process by default. One process per agent costs CPU per
# step that grows with the processes and jumps once they far outnumber the cores
# (scripts/bench_layout; docs/benchmarks.md): on 2 cores a collaborative run stays about twice
# as fast as real time (dt = 0.01) up to N = 5-6, a noncollaborative one up to N = 8-12.
# Larger runs are grouped onto one process per core.
ONE_PROCESS_PER_AGENT_MAX = 6
TRANSPORTS = ("udp", "shm")
MAX_RTF = 1000.0  # --rtf: sim seconds per wall second, at most
MAX_PARTICIPANTS = 64  # Fast DDS gives up at ~100 participants on one host
DOMAIN_RANGE = range(1, 102)  # 0 is everyone's default; > 101 collides with ephemeral ports
DOMAIN_LOCK_DIR = "/tmp/deltasync-domains"
SHUTDOWN_GRACE_S = 3.0
KILL_GRACE_S = 2.0
POLL_S = 0.05
RSS_INTERVAL_S = 0.25
SHM_SAMPLE_S = 2.0


def grouping_threshold() -> int:
    """P: the most agent processes by default (the CPU cores, clamped to 2..32)."""
    return max(2, min(MAX_AGENT_PROCESSES, os.cpu_count() or 2))


def default_agents_per_process(n_agents: int) -> int:
    """K of the default layout: 1 up to ONE_PROCESS_PER_AGENT_MAX agents, else one agent
    process per core (ceil(N / P), P = grouping_threshold())."""
    if n_agents <= ONE_PROCESS_PER_AGENT_MAX:
        return 1
    return math.ceil(n_agents / grouping_threshold())


def describe_layout(hosts: list) -> str:
    """'5 agent processes (1 agent each) + the supervisor' and the like."""
    sizes = sorted({len(h) for h in hosts})
    each = (f"{sizes[0]} agent{'s' if sizes[0] > 1 else ''} each" if len(sizes) == 1
            else f"{sizes[-1]} agents each, the last {sizes[0]}")
    return f"{len(hosts)} agent process{'es' if len(hosts) > 1 else ''} ({each}) + the supervisor"


def plan_hosts(n_agents: int, agents_per_process: int | None = None) -> list:
    """Agent ids 1..N in contiguous groups, one group per agent process."""
    if agents_per_process is None:
        agents_per_process = default_agents_per_process(n_agents)
    if agents_per_process < 1:
        raise InputError(f"--agents-per-process: expected an integer >= 1, found "
                         f"{agents_per_process}")
    size = min(agents_per_process, n_agents)
    hosts = [list(range(start, min(start + size, n_agents + 1)))
             for start in range(1, n_agents + 1, size)]
    if len(hosts) + 1 > MAX_PARTICIPANTS:
        raise InputError(f"--agents-per-process {agents_per_process}: {len(hosts) + 1} DDS "
                         f"participants on one host, at most {MAX_PARTICIPANTS} are allowed "
                         f"(Fast DDS fails near 100); use at least "
                         f"{math.ceil(n_agents / (MAX_PARTICIPANTS - 1))}")
    return hosts


class DomainLock:
    """An exclusive claim on a ROS domain id among deltasync runs on this machine."""

    def __init__(self, requested: int | None = None):
        os.makedirs(DOMAIN_LOCK_DIR, exist_ok=True)
        if requested is not None:
            if not 0 <= requested <= 232:
                raise InputError(f"--domain-id: expected 0..232, found {requested}")
            if not self._try(requested):
                raise InputError(f"--domain-id {requested}: in use by another deltasync run")
            return
        ids = list(DOMAIN_RANGE)
        start = (os.getpid() * 2654435761) % len(ids)
        for offset in range(len(ids)):
            if self._try(ids[(start + offset) % len(ids)]):
                return
        raise InputError(f"no free ROS domain in {DOMAIN_RANGE.start}..{DOMAIN_RANGE.stop - 1}: "
                         f"every one is held by a running deltasync run")

    def _try(self, domain: int) -> bool:
        path = os.path.join(DOMAIN_LOCK_DIR, f"{domain}.lock")
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return False
        self.domain_id, self.fd = domain, fd
        return True

    def release(self) -> None:
        if getattr(self, "fd", None) is not None:
            os.close(self.fd)
            self.fd = None


# --- /dev/shm hygiene -------------------------------------------------------------------------
SHM_DIR = "/dev/shm"


def _is_fastdds(name: str) -> bool:
    return name.startswith("fastdds_") or name.startswith("sem.fastdds_")


def shm_snapshot() -> set:
    """The Fast DDS files in /dev/shm now."""
    try:
        return {name for name in os.listdir(SHM_DIR) if _is_fastdds(name)}
    except OSError:
        return set()


def _mapped_shm(pid) -> set:
    """Names of the /dev/shm files that process ``pid`` maps (empty if it is gone)."""
    prefix = SHM_DIR + "/"
    names = set()
    try:
        with open(f"/proc/{pid}/maps", encoding="utf-8", errors="replace") as handle:
            for line in handle:
                at = line.find(prefix)
                if at >= 0:
                    names.add(line[at + len(prefix):].split()[0])
    except OSError:
        pass
    return names


def _shm_in_use() -> set:
    """Names of /dev/shm files some live process maps or holds open."""
    used = set()
    prefix = SHM_DIR + "/"
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        used |= _mapped_shm(pid)
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                try:
                    target = os.readlink(f"/proc/{pid}/fd/{fd}")
                except OSError:
                    continue
                if target.startswith(prefix):
                    used.add(target[len(prefix):].split()[0])
        except OSError:
            pass
    return used


def _shm_base(name: str) -> str:
    """The segment a Fast DDS file belongs to: fastdds_X for fastdds_X_el, sem.fastdds_X_mutex.

    Only the segment itself stays mapped while its owner lives (the named mutex is opened and
    closed around each use), so a file is in use when its segment is."""
    if name.startswith("sem."):
        name = name[4:]
        if name.endswith("_mutex"):
            name = name[:-6]
    if name.endswith("_el"):
        name = name[:-3]
    return name


def shm_mapped_by(pids) -> set:
    """The Fast DDS files of /dev/shm that these processes map now."""
    used = set()
    for pid in pids:
        used |= _mapped_shm(pid)
    return {name for name in used if _is_fastdds(name)}


def stale_shm(before: set, ours: set = frozenset()) -> list:
    """Fast DDS files, created since ``before`` or mapped by our processes (``ours``: a port
    file all participants share may predate the run), that no live process maps or opens."""
    present = shm_snapshot()
    candidates = (present - before) | {
        name for name in present if _shm_base(name) in {_shm_base(n) for n in ours}}
    if not candidates:
        return []
    used = _shm_in_use()
    return sorted(name for name in candidates
                  if name not in used and _shm_base(name) not in used)


def clean_shm(before: set, ours: set = frozenset()) -> list:
    """Remove ``stale_shm(before, ours)``: the files our run's dead processes left."""
    removed = []
    for name in stale_shm(before, ours):
        try:
            os.unlink(os.path.join(SHM_DIR, name))
            removed.append(name)
        except OSError:
            pass
    return removed


# --- processes --------------------------------------------------------------------------------
def _rss_bytes(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return 0


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a live process (from /proc), None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def _ids_text(ids) -> str:
    """At most ten agent ids, comma-separated."""
    return ", ".join(str(i) for i in list(ids)[:10])


def _tail(path: str, lines: int = 3) -> list:
    try:
        with open(path, encoding="utf-8", errors="replace") as handle:
            text = handle.read()[-4000:]
    except OSError:
        return []
    return [line for line in text.splitlines() if line.strip()][-lines:]


def _yaml_scalar(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # exact round trip; always has '.', 'e' or is inf/nan
    if isinstance(value, int):
        return str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml_scalar(v) for v in value) + "]"
    return json.dumps(str(value))


def write_params(path: str, sections: dict) -> None:
    """A ROS 2 params file: {fully qualified node name: {param: value}}; empty lists omitted."""
    lines = []
    for node_name, params in sections.items():
        lines.append(f"{node_name}:")
        lines.append("  ros__parameters:")
        for key, value in params.items():
            if isinstance(value, (list, tuple)) and not value:
                continue  # rcl cannot type an empty list; the node's default is empty
            lines.append(f"    {key}: {_yaml_scalar(value)}")
    with open(path, "w", encoding="utf-8") as handle:
        handle.write("\n".join(lines) + "\n")


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log: str
    agents: list = field(default_factory=list)
    reported: bool = False
    host: str | None = None  # a host's ``deltasync host`` (a run across hosts)


@dataclass
class LaunchResult:
    """What a launch returns: status ok/failed/interrupted, the summary and runtime figures."""

    status: str
    code: int
    reason: str | None
    summary: dict | None
    run_id: str
    domain_id: int
    processes: int
    agents_per_process: int
    startup_s: float | None
    peak_rss_bytes: int
    log_tail: list = field(default_factory=list)
    shm_removed: list = field(default_factory=list)
    namespace: str | None = None
    foxglove_port: int | None = None

    def runtime(self) -> dict:
        return {"status": self.status, "reason": self.reason, "run_id": self.run_id,
                "namespace": self.namespace, "domain_id": self.domain_id,
                "processes": self.processes, "agents_per_process": self.agents_per_process,
                "startup_s": self.startup_s, "peak_rss_mb": round(self.peak_rss_bytes / 2**20, 1),
                "foxglove_port": self.foxglove_port}


class Launch:
    """One distributed run of a scenario (see docs/architecture.md)."""

    def __init__(self, scenario, *, t_final: float | None = None, out: str | None = None,
                 agents_per_process: int | None = None, domain_id: int | None = None,
                 discovery: str = "localhost", window: int = 8, progress_timeout: float = 10.0,
                 startup_timeout: float | None = None, startup_stall_timeout: float = 100.0,
                 progress=None, faults=None,
                 keep_logs: bool = False, python: str | None = None, transport: str = "udp",
                 run_id: str | None = None, foxglove_port: int | None = None,
                 foxglove_rate: float = 20.0, design=None, hosts=None,
                 emulate_hosts: int | None = None, realtime: bool = False, rtf: float = 1.0,
                 bag_target: str | None = None, fork: bool = True):
        if discovery not in ("localhost", "subnet"):
            raise InputError(f"--discovery: expected localhost or subnet, found {discovery!r}")
        if transport not in TRANSPORTS:
            raise InputError(f"--transport: expected {' or '.join(TRANSPORTS)}, found "
                             f"{transport!r}")
        self.transport = transport
        if window < 1:
            raise InputError(f"--window: expected an integer >= 1, found {window}")
        if not (progress_timeout > 0 and math.isfinite(progress_timeout)):
            raise InputError(f"--progress-timeout: expected a number > 0, found "
                             f"{progress_timeout}")
        if startup_timeout is not None and not (startup_timeout > 0
                                                and math.isfinite(startup_timeout)):
            raise InputError(f"--startup-timeout: expected a number > 0, found "
                             f"{startup_timeout}")
        if not (startup_stall_timeout > 0 and math.isfinite(startup_stall_timeout)):
            raise InputError(f"--startup-stall-timeout: expected a number > 0, found "
                             f"{startup_stall_timeout}")
        self.startup_stall_timeout = float(startup_stall_timeout)
        if scenario.source is None or not os.path.isfile(scenario.source):
            raise InputError("launch: the scenario must come from a file (agents load it)")
        self.scenario = scenario
        sim = scenario.simulation
        horizon = sim.t_final if t_final is None else float(t_final)
        self.steps = horizon_steps(horizon, sim.dt)
        self.out = None if out is None else os.path.abspath(out)
        # the bag as the user named it (``launch --out`` records under a partial name, moved
        # into place at the end): what the registry and ``deltasync watch`` show
        self.bag_target = None if bag_target is None else os.path.abspath(bag_target)
        across = hosts is not None or emulate_hosts is not None  # the plan places the agents
        self.hosts = [] if across else plan_hosts(scenario.n_agents, agents_per_process)
        self.discovery, self.window = discovery, int(window)
        self.progress_timeout = float(progress_timeout)
        self.startup_timeout = (float(startup_timeout) if startup_timeout is not None
                                else 30.0 + 0.25 * scenario.n_agents)
        self.progress = progress
        self.faults = dict(faults or {})  # agent id -> "kind@step"
        for agent in self.faults:
            if not 1 <= agent <= scenario.n_agents:
                raise InputError(f"--inject-fault: agent {agent} out of range 1.."
                                 f"{scenario.n_agents}")
        self.keep_logs = keep_logs
        self.startup_detail = None  # the processes' start-up marks (ros/process.StartupClock)
        # CPU seconds of each process at step 0 and at its last sample (every RSS_INTERVAL_S):
        # the difference is what the lock-step loop cost, without start-up and shut-down
        self.cpu_at_start, self.cpu_last = {}, {}
        self.k_at_cpu_last = 0  # the last step the supervisor had logged at that sample
        self.python = python or sys.executable
        # one-host runs fork the agent processes from this one (ros/forking.py), unless asked
        # not to or another interpreter is to run them
        self.fork = bool(fork) and self.python == sys.executable
        if foxglove_port is not None and not 0 <= int(foxglove_port) <= 65535:
            raise InputError(f"--foxglove: expected a port in 0..65535, found {foxglove_port}")
        if not (foxglove_rate > 0 and math.isfinite(foxglove_rate)):
            raise InputError(f"--foxglove-rate: expected a number > 0, found {foxglove_rate}")
        self.foxglove_port, self.foxglove_rate = foxglove_port, float(foxglove_rate)
        if not (math.isfinite(rtf) and 0 < rtf <= MAX_RTF):
            raise InputError(f"--rtf: expected a number in (0, {MAX_RTF:g}], found {rtf}")
        self.realtime, self.rtf = bool(realtime), float(rtf)
        if foxglove_port:  # refuse a busy port before anything starts
            import socket

            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
                probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server does
                try:
                    probe.bind(("127.0.0.1", int(foxglove_port)))
                except OSError as exc:
                    raise InputError(f"--foxglove {foxglove_port}: cannot listen on "
                                     f"127.0.0.1:{foxglove_port} ({exc.strerror})") from None
        if run_id is not None:
            try:
                topics.run_namespace(run_id)
            except ValueError as exc:
                raise InputError(f"--run-id: {exc}") from None
        self.run_id = run_id or f"run_{os.getpid()}_{secrets.token_hex(3)}"
        self.namespace = topics.run_namespace(self.run_id)
        from deltasync_ros.ros.registry import RunClaim

        self.claim = RunClaim(self.run_id)  # refused while a run of that name is live
        try:
            self.domain = DomainLock(domain_id)
        except BaseException:
            self.claim.release()
            raise
        self.plan, self.emulation = None, None
        if hosts is not None or emulate_hosts is not None:
            try:
                self._plan_hosts(hosts, emulate_hosts, agents_per_process)
            except BaseException:
                self.domain.release()
                self.claim.release()
                raise
        self._identity = self.identity(design)
        self.claim.publish(self._identity)

    def _plan_hosts(self, hosts, emulate_hosts, agents_per_process) -> None:
        """The plan of a run across hosts (``--hosts`` and/or ``--emulate-hosts``)."""
        from deltasync_ros.ros import hosts as H

        if self.transport != "udp":
            raise InputError("--transport shm: a run across hosts is UDP only")
        if self.discovery != "localhost":
            raise InputError(f"--discovery {self.discovery}: a run across hosts discovers by "
                             f"unicast initial peers (its own Fast DDS profiles)")
        if emulate_hosts is not None:
            from deltasync_ros.ros.netns import Emulation

            if hosts is None:
                hosts = H.HostsFile([H.HostSpec(f"h{k}", "0.0.0.0", share=1.0)
                                     for k in range(1, emulate_hosts + 1)])
            elif len(hosts.hosts) != emulate_hosts:
                raise InputError(f"--emulate-hosts {emulate_hosts}: the hosts file lists "
                                 f"{len(hosts.hosts)} hosts")
            self.emulation = Emulation(self.run_id, emulate_hosts, self.domain.domain_id)
            for spec, address in zip(hosts.hosts, self.emulation.addresses, strict=True):
                spec.address = address  # an ssh: target is kept: it must reach that host
            hosts.launcher = self.emulation.launcher_address
        self.plan = H.build_plan(hosts=hosts, scenario=self.scenario, run_id=self.run_id,
                                 namespace=self.namespace, domain_id=self.domain.domain_id,
                                 steps=self.steps, agents_per_process=agents_per_process,
                                 faults=self.faults, emulated=self.emulation is not None,
                                 default_per_process=default_agents_per_process)
        self.hosts = H.plan_groups(self.plan)

    def identity(self, design=None) -> dict:
        """Who the run is, for ``deltasync watch`` and the start-up lines: run id, namespace,
        domain, bag, layout, and what the watch table needs (N, protocol, delta, steps)."""
        info = {"namespace": self.namespace, "domain_id": self.domain.domain_id,
                "bag": self.bag_target or self.out,
                "bag_partial": self.out if self.bag_target else None,
                "pid": os.getpid(), "started": time.time(),
                "scenario": self.scenario.name, "N": self.scenario.n_agents,
                "steps": self.steps, "transport": self.transport,
                "discovery": self.discovery if self.plan is None else "initial peers",
                "layout": [len(h) for h in self.hosts],
                "hosts": None if self.plan is None else [
                    {"name": h["name"], "address": h["address"],
                     "agents": [i for p in h["processes"] for i in p["agents"]]}
                    for h in self.plan["hosts"]],
                "foxglove_port": self.foxglove_port}
        if design is not None:
            info.update(protocol=design.kind, delta=float(design.delta))
        return info

    # -- set-up ------------------------------------------------------------------------------
    def _env(self) -> dict:
        env = dict(os.environ)
        env["ROS_DOMAIN_ID"] = str(self.domain.domain_id)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = self.discovery.upper()
        env.pop("ROS_LOCALHOST_ONLY", None)
        env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        if self.transport == "udp":
            env["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def _params(self, run_dir: str) -> tuple:
        from deltasync_ros.graphs import in_neighbour_rows

        rows = in_neighbour_rows(self.scenario.build_graph())  # one pass: O(N + edges)
        source = os.path.abspath(self.scenario.source)
        from deltasync_ros.ros.params import format_groups

        groups = format_groups(self.hosts)
        files = []
        for h, agents in enumerate(self.hosts if self.plan is None else []):  # else: each host's
            sections = {}
            if len(agents) > 1:  # one node for the process: its own parameter is the layout
                sections[f"{self.namespace}/{topics.group_prefix(agents)}"] = {"groups": groups}
            for i in agents:
                row = rows[i - 1]
                params = {"agent_id": i, "neighbours": [j for j, _ in row],
                          "weights": [float(a) for _, a in row], "scenario": source,
                          "steps": self.steps}
                if i in self.faults:
                    params["fault"] = self.faults[i]
                if len(agents) == 1:
                    params["groups"] = groups
                if self.realtime:
                    params.update(realtime=True, rtf=self.rtf)
                sections[f"{self.namespace}/{topics.agent_prefix(i)}"] = params
            path = os.path.join(run_dir, f"host_{h}.yaml")
            write_params(path, sections)
            files.append(path)
        supervisor = os.path.join(run_dir, "supervisor.yaml")
        write_params(supervisor, {f"{self.namespace}/supervisor": {
            "scenario": source, "steps": self.steps,
            "groups": groups,
            "window": self.window,
            "progress_timeout": self.progress_timeout, "startup_timeout": self.startup_timeout,
            "startup_stall_timeout": self.startup_stall_timeout,
            "out": self.out or "", "run_id": self.run_id, "report": True, "watch_stdin": True,
            "foxglove_port": -1 if self.foxglove_port is None else int(self.foxglove_port),
            "foxglove_rate": self.foxglove_rate,
            **({} if self.plan is None else {"hosts": ";".join(
                f"{h['name']}=" + ",".join(str(i) for p in h["processes"] for i in p["agents"])
                for h in self.plan["hosts"])}),
            **({"realtime": True, "rtf": self.rtf} if self.realtime else {})}})
        return supervisor, files

    def _spawn(self, name: str, module: str, extra: list, params: str, run_dir: str, env,
               stdin=None, stdout=None) -> Child:
        log = os.path.join(run_dir, f"{name}.log")
        cmd = [self.python, "-m", module, *extra, "--ros-args", "-r",
               f"__ns:={self.namespace}", "--params-file", params]
        with open(log, "wb") as handle:
            popen = subprocess.Popen(cmd, env=env, stdin=stdin,
                                     stdout=stdout if stdout is not None else handle,
                                     stderr=handle, close_fds=True,
                                     preexec_fn=functools.partial(die_with_parent, os.getpid()))
        return Child(name, popen, log)

    def _start_agents(self, host_params: list, run_dir: str, env: dict, children: list) -> None:
        """The agent processes of a one-host run, appended to ``children`` as each starts (so
        that a failure half-way reaps the ones started): forked from this process once it has
        loaded what they share (``forking.preload``), else fresh interpreters. Python threads
        of the caller prevent the fork (it copies none of them, but the locks they hold); the
        native thread pools loaded here (OpenBLAS's) shut down around a fork by themselves
        (``pthread_atfork``)."""
        if not self.fork:
            why = "off"
        elif threading.active_count() > 1:
            why = "the launching process runs other Python threads"
        else:
            why = preload_agents(os.path.abspath(self.scenario.source))
        if why not in (None, "off"):
            print(f"deltasync launch: note: agent processes started afresh ({why})",
                  file=sys.stderr, flush=True)
        for h, (agents, params) in enumerate(zip(self.hosts, host_params, strict=True)):
            name, extra = f"agents_{h}", ["--agents", ",".join(map(str, agents))]
            if why is None:
                log = os.path.join(run_dir, f"{name}.log")
                popen = fork_agent(["agent_node", *extra, "--ros-args", "-r",
                                    f"__ns:={self.namespace}", "--params-file", params],
                                   env, log)
                child = Child(name, popen, log)
            else:
                child = self._spawn(name, "deltasync_ros.ros.agent_node", extra, params,
                                    run_dir, env)
            child.agents = agents
            children.append(child)

    def _publish_processes(self, supervisor: Child, children: list) -> None:
        """The run's processes in its registry entry: pid and agents of each (a forked agent
        process keeps the launcher's command line, so this is how to find them)."""
        processes = [{"name": "supervisor", "pid": supervisor.popen.pid}]
        for child in children:
            entry = {"name": child.name, "pid": child.popen.pid, "agents": child.agents}
            if child.host is not None:
                entry["host"] = child.host
            processes.append(entry)
        self._identity["processes"] = processes
        self.claim.publish(self._identity)

    # -- the run -----------------------------------------------------------------------------
    def run(self) -> LaunchResult:
        t0 = time.monotonic()
        shm_before = shm_snapshot()
        run_dir = tempfile.mkdtemp(prefix=f"deltasync-{self.run_id}-")
        env = self._env()
        state = {"signal": None}
        previous = {}
        self._shm_ours = set()  # Fast DDS files our processes mapped (sampled while running)

        def on_signal(signum, frame):
            state["signal"] = signum

        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, on_signal)
        supervisor = None
        hosts = []
        events = []
        try:
            sup_params, host_params = self._params(run_dir)
            if self.plan is not None:
                env = self._multihost_env(run_dir, env)
            supervisor = self._spawn("supervisor", "deltasync_ros.ros.supervisor_node", [],
                                     sup_params, run_dir, env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE)
            lock = threading.Lock()

            def read_events():
                for line in supervisor.popen.stdout:
                    try:
                        event = json.loads(line)
                    except ValueError:
                        continue
                    with lock:
                        events.append(event)

            reader = threading.Thread(target=read_events, daemon=True)
            if self.plan is not None:  # every host starts its own agent processes
                reader.start()
                self._await_supervisor(supervisor, events, lock, state, t0)
                hosts = self._start_hosts(run_dir, supervisor)
            else:  # forked before any thread of ours runs
                self._start_agents(host_params, run_dir, env, hosts)
                reader.start()
            self._publish_processes(supervisor, hosts)
            outcome = self._watch(supervisor, hosts, events, lock, state, t0)
            reader.join(timeout=2.0)
        except BaseException:
            if not self.keep_logs:
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
        finally:
            everyone = ([supervisor] if supervisor else []) + hosts
            self._reap(everyone)
            if self.emulation is not None:
                self.emulation.destroy([] if self.keep_logs else
                                       [h["name"] for h in self.plan["hosts"]])
            for signum, handler in previous.items():
                signal.signal(signum, handler)
            # before the domain is free again: its port files cannot be a newer run's yet
            removed = clean_shm(shm_before, self._shm_ours)
            self.domain.release()
            self.claim.release()
        outcome.shm_removed = removed
        if outcome.status != "ok":
            outcome.log_tail = self._failure_tail(supervisor, hosts)
        if self.keep_logs:
            outcome.log_tail.append(f"logs kept in {run_dir}")
        else:
            shutil.rmtree(run_dir, ignore_errors=True)
        return outcome

    def _await_supervisor(self, supervisor: Child, events: list, lock, state, t0) -> None:
        """A run across hosts: until the supervisor has opened its endpoints (or exited, or a
        signal came, or the start-up timeout passed). Its participant then meets every agent
        process with all its endpoints at once; endpoints it opened after meeting them would
        each be announced to every one of them, with the ROS graph's update of the whole
        participant (quadratic in the processes: minutes at 150)."""
        while time.monotonic() - t0 < self.startup_timeout and state["signal"] is None:
            with lock:
                if any(e.get("event") == "endpoints" for e in events):
                    return
            if supervisor.popen.poll() is not None:
                return
            time.sleep(POLL_S)

    def _watch(self, supervisor: Child, hosts: list, events: list, lock, state, t0):
        result = None
        startup = None
        peak = 0
        next_rss = next_shm_sample = 0.0
        forwarded = False
        last_event = time.monotonic()
        supervisor_deadline = None
        steps = self.steps
        progress_k = 0
        while True:
            with lock:
                fresh, events[:] = list(events), []
            for event in fresh:
                last_event = time.monotonic()
                kind = event.get("event")
                if kind == "started":
                    startup = time.monotonic() - t0
                    self.startup_detail = event.get("startup")
                    for child in [supervisor] + hosts:
                        cpu = _cpu_seconds(child.popen.pid)
                        if cpu is not None:
                            self.cpu_at_start[child.name] = cpu
                    next_rss = next_shm_sample = 0.0  # every participant is up: sample now
                elif kind == "progress":
                    progress_k = int(event["k"])
                    if self.progress is not None:
                        self.progress(progress_k, int(event.get("steps", steps)),
                                      float(event["wall"]))
                elif kind == "handshake":  # a long start-up: how far it got
                    if self.progress is not None and not getattr(self.progress, "quiet", False):
                        waiting = event.get("missing") or []
                        print(f"deltasync launch: start-up: {event.get('ready')}/"
                              f"{event.get('agents')} agents ready, telemetry of "
                              f"{event.get('telemetry')}/{event.get('processes')} processes "
                              f"heard after {event.get('s')} s"
                              + (f" (waiting for agents {_ids_text(waiting)})" if waiting
                                 else ""), file=sys.stderr, flush=True)
                    for line in event.get("states") or []:
                        print(f"deltasync launch:   {line}", file=sys.stderr, flush=True)
                elif kind == "result":
                    result = event
                elif kind == "foxglove":  # the live view is up (its port, if 0 was asked)
                    self.foxglove_port = int(event["port"])
                    print(f"deltasync launch: foxglove: ws://{event.get('host', '127.0.0.1')}:"
                          f"{event['port']} ({event.get('topics')} topics, at most "
                          f"{event.get('rate'):g} sample times per second)",
                          file=sys.stderr, flush=True)
                elif kind == "intrusion":  # a foreign writer's samples were dropped
                    print(f"deltasync launch: warning: {event.get('message')}",
                          file=sys.stderr, flush=True)
            now = time.monotonic()
            if now >= next_rss:
                everyone = [supervisor] + hosts
                alive = [c.popen.pid for c in everyone if c.popen.poll() is None]
                peak = max(peak, _rss_bytes(os.getpid()) + sum(_rss_bytes(p) for p in alive))
                if startup is not None and result is None:  # stepping
                    for child in everyone:
                        cpu = _cpu_seconds(child.popen.pid)
                        if cpu is not None:
                            self.cpu_last[child.name] = cpu
                    self.k_at_cpu_last = progress_k
                next_rss = now + RSS_INTERVAL_S
                if now >= next_shm_sample:  # which shared memory is ours, for the clean-up
                    self._shm_ours |= shm_mapped_by(alive)
                    next_shm_sample = now + SHM_SAMPLE_S
            if state["signal"] is not None and not forwarded:
                forwarded = True
                self._send(supervisor, signal.SIGINT)
                supervisor_deadline = now + SHUTDOWN_GRACE_S
            sup_code = supervisor.popen.poll()
            for child in hosts:
                code = child.popen.poll()
                if code is None or child.reported or result is not None or forwarded:
                    continue
                child.reported = True
                tail = _tail(child.log, 1)
                what = "process" if child.host is None else "'deltasync host' process"
                detail = f"its {what} (pid {child.popen.pid}) {_describe_exit(code)}"
                if tail and code > 0:
                    detail += f" ({tail[-1].strip()[:200]})"
                self._note(supervisor, {"kind": "lost", "agents": child.agents,
                                        "detail": detail, "host": child.host})
            if sup_code is not None:
                break
            # a wedged supervisor: it has its own timeouts, this is the last resort (its
            # start-up clock starts after its own imports and design, slow on a loaded machine)
            limit = self.startup_timeout if startup is None else self.progress_timeout
            margin = 30.0 if startup is not None else 120.0
            if now - last_event > limit + margin and supervisor_deadline is None:
                self._send(supervisor, signal.SIGTERM)
                supervisor_deadline = now + KILL_GRACE_S
            if supervisor_deadline is not None and now > supervisor_deadline:
                self._send(supervisor, signal.SIGKILL)
                supervisor_deadline = now + 60.0
            time.sleep(POLL_S)
        # the supervisor has exited: give the agents their grace, then make sure
        time.sleep(0.1)
        with lock:
            for event in events:
                if event.get("event") == "result":
                    result = event
        per_process = max(len(h) for h in self.hosts)
        common = {"run_id": self.run_id, "domain_id": self.domain.domain_id,
                  "processes": len(self.hosts) + 1, "agents_per_process": per_process,
                  "startup_s": startup, "peak_rss_bytes": peak, "namespace": self.namespace,
                  "foxglove_port": self.foxglove_port}
        if result is None:
            # the supervisor died without its result: no "stop" will reach the agents, so
            # interrupt them now rather than after the grace period
            for child in hosts:
                self._send(child, signal.SIGTERM)
            code = supervisor.popen.returncode
            tail = _tail(supervisor.log, 1)
            reason = f"the supervisor {_describe_exit(code)}"
            if tail:
                reason += f": {tail[-1].strip()[:300]}"
            status = "interrupted" if state["signal"] is not None else "failed"
            return LaunchResult(status, EXIT_INTERRUPTED if status == "interrupted"
                                else EXIT_FAILED, reason, None, **common)
        status = result.get("status", "failed")
        code = int(result.get("exit", EXIT_FAILED))
        for child in hosts:  # a lost host never hears "stop": do not wait for it
            if child.host and f"host {child.host} lost" in (result.get("reason") or ""):
                self._send(child, signal.SIGTERM)
        if state["signal"] is not None and status == "ok":
            status, code = "interrupted", EXIT_INTERRUPTED
        return LaunchResult(status, code, result.get("reason"), result.get("summary"),
                            **common)

    def loop_cpu_per_step(self) -> float | None:
        """CPU seconds per step of all the run's processes while stepping (sampled from /proc:
        from step 0 to the last sample, over the steps logged by then); None if unmeasured."""
        names = set(self.cpu_at_start) & set(self.cpu_last)
        if not names or self.k_at_cpu_last < 1:
            return None
        return sum(self.cpu_last[n] - self.cpu_at_start[n] for n in names) / self.k_at_cpu_last

    def _reap(self, children: list) -> None:
        """Wait for every child; SIGTERM, then SIGKILL, the ones that overstay."""
        deadline = time.monotonic() + SHUTDOWN_GRACE_S
        for stage in (None, signal.SIGTERM, signal.SIGKILL):
            if stage is not None:
                for child in children:
                    if child.popen.poll() is None:
                        self._send(child, stage)
                deadline = time.monotonic() + KILL_GRACE_S
            while time.monotonic() < deadline:
                if all(child.popen.poll() is not None for child in children):
                    break
                time.sleep(POLL_S)
            if all(child.popen.poll() is not None for child in children):
                break
        for child in children:
            try:
                child.popen.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
            for stream in (child.popen.stdin, child.popen.stdout):
                if stream is not None:
                    try:
                        stream.close()
                    except OSError:
                        pass

    @staticmethod
    def _send(child: Child, signum: int) -> None:
        if child.popen.poll() is None:
            try:
                child.popen.send_signal(signum)
            except ProcessLookupError:
                pass

    _note_lock = threading.Lock()

    @classmethod
    def _note(cls, supervisor: Child, note: dict) -> None:
        with cls._note_lock:
            cls._write_note(supervisor, note)

    @staticmethod
    def _write_note(supervisor: Child, note: dict) -> None:
        try:
            supervisor.popen.stdin.write((json.dumps(note) + "\n").encode())
            supervisor.popen.stdin.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass

    def _failure_tail(self, supervisor, hosts) -> list:
        lines = []
        for child in ([supervisor] if supervisor else []) + hosts:
            code = child.popen.returncode
            if code not in (0, None, EXIT_INTERRUPTED):
                for line in _tail(child.log, 2):
                    lines.append(f"{child.name}: {line.strip()[:300]}")
        return lines[:12]

    # -- a run across hosts ------------------------------------------------------------------
    def _multihost_env(self, run_dir: str, env: dict) -> dict:
        """The supervisor's environment: its Fast DDS profile (participant 0 on the launcher's
        address, every agent process as a peer); the plan, written for the hosts."""
        from deltasync_ros.ros import hosts as H

        if self.emulation is not None:  # before the supervisor binds to its address
            self.emulation.create()
        launcher = self.plan["launcher"]
        profile = os.path.join(run_dir, "supervisor.xml")
        with open(profile, "w", encoding="utf-8") as handle:
            handle.write(H.fastdds_profile(launcher["address"], 0, self.domain.domain_id,
                                           [tuple(p) for p in launcher["peers"]]))
        self.plan_path = os.path.join(run_dir, "plan.json")
        with open(self.plan_path, "w", encoding="utf-8") as handle:
            json.dump(self.plan, handle)
        return H.participant_env(env, self.domain.domain_id, profile)

    def _start_hosts(self, run_dir: str, supervisor: Child) -> list:
        """Start every host's ``deltasync host``: in its emulated host, over ssh, or here;
        for any other host print the command to run there (the supervisor waits for it)."""
        from deltasync_ros.ros import hosts as H

        line = (json.dumps(self.plan) + "\n").encode()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        children = []
        for index, entry in enumerate(self.plan["hosts"]):
            agents = [i for p in entry["processes"] for i in p["agents"]]
            local = [self.python, "-m", "deltasync_ros.cli.main", "host", "-", "--host",
                     entry["name"], *(["--keep-logs"] if self.keep_logs else [])]
            if entry.get("ssh"):  # emulated too: ssh is then what enters the namespace
                cmd = H.ssh_argv(entry)
            elif self.emulation is not None:
                cmd = ["ip", "netns", "exec", self.emulation.netns_of(index), *local]
            elif H.is_local(entry["address"]):
                cmd = local
            else:
                print(f"deltasync launch: host {entry['name']} ({entry['address']}): waiting "
                      f"for it; copy {self.plan_path} there and run: "
                      f"{H.host_command(entry, self.plan_path)}", file=sys.stderr, flush=True)
                continue
            log = os.path.join(run_dir, f"host_{entry['name']}.log")
            with open(log, "wb") as handle:
                popen = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=handle,
                                         preexec_fn=die_with_parent, close_fds=True)
            child = Child(f"host_{entry['name']}", popen, log, agents=agents,
                          host=entry["name"])
            try:
                popen.stdin.write(line)
                popen.stdin.flush()
            except OSError:
                pass
            threading.Thread(target=self._host_events, args=(child, supervisor),
                             daemon=True).start()
            children.append(child)
        return children

    def _host_events(self, child: Child, supervisor: Child) -> None:
        """Forward a host's 'lost' events (an agent process exited early) to the supervisor."""
        for line in child.popen.stdout:
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if event.get("event") == "lost":
                self._note(supervisor, {"kind": "lost", "agents": event.get("agents", []),
                                        "detail": event.get("detail", ""),
                                        "host": child.host})
