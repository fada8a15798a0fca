"""What a bag holds: its metadata names, the recorded signals and their JointState labels."""

from __future__ import annotations

from dataclasses import dataclass

from deltasync_ros.wire import topics as T

FORMAT = "deltasync-bag/1"
METADATA_NAME = "deltasync"
SUMMARY_METADATA_NAME = "deltasync.summary"
SCENARIO_ATTACHMENT = "scenario.yaml"
DESIGN_ATTACHMENT = "design.json"

SAMPLE_VECTORS = ("y", "xhat", "zeta")  # JointState at every t_k
SAMPLE_SCALARS = ("zeta_norm", "rho", "alpha", "czeta_tilde_norm")  # Float64 at every t_k
STEP_VECTORS = ("w",)  # JointState once per step k < steps
COLLABORATIVE_ONLY = ("xhat", "alpha", "czeta_tilde_norm")
SIGNAL_SOURCE = {"y": "outputs", "xhat": "outputs", "zeta": "telemetry", "zeta_norm": "telemetry",
                 "rho": "telemetry", "alpha": "telemetry", "czeta_tilde_norm": "telemetry"}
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
    dt: float

    @property
    def signals(self) -> tuple:
        all_signals = SAMPLE_VECTORS + SAMPLE_SCALARS + STEP_VECTORS
        if self.protocol == "collaborative":
            return all_signals
        return tuple(s for s in all_signals if s not in COLLABORATIVE_ONLY)

    def labels(self, signal_name: str) -> list | None:
        if signal_name == "w":
            return T.disturbance_labels(self.nodes_per_step, self.q)
        if signal_name in ("y", "zeta"):
            return T.component_labels(signal_name, self.p)
        if signal_name == "xhat":
            return T.component_labels("xhat", self.n)
        return None

