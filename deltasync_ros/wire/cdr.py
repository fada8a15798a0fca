"""The one CDR codec: plain little-endian CDR (XCDR1) exactly as Fast CDR serializes it.

Used by the bag (schemas' payloads, reading back) and by the runtime nodes (``JointStateWire``,
the hot topics sent as serialized bytes); the padding Fast CDR leaves uninitialized is zeroed.
"""

from __future__ import annotations

import struct

import numpy as np

from deltasync_ros.wire.topics import HELLO_FRAME_ID

ENCAPSULATION = b"\x00\x01\x00\x00"  # plain CDR, little endian
_TAIL = b"\0" * 8  # empty velocity and effort


def stamp_ns(t: float) -> int:
    """A sim time as integer nanoseconds, round(t * 1e9): header.stamp and bag log_time."""
    return int(round(float(t) * 1e9))


def split_ns(stamp: int) -> tuple[int, int]:
    """(sec, nanosec) of a builtin_interfaces/Time."""
    sec, nsec = divmod(int(stamp), 1_000_000_000)
    return sec, nsec


def _pad(offset: int, align: int) -> int:
    return (-offset) % align


def _cdr_string(text: str) -> bytes:
    data = text.encode("utf-8") + b"\0"
    return struct.pack("<I", len(data)) + data


class CdrWriter:
    """Appends aligned CDR primitives after the encapsulation header."""

    def __init__(self):
        self.buf = bytearray(ENCAPSULATION)

    def align(self, size: int) -> None:
        self.buf += b"\x00" * _pad(len(self.buf) - 4, size)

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


def joint_state_at(stamp_ns: int, names, position, frame_id: str = "", velocity=(),
                   effort=()) -> tuple[bytes, int]:
    """(encode_joint_state(...), payload offset of the first position value)."""
    w = CdrWriter()
    sec, nsec = split_ns(stamp_ns)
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
    return joint_state_at(stamp_ns, names, position, frame_id, velocity, effort)[0]


def encode_float64(value: float) -> bytes:
    """CDR of a std_msgs/msg/Float64."""
    w = CdrWriter()
    w.f64(value)
    return bytes(w.buf)


def encode_string(text: str) -> bytes:
    """CDR of a std_msgs/msg/String."""
    w = CdrWriter()
    w.string(text)
    return bytes(w.buf)



class CdrReader:
    """Reads aligned CDR primitives after the encapsulation header (ValueError when malformed)."""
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


def decode_joint_state_at(data) -> tuple[dict, int]:
    """(decode_joint_state(data), payload offset of the first position value)."""
    r = CdrReader(data)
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
    return decode_joint_state_at(data)[0]


def decode_float64(data) -> float:
    """A std_msgs/msg/Float64 from CDR."""
    return CdrReader(data).f64()


def decode_string(data) -> str:
    """A std_msgs/msg/String from CDR."""
    return CdrReader(data).string()


# --- the hot topics: fixed-layout JointState samples built from a template -------------------
class WireError(ValueError):
    """A serialized sample that is not the JointState layout this topic carries."""



class JointStateWire:
    """Serialized sensor_msgs/JointState with fixed names (one instance per topic layout).

    Offsets are those of Fast CDR (XCDR1): counted from the end of the 4-byte encapsulation,
    strings and counts 4-aligned, float64 elements 8-aligned. Everything between the frame_id
    and the values depends only on the frame_id's length, so it is built once per length; a
    reader that knows which step comes next compares one prefix of bytes (``take_step``).

    With ``velocity`` (simulation.hold first) every step sample also carries one velocity per
    name, the time derivatives of the positions; ``take_step`` and ``decode`` then return the
    positions followed by the velocities (2 width values).
    """

    def __init__(self, names, velocity: bool = False):
        self.velocity = bool(velocity)
        self.names = list(names)
        parts, size = [struct.pack("<I", len(self.names))], 4
        for name in self.names:  # one join: a batched topic has thousands of names
            pad = b"\0" * _pad(size, 4)
            text = _cdr_string(name)
            parts += (pad, text)
            size += len(pad) + len(text)
        block = b"".join(parts)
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
        sec, nsec = split_ns(stamp)
        return b"".join((ENCAPSULATION, struct.pack("<iII", sec, nsec, len(frame)), frame,
                         self._middle_for(len(frame))))

    def encode(self, k: int, stamp: int, values, velocity=None) -> bytes:
        """The sample of step k: frame_id 'k=<k>', stamp (ns), position = values (float64),
        and velocity (float64, one per name) on a topic that carries it."""
        data = np.ascontiguousarray(values, dtype="<f8")
        if data.size != self.width:
            raise WireError(f"expected {self.width} values, found {data.size}")
        if (velocity is None) == self.velocity:
            raise WireError("velocity: expected one per name on this topic" if self.velocity
                            else "velocity: this topic carries none")
        if not self.velocity:
            return b"".join((self.prefix(k, stamp), data.tobytes(), _TAIL))
        rates = np.ascontiguousarray(velocity, dtype="<f8")
        if rates.size != self.width:
            raise WireError(f"expected {self.width} velocities, found {rates.size}")
        # the positions end 8-aligned: velocity count, 4 bytes of padding, values, no effort
        return b"".join((self.prefix(k, stamp), data.tobytes(),
                         struct.pack("<I", self.width), b"\0" * 4, rates.tobytes(),
                         b"\0" * 4))

    def hello(self) -> bytes:
        """A hello sample: frame_id 'hello', stamp 0, the names and no values."""
        return _encode_bare(HELLO_FRAME_ID.encode("ascii"), self.names_block)

    def take_step(self, buf: bytes, k: int, stamp: int):
        """The values of buf if it is exactly the step-k sample stamped ``stamp``, else None."""
        prefix = self.prefix(k, stamp)
        if not self.velocity:
            if buf.startswith(prefix) and len(buf) >= len(prefix) + self.nbytes:
                return np.frombuffer(buf, dtype="<f8", count=self.width, offset=len(prefix))
            return None
        at = len(prefix) + self.nbytes
        if (buf.startswith(prefix) and len(buf) >= at + 8 + self.nbytes
                and buf[at : at + 4] == struct.pack("<I", self.width)):
            return np.concatenate([
                np.frombuffer(buf, dtype="<f8", count=self.width, offset=len(prefix)),
                np.frombuffer(buf, dtype="<f8", count=self.width, offset=at + 8)])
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
        if self.velocity:
            offset += 8 * count
            (rates,) = struct.unpack_from("<I", buf, offset) if len(buf) >= offset + 4 else (0,)
            if rates != self.width:
                raise WireError(f"{rates} velocities, expected {self.width}")
            offset += 4
            offset += _pad(offset - 4, 8)
            if len(buf) < offset + 8 * count:
                raise WireError(f"{len(buf)} bytes: too short for {count} velocities")
            values = np.concatenate(
                [values, np.frombuffer(buf, dtype="<f8", count=count, offset=offset)])
        return frame, stamp, values


def _encode_bare(frame: bytes, names_block: bytes) -> bytes:
    frame = frame + b"\0"
    body = struct.pack("<iII", 0, 0, len(frame)) + frame
    body += b"\0" * _pad(len(body), 4)
    body += names_block
    body += b"\0" * _pad(len(body), 4)
    return ENCAPSULATION + body + struct.pack("<I", 0) + _TAIL


def _header(buf: bytes):
    if len(buf) < 16 or buf[:4] != ENCAPSULATION:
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
