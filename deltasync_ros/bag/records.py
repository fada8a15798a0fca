"""MCAP records (https://mcap.dev/spec) as the bag writes them: named opcodes and field codecs."""

from __future__ import annotations

import struct

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "ros2"

HEADER = 0x01
FOOTER = 0x02
SCHEMA = 0x03
CHANNEL = 0x04
MESSAGE = 0x05
CHUNK = 0x06
MESSAGE_INDEX = 0x07
CHUNK_INDEX = 0x08
ATTACHMENT = 0x09
ATTACHMENT_INDEX = 0x0A
STATISTICS = 0x0B
METADATA = 0x0C
METADATA_INDEX = 0x0D
SUMMARY_OFFSET = 0x0E
DATA_END = 0x0F

MESSAGE_HEAD_SIZE = 31  # opcode, length, channel id, sequence, log_time, publish_time
INDEX_ENTRY = np.dtype([("time", "<u8"), ("offset", "<u8")])
CHANNEL_OFFSET = np.dtype({"names": ["chan", "offset"], "formats": ["<u2", "<u8"],
                           "offsets": [0, 2], "itemsize": 10})


def string(text: str) -> bytes:
    """An MCAP string: uint32 length, then UTF-8."""
    data = text.encode("utf-8")
    return struct.pack("<I", len(data)) + data


def string_map(items: dict) -> bytes:
    """An MCAP map<string, string>: uint32 byte length, then key/value strings."""
    body = b"".join(string(k) + string(v) for k, v in items.items())
    return struct.pack("<I", len(body)) + body


def record(opcode: int, content: bytes) -> bytes:
    """One record: opcode, uint64 content length, content."""
    return struct.pack("<BQ", opcode, len(content)) + content
