"""Chunks: the flush policy (``ChunkPolicy``, its one home), compression and the per-signal
record templates from which the writer builds a step's N messages with a few numpy operations.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

import numpy as np

from deltasync_ros.bag import records as R
from deltasync_ros.wire.cdr import split_ns


@dataclass(frozen=True)
class ChunkPolicy:
    """When the open chunk is closed, written and flushed to the OS.

    At a step boundary (the start of ``sample(k)``), once it spans ``sim_s`` of sim time, holds
    ``max_bytes``, or was opened ``wall_s`` of wall time ago; ``poll()`` applies the wall-time
    bound while a run stalls, and an event is flushed at once. A kill loses at most the open chunk.
    """

    sim_s: float = 0.5
    max_bytes: int = 8 << 20
    wall_s: float = 1.0

    def due(self, used: int, t: float, t0: float | None, wall0: float) -> bool:
        """At sim time t, with ``used`` bytes opened at sim time t0 and wall time wall0."""
        if not used:
            return False
        return (used >= self.max_bytes
                or (t0 is not None and t - t0 >= self.sim_s - 1e-9)
                or time.monotonic() - wall0 >= self.wall_s)

    def stale(self, used: int, wall0: float) -> bool:
        """A non-empty chunk opened ``wall_s`` ago or more (the ``poll()`` rule)."""
        return bool(used) and time.monotonic() - wall0 >= self.wall_s


def compressor(name: str | None):
    if name in (None, "zstd"):
        try:
            import zstandard

            # level -1: the fastest level that still compresses well (docs/benchmarks.md)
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


class Block:
    """Byte template of one signal's messages for all N agents (one structured row each)."""

    def __init__(self, name: str, channels: np.ndarray, payload: bytes, values_at: int,
                 width: int):
        self.name = name
        self.channels = channels
        size = R.MESSAGE_HEAD_SIZE + len(payload)
        self.stride = size
        # the per-step fields: sequence + log_time + publish_time (bytes 11..31, one field),
        # header.stamp (payload bytes 4..12, JointState only) and the values
        names, formats, offsets = ["chan", "times"], ["<u2", ("u1", (20,))], [9, 11]
        if width:
            names.append("stamp")
            formats.append(("u1", (8,)))
            offsets.append(R.MESSAGE_HEAD_SIZE + 4)
        names.append("val")
        formats.append(("<f8", (max(width, 1),)))
        offsets.append(R.MESSAGE_HEAD_SIZE + values_at)
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                          "itemsize": size})
        head = struct.pack("<BQHIQQ", R.MESSAGE, size - 9, 0, 0, 0, 0)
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
            rows["stamp"] = np.frombuffer(struct.pack("<iI", *split_ns(ns)), np.uint8)
        rows["val"] = np.reshape(values, (len(self.channels), self.width))



def message_index_records(block: Block, bases: list, stamps: list) -> bytes:
    """The message index records of one signal in a chunk (one per channel, time order): every
    channel has one message per block of its signal, so the indexes form one numpy array."""
    count = len(bases)
    size = 15 + 16 * count
    dtype = np.dtype({"names": ["op", "len", "chan", "size", "entries"],
                      "formats": ["u1", "<u8", "<u2", "<u4", (R.INDEX_ENTRY, (count,))],
                      "offsets": [0, 1, 9, 11, 15], "itemsize": size})
    records = np.empty(len(block.channels), dtype)
    records["op"], records["len"], records["size"] = R.MESSAGE_INDEX, size - 9, 16 * count
    records["chan"] = block.channels
    entries = records["entries"]
    entries["time"] = np.asarray(stamps, np.uint64)[None, :]
    entries["offset"] = np.asarray(bases, np.uint64)[None, :] + block.row_offsets[:, None]
    return records.tobytes()
