"""The packed telemetry sample: the kernel's telemetry and outputs of one agent in one row.

Its field list is computed from the kernel itself, so the agents (which pack it) and the
supervisor (which unpacks it) agree by construction.
"""

from __future__ import annotations

import numpy as np


def telemetry_fields(kernel, network_slots: int = 0) -> list:
    """(name, width or None) of the telemetry topic: the kernel telemetry in its order, then,
    with a network section (``network_slots`` > 0, the graph's largest in-degree), zeta_used
    (p), sample_age and lost (one per slot), then the published outputs (y, and x_hat when
    collaborative). Computed from the kernel itself, so the agents and the supervisor agree by
    construction."""
    state = kernel.initial_state(np.zeros((1, kernel.n)))
    sums = {name: np.zeros((1, kernel.dims[name])) for name in kernel.exchanged}
    values = dict(kernel.telemetry(state, np.zeros(1), sums))
    if network_slots:
        values["zeta_used"] = values["zeta"]
        values["sample_age"] = values["lost"] = np.zeros((1, int(network_slots)))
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

