"""The run recorder: ``BagWriter``, fed the same ``sample``/``disturbance`` calls by both engines.

Identity (metadata, attachments) is written at open, chunks by ``ChunkPolicy``, the summary at
close; SIGINT/SIGTERM are held while a write is in progress. Format: docs/wire-format.md.
"""

from __future__ import annotations

import atexit
import contextlib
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

import numpy as np

from deltasync_ros import __version__
from deltasync_ros.bag import records as R
from deltasync_ros.bag.chunks import Block, ChunkPolicy, compressor, message_index_records
from deltasync_ros.bag.layout import (
    DESIGN_ATTACHMENT,
    FORMAT,
    METADATA_NAME,
    ROSBAG2_METADATA_NAME,
    SAMPLE_SCALARS,
    SCENARIO_ATTACHMENT,
    SIGNAL_SOURCE,
    STEP_VECTORS,
    SUMMARY_METADATA_NAME,
    BagLayout,
)
from deltasync_ros.errors import InputError
from deltasync_ros.files import dumps_json
from deltasync_ros.scenario import horizon_steps
from deltasync_ros.wire import topics as T
from deltasync_ros.wire.cdr import encode_float64, encode_string, joint_state_at, stamp_ns
from deltasync_ros.wire.messages import (
    FLOAT64,
    JOINT_STATE,
    ROS_DISTRO,
    STRING,
    TYPE_HASHES,
    message_definition,
)
from deltasync_ros.wire.qos import QOS_EXCHANGE, QOS_LATCHED, offered_qos_yaml


def _git_revision() -> str:
    folder = os.path.dirname(os.path.abspath(__file__))
    try:
        out = subprocess.run(["git", "-C", folder, "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=2.0, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and re.fullmatch(r"[0-9a-f]{40}", rev) else "unknown"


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
    ``close_with``) in a ``finally``. The format is docs/wire-format.md.
    """

    def __init__(self, path, layout: BagLayout, *, metadata: dict, attachments=(),
                 chunk_sim_s: float = ChunkPolicy.sim_s, chunk_bytes: int = ChunkPolicy.max_bytes,
                 flush_wall_s: float = ChunkPolicy.wall_s, compression: str | None = None):
        self.path = os.fspath(path)
        self.layout = layout
        self.dt = float(layout.dt)
        self.policy = ChunkPolicy(float(chunk_sim_s), int(chunk_bytes), float(flush_wall_s))
        self.compression, self._compress = compressor(compression)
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
        layout = BagLayout.for_run(scenario, design)
        # adaptive: steps and dt of the tick grid (the horizon in ticks), dt_max besides
        steps = horizon_steps(horizon, sim.dt)
        if layout.adaptive:
            steps = horizon_steps(steps * sim.dt, layout.dt)
        metadata = {
            "format": FORMAT,
            "scenario": scenario.name,
            "scenario_source": scenario.source or "",
            "N": str(layout.n_agents),
            "protocol": design.kind,
            "d": repr(float(design.d)),
            "delta": repr(float(design.delta)),
            "dt": repr(float(layout.dt)),
            "substeps": str(sim.substeps),
            "seed": str(sim.seed),
            "t_final": repr(float(steps * layout.dt)),
            "steps": str(steps),
            "p": str(layout.p),
            "n": str(layout.n),
            "q": str(layout.q),
            "n_p": str(layout.n_p),
            "nodes_per_step": str(layout.nodes_per_step),
            "engine": str(engine),
            "version": __version__,
            "git_revision": _git_revision(),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        if layout.network_slots:  # only with a network section: other bags are unchanged
            metadata["network_slots"] = str(layout.network_slots)
        if layout.adaptive:
            metadata.update(step="adaptive", dt_max=repr(float(sim.dt)),
                            tolerance=repr(float(sim.tolerance)))
        for key, value in (extra_metadata or {}).items():
            metadata[str(key)] = str(value)
        attachments = [
            (SCENARIO_ATTACHMENT, "application/yaml", (scenario.text or "").encode("utf-8")),
            (DESIGN_ATTACHMENT, "application/json",
             dumps_json(design.to_json(), indent=2).encode()),
        ]
        writer = cls(path, layout, metadata=metadata, attachments=attachments, **options)
        if handle_signals:
            writer.install_signal_handlers()
        return writer

    def _write(self, data) -> None:
        self._fh.write(data)
        self._pos += len(data)
        if self._data_crc is not None:  # the data section's CRC, written in DataEnd
            self._data_crc = zlib.crc32(data, self._data_crc)

    def _open(self, metadata: dict, attachments) -> None:
        layout = self.layout
        self._pos = 0
        self._data_crc = 0
        self._write(R.MAGIC)
        self._write(R.record(R.HEADER, R.string(R.PROFILE)
                               + R.string(f"deltasync_ros/{__version__}")))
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
            record = R.record(R.SCHEMA, struct.pack("<H", sid) + R.string(type_name)
                              + R.string("ros2msg") + struct.pack("<I", len(text)) + text)
            self._schemas[type_name] = sid
            self._schema_records.append(record)
            self._write(record)
        self._channel_records = []
        self.topics = {}  # topic -> channel id
        qos = offered_qos_yaml(QOS_EXCHANGE)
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
                self._blocks[signal_name] = Block(signal_name, channels, encode_float64(0.0), 4,
                                                  0)
            else:
                payload, values_at = joint_state_at(0, labels, np.zeros(len(labels)))
                self._blocks[signal_name] = Block(signal_name, channels, payload, values_at,
                                                  len(labels))
        if layout.adaptive:  # dt_k of every step, stamped t_k
            cid = self._add_channel(T.RECORDED_STEP_TOPIC, FLOAT64, names)
            self._blocks["step"] = Block("step", np.array([cid], np.uint16),
                                         encode_float64(0.0), 4, 0)
        self._events_channel = self._add_channel(T.EVENTS_TOPIC, STRING, names)
        # the attachments again, as latched messages: they survive tools that drop MCAP
        # metadata and attachments, and ros2 bag play republishes them transient-local
        latched = {"offered_qos_profiles": offered_qos_yaml(QOS_LATCHED)}
        identity = dict((name, data) for name, _media, data in attachments)
        self._identity = [
            (self._add_channel(T.RECORDED_SCENARIO_TOPIC, STRING, latched),
             identity.get(SCENARIO_ATTACHMENT, b"")),
            (self._add_channel(T.RECORDED_DESIGN_TOPIC, STRING, latched),
             identity.get(DESIGN_ATTACHMENT, b""))]
        self._fh.flush()
        # chunk state
        # the open chunk: records built in place in one growing buffer
        self._buf = bytearray(min(self.policy.max_bytes, 1 << 20) + (64 << 10))
        self._used = 0
        self._index_parts = {}  # signal -> (block offsets in the chunk, stamps)
        self._string_index = {}  # String channel -> [(stamp, offset in the chunk)]
        self._chunk_t0 = self._chunk_start = self._chunk_end = None
        self._chunk_wall0 = time.monotonic()
        self._chunk_indexes = []
        self._counts = np.zeros(len(self._channel_records) + 1, dtype=np.uint64)
        self._message_start = self._message_end = None
        self._chunk_count = 0
        self._event_seq = 0
        self.last_k, self.last_ns, self.last_w_k, self.last_t = -1, 0, -1, 0.0
        self.messages = 0
        for cid, data in self._identity:
            self._string_record(cid, 0, data.decode("utf-8"), sequence=0)
        # the start event carries the metadata record: with the two topics above, a bag whose
        # metadata and attachments were dropped still says everything about the run
        self.event(0.0, "start", engine=metadata.get("engine"), N=layout.n_agents,
                   protocol=layout.protocol, run=dict(metadata))

    def _add_channel(self, topic: str, type_name: str, meta: dict) -> int:
        cid = len(self._channel_records) + 1
        meta = dict(meta, topic_type_hash=TYPE_HASHES[type_name])
        record = R.record(R.CHANNEL, struct.pack("<HH", cid, self._schemas[type_name])
                          + R.string(topic) + R.string("cdr") + R.string_map(meta))
        self._channel_records.append(record)
        self.topics[topic] = cid
        self._write(record)
        return cid

    def _add_metadata(self, name: str, data: dict) -> None:
        start = self._pos
        record = R.record(R.METADATA, R.string(name)
                          + R.string_map({str(k): str(v) for k, v in data.items()}))
        self._write(record)
        index = struct.pack("<QQ", start, len(record)) + R.string(name)
        self._metadata_index.append(R.record(R.METADATA_INDEX, index))

    def _add_attachment(self, name: str, media_type: str, data: bytes, created: int) -> None:
        start = self._pos
        content = (struct.pack("<QQ", 0, created) + R.string(name) + R.string(media_type)
                   + struct.pack("<Q", len(data)) + data)
        record = R.record(R.ATTACHMENT, content + struct.pack("<I", zlib.crc32(content)))
        self._write(record)
        index = struct.pack("<QQQQQ", start, len(record), 0, created, len(data))
        self._attachment_index.append(R.record(R.ATTACHMENT_INDEX, index + R.string(name)
                                               + R.string(media_type)))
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
        return stamp_ns(int(k) * self.dt)

    def _reserve(self, size: int) -> int:
        at = self._used
        if at + size > len(self._buf):
            self._buf.extend(bytes(max(size, len(self._buf))))
        self._used = at + size
        return at

    def _append(self, block: Block, k: int, ns: int, values) -> None:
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
        if self.policy.due(self._used, t, self._chunk_t0, self._chunk_wall0):
            self.flush()

    def sample(self, k: int, t: float, outputs: dict, telemetry: dict) -> None:
        """Record the samples of all agents at t_k (the engines' sink call)."""
        with self._lock, _critical():
            self._check_open()
            self._maybe_flush(t)
            ns = stamp_ns(t) if self.layout.adaptive else self._stamp(k)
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
            self.last_k, self.last_ns, self.last_t = int(k), ns, float(t)

    def disturbance(self, k: int, times, w_nodes, dt: float | None = None) -> None:
        """Record w_i at the RK4 nodes of step k (stamped t_k), for all agents; with an adaptive
        step also dt_k on /deltasync/step."""
        with self._lock, _critical():
            self._check_open()
            block = self._blocks["w"]
            w = np.asarray(w_nodes, dtype=np.float64)
            if w.size != self.layout.n_agents * block.width:
                raise ValueError(f"disturbance k={k}: w_nodes has shape {w.shape}, expected "
                                 f"({self.layout.n_agents}, {self.layout.nodes_per_step}, "
                                 f"{self.layout.q})")
            ns = stamp_ns(float(times[0])) if self.layout.adaptive else self._stamp(k)
            self._append(block, k, ns, w)
            if self.layout.adaptive:
                if dt is None:
                    raise ValueError(f"disturbance k={k}: an adaptive run records dt_k")
                self._append(self._blocks["step"], k, ns, np.array([float(dt)]))
            self._note_times(ns)
            self.last_w_k = int(k)

    def event(self, t: float, kind: str, **fields) -> None:
        """Record an event (JSON on /deltasync/events: t, kind, fields) and flush it."""
        with self._lock, _critical():
            self._check_open()
            self._event_record(t, kind, fields)
            self.flush()

    def _event_record(self, t: float, kind: str, fields: dict) -> None:
        self._event_seq += 1
        self._string_record(self._events_channel, stamp_ns(t),
                            dumps_json({"t": float(t), "kind": str(kind), **fields}),
                            sequence=self._event_seq)

    def _string_record(self, cid: int, ns: int, text: str, sequence: int) -> None:
        """A std_msgs/String message on channel cid into the open chunk."""
        head = struct.pack("<HIQQ", cid, sequence & 0xFFFFFFFF, ns, ns)
        record = R.record(R.MESSAGE, head + encode_string(text))
        at = self._reserve(len(record))
        self._buf[at : at + len(record)] = record
        self._string_index.setdefault(cid, []).append((ns, at))
        self.messages += 1
        self._note_times(ns)

    def poll(self) -> None:
        """Flush the open chunk if ``ChunkPolicy.stale`` (call it from a timer while a run may
        stall, so that a kill during the stall loses at most ``wall_s``)."""
        with self._lock, _critical():
            if not self.closed and self.policy.stale(self._used, self._chunk_wall0):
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
        head = struct.pack("<QQQI", start, end, len(data), crc) + R.string(compression) \
            + struct.pack("<Q", len(packed))
        chunk_offset = self._pos
        self._write(struct.pack("<BQ", R.CHUNK, len(head) + len(packed)) + head)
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
            refs.append((block.channels, self._pos + np.arange(len(block.channels)) * size))
            self._write(message_index_records(block, bases, stamps))
            self._counts[block.channels] += np.uint64(count)
        for cid, index in sorted(self._string_index.items()):
            entries = np.array(sorted(index), np.uint64).tobytes()
            refs.append((np.array([cid], np.uint16), np.array([self._pos])))
            self._write(R.record(R.MESSAGE_INDEX, struct.pack("<HI", cid, len(entries)) + entries))
            self._counts[cid] += np.uint64(len(index))
        chans = np.concatenate([c for c, _ in refs]) if refs else np.empty(0, np.uint16)
        where = np.concatenate([o for _, o in refs]) if refs else np.empty(0, np.int64)
        refs = np.empty(len(chans), R.CHANNEL_OFFSET)
        refs["chan"], refs["offset"] = chans, where
        self._chunk_indexes.append(
            struct.pack("<QQQQ", start, end, chunk_offset, chunk_length)
            + struct.pack("<I", 10 * len(chans)) + refs.tobytes()
            + struct.pack("<Q", self._pos - index_start) + R.string(compression)
            + struct.pack("<QQ", len(packed), len(data)))
        self._message_start = start if self._message_start is None else min(self._message_start,
                                                                             start)
        self._message_end = end if self._message_end is None else max(self._message_end, end)
        self._chunk_count += 1
        self._used, self._index_parts, self._string_index = 0, {}, {}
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
        # the stop event carries the summary too (a copy that survives metadata-dropping tools)
        self._event_record(self.last_t if self.layout.adaptive else
                           max(self.last_k, 0) * self.dt, "stop",
                           {"status": status, "reason": reason, "last_step": self.last_k,
                            "summary": summary})
        if self._used:
            self._write_chunk()
        self._add_metadata(SUMMARY_METADATA_NAME, {
            "status": status, "reason": reason or "",
            "summary": dumps_json(summary) if summary is not None else "null",
            "last_step": str(self.last_k), "messages": str(self.messages),
            "closed_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        })
        # what rosbag2's MCAP storage writes when a recording closes (update_metadata)
        self._add_metadata(ROSBAG2_METADATA_NAME, {"ROS_DISTRO": ROS_DISTRO})
        data_crc, self._data_crc = self._data_crc, None  # the summary section is not covered
        self._write(R.record(R.DATA_END, struct.pack("<I", data_crc)))
        summary_start = self._pos
        groups = []
        body = bytearray()

        def group(opcode: int, records) -> None:
            start = summary_start + len(body)
            for record in records:
                body.extend(record)
            if summary_start + len(body) > start:
                groups.append((opcode, start, summary_start + len(body) - start))

        group(R.SCHEMA, self._schema_records)
        group(R.CHANNEL, self._channel_records)
        nonzero = np.flatnonzero(self._counts)
        counts = np.empty(len(nonzero), R.CHANNEL_OFFSET)
        counts["chan"], counts["offset"] = nonzero, self._counts[nonzero]
        stats = struct.pack("<QHIIIIQQ", int(self._counts.sum()), len(self._schema_records),
                            len(self._channel_records), len(self._attachment_index),
                            len(self._metadata_index), self._chunk_count,
                            self._message_start or 0, self._message_end or 0)
        stats += struct.pack("<I", 10 * len(counts)) + counts.tobytes()
        group(R.STATISTICS, [R.record(R.STATISTICS, stats)])
        group(R.CHUNK_INDEX, [R.record(R.CHUNK_INDEX, c) for c in self._chunk_indexes])
        group(R.ATTACHMENT_INDEX, self._attachment_index)
        group(R.METADATA_INDEX, self._metadata_index)
        offsets_start = summary_start + len(body)
        for opcode, start, length in groups:
            body.extend(R.record(R.SUMMARY_OFFSET, struct.pack("<BQQ", opcode, start, length)))
        footer_head = struct.pack("<BQQQ", R.FOOTER, 20, summary_start, offsets_start)
        crc = zlib.crc32(bytes(body) + footer_head)
        self._write(bytes(body))
        self._write(footer_head + struct.pack("<I", crc))
        self._write(R.MAGIC)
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
        elif isinstance(getattr(result, "failure", None), KeyboardInterrupt):
            self.close(result.summary, "interrupted",
                       f"interrupted (SIGINT/SIGTERM) {result.failure}".rstrip())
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
