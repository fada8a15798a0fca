"""Agent node: the shared kernel stepped in lock-step over DDS, for one agent or several.

An agent knows only its id, the scenario's model (it synthesizes the design itself, or takes the
one ``preload`` made before ``deltasync host`` forked it), its own
adjacency row and its own x_i(0); an ``AgentHost`` steps the agents of one process together
(one node agent_<i>, or group_<runs> for several agents).
Parameters, topics and exit codes: docs/architecture.md ("Running the nodes by hand").
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import signal
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import rclpy
import rclpy.executors
from rcl_interfaces.msg import ParameterType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from deltasync_ros.errors import EXIT_FAILED, EXIT_OK
from deltasync_ros.kernel import (
    in_degree,
    make_kernel,
    neighbour_slots,
    weighted_sum,
)
from deltasync_ros.ros.checks import SampleError, check_step_sample
from deltasync_ros.ros.faults import (
    REJOIN_FAULT_AFTER_S,
    REJOIN_FAULT_PAUSE_S,
    REJOIN_FAULT_WAIT_MAX_S,
    copies_to_publish,
    parse_fault,
    stay_mute,
)
from deltasync_ros.ros.inbox import Inbox, own_writer_gid, publisher_gid
from deltasync_ros.ros.params import (
    ParameterError,
    check_overrides,
    declare,
    node_options,
    parse_groups,
    parse_host_agents,
)
from deltasync_ros.ros.process import CLOCK, node_main
from deltasync_ros.ros.qos import EXCHANGE, LATCHED, LATCHED_READER
from deltasync_ros.scenario import horizon_steps
from deltasync_ros.wire import topics
from deltasync_ros.wire.cdr import JointStateWire, WireError, stamp_ns
from deltasync_ros.wire.telemetry import pack_telemetry, telemetry_fields

STOP_LINGER_S = 5.0  # after a fault: how long to wait for the supervisor's stop
# the start handshake: a hello on a writer as soon as its matched readers change, and on every
# writer every HELLO_ROUND_S (the supervisor's rule)
HELLO_ROUND_S = 1.0
HANDSHAKE_LOG_S = 10.0  # a process not ready after this long logs what it waits for, and again
# Rejoining. Under CPU starvation (150 processes at nice 19 on 2 cores) a participant can miss
# a peer's announcements for longer than the lease (4 s) and drop it; it rediscovers the peer
# at its next announcement, but Fast DDS then does not always resend the peer's endpoints (a
# heartbeat that beats the new proxy's first ACKNACK leaves the writer believing everything
# acknowledged, and it sends neither data nor GAP), so the pair stays half-matched for good
# and the start-up waits forever (README, "Running across machines"). Only a participant with
# a new GUID starts that discovery afresh on both sides. So a process not ready yet rejoins
# (its node and participant destroyed and made again, its endpoints reopened) when an input
# from another agent process has had a writer matched for REJOIN_SILENT_S without a hello
# (every writer says hello to every reader it matches within ~1 s: the writer's side lost
# us), or no writer at all for REJOIN_UNSEEN_S (we may have lost it), or an input from the
# supervisor (w, control) has waited for REJOIN_SUPERVISOR_S in either state, or nothing of
# the supervisor has been discovered (none of its writers matched by our inputs, none of its
# readers by our writers) for REJOIN_DEAF_S while peers' endpoints were (that participant
# pair is half done: the supervisor, up first and with a few endpoints per host, is otherwise
# discovered within seconds, and this state was seen to last for the whole start-up); at most
# REJOIN_MAX times. (The supervisor's bound was 60 s while it had two endpoints per process,
# whose discovery lagged by tens of seconds at N = 150: at 20 s, 81 of 150 processes rejoined
# in a run that needed none.)
REJOIN_SILENT_S = 30.0
REJOIN_UNSEEN_S = 45.0
# These two shorter bounds hold across hosts only (host_agents set), where the supervisor has
# a few endpoints per host; on one host it still has two per process, so its bound stays
# REJOIN_SUPERVISOR_ONE_HOST_S and there is no deaf rule.
REJOIN_SUPERVISOR_S = 30.0
REJOIN_DEAF_S = 15.0
REJOIN_SUPERVISOR_ONE_HOST_S = 60.0
REJOIN_MAX = 3
# Across hosts the supervisor notices a lost host by silence (supervisor_node._check_hosts):
# after the start, a process that has said nothing (telemetry, status) for ALIVE_EVERY_S says
# {"kind": "alive", "k": k, "done": bool} on status, from a thread, so that a process busy with
# one long step or done with its last one (waiting for stop) is never silent.
ALIVE_EVERY_S = 1.0


def describe_waiting(missing: list, discovery: dict) -> str:
    """One line: the inputs without a hello, each with the writers DDS has matched to it, and
    the readers matched by our writers (0 writers: not discovered yet; 1 writer and no hello:
    the writer's side has not matched this reader)."""
    writers = discovery.get("writers", {})
    readers = discovery.get("readers", {})
    inputs = ", ".join(f"{label} ({writers[label]} writer{'s' if writers[label] != 1 else ''}"
                       f" matched)" if label in writers else label for label in missing)
    ours = ", ".join(f"{topic} {count}" for topic, count in readers.items())
    return f"no hello on {inputs}; readers matched by our writers: {ours}"


@dataclass(frozen=True)
class AgentConfig:
    """The validated parameters of one agent."""

    agent_id: int
    neighbours: tuple
    weights: tuple
    scenario: str
    steps: int
    hello_period: float
    idle_timeout: float
    fault: tuple | None  # (kind, step)
    realtime: bool = False  # free-running on the wall clock (ros/realtime.py)
    rtf: float = 1.0  # real-time factor: sim seconds per wall second


AGENT_PARAMETERS = ("agent_id", "neighbours", "weights", "scenario", "steps", "hello_period",
                    "idle_timeout", "fault", "groups", "host_agents", "realtime", "rtf")
_DEFAULTS = {"agent_id": 0, "neighbours": None, "weights": None, "scenario": "", "steps": 0,
             "hello_period": 0.2, "idle_timeout": 60.0, "fault": "",
             "realtime": False, "rtf": 1.0}


def agent_config(values: dict, name: str, expected_id) -> AgentConfig:
    """Validate one agent's parameters (a dict of the keys of ``_DEFAULTS``, missing ones taking
    their default); ``expected_id`` is its id from ``--agents`` (None: from agent_id alone)."""
    values = {**_DEFAULTS, **{k: v for k, v in values.items() if v is not None}}
    agent_id, neighbours, weights = values["agent_id"], values["neighbours"], values["weights"]
    scenario, steps, fault = values["scenario"], values["steps"], values["fault"]
    if expected_id is not None and agent_id in (0, expected_id):
        agent_id = expected_id
    if not isinstance(agent_id, int) or isinstance(agent_id, bool) or agent_id < 1:
        raise ParameterError(f"{name}: agent_id: expected an integer >= 1, found "
                             f"{agent_id!r}")
    if expected_id is not None and agent_id != expected_id:
        raise ParameterError(f"{name}: agent_id {agent_id} contradicts --agents "
                             f"({expected_id})")
    neighbours = [] if neighbours is None else list(neighbours)
    weights = [] if weights is None else list(weights)
    if not all(isinstance(j, int) and not isinstance(j, bool) for j in neighbours):
        raise ParameterError(f"{name}: neighbours: expected integers, found {neighbours!r}")
    if any(j < 1 for j in neighbours) or neighbours != sorted(set(neighbours)):
        raise ParameterError(f"{name}: neighbours: expected distinct agent ids >= 1 in "
                             f"increasing order, found {neighbours}")
    if not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in weights):
        raise ParameterError(f"{name}: weights: expected numbers, found {weights!r}")
    weights = [float(a) for a in weights]
    if len(weights) != len(neighbours):
        raise ParameterError(f"{name}: weights: expected one per neighbour "
                             f"({len(neighbours)}), found {len(weights)}")
    if not all(math.isfinite(a) and a > 0 for a in weights):
        raise ParameterError(f"{name}: weights: expected finite a_ij > 0, found {weights}")
    if not isinstance(scenario, str) or not scenario:
        raise ParameterError(f"{name}: scenario: expected the path of the scenario file")
    if not os.path.isfile(scenario):
        raise ParameterError(f"{name}: scenario: no such file {scenario!r}")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise ParameterError(f"{name}: steps: expected an integer >= 0, found {steps!r}")
    periods = []
    for key in ("hello_period", "idle_timeout"):
        value = values[key]
        if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                and math.isfinite(value) and value > 0):
            raise ParameterError(f"{name}: {key}: expected a number > 0, found {value!r}")
        periods.append(float(value))
    if not isinstance(fault, str):
        raise ParameterError(f"{name}: fault: expected KIND@STEP, found {fault!r}")
    realtime, rtf = values["realtime"], values["rtf"]
    if not isinstance(realtime, bool):
        raise ParameterError(f"{name}: realtime: expected true or false, found {realtime!r}")
    if not (isinstance(rtf, (int, float)) and not isinstance(rtf, bool) and math.isfinite(rtf)
            and rtf > 0):
        raise ParameterError(f"{name}: rtf: expected a number > 0, found {rtf!r}")
    return AgentConfig(agent_id, tuple(neighbours), tuple(weights), scenario, steps, *periods,
                       parse_fault(fault, name), realtime, float(rtf))


class AgentNode(Node):
    """A process hosting one agent: the ROS node agent_<i> with the agent's parameters."""

    def __init__(self, agent_id: int | None = None, *, context=None):
        name = "agent" if agent_id is None else f"agent_{int(agent_id)}"
        super().__init__(name, context=context, **node_options())
        name = self.get_name()
        try:
            P = ParameterType
            values = {
                "agent_id": declare(self, "agent_id", P.PARAMETER_INTEGER, 0),
                "neighbours": declare(self, "neighbours", P.PARAMETER_INTEGER_ARRAY),
                "weights": declare(self, "weights", P.PARAMETER_DOUBLE_ARRAY),
                "scenario": declare(self, "scenario", P.PARAMETER_STRING, ""),
                "steps": declare(self, "steps", P.PARAMETER_INTEGER, 0),
                "hello_period": declare(self, "hello_period", P.PARAMETER_DOUBLE, 0.2),
                "idle_timeout": declare(self, "idle_timeout", P.PARAMETER_DOUBLE, 60.0),
                "fault": declare(self, "fault", P.PARAMETER_STRING, ""),
                "realtime": declare(self, "realtime", P.PARAMETER_BOOL, False),
                "rtf": declare(self, "rtf", P.PARAMETER_DOUBLE, 1.0),
            }
            self.groups_text = declare(self, "groups", P.PARAMETER_STRING, "")
            self.host_text = declare(self, "host_agents", P.PARAMETER_STRING, "")
        except Exception as exc:  # rclpy's type errors: keep them one line
            raise ParameterError(f"{name}: {exc}") from None
        check_overrides(self, AGENT_PARAMETERS)
        self.configs = [agent_config(values, name, agent_id)]


class HostNode(Node):
    """A process hosting several agents: one ROS node, group_<runs> (``topics.group_prefix``).

    One node rather than one per agent: every rclpy node is a DDS endpoint (its
    /parameter_events writer), an entry in every participant's graph and a parse of the whole
    parameters file, which made start-up grow as N^2 (docs/benchmarks.md). The agents keep
    their own sections ``<namespace>/agent_<i>`` of the parameters file, read once here and
    validated as ``AgentNode`` validates them; the node's own parameter is ``groups``, and
    agent parameters given to the whole process (``-p``, the ``/**`` section) are defaults for
    every agent."""

    def __init__(self, ids: list, argv: list, *, context=None):
        super().__init__(topics.group_prefix(ids), context=context, **node_options())
        try:
            self.groups_text = declare(self, "groups", ParameterType.PARAMETER_STRING, "")
            self.host_text = declare(self, "host_agents", ParameterType.PARAMETER_STRING, "")
        except Exception as exc:
            raise ParameterError(f"{self.get_name()}: {exc}") from None
        check_overrides(self, AGENT_PARAMETERS)  # "-p key:=value" and /** reach this node too
        # what the process was given for every node (-p, the /** section) applies to every
        # agent; the agent's own section wins
        common = {name: param.value for name, param in self._parameter_overrides.items()
                  if name in _DEFAULTS}
        sections = _parameter_sections(argv)
        namespace = self.get_namespace().rstrip("/")
        self.configs = []
        for agent in ids:
            name = topics.agent_prefix(agent)
            values = dict(common)
            for key in ("/**", f"{namespace}/{name}"):
                values.update(sections.get(key, {}))
            unknown = sorted(set(values) - set(AGENT_PARAMETERS) - {"use_sim_time"})
            if unknown:
                raise ParameterError(f"{name}: unknown parameter {unknown[0]!r}; expected one "
                                     f"of {', '.join(sorted(AGENT_PARAMETERS))}")
            values.pop("groups", None)
            values.pop("host_agents", None)
            values.pop("use_sim_time", None)
            self.configs.append(agent_config(values, name, agent))


def _parameter_sections(argv: list) -> dict:
    """{fully qualified node name: {parameter: value}} of every ``--params-file`` of the ROS
    arguments in argv, files in order (a later one wins), as rcl reads them: ``ros__parameters``
    under a node name, or nested under its namespace, names always from the root."""
    import yaml

    paths, in_ros = [], False
    for at, arg in enumerate(argv):
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif in_ros and arg == "--params-file" and at + 1 < len(argv):
            paths.append(argv[at + 1])
    sections = {}
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

    def walk(prefix: str, tree) -> None:
        if not isinstance(tree, dict):
            return
        for key, value in tree.items():
            key = str(key)
            if key == "ros__parameters" and isinstance(value, dict):
                sections.setdefault(prefix, {}).update(_flatten(value))
            else:
                walk(f"{prefix}/{key.lstrip('/')}", value)

    for path in paths:
        try:
            with open(path, encoding="utf-8") as handle:
                walk("", yaml.load(handle, Loader=loader))
        except (OSError, yaml.YAMLError) as exc:
            raise ParameterError(f"--params-file {path}: {exc}") from None
    return sections


def _flatten(tree: dict, prefix: str = "") -> dict:
    """ROS parameter names of a nested ros__parameters mapping (a.b for {a: {b: ...}})."""
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, name + "."))
        else:
            flat[name] = value
    return flat


class _Input:
    """One input subscription: its expected next step and the samples waiting for their step."""

    __slots__ = ("listeners", "label", "wire", "expected", "queue", "hello", "hello_gid",
                 "hello_gids", "gid",
                 "early", "intruders", "stamps", "sub")

    def __init__(self, listeners, label: str, wire: JointStateWire):
        self.listeners, self.label, self.wire = list(listeners), label, wire
        self.expected = 0
        self.queue = deque()
        self.hello = False
        self.hello_gid = None  # the writer (GID) whose hello we heard, before the start
        self.hello_gids = set()  # every writer whose hello we heard (a foreign one's too)
        # the legitimate writer's GID, from "start" (ANY_WRITER: not known, not filtered);
        # None before the start: step samples wait in ``early`` until it is known
        self.gid = None
        self.early = []
        self.intruders = {}  # foreign GID -> samples dropped
        # adaptive step: the stamps of queued samples that came before their t_k was known
        # (checked when used), None for the checked ones; empty with a fixed step
        self.stamps = deque()
        self.sub = None  # its rclpy subscription (matched writers: the handshake's diagnostics)


ANY_WRITER = b""


class AgentFault(Exception):
    """A fault this host detected: reported on status, then the process exits 1."""

    def __init__(self, agent: int, kind: str, message: str, **fields):
        super().__init__(message)
        self.agent, self.kind, self.fields = agent, kind, fields


# scenario file -> (its text, the scenario, its design): filled by ``preload`` in a process that
# forks agent processes (``deltasync host``), so that they neither import scipy nor synthesize
_DESIGNED: dict = {}


def _scenario_text(path: str) -> str | None:
    try:
        with open(path, encoding="utf-8") as handle:
            return handle.read()
    except (OSError, UnicodeDecodeError):
        return None


def designed(path: str) -> tuple:
    """(scenario, design) of the scenario file: from ``preload`` while the file is unchanged,
    else loaded and synthesized here (rows are parameters: no graph check)."""
    cached = _DESIGNED.get(path)
    if cached is not None and cached[0] == _scenario_text(path):
        return cached[1], cached[2]
    from deltasync_ros.design import synthesize
    from deltasync_ros.scenario import load_scenario

    scenario = load_scenario(path, check_graph=False)
    return scenario, synthesize(scenario.model, scenario.protocol)


def preload(path: str) -> None:
    """Before forking agent processes of the scenario file: its design, and every module an
    agent process loads (the message type supports included), done once for all of them."""
    text = _scenario_text(path)
    scenario, design = designed(path)
    _DESIGNED[path] = (text, scenario, design)
    make_kernel(design, rho0=scenario.protocol.rho0, hold=scenario.simulation.hold)
    if scenario.network is not None:
        import deltasync_ros.network  # noqa: F401
    for msg in (JointState, String):
        type(msg).__import_type_support__()


class _Stopped(Exception):
    """The supervisor said stop (the run ended or failed elsewhere)."""


class _Rejoin(Exception):
    """The start-up is stuck on a discovery that DDS will not repair: a new participant."""


class AgentHost:
    """Drives the agents of one process: handshake, then the lock-step loop.

    At step k (docs/architecture.md): publish y_i(t_k) (and x_hat_i); once every
    in-neighbour's step-k sample is in, form the sums with ``weighted_sum`` over each agent's own
    row (neighbours in id order) and publish the telemetry of t_k; once w_i of step k is in,
    ``kernel.step`` to t_k+1. The hosted agents advance together (one kernel call per step).

    Per process, not per agent: one y (and x_hat) sample per step on the process's batched
    topic ``topics.group_output_topic`` (the per-agent one for a single agent), one
    subscription per other process that hosts an in-neighbour (in-neighbours hosted here are
    read in memory), one w sample and one telemetry sample per step, one status writer and
    one control reader. Which process hosts which agent is the ``groups`` parameter (empty:
    every other agent in a process of its own).
    """

    def __init__(self, node, configs: list, context, groups_text: str = "",
                 host_text: str = ""):
        configs = sorted(configs, key=lambda config: config.agent_id)
        self.node = node
        self.configs = configs
        self.context = context
        first = configs[0]
        for config in configs[1:]:
            if (config.scenario, config.steps) != (first.scenario, first.steps):
                raise ParameterError(f"agent_{config.agent_id}: scenario and steps must be "
                                     f"those of agent_{first.agent_id} (one process, one run)")
        self.ids = [config.agent_id for config in configs]
        if len(set(self.ids)) != len(self.ids):
            raise ParameterError(f"agents {self.ids}: an agent is hosted twice")
        scenario, design = designed(first.scenario)
        for config in configs:
            ids = (config.agent_id,) + config.neighbours
            if max(ids) > scenario.n_agents:
                raise ParameterError(f"agent_{config.agent_id}: agent id {max(ids)} out of "
                                     f"range 1..{scenario.n_agents} of the scenario")
        self.group_of = self._groups(groups_text, scenario.n_agents)
        # a run across hosts: w comes on the host's topic (every agent of the host: ours are
        # taken out, ``w_take``) and the telemetry goes to the host's topic (topics.host_prefix)
        self.host_agents = parse_host_agents(host_text, scenario.n_agents, node.get_name())
        if self.host_agents and not set(self.ids) <= set(self.host_agents):
            raise ParameterError(f"{node.get_name()}: host_agents: the agents of this process "
                                 f"({self._id_text()}) are not all on its host")
        sim = scenario.simulation
        self.dt, self.substeps, self.bound = sim.dt, sim.substeps, sim.divergence_bound
        self.steps = first.steps or horizon_steps(sim.t_final, sim.dt)
        # simulation.step: adaptive: dt_k comes with w of step k; t_k = ticks[k] * tick
        self.adaptive = sim.step == "adaptive"
        self.tick = sim.dt_min if self.adaptive else sim.dt
        self.ticks = [0]
        self.hello_period = min(c.hello_period for c in configs)
        self.idle_timeout = max(c.idle_timeout for c in configs)
        self.kernel = make_kernel(design, rho0=scenario.protocol.rho0, hold=sim.hold)
        # hold first: every exchanged sample carries its derivative in JointState.velocity
        self.first_hold = sim.hold == "first"
        # only the hosted agents' rows of x(0) are used
        self.state = self.kernel.initial_state(scenario.initial_states()[np.array(self.ids) - 1])
        count = len(configs)
        _, self.weights, self.mask = neighbour_slots(
            [list(zip(c.neighbours, c.weights, strict=True)) for c in configs])
        self.degree = in_degree(self.weights, self.mask)
        self.network = None  # the network section, applied to what the agents take in
        if scenario.network is not None:
            from deltasync_ros.network import NetworkHold, max_in_degree, network_telemetry

            self._network_telemetry = network_telemetry

            slots = max_in_degree(scenario.build_graph())
            # adaptive: delays and period in ticks, step k at ticks[k] (the t_k of the
            # kernel), the hold sized by the horizon in ticks (every step at least one tick)
            most = self.steps * round(sim.dt / self.tick) if self.adaptive else self.steps
            self.network = NetworkHold(
                scenario.network, self.ids,
                [list(zip(c.neighbours, c.weights, strict=True)) for c in configs],
                self.kernel.dims, self.tick, most, slots=slots, timed=self.adaptive)
            # the fresh samples go in slot by slot: source row a * width + s
            self.slot_rows = np.arange(self.weights.size).reshape(self.weights.shape)
        self.fields = telemetry_fields(self.kernel,
                                       0 if self.network is None else self.network.slots)
        self.wires = {name: JointStateWire(topics.group_labels(
            self.ids, topics.component_labels(name, self.kernel.dims[name])),
            velocity=self.first_hold) for name in self.kernel.exchanged}
        self.telemetry_wire = JointStateWire(
            topics.group_labels(self.ids, topics.signal_labels(self.fields)))
        nodes_per_step = 2 * self.substeps + 1
        self.w_shape = (count, nodes_per_step, scenario.model.q)
        step_label = [topics.STEP_LABEL] if self.adaptive else []  # dt_k, last
        w_agents = self.host_agents or self.ids
        self.w_wire = JointStateWire(
            topics.group_labels(w_agents, topics.disturbance_labels(nodes_per_step,
                                                                    scenario.model.q))
            + step_label)
        self.w_take = None  # the positions of our agents' w in the host's sample (and dt_k)
        if self.host_agents:
            size = nodes_per_step * scenario.model.q
            at = {i: a for a, i in enumerate(self.host_agents)}
            take = [at[i] * size + c for i in self.ids for c in range(size)]
            if self.adaptive:
                take.append(len(self.host_agents) * size)
            self.w_take = np.array(take, dtype=np.int64)
        self.k = 0
        self.started = False
        self.stopped = None  # the stop message, once received
        self.interrupted = False
        self.control_hello = False
        self._next_stall_report = 0.0
        self.faults = {c.agent_id: c.fault for c in configs if c.fault}
        self.new_node = None  # makes this process's node again (a new participant): rejoin
        self.rejoins = 0
        self.rejoin_orders = set()  # the rejoin orders carried out: (participant, order)
        self._status_lock = threading.Lock()
        self.said_at = time.monotonic()  # the last telemetry or status sent
        self.done = False  # the last step is delivered (waiting for stop)
        self.realtime, self.rtf = first.realtime, first.rtf
        self.epoch = None  # real time: the wall time of t = 0, from "start"
        CLOCK.mark("designed")
        self._open_endpoints()
        CLOCK.mark("endpoints")

    def _groups(self, text: str, n_agents: int) -> dict:
        """agent id -> the (sorted tuple of) agents of the process that hosts it."""
        name = self.node.get_name()
        own = tuple(self.ids)
        if not text:
            group_of = {i: (i,) for i in range(1, n_agents + 1)}
        else:
            groups = [tuple(g) for g in parse_groups(text, n_agents, name)]
            if own not in groups:
                raise ParameterError(f"{name}: groups: the agents of this process "
                                     f"({self._id_text()}) are not one of its groups")
            group_of = {i: g for g in groups for i in g}
        group_of.update({i: own for i in own})
        return group_of

    # -- endpoints ---------------------------------------------------------------------------
    def _open_endpoints(self) -> None:
        def unused(_msg):  # never called: the Inbox takes the samples
            pass

        node = self.node
        topic_of = {"y": topics.group_output_topic, "xhat": topics.group_xhat_topic}
        own = tuple(self.ids)
        exchange = EXCHANGE
        if self.realtime:  # the newest samples, best effort: no flow control
            from deltasync_ros.ros import realtime

            exchange = realtime.exchange_qos()
        self.inbox = Inbox(self.context)
        self.out_pubs = {name: node.create_publisher(JointState, topic_of[name](own), exchange)
                         for name in self.kernel.exchanged}
        telemetry_topic = (topics.host_telemetry_topic(self.host_agents) if self.host_agents
                           else topics.group_telemetry_topic(own))
        self.telemetry_pub = node.create_publisher(JointState, telemetry_topic, EXCHANGE)
        # our writers' GIDs, announced in "ready": the supervisor hands every reader the GID of
        # its legitimate writer in "start", and samples of any other writer are dropped
        self.writers = {topic_of[name](own): own_writer_gid(node, pub)
                        for name, pub in self.out_pubs.items()}
        self.writers[telemetry_topic] = own_writer_gid(node, self.telemetry_pub)
        if self.host_agents and self.writers[telemetry_topic] is None:
            # the supervisor tells the processes of a host apart by this GID alone
            raise RuntimeError(f"agents {self._id_text()}: the GID of our writer on "
                               f"{telemetry_topic} is not in our own graph")
        self.timing_pub = None
        if self.realtime:  # the age of every sample used, lateness and overruns
            self.timing_pub = node.create_publisher(JointState, realtime.timing_topic(own),
                                                    EXCHANGE)
            self.timing_wire = JointStateWire(topics.group_labels(
                self.ids, realtime.timing_labels(self.weights.shape[1])))
            self.writers[realtime.timing_topic(own)] = own_writer_gid(node, self.timing_pub)
        self.writers = {label: gid for label, gid in self.writers.items() if gid is not None}
        self.status_pub = node.create_publisher(String, topics.STATUS_TOPIC, LATCHED)
        # our participant's GUID prefix (the first 12 bytes of every GID of ours, hex): the
        # supervisor names a participant it has half discovered by it (a rejoin order)
        gid = own_writer_gid(node, self.status_pub)
        self.participant = None if gid is None else gid[:24]
        # the rows of the neighbour table of a step: this process's own outputs first, then
        # one block per remote process that hosts an in-neighbour, in order of first use
        local_row = {i: a for a, i in enumerate(self.ids)}
        remote = {}  # group -> index into self.remote_groups
        self.remote_groups = []
        for config in self.configs:
            for j in config.neighbours:
                group = self.group_of[j]
                if group != own and group not in remote:
                    remote[group] = len(self.remote_groups)
                    self.remote_groups.append(group)
        base, row_of = len(self.ids), dict(local_row)
        for group in self.remote_groups:
            row_of.update({j: base + r for r, j in enumerate(group)})
            base += len(group)
        count, width = self.weights.shape
        self.gather = np.zeros((count, width), dtype=np.int64)
        for a, config in enumerate(self.configs):
            for s, j in enumerate(config.neighbours):
                self.gather[a, s] = row_of[j]
        self.padded = not bool(self.mask.all())
        # one subscription per remote process and exchanged signal
        self.inputs = {}
        for name in self.kernel.exchanged:
            dim = self.kernel.dims[name]
            for group in self.remote_groups:
                wire = JointStateWire(topics.group_labels(group,
                                                          topics.component_labels(name, dim)),
                                      velocity=self.first_hold)
                entry = _Input([c.agent_id for c in self.configs
                                if any(self.group_of[j] == group for j in c.neighbours)],
                               topic_of[name](group), wire)
                entry.sub = node.create_subscription(JointState, entry.label, unused,
                                                     exchange, raw=True)
                self.inbox.add(entry.sub, self._sample_handler(entry), raw=True, with_info=True)
                self.inputs[(name, group)] = entry
        w_topic = (topics.host_disturbance_topic(self.host_agents) if self.host_agents
                   else topics.group_disturbance_topic(self.ids))
        self.w_input = _Input(self.ids, w_topic, self.w_wire)
        self.w_input.sub = node.create_subscription(JointState, self.w_input.label, unused,
                                                    EXCHANGE, raw=True)
        self.inbox.add(self.w_input.sub, self._sample_handler(self.w_input), raw=True,
                       with_info=True)
        self.control_sub = node.create_subscription(String, topics.CONTROL_TOPIC, unused,
                                                    LATCHED_READER)
        self.inbox.add(self.control_sub, self._on_control, raw=False)

    def step_time(self, k: int) -> float:
        """t_k: k dt, or (adaptive) from the ticks of the dt_k received so far."""
        return k * self.dt if not self.adaptive else self.ticks[k] * self.tick

    def _sample_handler(self, entry: _Input):
        if self.realtime and entry is not getattr(self, "w_input", None):
            from deltasync_ros.ros.realtime import sample_handler

            return sample_handler(self, entry)
        wire = entry.wire
        is_w = entry is getattr(self, "w_input", None)

        def handle(buf, info):
            if not self._admitted(entry, buf, publisher_gid(info)):
                return
            k = entry.expected
            if self.adaptive and k >= len(self.ticks):  # t_k not known yet: checked when used
                stamps = []
                values = self._check_sample(entry, buf, stamps)
                if values is None:
                    return
                entry.stamps.append(stamps[0])
            else:
                values = wire.take_step(buf, k, stamp_ns(self.step_time(k)))
                if values is None:  # a hello, or a fault: the slow path says which
                    values = self._check_sample(entry, buf)
                    if values is None:
                        return
                if self.adaptive:
                    entry.stamps.append(None)
            entry.expected = k + 1
            entry.hello = True
            if is_w and self.w_take is not None:  # the host's sample: our agents' rows
                values = values[self.w_take]
            entry.queue.append(values)
            if is_w and self.adaptive:
                self._next_tick(k, float(values[-1]))

        return handle

    def _admitted(self, entry: _Input, buf, gid) -> bool:
        """The gate in front of every neighbour input (lock-step and real time alike): before
        the start only hellos count and step samples wait for the writers' GIDs; afterwards a
        foreign writer's sample is dropped and logged. True: the sample is to be used."""
        if entry.gid is None:
            if self._is_hello(entry, buf):
                entry.hello, entry.hello_gid = True, gid
                if gid is not None:
                    entry.hello_gids.add(gid)
            else:
                entry.early.append((buf, gid))
            return False
        if entry.gid and gid != entry.gid:
            self._intrusion(entry, gid)
            return False
        return True

    @staticmethod
    def _is_hello(entry: _Input, buf) -> bool:
        try:
            return entry.wire.decode(buf)[2] is None
        except (WireError, ValueError, struct.error):
            return False

    def _intrusion(self, entry: _Input, gid) -> None:
        """A sample from a writer that is not this topic's legitimate one: dropped, logged."""
        key = gid.hex() if gid else "unknown"
        count = entry.intruders.get(key, 0) + 1
        entry.intruders[key] = count
        if count == 1:  # the first sample of each foreign writer (later ones are only counted)
            me = entry.listeners[0]
            print(f"agent_node: warning: agent {me}: dropped a sample on {entry.label} from a "
                  f"foreign publisher (gid {key}, expected {entry.gid.hex()})",
                  file=sys.stderr, flush=True)
            self._status("intrusion", agents=[me], topic=entry.label, gid=key,
                         expected=entry.gid.hex(), k=entry.expected)

    def _set_writers(self, writers: dict) -> None:
        """The legitimate writers' GIDs (from "start"); replay the samples that came early."""
        for entry in list(self.inputs.values()) + [self.w_input]:
            try:
                entry.gid = bytes.fromhex(writers[entry.label])
            except (KeyError, TypeError, ValueError):
                entry.gid = ANY_WRITER
            handler = self._sample_handler(entry)
            early, entry.early = entry.early, []
            for buf, gid in early:
                handler(buf, {"publisher_gid": None if gid is None else {"data": gid}})

    def _next_tick(self, k: int, dt: float) -> None:
        """w of step k came with dt_k: t_{k+1} (dt_k = 0: sample k is the last, no step k)."""
        if dt == 0.0 and len(self.ticks) == k + 1:
            return
        span = dt / self.tick
        if not (math.isfinite(span) and span >= 1 and span == round(span)
                and len(self.ticks) == k + 1):
            raise AgentFault(self.ids[0], "bad_sample", f"agents {self._id_text()}: w of step "
                             f"k={k} has dt_k = {dt!r}, not a step of the grid {self.tick:g} s")
        self.ticks.append(self.ticks[k] + int(span))

    def _check_sample(self, entry: _Input, buf, stamps=None):
        """The values of a sample that is not the expected one byte for byte, None for a hello;
        raises AgentFault for a gap, duplicate, wrong stamp or wrong layout (``stamps``: the
        stamp is returned there, not checked)."""
        me = entry.listeners[0]  # the (first hosted) agent that reads this topic
        try:
            values = check_step_sample(entry.wire, buf, entry.label, entry.expected, self.dt,
                                       f"agent {me}", t_k=None if not self.adaptive else
                                       self.step_time(entry.expected) if stamps is None
                                       else None, stamp_out=stamps)
        except SampleError as exc:
            raise AgentFault(me, exc.kind, str(exc), **exc.fields) from None
        if values is None:
            entry.hello = True
        return values

    def _on_control(self, msg) -> None:
        try:
            data = json.loads(msg.data)
            kind = data["kind"]
        except (ValueError, KeyError, TypeError):
            return
        if kind == "hello":
            self.control_hello = True
        elif kind == "start":
            self.control_hello = True
            if int(data.get("steps", self.steps)) != self.steps:
                raise AgentFault(self.ids[0], "config", f"agents {self._id_text()}: the "
                                 f"supervisor runs {data['steps']} steps, these {self.steps}")
            if not self.started:
                if self.realtime:
                    epoch = data.get("epoch")
                    if isinstance(epoch, bool) or not isinstance(epoch, (int, float)):
                        raise AgentFault(self.ids[0], "config", f"agents {self._id_text()}: "
                                         f"real time, but the supervisor's start has no epoch")
                    self.epoch = float(epoch)
                self._set_writers(data.get("writers") or {})
            self.started = True
        elif kind == "stop":
            self.stopped = data
        elif kind == "rejoin" and not self.started:  # the supervisor lacks our writers
            order = data.get("order")
            agents = data.get("agents") or []
            named = (self.ids[0] in agents
                     or (self.participant and self.participant in (data.get("participants")
                                                                   or [])))
            if agents:  # one host: by agents; across hosts the order is re-sent every
                key = ("agents", order)  # round and names this participant until it rejoins
            else:
                key = (self.participant, order)
            self.control_hello = True  # a control sample: the supervisor's control is heard
            if named and key not in self.rejoin_orders:
                self.rejoin_orders.add(key)  # the latched sample comes again after it
                raise _Rejoin("the supervisor has matched our readers but none of our "
                              "writers: told to rejoin")

    def _status(self, kind: str, agents=None, **fields) -> None:
        msg = String()
        msg.data = json.dumps({"kind": kind, "agents": list(agents or self.ids), **fields})
        with self._status_lock:  # the alive thread publishes too
            self.status_pub.publish(msg)
            self.said_at = time.monotonic()

    def _alive_loop(self, stop: threading.Event) -> None:
        """Across hosts, after the start: "alive" on status whenever nothing was said for
        ALIVE_EVERY_S (see ALIVE_EVERY_S)."""
        while not stop.wait(ALIVE_EVERY_S / 4):
            if time.monotonic() - self.said_at >= ALIVE_EVERY_S:
                try:
                    self._status("alive", k=self.k, done=self.done)
                except Exception:  # the node is being torn down
                    return

    # -- handshake ---------------------------------------------------------------------------
    def _fault(self, kind: str) -> bool:
        return any(fault[0] == kind for fault in self.faults.values())

    def _heard_gids(self) -> dict:
        """Topic -> hex GIDs of the writers whose hellos each input from another process has
        heard, in "ready": the supervisor holds the start while the producing process's current
        writer is not among them (a peer's rejoin that this process has not seen yet)."""
        return {entry.label: sorted(gid.hex() for gid in entry.hello_gids)
                for entry in self.inputs.values() if entry.hello and entry.hello_gids}

    def _drop_stale_hellos(self) -> None:
        """Before the start: forget the hello of a peer's writer that has left our graph (the
        peer rejoined with a new participant, or is gone), so that "ready" waits for a hello
        of its new writer; a hello proves delivery from that writer only."""
        for entry in self.inputs.values():
            if not entry.hello or entry.hello_gid is None or entry.sub is None:
                continue
            try:
                known = {bytes(info.endpoint_gid) for info in
                         self.node.get_publishers_info_by_topic(entry.sub.topic_name)}
            except Exception:  # the graph is a hint here
                continue
            if entry.hello_gid not in known:
                entry.hello, entry.hello_gid = False, None
                entry.hello_gids &= known
                print(f"agent_node: agents {self._id_text()}: the writer whose hello we heard "
                      f"on {entry.label} has left (a new participant?): waiting for a hello "
                      f"from its new one", file=sys.stderr, flush=True)

    def _missing(self) -> list:
        """The inputs that have not said hello yet."""
        missing = [e.label for e in list(self.inputs.values()) + [self.w_input] if not e.hello]
        if not self.control_hello:
            missing.append(topics.CONTROL_TOPIC)
        return missing

    def _discovery(self) -> dict:
        """What DDS discovery has matched so far, for the handshake's diagnostics: the writers
        matched by each input that has not said hello (``topic=n``), and the readers matched by
        each of our writers."""
        inputs = [(e.label, e.sub) for e in list(self.inputs.values()) + [self.w_input]
                  if not e.hello and e.sub is not None]
        if not self.control_hello:
            inputs.append((topics.CONTROL_TOPIC, self.control_sub))
        pubs = [*self.out_pubs.values(), self.telemetry_pub, self.status_pub]
        prefix = self.node.get_namespace().rstrip("/") + "/"
        return {"writers": {label: sub.get_publisher_count() for label, sub in inputs},
                "readers": {pub.topic_name.removeprefix(prefix): pub.get_subscription_count()
                            for pub in pubs}}

    def _say_hello(self, everyone: bool = True) -> None:
        """A hello on every writer (``everyone``), else on those whose matched readers
        changed since their last hello."""
        pubs = [(pub, self.wires[name]) for name, pub in self.out_pubs.items()]
        pubs.append((self.telemetry_pub, self.telemetry_wire))
        if self.timing_pub is not None:
            pubs.append((self.timing_pub, self.timing_wire))
        for pub, wire in pubs:
            count = pub.get_subscription_count()
            if everyone or count != self._matched.get(id(pub)):
                self._matched[id(pub)] = count
                pub.publish(wire.hello())

    def handshake(self) -> None:
        """Hello on every writer until "start"; "ready" once every input said hello."""
        next_hello = next_waiting = next_round = 0.0
        self._matched = {}
        began = last_heard = time.monotonic()
        next_log = began + HANDSHAKE_LOG_S
        ready = False
        heard_sent = {}  # the hellos our last "ready" named
        if self._fault("mute"):  # testing only
            stay_mute(lambda: self.interrupted)
            raise KeyboardInterrupt
        heard_all = None  # testing only (rejoin@0): when every input had said hello
        next_check = began + 1.0
        stuck = {}  # input label -> (matched writers > 0, since when), while without a hello
        while not self.started:
            self._check_signals()
            if self.stopped is not None:
                return
            now = time.monotonic()
            if now >= next_hello:  # on a change of matched readers, and every HELLO_ROUND_S
                self._say_hello(everyone=now >= next_round)
                if now >= next_round:
                    next_round = now + HELLO_ROUND_S
                next_hello = now + self.hello_period
            if self.inbox.poll(min(self.hello_period, max(0.0, next_hello - now))):
                last_heard = time.monotonic()
            now = time.monotonic()
            if now >= next_check:  # a peer's writer whose hello we heard may have left
                next_check = now + 1.0
                self._drop_stale_hellos()
                if ready and self._missing():  # "ready" withdrawn: the supervisor waits again
                    ready = False
                    next_waiting = 0.0
                elif ready and self._heard_gids() != heard_sent:  # a new writer's hello
                    heard_sent = self._heard_gids()
                    self._status("ready", writers=self.writers, startup=CLOCK.marks,
                                 heard=heard_sent)
            if not ready:
                missing = self._missing()
                if not missing and self._fault("rejoin") and self.rejoins == 0 \
                        and self.new_node is not None:  # testing only: rejoin once now
                    heard_all = heard_all or now
                    pubs = [*self.out_pubs.values(), self.telemetry_pub]
                    if now - heard_all >= REJOIN_FAULT_AFTER_S and (
                            all(pub.get_subscription_count() for pub in pubs)
                            or now - heard_all >= REJOIN_FAULT_WAIT_MAX_S):
                        raise _Rejoin("injected fault (rejoin@0) after every hello was heard")
                    missing = ["(rejoin@0)"]
                if not missing:
                    CLOCK.mark("ready")
                    heard_sent = self._heard_gids()
                    self._status("ready", writers=self.writers, startup=CLOCK.marks,
                                 heard=heard_sent)
                    ready = True
                elif now >= next_waiting:  # what it waits for (the supervisor's startup error)
                    discovery = self._discovery()
                    self._status("waiting", missing=missing, matched=discovery)
                    next_waiting = now + 1.0
                    self._check_stuck(stuck, missing, discovery, now)
                    if now >= next_log:  # and in its own log, which outlives a lost status
                        next_log = now + HANDSHAKE_LOG_S
                        print(f"agent_node: agents {self._id_text()}: start-up "
                              f"{now - began:.0f} s: {describe_waiting(missing, discovery)}",
                              file=sys.stderr, flush=True)
            if now - last_heard > self.idle_timeout:
                raise AgentFault(self.ids[0], "timeout", f"agents {self._id_text()}: nothing "
                                 f"heard for {self.idle_timeout:g} s before the start")

    def _check_stuck(self, stuck: dict, missing: list, discovery: dict, now: float) -> None:
        """Raise _Rejoin when an input has waited too long in one discovery state: a writer
        matched without a hello (REJOIN_SILENT_S), or no writer at all (REJOIN_UNSEEN_S); the
        supervisor's inputs (w, control) REJOIN_SUPERVISOR_S in either, or nothing of the
        supervisor while some of our peers is discovered REJOIN_DEAF_S."""
        writers = discovery.get("writers", {})
        for label in list(stuck):
            if label is not None and label not in missing:  # None: the deaf rule's, below
                del stuck[label]
        for label in missing:
            matched = writers.get(label, 0) > 0
            if stuck.get(label, (None,))[0] != matched:
                stuck[label] = (matched, now)
        supervisor = {self.w_input.label, topics.CONTROL_TOPIC}
        readers = discovery.get("readers", {})
        prefix = self.node.get_namespace().rstrip("/") + "/"
        to_supervisor = {self.telemetry_pub.topic_name.removeprefix(prefix),
                         topics.STATUS_TOPIC}
        deaf = (supervisor <= set(missing) and not any(writers.get(t, 0) for t in supervisor)
                and not any(readers.get(t, 0) for t in to_supervisor)
                and (any(n for t, n in writers.items() if t not in supervisor)
                     or any(n for t, n in readers.items() if t not in to_supervisor)))
        if not deaf:
            stuck.pop(None, None)
        elif None not in stuck:
            stuck[None] = (False, now)  # None: the supervisor as a whole
        if self.rejoins >= REJOIN_MAX or self.new_node is None:
            return
        if not self.host_agents:  # one host: no deaf rule (REJOIN_SUPERVISOR_S, above)
            stuck.pop(None, None)
        if None in stuck and now - stuck[None][1] > REJOIN_DEAF_S:
            raise _Rejoin(f"nothing of the supervisor discovered for {now - stuck[None][1]:.0f} "
                          f"s while our peers' endpoints are")
        for label, (matched, since) in stuck.items():
            if label is None:
                continue
            bound = REJOIN_SUPERVISOR_S if self.host_agents else REJOIN_SUPERVISOR_ONE_HOST_S
            limit = (bound if label in supervisor else
                     REJOIN_SILENT_S if matched else REJOIN_UNSEEN_S)
            if now - since > limit:
                raise _Rejoin(f"no hello on {label} for {now - since:.0f} s with "
                              f"{writers.get(label, 0)} writer(s) matched")

    def _rejoin(self, why: str) -> None:
        """A new node, hence a new DDS participant (rmw_fastrtps destroys the old one with its
        last node; the profile's participant id, so its ports, stay), every endpoint reopened."""
        self.rejoins += 1
        print(f"agent_node: agents {self._id_text()}: {why}: rejoining with a new DDS "
              f"participant ({self.rejoins}/{REJOIN_MAX})", file=sys.stderr, flush=True)
        self.inbox.close()
        self.node.destroy_node()
        if self._fault("rejoin"):  # testing only: the peers see the old participant leave
            time.sleep(REJOIN_FAULT_PAUSE_S)
        self.node = self.new_node()
        self.control_hello = False
        self._open_endpoints()

    # -- lock-step loop ----------------------------------------------------------------------
    def _publish_outputs(self, k: int, outputs: dict) -> None:
        """One sample per signal with every hosted agent's value (a test fault of a hosted
        agent at step k acts on it: dropped, duplicated, or the process crashes or hangs)."""
        stamp = stamp_ns(self.step_time(k))
        repeat = 1
        for fault in self.faults.values():
            if fault[1] == k:
                repeat = copies_to_publish(fault, k)
        rates = self.kernel.output_rates(self.state) if self.first_hold else None
        for name, pub in self.out_pubs.items():
            data = self.wires[name].encode(k, stamp, outputs[name],
                                           None if rates is None else rates[name])
            for _ in range(repeat):
                pub.publish(data)

    def _inputs_ready(self) -> bool:
        for entry in self.inputs.values():
            if not entry.queue:
                return False
        return True

    def _sums(self, k: int, outputs: dict) -> tuple[dict, dict, dict | None]:
        """sum_j a_ij v_j for each exchanged signal, from the neighbours' step-k samples
        gathered into the padded slots (own outputs for in-neighbours hosted here), in slot
        order; those samples by slot (count * width, dim) for the network section's hold; and
        (hold first) the same sums of their derivatives (the velocities after the positions)."""
        if self.adaptive:  # the stamps that could not be checked on arrival
            want = stamp_ns(self.step_time(k))
            for entry in self.inputs.values():
                stamp = entry.stamps.popleft()
                if stamp is not None and stamp != want:
                    raise AgentFault(entry.listeners[0], "bad_sample",
                                     f"agent {entry.listeners[0]}: sample k={k} on "
                                     f"{entry.label} stamped {stamp} ns, expected t_k = {want} "
                                     f"ns")
        count, width = self.weights.shape
        sums, by_slot, rate_sums = {}, {}, ({} if self.first_hold else None)
        for name in self.kernel.exchanged:
            dim = self.kernel.dims[name]
            blocks = [np.asarray(outputs[name]).reshape(len(self.ids), dim)]
            blocks += [self.inputs[(name, g)].queue[0][: len(g) * dim].reshape(len(g), dim)
                       for g in self.remote_groups]
            table = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
            samples = table[self.gather]
            if self.padded:
                samples[~self.mask] = 0.0
            sums[name] = weighted_sum(self.weights, samples, self.mask)
            by_slot[name] = samples.reshape(count * width, -1)
            if self.first_hold:
                own = self.kernel.output_rates(self.state)[name].reshape(len(self.ids), dim)
                blocks = [own] + [self.inputs[(name, g)].queue[0][len(g) * dim :]
                                  .reshape(len(g), dim) for g in self.remote_groups]
                rates = (np.concatenate(blocks) if len(blocks) > 1 else blocks[0])[self.gather]
                if self.padded:
                    rates[~self.mask] = 0.0
                rate_sums[name] = weighted_sum(self.weights, rates, self.mask)
        for entry in self.inputs.values():
            entry.queue.popleft()
        return sums, by_slot, rate_sums

    def run_steps(self) -> None:
        kernel, dt, substeps = self.kernel, self.dt, self.substeps
        w_input = self.w_input
        k = 0
        outputs = kernel.outputs(self.state)
        self._publish_outputs(0, outputs)
        last_heard = time.monotonic()
        while True:
            # the telemetry of t_k, once every in-neighbour's step-k sample is in
            while not self._inputs_ready():
                last_heard = self._wait(last_heard)
            sums, by_slot, rate_sums = self._sums(k, outputs)
            degree = self.degree
            if self.network is None:
                telemetry = kernel.telemetry(self.state, degree, sums)
            else:  # the protocol gets what the network delivers, on every edge (also those
                # inside this process, whose samples are read in memory)
                used = self.network.step(k, by_slot, self.slot_rows,
                                         tick=self.ticks[k] if self.adaptive else None)
                telemetry = self._network_telemetry(
                    kernel, self.state, degree, sums,
                    kernel.telemetry(self.state, used.degree, used.sums), used)
                sums, degree = used.sums, used.degree
            rows = pack_telemetry(self.fields, telemetry, outputs)
            self.telemetry_pub.publish(
                self.telemetry_wire.encode(k, stamp_ns(self.step_time(k)), rows))
            self.said_at = time.monotonic()
            if not self.adaptive and k == self.steps:
                return
            # to t_k+1 once w of step k is in
            while not w_input.queue:
                last_heard = self._wait(last_heard)
            values = w_input.queue.popleft()
            if self.adaptive:
                w_input.stamps.popleft()  # w is always checked on arrival (t_k is known)
                dt = float(values[-1])
                if dt == 0.0:  # "no step k": sample k was the last
                    return
                values = values[:-1]
            w_nodes = values.reshape(self.w_shape)
            stepped = kernel.step(self.state, degree, sums, w_nodes, dt, substeps, rate_sums)
            bad = kernel.divergence(stepped, self.bound)
            if bad is not None:
                index, detail = bad
                agent = self.ids[index]
                t_next = self.step_time(k + 1)
                raise AgentFault(agent, "diverged", f"agent {agent} diverged at "
                                 f"t={t_next:.6g}: {detail}", step=k + 1,
                                 t=t_next, detail=detail)
            self.state = stepped
            k += 1
            self.k = k
            outputs = kernel.outputs(self.state)
            self._publish_outputs(k, outputs)

    def _wait(self, last_heard: float) -> float:
        """Deliver samples (blocking up to 0.25 s); raise on stop, signals or silence."""
        delivered = self.inbox.poll(0.25)
        self._check_signals()
        if self.stopped is not None:
            raise _Stopped()
        if delivered:
            return time.monotonic()
        now = time.monotonic()
        if now - last_heard > 1.0 and now >= self._next_stall_report:
            # stalled: say on what (the supervisor's progress timeout quotes it)
            missing = [e.label for e in self.inputs.values() if not e.queue]
            if not self.w_input.queue:
                missing.append(self.w_input.label)
            self._status("waiting", k=self.k, missing=missing)
            self._next_stall_report = now + 1.0
        if now - last_heard > self.idle_timeout:
            raise AgentFault(self.ids[0], "timeout", f"agents {self._id_text()}: nothing heard "
                             f"for {self.idle_timeout:g} s at step k={self.k}")
        return last_heard

    def _check_signals(self) -> None:
        if self.interrupted:
            raise KeyboardInterrupt

    def _id_text(self) -> str:
        return ",".join(str(i) for i in self.ids)

    def wait_for_stop(self, limit: float | None = None) -> None:
        """Keep the endpoints alive until the supervisor's stop (so that it gets every sample)."""
        deadline = None if limit is None else time.monotonic() + limit
        last_heard = time.monotonic()
        while self.stopped is None:
            self._check_signals()
            try:
                if self.inbox.poll(0.25):
                    last_heard = time.monotonic()
            except AgentFault:
                pass  # the run is over for this host; the first fault was reported
            now = time.monotonic()
            if deadline is not None and now > deadline:
                return
            if now - last_heard > self.idle_timeout:
                return

    def run(self) -> int:
        """Handshake, steps, then wait for stop; the process exit code."""
        alive_stop, alive = threading.Event(), None
        try:
            while True:
                try:
                    self.handshake()
                    break
                except _Rejoin as why:
                    self._rejoin(str(why))
            if self.host_agents:
                alive = threading.Thread(target=self._alive_loop, args=(alive_stop,),
                                         daemon=True)
                alive.start()
            if self.stopped is None:
                if self.realtime:
                    from deltasync_ros.ros.realtime import AgentLoop

                    AgentLoop(self, self.epoch).run()
                else:
                    self.run_steps()
                self.done = True
                self.wait_for_stop()
            return EXIT_OK
        except _Stopped:
            return EXIT_OK
        except AgentFault as fault:
            print(f"agent_node: {fault}", file=sys.stderr, flush=True)
            # status keeps one sample: no "alive" may replace the error before it is read
            _stop_thread(alive_stop, alive)
            self._status("error", agents=[fault.agent], agent=fault.agent, fault=fault.kind,
                         message=str(fault), **fault.fields)
            self.wait_for_stop(STOP_LINGER_S)
            return EXIT_FAILED
        finally:
            _stop_thread(alive_stop, alive)  # before the node is destroyed


def _stop_thread(stop: threading.Event, thread) -> None:
    """Stop the "alive" thread and wait for it (it wakes every ALIVE_EVERY_S / 4)."""
    stop.set()
    if thread is not None:
        thread.join(timeout=ALIVE_EVERY_S)


def _parse_agents(text: str) -> list:
    try:
        ids = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise ParameterError(f"--agents: expected ids like 3,4,5, found {text!r}") from None
    if not ids or min(ids) < 1:
        raise ParameterError(f"--agents: expected ids >= 1, found {text!r}")
    return ids


def _build(argv, nodes):
    faulthandler.register(signal.SIGUSR1)  # a stack dump of a hung agent, into its log
    parser = argparse.ArgumentParser(prog="agent_node", description=__doc__.splitlines()[0])
    parser.add_argument("--agents", default=None,
                        help="comma-separated ids of the agents this process hosts")
    options = parser.parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    ids = [None] if options.agents is None else _parse_agents(options.agents)
    if len(set(ids)) != len(ids):
        raise ParameterError(f"--agents: an agent is listed twice in {options.agents!r}")
    context = rclpy.get_default_context()
    if len(ids) == 1:
        node = AgentNode(ids[0], context=context)
    else:
        node = HostNode(ids, argv, context=context)
    nodes.append(node)
    unstartable = [c.agent_id for c in node.configs if c.fault and c.fault[0] == "nostart"]
    if unstartable:  # testing only: a process that dies before it is ready
        print(f"agent_node: error: agent {unstartable[0]} cannot start (injected fault)",
              file=sys.stderr)
        return EXIT_FAILED
    host = AgentHost(node, node.configs, context, node.groups_text, node.host_text)

    def new_node():
        again = AgentNode(ids[0], context=context) if len(ids) == 1 else \
            HostNode(ids, argv, context=context)
        nodes.append(again)
        return again

    host.new_node = new_node
    return host


def main(args=None) -> int:
    """Console script ``agent_node``: host one agent (parameters) or several (--agents)."""
    return node_main("agent_node", args, _build)


if __name__ == "__main__":
    sys.exit(main())
