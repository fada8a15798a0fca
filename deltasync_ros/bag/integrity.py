"""What makes a bag trustworthy as input: bounded metadata, CRCs, and cross-checks.

Metadata records carry no CRC of their own. So the ``deltasync`` metadata is range-checked before
anything is allocated from it, the data section is covered by the CRC in DataEnd, chunks and
attachments by their own CRCs, and the metadata is cross-checked against the CRC-protected
attachments (scenario.yaml, design.json), the stored summary and the data itself (channels,
widths, stamps), which also covers a cut file that has no DataEnd.
"""

from __future__ import annotations

import json
import math
import re
import struct
import zlib

from deltasync_ros.errors import InputError
from deltasync_ros.inputs import (
    MAX_AGENTS,
    MAX_MODEL_ORDER,
    MAX_STEPS,
    MAX_SUBSTEPS,
    MIN_POSITIVE,
    shown,
)

PROTOCOLS = ("noncollaborative", "collaborative")
_AGENT_TOPIC = re.compile(r"^/agent_(\d+)/([a-z_]+)$")


class CrcStream:
    """A file wrapper that keeps the CRC-32 and the count of every byte read through it.

    ``crc_before(n)`` is the CRC of everything but the last ``n`` bytes read (the MCAP data
    section CRC excludes the DataEnd record, whose 9-byte head the reader has just read).
    """

    def __init__(self, handle):
        self._handle = handle
        self.count = 0
        self._history = [(0, 0)]  # (count, crc) after each of the last reads

    def read(self, size: int = -1) -> bytes:
        data = self._handle.read(size)
        crc = zlib.crc32(data, self._history[-1][1])
        self.count += len(data)
        self._history.append((self.count, crc))
        del self._history[:-4]
        return data

    def crc_before(self, back: int) -> int | None:
        for count, crc in reversed(self._history):
            if count == self.count - back:
                return crc
        return None


def attachment_crc_ok(raw: bytes) -> bool:
    """The CRC of an Attachment record's content (zero means "not computed")."""
    if len(raw) < 4:
        return False
    (stored,) = struct.unpack_from("<I", raw, len(raw) - 4)
    return stored == 0 or stored == zlib.crc32(raw[:-4])


def _number(metadata: dict, key: str, kind=float):
    value = metadata.get(key)
    try:
        number = kind(value)
    except (TypeError, ValueError):
        raise InputError(f"the 'deltasync' metadata has no valid {key!r} "
                         f"(found {shown(value)})") from None
    if kind is float and not math.isfinite(number):
        raise InputError(f"the 'deltasync' metadata has a non-finite {key!r}")
    return number


def validate_metadata(metadata: dict) -> None:
    """Refuse metadata out of the bounds any run of ours can have, before it sizes anything.

    Raises ``InputError`` (the reader prefixes the path: "not a deltasync bag (...)").
    """
    n_agents = _number(metadata, "N", int)
    if not 1 <= n_agents <= MAX_AGENTS:
        raise InputError(f"the 'deltasync' metadata says N = {n_agents}; expected 1..{MAX_AGENTS}")
    if metadata.get("protocol") not in PROTOCOLS:
        raise InputError(f"the 'deltasync' metadata has protocol "
                         f"{shown(metadata.get('protocol'))}; expected one of "
                         f"{', '.join(PROTOCOLS)}")
    dt = _number(metadata, "dt")
    if not MIN_POSITIVE <= dt <= 1e12:
        raise InputError(f"the 'deltasync' metadata says dt = {dt:g}; expected "
                         f"[{MIN_POSITIVE:g}, 1e12]")
    steps = _number(metadata, "steps", int)
    if not 1 <= steps <= MAX_STEPS:
        raise InputError(f"the 'deltasync' metadata says steps = {steps}; expected "
                         f"1..{MAX_STEPS}")
    for key in ("d", "delta"):
        value = _number(metadata, key)
        if not value > 0:
            raise InputError(f"the 'deltasync' metadata says {key} = {value:g}; expected > 0")
    t_final = _number(metadata, "t_final")
    if not abs(t_final - steps * dt) <= 1e-9 * max(1.0, abs(t_final)):
        raise InputError(f"the 'deltasync' metadata says t_final = {t_final:g} but "
                         f"steps * dt = {steps * dt:g}")
    for key in ("p", "n", "q"):
        if key in metadata:
            value = _number(metadata, key, int)
            if not 1 <= value <= MAX_MODEL_ORDER:
                raise InputError(f"the 'deltasync' metadata says {key} = {value}; expected "
                                 f"1..{MAX_MODEL_ORDER}")
    if "network_slots" in metadata:
        slots = _number(metadata, "network_slots", int)
        if not 1 <= slots <= n_agents:
            raise InputError(f"the 'deltasync' metadata says network_slots = {slots}; expected "
                             f"1..N = {n_agents}")
    if "substeps" in metadata:
        substeps = _number(metadata, "substeps", int)
        if not 1 <= substeps <= MAX_SUBSTEPS:
            raise InputError(f"the 'deltasync' metadata says substeps = {substeps}; expected "
                             f"1..{MAX_SUBSTEPS}")
        if "nodes_per_step" in metadata and \
                _number(metadata, "nodes_per_step", int) != 2 * substeps + 1:
            raise InputError("the 'deltasync' metadata has nodes_per_step != 2 substeps + 1")


def _same(a, b) -> bool:
    try:
        return float(a) == float(b)
    except (TypeError, ValueError):
        return a == b


def cross_check(metadata: dict, attachments: dict, bad_attachments: set, stored: dict | None,
                channels: dict, widths: dict, max_step: int) -> list:
    """Disagreements between the metadata and what protects or carries the data.

    Parameters
    ----------
    metadata : the "deltasync" metadata record.
    attachments : name -> bytes, of the attachments whose CRC holds.
    bad_attachments : names of the attachments whose CRC fails.
    stored : the parsed "deltasync.summary" record (status, summary) or None.
    channels : channel id -> topic.
    widths : signal -> the set of component counts seen in its messages.
    max_step : the largest step any sample is stamped with (-1 without samples).
    """
    problems = [f"attachment {name}: CRC mismatch (the attachment is damaged)"
                for name in sorted(bad_attachments)]
    n_agents = int(metadata["N"])
    protocol = metadata["protocol"]
    design = _json(attachments.get("design.json"))
    if isinstance(design, dict):
        for key in ("protocol", "d", "delta"):
            if key in design and not _same(design[key], metadata.get(key)):
                problems.append(f"the metadata says {key} = {shown(metadata.get(key))} but the "
                                f"design attachment says {shown(design[key])}")
    scenario = _scenario(attachments.get("scenario.yaml"))
    if isinstance(scenario, dict):
        graph, sim = scenario.get("graph"), scenario.get("simulation") or {}
        proto = scenario.get("protocol")
        if isinstance(graph, dict) and isinstance(graph.get("n"), int) \
                and graph["n"] != n_agents:
            problems.append(f"the metadata says N = {n_agents} but the scenario attachment has "
                            f"graph.n = {graph['n']}")
        if isinstance(proto, dict) and proto.get("kind") != protocol:
            problems.append(f"the metadata says protocol {shown(protocol)} but the scenario "
                            f"attachment has {shown(proto.get('kind'))}")
        if isinstance(proto, dict) and "d" in proto and not _same(proto["d"], metadata["d"]):
            problems.append(f"the metadata says d = {metadata['d']} but the scenario attachment "
                            f"has protocol.d = {shown(proto['d'])}")
        if isinstance(sim, dict):
            adaptive = metadata.get("step") == "adaptive"
            checked = (("substeps", 1), ("seed", 0)) if adaptive else \
                (("dt", 0.01), ("substeps", 1), ("seed", 0))
            if adaptive:  # the largest step is dt_max (or dt); the metadata's dt is the tick
                largest = sim.get("dt_max", sim.get("dt", 0.01))
                if not _same(largest, metadata.get("dt_max")):
                    problems.append(f"the metadata says dt_max = {shown(metadata.get('dt_max'))} "
                                    f"but the scenario attachment has {shown(largest)}")
            for key, default in checked:
                if key in metadata and not _same(sim.get(key, default), metadata[key]):
                    problems.append(f"the metadata says {key} = {metadata[key]} but the scenario "
                                    f"attachment has simulation.{key} = "
                                    f"{shown(sim.get(key, default))}")
    summary = (stored or {}).get("summary")
    if isinstance(summary, dict):
        for key in ("N", "protocol", "dt", "d", "delta"):
            if key in summary and not _same(summary[key], metadata.get(key)):
                problems.append(f"the metadata says {key} = {shown(metadata.get(key))} but the "
                                f"stored summary says {shown(summary[key])}")
        if (stored or {}).get("status") == "ok":
            # adaptive: the metadata counts the horizon in ticks, the summary the steps taken
            keys = ("t_final",) if metadata.get("step") == "adaptive" else ("steps", "t_final")
            for key in keys:
                if key in summary and not _same(summary[key], metadata.get(key)):
                    problems.append(f"the metadata says {key} = {shown(metadata.get(key))} but "
                                    f"the stored summary of the finished run says "
                                    f"{shown(summary[key])}")
    agents = set()
    for topic in channels.values():
        match = _AGENT_TOPIC.match(topic)
        if match:
            agents.add(int(match.group(1)))
    if agents and (max(agents) != n_agents or len(agents) != n_agents):
        problems.append(f"the metadata says N = {n_agents} but the bag has channels for "
                        f"{len(agents)} agents (up to agent_{max(agents)})")
    expected = {"y": "p", "zeta": "p", "xhat": "n"}
    for name, key in expected.items():
        if key in metadata and widths.get(name) and widths[name] != {int(metadata[key])}:
            problems.append(f"the metadata says {key} = {metadata[key]} but {name} samples have "
                            f"{sorted(widths[name])} components")
    if "q" in metadata and "nodes_per_step" in metadata and widths.get("w"):
        want = int(metadata["q"]) * int(metadata["nodes_per_step"])
        if widths["w"] != {want}:
            problems.append(f"the metadata says q * nodes_per_step = {want} but w samples have "
                            f"{sorted(widths['w'])} components")
    if max_step > int(metadata["steps"]):
        problems.append(f"samples are stamped up to step {max_step} but the metadata plans "
                        f"{metadata['steps']} steps")
    return problems


def _json(data: bytes | None):
    if data is None:
        return None
    try:
        return json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError):
        return None


def _scenario(data: bytes | None):
    if data is None:
        return None
    from deltasync_ros.inputs import load_yaml

    try:
        return load_yaml(data.decode("utf-8"), "scenario.yaml")
    except (UnicodeDecodeError, InputError):
        return None
