"""QoS profiles, wire encoding and wait loop of the runtime topics (the ROS side of topics.py).

The QoS profiles are built from the pure-data descriptions in ``wire.topics``. The hot
topics (y, x_hat, w, telemetry) are sensor_msgs/JointState sent and taken as serialized CDR:
``JointStateWire`` builds the exact bytes rclpy's ``serialize_message`` would (padding zeroed)
from a per-topic template, and reads them back with numpy, which halves the per-message cost of
rclpy's Python message conversion (measured here: 57 -> 28 us per publish or take). The
telemetry topic packs the kernel's telemetry and outputs (``telemetry_fields``), and the nodes
take their samples with ``Inbox``, a bare rcl wait set, instead of an executor.
"""

from __future__ import annotations

import struct

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from deltasync_ros.wire import topics

HELLO_FRAME_ID = topics.HELLO_FRAME_ID

_RELIABILITY = {"reliable": ReliabilityPolicy.RELIABLE,
                "best_effort": ReliabilityPolicy.BEST_EFFORT}
_HISTORY = {"keep_all": HistoryPolicy.KEEP_ALL, "keep_last": HistoryPolicy.KEEP_LAST}
_DURABILITY = {"volatile": DurabilityPolicy.VOLATILE,
               "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}


def qos_profile(description: dict) -> QoSProfile:
    """The rclpy QoSProfile of a ``topics.QOS_*`` description."""
    history = _HISTORY[description["history"]]
    depth = int(description.get("depth", 0))
    if history == HistoryPolicy.KEEP_LAST:
        depth = max(depth, 1)
    return QoSProfile(reliability=_RELIABILITY[description["reliability"]], history=history,
                      durability=_DURABILITY[description["durability"]], depth=depth)


EXCHANGE = qos_profile(topics.QOS_EXCHANGE)
LATCHED = qos_profile(topics.QOS_LATCHED)
LATCHED_READER = qos_profile(topics.QOS_LATCHED_READER)


def stamp_ns(t: float) -> int:
    """header.stamp of a sample at sim time t, in integer nanoseconds (as the bag stamps it)."""
    return int(round(float(t) * 1e9))


class WireError(ValueError):
    """A serialized sample that is not the JointState layout this topic carries."""


def _cdr_string(text: str) -> bytes:
    data = text.encode("utf-8") + b"\0"
    return struct.pack("<I", len(data)) + data


def _pad(offset: int, align: int) -> int:
    return (-offset) % align


_ENCAPSULATION = b"\x00\x01\x00\x00"  # plain CDR, little endian
_TAIL = b"\0" * 8  # empty velocity and effort


class JointStateWire:
    """Serialized sensor_msgs/JointState with fixed names (one instance per topic layout).

    Offsets are those of Fast CDR (XCDR1): counted from the end of the 4-byte encapsulation,
    strings and counts 4-aligned, float64 elements 8-aligned. Everything between the frame_id
    and the values depends only on the frame_id's length, so it is built once per length; a
    reader that knows which step comes next compares one prefix of bytes (``take_step``).
    """

    def __init__(self, names):
        self.names = list(names)
        block = struct.pack("<I", len(self.names))
        for name in self.names:
            block += b"\0" * _pad(len(block), 4) + _cdr_string(name)
        self.names_block = block  # starts 4-aligned, so its inner padding is fixed
        self.width = len(self.names)
        self.nbytes = 8 * self.width
        self._middle = {}  # frame_id length (with NUL) -> bytes up to the values

    def _middle_for(self, flen: int) -> bytes:
        middle = self._middle.get(flen)
        if middle is None:
            at = 16 + flen  # encapsulation, stamp, frame length, frame_id
            body = b"\0" * _pad(at - 4, 4) + self.names_block
            at += len(body)
            body += b"\0" * _pad(at - 4, 4)
            at = 4 + len(body) + 12 + flen
            body += struct.pack("<I", self.width)
            at += 4
            body += b"\0" * _pad(at - 4, 8)
            middle = self._middle[flen] = body
        return middle

    def prefix(self, k: int, stamp: int) -> bytes:
        """The bytes of the step-k sample before its values."""
        frame = b"k=%d\0" % k
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        return b"".join((_ENCAPSULATION, struct.pack("<iII", sec, nsec, len(frame)), frame,
                         self._middle_for(len(frame))))

    def encode(self, k: int, stamp: int, values) -> bytes:
        """The sample of step k: frame_id 'k=<k>', stamp (ns), position = values (float64)."""
        data = np.ascontiguousarray(values, dtype="<f8")
        if data.size != self.width:
            raise WireError(f"expected {self.width} values, found {data.size}")
        return b"".join((self.prefix(k, stamp), data.tobytes(), _TAIL))

    def hello(self) -> bytes:
        """A hello sample: frame_id 'hello', stamp 0, the names and no values."""
        return _encode_bare(HELLO_FRAME_ID.encode("ascii"), self.names_block)

    def take_step(self, buf: bytes, k: int, stamp: int):
        """The values of buf if it is exactly the step-k sample stamped ``stamp``, else None."""
        prefix = self.prefix(k, stamp)
        if buf.startswith(prefix) and len(buf) >= len(prefix) + self.nbytes:
            return np.frombuffer(buf, dtype="<f8", count=self.width, offset=len(prefix))
        return None

    def decode(self, buf: bytes):
        """(frame_id, stamp_ns, values or None for a hello) of a serialized sample.

        Raises WireError when the names differ from this topic's layout.
        """
        frame, stamp, offset = _header(buf)
        if frame == HELLO_FRAME_ID:
            return frame, stamp, None
        end = offset + len(self.names_block)
        if buf[offset:end] != self.names_block:
            # another writer's padding bytes (Fast CDR leaves them uninitialized): parse
            names, end = _names(buf, offset)
            if names != self.names:
                raise WireError(f"names {names} differ from the expected {self.names}")
        offset = end + _pad(end - 4, 4)
        (count,) = struct.unpack_from("<I", buf, offset)
        if count != self.width:
            raise WireError(f"{count} values, expected {self.width}")
        offset += 4
        offset += _pad(offset - 4, 8)
        if len(buf) < offset + 8 * count:
            raise WireError(f"{len(buf)} bytes: too short for {count} values")
        values = np.frombuffer(buf, dtype="<f8", count=count, offset=offset)
        return frame, stamp, values


def _encode_bare(frame: bytes, names_block: bytes) -> bytes:
    frame = frame + b"\0"
    body = struct.pack("<iII", 0, 0, len(frame)) + frame
    body += b"\0" * _pad(len(body), 4)
    body += names_block
    body += b"\0" * _pad(len(body), 4)
    return _ENCAPSULATION + body + struct.pack("<I", 0) + _TAIL


def _header(buf: bytes):
    if len(buf) < 16 or buf[:4] != _ENCAPSULATION:
        raise WireError("not a little-endian CDR JointState")
    sec, nsec, flen = struct.unpack_from("<iII", buf, 4)
    frame = buf[16 : 16 + flen - 1].decode("utf-8", "replace")
    offset = 16 + flen
    offset += _pad(offset - 4, 4)
    return frame, sec * 1_000_000_000 + nsec, offset


def _names(buf: bytes, offset: int):
    (count,) = struct.unpack_from("<I", buf, offset)
    offset += 4
    names = []
    for _ in range(count):
        offset += _pad(offset - 4, 4)
        (size,) = struct.unpack_from("<I", buf, offset)
        names.append(buf[offset + 4 : offset + 3 + size].decode("utf-8", "replace"))
        offset += 4 + size
    return names, offset


# --- packed telemetry samples ------------------------------------------------------------------
def telemetry_fields(kernel) -> list:
    """(name, width or None) of the telemetry topic: the kernel telemetry in its order, then the
    published outputs (y, and x_hat when collaborative). Computed from the kernel itself, so the
    agents and the supervisor agree by construction."""
    state = kernel.initial_state(np.zeros((1, kernel.n)))
    sums = {name: np.zeros((1, kernel.dims[name])) for name in kernel.exchanged}
    values = dict(kernel.telemetry(state, np.zeros(1), sums))
    outputs = kernel.outputs(state)
    if set(values) & set(outputs):
        raise ValueError(f"telemetry and outputs share names: {set(values) & set(outputs)}")
    values.update(outputs)
    return [(name, None if np.ndim(v) == 1 else int(np.shape(v)[1])) for name, v in values.items()]


def pack_telemetry(fields, telemetry: dict, outputs: dict) -> np.ndarray:
    """(k, width) rows of the telemetry topic from agent-major telemetry and outputs."""
    columns = []
    for name, _width in fields:
        value = telemetry[name] if name in telemetry else outputs[name]
        value = np.asarray(value, dtype=np.float64)
        columns.append(value.reshape(value.shape[0], -1))
    return np.concatenate(columns, axis=1)


def unpack_telemetry(fields, rows: np.ndarray, output_names) -> tuple[dict, dict]:
    """(telemetry, outputs) agent-major dicts from (N, width) rows (exact float64 copies)."""
    telemetry, outputs = {}, {}
    at = 0
    for name, width in fields:
        if width is None:
            value = rows[:, at].copy()
            at += 1
        else:
            value = np.ascontiguousarray(rows[:, at : at + width])
            at += width
        (outputs if name in output_names else telemetry)[name] = value
    return telemetry, outputs


# --- the wait-set loop shared by the runtime nodes -------------------------------------------
class Inbox:
    """Takes every ready sample of a set of subscriptions and hands it to its handler.

    The runtime nodes do not spin an executor: rclpy's executors cost more per message than the
    whole exchange (measured here: SingleThreadedExecutor ~2.5x the per-message CPU of this
    loop). One rcl wait set over the subscriptions, then ``take`` until each is empty.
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
