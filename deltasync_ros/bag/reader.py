"""Reading a bag back: a linear scan that salvages a cut file up to its last complete step.

Chunks are decoded with numpy (one signal's N records at a time); ``Bag.problems`` lists what
makes a recording inconsistent (holes, duplicates, stamps that are no sample time).
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from io import BytesIO

import numpy as np

from deltasync_ros.bag import integrity
from deltasync_ros.bag import records as R
from deltasync_ros.bag.layout import (
    DESIGN_ATTACHMENT,
    METADATA_NAME,
    SAMPLE_SCALARS,
    SCENARIO_ATTACHMENT,
    STEP_VECTORS,
    SUMMARY_METADATA_NAME,
    Bag,
    BagLayout,
    SignalData,
    recorded_signals,
)
from deltasync_ros.errors import InputError
from deltasync_ros.wire import topics as T
from deltasync_ros.wire.cdr import (
    decode_float64,
    decode_joint_state,
    decode_joint_state_at,
    decode_string,
)
from deltasync_ros.wire.messages import FLOAT64, JOINT_STATE

_EVENTS_MARK = 1000  # chan_signal of the events channel (signals are 0..10)
_STEP_MARK = 1001  # chan_signal of /deltasync/step (adaptive: dt_k)


def _not_ours(path: str, why: str) -> InputError:
    return InputError(f"{path}: not a deltasync bag ({why})")


def _stream_reader_class():
    from mcap.stream_reader import StreamReader

    if not hasattr(StreamReader, "_read_record"):  # pragma: no cover - other mcap versions
        return StreamReader

    class _SalvageReader(StreamReader):
        """StreamReader that skips (unparsed) the index records a salvage scan does not use."""

        SKIP = (R.MESSAGE_INDEX, R.CHUNK_INDEX, R.ATTACHMENT_INDEX, R.METADATA_INDEX,
                R.SUMMARY_OFFSET)

        data_crc_ok = None  # DataEnd's CRC of the data section: True, False, None (absent)

        def _read_record(self, opcode, length):
            if opcode in self.SKIP:
                self._stream.read(length)
                return None
            if opcode == R.ATTACHMENT:  # mcap does not check the CRC of an attachment
                from mcap.data_stream import ReadDataStream
                from mcap.records import Attachment

                raw = self._stream.read(length)
                record = Attachment.read(ReadDataStream(BytesIO(raw)))
                record.crc_ok = integrity.attachment_crc_ok(raw)
                return record
            if opcode == R.DATA_END:
                before = self._input.crc_before(9)  # the data section ends before DataEnd
                record = super()._read_record(opcode, length)
                if record.data_section_crc != 0:
                    self.data_crc_ok = record.data_section_crc == before
                return record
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
        if op != R.MESSAGE:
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
            ok = (a[at] == R.MESSAGE) & (_gather(a, at + 1, 8, "<u8") == length)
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
        self.planned_steps = 0
        self.expected_labels = {}
        self.widths = {}  # signal -> component counts seen
        self.max_step = -1  # the largest step any sample is stamped with
        self.adaptive = False  # simulation.step: adaptive (stamps on the tick grid)
        self.step_rows = []  # adaptive: (sequence k, log ns, dt_k) arrays of /deltasync/step
        self.step_times = self.step_sizes = None

    def set_layout(self, metadata: dict) -> None:
        try:
            n_agents = int(metadata["N"])
            protocol = metadata["protocol"]
            self.dt = float(metadata["dt"])
            self.planned_steps = int(metadata["steps"])
        except (KeyError, ValueError):
            return  # read_bag refuses such metadata
        self.adaptive = metadata.get("step") == "adaptive"
        try:
            n_p = int(metadata.get("n_p", 0))
        except ValueError:
            n_p = 0
        try:
            slots = int(metadata.get("network_slots", 0))
        except ValueError:
            slots = 0
        signals = list(recorded_signals(protocol, n_p, slots))
        self.signal_names = signals
        self.n_agents = n_agents
        self.expected_labels = {}
        try:
            layout = BagLayout(n_agents, protocol, int(metadata["p"]), int(metadata["n"]),
                               int(metadata["q"]), int(metadata["nodes_per_step"]), self.dt,
                               n_p, slots)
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
        elif topic == T.RECORDED_STEP_TOPIC:
            self.chan_signal[cid] = _STEP_MARK

    def times(self, count: int) -> np.ndarray:
        if self.step_times is None:
            return np.arange(count) * self.dt
        out = np.full(count, np.nan)
        have = min(count, len(self.step_times))
        out[:have] = self.step_times[:have]
        return out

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
        # clipped: a stamp far beyond the horizon must not overflow the step index
        k = np.clip(np.rint(ns / (self.dt * 1e9)), -1, 4 * self.planned_steps + 4)
        k = k.astype(np.int64)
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
                        self._event(row[R.MESSAGE_HEAD_SIZE:].tobytes(), int(ns))
                elif si == _STEP_MARK:
                    self._step_rows(sub, sub_log)
                else:
                    self._decode_rows(self.signal_names[si], sub, sub_log,
                                      self.chan_agent[sub_chans])

    def _step_rows(self, rows, log) -> None:
        """dt_k of /deltasync/step (Float64, sequence k, stamped t_k)."""
        if rows.shape[1] != R.MESSAGE_HEAD_SIZE + 12:
            self.problem(f"{T.RECORDED_STEP_TOPIC}: messages of {rows.shape[1]} bytes, "
                         f"expected Float64")
            return
        seq = rows[:, 11:15].copy().view("<u4").ravel().astype(np.int64)
        at = R.MESSAGE_HEAD_SIZE + 4
        values = rows[:, at : at + 8].copy().view("<f8").ravel()
        self.step_rows.append((seq, log.copy(), values))

    def step_table(self) -> np.ndarray | None:
        """Adaptive: the tick of every step time t_0 .. t_K from /deltasync/step (None when
        fixed). Sample k's stamp must be t_k; step k's dt_k the distance to t_{k+1}."""
        if not self.adaptive:
            return None
        if not self.step_rows:
            self.step_times, self.step_sizes = np.zeros(1), np.zeros(0)
            return np.zeros(1, np.int64)
        seq = np.concatenate([r[0] for r in self.step_rows])
        log = np.concatenate([r[1] for r in self.step_rows])
        size = np.concatenate([r[2] for r in self.step_rows])
        order = np.argsort(seq, kind="stable")
        seq, log, size = seq[order], log[order], size[order]
        keep = len(seq)
        wrong = np.flatnonzero(seq != np.arange(len(seq)))
        if wrong.size:
            keep = int(wrong[0])
            self.problem(f"{T.RECORDED_STEP_TOPIC}: step {keep} is missing or repeated")
        seq, log, size = seq[:keep], log[:keep], size[:keep]
        ticks, exact = self.steps_of(log)
        with np.errstate(invalid="ignore", divide="ignore"):
            span = np.rint(size / self.dt)
        good = exact & np.isfinite(span) & (span >= 1) & (np.abs(span * self.dt - size)
                                                          <= 1e-9 * np.abs(size))
        if len(ticks) > 1:
            good[:-1] &= np.diff(ticks) == span[:-1]
        if len(ticks):
            good[0] &= ticks[0] == 0
        if not good.all():
            first = int(np.flatnonzero(~good)[0])
            self.problem(f"{T.RECORDED_STEP_TOPIC}: step {first} is not on the step grid "
                         f"(t_k or dt_k inconsistent)")
            ticks, span, size = ticks[:first], span[:first], size[:first]
        table = np.concatenate([ticks, [ticks[-1] + int(span[-1])] if len(ticks) else [0]])
        table = table.astype(np.int64)
        self.step_times = table * self.dt
        self.step_sizes = size
        return table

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
        first = rows[0, R.MESSAGE_HEAD_SIZE:].tobytes()
        try:
            if scalar:
                decode_float64(first)
                values_at, width = 4, 1
            else:
                msg, values_at = decode_joint_state_at(first)
                width = len(msg["position"])
                self.labels.setdefault(name, msg["name"])
        except (ValueError, UnicodeDecodeError, struct.error):
            return self._decode_slow(name, rows, log, agents)
        start = R.MESSAGE_HEAD_SIZE + values_at
        stop = start + 8 * width
        head = R.MESSAGE_HEAD_SIZE + (4 if scalar else 12)
        same = np.ones(len(rows), bool)
        for lo, hi in ((0, 9), (R.MESSAGE_HEAD_SIZE, R.MESSAGE_HEAD_SIZE + 4), (head, start),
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
            at = R.MESSAGE_HEAD_SIZE
            sec = rows[:, at + 4 : at + 8].copy().view("<i4").ravel()
            nsec = rows[:, at + 8 : at + 12].copy().view("<u4").ravel()
            bad = sec.astype(np.int64) * 1_000_000_000 + nsec.astype(np.int64) != log
        self._add(name, log, agents, values.ravel() if scalar else values, bad, width)

    def _decode_slow(self, name, rows, log, agents) -> None:
        values, keep, bad = [], [], []
        for j, row in enumerate(rows):
            payload = row[R.MESSAGE_HEAD_SIZE:].tobytes()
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
        n_agents = self.n_agents
        prefix = {}
        table = self.step_table()
        for name in self.signal_names:
            pieces = self.pieces[name]
            scalar = name in SAMPLE_SCALARS
            widths = {w for *_, w in pieces}
            if not scalar:
                self.widths[name] = widths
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
            if table is not None and len(k):  # ticks -> steps through the recorded step times
                at = np.clip(np.searchsorted(table, k), 0, len(table) - 1)
                on = table[at] == k
                if not on.all():
                    self.problem(f"{name}: {int((~on).sum())} message(s) whose stamp is not a "
                                 f"recorded step time t_k")
                k, agents, values = at[on], agents[on], values[on]
            if len(k):
                self.max_step = max(self.max_step, int(k.max()))
            # bound what is allocated by the horizon and by what the file holds: a forged stamp
            # or step count must not size an array (a complete bag has N messages per step)
            limit = min(self.planned_steps, 2 * len(k) // max(n_agents, 1) + 16)
            beyond = k > limit
            if beyond.any():
                self.problem(f"{name}: {int(beyond.sum())} sample(s) stamped beyond step {limit} "
                             f"(the bag plans {self.planned_steps} steps, {len(k)} messages)")
                k, agents, values = k[~beyond], agents[~beyond], values[~beyond]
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
                labels=self.labels.get(name), t=self.times(steps), values=full, counts=counts)
        samples = [prefix[s] for s in self.signal_names if s not in STEP_VECTORS]
        complete_step = min(min(samples) - 1, prefix.get("w", 0)) if samples else -1
        return signals, complete_step


def _parse_metadata(collector: _Collector, name: str, data: dict, out: dict) -> None:
    if name == METADATA_NAME and METADATA_NAME not in out:
        try:  # bounded before anything is sized from it
            integrity.validate_metadata(data)
        except InputError as exc:
            raise _not_ours(collector.path, str(exc)) from None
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
    if magic != R.MAGIC:
        raise InputError(f"{path}: not an MCAP file"
                         + (" (empty)" if not magic else " (no MCAP magic)"))
    collector = _Collector(path)
    records_meta, attachments, bad_attachments = {}, {}, set()
    finished, cut_reason, header = False, None, None
    source = "metadata"
    pending = []  # top-level messages: (cid, log_ns, payload)
    hint = {}
    chunks = 0
    resumed = False
    last_good = len(R.MAGIC)
    handle = open(path, "rb")
    size = os.fstat(handle.fileno()).st_size
    stream = integrity.CrcStream(handle)
    reader = _stream_reader_class()(stream, emit_chunks=True, record_size_limit=None)
    reader._input = stream
    try:
        try:
            for record in reader.records:
                last_good = stream.count  # the end of the last record read whole
                if isinstance(record, Header):
                    header = record
                elif isinstance(record, Schema):
                    collector.schemas.setdefault(record.id, record.name)
                elif isinstance(record, Channel):
                    collector.add_channel(record.id, record.topic, record.schema_id)
                elif isinstance(record, Metadata):
                    _parse_metadata(collector, record.name, record.metadata, records_meta)
                elif isinstance(record, Attachment):
                    if getattr(record, "crc_ok", True):
                        attachments.setdefault(record.name, record.data)
                    else:
                        bad_attachments.add(record.name)
                        attachments.setdefault(record.name, record.data)
                elif isinstance(record, Chunk):
                    if METADATA_NAME not in records_meta:
                        if not _recover_identity(path, collector, records_meta, attachments):
                            raise _not_ours(path, "no 'deltasync' metadata record before the "
                                                  "data")
                        source = "topics"
                    if stop_after_attachments:
                        break
                    chunks += 1
                    try:  # a damaged chunk is reported and skipped; the scan goes on
                        _read_chunk(record, collector, records_meta, pending, hint, decode,
                                    get_chunk_data_stream)
                    except InputError:
                        raise
                    except Exception as exc:
                        collector.problem(
                            f"chunk {chunks} (t = {record.message_start_time / 1e9:g} .. "
                            f"{record.message_end_time / 1e9:g} s) is damaged "
                            f"({_short(exc)}); its messages are dropped")
                elif isinstance(record, Message):
                    pending.append((record.channel_id, record.log_time, record.data))
                elif isinstance(record, (DataEnd, Footer)):
                    finished = finished or isinstance(record, Footer)
        except InputError:
            raise
        except Exception as exc:  # a cut or damaged file: keep what was read so far
            if not finished:
                cut_reason = _cut_reason(exc)
        if cut_reason is not None and METADATA_NAME in records_meta \
                and not stop_after_attachments:
            # damaged in the middle of a finished file: its CRC-checked summary section still
            # says where every later chunk is
            resumed = _resume_from_summary(handle, size, last_good, collector, records_meta,
                                           pending, hint, decode, get_chunk_data_stream)
            if resumed:
                finished, cut_reason = True, None
        if finished and stream.count < size and cut_reason is None and not resumed:
            collector.problem(f"{size - stream.count} byte(s) after the MCAP footer")
    finally:
        handle.close()
    if METADATA_NAME not in records_meta and cut_reason is None and \
            _recover_identity(path, collector, records_meta, attachments):
        source = "topics"  # an unchunked file that lost its metadata
    data_crc_ok = getattr(reader, "data_crc_ok", None)
    if METADATA_NAME not in records_meta:
        if header is not None and header.profile != R.PROFILE:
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
    if stored is None and source == "topics":  # the stop event carries the same record
        stop = next((e for e in reversed(collector.events) if e.get("kind") == "stop"), None)
        if stop is not None:
            stored = {"status": stop.get("status", "unknown"),
                      "reason": stop.get("reason") or None, "summary": stop.get("summary"),
                      "last_step": int(stop.get("last_step", -1))}
    topics = {}
    topic_types = {}
    for cid, (topic, sid) in sorted(collector.channels.items()):
        topics[topic] = topics.get(topic, 0) + collector.counts.get(cid, 0)
        topic_types[topic] = collector.schemas.get(sid, "")
    bag = Bag(path=path, metadata=metadata, attachments=attachments, signals=signals,
              events=collector.events, topics=topics, finished=finished, cut_reason=cut_reason,
              complete_step=complete_step, problems=collector.problems, stored=stored,
              topic_types=topic_types, identity_source=source,
              bad_attachments=tuple(sorted(bad_attachments)),
              step_times=collector.step_times, step_sizes=collector.step_sizes)
    good = {name: data for name, data in attachments.items() if name not in bad_attachments}
    decoded = decode and not stop_after_attachments
    for text in integrity.cross_check(
            metadata, good, bad_attachments, stored if decoded else None,
            {cid: topic for cid, (topic, _) in collector.channels.items()} if decoded else {},
            collector.widths, collector.max_step):
        if text not in bag.problems:
            bag.problems.append(text)
    if decoded:
        _check_against_summary(bag)
    if data_crc_ok is False:  # last: the specific findings above say more
        bag.problems.append("the data section fails the CRC in DataEnd (the file was changed "
                            "after it was written)")
    return bag


def _recover_identity(path: str, collector, records_meta: dict, attachments: dict) -> bool:
    """The run's identity from its topics, for a bag whose metadata and attachments a tool
    dropped (rosbags-convert does): the start event's ``run`` record stands for the "deltasync"
    metadata, and the latched /deltasync/scenario and /deltasync/design messages for the
    attachments. False when the bag has none of them (it is not ours)."""
    from mcap.reader import make_reader

    wanted = {T.RECORDED_SCENARIO_TOPIC: SCENARIO_ATTACHMENT,
              T.RECORDED_DESIGN_TOPIC: DESIGN_ATTACHMENT}
    found, run = {}, None
    try:
        with open(path, "rb") as handle:
            messages = make_reader(handle).iter_messages(topics=[*wanted, T.EVENTS_TOPIC])
            for _schema, channel, message in messages:
                if channel.topic in wanted:
                    found.setdefault(wanted[channel.topic],
                                     decode_string(message.data).encode("utf-8"))
                elif run is None:
                    event = json.loads(decode_string(message.data))
                    if isinstance(event, dict) and event.get("kind") == "start":
                        run = event.get("run")
                if isinstance(run, dict) and len(found) == len(wanted):
                    break
    except Exception:
        return False
    if not isinstance(run, dict) or SCENARIO_ATTACHMENT not in found:
        return False
    metadata = {str(k): str(v) for k, v in run.items()}
    try:  # the start event is no more trusted than the metadata it stands for
        integrity.validate_metadata(metadata)
    except InputError as exc:
        raise _not_ours(path, str(exc)) from None
    records_meta[METADATA_NAME] = metadata
    collector.set_layout(metadata)
    for name, data in found.items():
        attachments.setdefault(name, data)
    return True


def _resume_from_summary(handle, size, failed_at, collector, records_meta, pending, hint, decode,
                         get_chunk_data_stream) -> bool:
    """Read the chunks after a damaged record through the summary's chunk indexes.

    Only when the file ends in a footer whose summary CRC holds; returns whether it did.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, ChunkIndex, Metadata, MetadataIndex

    if size < 8 + 29 + 8:
        return False
    handle.seek(size - 8 - 29)
    tail = handle.read(29 + 8)
    if tail[-8:] != R.MAGIC or tail[0] != R.FOOTER:
        return False
    summary_start, offsets_start, crc = struct.unpack_from("<QQI", tail, 9)
    footer_at = size - 8 - 29
    if not failed_at < summary_start <= footer_at:
        return False
    handle.seek(summary_start)
    body = handle.read(footer_at - summary_start)
    if crc != 0 and crc != zlib.crc32(body + tail[:9 + 16]):
        return False
    index, meta_index, pos = [], [], 0
    while pos + 9 <= len(body):
        op = body[pos]
        (length,) = struct.unpack_from("<Q", body, pos + 1)
        content = ReadDataStream(BytesIO(body[pos + 9: pos + 9 + length]))
        if op == R.CHUNK_INDEX:
            index.append(ChunkIndex.read(content))
        elif op == R.METADATA_INDEX:
            meta_index.append(MetadataIndex.read(content))
        pos += 9 + length
    later = [c for c in index if c.chunk_start_offset >= failed_at]
    collector.problem(f"the record at byte {failed_at} is damaged; the scan resumed at the "
                      f"next of the {len(index)} chunks the summary indexes")
    for number, entry in enumerate(later, start=len(index) - len(later) + 1):
        handle.seek(entry.chunk_start_offset + 9)
        raw = handle.read(entry.chunk_length - 9)
        try:
            chunk = Chunk.read(ReadDataStream(BytesIO(raw)))
            _read_chunk(chunk, collector, records_meta, pending, hint, decode,
                        get_chunk_data_stream)
        except InputError:
            raise
        except Exception as exc:
            collector.problem(f"chunk {number} (t = {entry.message_start_time / 1e9:g} .. "
                              f"{entry.message_end_time / 1e9:g} s) is damaged ({_short(exc)}); "
                              f"its messages are dropped")
    for entry in meta_index:
        if entry.offset >= failed_at and entry.name == SUMMARY_METADATA_NAME:
            handle.seek(entry.offset + 9)
            try:
                record = Metadata.read(ReadDataStream(BytesIO(handle.read(entry.length - 9))))
            except Exception:
                continue
            _parse_metadata(collector, record.name, record.metadata, records_meta)
    return True


def _read_chunk(record, collector, records_meta, pending, hint, decode,
                get_chunk_data_stream) -> None:
    """Decode one chunk (its CRC checked) into the collector."""
    stream, size = get_chunk_data_stream(record, validate_crc=True)
    buf = stream.read(size) if size else b""
    if len(buf) != record.uncompressed_size:
        raise ValueError("chunk size mismatch")
    runs, others = _walk(buf, hint)
    for op, content in others:
        _inner_record(collector, op, content, records_meta, pending)
    collector.add_messages(buf, runs, events_only=not decode)


def _short(exc: Exception) -> str:
    from deltasync_ros.inputs import one_line

    name = type(exc).__name__
    return "CRC mismatch" if "CRC" in name else one_line(f"{name}: {exc}", 120)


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
    if op == R.SCHEMA:
        rec = Schema.read(stream)
        collector.schemas.setdefault(rec.id, rec.name)
    elif op == R.CHANNEL:
        rec = Channel.read(stream)
        collector.add_channel(rec.id, rec.topic, rec.schema_id)
    elif op == R.METADATA:
        rec = Metadata.read(stream)
        _parse_metadata(collector, rec.name, rec.metadata, records_meta)


def _top_level_message(collector, cid, log_ns, payload) -> None:
    """A message record outside any chunk (not written by us, but valid MCAP)."""
    record = struct.pack("<BQHIQQ", R.MESSAGE, 22 + len(payload), cid, 0, log_ns, log_ns) + payload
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

