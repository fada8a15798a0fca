"""What a bag holds: its metadata names, the recorded signals and their JointState labels, and
``Bag``, everything ``read_bag`` gives back."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from deltasync_ros.wire import topics as T

FORMAT = "deltasync-bag/1"
METADATA_NAME = "deltasync"
SUMMARY_METADATA_NAME = "deltasync.summary"
ROSBAG2_METADATA_NAME = "rosbag2"  # {"ROS_DISTRO": ...}, as rosbag2's MCAP plugin writes it
SCENARIO_ATTACHMENT = "scenario.yaml"
DESIGN_ATTACHMENT = "design.json"

SAMPLE_VECTORS = ("y", "xhat", "zeta", "xp", "zeta_used", "sample_age", "lost")  # JointState
# at every t_k
SAMPLE_SCALARS = ("zeta_norm", "rho", "alpha", "czeta_tilde_norm")  # Float64 at every t_k
STEP_VECTORS = ("w",)  # JointState once per step k < steps
COLLABORATIVE_ONLY = ("xhat", "alpha", "czeta_tilde_norm", "xp")
PRECOMPENSATOR_ONLY = ("xp",)  # the state x_p of Theorem 2a's precompensator, when there is one
# with a network section (deltasync_ros.network): what each agent used, and the loss pattern
NETWORK_ONLY = ("zeta_used", "sample_age", "lost")
SIGNAL_SOURCE = {"y": "outputs", "xhat": "outputs", "zeta": "telemetry", "zeta_norm": "telemetry",
                 "rho": "telemetry", "alpha": "telemetry", "czeta_tilde_norm": "telemetry",
                 "xp": "telemetry", "zeta_used": "telemetry", "sample_age": "telemetry",
                 "lost": "telemetry"}
assert set(SAMPLE_VECTORS + STEP_VECTORS) == set(T.RECORDED_VECTORS)
assert set(SAMPLE_SCALARS) == set(T.RECORDED_SCALARS)


@dataclass(frozen=True)
class BagLayout:
    """What the topics of a bag look like: agents, dimensions, protocol, step."""

    n_agents: int
    protocol: str
    p: int
    n: int
    q: int
    nodes_per_step: int
    dt: float  # the time grid: every t_k is a multiple (adaptive: the tick, dt_max / 2^J)
    n_p: int = 0  # precompensator states (Theorem 2a); n includes them
    network_slots: int = 0  # with a network section: the graph's largest in-degree, else 0
    adaptive: bool = False  # simulation.step: adaptive (the /deltasync/step topic holds dt_k)

    @property
    def signals(self) -> tuple:
        return recorded_signals(self.protocol, self.n_p, self.network_slots)

    @classmethod
    def for_run(cls, scenario, design) -> BagLayout:
        """The layout of a run of ``scenario`` with ``design`` (bag writer, live bridges)."""
        # design.model: the augmented agent under Theorem 2a's precompensator
        sim, model = scenario.simulation, design.model
        pre = getattr(design, "precompensator", None)  # n_p: the /agent_i/xp topic's width
        slots = 0
        if getattr(scenario, "network", None) is not None:
            from deltasync_ros.network import max_in_degree

            slots = max_in_degree(scenario.build_graph())
        adaptive = getattr(sim, "step", "fixed") == "adaptive"
        return cls(n_agents=int(scenario.n_agents), protocol=design.kind, p=int(model.p),
                   n=int(model.n), q=int(model.q), nodes_per_step=2 * sim.substeps + 1,
                   dt=float(sim.dt_min if adaptive else sim.dt),
                   n_p=0 if pre is None else int(pre.n_p), network_slots=slots,
                   adaptive=adaptive)

    def labels(self, signal_name: str) -> list | None:
        if signal_name == "w":
            return T.disturbance_labels(self.nodes_per_step, self.q)
        if signal_name in ("y", "zeta"):
            return T.component_labels(signal_name, self.p)
        if signal_name == "xhat":
            return T.component_labels("xhat", self.n)
        if signal_name == "xp":
            return T.component_labels("xp", self.n_p)
        if signal_name == "zeta_used":
            return T.component_labels("zeta_used", self.p)
        if signal_name == "sample_age":
            return T.component_labels("age", self.network_slots)
        if signal_name == "lost":
            return T.component_labels("lost", self.network_slots)
        return None


def recorded_signals(protocol: str, n_p: int = 0, network_slots: int = 0) -> tuple:
    """The signals a bag of this protocol records, in topic order."""
    all_signals = SAMPLE_VECTORS + SAMPLE_SCALARS + STEP_VECTORS
    return tuple(s for s in all_signals
                 if (protocol == "collaborative" or s not in COLLABORATIVE_ONLY)
                 and (n_p > 0 or s not in PRECOMPENSATOR_ONLY)
                 and (network_slots > 0 or s not in NETWORK_ONLY))


@dataclass
class SignalData:
    """One recorded signal for all agents, indexed by step: values[k, i-1] (NaN where missing)."""

    name: str
    msg_type: str
    labels: list | None
    t: np.ndarray  # (S,) = t_k (k dt, or the adaptive step times)
    values: np.ndarray  # (S, N, c) for JointState, (S, N) for Float64
    counts: np.ndarray  # (S, N) messages per step and agent

    def topic(self, agent: int) -> str:
        return T.recorded_topic(agent, self.name)

    def series(self, agent: int) -> tuple[np.ndarray, np.ndarray]:
        """(t, values) of one agent (1..N) over the steps where it has a message."""
        present = self.counts[:, agent - 1] > 0
        return self.t[present], self.values[present, agent - 1]


@dataclass
class Bag:
    """Everything read back from a bag (see ``read_bag``)."""

    path: str
    metadata: dict  # the "deltasync" record (strings)
    attachments: dict  # name -> bytes
    signals: dict  # name -> SignalData
    events: list  # dicts from /deltasync/events, in file order
    topics: dict  # topic -> recovered message count
    finished: bool  # the MCAP footer was reached
    cut_reason: str | None  # why the scan stopped early, if it did
    complete_step: int  # last k with every agent's every signal present (-1: none)
    problems: list  # inconsistencies (holes, duplicates, unattributable stamps)
    stored: dict | None = None  # the "deltasync.summary" record, parsed
    topic_types: dict = field(default_factory=dict)
    # where the run's identity came from: "metadata" (the records we wrote), or "topics" (the
    # latched /deltasync/scenario and /deltasync/design messages and the start/stop events,
    # when a tool dropped the metadata and attachments)
    identity_source: str = "metadata"
    bad_attachments: tuple = ()  # names of the attachments whose CRC fails
    step_times: np.ndarray | None = None  # adaptive: t_k of every recorded step time
    step_sizes: np.ndarray | None = None  # adaptive: dt_k of every recorded step

    @property
    def n_agents(self) -> int:
        return int(self.metadata["N"])

    @property
    def protocol(self) -> str:
        return self.metadata["protocol"]

    @property
    def dt(self) -> float:
        return float(self.metadata["dt"])

    @property
    def planned_steps(self) -> int:
        return int(self.metadata["steps"])

    @property
    def status(self) -> str:
        """"ok", "failed", "interrupted" (as closed), or "cut" (never closed)."""
        return self.stored["status"] if self.stored is not None else "cut"

    @property
    def reason(self) -> str | None:
        return (self.stored or {}).get("reason") or None

    @property
    def adaptive(self) -> bool:
        return self.metadata.get("step") == "adaptive"

    def times(self, count: int) -> np.ndarray:
        """t_0 .. t_{count - 1}: k dt, or (adaptive) the recorded step times."""
        if self.step_times is None:
            return np.arange(count) * self.dt
        return self.step_times[:count]

    @property
    def complete_t(self) -> float:
        if self.step_times is not None and self.complete_step >= 0:
            return float(self.step_times[self.complete_step])
        return max(self.complete_step, 0) * self.dt

    @property
    def consistent(self) -> bool:
        return not self.problems and self.complete_step >= 0

    @property
    def scenario_text(self) -> str:
        # U+FFFD for a byte that is not UTF-8 (a damaged attachment is refused by its CRC)
        return self.attachments.get(SCENARIO_ATTACHMENT, b"").decode("utf-8", "replace")

    def arrays(self) -> dict:
        """Plot arrays over the complete prefix: t (K+1,), zeta_norm/rho/alpha/... (K+1, N)."""
        K = self.complete_step
        out = {"t": self.times(K + 1)}
        for name in ("zeta_norm", "rho", "alpha", "czeta_tilde_norm"):
            data = self.signals.get(name)
            out[name] = None if data is None else data.values[: K + 1]
        for name in ("zeta", "y", "xhat", "xp"):
            data = self.signals.get(name)
            out[name] = None if data is None else data.values[: K + 1]
        return out
