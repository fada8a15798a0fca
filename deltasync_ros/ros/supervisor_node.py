"""Supervisor node: the run's clock, disturbance injection, bag and verdict.

After the start handshake it drives the lock-step clock with a flow-control window, records
every complete t_k and the w it injected, and ends the run on the first fault; the bag is
closed in every exit path. With ``report`` it writes JSON lines for the launcher.
"""

from __future__ import annotations

import faulthandler
import json
import math
import os
import queue
import signal
import struct
import sys
import threading
import time

import numpy as np
from rcl_interfaces.msg import ParameterType
from rclpy.duration import Duration
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from deltasync_ros.errors import EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, InputError
from deltasync_ros.files import clean_json
from deltasync_ros.kernel import make_kernel, node_times
from deltasync_ros.ros.checks import SampleError, check_step_sample
from deltasync_ros.ros.inbox import Inbox, own_writer_gid, publisher_gid
from deltasync_ros.ros.params import (
    ParameterError,
    check_overrides,
    declare,
    node_options,
    parse_groups,
)
from deltasync_ros.ros.process import CLOCK, node_main
from deltasync_ros.ros.qos import EXCHANGE, LATCHED, LATCHED_READER
from deltasync_ros.run.stepping import STEP_LAG, StepClock
from deltasync_ros.run.summary import SummaryAccumulator
from deltasync_ros.run.wiring import Wiring
from deltasync_ros.scenario import horizon_steps
from deltasync_ros.wire import topics
from deltasync_ros.wire.cdr import JointStateWire, WireError, stamp_ns
from deltasync_ros.wire.telemetry import telemetry_fields, unpack_telemetry

DIVERGENCE_GRACE_S = 0.5  # for reports of other agents diverging at the same step
PROGRESS_INTERVAL_S = 0.2
SUPERVISOR_PARAMETERS = ("scenario", "steps", "groups", "window", "progress_timeout",
                         "startup_timeout", "startup_stall_timeout", "hello_period", "out",
                         "run_id", "report",
                         "watch_stdin", "foxglove_port", "foxglove_rate", "hosts", "realtime",
                         "rtf")
HOST_CHECK_AFTER_S = 1.0  # a run across hosts: stalled this long, ask the graph who is gone
HOST_CHECK_EVERY_S = 0.5
STARTUP_REPORT_S = 5.0  # a start-up this long reports how many agents are ready
# a start-up in which no agent became ready (and no telemetry said hello) for this long, while
# every missing agent's host is up, has stalled: it fails then, naming the agents, rather than
# at the start-up timeout (minutes at the sizes that need a long one); the default of the
# ``startup_stall_timeout`` parameter (launch --startup-stall-timeout). Longer than an agent
# process takes to notice a discovery DDS will not repair and rejoin (agent_node: 60 s at most).
STARTUP_STALL_S = 100.0
# a process whose readers we matched this long ago while none of its writers is matched here
# is told to rejoin (``_order_rejoins``), at most REJOIN_ORDERS_MAX times
REJOIN_ORDER_S = 20.0
REJOIN_ORDERS_MAX = 3
# the start handshake: a hello on a writer as soon as its matched readers change, and on every
# writer every HELLO_ROUND_S (with hundreds of processes, a hello on every writer every
# hello_period was most of the start-up's CPU)
HELLO_ROUND_S = 1.0


class RunFailure(Exception):
    """The run failed: reason (one line) and the bag event describing it."""

    def __init__(self, reason: str, kind: str = "fault", **fields):
        super().__init__(reason)
        self.kind, self.fields = kind, fields


def run_clock(scenario, design, kernel, steps: int):
    """The run's clock (t_k and dt_k) and the wiring it was built from, or None.

    simulation.step: adaptive chooses dt_k from the telemetry, the rule of the reference
    engine on the same data, and needs the in-degrees (and later the neighbour sums); a fixed
    step needs neither, so the graph (O(N + edges) at start-up) is not built for it here."""
    sim = scenario.simulation
    wiring = None
    if sim.step == "adaptive":
        wiring = Wiring.from_graph(scenario.build_graph())
        degree = wiring.degree
    else:  # unused by a fixed step's clock
        degree = np.zeros(scenario.n_agents)
    clock = StepClock(sim, kernel, degree, delta=design.delta, t_final=steps * sim.dt)
    return clock, wiring


class SupervisorNode(Node):
    """The supervisor: parameters and endpoints; ``run()`` is the whole run."""

    def __init__(self, *, context=None):
        super().__init__("supervisor", context=context, **node_options())
        self._read_parameters()
        from deltasync_ros.design import synthesize
        from deltasync_ros.scenario import load_scenario

        self.scenario = load_scenario(self.scenario_path, check_graph=False)  # not needed
        self.design = synthesize(self.scenario.model, self.scenario.protocol)
        sim = self.scenario.simulation
        self.N = self.scenario.n_agents
        self.dt, self.substeps = sim.dt, sim.substeps
        self.steps = self.steps or horizon_steps(sim.t_final, sim.dt)
        self.disturbance = self.scenario.build_disturbance()
        self.kernel = make_kernel(self.design, rho0=self.scenario.protocol.rho0, hold=sim.hold)
        self.clock, self._wiring = run_clock(self.scenario, self.design, self.kernel,
                                             self.steps)
        self.adaptive = self.clock.adaptive
        if self.adaptive:
            self.window = min(self.window, STEP_LAG)  # dt_k needs the telemetry of k - lag
        slots = 0
        if self.scenario.network is not None:  # the slot width; the wiring is cached
            slots = max([len(row) for row in self.wiring.rows] + [1])
        self.fields = telemetry_fields(self.kernel, slots)
        self.output_names = tuple(self.kernel.exchanged)
        self.groups = parse_groups(self.groups_text, self.N, "supervisor")
        self.host_agents = parse_hosts(self.hosts_text, self.N)
        self.host_of = {i: h for h, agents in self.host_agents.items() for i in agents}
        # a run across hosts: one w writer and one telemetry reader per host (topics.
        # host_prefix), so that our endpoints, which discovery sends to every participant, do
        # not grow with the processes; one host: one of each per process
        self.shared = bool(self.host_agents)
        self.w_blocks = list(self.host_agents.values()) if self.shared else self.groups
        if self.shared:
            block_of = {i: b for b, block in enumerate(self.w_blocks) for i in block}
            self.tel_block = [block_of[g[0]] for g in self.groups]
            if any(block_of[i] != block_of[g[0]] for g in self.groups for i in g):
                raise ParameterError("supervisor: hosts: a process's agents on two hosts")
        labels = topics.signal_labels(self.fields)
        self.width = len(labels)
        self.telemetry_wires = [JointStateWire(topics.group_labels(g, labels))
                                for g in self.groups]
        nodes_per_step = 2 * self.substeps + 1
        w_labels = topics.disturbance_labels(nodes_per_step, self.scenario.model.q)
        step_label = [topics.STEP_LABEL] if self.adaptive else []  # dt_k, last
        self.w_wires = [JointStateWire(topics.group_labels(g, w_labels) + step_label)
                        for g in self.w_blocks]
        self.w_index = [np.array(g) - 1 for g in self.w_blocks]
        self.group_index = [np.array(g) - 1 for g in self.groups]
        self.process_of = {i: h for h, g in enumerate(self.groups) for i in g}  # agent -> h
        # when each process was last heard (telemetry, status): across hosts, the processes
        # of a host silent for HOST_SILENT_S while the run is stalled are lost (_check_hosts)
        self.heard_at = [time.monotonic()] * len(self.groups)
        self.interrupted = False
        self.w_sent_late = 0  # real time: w samples sent after their step was due
        self._notes = queue.Queue()
        CLOCK.mark("designed")
        self._open_endpoints()
        CLOCK.mark("endpoints")

    @property
    def wiring(self) -> Wiring:
        """The graph's wiring (neighbour sums, in-degrees), built on first use: the adaptive
        clock's and the real-time supervisor's; a fixed step in lock-step needs none."""
        if self._wiring is None:
            self._wiring = Wiring.from_graph(self.scenario.build_graph())
        return self._wiring

    def _read_parameters(self) -> None:
        S, I, D, B = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                      ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_BOOL)
        try:
            self.scenario_path = declare(self, "scenario", S, "")
            self.steps = declare(self, "steps", I, 0)
            self.groups_text = declare(self, "groups", S, "")
            self.window = declare(self, "window", I, 8)
            self.progress_timeout = declare(self, "progress_timeout", D, 10.0)
            self.startup_timeout = declare(self, "startup_timeout", D, 60.0)
            self.startup_stall_timeout = declare(self, "startup_stall_timeout", D,
                                                 STARTUP_STALL_S)
            self.hello_period = declare(self, "hello_period", D, 0.2)
            self.out = declare(self, "out", S, "")
            self.run_id = declare(self, "run_id", S, "")
            self.report = declare(self, "report", B, False)
            self.watch_stdin = declare(self, "watch_stdin", B, False)
            self.foxglove_port = declare(self, "foxglove_port", I, -1)  # -1: no live view
            self.foxglove_rate = declare(self, "foxglove_rate", D, 20.0)
            self.hosts_text = declare(self, "hosts", S, "")  # "name=1,2;name2=3" (across hosts)
            self.realtime = declare(self, "realtime", B, False)
            self.rtf = declare(self, "rtf", D, 1.0)
        except Exception as exc:
            raise ParameterError(f"supervisor: {exc}") from None
        check_overrides(self, SUPERVISOR_PARAMETERS)
        if not self.scenario_path or not os.path.isfile(self.scenario_path):
            raise ParameterError(f"supervisor: scenario: no such file {self.scenario_path!r}")
        if self.steps < 0:
            raise ParameterError(f"supervisor: steps: expected >= 0, found {self.steps}")
        if self.window < 1:
            raise ParameterError(f"supervisor: window: expected >= 1, found {self.window}")
        if not -1 <= self.foxglove_port <= 65535:
            raise ParameterError(f"supervisor: foxglove_port: expected -1 (off) or 0..65535, "
                                 f"found {self.foxglove_port}")
        for key in ("progress_timeout", "startup_timeout", "startup_stall_timeout",
                    "hello_period", "foxglove_rate", "rtf"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"supervisor: {key}: expected a number > 0, found {value}")
        if self.out and not os.path.isdir(os.path.dirname(os.path.abspath(self.out))):
            raise ParameterError(f"supervisor: out: folder of {self.out!r} does not exist")

    def _open_endpoints(self) -> None:
        def unused(_msg):
            pass

        self.inbox = Inbox(self.context)
        w_topic = topics.host_disturbance_topic if self.shared else \
            topics.group_disturbance_topic
        self.w_pubs = [self.create_publisher(JointState, w_topic(g), EXCHANGE)
                       for g in self.w_blocks]
        self.control_pub = self.create_publisher(String, topics.CONTROL_TOPIC, LATCHED)
        # what the run is, latched for any late reader (deltasync watch, a custom tool)
        self.scenario_pub = self.create_publisher(String, topics.SCENARIO_TOPIC, LATCHED)
        self.design_pub = self.create_publisher(String, topics.DESIGN_TOPIC, LATCHED)
        self.tel_expected = [0] * len(self.groups)
        self.tel_hello = [False] * len(self.groups)
        # legitimate writers' GIDs (hex) by topic: ours, and the agents' from their "ready";
        # sent in "start" (readers drop samples of any other writer: intrusions)
        self.writers = {}
        for block, pub in zip(self.w_blocks, self.w_pubs, strict=True):
            gid = own_writer_gid(self, pub)
            if gid is not None:
                self.writers[w_topic(block)] = gid
        self.tel_gids = [None] * len(self.groups)  # bytes once started (b"": not filtered)
        self.intrusions = []  # the intrusion reports (dicts), in arrival order
        self.bag = None
        self.tel_subs = []  # one per process (one host), one per host (across hosts)
        if self.shared:
            self.tel_handlers = [self._telemetry_handler(h) for h in range(len(self.groups))]
            self.tel_process = {}  # a process's telemetry writer GID (its "ready") -> process
            self.tel_gid_of = {}  # process -> that GID
            self.tel_early = {}  # writer GID -> its last sample before its process's "ready"
            for b, block in enumerate(self.w_blocks):
                sub = self.create_subscription(JointState, topics.host_telemetry_topic(block),
                                               unused, EXCHANGE, raw=True)
                self.inbox.add(sub, self._shared_telemetry_handler(b), raw=True,
                               with_info=True)
                self.tel_subs.append(sub)
        else:
            for h, group in enumerate(self.groups):
                sub = self.create_subscription(JointState, topics.group_telemetry_topic(group),
                                               unused, EXCHANGE, raw=True)
                self.inbox.add(sub, self._telemetry_handler(h), raw=True, with_info=True)
                self.tel_subs.append(sub)
        self.timing = None
        if self.realtime:  # the agents' timing: ages, lateness, overruns (ros/realtime.py)
            from deltasync_ros.ros.realtime import TimingRecord, timing_topic

            log = os.path.splitext(self.out)[0] + ".realtime.csv" if self.out else None
            self.timing = TimingRecord(self, log)
            for h, group in enumerate(self.groups):
                sub = self.create_subscription(JointState, timing_topic(group), unused, EXCHANGE,
                                               raw=True)
                self.inbox.add(sub, self.timing.handler(h), raw=True, with_info=True)
        self.status_sub = self.create_subscription(String, topics.STATUS_TOPIC, unused,
                                                   LATCHED_READER)
        self.inbox.add(self.status_sub, self._on_status, raw=False)
        self.ready = [False] * self.N
        self.startups = {}  # first agent of a process -> its StartupClock marks at "ready"
        self.heard_gids = {}  # first agent -> {topic: writer GID whose hello it counted}
        self.waiting = {}  # the inputs a process still waits for (diagnostics), by first agent
        self.matched = {}  # and what its DDS discovery has matched (diagnostics)
        self.rejoin_orders = {}  # process -> how many times it was told to rejoin
        self.reader_seen = {}  # across hosts: participant (GUID prefix) -> its w reader seen
        self.rejoin_ordered = set()  # across hosts: the participants told to rejoin
        self.rejoin_pending = []  # of those, the ones still in the graph without a writer
        self.rejoin_sent = 0  # rejoin samples sent (each one's order)
        self.stalled = {}  # first agent -> (k, inputs it waits for) of a stalled process
        self.errors = []  # (agent, status dict), in arrival order
        self.divergences = []  # (step, agent, status dict)
        self.pending = {}  # k -> [rows (N, width), processes in]

    # -- inputs ------------------------------------------------------------------------------
    def _telemetry_handler(self, h: int):
        group = self.groups[h]
        label = self._telemetry_topic(h)  # across hosts: the host's topic it writes to
        wire, index, clock = self.telemetry_wires[h], self.group_index[h], self.clock
        shape = (len(group), self.width)

        def handle(buf, info):
            expected_gid = self.tel_gids[h]
            if expected_gid is None:  # before the start: only hellos are legitimate
                try:
                    hello = wire.decode(buf)[2] is None
                except (WireError, ValueError, struct.error):
                    hello = False
                if hello:
                    self.tel_hello[h] = True
                else:
                    self._intrusion(h, publisher_gid(info), None)
                return
            if expected_gid and publisher_gid(info) != expected_gid:
                self._intrusion(h, publisher_gid(info), expected_gid)
                return
            k = self.tel_expected[h]
            if clock.adaptive and k >= len(clock.ticks):
                raise RunFailure(f"agent {group[0]}: sample k={k} on {label} beyond the last "
                                 f"step planned ({len(clock.ticks) - 1})", agent=group[0])
            values = wire.take_step(buf, k, stamp_ns(clock.t(k)))
            if values is None:
                values = self._check_telemetry(h, buf, label)
                if values is None:
                    return
            if not clock.adaptive and k > self.steps:
                raise RunFailure(f"agent {group[0]}: sample k={k} on {label} beyond the last "
                                 f"step {self.steps}", agent=group[0])
            self.tel_expected[h] = k + 1
            self.tel_hello[h] = True
            self.heard_at[h] = time.monotonic()
            slot = self.pending.get(k)
            if slot is None:
                slot = self.pending[k] = [np.empty((self.N, self.width)), 0]
            slot[0][index] = values.reshape(shape)
            slot[1] += 1

        return handle

    def _shared_telemetry_handler(self, b: int):
        """The telemetry reader of host b (across hosts): each sample goes to the handler of
        the process whose writer sent it (its GID, from its "ready"); before that "ready" the
        writer's last sample waits; after the start an unknown writer is an intrusion."""
        topic = topics.host_telemetry_topic(self.w_blocks[b])

        def handle(buf, info):
            gid = publisher_gid(info)
            h = self.tel_process.get(gid)
            if h is not None and self.tel_block[h] == b:
                self.tel_handlers[h](buf, info)
            elif self.tel_gids[0] is None:  # before the start
                if gid is not None:
                    self.tel_early[gid] = bytes(buf)
            else:
                key = gid.hex() if gid else "unknown"
                if (topic, key) not in {(r["topic"], r["gid"]) for r in self.intrusions}:
                    self._record_intrusion({"agents": [self.w_blocks[b][0]], "topic": topic,
                                            "gid": key, "expected": None,
                                            "k": min(self.tel_expected), "reader": "supervisor"})

        return handle

    def _telemetry_writer(self, h: int, hex_gid) -> None:
        """Across hosts: process h's telemetry writer (from its "ready"); a new one (it
        rejoined) replaces the old, whose hello no longer counts."""
        try:
            gid = bytes.fromhex(str(hex_gid))
        except ValueError:
            return
        old = self.tel_gid_of.get(h)
        if old == gid:
            return
        if old is not None:
            self.tel_process.pop(old, None)
            self.tel_hello[h] = False
        self.tel_process[gid], self.tel_gid_of[h] = h, gid
        early = self.tel_early.pop(gid, None)
        if early is not None:
            self.tel_handlers[h](early, {"publisher_gid": {"data": gid}})

    def _check_telemetry(self, h: int, buf, label: str):
        """Values of a telemetry sample that is not the expected one byte for byte (None for a
        hello); raises RunFailure for a gap, duplicate, wrong stamp or wrong layout."""
        agent = self.groups[h][0]
        try:
            k = self.tel_expected[h]
            values = check_step_sample(self.telemetry_wires[h], buf, label, k, self.dt,
                                       f"agent {agent}", t_k=self.clock.t(k))
        except SampleError as exc:
            kind = "sequence" if exc.kind == "sequence" else "fault"
            raise RunFailure(str(exc), kind=kind, agent=agent, **exc.fields) from None
        if values is None:
            self.tel_hello[h] = True
        return values

    def _intrusion(self, h: int, gid, expected) -> None:
        """A telemetry sample of group h from a foreign writer (or a step sample before the
        start, when only hellos are legitimate): dropped; the first of each writer is logged."""
        topic = self._telemetry_topic(h)
        key = gid.hex() if gid else "unknown"
        if (topic, key) not in {(r["topic"], r["gid"]) for r in self.intrusions}:
            self._record_intrusion({"agents": [self.groups[h][0]], "topic": topic, "gid": key,
                                    "expected": expected.hex() if expected else None,
                                    "k": self.tel_expected[h], "reader": "supervisor"})

    def _telemetry_topic(self, h: int) -> str:
        """The topic of process h's telemetry: its own, or (across hosts) its host's."""
        if self.shared:
            return topics.host_telemetry_topic(self.w_blocks[self.tel_block[h]])
        return topics.group_telemetry_topic(self.groups[h])

    def _record_intrusion(self, report: dict) -> None:
        """A foreign writer's sample was dropped (by an agent or by us): bag event, launcher."""
        report = {key: report.get(key) for key in ("agents", "topic", "gid", "expected", "k",
                                                   "reader")}
        self.intrusions.append(report)
        reader = report.get("reader") or f"agent {report['agents'][0]}"
        message = (f"intrusion: {reader} dropped samples on {report['topic']} from a foreign "
                   f"publisher (gid {report['gid']})")
        print(f"supervisor_node: warning: {message}", file=sys.stderr, flush=True)
        k = report.get("k")
        if self.bag is not None:
            try:
                self.bag.event(self.clock.t(min(int(k or 0), len(self.clock.ticks) - 1))
                               if self.adaptive else int(k or 0) * self.dt, "intrusion",
                               reason=message,
                               **clean_json(report))
            except Exception:
                pass
        self.emit("intrusion", message=message, **clean_json(report))

    def _on_status(self, msg) -> None:
        try:
            data = json.loads(msg.data)
            kind, agents = data["kind"], [int(i) for i in data["agents"]]
        except (ValueError, KeyError, TypeError):
            return
        agents = [i for i in agents if 1 <= i <= self.N]
        if not agents:
            return
        self.heard_at[self.process_of[agents[0]]] = time.monotonic()
        if kind == "ready":
            for i in agents:
                self.ready[i - 1] = True
            if isinstance(data.get("startup"), dict):
                self.startups[agents[0]] = data["startup"]
            if isinstance(data.get("heard"), dict):
                self.heard_gids[agents[0]] = {str(t): [str(g) for g in gids]
                                              for t, gids in data["heard"].items()
                                              if isinstance(gids, list)}
            writers = data.get("writers")
            if isinstance(writers, dict):
                writers = {str(t): str(g) for t, g in writers.items()}
                h = self.process_of.get(agents[0])
                if self.shared and h is not None:  # the host's telemetry topic: by process
                    gid = writers.pop(self._telemetry_topic(h), None)
                    if gid is not None:
                        self._telemetry_writer(h, gid)
                self.writers.update(writers)
        elif kind == "intrusion":
            self._record_intrusion({**data, "agents": agents})
        elif kind == "waiting":
            if "k" not in data:  # before the start: not (or no longer: a stale hello) ready
                for i in agents:
                    self.ready[i - 1] = False
                self.heard_gids.pop(agents[0], None)
            self.waiting[agents[0]] = list(data.get("missing", []))
            if isinstance(data.get("matched"), dict):
                self.matched[agents[0]] = data["matched"]
            if "k" in data:
                self.stalled[agents[0]] = (int(data["k"]), list(data.get("missing", [])))
        elif kind == "error":
            agent = int(data.get("agent", agents[0]))
            if data.get("fault") == "diverged":
                self.divergences.append((int(data["step"]), agent, data))
            else:
                self.errors.append((agent, data))

    def _stdin_reader(self) -> None:
        for line in sys.stdin:
            try:
                self._notes.put(json.loads(line))
            except ValueError:
                continue
        self._notes.put({"kind": "eof"})

    def _check_notes(self, k: int) -> None:
        """Launcher notes (a lost agent process), agents' error reports, signals."""
        if self.interrupted:
            raise KeyboardInterrupt
        while True:
            try:
                note = self._notes.get_nowait()
            except queue.Empty:
                break
            if note.get("kind") == "lost":
                agents = [int(i) for i in note.get("agents", [])]
                self._lost(agents, note.get("detail", ""), note.get("host"), k)
            if note.get("kind") == "eof":  # the launcher is gone
                raise KeyboardInterrupt
        if self.errors:
            agent, data = self.errors[0]
            raise RunFailure(data.get("message") or f"agent {agent} reported an error",
                             kind=data.get("fault", "fault"), agent=agent,
                             step=data.get("step"))

    def _lost(self, agents: list, detail: str, host: str | None, k: int) -> None:
        """Fail the run: these agents (or all of a host's) are gone."""
        owed = [self.tel_expected[h] for h, g in enumerate(self.groups)
                if set(g) & set(agents)]
        step = min(owed) if owed else k  # the first sample it never delivered
        fields = {"agents": agents, "step": step}
        if host and sorted(agents) == self.host_agents.get(host):
            fields["host"] = host
            raise RunFailure(f"host {host} lost (agents {_ids(agents)}) at step k={step}: "
                             f"{detail}".rstrip(": "), kind="lost", **fields)
        noun = "agent" if len(agents) == 1 else "agents"
        where = f" (host {host})" if host else ""
        if host:
            fields["host"] = host
        raise RunFailure(f"{noun} {_ids(agents)}{where} lost at step k={step}: "
                         f"{detail}".rstrip(": "), kind="lost", **fields)

    def _check_hosts(self, k: int) -> None:
        """A run across hosts, stalled at step k: a process that owes telemetry (it has not
        delivered step k) and has not been heard for HOST_SILENT_S (neither telemetry nor
        status: a live agent process says "waiting" every second while stalled and "alive"
        every second while busy with a long step or done, agent_node.ALIVE_EVERY_S) fails the
        run: it died or hung, or its host's link is down. A process that is done or ahead
        owes nothing and is never named. Not the DDS lease: that is long (hosts.LEASE_S), so
        that a starved participant is not dropped by its peers during a start-up (README,
        "Running across machines")."""
        for host, gone, whole in silent_hosts(self.host_agents, self.groups, self.heard_at,
                                              self.tel_expected, k, time.monotonic()):
            from deltasync_ros.ros.hosts import HOST_SILENT_S

            why = (f"its processes not heard for {HOST_SILENT_S:g} s (they died or hung, or "
                   f"its link is down)" if whole else
                   f"not heard for {HOST_SILENT_S:g} s (died or hung, or unreachable)")
            self._lost(gone, why, host, k)

    def _startup_failure(self, when: str, heard) -> None:
        """Fail the start-up: the agents not ready (or whose telemetry is not heard), what the
        first few wait for, and their hosts."""
        missing = [i + 1 for i in range(self.N) if not self.ready[i]]
        silent = [g[0] for h, g in enumerate(self.groups) if not heard(h)]
        stale = stale_hellos(self.heard_gids, self.writers)
        what = (f"no 'ready' from agents {_ids(missing)}" if missing else
                f"no telemetry hello from agents {_ids(silent)}" if silent else
                "ready on the hello of a writer that has been replaced (a rejoin): "
                + ", ".join(f"agent {i} on {t}" for i, t in stale[:4]))
        if missing:
            nodes = self._graph_nodes()
            what += f" ({'; '.join(self._startup_state(h, nodes) for h in self._not_ready()[:3])})"
        if missing and missing[0] in self.host_of:
            late = sorted({self.host_of[i] for i in missing})
            what += f"; host{'s' if len(late) > 1 else ''} {', '.join(late)}"
        raise RunFailure(f"startup: {what} {when}", kind="startup", agents=missing or silent)

    def _order_rejoins(self, reader_since: dict, now: float, heard) -> None:
        """A process whose w reader we have matched (its participant and its readers are known
        here) but none of whose writers (telemetry, status) for REJOIN_ORDER_S: our discovery
        of its writers is half-done and DDS will not repair it (agent_node, rejoining), while
        it may think itself ready. It is told on control (its readers match ours) to rejoin
        with a new participant; at most REJOIN_ORDERS_MAX times."""
        for h, since in reader_since.items():
            first = self.groups[h][0]
            if (heard(h) or first in self.waiting or self.ready[first - 1]
                    or now - since < REJOIN_ORDER_S
                    or self.rejoin_orders.get(h, 0) >= REJOIN_ORDERS_MAX
                    or self.tel_subs[h].get_publisher_count() > 0):
                continue
            self.rejoin_orders[h] = self.rejoin_orders.get(h, 0) + 1
            reader_since[h] = now  # its next chance after as long again
            self._control("rejoin", agents=list(self.groups[h]),
                          order=sum(self.rejoin_orders.values()))
            print(f"supervisor_node: agents {_ids(self.groups[h])}: their readers are "
                  f"matched here but none of their writers after {REJOIN_ORDER_S:g} s: told "
                  f"to rejoin with a new DDS participant", file=sys.stderr, flush=True)

    def _order_participant_rejoins(self, now: float, resend: bool = False) -> None:
        """Across hosts, where our w writers and telemetry readers are per host: the rule of
        ``_order_rejoins`` by DDS participant (the first 12 bytes of an endpoint's GID, its
        GUID prefix). A participant with a reader on a w topic of ours, known here for
        REJOIN_ORDER_S, with no writer known here (telemetry, status) is half discovered; it
        is told to rejoin (a rejoin makes a new participant, with a new prefix). control is
        latched with depth 1, so a later sample (a hello) replaces an order before a
        half-discovered reader may have it: the order is cumulative (every participant
        ordered and still in the graph without a known writer, rejoin_pending) and is sent
        again every round while one remains, and after every hello (``resend``: only that)."""
        if not resend:
            try:
                writers = {bytes(info.endpoint_gid)[:12]
                           for sub in [*self.tel_subs, self.status_sub]
                           for info in self.get_publishers_info_by_topic(sub.topic_name)}
                readers = {bytes(info.endpoint_gid)[:12] for pub in self.w_pubs
                           for info in self.get_subscriptions_info_by_topic(pub.topic_name)}
            except Exception:  # the graph is a hint here, never a failure
                return
            due, self.rejoin_pending = rejoin_due(readers, writers, self.reader_seen,
                                                  self.rejoin_ordered, now, REJOIN_ORDER_S)
            self.rejoin_ordered.update(due)
            if due:
                print(f"supervisor_node: {len(due)} participant(s) "
                      f"({', '.join(p.hex() for p in due)}): their readers are known here "
                      f"but none of their writers after {REJOIN_ORDER_S:g} s: told to rejoin "
                      f"with a new DDS participant", file=sys.stderr, flush=True)
        if self.rejoin_pending:
            self.rejoin_sent += 1
            self._control("rejoin", participants=[p.hex() for p in self.rejoin_pending],
                          order=self.rejoin_sent)

    def _missing_hosts_up(self) -> bool:
        """True when every agent not ready yet is on a host that is up (one of its agents is
        ready; one host: always): only then is a start-up that stopped moving stalled, not
        waiting for a host that someone has yet to start."""
        if not self.host_of:
            return True
        up = {self.host_of.get(i + 1) for i in range(self.N) if self.ready[i]}
        return all(self.host_of.get(i + 1) in up for i in range(self.N) if not self.ready[i])

    def _not_ready(self) -> list:
        """The processes (indices into groups) with an agent that has not said ready."""
        return [h for h, group in enumerate(self.groups)
                if not all(self.ready[i - 1] for i in group)]

    def _startup_state(self, h: int, nodes: set | None = None) -> str:
        """What the start-up of process h waits for: the inputs its last "waiting" report named
        (each with the writers its DDS has matched), or that it never reported; then how far
        our side of DDS discovery got (its node in our graph, our w writer matched to its
        reader, our telemetry reader to its writer)."""
        group = self.groups[h]
        first = group[0]
        name = "agent" if len(group) == 1 else "agents"
        who = f"{name} {_ids(group)}" + (f" (host {self.host_of[first]})"
                                         if first in self.host_of else "")
        waiting = self.waiting.get(first)
        if waiting is not None:
            matched = self.matched.get(first, {}).get("writers", {})
            inputs = ", ".join(f"{label} ({matched[label]} matched)" if label in matched
                               else label for label in waiting[:4])
            more = f" and {len(waiting) - 4} more" if len(waiting) > 4 else ""
            state = f"{who} waits for a hello on {inputs}{more}"
        else:
            state = f"{who} never reported"
        if nodes is None:
            nodes = self._graph_nodes()
        node = topics.agent_prefix(first) if len(group) == 1 else topics.group_prefix(group)
        if self.shared:  # our endpoints are its host's: what they have matched of the host
            b = self.tel_block[h]
            count = sum(1 for block in self.tel_block if block == b)
            w_readers = self.w_pubs[b].get_subscription_count()
            tel_writers = self.tel_subs[b].get_publisher_count()
            return (f"{state}; here: its node {'in' if node in nodes else 'not in'} the graph, "
                    f"its host's w writer matched to {w_readers} of {count} readers, its "
                    f"host's telemetry reader to {tel_writers} of {count} writers")
        w_readers = self.w_pubs[h].get_subscription_count()
        tel_writers = self.tel_subs[h].get_publisher_count()
        return (f"{state}; here: its node {'in' if node in nodes else 'not in'} the graph, "
                f"our w writer matched to {w_readers} reader{'s' if w_readers != 1 else ''}, "
                f"our telemetry reader to {tel_writers} writer{'s' if tel_writers != 1 else ''}")

    def _graph_nodes(self) -> set:
        try:
            return {name for name, ns in self.get_node_names_and_namespaces()
                    if ns == self.get_namespace()}
        except Exception:  # the graph is diagnostics only
            return set()

    # -- output ------------------------------------------------------------------------------
    def emit(self, event: str, **fields) -> None:
        if self.report:
            sys.stdout.write(json.dumps({"event": event, **fields}) + "\n")
            sys.stdout.flush()

    def _control(self, kind: str, **fields) -> None:
        msg = String()
        msg.data = json.dumps({"kind": kind, **fields})
        self.control_pub.publish(msg)

    def _send_w(self, k: int) -> tuple:
        """w of step k at its RK4 nodes (adaptive: and dt_k last; dt = 0 after the last
        sample K says "no step K": the run ends)."""
        clock = self.clock
        stamp = stamp_ns(clock.t(k))
        if self.adaptive and clock.is_last(k):
            for pub, wire in zip(self.w_pubs, self.w_wires, strict=True):
                pub.publish(wire.encode(k, stamp, np.zeros(len(wire.names))))
            return None
        dt = clock.dt(k)
        times = node_times(clock.t(k), dt, self.substeps)
        w_nodes = np.stack([self.disturbance.sample_all(tau) for tau in times], axis=1)
        for pub, wire, index in zip(self.w_pubs, self.w_wires, self.w_index, strict=True):
            values = w_nodes[index]
            if self.adaptive:
                values = np.concatenate([values.ravel(), [dt]])
            pub.publish(wire.encode(k, stamp, values))
        return times, w_nodes, dt

    # -- phases ------------------------------------------------------------------------------
    def handshake(self) -> float:
        """Hellos until every agent is ready and every telemetry topic said hello."""
        start = time.monotonic()
        next_hello = 0.0
        next_report = start + STARTUP_REPORT_S
        next_round = 0.0
        matched = [-1] * (len(self.w_pubs) + 1)  # readers of each w writer, then of control

        def heard(h: int) -> bool:  # telemetry (and, real time, timing) said hello
            return self.tel_hello[h] and (self.timing is None or self.timing.hello[h])

        progress, last_progress, next_progress = 0, None, start
        reader_since = {}  # process -> when our w writer first matched its reader
        held = False  # the start held for a stale hello (stale_hellos), said once
        while not (all(self.ready) and all(heard(h) for h in range(len(self.groups)))
                   and not stale_hellos(self.heard_gids, self.writers)):
            self._check_notes(0)
            now = time.monotonic()
            if not held and all(self.ready) and stale_hellos(self.heard_gids, self.writers):
                held = True  # said once: the start waits for those readers' new "ready"
                print(f"supervisor_node: start held: "
                      f"{stale_hellos(self.heard_gids, self.writers)[:4]} (agent, input) "
                      f"counted the hello of a writer that has since been replaced (a rejoin)",
                      file=sys.stderr, flush=True)
            if now - start > self.startup_timeout:
                self._startup_failure(f"after {self.startup_timeout:g} s", heard)
            if now >= next_progress:  # a start-up that stopped moving fails now, not at the end
                next_progress = now + 0.5
                count = sum(self.ready) + sum(heard(h) for h in range(len(self.groups)))
                if count > progress:
                    progress, last_progress = count, now
                elif (last_progress is not None
                      and now - last_progress > self.startup_stall_timeout
                      and self._missing_hosts_up()):
                    self._startup_failure(f"after {now - start:.0f} s (stalled: nothing new "
                                          f"for {self.startup_stall_timeout:g} s)", heard)
            if now >= next_report:  # a long start-up says how far it got
                next_report = now + STARTUP_REPORT_S
                nodes = self._graph_nodes()
                self.emit("handshake", ready=sum(self.ready), agents=self.N,
                          telemetry=sum(heard(h) for h in range(len(self.groups))),
                          processes=len(self.groups), s=round(now - start, 1),
                          missing=[i + 1 for i in range(self.N) if not self.ready[i]][:10],
                          states=[self._startup_state(h, nodes)
                                  for h in self._not_ready()[:3]])
            if now >= next_hello:
                # a hello on a writer whose readers changed, every writer once in a while
                everyone = now >= next_round
                for h, (pub, wire) in enumerate(zip(self.w_pubs, self.w_wires, strict=True)):
                    count = pub.get_subscription_count()
                    if everyone or count != matched[h]:
                        matched[h] = count
                        pub.publish(wire.hello())
                    if count and h not in reader_since and not self.shared:
                        reader_since[h] = now
                if everyone and not self.shared:
                    self._order_rejoins(reader_since, now, heard)
                count = self.control_pub.get_subscription_count()
                hello = everyone or count != matched[-1]
                if hello:
                    matched[-1] = count
                    self._control("hello")
                if self.shared and (everyone or hello):  # a pending rejoin after the hello
                    self._order_participant_rejoins(now, resend=not everyone)
                if everyone:
                    next_round = now + HELLO_ROUND_S
                next_hello = now + self.hello_period
            self.inbox.poll(min(self.hello_period, 0.05))
        return time.monotonic() - start

    def run(self) -> int:
        bag = None
        acc = SummaryAccumulator(n_agents=self.N, protocol=self.design.kind,
                                 steps=self.clock.max_steps, dt=self.clock.tick,
                                 d=self.design.d, delta=self.design.delta)
        last = {"k": -1, "telemetry": None}
        wall0 = [time.perf_counter()]
        status, reason, code = "ok", None, EXIT_OK

        def summary():
            tel = last["telemetry"]
            if tel is None:
                rho = [float("nan")] * self.N
                alpha = None if self.design.kind != "collaborative" else [float("nan")] * self.N
            else:
                rho = tel["rho"]
                alpha = tel.get("alpha")
            out = acc.summary(rho_final=rho, alpha_final=alpha, t_final=self.clock.horizon,
                              wall_s=time.perf_counter() - wall0[0])
            if self.adaptive:
                out.update(self.clock.describe(), t_reached=acc.last_t)
            if self.timing is not None:
                out["realtime"] = self.timing.summary(self.rtf, self.w_sent_late)
            return out

        live = None
        try:
            # every endpoint is open: a run across hosts starts its agents now (ros/launcher)
            self.emit("endpoints")
            self._publish_identity()
            if self.foxglove_port >= 0:
                live = self._start_foxglove()
            if self.out:
                from deltasync_ros.bag import BagWriter

                extra = {"run_id": self.run_id}
                if self.realtime:
                    extra.update(clock="realtime", rtf=repr(self.rtf))
                bag = BagWriter.for_run(self.out, self.scenario, self.design, engine="ros2",
                                        t_final=self.steps * self.dt, extra_metadata=extra)
            if self.watch_stdin:
                threading.Thread(target=self._stdin_reader, daemon=True).start()
            self.bag = bag
            startup = self.handshake()
            # silence counts from the start: a process that said "ready" long ago and has had
            # nothing to say since is not silent (_check_hosts)
            self.heard_at = [time.monotonic()] * len(self.groups)
            for h, group in enumerate(self.groups):
                if self.shared:  # known: the handshake heard it
                    self.tel_gids[h] = self.tel_gid_of.get(h, b"")
                    continue
                gid = self.writers.get(topics.group_telemetry_topic(group))
                self.tel_gids[h] = bytes.fromhex(gid) if gid else b""
            if self.shared:
                self.tel_early.clear()
            if self.realtime:
                from deltasync_ros.ros import realtime

                self.epoch = time.time() + realtime.START_LEAD_S
                self._control("start", steps=self.steps, writers=self.writers,
                              epoch=self.epoch, rtf=self.rtf)
            else:
                self._control("start", steps=self.steps, writers=self.writers)
            wall0[0] = time.perf_counter()
            CLOCK.mark("ready")
            self.emit("started", handshake_s=startup, steps=self.steps,
                      startup={"supervisor": CLOCK.marks, "agents": self.startups})
            if self.realtime:
                realtime.run_supervisor(self, bag, acc, last, wall0[0], live)
            else:
                self._lockstep(bag, acc, last, wall0[0], live)
        except RunFailure as failure:
            status, reason, code = "failed", str(failure), EXIT_FAILED
            if failure.kind == "input":
                code = EXIT_INPUT
            if bag is not None:
                bag.event(self.clock.t(max(last["k"], 0)), failure.kind, reason=reason,
                          **clean_json(failure.fields))
        except KeyboardInterrupt:
            status, reason, code = "interrupted", "interrupted (SIGINT/SIGTERM)", EXIT_INTERRUPTED
        except InputError as exc:  # e.g. a bag that cannot hold this many agents
            status, reason, code = "failed", str(exc), EXIT_INPUT
        except Exception as exc:  # a bug: still finalize the bag, say what happened
            status, reason, code = "failed", f"supervisor: {type(exc).__name__}: {exc}", 1
        result = summary()
        if self.timing is not None:
            self.timing.close()
        self.bag = None
        if live is not None:
            live.close()
        try:
            if bag is not None:
                bag.close(result, status=status, reason=reason)
        finally:
            self.emit("result", status=status, reason=reason, exit=code,
                      summary=clean_json(result))
            if not self.report:
                print(json.dumps({"status": status, "reason": reason, **clean_json(result)}))
            try:  # agents exit on stop; make sure it left before this node goes
                self._control("stop", status=status)
                self.control_pub.wait_for_all_acked(Duration(seconds=1.0))
            except Exception:
                pass
        return code

    def _publish_identity(self) -> None:
        """The scenario (YAML) and the design (JSON) on the latched topics of the run."""
        from deltasync_ros.files import dumps_json

        for pub, text in ((self.scenario_pub, self.scenario.text or ""),
                          (self.design_pub, dumps_json(self.design.to_json(), indent=2))):
            msg = String()
            msg.data = text
            pub.publish(msg)

    def _start_foxglove(self):
        """The live Foxglove view (deltasync_ros.foxglove_bridge); a port in use is bad input."""
        from deltasync_ros.foxglove_bridge import FoxgloveBridge

        try:
            live = FoxgloveBridge.for_run(self.scenario, self.design, steps=self.steps,
                                          port=self.foxglove_port, rate=self.foxglove_rate,
                                          name=f"deltasync {self.run_id or self.scenario.name}")
        except (OSError, RuntimeError, ValueError) as exc:
            raise RunFailure(f"--foxglove {self.foxglove_port}: cannot serve: {exc}",
                             kind="input") from None
        self.emit("foxglove", port=live.port, host=live.host, topics=len(live.topics),
                  rate=live.rate)
        return live

    def check_divergence(self, next_k: int, now: float, diverged_at):
        """Fail the run for the first reported divergence once every sample before it is in
        and DIVERGENCE_GRACE_S has passed (lock-step and real time alike); returns when the
        wait began (None: no divergence yet)."""
        if not self.divergences or next_k < min(d[0] for d in self.divergences):
            return diverged_at
        diverged_at = diverged_at or now
        if now - diverged_at >= DIVERGENCE_GRACE_S:
            from deltasync_ros.run.lockstep import DIVERGENCE_HINT

            step, agent, data = min(self.divergences, key=lambda d: (d[0], d[1]))
            raise RunFailure(f"agent {agent} diverged at t={float(data['t']):.6g}: "
                             f"{data.get('detail', '')}; {DIVERGENCE_HINT}",
                             kind="diverged", agent=agent, step=step)
        return diverged_at

    def _lockstep(self, bag, acc, last, wall0, live=None) -> None:
        window, clock = self.window, self.clock
        sent = {}  # k -> (times, w_nodes, dt), until logged
        clock.plan(STEP_LAG - 1)  # what can be planned before any telemetry
        next_send = 0

        def send_through(k_ahead: int) -> int:
            """Send w of every step up to k_ahead that is planned (adaptive: and the end)."""
            nonlocal next_send
            while next_send <= k_ahead and (next_send < clock.planned or (
                    self.adaptive and next_send == clock.planned and clock.is_last(next_send))):
                record = self._send_w(next_send)
                if record is not None:
                    sent[next_send] = record
                next_send += 1
            return next_send

        send_through(window - 1)
        next_k = 0
        last_progress = time.monotonic()
        last_emit = 0.0
        diverged_at = None
        next_host_check = 0.0
        finished = False
        while not finished:
            self.inbox.poll(0.1)
            self._check_notes(next_k)
            advanced = False
            while not finished:
                slot = self.pending.get(next_k)
                if slot is None or slot[1] < len(self.groups):
                    break
                del self.pending[next_k]
                telemetry, outputs = unpack_telemetry(self.fields, slot[0], self.output_names)
                t = clock.t(next_k)
                acc.update(next_k, telemetry, t=t, tick=clock.tick_of(next_k))
                if self.adaptive:
                    clock.observe(next_k, telemetry, self.wiring.sums(outputs))
                    clock.plan(next_k + STEP_LAG)
                if bag is not None:
                    bag.sample(next_k, t, outputs, telemetry)
                if live is not None:
                    live.sample(next_k, t, outputs, telemetry)
                finished = clock.is_last(next_k)
                if not finished:
                    times, w_nodes, dt = sent.pop(next_k)
                    if bag is not None:
                        if self.adaptive:
                            bag.disturbance(next_k, times, w_nodes, dt=dt)
                        else:
                            bag.disturbance(next_k, times, w_nodes)
                    if live is not None:
                        live.disturbance(next_k, times, w_nodes)
                last["k"], last["telemetry"] = next_k, telemetry
                send_through(next_k + window)
                next_k += 1
                advanced = True
            now = time.monotonic()
            if advanced:
                last_progress = now
                if now - last_emit >= PROGRESS_INTERVAL_S or finished:
                    last_emit = now
                    self.emit("progress", k=clock.tick_of(next_k - 1), steps=clock.final_tick,
                              wall=time.perf_counter() - wall0)
                continue
            if bag is not None:
                bag.poll()  # a stall must not keep the open chunk unflushed
            diverged_at = self.check_divergence(next_k, now, diverged_at)
            if (self.host_agents and now - last_progress > HOST_CHECK_AFTER_S
                    and now >= next_host_check):
                next_host_check = now + HOST_CHECK_EVERY_S
                self._check_hosts(next_k)
            if now - last_progress > self.progress_timeout:
                behind = [g for h, g in enumerate(self.groups) if self.tel_expected[h] <= next_k]
                missing = [i for g in behind for i in g]
                why = "hung or lost"
                for group in behind:
                    if group[0] in self.stalled and self.stalled[group[0]][1]:
                        k, inputs = self.stalled[group[0]]
                        why = (f"agents {_ids(group)} wait at k={k} for "
                               f"{', '.join(inputs[:3])}")
                        break
                raise RunFailure(f"no progress for {self.progress_timeout:g} s at step "
                                 f"k={next_k}: no telemetry from agents {_ids(missing)} "
                                 f"({why})", kind="timeout", agents=missing, step=next_k)


def stale_hellos(heard: dict, writers: dict) -> list:
    """(agent, topic) of every input whose "ready" ({first agent: {topic: [GIDs whose hellos
    it heard]}}) lacks the hello of the topic's current writer (``writers``, from the
    producers' latest "ready"): the producer rejoined and this reader may not be matched to its
    new writer, so a start now could lose its step 0; the start waits. (A foreign writer's
    hello among them is harmless.)"""
    return [(first, topic) for first, by_topic in sorted(heard.items())
            for topic, gids in sorted(by_topic.items())
            if topic in writers and writers[topic] and writers[topic] not in gids]


def silent_hosts(host_agents: dict, groups: list, heard_at: list, tel_expected: list,
                 k: int, now: float) -> list:
    """(host, agents, whole host) for every host with processes that owe the telemetry of
    step k (tel_expected <= k) and have not been heard for hosts.HOST_SILENT_S (the rule of
    SupervisorNode._check_hosts)."""
    from deltasync_ros.ros.hosts import HOST_SILENT_S

    absent = {i for h, group in enumerate(groups)
              if tel_expected[h] <= k and now - heard_at[h] > HOST_SILENT_S for i in group}
    out = []
    for host, agents in host_agents.items():
        gone = [i for i in agents if i in absent]
        if gone:
            out.append((host, gone, len(gone) == len(agents)))
    return out


def rejoin_due(readers: set, writers: set, seen: dict, ordered: set, now: float,
               after: float) -> tuple:
    """The rejoin orders by participant prefix: (the prefixes due now, every prefix to name
    in the order). A prefix with a reader on our w topics (first seen, into ``seen``) and no
    writer known here for ``after`` s is due, once (``ordered``); it is named in every order
    while it stays in the graph (``readers``) without a writer."""
    due = []
    for prefix in readers:
        since = seen.setdefault(prefix, now)
        if prefix not in writers and prefix not in ordered and now - since >= after:
            due.append(prefix)
    pending = sorted(p for p in readers if p not in writers and (p in ordered or p in due))
    return sorted(due), pending


def parse_hosts(text: str, n_agents: int) -> dict:
    """The agents of each host of a run across hosts: "a=1,2;b=3" -> {"a": [1, 2], "b": [3]}."""
    hosts = {}
    if not text.strip():
        return hosts
    try:
        for part in text.split(";"):
            name, _sep, ids = part.partition("=")
            hosts[name.strip()] = sorted(int(i) for i in ids.split(","))
    except ValueError:
        raise ParameterError(f"supervisor: hosts: expected name=ids;..., found "
                             f"{text[:80]!r}") from None
    if sorted(i for a in hosts.values() for i in a) != list(range(1, n_agents + 1)):
        raise ParameterError(f"supervisor: hosts: expected a partition of 1..{n_agents}")
    return hosts


def _ids(ids) -> str:
    ids = list(ids)
    shown = ", ".join(str(i) for i in ids[:10])
    return shown + (f" (+{len(ids) - 10} more)" if len(ids) > 10 else "")


def _build(_argv, nodes):
    faulthandler.register(signal.SIGUSR1)  # a stack dump of a hung supervisor, into its log
    nodes.append(SupervisorNode())
    return nodes[0]


def main(args=None) -> int:
    """Console script ``supervisor_node``."""
    return node_main("supervisor_node", args, _build)


if __name__ == "__main__":
    sys.exit(main())
