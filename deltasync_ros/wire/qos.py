"""QoS of the project's topics as pure data, and the ``offered_qos_profiles`` a bag stores.

``ros.qos`` turns these descriptions into rclpy profiles; the bag writes them as rosbag2 does
(the yaml-cpp dump of rosbag2_storage/qos.cpp, metadata version >= 9).
"""

from __future__ import annotations

# Reliable, keep-all, volatile: lock-step exchange must lose nothing, and every sample carries
# its step index, so a late joiner never needs history (discovery is handshaked before step 0).
QOS_EXCHANGE = {
    "reliability": "reliable",
    "history": "keep_all",
    "durability": "volatile",
    "depth": 0,
}
# The start handshake and the run plan are latched: a node that comes up late still gets them.
QOS_LATCHED = {
    "reliability": "reliable",
    "history": "keep_last",
    "durability": "transient_local",
    "depth": 1,
}
# Readers of the latched topics keep all: history depth counts per instance, across writers, so a
# depth-1 reader of the N agents' status writers would keep only the newest sample of a burst.
QOS_LATCHED_READER = {
    "reliability": "reliable",
    "history": "keep_all",
    "durability": "transient_local",
    "depth": 0,
}

RMW_DURATION_INFINITE = (9223372036, 854775807)


def offered_qos_yaml(qos: dict) -> str:
    """``offered_qos_profiles`` for one publisher offering ``qos`` (a QOS_* dict)."""
    sec, nsec = RMW_DURATION_INFINITE
    duration = f"\n    sec: {sec}\n    nsec: {nsec}"
    return (f"- history: {qos['history']}\n  depth: {int(qos.get('depth', 0))}\n"
            f"  reliability: {qos['reliability']}\n  durability: {qos['durability']}\n"
            f"  deadline:{duration}\n  lifespan:{duration}\n  liveliness: automatic\n"
            f"  liveliness_lease_duration:{duration}\n  avoid_ros_namespace_conventions: false")

