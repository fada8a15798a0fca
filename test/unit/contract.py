"""The command line's contract with hostile input, as a checkable property (for the fuzzer).

Exit code 0, 1 or 2 (130 for a signal); for 1 and 2 exactly one error line, and it comes last
(the others are warnings and progress); every stderr line ours ("deltasync VERB: ..."), short,
never a traceback; no output file after exit 2; bounded time and memory. ``run_cli`` calls
the CLI in-process.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import resource
import struct
import time
from dataclasses import dataclass

from example_agents import EXAMPLE1_AGENT

from deltasync_ros.cli.main import main

TIME_LIMIT_S = 60.0  # one CLI call, in-process, on a loaded 2-core machine
MEMORY_LIMIT_BYTES = 3 << 30  # peak resident size of the test process
MAX_LINE = 1000
# the paper's two example agents: example 1 (noncollaborative), example 2 (collaborative)
EXAMPLE1_MODEL = {
    "A": [[0, 1, 1, 0], [-1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, -2]],
    "B": [[0], [1], [0], [1]],
    "C": [[1, 0, 0, 0], [0, 1, 0, 0]],
    "E": [[0], [1], [0], [1]],
}
EXAMPLE2_MODEL = {"A": [[-1, 1, 0], [0, -2, 1], [0, 0, -3]], "B": [[1], [1], [1]],
                  "C": [[1, 0, 1]], "E": [[1], [0], [1]]}
# the example-1 agent with its given (S, T, H1) on the 2-agent chain 1 -> 2 (the network tests'
# hand-computed cases); append a simulation line (and a network section) to use it
CHAIN2_HEAD = "name: chain2\n" + EXAMPLE1_AGENT + """\
graph: {kind: edges, n: 2, edges: [[1, 2]]}
disturbance: {kind: chirp}
"""
ERROR_LINE = re.compile(r"^deltasync( [a-z]+)?: (error|run failed|internal error|interrupted)")


@dataclass
class Outcome:
    code: int
    stdout: str
    stderr: str
    wall: float

    @property
    def lines(self) -> list:
        return [line for line in self.stderr.splitlines() if line.strip()]

    @property
    def errors(self) -> list:
        """The error lines (warnings and progress lines are the others)."""
        return [line for line in self.lines if ERROR_LINE.match(line)]


def run_cli(argv) -> Outcome:
    """``deltasync *argv`` in this process (much faster than a subprocess)."""
    out, err = io.StringIO(), io.StringIO()
    start = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse: --help, --version, usage errors
            code = exc.code if isinstance(exc.code, int) else 2
    return Outcome(code, out.getvalue(), err.getvalue(), time.perf_counter() - start)


def peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def check_contract(outcome: Outcome, *, outputs=(), existed=(), allowed=(0, 1, 2)) -> None:
    """Assert the contract for one call; ``outputs`` are the output paths it was given,
    ``existed`` those of them that existed before the call."""
    text = outcome.stderr
    assert outcome.code in allowed, f"exit {outcome.code}: {text[:500]!r}"
    assert "Traceback" not in text, text[:2000]
    assert "internal error" not in text, text[:500]
    for line in outcome.lines:
        assert line.startswith(("deltasync ", "deltasync:")), f"not ours: {line[:300]!r}"
        assert len(line) <= MAX_LINE, f"a line of {len(line)} characters"
    if outcome.code in (1, 2):
        assert len(outcome.errors) == 1, f"expected one error line: {text[:1000]!r}"
        assert outcome.lines[-1] == outcome.errors[0], "the error line comes last"
    if outcome.code == 0:
        assert not outcome.errors, text[:1000]
    if outcome.code == 2:
        for path in outputs:
            if str(path) not in {str(p) for p in existed}:
                assert not os.path.lexists(path), f"{path} left behind after exit 2"
    assert outcome.wall < TIME_LIMIT_S, f"{outcome.wall:.1f} s"
    assert peak_rss_bytes() < MEMORY_LIMIT_BYTES


# -- MCAP records, for mutating bags ---------------------------------------------------------


def records(data: bytes):
    """(offset, opcode, length) of the top-level records of an MCAP file."""
    at = 8
    while at + 9 <= len(data):
        op = data[at]
        (length,) = struct.unpack_from("<Q", data, at + 1)
        yield at, op, length
        at += 9 + length


def metadata_entries(data: bytes, name: str = "deltasync"):
    """{key: (start, end)} byte spans of the values of the named Metadata record."""
    for at, op, length in records(data):
        if op != 0x0C:
            continue
        body = data[at + 9: at + 9 + length]
        (name_len,) = struct.unpack_from("<I", body, 0)
        if body[4: 4 + name_len].decode() != name:
            continue
        spans, pos = {}, 4 + name_len + 4
        while pos < len(body):
            (klen,) = struct.unpack_from("<I", body, pos)
            key = body[pos + 4: pos + 4 + klen].decode()
            pos += 4 + klen
            (vlen,) = struct.unpack_from("<I", body, pos)
            start = at + 9 + pos + 4
            spans[key] = (start, start + vlen)
            pos += 4 + vlen
        return spans
    return {}


def _metadata_record(name: bytes, entries) -> bytes:
    mapping = b"".join(struct.pack("<I", len(k)) + k + struct.pack("<I", len(v)) + v
                       for k, v in entries)
    content = struct.pack("<I", len(name)) + name + struct.pack("<I", len(mapping)) + mapping
    return bytes([0x0C]) + struct.pack("<Q", len(content)) + content


def forge_metadata(data: bytes, updates: dict, *, cut: bool = True) -> bytes:
    """The bag with values of its "deltasync" metadata record replaced (any length).

    A forged record of another length moves every later record, so the summary's offsets no
    longer match: with ``cut`` the result ends at DataEnd (a cut file, read by salvage).
    """
    out = bytearray(data[:8])
    for at, op, length in records(data):
        record = data[at: at + 9 + length]
        if op == 0x0C:
            body = record[9:]
            (name_len,) = struct.unpack_from("<I", body, 0)
            name = body[4: 4 + name_len]
            if name == b"deltasync":
                pos, entries = 4 + name_len + 4, []
                while pos < len(body):
                    (klen,) = struct.unpack_from("<I", body, pos)
                    key = body[pos + 4: pos + 4 + klen]
                    pos += 4 + klen
                    (vlen,) = struct.unpack_from("<I", body, pos)
                    value = body[pos + 4: pos + 4 + vlen]
                    pos += 4 + vlen
                    new = updates.get(key.decode())
                    entries.append((key, value if new is None else str(new).encode()))
                record = _metadata_record(name, entries)
        if op == 0x0F and cut:
            break
        out += record
    return bytes(out)
