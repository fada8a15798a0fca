"""Topic names and message layouts of the project (pure data): the one source of truth.

The runtime nodes and the bag take their names and JointState labels from here (the table of
every topic is docs/wire-format.md). Runtime topics live under ``/deltasync/<run_id>``, recorded
ones under ``/`` with the same relative names. Agents are numbered 1..N.
"""

from __future__ import annotations

import re

NAMESPACE_ROOT = "/deltasync"
RUN_ID_PATTERN = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")



def run_namespace(run_id: str) -> str:
    """The namespace of one run: /deltasync/<run_id> (run_id: a letter, then [A-Za-z0-9_])."""
    if not RUN_ID_PATTERN.match(run_id):
        raise ValueError(f"run id {run_id!r}: expected a letter followed by letters, digits or _")
    return f"{NAMESPACE_ROOT}/{run_id}"


def agent_prefix(agent: int) -> str:
    """agent_<i>, the relative prefix of agent i's topics."""
    return f"agent_{int(agent)}"


# Runtime exchange (relative to the run namespace) -------------------------------------------
def output_topic(agent: int) -> str:
    """y_i(t_k): sensor_msgs/JointState, stamp t_k, frame_id 'k=<step>', name y1..yp."""
    return f"{agent_prefix(agent)}/y"


def xhat_topic(agent: int) -> str:
    """x_hat_i(t_k) (collaborative): sensor_msgs/JointState, name xhat1..xhatn."""
    return f"{agent_prefix(agent)}/xhat"


def disturbance_topic(agent: int) -> str:
    """w_i at the RK4 nodes of step k, supervisor -> agent: sensor_msgs/JointState."""
    return f"{agent_prefix(agent)}/w"


def telemetry_topic(agent: int) -> str:
    """zeta_i, rho_i, alpha_i, ... at t_k, agent -> supervisor: sensor_msgs/JointState."""
    return f"{agent_prefix(agent)}/telemetry"


STATUS_TOPIC = "status"  # agents -> supervisor: std_msgs/String (JSON: ready, error, bye)
CONTROL_TOPIC = "control"  # supervisor -> agents: std_msgs/String (JSON: start, stop)
# What the run is, latched (QOS_LATCHED) by the supervisor for late readers: std_msgs/String
SCENARIO_TOPIC = "scenario"  # the scenario YAML, as loaded
DESIGN_TOPIC = "design"  # the design JSON (design --json)

# Recorded topics (bag), relative names under "/" ---------------------------------------------
RECORDED_SCALARS = ("rho", "alpha", "zeta_norm", "czeta_tilde_norm")  # std_msgs/msg/Float64
RECORDED_VECTORS = ("zeta", "y", "w", "xhat", "xp",  # sensor_msgs/msg/JointState
                    "zeta_used", "sample_age", "lost")  # (these three: network section only)


def recorded_topic(agent: int, signal: str) -> str:
    """/agent_<i>/<signal> in a bag."""
    return f"/{agent_prefix(agent)}/{signal}"


EVENTS_TOPIC = "/deltasync/events"  # std_msgs/msg/String (JSON): faults, intrusions, stop
# latched (transient local) copies of the attachments: they survive a conversion that drops
# MCAP metadata and attachments (rosbags-convert), and a bag replayed with ros2 bag play
RECORDED_SCENARIO_TOPIC = "/deltasync/scenario"  # std_msgs/msg/String: scenario.yaml
RECORDED_DESIGN_TOPIC = "/deltasync/design"  # std_msgs/msg/String: design.json
# simulation.step: adaptive: dt_k of every step k (stamped t_k, MCAP sequence k)
RECORDED_STEP_TOPIC = "/deltasync/step"  # std_msgs/msg/Float64
# the label of dt_k, last in every w sample of an adaptive run (after the RK4 nodes' values)
STEP_LABEL = "dt"


def component_labels(prefix: str, size: int) -> list:
    """JointState names for a vector signal: <prefix>1..<prefix><size>."""
    return [f"{prefix}{j}" for j in range(1, size + 1)]


# Start handshake (deltasync_ros.ros): before step 0 every runtime writer repeats a "hello"
# sample (JointState: this frame_id, no values; String: JSON {"kind": "hello"}) until "start".
HELLO_FRAME_ID = "hello"


def disturbance_labels(nodes: int, q: int) -> list:
    """JointState names of a w sample: w<c>@<j>, position[j q + c - 1] = component c at node j."""
    return [f"w{c}@{j}" for j in range(int(nodes)) for c in range(1, int(q) + 1)]


def signal_labels(fields) -> list:
    """JointState names of a packed sample: for (name, width), name if width is None (a scalar)
    else name1..name<width> (the telemetry topic packs the kernel telemetry, then y, x_hat)."""
    labels = []
    for name, width in fields:
        labels.extend([name] if width is None else component_labels(name, width))
    return labels


# Batched topics of a process hosting several agents (deltasync_ros.ros): the supervisor sends
# one w sample per process and step and gets one telemetry sample back, and each process sends
# one y (and x_hat) sample per step. For a single agent they are exactly the per-agent topics
# (disturbance_topic(i), telemetry_topic(i), output_topic(i), xhat_topic(i)) and layouts.
def group_prefix(agents) -> str:
    """agent_<i> for one agent; group_<runs> for several, runs of ids as <a>to<b> or <a>."""
    ids = sorted(int(i) for i in agents)
    if len(ids) == 1:
        return agent_prefix(ids[0])
    return "group_" + _runs(ids)


def group_disturbance_topic(agents) -> str:
    """w of every agent of a process at the RK4 nodes of step k, supervisor -> process."""
    return f"{group_prefix(agents)}/w"


def group_telemetry_topic(agents) -> str:
    """The telemetry of every agent of a process at t_k, process -> supervisor."""
    return f"{group_prefix(agents)}/telemetry"


def group_output_topic(agents) -> str:
    """y of every agent of a process at t_k, process -> the processes hosting out-neighbours
    (agent_<i>/y for one agent). In-neighbours hosted by the same process are read in memory."""
    return f"{group_prefix(agents)}/y"


def group_xhat_topic(agents) -> str:
    """x_hat of every agent of a process at t_k (collaborative), as ``group_output_topic``."""
    return f"{group_prefix(agents)}/xhat"


# A run across hosts: the supervisor has one w writer and one telemetry reader per *host*
# (not per process), so that its endpoints, which SEDP announces to every participant, do not
# grow with the number of processes. host_<runs>/w carries the w of every agent of the host
# (the layout of ``group_disturbance_topic`` for the host's agents: each process takes its own
# rows); host_<runs>/telemetry has one writer per process of the host, each with the layout of
# its ``group_telemetry_topic``, told apart by writer GID.
def host_prefix(agents) -> str:
    """host_<runs> of the agents of one host (runs of ids as in ``group_prefix``)."""
    return "host_" + _runs(agents)


def _runs(agents) -> str:
    ids = sorted(int(i) for i in agents)
    if not ids or len(set(ids)) != len(ids):
        raise ValueError(f"agents {ids}: expected distinct ids")
    runs, start = [], ids[0]
    for prev, cur in zip(ids, ids[1:] + [None], strict=True):
        if cur is None or cur != prev + 1:
            runs.append(str(start) if start == prev else f"{start}to{prev}")
            start = cur
    return "_".join(runs)


def host_disturbance_topic(agents) -> str:
    """w of every agent of a host at the RK4 nodes of step k, supervisor -> its processes."""
    return f"{host_prefix(agents)}/w"


def host_telemetry_topic(agents) -> str:
    """The telemetry of the processes of a host at t_k (one writer each) -> supervisor."""
    return f"{host_prefix(agents)}/telemetry"


def group_labels(agents, labels) -> list:
    """JointState names of a batched sample: the per-agent labels for one agent, else
    agent_<i>/<label> for each agent in id order (the values are agent-major)."""
    ids = sorted(int(i) for i in agents)
    if len(ids) == 1:
        return list(labels)
    return [f"{agent_prefix(i)}/{label}" for i in ids for label in labels]


def step_frame_id(k: int) -> str:
    """header.frame_id of a runtime sample: the explicit step index, 'k=<step>'."""
    return f"k={int(k)}"


def parse_step_frame_id(frame_id: str) -> int | None:
    """The step index of a runtime sample, or None when frame_id is not 'k=<int>'."""
    if not frame_id.startswith("k="):
        return None
    try:
        return int(frame_id[2:])
    except ValueError:
        return None
