"""The checks of an incoming step sample, shared by the agents and the supervisor.

A sample that is not byte for byte the expected one goes through ``check_step_sample``: its
layout, its frame_id 'k=<step>', its step (gap, duplicate) and its stamp t_k.
"""

from __future__ import annotations

import struct

from deltasync_ros.kernel import step_time
from deltasync_ros.wire import topics
from deltasync_ros.wire.cdr import WireError, stamp_ns


class SampleError(Exception):
    """A bad step sample: ``kind`` is "bad_sample" or "sequence"; ``fields`` go to the report."""

    def __init__(self, kind: str, message: str, **fields):
        super().__init__(message)
        self.kind, self.fields = kind, fields


def check_step_sample(wire, buf, label: str, expected: int, dt: float, who: str,
                      t_k: float | None = None, stamp_out: list | None = None):
    """The values of ``buf`` on topic ``label`` if it is the step-``expected`` sample, None for a
    hello; raises SampleError naming ``who`` (e.g. "agent 3") otherwise.

    t_k is the step's time (default k dt; a varying step gives it). With ``stamp_out`` (a list)
    the stamp is not checked but appended to it, for a reader that learns t_k later."""
    try:
        frame, stamp, values = wire.decode(buf)
    except (WireError, ValueError, struct.error) as exc:
        raise SampleError("bad_sample", f"{who}: bad sample on {label}: {exc}") from None
    if values is None:
        return None
    k = topics.parse_step_frame_id(frame)
    if k is None:
        raise SampleError("bad_sample", f"{who}: sample on {label} with frame_id {frame!r}, "
                          f"expected 'k=<step>'")
    if k != expected:
        what = "gap" if k > expected else "duplicate or out-of-order sample"
        raise SampleError("sequence", f"{who}: {what} on {label}: expected step k={expected}, "
                          f"found k={k}", step=expected, found=k)
    if stamp_out is not None:
        stamp_out.append(stamp)
        return values
    want = stamp_ns(step_time(k, dt) if t_k is None else t_k)
    if stamp != want:
        raise SampleError("bad_sample", f"{who}: sample k={k} on {label} stamped {stamp} ns, "
                          f"expected t_k = {want} ns")
    return values
