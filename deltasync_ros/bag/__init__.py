"""Run bags: MCAP files with the ROS 2 profile, written while a run goes and read back alone.

Both engines (the in-process lock-step reference and the distributed ROS 2 supervisor) feed the
same ``BagWriter`` with the same calls, so a bag does not depend on which engine produced it;
the engine is only named in the metadata. The core never imports rclpy: the CDR encoder and
decoder of the three standard message types used here are written out below with struct/numpy.

File layout (MCAP, https://mcap.dev/spec, profile ``ros2``)
------------------------------------------------------------
- Header: profile ``ros2``, library ``deltasync_ros/<version>``.
- Schemas: ``sensor_msgs/msg/JointState``, ``std_msgs/msg/Float64``, ``std_msgs/msg/String``,
  encoding ``ros2msg``. The text is what rosbag2's LocalMessageDefinitionSource writes: the .msg
  text, then for every dependency (depth first, sorted, each once) a newline, a line of 80
  ``=``, a line ``MSG: pkg/Type`` and the dependency's .msg text. The .msg texts are embedded
  (``MSG_TEXTS``, ROS 2 Kilted); a unit test checks them against the installed ``share/``.
- Channels: message encoding ``cdr``; metadata ``offered_qos_profiles`` (below) and
  ``topic_type_hash`` (the RIHS01 hash of the type, as rosbag2 Jazzy+ writes it).
- Metadata ``deltasync`` (written at open): scenario, N, protocol, d, delta, dt, substeps, seed,
  t_final, steps, engine, version, git_revision, the dimensions p, n, q, the RK4 nodes per step
  and the bag format. Attachments ``scenario.yaml`` (application/yaml) and ``design.json``
  (application/json), also written at open: a cut file still says what it is.
- Messages in chunks; log_time = publish_time = sim time in integer ns (round(t * 1e9)) and
  the MCAP sequence = the step index k.
- At close: a ``/deltasync/events`` stop event, metadata ``deltasync.summary`` (status, reason
  and the run summary JSON), then the summary section (schemas, channels, statistics, chunk,
  attachment and metadata indexes, summary offsets) and the footer.

Topics (names from ``deltasync_ros.wire.topics``; agent i = 1..N; all stamped t_k)
------------------------------------------------------------------------------
=============================  ==========================  ================================
topic                          type                        content at t_k
=============================  ==========================  ================================
/agent_i/y                     sensor_msgs/msg/JointState  name y1..yp, position y_i(t_k)
/agent_i/xhat (collaborative)  sensor_msgs/msg/JointState  name xhat1..xhatn, x_hat_i(t_k)
/agent_i/zeta                  sensor_msgs/msg/JointState  name zeta1..zetap, zeta_i(t_k)
/agent_i/zeta_norm             std_msgs/msg/Float64        ||zeta_i(t_k)||
/agent_i/rho                   std_msgs/msg/Float64        rho_i(t_k)
/agent_i/alpha (collab.)       std_msgs/msg/Float64        alpha_i(t_k)
/agent_i/czeta_tilde_norm (c)  std_msgs/msg/Float64        ||C zeta~_i(t_k)||
/agent_i/w                     sensor_msgs/msg/JointState  once per step k < steps: name
                                                           w<c>@<j>, position[j q + c - 1] =
                                                           w_i component c at RK4 node j of
                                                           step k (position[:q] = w_i(t_k))
/deltasync/events              std_msgs/msg/String         JSON {"t", "kind", ...}: start,
                                                           faults, stop (status, reason)
=============================  ==========================  ================================

JointState: header.frame_id = "", velocity and effort empty. CDR is little-endian plain CDR
(encapsulation 00 01 00 00) exactly as Fast CDR serializes it: every byte of ours equals
``rclpy.serialization.serialize_message``'s except the alignment padding, which Fast CDR leaves
uninitialized and we zero. serialize_message's buffer is longer: rmw_fastrtps reports its size
*estimate*, which aligns even empty float64 sequences to 8, so a JointState with empty velocity
and effort gets 8 stale trailing bytes. Those are not part of the message (rosbags refuses them:
"CDR message size mismatch"), so the bag holds the tight serialization.

offered_qos_profiles
--------------------
rosbag2 (rosbag2_storage/qos.cpp, metadata version >= 9) stores the offered profiles as the
yaml-cpp dump of a sequence of maps with the keys history, depth, reliability, durability,
deadline {sec, nsec}, lifespan, liveliness, liveliness_lease_duration,
avoid_ros_namespace_conventions; policy values are rmw's lower-case names and a default
(infinite) duration is RMW_DURATION_INFINITE = {sec: 9223372036, nsec: 854775807}. Every
recorded topic offers ``topics.QOS_EXCHANGE`` (reliable, keep_all, volatile), what the runtime's
exchange topics offer, so ``ros2 bag play`` republishes reliably.

Crash safety: chunking and flushing
-----------------------------------
Records are built in place in one buffer, the open chunk, which is only closed at a step
boundary (at the start of ``sample(k)``): it is compressed, written with its message indexes
and flushed to the OS (file.flush()) as soon as it spans ``chunk_sim_s`` = 0.5 s of sim time
(50 steps at dt = 0.01), holds ``chunk_bytes`` = 8 MiB, or was opened ``flush_wall_s`` = 1 s of
wall time ago, whichever comes first; an event is flushed at once. A SIGKILL therefore loses at
most the open chunk: at most 0.5 s of sim time and about 1 s of wall time. (The sim-time bound
is the binding one: N = 121 fills about 3.5 MiB in 0.5 s; ``poll()`` applies the wall-time bound
while a distributed run stalls.) Measured by SIGKILLing, at random moments, a process that runs
the lock-step engine into a bag (dt = 0.01), then reading the cut file: 30 kills at N = 5 and
20 at N = 121 each lost at most 0.50 s of sim time (mean 0.26 s and 0.32 s), and every salvaged
file read back consistent, complete up to a step boundary. Metadata and attachments are written
before anything else, so a file cut after its first kilobytes still says what it is. Chunks are
zstd-compressed (level -1; lz4, or none, when zstandard is missing) and carry their CRC, and
are followed by message indexes, as rosbag2's MCAP plugin writes them (16 uncompressed bytes per
message, over half of a compressed file, but indexed readers need them: rosbags skips chunks
without). Small chunks add only 25 bytes per channel and chunk.

Write speed: the records of one signal for all N agents are built with a few numpy operations
from a per-topic byte template (only the sequence, times, stamp and values change), and the
message indexes of a chunk are built per signal with numpy: there is no per-message Python
code. Measured on this machine (2 cores), N = 121, collaborative (968 messages per step): the
writer alone about 4.5 million messages/s (0.21 ms per step); inside a lock-step run, timing
only the sink calls, about 2.8-3.1 million messages/s (0.3 ms per step; compression is a third
of it). Reading back: about 1.3 million messages/s. Files take about 28-32 bytes per message.

Signals
-------
``BagWriter.install_signal_handlers()`` (``for_run(..., handle_signals=True)``, which
``deltasync simulate --out`` uses) makes SIGINT and SIGTERM raise KeyboardInterrupt in the main
thread, so that both unwind to the caller's ``finally: writer.close_with(result)``, which
finishes the file with status "interrupted" (the CLI then exits 130). A signal that arrives
while the writer is inside a write is held until the file and the buffer are consistent again.
A writer still open at interpreter exit is finished by an atexit hook. ``close`` restores the
previous handlers. Nothing is written from inside a signal handler.

Reading
-------
``read_bag`` scans the file linearly with mcap's StreamReader (index records are skipped
unparsed; chunks are decoded with numpy), so it works on files that were cut anywhere: it keeps
every chunk that is complete and CRC-correct and reports the last step k for which every
agent's every signal is present (``Bag.complete_step``). Samples are attributed to steps by
their stamps (k = stamp / dt, exactly); ``Bag.problems`` lists what makes a recording
inconsistent: a step missing before later ones (a hole), a duplicated or out-of-order sample,
a stamp that is no sample time, a header stamp different from the log time, or less data than
the closed bag's summary says. A cut tail is not a problem. ``rebuild_summary`` recomputes the
run summary from the complete prefix.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import weakref
import zlib
from dataclasses import dataclass, field
from io import BytesIO

import numpy as np

from deltasync_ros import __version__
from deltasync_ros.errors import InputError
from deltasync_ros.wire import topics as T

# --- constants ---------------------------------------------------------------------------------
FORMAT = "deltasync-bag/1"
PROFILE = "ros2"
METADATA_NAME = "deltasync"
SUMMARY_METADATA_NAME = "deltasync.summary"
SCENARIO_ATTACHMENT = "scenario.yaml"
DESIGN_ATTACHMENT = "design.json"
MAGIC = b"\x89MCAP0\r\n"

JOINT_STATE = "sensor_msgs/msg/JointState"
FLOAT64 = "std_msgs/msg/Float64"
STRING = "std_msgs/msg/String"

SAMPLE_VECTORS = ("y", "xhat", "zeta")  # JointState at every t_k
SAMPLE_SCALARS = ("zeta_norm", "rho", "alpha", "czeta_tilde_norm")  # Float64 at every t_k
STEP_VECTORS = ("w",)  # JointState once per step k < steps
COLLABORATIVE_ONLY = ("xhat", "alpha", "czeta_tilde_norm")
SIGNAL_SOURCE = {"y": "outputs", "xhat": "outputs", "zeta": "telemetry", "zeta_norm": "telemetry",
                 "rho": "telemetry", "alpha": "telemetry", "czeta_tilde_norm": "telemetry"}
assert set(SAMPLE_VECTORS + STEP_VECTORS) == set(T.RECORDED_VECTORS)
assert set(SAMPLE_SCALARS) == set(T.RECORDED_SCALARS)

DEFAULT_CHUNK_SIM_S = 0.5
DEFAULT_CHUNK_BYTES = 8 << 20
DEFAULT_FLUSH_WALL_S = 1.0
RMW_DURATION_INFINITE = (9223372036, 854775807)

# .msg texts of ROS 2 Kilted (share/<pkg>/msg/<Type>.msg), keyed by the full type name.
MSG_TEXTS = {
    JOINT_STATE: """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "builtin_interfaces/msg/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9).
uint32 nanosec
""",
    FLOAT64: """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

float64 data
""",
    STRING: """\
# This was originally provided as an example message.
# It is deprecated as of Foxy
# It is recommended to create your own semantically meaningful message.
# However if you would like to continue using this please use the equivalent in example_msgs.

string data
""",
}
# RIHS01 type hashes (share/<pkg>/msg/<Type>.json, "type_hashes"), ROS 2 Kilted.
TYPE_HASHES = {
    JOINT_STATE: "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    FLOAT64: "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a",
    STRING: "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}

_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string"}


def _full_type(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def message_definition(type_name: str) -> str:
    """The ``ros2msg`` schema text of a type, built as rosbag2's LocalMessageDefinitionSource."""
    seen = set()

    def append(name: str, package: str) -> str:
        text = MSG_TEXTS[_full_type(name)]
        deps = set()
        for match in _MSG_FIELD_TYPE.finditer(text):
            dep = match.group(1)
            if dep in _PRIMITIVES:
                continue
            deps.add(dep if "/" in dep else f"{package}/{dep}")
        for dep in sorted(deps):
            if dep not in seen:
                seen.add(dep)
                text += "\n" + "=" * 80 + "\n" + f"MSG: {dep}\n" + append(dep, dep.split("/")[0])
        return text

    return append(type_name, type_name.split("/")[0])


def offered_qos_yaml(qos: dict) -> str:
    """``offered_qos_profiles`` for one publisher offering ``qos`` (a topics.QOS_* dict)."""
    sec, nsec = RMW_DURATION_INFINITE
    duration = f"\n    sec: {sec}\n    nsec: {nsec}"
    return (f"- history: {qos['history']}\n  depth: {int(qos.get('depth', 0))}\n"
            f"  reliability: {qos['reliability']}\n  durability: {qos['durability']}\n"
            f"  deadline:{duration}\n  lifespan:{duration}\n  liveliness: automatic\n"
            f"  liveliness_lease_duration:{duration}\n  avoid_ros_namespace_conventions: false")


# --- CDR (XCDR1 little endian, as Fast CDR) ----------------------------------------------------
_ENCAPSULATION = b"\x00\x01\x00\x00"


class _CdrWriter:
    def __init__(self):
        self.buf = bytearray(_ENCAPSULATION)

    def align(self, size: int) -> None:
        self.buf += b"\x00" * (-(len(self.buf) - 4) % size)

    def u32(self, value: int) -> None:
        self.align(4)
        self.buf += struct.pack("<I", value)

    def i32(self, value: int) -> None:
        self.align(4)
        self.buf += struct.pack("<i", value)

    def f64(self, value: float) -> None:
        self.align(8)
        self.buf += struct.pack("<d", value)

    def string(self, text: str) -> None:
        data = text.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data + b"\x00"

    def strings(self, items) -> None:
        self.u32(len(items))
        for item in items:
            self.string(item)

    def f64_seq(self, values) -> int:
        """Writes a float64 sequence; returns the payload offset of its first element."""
        values = np.ascontiguousarray(values, dtype="<f8").ravel()
        self.u32(values.size)
        if values.size:
            self.align(8)
        start = len(self.buf)
        self.buf += values.tobytes()
        return start


def _split_ns(stamp_ns: int) -> tuple[int, int]:
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nsec


def _joint_state(stamp_ns: int, names, position, frame_id: str = "", velocity=(),
                 effort=()) -> tuple[bytes, int]:
    w = _CdrWriter()
    sec, nsec = _split_ns(stamp_ns)
    w.i32(sec)
    w.u32(nsec)
    w.string(frame_id)
    w.strings(list(names))
    values_at = w.f64_seq(position)
    w.f64_seq(velocity)
    w.f64_seq(effort)
    return bytes(w.buf), values_at


def encode_joint_state(stamp_ns: int, names, position, frame_id: str = "", velocity=(),
                       effort=()) -> bytes:
    """CDR of a sensor_msgs/msg/JointState (header.stamp from ``stamp_ns``)."""
    return _joint_state(stamp_ns, names, position, frame_id, velocity, effort)[0]


def encode_float64(value: float) -> bytes:
    """CDR of a std_msgs/msg/Float64."""
    w = _CdrWriter()
    w.f64(value)
    return bytes(w.buf)


def encode_string(text: str) -> bytes:
    """CDR of a std_msgs/msg/String."""
    w = _CdrWriter()
    w.string(text)
    return bytes(w.buf)


class _CdrReader:
    def __init__(self, data):
        data = bytes(data)
        if len(data) < 4 or data[:2] != b"\x00\x01":
            raise ValueError("not little-endian plain CDR")
        self.data, self.pos = data, 4

    def align(self, size: int) -> None:
        self.pos += -(self.pos - 4) % size

    def _unpack(self, fmt: str, size: int):
        self.align(size)
        (value,) = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return value

    def u32(self) -> int:
        return self._unpack("<I", 4)

    def i32(self) -> int:
        return self._unpack("<i", 4)

    def f64(self) -> float:
        return self._unpack("<d", 8)

    def string(self) -> str:
        size = self.u32()
        if size < 1 or self.pos + size > len(self.data) or self.data[self.pos + size - 1] != 0:
            raise ValueError("bad CDR string")
        text = self.data[self.pos : self.pos + size - 1].decode("utf-8")
        self.pos += size
        return text

    def f64_seq(self) -> tuple[np.ndarray, int]:
        count = self.u32()
        if count:
            self.align(8)
        start = self.pos
        if start + 8 * count > len(self.data):
            raise ValueError("float64 sequence runs past the message")
        values = np.frombuffer(self.data, "<f8", count, start).copy()
        self.pos += 8 * count
        return values, start


def _decode_joint_state(data) -> tuple[dict, int]:
    r = _CdrReader(data)
    sec = r.i32()
    nsec = r.u32()
    frame_id = r.string()
    names = [r.string() for _ in range(r.u32())]
    position, values_at = r.f64_seq()
    velocity, _ = r.f64_seq()
    effort, _ = r.f64_seq()
    msg = {"stamp_ns": sec * 1_000_000_000 + nsec, "frame_id": frame_id, "name": names,
           "position": position, "velocity": velocity, "effort": effort}
    return msg, values_at


def decode_joint_state(data) -> dict:
    """A sensor_msgs/msg/JointState from CDR (stamp_ns, frame_id, name, position, velocity,
    effort)."""
    return _decode_joint_state(data)[0]


def decode_float64(data) -> float:
    """A std_msgs/msg/Float64 from CDR."""
    return _CdrReader(data).f64()


def decode_string(data) -> str:
    """A std_msgs/msg/String from CDR."""
    return _CdrReader(data).string()


# --- MCAP records ------------------------------------------------------------------------------
def _s(text: str) -> bytes:
    data = text.encode("utf-8")
    return struct.pack("<I", len(data)) + data


def _smap(items: dict) -> bytes:
    body = b"".join(_s(k) + _s(v) for k, v in items.items())
    return struct.pack("<I", len(body)) + body


def _rec(opcode: int, content: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(content)) + content


_MSG_HEAD_SIZE = 31  # opcode, length, channel id, sequence, log_time, publish_time
_EVENTS_MARK = 1000  # chan_signal of the events channel (signals are 0..7)

_INDEX_ENTRY = np.dtype([("time", "<u8"), ("offset", "<u8")])
_CHANNEL_OFFSET = np.dtype({"names": ["chan", "offset"], "formats": ["<u2", "<u8"],
                            "offsets": [0, 2], "itemsize": 10})


def _compressor(name: str | None):
    if name in (None, "zstd"):
        try:
            import zstandard

            # level -1: measured ~850 MB/s at ratio ~6.7 on our chunks (level 1: ~400 MB/s)
            return "zstd", zstandard.ZstdCompressor(level=-1).compress
        except ImportError:
            if name == "zstd":
                raise
    if name in (None, "lz4"):
        try:
            import lz4.frame

            return "lz4", lz4.frame.compress
        except ImportError:
            if name == "lz4":
                raise
    return "", None


class _Block:
    """Byte template of one signal's messages for all N agents (one structured row each)."""

    def __init__(self, name: str, channels: np.ndarray, payload: bytes, values_at: int,
                 width: int):
        self.name = name
        self.channels = channels
        size = _MSG_HEAD_SIZE + len(payload)
        self.stride = size
        # the per-step fields: sequence + log_time + publish_time (bytes 11..31, one field),
        # header.stamp (payload bytes 4..12, JointState only) and the values
        names, formats, offsets = ["chan", "times"], ["<u2", ("u1", (20,))], [9, 11]
        if width:
            names.append("stamp")
            formats.append(("u1", (8,)))
            offsets.append(_MSG_HEAD_SIZE + 4)
        names.append("val")
        formats.append(("<f8", (max(width, 1),)))
        offsets.append(_MSG_HEAD_SIZE + values_at)
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                          "itemsize": size})
        head = struct.pack("<BQHIQQ", 5, size - 9, 0, 0, 0, 0)
        # the rows are built in place in the chunk buffer from this template (numpy copies of
        # dtypes with gaps do not keep the gap bytes, so the template is plain bytes)
        template = np.frombuffer(bytearray((head + payload) * len(channels)), dtype=dtype)
        template["chan"] = channels
        self.dtype = dtype
        self.template = template.tobytes()
        self.nbytes = len(self.template)
        self.stamped = bool(width)
        self.width = max(width, 1)
        self.row_offsets = np.arange(len(channels), dtype=np.uint64) * np.uint64(size)

    def build_into(self, buf: bytearray, at: int, k: int, ns: int, values) -> None:
        """Write the N records of step k at ``buf[at : at + nbytes]``."""
        buf[at : at + self.nbytes] = self.template
        rows = np.frombuffer(buf, self.dtype, len(self.channels), at)
        rows["times"] = np.frombuffer(struct.pack("<IQQ", k & 0xFFFFFFFF, ns, ns), np.uint8)
        if self.stamped:
            rows["stamp"] = np.frombuffer(struct.pack("<iI", *_split_ns(ns)), np.uint8)
        rows["val"] = np.reshape(values, (len(self.channels), self.width))


def _git_revision() -> str:
    folder = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", folder, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=2.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", rev) else "unknown"


def _clean_json(value):
    if isinstance(value, dict):
        return {str(k): _clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean_json(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def dumps_json(value) -> str:
    """Strict JSON (NaN/inf as null, numpy scalars as numbers)."""
    return json.dumps(_clean_json(value), allow_nan=False)


def horizon_steps(t_final: float, dt: float) -> int:
    """Steps of a horizon, as the engines count them: max(1, round(t_final / dt))."""
    return max(1, int(round(t_final / dt)))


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
            return _disturbance_labels(self.nodes_per_step, self.q)
        if signal_name in ("y", "zeta"):
            return T.component_labels(signal_name, self.p)
        if signal_name == "xhat":
            return T.component_labels("xhat", self.n)
        return None


def _own_disturbance_labels(nodes: int, q: int) -> list:
    return [f"w{c}@{j}" for j in range(int(nodes)) for c in range(1, int(q) + 1)]


# topics.disturbance_labels is the source of truth (same layout); the fallback keeps the core
# importable with a topics.py that predates it
_disturbance_labels = getattr(T, "disturbance_labels", _own_disturbance_labels)

_LIVE_WRITERS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _finish_live_writers() -> None:  # pragma: no cover - runs at interpreter exit
    for writer in list(_LIVE_WRITERS):
        try:
            writer.close(None, "interrupted", "the process exited without closing the bag")
        except Exception:
            pass


class BagWriter:
    """The run recorder: a sink for the engines' ``sample`` and ``disturbance`` calls.

    Use ``BagWriter.for_run(path, scenario, design, engine=...)``; call ``close`` (or
    ``close_with``) in a ``finally``. See the module docstring for the format.
    """

    def __init__(self, path, layout: BagLayout, *, metadata: dict, attachments=(),
                 chunk_sim_s: float = DEFAULT_CHUNK_SIM_S, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 flush_wall_s: float = DEFAULT_FLUSH_WALL_S, compression: str | None = None):
        self.path = os.fspath(path)
        self.layout = layout
        self.dt = float(layout.dt)
        self.chunk_sim_s, self.chunk_bytes = float(chunk_sim_s), int(chunk_bytes)
        self.flush_wall_s = float(flush_wall_s)
        self.compression, self._compress = _compressor(compression)
        n_signals = len(layout.signals)
        if layout.n_agents * n_signals + 1 > 65535:
            raise InputError(f"N = {layout.n_agents}: too many agents for one bag "
                             f"({n_signals} channels per agent, at most 65535 channels)")
        self.closed = False
        self.status = None
        self._lock = threading.RLock()
        self._signal_handlers = None
        self._fh = open(self.path, "wb")
        try:
            with _critical():
                self._open(metadata, attachments)
        except BaseException:
            self._fh.close()
            raise
        _LIVE_WRITERS.add(self)

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def for_run(cls, path, scenario, design, *, engine: str, t_final: float | None = None,
                handle_signals: bool = False, extra_metadata: dict | None = None,
                **options) -> BagWriter:
        """A writer for one run of ``scenario`` with ``design``.

        Parameters
        ----------
        path : path-like
            The .mcap file (overwritten).
        engine : str
            "lockstep", "ros2", ...: metadata only.
        t_final : float, optional
            The horizon override of the run (as given to the engine).
        handle_signals : bool
            ``install_signal_handlers()`` (main thread only).
        extra_metadata : dict, optional
            More string entries of the "deltasync" metadata record (e.g. run_id).
        **options
            chunk_sim_s, chunk_bytes, flush_wall_s, compression.
        """
        sim = scenario.simulation
        horizon = sim.t_final if t_final is None else float(t_final)
        steps = horizon_steps(horizon, sim.dt)
        model = scenario.model
        layout = BagLayout(n_agents=int(scenario.n_agents), protocol=design.kind, p=int(model.p),
                           n=int(model.n), q=int(model.q), nodes_per_step=2 * sim.substeps + 1,
                           dt=float(sim.dt))
        metadata = {
            "format": FORMAT,
            "scenario": scenario.name,
            "scenario_source": scenario.source or "",
            "N": str(layout.n_agents),
            "protocol": design.kind,
            "d": repr(float(design.d)),
            "delta": repr(float(design.delta)),
            "dt": repr(float(sim.dt)),
            "substeps": str(sim.substeps),
            "seed": str(sim.seed),
            "t_final": repr(float(steps * sim.dt)),
            "steps": str(steps),
            "p": str(layout.p),
            "n": str(layout.n),
            "q": str(layout.q),
            "nodes_per_step": str(layout.nodes_per_step),
            "engine": str(engine),
            "version": __version__,
            "git_revision": _git_revision(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        for key, value in (extra_metadata or {}).items():
            metadata[str(key)] = str(value)
        attachments = [
            (SCENARIO_ATTACHMENT, "application/yaml", (scenario.text or "").encode("utf-8")),
            (DESIGN_ATTACHMENT, "application/json",
             json.dumps(_clean_json(design.to_json()), indent=2, allow_nan=False).encode()),
        ]
        writer = cls(path, layout, metadata=metadata, attachments=attachments, **options)
        if handle_signals:
            writer.install_signal_handlers()
        return writer

    def _write(self, data) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def _open(self, metadata: dict, attachments) -> None:
        layout = self.layout
        self._pos = 0
        self._write(MAGIC)
        self._write(_rec(0x01, _s(PROFILE) + _s(f"deltasync_ros/{__version__}")))
        # identity first: a file cut anywhere after these still says what it is
        self._metadata_index = []
        self._attachment_index = []
        self._add_metadata(METADATA_NAME, metadata)
        created = time.time_ns()
        for name, media_type, data in attachments:
            self._add_attachment(name, media_type, data, created)
        self._schemas = {}
        self._schema_records = []
        for type_name in (JOINT_STATE, FLOAT64, STRING):
            sid = len(self._schemas) + 1
            text = message_definition(type_name).encode("utf-8")
            record = _rec(0x03, struct.pack("<H", sid) + _s(type_name) + _s("ros2msg")
                          + struct.pack("<I", len(text)) + text)
            self._schemas[type_name] = sid
            self._schema_records.append(record)
            self._write(record)
        self._channel_records = []
        self.topics = {}  # topic -> channel id
        qos = offered_qos_yaml(T.QOS_EXCHANGE)
        self._blocks = {}
        names = {"offered_qos_profiles": qos}
        for signal_name in layout.signals:
            type_name = FLOAT64 if signal_name in SAMPLE_SCALARS else JOINT_STATE
            ids = []
            for agent in range(1, layout.n_agents + 1):
                ids.append(self._add_channel(T.recorded_topic(agent, signal_name), type_name,
                                             names))
            labels = layout.labels(signal_name)
            channels = np.array(ids, dtype=np.uint16)
            if labels is None:
                self._blocks[signal_name] = _Block(signal_name, channels, encode_float64(0.0), 4,
                                                  0)
            else:
                payload, values_at = _joint_state(0, labels, np.zeros(len(labels)))
                self._blocks[signal_name] = _Block(signal_name, channels, payload, values_at,
                                                  len(labels))
        self._events_channel = self._add_channel(T.EVENTS_TOPIC, STRING, names)
        self._fh.flush()
        # chunk state
        # the open chunk: records built in place in one growing buffer
        self._buf = bytearray(min(self.chunk_bytes, 1 << 20) + (64 << 10))
        self._used = 0
        self._index_parts = {}  # signal -> (block offsets in the chunk, stamps)
        self._event_index = []  # (stamp, offset in the chunk) of the events
        self._chunk_t0 = self._chunk_start = self._chunk_end = None
        self._chunk_wall0 = time.monotonic()
        self._chunk_indexes = []
        self._counts = np.zeros(len(self._channel_records) + 1, dtype=np.uint64)
        self._message_start = self._message_end = None
        self._chunk_count = 0
        self._event_seq = 0
        self.last_k, self.last_ns, self.last_w_k = -1, 0, -1
        self.messages = 0
        self.event(0.0, "start", engine=metadata.get("engine"), N=layout.n_agents,
                   protocol=layout.protocol)

    def _add_channel(self, topic: str, type_name: str, meta: dict) -> int:
        cid = len(self._channel_records) + 1
        meta = dict(meta, topic_type_hash=TYPE_HASHES[type_name])
        record = _rec(0x04, struct.pack("<HH", cid, self._schemas[type_name]) + _s(topic)
                      + _s("cdr") + _smap(meta))
        self._channel_records.append(record)
        self.topics[topic] = cid
        self._write(record)
        return cid

    def _add_metadata(self, name: str, data: dict) -> None:
        start = self._pos
        record = _rec(0x0C, _s(name) + _smap({str(k): str(v) for k, v in data.items()}))
        self._write(record)
        self._metadata_index.append(_rec(0x0D, struct.pack("<QQ", start, len(record)) + _s(name)))

    def _add_attachment(self, name: str, media_type: str, data: bytes, created: int) -> None:
        start = self._pos
        content = (struct.pack("<QQ", 0, created) + _s(name) + _s(media_type)
                   + struct.pack("<Q", len(data)) + data)
        record = _rec(0x09, content + struct.pack("<I", zlib.crc32(content)))
        self._write(record)
        self._attachment_index.append(_rec(0x0A, struct.pack("<QQQQQ", start, len(record), 0,
                                                             created, len(data))
                                           + _s(name) + _s(media_type)))
        self._fh.flush()

    # -- signals --------------------------------------------------------------------------
    def install_signal_handlers(self) -> BagWriter:
        """SIGINT and SIGTERM raise KeyboardInterrupt, so that ``finally: close`` runs; one that
        arrives while the writer is writing is held until the file is consistent again.

        Only in the main thread (elsewhere a no-op); ``close`` restores the old handlers.
        """
        if threading.current_thread() is not threading.main_thread():
            return self
        if self._signal_handlers is None:
            self._signal_handlers = {}
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._signal_handlers[signum] = signal.getsignal(signum)
                signal.signal(signum, _interrupt)
        return self

    def _restore_signal_handlers(self) -> None:
        if self._signal_handlers and threading.current_thread() is threading.main_thread():
            for signum, handler in self._signal_handlers.items():
                signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
        self._signal_handlers = None

    # -- the sink interface ---------------------------------------------------------------
    def _check_open(self) -> None:
        if self.closed:
            raise ValueError(f"{self.path}: the bag is closed")

    def _stamp(self, k: int) -> int:
        return int(round((int(k) * self.dt) * 1e9))

    def _reserve(self, size: int) -> int:
        at = self._used
        if at + size > len(self._buf):
            self._buf.extend(bytes(max(size, len(self._buf))))
        self._used = at + size
        return at

    def _append(self, block: _Block, k: int, ns: int, values) -> None:
        at = self._reserve(block.nbytes)
        try:
            block.build_into(self._buf, at, k, ns, values)
        except BaseException:
            self._used = at
            raise
        bases, stamps = self._index_parts.setdefault(block.name, ([], []))
        bases.append(at)
        stamps.append(ns)
        self.messages += len(block.channels)

    def _note_times(self, ns: int) -> None:
        if self._chunk_start is None:
            self._chunk_start = self._chunk_end = ns
        else:
            self._chunk_start = min(self._chunk_start, ns)
            self._chunk_end = max(self._chunk_end, ns)

    def _maybe_flush(self, t: float) -> None:
        if not self._used:
            return
        if (self._used >= self.chunk_bytes
                or (self._chunk_t0 is not None and t - self._chunk_t0 >= self.chunk_sim_s - 1e-9)
                or time.monotonic() - self._chunk_wall0 >= self.flush_wall_s):
            self.flush()

    def sample(self, k: int, t: float, outputs: dict, telemetry: dict) -> None:
        """Record the samples of all agents at t_k (the engines' sink call)."""
        with self._lock, _critical():
            self._check_open()
            self._maybe_flush(t)
            ns = self._stamp(k)
            if self._chunk_t0 is None:
                self._chunk_t0 = t
            n_agents = self.layout.n_agents
            sources = {"outputs": outputs, "telemetry": telemetry}
            for name in self.layout.signals:
                if name in STEP_VECTORS:
                    continue
                try:
                    values = np.asarray(sources[SIGNAL_SOURCE[name]][name], dtype=np.float64)
                except KeyError:
                    where = SIGNAL_SOURCE[name]
                    raise ValueError(f"sample k={k}: no {name!r} in {where}") from None
                block = self._blocks[name]
                if values.size != n_agents * block.width:
                    want = (n_agents, block.width) if block.stamped else (n_agents,)
                    raise ValueError(f"sample k={k}: {name} has shape {values.shape}, "
                                     f"expected {want}")
                self._append(block, k, ns, values)
            self._note_times(ns)
            self.last_k, self.last_ns = int(k), ns

    def disturbance(self, k: int, times, w_nodes) -> None:
        """Record w_i at the RK4 nodes of step k (stamped t_k), for all agents."""
        with self._lock, _critical():
            self._check_open()
            block = self._blocks["w"]
            w = np.asarray(w_nodes, dtype=np.float64)
            if w.size != self.layout.n_agents * block.width:
                raise ValueError(f"disturbance k={k}: w_nodes has shape {w.shape}, expected "
                                 f"({self.layout.n_agents}, {self.layout.nodes_per_step}, "
                                 f"{self.layout.q})")
            ns = self._stamp(k)
            self._append(block, k, ns, w)
            self._note_times(ns)
            self.last_w_k = int(k)

    def event(self, t: float, kind: str, **fields) -> None:
        """Record an event (JSON on /deltasync/events: t, kind, fields) and flush it."""
        with self._lock, _critical():
            self._check_open()
            self._event_record(t, kind, fields)
            self.flush()

    def _event_record(self, t: float, kind: str, fields: dict) -> None:
        ns = int(round(float(t) * 1e9))
        payload = encode_string(dumps_json({"t": float(t), "kind": str(kind), **fields}))
        cid = self._events_channel
        self._event_seq += 1
        record = _rec(0x05, struct.pack("<HIQQ", cid, self._event_seq & 0xFFFFFFFF, ns, ns)
                      + payload)
        at = self._reserve(len(record))
        self._buf[at : at + len(record)] = record
        self._event_index.append((ns, at))
        self.messages += 1
        self._note_times(ns)

    def poll(self) -> None:
        """Flush the open chunk if it is older than ``flush_wall_s`` (call it from a timer while
        a run may stall, so that a kill during the stall loses at most that much)."""
        with self._lock, _critical():
            if not self.closed and self._used and \
                    time.monotonic() - self._chunk_wall0 >= self.flush_wall_s:
                self.flush()

    # -- chunks ---------------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk, write it with its message indexes and flush the file."""
        with self._lock, _critical():
            if self._used:
                self._write_chunk()
            self._fh.flush()
            self._chunk_t0 = None
            self._chunk_wall0 = time.monotonic()

    def _write_chunk(self) -> None:
        with memoryview(self._buf) as view:
            self._write_chunk_from(view[: self._used])

    def _write_chunk_from(self, data: memoryview) -> None:
        crc = zlib.crc32(data)
        packed = self._compress(data) if self._compress is not None else data
        if self._compress is not None and len(packed) >= len(data):
            packed, compression = data, ""
        else:
            compression = self.compression
        start, end = self._chunk_start, self._chunk_end
        head = struct.pack("<QQQI", start, end, len(data), crc) + _s(compression) \
            + struct.pack("<Q", len(packed))
        chunk_offset = self._pos
        self._write(struct.pack("<BQ", 0x06, len(head) + len(packed)) + head)
        self._write(packed)
        chunk_length = self._pos - chunk_offset
        # message indexes: one per channel, its entries in time order. Every channel of a signal
        # has one message per block of that signal, so each signal's indexes form one array.
        index_start = self._pos
        refs = []
        for name, (bases, stamps) in self._index_parts.items():
            block = self._blocks[name]
            count = len(bases)
            size = 15 + 16 * count
            dtype = np.dtype({"names": ["op", "len", "chan", "size", "entries"],
                              "formats": ["u1", "<u8", "<u2", "<u4", (_INDEX_ENTRY, (count,))],
                              "offsets": [0, 1, 9, 11, 15], "itemsize": size})
            records = np.empty(len(block.channels), dtype)
            records["op"], records["len"], records["size"] = 0x07, size - 9, 16 * count
            records["chan"] = block.channels
            entries = records["entries"]
            entries["time"] = np.asarray(stamps, np.uint64)[None, :]
            entries["offset"] = np.asarray(bases, np.uint64)[None, :] + block.row_offsets[:, None]
            refs.append((block.channels, self._pos + np.arange(len(block.channels)) * size))
            self._write(records.tobytes())
            self._counts[block.channels] += np.uint64(count)
        if self._event_index:
            cid = self._events_channel
            entries = np.array(self._event_index, np.uint64).tobytes()
            refs.append((np.array([cid], np.uint16), np.array([self._pos])))
            self._write(_rec(0x07, struct.pack("<HI", cid, len(entries)) + entries))
            self._counts[cid] += np.uint64(len(self._event_index))
        chans = np.concatenate([c for c, _ in refs]) if refs else np.empty(0, np.uint16)
        where = np.concatenate([o for _, o in refs]) if refs else np.empty(0, np.int64)
        refs = np.empty(len(chans), _CHANNEL_OFFSET)
        refs["chan"], refs["offset"] = chans, where
        self._chunk_indexes.append(
            struct.pack("<QQQQ", start, end, chunk_offset, chunk_length)
            + struct.pack("<I", 10 * len(chans)) + refs.tobytes()
            + struct.pack("<Q", self._pos - index_start) + _s(compression)
            + struct.pack("<QQ", len(packed), len(data)))
        self._message_start = start if self._message_start is None else min(self._message_start,
                                                                             start)
        self._message_end = end if self._message_end is None else max(self._message_end, end)
        self._chunk_count += 1
        self._used, self._index_parts, self._event_index = 0, {}, []
        self._chunk_start = self._chunk_end = None

    # -- close ----------------------------------------------------------------------------
    def close(self, summary: dict | None = None, status: str = "ok",
              reason: str | None = None) -> None:
        """Finish the bag: stop event, "deltasync.summary" metadata, MCAP summary and footer.

        Idempotent: later calls do nothing. ``status`` is "ok", "failed" or "interrupted".
        """
        with self._lock, _critical():
            if self.closed:
                return
            self.closed = True
            _LIVE_WRITERS.discard(self)
            try:
                self._finish(summary, status, reason)
            finally:
                self._fh.close()
                self._restore_signal_handlers()

    def _finish(self, summary, status, reason) -> None:
        self.status = status
        self._event_record(max(self.last_k, 0) * self.dt, "stop",
                           {"status": status, "reason": reason, "last_step": self.last_k})
        if self._used:
            self._write_chunk()
        self._add_metadata(SUMMARY_METADATA_NAME, {
            "status": status, "reason": reason or "",
            "summary": dumps_json(summary) if summary is not None else "null",
            "last_step": str(self.last_k), "messages": str(self.messages),
            "closed_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })
        self._write(_rec(0x0F, struct.pack("<I", 0)))
        summary_start = self._pos
        groups = []
        body = bytearray()

        def group(opcode: int, records) -> None:
            start = summary_start + len(body)
            for record in records:
                body.extend(record)
            if summary_start + len(body) > start:
                groups.append((opcode, start, summary_start + len(body) - start))

        group(0x03, self._schema_records)
        group(0x04, self._channel_records)
        nonzero = np.flatnonzero(self._counts)
        counts = np.empty(len(nonzero), _CHANNEL_OFFSET)
        counts["chan"], counts["offset"] = nonzero, self._counts[nonzero]
        stats = struct.pack("<QHIIIIQQ", int(self._counts.sum()), len(self._schema_records),
                            len(self._channel_records), len(self._attachment_index),
                            len(self._metadata_index), self._chunk_count,
                            self._message_start or 0, self._message_end or 0)
        stats += struct.pack("<I", 10 * len(counts)) + counts.tobytes()
        group(0x0B, [_rec(0x0B, stats)])
        group(0x08, [_rec(0x08, c) for c in self._chunk_indexes])
        group(0x0A, self._attachment_index)
        group(0x0D, self._metadata_index)
        offsets_start = summary_start + len(body)
        for opcode, start, length in groups:
            body.extend(_rec(0x0E, struct.pack("<BQQ", opcode, start, length)))
        footer_head = struct.pack("<BQQQ", 0x02, 20, summary_start, offsets_start)
        crc = zlib.crc32(bytes(body) + footer_head)
        self._write(bytes(body))
        self._write(footer_head + struct.pack("<I", crc))
        self._write(MAGIC)
        self._fh.flush()

    def close_with(self, result=None) -> None:
        """Close from a RunResult: "ok", or "failed" with its failure; None means the run did not
        return: "interrupted" on KeyboardInterrupt/SystemExit in flight, else "failed"."""
        if result is None:
            exc = sys.exc_info()[1]
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                self.close(None, "interrupted", "interrupted (SIGINT/SIGTERM)")
            elif exc is not None:
                self.close(None, "failed", f"{type(exc).__name__}: {exc}")
            else:
                self.close(None, "failed", "the run returned no result")
        elif getattr(result, "failure", None) is not None:
            self.close(result.summary, "failed", str(result.failure))
        else:
            self.close(result.summary, "ok")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(None, "ok")
        elif issubclass(exc_type, (KeyboardInterrupt, SystemExit)):
            self.close(None, "interrupted", "interrupted")
        else:
            self.close(None, "failed", f"{exc_type.__name__}: {exc}")


_DEFER = {"depth": 0, "pending": None}


def _interrupt(signum, frame):
    """SIGINT/SIGTERM handler: KeyboardInterrupt, deferred while a writer is writing."""
    if _DEFER["depth"]:
        _DEFER["pending"] = signum
        return
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def _critical():
    """A section the signal handler does not interrupt (file and buffer stay consistent)."""
    _DEFER["depth"] += 1
    try:
        yield
    finally:
        _DEFER["depth"] -= 1
        if not _DEFER["depth"] and _DEFER["pending"] is not None:
            signum, _DEFER["pending"] = _DEFER["pending"], None
            raise KeyboardInterrupt(f"signal {signum}")


# --- reading ------------------------------------------------------------------------------------
@dataclass
class SignalData:
    """One recorded signal for all agents, indexed by step: values[k, i-1] (NaN where missing)."""

    name: str
    msg_type: str
    labels: list | None
    t: np.ndarray  # (S,) = k dt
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
    def complete_t(self) -> float:
        return max(self.complete_step, 0) * self.dt

    @property
    def consistent(self) -> bool:
        return not self.problems and self.complete_step >= 0

    @property
    def scenario_text(self) -> str:
        return self.attachments.get(SCENARIO_ATTACHMENT, b"").decode("utf-8")

    def arrays(self) -> dict:
        """Plot arrays over the complete prefix: t (K+1,), zeta_norm/rho/alpha/... (K+1, N)."""
        K = self.complete_step
        out = {"t": np.arange(K + 1) * self.dt}
        for name in ("zeta_norm", "rho", "alpha", "czeta_tilde_norm"):
            data = self.signals.get(name)
            out[name] = None if data is None else data.values[: K + 1]
        for name in ("zeta", "y", "xhat"):
            data = self.signals.get(name)
            out[name] = None if data is None else data.values[: K + 1]
        return out


def _not_ours(path: str, why: str) -> InputError:
    return InputError(f"{path}: not a deltasync bag ({why})")


def _stream_reader_class():
    from mcap.stream_reader import StreamReader

    if not hasattr(StreamReader, "_read_record"):  # pragma: no cover - other mcap versions
        return StreamReader

    class _SalvageReader(StreamReader):
        """StreamReader that skips (unparsed) the index records a salvage scan does not use."""

        SKIP = (0x07, 0x08, 0x0A, 0x0D, 0x0E)

        def _read_record(self, opcode, length):
            if opcode in self.SKIP:
                self._stream.read(length)
                return None
            return super()._read_record(opcode, length)

    return _SalvageReader


def _gather(a: np.ndarray, at: np.ndarray, size: int, dtype: str) -> np.ndarray:
    return a[at[:, None] + np.arange(size)].view(dtype).ravel()


def _walk(buf: bytes, hint: dict | None = None) -> tuple[list, list]:
    """The records of a chunk: runs (start, count, size) of equally long message records (one
    signal for all agents), found with numpy, and the other records as (opcode, content).

    ``hint`` maps a record size to the length of its last run (the next probe). Raises
    ValueError when the records do not tile the buffer.
    """
    a = np.frombuffer(buf, np.uint8)
    size = len(buf)
    hint = {} if hint is None else hint
    runs, others = [], []
    pos = 0
    while pos < size:
        if pos + 9 > size:
            raise ValueError("truncated record header in chunk")
        op = buf[pos]
        (length,) = struct.unpack_from("<Q", buf, pos + 1)
        stride = 9 + length
        if pos + stride > size:
            raise ValueError("record runs past the end of its chunk")
        if op != 0x05:
            others.append((op, buf[pos + 9 : pos + stride]))
            pos += stride
            continue
        count, probe = 1, hint.get(stride, 16)
        while True:
            nxt = pos + count * stride
            avail = (size - nxt) // stride
            if avail <= 0:
                break
            m = min(probe, avail)
            at = nxt + stride * np.arange(m)
            ok = (a[at] == 5) & (_gather(a, at + 1, 8, "<u8") == length)
            if ok.all():
                count += m
                probe *= 4
            else:
                count += int(np.argmin(ok))
                break
        hint[stride] = count
        runs.append((pos, count, stride))
        pos += count * stride
    return runs, others


class _Collector:
    """Per-signal pieces (k, agent, values) gathered while scanning; assembled at the end."""

    def __init__(self, path: str):
        self.path = path
        self.channels = {}  # id -> (topic, schema id)
        self.schemas = {}  # id -> name
        self.topic_map = {}  # topic -> (signal, agent index) for our topics
        self.chan_signal = np.full(65536, -1, np.int64)
        self.chan_agent = np.full(65536, -1, np.int64)
        self.signal_names = []
        self.pieces = {}  # signal -> list of (k, agent, values, bad)
        self.labels = {}
        self.events = []
        self.counts = {}  # channel id -> messages
        self.problems = []
        self.dt = None
        self.n_agents = 0
        self.expected_labels = {}

    def set_layout(self, metadata: dict) -> None:
        try:
            n_agents = int(metadata["N"])
            protocol = metadata["protocol"]
            self.dt = float(metadata["dt"])
        except (KeyError, ValueError):
            return  # read_bag refuses such metadata
        signals = [s for s in SAMPLE_VECTORS + SAMPLE_SCALARS + STEP_VECTORS
                   if protocol == "collaborative" or s not in COLLABORATIVE_ONLY]
        self.signal_names = signals
        self.n_agents = n_agents
        self.expected_labels = {}
        try:
            layout = BagLayout(n_agents, protocol, int(metadata["p"]), int(metadata["n"]),
                               int(metadata["q"]), int(metadata["nodes_per_step"]), self.dt)
            self.expected_labels = {s: layout.labels(s) for s in signals}
        except (KeyError, ValueError):
            pass
        for si, name in enumerate(signals):
            for agent in range(1, n_agents + 1):
                self.topic_map[T.recorded_topic(agent, name)] = (si, agent - 1)
            self.pieces[name] = []
        for cid, (topic, _) in self.channels.items():
            self._map(cid, topic)

    def _map(self, cid: int, topic: str) -> None:
        if topic in self.topic_map:
            si, agent = self.topic_map[topic]
            self.chan_signal[cid], self.chan_agent[cid] = si, agent
        elif topic == T.EVENTS_TOPIC:
            self.chan_signal[cid] = _EVENTS_MARK

    def add_channel(self, cid: int, topic: str, schema_id: int) -> None:
        if cid in self.channels:
            return
        self.channels[cid] = (topic, schema_id)
        if self.signal_names:
            self._map(cid, topic)

    def problem(self, text: str) -> None:
        if len(self.problems) < 50:
            self.problems.append(text)

    def steps_of(self, ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ns = np.asarray(ns, np.int64)
        k = np.rint(ns / (self.dt * 1e9)).astype(np.int64)
        exact = np.rint((k * self.dt) * 1e9).astype(np.int64) == ns
        return k, exact

    def add_messages(self, buf: bytes, runs: list, events_only: bool = False) -> None:
        """Decode the message runs of one chunk (see ``_walk``)."""
        by_size = {}
        for start, count, size in runs:
            by_size.setdefault(size, []).append(
                np.frombuffer(buf, np.uint8, count * size, start).reshape(count, size))
        for views in by_size.values():
            rows = views[0] if len(views) == 1 else np.concatenate(views)
            chans = rows[:, 9:11].copy().view("<u2").ravel().astype(np.int64)
            log = rows[:, 15:23].copy().view("<u8").ravel().astype(np.int64)
            for cid, count in zip(*np.unique(chans, return_counts=True), strict=True):
                self.counts[int(cid)] = self.counts.get(int(cid), 0) + int(count)
            sig = self.chan_signal[chans]
            kinds = np.unique(sig)
            for si in kinds:
                if si < 0 or (events_only and si != _EVENTS_MARK):
                    continue
                if len(kinds) == 1:
                    sub, sub_log, sub_chans = rows, log, chans
                else:
                    sel = np.flatnonzero(sig == si)
                    sub, sub_log, sub_chans = rows[sel], log[sel], chans[sel]
                if si == _EVENTS_MARK:
                    for row, ns in zip(sub, sub_log, strict=True):
                        self._event(row[_MSG_HEAD_SIZE:].tobytes(), int(ns))
                else:
                    self._decode_rows(self.signal_names[si], sub, sub_log,
                                      self.chan_agent[sub_chans])

    def _event(self, payload: bytes, log_ns: int) -> None:
        try:
            event = json.loads(decode_string(payload))
            if not isinstance(event, dict):
                raise ValueError("not a JSON object")
        except (ValueError, UnicodeDecodeError, struct.error) as exc:
            self.problem(f"{T.EVENTS_TOPIC}: undecodable event at {log_ns} ns ({exc})")
            return
        self.events.append(event)

    def _decode_rows(self, name, rows, log, agents) -> None:
        """Messages of one signal with equally long records: rows (m, record size) of bytes.

        The first message is decoded in full; every row whose bytes outside the record header,
        the stamp and the values equal the first one's shares its layout and is decoded with
        numpy; the others are decoded one by one.
        """
        scalar = name in SAMPLE_SCALARS
        stride = rows.shape[1]
        first = rows[0, _MSG_HEAD_SIZE:].tobytes()
        try:
            if scalar:
                decode_float64(first)
                values_at, width = 4, 1
            else:
                msg, values_at = _decode_joint_state(first)
                width = len(msg["position"])
                self.labels.setdefault(name, msg["name"])
        except (ValueError, UnicodeDecodeError, struct.error):
            return self._decode_slow(name, rows, log, agents)
        start = _MSG_HEAD_SIZE + values_at
        stop = start + 8 * width
        head = _MSG_HEAD_SIZE + (4 if scalar else 12)
        same = np.ones(len(rows), bool)
        for lo, hi in ((0, 9), (_MSG_HEAD_SIZE, _MSG_HEAD_SIZE + 4), (head, start),
                       (stop, stride)):
            if hi > lo:
                same &= (rows[:, lo:hi] == rows[0, lo:hi]).all(axis=1)
        if not same.all():
            odd = np.flatnonzero(~same)
            self._decode_slow(name, rows[odd], log[odd], agents[odd])
            keep = np.flatnonzero(same)
            rows, log, agents = rows[keep], log[keep], agents[keep]
        values = rows[:, start:stop].copy().view("<f8")
        bad = np.zeros(len(rows), bool)
        if not scalar:
            sec = rows[:, _MSG_HEAD_SIZE + 4 : _MSG_HEAD_SIZE + 8].copy().view("<i4").ravel()
            nsec = rows[:, _MSG_HEAD_SIZE + 8 : _MSG_HEAD_SIZE + 12].copy().view("<u4").ravel()
            bad = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64) != log
        self._add(name, log, agents, values.ravel() if scalar else values, bad, width)

    def _decode_slow(self, name, rows, log, agents) -> None:
        values, keep, bad = [], [], []
        for j, row in enumerate(rows):
            payload = row[_MSG_HEAD_SIZE:].tobytes()
            try:
                if name in SAMPLE_SCALARS:
                    values.append(decode_float64(payload))
                    bad.append(False)
                else:
                    msg = decode_joint_state(payload)
                    values.append(msg["position"])
                    bad.append(msg["stamp_ns"] != log[j])
                    self.labels.setdefault(name, msg["name"])
                keep.append(j)
            except (ValueError, UnicodeDecodeError, struct.error) as exc:
                self.problem(f"{name}: undecodable message at {int(log[j])} ns ({exc})")
        if not keep:
            return
        keep = np.array(keep)
        if name in SAMPLE_SCALARS:
            self._add(name, log[keep], agents[keep], np.array(values), np.array(bad), 1)
            return
        widths = {len(v) for v in values}
        if len(widths) != 1:
            self.problem(f"{name}: messages with {sorted(widths)} components")
            return
        self._add(name, log[keep], agents[keep], np.array(values), np.array(bad), widths.pop())

    def _add(self, name, log, agents, values, bad, width) -> None:
        k, exact = self.steps_of(log)
        unattributable = ~exact | bad
        if unattributable.any():
            first = int(np.flatnonzero(unattributable)[0])
            self.problem(f"{T.recorded_topic(int(agents[first]) + 1, name)}: "
                         f"{int(unattributable.sum())} message(s) whose stamp is not a sample "
                         f"time k dt (first at {int(log[first])} ns)")
            ok = ~unattributable
            k, agents, values = k[ok], agents[ok], values[ok]
        self.pieces[name].append((k, agents, values, width))

    def assemble(self) -> tuple[dict, int]:
        signals = {}
        n_agents, dt = self.n_agents, self.dt
        prefix = {}
        for name in self.signal_names:
            pieces = self.pieces[name]
            scalar = name in SAMPLE_SCALARS
            widths = {w for *_, w in pieces}
            if len(widths) > 1:
                self.problem(f"{name}: messages with {sorted(widths)} components")
            if name not in self.labels and self.expected_labels.get(name):
                self.labels[name] = self.expected_labels[name]
            width = max(widths) if widths else (1 if scalar else len(self.labels.get(name, [])))
            if pieces:
                k = np.concatenate([p[0] for p in pieces])
                agents = np.concatenate([p[1] for p in pieces])
                values = [p[2] for p in pieces if (scalar or p[3] == width)]
                if not scalar:
                    keep = np.concatenate([np.full(len(p[0]), p[3] == width) for p in pieces])
                    k, agents = k[keep], agents[keep]
                values = np.concatenate(values) if values else np.empty((0,) if scalar else
                                                                        (0, width))
            else:
                k = agents = np.empty(0, np.int64)
                values = np.empty((0,) if scalar else (0, width))
            negative = k < 0
            if negative.any():
                self.problem(f"{name}: {int(negative.sum())} message(s) stamped before t = 0")
                k, agents, values = k[~negative], agents[~negative], values[~negative]
            steps = int(k.max()) + 1 if len(k) else 0
            counts = np.zeros((steps, n_agents), np.int64)
            np.add.at(counts, (k, agents), 1)
            shape = (steps, n_agents) if scalar else (steps, n_agents, width)
            full = np.full(shape, np.nan)
            full[k, agents] = values
            if (counts > 1).any():
                kk, aa = np.argwhere(counts > 1)[0]
                self.problem(f"{T.recorded_topic(int(aa) + 1, name)}: duplicated samples "
                             f"({int((counts > 1).sum())}, first at step {int(kk)})")
            if len(k) > 1:
                order = np.lexsort((np.arange(len(k)), agents))
                back = (np.diff(k[order]) < 0) & (np.diff(agents[order]) == 0)
                if back.any():
                    j = order[int(np.flatnonzero(back)[0]) + 1]
                    self.problem(f"{T.recorded_topic(int(agents[j]) + 1, name)}: out-of-order "
                                 f"sample (step {int(k[j])} after a later one)")
            present = counts > 0
            holes = present[1:] & ~present[:-1]
            if holes.any():
                kk, aa = np.argwhere(holes)[0]
                self.problem(f"{T.recorded_topic(int(aa) + 1, name)}: step {int(kk)} is missing "
                             f"but later steps are present")
            complete = present.all(axis=1) if steps else np.zeros(0, bool)
            prefix[name] = int(np.argmin(complete)) if not complete.all() else steps
            signals[name] = SignalData(
                name=name, msg_type=FLOAT64 if scalar else JOINT_STATE,
                labels=self.labels.get(name), t=np.arange(steps) * dt, values=full, counts=counts)
        samples = [prefix[s] for s in self.signal_names if s not in STEP_VECTORS]
        complete_step = min(min(samples) - 1, prefix.get("w", 0)) if samples else -1
        return signals, complete_step


def _parse_metadata(collector: _Collector, name: str, data: dict, out: dict) -> None:
    if name == METADATA_NAME and METADATA_NAME not in out:
        out[METADATA_NAME] = dict(data)
        collector.set_layout(data)
    elif name == SUMMARY_METADATA_NAME:
        out[SUMMARY_METADATA_NAME] = dict(data)


def read_bag(path, *, decode: bool = True, stop_after_attachments: bool = False) -> Bag:
    """Read a bag linearly (salvaging a cut file).

    Parameters
    ----------
    path : path-like
    decode : bool
        Decode the signals (False: metadata, attachments, events and message counts only).
    stop_after_attachments : bool
        Stop at the first chunk (metadata and attachments are written before any chunk).

    Raises
    ------
    InputError
        Not a file, not MCAP, or MCAP but not a deltasync bag (one line).
    """
    from mcap.records import (
        Attachment,
        Channel,
        Chunk,
        DataEnd,
        Footer,
        Header,
        Message,
        Metadata,
        Schema,
    )
    from mcap.stream_reader import get_chunk_data_stream

    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: not a file")
    try:
        with open(path, "rb") as handle:
            magic = handle.read(8)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if magic != MAGIC:
        raise InputError(f"{path}: not an MCAP file"
                         + (" (empty)" if not magic else " (no MCAP magic)"))
    collector = _Collector(path)
    records_meta, attachments = {}, {}
    finished, cut_reason, header = False, None, None
    pending = []  # top-level messages: (cid, log_ns, payload)
    hint = {}
    handle = open(path, "rb")
    try:
        reader = _stream_reader_class()(handle, emit_chunks=True, record_size_limit=None)
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    header = record
                elif isinstance(record, Schema):
                    collector.schemas.setdefault(record.id, record.name)
                elif isinstance(record, Channel):
                    collector.add_channel(record.id, record.topic, record.schema_id)
                elif isinstance(record, Metadata):
                    _parse_metadata(collector, record.name, record.metadata, records_meta)
                elif isinstance(record, Attachment):
                    attachments.setdefault(record.name, record.data)
                elif isinstance(record, Chunk):
                    if METADATA_NAME not in records_meta:
                        raise _not_ours(path, "no 'deltasync' metadata record before the data")
                    if stop_after_attachments:
                        break
                    stream, size = get_chunk_data_stream(record, validate_crc=True)
                    buf = stream.read(size) if size else b""
                    if len(buf) != record.uncompressed_size:
                        raise ValueError("chunk size mismatch")
                    runs, others = _walk(buf, hint)
                    for op, content in others:
                        _inner_record(collector, op, content, records_meta, pending)
                    collector.add_messages(buf, runs, events_only=not decode)
                elif isinstance(record, Message):
                    pending.append((record.channel_id, record.log_time, record.data))
                elif isinstance(record, (DataEnd, Footer)):
                    finished = finished or isinstance(record, Footer)
        except InputError:
            raise
        except Exception as exc:  # a cut or damaged file: keep what was read so far
            if not finished:
                cut_reason = _cut_reason(exc)
    finally:
        handle.close()
    if METADATA_NAME not in records_meta:
        if header is not None and header.profile != PROFILE:
            raise _not_ours(path, f"MCAP profile {header.profile!r}, not 'ros2'")
        if cut_reason is not None:
            raise _not_ours(path, "the file ends before any 'deltasync' metadata record")
        raise _not_ours(path, "no 'deltasync' metadata record")
    metadata = records_meta[METADATA_NAME]
    for key, kind in (("N", int), ("protocol", str), ("dt", float), ("steps", int),
                      ("t_final", float), ("d", float), ("delta", float)):
        try:
            kind(metadata[key])
        except (KeyError, ValueError):
            raise _not_ours(path, f"the 'deltasync' metadata has no valid {key!r}") from None
    for cid, log_ns, payload in pending:
        _top_level_message(collector, cid, log_ns, payload)
    if decode and not stop_after_attachments:
        signals, complete_step = collector.assemble()
    else:
        signals, complete_step = {}, -1
    stored = None
    if SUMMARY_METADATA_NAME in records_meta:
        raw = records_meta[SUMMARY_METADATA_NAME]
        try:
            summary = json.loads(raw.get("summary", "null"))
        except ValueError:
            summary = None
            collector.problem("the stored run summary is not valid JSON")
        stored = {"status": raw.get("status", "unknown"), "reason": raw.get("reason") or None,
                  "summary": summary, "last_step": int(raw.get("last_step", "-1"))}
    topics = {}
    topic_types = {}
    for cid, (topic, sid) in sorted(collector.channels.items()):
        topics[topic] = topics.get(topic, 0) + collector.counts.get(cid, 0)
        topic_types[topic] = collector.schemas.get(sid, "")
    bag = Bag(path=path, metadata=metadata, attachments=attachments, signals=signals,
              events=collector.events, topics=topics, finished=finished, cut_reason=cut_reason,
              complete_step=complete_step, problems=collector.problems, stored=stored,
              topic_types=topic_types)
    if decode and not stop_after_attachments:
        _check_against_summary(bag)
    return bag


def _cut_reason(exc: Exception) -> str:
    from mcap.exceptions import EndOfFile

    if isinstance(exc, EndOfFile):
        return "the file ends inside a record or without an MCAP footer"
    return f"the file is damaged after the last good record ({type(exc).__name__}: {exc})"


def _inner_record(collector, op, content, records_meta, pending) -> None:
    """Schema, channel or metadata records found inside a chunk (not written by us)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Metadata, Schema

    stream = ReadDataStream(BytesIO(content))
    if op == 0x03:
        rec = Schema.read(stream)
        collector.schemas.setdefault(rec.id, rec.name)
    elif op == 0x04:
        rec = Channel.read(stream)
        collector.add_channel(rec.id, rec.topic, rec.schema_id)
    elif op == 0x0C:
        rec = Metadata.read(stream)
        _parse_metadata(collector, rec.name, rec.metadata, records_meta)


def _top_level_message(collector, cid, log_ns, payload) -> None:
    """A message record outside any chunk (not written by us, but valid MCAP)."""
    record = struct.pack("<BQHIQQ", 5, 22 + len(payload), cid, 0, log_ns, log_ns) + payload
    collector.add_messages(record, [(0, 1, len(record))])


def _check_against_summary(bag: Bag) -> None:
    """A closed bag must hold every step its stored summary says the run completed."""
    if bag.stored is None:
        return
    last = bag.stored.get("last_step", -1)
    if last >= 0 and bag.complete_step < last:
        bag.problems.append(f"the bag was closed after step {last} but its data is complete only "
                            f"up to step {bag.complete_step}")
    summary = bag.stored.get("summary")
    if bag.stored["status"] == "ok" and summary is not None:
        if bag.complete_step != summary.get("steps"):
            bag.problems.append(f"the run summary reports {summary.get('steps')} steps but the "
                                f"data is complete up to step {bag.complete_step}")


BagReader = read_bag


def rebuild_summary(bag: Bag) -> dict:
    """The run summary (ARCHITECTURE.md section 4) recomputed from the recorded signals.

    Over the complete prefix 0..K. A closed bag uses the planned horizon for the tail (as the
    engine did); a cut one the recovered horizon K dt. ``wall_s``/``steps_per_s`` come from the
    stored summary (null when there is none); ``topics`` maps topic -> recovered messages; and
    ``bag`` says status, reason, engine, complete_step/complete_t and whether it was cut.
    Like ``simulate --json`` it also has ``engine`` and ``graph`` (from the stored scenario).
    """
    from deltasync_ros.metrics import SummaryAccumulator

    K = bag.complete_step
    meta = bag.metadata
    if K < 0:
        from deltasync_ros.errors import RunFailed

        raise RunFailed(f"{bag.path}: no complete sample in the bag (nothing to summarize)")
    dt = bag.dt
    closed = bag.stored is not None
    steps = bag.planned_steps if (closed or K >= bag.planned_steps) else K
    t_final = float(meta["t_final"]) if steps == bag.planned_steps else K * dt
    acc = SummaryAccumulator(n_agents=bag.n_agents, protocol=bag.protocol, steps=steps, dt=dt,
                             d=float(meta["d"]), delta=float(meta["delta"]))
    zeta_norm = bag.signals["zeta_norm"].values
    czeta = bag.signals.get("czeta_tilde_norm")
    for k in range(K + 1):
        tel = {"zeta_norm": zeta_norm[k]}
        if czeta is not None:
            tel["czeta_tilde_norm"] = czeta.values[k]
        acc.update(k, tel)
    alpha = bag.signals.get("alpha")
    summary = acc.summary(rho_final=bag.signals["rho"].values[K],
                          alpha_final=None if alpha is None else alpha.values[K],
                          t_final=t_final, wall_s=0.0)
    stored = (bag.stored or {}).get("summary") or {}
    summary["wall_s"] = stored.get("wall_s")
    summary["steps_per_s"] = stored.get("steps_per_s")
    summary["engine"] = meta.get("engine")
    summary["graph"] = _stored_graph_summary(bag)
    summary["topics"] = dict(bag.topics)
    summary["bag"] = {
        "status": bag.status, "reason": bag.reason, "engine": meta.get("engine"),
        "scenario": meta.get("scenario"), "complete_step": K, "complete_t": K * dt,
        "planned_steps": bag.planned_steps, "cut": not bag.finished,
        "consistent": bag.consistent,
    }
    return summary


def _stored_graph_summary(bag: Bag) -> dict | None:
    """graph_summary of the stored scenario's graph (None when it cannot be rebuilt)."""
    import yaml

    from deltasync_ros.graphs import build_graph, graph_summary

    try:
        data = yaml.safe_load(bag.scenario_text)
        return graph_summary(build_graph(dict(data["graph"])))
    except Exception:
        return None


def stored_graph(bag: Bag):
    """The networkx graph of the stored scenario, or None."""
    import yaml

    from deltasync_ros.graphs import build_graph

    try:
        return build_graph(dict(yaml.safe_load(bag.scenario_text)["graph"]))
    except Exception:
        return None


def scenario_text(path) -> str:
    """The scenario YAML stored in a bag (InputError when it is not a deltasync bag)."""
    bag = read_bag(path, decode=False, stop_after_attachments=True)
    text = bag.scenario_text
    if not text.strip():
        raise InputError(f"{bag.path}: the bag stores no scenario text")
    return text


def load_stored_scenario(path):
    """The Scenario stored in a bag, validated again (name from the bag's metadata)."""
    from deltasync_ros.scenario import loads_scenario

    bag = read_bag(path, decode=False, stop_after_attachments=True)
    text = bag.scenario_text
    if not text.strip():
        raise InputError(f"{bag.path}: the bag stores no scenario text")
    source = bag.metadata.get("scenario_source") or ""
    base_dir = os.path.dirname(source) if source and os.path.isdir(os.path.dirname(source)) \
        else os.path.dirname(os.path.abspath(bag.path))
    return loads_scenario(text, name=bag.metadata.get("scenario") or "scenario",
                          source=os.path.abspath(bag.path), base_dir=base_dir)
