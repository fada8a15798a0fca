"""A live view of a run in Foxglove: the bag's per-agent topics over the Foxglove WebSocket
protocol (foxglove-sdk), decimated in wall time.

The bridge is a sink like the bag writer: the supervisor (or an engine) calls
``sample(k, t, outputs, telemetry)`` at every t_k and ``disturbance(k, times, w_nodes)`` for
every step. It serves the topics a bag has (``/agent_<i>/rho``, ``/agent_<i>/zeta_norm``, ...;
docs/wire-format.md) with the same ``ros2msg`` schemas and the same CDR payloads, stamped with
the sim time, so Foxglove decodes and plots them as it does a bag. Decimation: at most ``rate``
sample times per wall second are forwarded (all topics of one t_k together, so a snapshot is
consistent across agents), plus the last one; a topic no client subscribes to costs nothing.
"""

from __future__ import annotations

import time

import numpy as np

DEFAULT_PORT = 8765
DEFAULT_RATE_HZ = 20.0
DEFAULT_HOST = "127.0.0.1"


class FoxgloveBridge:
    """Serves a run's per-agent topics to Foxglove clients (see the module docstring).

    Parameters
    ----------
    layout : deltasync_ros.bag.layout.BagLayout
        Agents, dimensions and protocol of the run (the bag's topics).
    steps : int
        The run's last step (always forwarded).
    port : int
        TCP port; 0 lets the system choose (``self.port`` is the one in use).
    rate : float
        Forwarded sample times per wall second.
    host : str
        Interface to listen on (default loopback only).
    name : str
        The server name clients show.
    """

    def __init__(self, layout, *, steps: int, port: int = DEFAULT_PORT,
                 rate: float = DEFAULT_RATE_HZ, host: str = DEFAULT_HOST,
                 name: str = "deltasync", clock=time.monotonic):
        import foxglove
        from foxglove import Channel, Context, Schema

        from deltasync_ros.wire import cdr, messages

        if not (rate > 0 and np.isfinite(rate)):
            raise ValueError(f"--foxglove-rate: expected a number > 0, found {rate}")
        self.layout, self.steps, self.rate = layout, int(steps), float(rate)
        self.period = 1.0 / self.rate
        self.clock = clock
        self._cdr = cdr
        self.context = Context()
        self.server = foxglove.start_server(name=name, host=host, port=int(port),
                                            context=self.context)
        self.port, self.host = self.server.port, host
        schemas = {}
        for type_name in (messages.JOINT_STATE, messages.FLOAT64):
            schemas[type_name] = Schema(name=type_name, encoding="ros2msg",
                                        data=messages.message_definition(type_name).encode())
        self.channels = {}  # signal -> [Channel of agent 1..N]
        self.labels = {}
        for signal in layout.signals:
            labels = layout.labels(signal)
            type_name = messages.FLOAT64 if labels is None else messages.JOINT_STATE
            self.labels[signal] = labels
            self.channels[signal] = [
                Channel(f"/agent_{i}/{signal}", schema=schemas[type_name],
                        message_encoding="cdr", context=self.context)
                for i in range(1, layout.n_agents + 1)]
        self._last_sent = None
        self.forwarded_k = None
        self.samples_forwarded = 0
        self.messages = 0

    @classmethod
    def for_run(cls, scenario, design, **options) -> FoxgloveBridge:
        """A bridge for a run of ``scenario`` (options: steps, port, rate, host, name)."""
        from deltasync_ros.bag.layout import BagLayout

        return cls(BagLayout.for_run(scenario, design), **options)

    @property
    def topics(self) -> list:
        return [c.topic() for chans in self.channels.values() for c in chans]

    def _due(self, k: int) -> bool:
        now = self.clock()
        if k >= self.steps or self._last_sent is None or now - self._last_sent >= self.period:
            self._last_sent = now
            return True
        return False

    def _log(self, signal: str, values, ns: int) -> None:
        cdr, labels = self._cdr, self.labels[signal]
        for agent, channel in enumerate(self.channels[signal]):
            if not channel.has_sinks():
                continue
            if labels is None:
                payload = cdr.encode_float64(float(values[agent]))
            else:
                payload = cdr.encode_joint_state(ns, labels, np.ravel(values[agent]))
            channel.log(payload, log_time=ns)
            self.messages += 1

    def sample(self, k: int, t: float, outputs: dict, telemetry: dict) -> None:
        """The samples of all agents at t_k, forwarded when due."""
        if not self._due(k):
            return
        ns = int(round(float(t) * 1e9))
        sources = {**telemetry, **outputs}
        for signal in self.channels:
            if signal in sources:
                self._log(signal, np.asarray(sources[signal], dtype=np.float64), ns)
        self.forwarded_k = int(k)
        self.samples_forwarded += 1

    def disturbance(self, k: int, times, w_nodes) -> None:
        """w of step k, forwarded with the sample of t_k when that one was."""
        if k != self.forwarded_k or "w" not in self.channels:
            return
        w = np.asarray(w_nodes, dtype=np.float64).reshape(self.layout.n_agents, -1)
        self._log("w", w, int(round(float(times[0]) * 1e9)))

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:
            pass
