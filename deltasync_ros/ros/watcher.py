"""Live telemetry of a running deltasync run, read from its DDS topics from any process.

The watcher joins the run's ROS domain as a plain reader, finds the run's telemetry topics in
the ROS graph (``/deltasync/<run_id>/agent_<i>/telemetry`` or ``.../group_<ids>/telemetry``)
and keeps the newest sample of each agent. Its readers are best effort with a history of one:
a reliable keep-all reader would take part in the writers' flow control and could slow the run
down; a best-effort reader is never waited for, and a watcher that is slow just sees newer
samples. It publishes nothing, so the run's readers (which drop foreign writers' samples) never
see it.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field

from deltasync_ros.wire import topics

# best effort, newest sample only: never part of the run's flow control
QOS_MONITOR = {"reliability": "best_effort", "history": "keep_last", "durability": "volatile",
               "depth": 1}

TELEMETRY_TOPIC = re.compile(
    r"^/deltasync/(?P<run>[A-Za-z][A-Za-z0-9_]*)/"
    r"(?:agent_(?P<agent>\d+)|group_[0-9to_]+)/telemetry$"
)
AGENT_LABEL = re.compile(r"^agent_(?P<agent>\d+)/(?P<label>.+)$")


def telemetry_topics(names) -> dict:
    """{run_id: [telemetry topic, ...]} of the fully qualified topic names given."""
    runs = {}
    for name in names:
        match = TELEMETRY_TOPIC.match(name)
        if match:
            runs.setdefault(match["run"], []).append(name)
    return {run: sorted(found) for run, found in runs.items()}


def parse_telemetry(topic: str, labels, values) -> dict:
    """{agent: {label: value}} of one telemetry sample.

    A single agent's topic (``agent_<i>/telemetry``) has plain labels (``rho``, ``zeta1``);
    a process hosting several agents prefixes them (``agent_<i>/rho``), agent after agent.
    """
    match = TELEMETRY_TOPIC.match(topic)
    single = int(match["agent"]) if match and match["agent"] else None
    rows = {}
    for label, value in zip(labels, values, strict=True):
        prefixed = AGENT_LABEL.match(label)
        if prefixed:
            agent, label = int(prefixed["agent"]), prefixed["label"]
        elif single is not None:
            agent = single
        else:
            raise ValueError(f"{topic}: label {label!r} names no agent")
        rows.setdefault(agent, {})[label] = float(value)
    return rows


@dataclass
class AgentRow:
    """The newest telemetry of one agent: step k, t_k and the telemetry values."""

    agent: int
    k: int
    t: float
    values: dict
    seen: float  # wall clock (monotonic) of its arrival


@dataclass
class LiveTable:
    """The newest row of every agent seen so far."""

    rows: dict = field(default_factory=dict)
    last_sample: float | None = None
    topics_heard: set = field(default_factory=set)  # telemetry topics with a step sample

    def add(self, topic: str, frame_id: str, stamp_s: float, labels, values,
            now: float | None = None) -> bool:
        """Add a telemetry sample; False for a hello (frame_id 'hello') or a foreign layout."""
        k = topics.parse_step_frame_id(frame_id)
        if k is None:
            return False
        try:
            parsed = parse_telemetry(topic, labels, values)
        except ValueError:
            return False
        now = time.monotonic() if now is None else now
        for agent, data in parsed.items():
            old = self.rows.get(agent)
            if old is None or k >= old.k:
                self.rows[agent] = AgentRow(agent, k, stamp_s, data, now)
        self.last_sample = now
        self.topics_heard.add(topic)
        return True

    def step(self) -> int | None:
        """The step every agent has reached (the slowest one's), None before any sample."""
        return min(row.k for row in self.rows.values()) if self.rows else None


class Watcher:
    """A reader of one run's telemetry in ROS domain ``domain_id`` (see the module docstring)."""

    def __init__(self, domain_id: int, *, discovery: str = "localhost", transport: str = "udp"):
        # the run's DDS settings (deltasync_ros.ros.launcher): localhost discovery, UDPv4 only
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery.upper()
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        os.environ.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        if transport == "udp":
            os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node

        from deltasync_ros.ros.inbox import Inbox
        from deltasync_ros.ros.params import node_options
        from deltasync_ros.ros.qos import qos_profile

        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=int(domain_id),
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = Node(f"deltasync_watch_{os.getpid()}", context=self.context,
                         **node_options())
        self.inbox = Inbox(self.context)
        self.qos = qos_profile(QOS_MONITOR)
        self.subscribed = set()
        self.table = LiveTable()
        self.design = None  # the run's design JSON (dict) from its latched design topic
        self.n_agents = None  # N from its latched scenario topic

    def runs(self) -> dict:
        """{run_id: telemetry topics} visible in the domain now."""
        return telemetry_topics(name for name, _types in self.node.get_topic_names_and_types())

    def follow(self, run_id: str) -> int:
        """Subscribe to the run's telemetry topics not followed yet (and once to its latched
        design, for delta and the protocol); returns how many telemetry topics are followed."""
        import json

        from sensor_msgs.msg import JointState
        from std_msgs.msg import String

        from deltasync_ros.ros.qos import LATCHED_READER

        namespace = topics.run_namespace(run_id)
        design_topic = f"{namespace}/{topics.DESIGN_TOPIC}"
        scenario_topic = f"{namespace}/{topics.SCENARIO_TOPIC}"
        if design_topic not in self.subscribed:
            def on_design(msg):
                try:
                    self.design = json.loads(msg.data)
                except ValueError:
                    pass

            def on_scenario(msg):
                import yaml

                try:
                    self.n_agents = int(yaml.safe_load(msg.data)["graph"]["n"])
                except (ValueError, TypeError, KeyError, yaml.YAMLError):
                    pass

            for topic, handler in ((design_topic, on_design), (scenario_topic, on_scenario)):
                sub = self.node.create_subscription(String, topic, lambda _m: None,
                                                    LATCHED_READER)
                self.inbox.add(sub, handler, raw=False)
                self.subscribed.add(topic)

        for topic in self.runs().get(run_id, []):
            if topic in self.subscribed:
                continue

            def handle(msg, topic=topic):
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                self.table.add(topic, msg.header.frame_id, stamp, msg.name, msg.position)

            sub = self.node.create_subscription(JointState, topic, lambda _m: None, self.qos)
            self.inbox.add(sub, handle, raw=False)
            self.subscribed.add(topic)
        return len(self.telemetry_topics)

    @property
    def telemetry_topics(self) -> set:
        return {t for t in self.subscribed if t.endswith("/telemetry")}

    def poll(self, timeout_s: float) -> int:
        """Take the newest samples (waiting up to timeout_s for the first)."""
        if not self.subscribed:
            time.sleep(timeout_s)
            return 0
        return self.inbox.poll(timeout_s)

    def close(self) -> None:
        try:
            self.node.destroy_node()
        finally:
            self._rclpy.try_shutdown(context=self.context)
