"""How the runtime nodes take their samples: one bare rcl wait set instead of an executor.

Also the writer GIDs a node uses to tell its own samples (and intruders) from its peers'.
rclpy's executors cost more per message than the whole exchange (docs/benchmarks.md).
"""

from __future__ import annotations


class Inbox:
    """Takes every ready sample of a set of subscriptions and hands it to its handler.

    One rcl wait set over the subscriptions, then ``take`` until each is empty.
    """

    def __init__(self, context):
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        self._rclpy = _rclpy
        self._context = context
        self._entries = []  # (subscription handle, msg type, raw, handler)
        self._wait_set = None

    def add(self, subscription, handler, raw: bool, with_info: bool = False) -> None:
        """Route samples of ``subscription`` (created with any callback; never spun) to handler;
        with_info: handler(sample, message_info) (the info carries the publisher_gid)."""
        if not with_info:
            plain = handler

            def handler(sample, _info):
                plain(sample)
        self._entries.append((subscription.handle, subscription.msg_type, raw, handler))
        self._wait_set = None

    def poll(self, timeout_s: float) -> int:
        """Wait up to timeout_s for samples, then deliver all that are ready; returns how many."""
        if self._wait_set is None:
            self._wait_set = self._rclpy.WaitSet(len(self._entries), 0, 0, 0, 0, 0,
                                                 self._context.handle)
        wait_set = self._wait_set
        wait_set.clear_entities()
        for handle, _type, _raw, _handler in self._entries:
            wait_set.add_subscription(handle)
        wait_set.wait(int(timeout_s * 1e9))
        ready = set(wait_set.get_ready_entities("subscription"))
        if not ready:
            return 0
        delivered = 0
        for handle, msg_type, raw, handler in self._entries:
            if handle.pointer not in ready:
                continue
            while True:
                taken = handle.take_message(msg_type, raw)
                if taken is None:
                    break
                handler(taken[0], taken[1])
                delivered += 1
        return delivered

    def close(self) -> None:
        """Release the wait set (this Inbox is not used again: a process that rejoins makes a
        new one with its new subscriptions)."""
        if self._wait_set is not None:
            self._wait_set.destroy_when_not_in_use()
            self._wait_set = None
        self._entries = []

    def drain(self) -> int:
        """Deliver what is ready now, without waiting."""
        return self.poll(0.0)


def publisher_gid(info) -> bytes | None:
    """The writer's GID (bytes) from a take's message info, None when the RMW gives none."""
    gid = info.get("publisher_gid") if info else None
    return None if gid is None else bytes(gid["data"])


def own_writer_gid(node, publisher) -> str | None:
    """Hex GID of ``publisher`` (created by ``node``), from the graph: the one writer on its topic
    with this node's name and namespace. None when it is not exactly one (not filtered then).

    Called right after the publisher is created, when the local graph knows it already."""
    found = [info for info in node.get_publishers_info_by_topic(publisher.topic_name)
             if info.node_name == node.get_name()
             and info.node_namespace == node.get_namespace()]
    return bytes(found[0].endpoint_gid).hex() if len(found) == 1 else None
