"""The rclpy QoS profiles of the QoS descriptions in ``wire.qos``."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from deltasync_ros.wire import qos as wire_qos

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_HISTORY = {"keep_all": HistoryPolicy.KEEP_ALL, "keep_last": HistoryPolicy.KEEP_LAST}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def qos_profile(description: dict) -> QoSProfile:
    """The rclpy QoSProfile of a ``wire_qos.QOS_*`` description."""
    history = _HISTORY[description["history"]]
    depth = int(description.get("depth", 0))
    if history == HistoryPolicy.KEEP_LAST:
        depth = max(depth, 1)
    return QoSProfile(reliability=_RELIABILITY[description["reliability"]], history=history,
                      durability=_DURABILITY[description["durability"]], depth=depth)


EXCHANGE = qos_profile(wire_qos.QOS_EXCHANGE)
LATCHED = qos_profile(wire_qos.QOS_LATCHED)
LATCHED_READER = qos_profile(wire_qos.QOS_LATCHED_READER)

