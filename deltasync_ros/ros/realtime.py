"""The real-time mode of a distributed run (``launch --realtime``): free-running on the wall clock.

Sim time t maps to wall time T0 + t / R (R = ``rtf``, T0 the epoch the supervisor hands out in
"start"), the same for every process. Each agent process, at step k:

1. at wall(t_k) publishes y_i(t_k) (and x_hat_i): the sample is *taken* then;
2. at wall(t_k) + PHASE dt / R takes, for each in-neighbour, the newest sample of a step
   m <= k that has arrived over DDS (a later one waits until the agent's own time reaches it;
   an edge with nothing yet contributes nothing to zeta_i nor to the in-degree);
3. logs the age of every sample it uses, R (u - wall(t_m)) in sim seconds (u: the wall time of
   use), and how late it is, then steps its plant and protocol to t_k+1 (``kernel.step``).

A step whose computation ends after wall(t_k+1) is an *overrun*. No lock-step and no flow
control: the exchanged samples go best effort with a short history (a late sample is older
information, never a stall). The supervisor streams w of step k from wall(t_k) - W dt / R on,
records what arrives, and judges delta on the true zeta_i(t_k) from every agent's y_i(t_k).
"""

from __future__ import annotations

import math
import struct
import time

import numpy as np

from deltasync_ros.kernel import in_degree, neighbour_slots, step_time, weighted_sum
from deltasync_ros.wire import topics
from deltasync_ros.wire.cdr import JointStateWire, stamp_ns

PHASE = 0.5  # the control is computed half a period after the samples are taken
START_LEAD_S = 1.0  # T0 is this far after "start" (wall): every process hears it first
TIMING_GRACE_S = 2.0  # after the last telemetry: how long to wait for the last timing rows
REALTIME_EXCHANGE = {"reliability": "best_effort", "history": "keep_last",
                     "durability": "volatile", "depth": 16}
# per agent and step: how late the inputs were taken (wall s), ||zeta_i|| as used, whether the
# step overran (1.0: its computation ended after wall(t_k+1)), how many neighbour samples used
# were of an earlier step than the agent's own (stale) and how many edges had none yet
# (missing), then age_1..age_s per slot
TIMING_FIELDS = ("late_s", "zeta_used_norm", "overrun", "stale", "missing")


def exchange_qos():
    """The rclpy profile of the exchanged samples in real time (y_j, x_hat_j)."""
    from deltasync_ros.ros.qos import qos_profile

    return qos_profile(REALTIME_EXCHANGE)


def timing_topic(agents) -> str:
    """The timing of every agent of a process at t_k, process -> supervisor (real time only)."""
    return f"{topics.group_prefix(agents)}/realtime"


def timing_labels(slots: int) -> list:
    return list(TIMING_FIELDS) + [f"age_{s + 1}" for s in range(slots)]


def slot_width(rows) -> int:
    """The neighbour slots of a process hosting agents with these adjacency rows."""
    return neighbour_slots(rows)[1].shape[1]


class Clock:
    """Sim time <-> wall time (time.time(), shared by the processes of one machine)."""

    def __init__(self, epoch: float, rtf: float, dt: float):
        self.epoch, self.rtf, self.dt = float(epoch), float(rtf), float(dt)

    def wall(self, t: float) -> float:
        return self.epoch + t / self.rtf

    def due(self, k: int) -> float:
        return self.wall(step_time(k, self.dt))

    def sim_age(self, wall_now: float, t_sample: float) -> float:
        """How old a sample taken at t_sample is at wall_now, in sim seconds."""
        return (wall_now - self.epoch) * self.rtf - t_sample


# -- agents ------------------------------------------------------------------------------------
def sample_handler(host, entry):
    """The real-time handler of one neighbour input: every step sample (any k) is kept with
    its arrival time; hellos before the start, foreign writers are dropped as in lock-step."""
    from deltasync_ros.ros.agent_node import AgentFault
    from deltasync_ros.ros.inbox import publisher_gid

    dt = host.dt

    def handle(buf, info):
        if not host._admitted(entry, buf, publisher_gid(info)):
            return
        arrived = time.time()
        try:
            frame, stamp, values = entry.wire.decode(buf)
        except (ValueError, struct.error) as exc:
            raise AgentFault(entry.listeners[0], "bad_sample",
                             f"agent {entry.listeners[0]}: bad sample on {entry.label}: "
                             f"{exc}") from None
        if values is None:
            entry.hello = True
            return
        k = topics.parse_step_frame_id(frame)
        if k is None or stamp != stamp_ns(step_time(k, dt)):
            raise AgentFault(entry.listeners[0], "bad_sample",
                             f"agent {entry.listeners[0]}: sample on {entry.label} with frame_id "
                             f"{frame!r} stamped {stamp} ns")
        entry.hello = True
        entry.queue.append((k, np.array(values), arrived))

    return handle


class AgentLoop:
    """The free-running loop of one agent process (``AgentHost.run_steps`` in real time).

    Per neighbour slot it holds the newest sample it may use. Without a network section that
    is the newest arrived sample of a step m <= k; with one, the section acts on top of DDS: a
    sample that arrived at wall time r is usable from r + delay / R on, it is lost by the
    section's pattern (the same pure function of (seed, edge, m) as in lock-step), and only
    the samples of the period's steps count. y and x_hat of an edge are used from one step m.
    """

    def __init__(self, host, epoch: float):
        self.host = host
        self.clock = Clock(epoch, host.rtf, host.dt)
        count, width = host.weights.shape
        self.count, self.width = count, width
        self.timing_wire = JointStateWire(topics.group_labels(host.ids, timing_labels(width)))
        self.overruns = 0
        self.net = host.network  # a NetworkHold (its delays, losses, period), or None
        self.held_m = np.full((count, width), -1, np.int64)
        self.held = {name: np.zeros((count, width, host.kernel.dims[name]))
                     for name in host.kernel.exchanged}
        self.delay_wall = np.zeros((count, width))
        if self.net is not None:
            self.delay_wall = self.net.delay[:, :width] * host.dt / host.rtf
        # where each slot's neighbour lives: a row of this process's own outputs (it is
        # hosted here: its sample of t_k is known at t_k), or (remote group, index in it)
        local = len(host.ids)
        block = {}
        base = local
        for group in host.remote_groups:
            for r in range(len(group)):
                block[base + r] = (group, r)
            base += len(group)
        self.source = {}  # (a, s) -> ("local", row) or (group, r)
        self.listeners = {}  # group -> [(a, s)]: the slots its samples feed
        for a in range(count):
            for s in range(width):
                if not host.mask[a, s]:
                    continue
                row = int(host.gather[a, s])
                if row < local:
                    self.source[(a, s)] = ("local", row)
                else:
                    group, r = block[row]
                    self.source[(a, s)] = (group, r)
                    self.listeners.setdefault(group, []).append((a, s))
        self._slots = {group: tuple(np.array(index, np.int64) for index in zip(*slots,
                                                                               strict=True))
                       for group, slots in self.listeners.items()}  # (rows, cols) per group
        self.local = {}  # step m -> this process's own outputs of t_m (for hosted neighbours)
        # the loss flags of every slot for the samples of step m (``net.lost(m)``), hashed once
        # per step m rather than once per sample and slot; older steps are dropped (and
        # hashed again should a sample of theirs still arrive: a pure function of m)
        self._lost = {}
        self._lost_keep = 0 if self.net is None else (
            int(self.net.delay.max(initial=0)) + int(self.net.period)
            + REALTIME_EXCHANGE["depth"])

    def _lost_at(self, m: int) -> np.ndarray:
        flags = self._lost.get(m)
        if flags is None:
            flags = self._lost[m] = self.net.lost(m)
        return flags

    def _usable(self, a: int, s: int, m: int, arrived: float, k: int, now: float) -> bool:
        if m > k or m <= self.held_m[a, s]:
            return False
        if self.net is None:
            return True
        if arrived + self.delay_wall[a, s] > now or m % self.net.period:
            return False
        return not self._lost_at(m)[a, s]

    def _wanted(self, m: int, rows, cols, held) -> bool:
        """Whether a sample of step m may still be used by one of the slots (rows, cols) it
        feeds, which hold the samples of steps ``held``: it is newer, and with a network
        section also of a publishing step and not lost on that slot (so that an edge that
        never delivers does not keep every sample)."""
        if self.net is None:
            return m > held.min()
        if m % self.net.period:
            return False
        return bool(np.any((m > held) & ~self._lost_at(m)[rows, cols]))

    def _select(self, k: int, now: float, taken: dict) -> None:
        """Update the held sample of every slot at step k (wall time ``now``); ``taken``: the
        wall time at which this process's own samples of step m were taken (published)."""
        host = self.host
        names = host.kernel.exchanged
        for (a, s), (group, r) in self.source.items():
            if group == "local":  # hosted here: its samples are known when they are taken
                queues = {name: [(m, None, wall) for m, wall in taken.items()]
                          for name in names}
            else:
                queues = {name: host.inputs[(name, group)].queue for name in names}
            found = None
            for name in names:  # the steps m every exchanged signal has usable
                steps = {m for m, _v, wall in queues[name]
                         if self._usable(a, s, m, wall, k, now)}
                found = steps if found is None else found & steps
            if not found:
                continue
            m = max(found)
            for name in names:
                if group == "local":
                    values = self.local[m][name][r]
                else:
                    dim = host.kernel.dims[name]
                    values = next(v for mm, v, _w in queues[name] if mm == m)
                    values = np.asarray(values).reshape(len(group), dim)[r]
                self.held[name][a, s] = values
            self.held_m[a, s] = m
        for group, (rows, cols) in self._slots.items():  # forget what no slot can use any more
            held = self.held_m[rows, cols]
            for name in names:
                entry = host.inputs[(name, group)]
                kept = [item for item in entry.queue if self._wanted(item[0], rows, cols, held)]
                entry.queue.clear()
                entry.queue.extend(kept)
        for m in [m for m in self._lost if m < k - self._lost_keep]:
            del self._lost[m]

    def _wait_until(self, wall: float, last_heard: float) -> float:
        host = self.host
        while True:
            left = wall - time.time()
            if left <= 0:
                return last_heard
            if host.inbox.poll(min(left, 0.25)):
                last_heard = time.monotonic()
            host._check_signals()
            if host.stopped is not None:
                from deltasync_ros.ros.agent_node import _Stopped

                raise _Stopped()

    def run(self) -> None:
        from deltasync_ros.ros.agent_node import AgentFault
        from deltasync_ros.wire.telemetry import pack_telemetry

        host, clock = self.host, self.clock
        kernel, dt, substeps = host.kernel, host.dt, host.substeps
        weights, mask = host.weights, host.mask
        last_heard = time.monotonic()
        outputs = kernel.outputs(host.state)
        taken = {}  # step m -> the wall time this process's own samples of t_m were taken
        keep = 1 + (0 if self.net is None else int(self.net.delay.max(initial=0))
                    + int(self.net.period))
        k = 0
        while True:
            last_heard = self._wait_until(clock.due(k), last_heard)
            host._publish_outputs(k, outputs)  # the samples of t_k are taken now
            taken[k] = time.time()
            self.local[k] = {name: np.array(outputs[name]) for name in kernel.exchanged}
            for m in [m for m in taken if m < k - keep]:
                del taken[m], self.local[m]
            last_heard = self._wait_until(clock.due(k) + PHASE * dt / clock.rtf, last_heard)
            host.inbox.drain()
            used_at = time.time()
            self._select(k, used_at, taken)
            live = mask & (self.held_m >= 0)
            stale = np.count_nonzero(live & (self.held_m < k), axis=1)
            ages = np.where(live, clock.sim_age(used_at, self.held_m * dt), np.nan)
            samples = self.held
            self._counts = np.stack([stale, np.count_nonzero(mask & ~live, axis=1)], axis=1)
            degree = in_degree(weights, live)
            sums = {name: weighted_sum(weights, samples[name], live) for name in kernel.exchanged}
            telemetry = kernel.telemetry(host.state, degree, sums)
            if self.net is not None:  # what the bag's network topics record
                telemetry = dict(telemetry, **self._network_fields(k, telemetry, live))
            rows = pack_telemetry(host.fields, telemetry, outputs)
            stamp = stamp_ns(step_time(k, dt))
            host.telemetry_pub.publish(host.telemetry_wire.encode(k, stamp, rows))
            late = used_at - (clock.due(k) + PHASE * dt / clock.rtf)
            if k == host.steps:
                self._timing(k, stamp, late, telemetry, ages, overrun=False)
                return
            while not host.w_input.queue:  # w of step k: streamed W steps ahead
                last_heard = host._wait(last_heard)
            w_nodes = host.w_input.queue.popleft().reshape(host.w_shape)
            stepped = kernel.step(host.state, degree, sums, w_nodes, dt, substeps)
            bad = kernel.divergence(stepped, host.bound)
            if bad is not None:
                index, detail = bad
                agent = host.ids[index]
                raise AgentFault(agent, "diverged", f"agent {agent} diverged at "
                                 f"t={step_time(k + 1, dt):.6g}: {detail}", step=k + 1,
                                 t=step_time(k + 1, dt), detail=detail)
            overrun = time.time() > clock.due(k + 1)
            self.overruns += overrun
            self._timing(k, stamp, late, telemetry, ages, overrun)
            host.state = stepped
            k += 1
            host.k = k
            outputs = kernel.outputs(host.state)

    def _network_fields(self, k: int, telemetry: dict, live) -> dict:
        """zeta_used, sample_age (k - m in steps, -1 none, NaN padding) and lost (the pattern
        of the samples taken at t_k), padded to the network topics' width."""
        net, width = self.net, self.width
        age = np.full(net.mask.shape, math.nan)
        age[:, :width] = np.where(live, k - self.held_m, -1)
        age[~net.mask] = math.nan
        lost = net.lost(k).astype(np.float64)
        lost[~(net.mask & net.publishes(k))] = math.nan
        return {"zeta_used": telemetry["zeta"], "sample_age": age, "lost": lost}

    def _timing(self, k: int, stamp: int, late: float, telemetry: dict, ages, overrun) -> None:
        count = self.count
        row = np.concatenate([np.full((count, 1), late),
                              np.asarray(telemetry["zeta_norm"]).reshape(count, 1),
                              np.full((count, 1), float(overrun)), self._counts, ages], axis=1)
        self.host.timing_pub.publish(self.timing_wire.encode(k, stamp, row))


# -- supervisor --------------------------------------------------------------------------------
class TimingRecord:
    """What the supervisor gathers of the agents' timing: every age, lateness, overruns, and
    the log file (one line per used sample)."""

    def __init__(self, supervisor, log_path: str | None):
        from deltasync_ros.graphs import in_neighbours

        self.sup = supervisor
        graph = supervisor.scenario.build_graph()
        self.rows = {i: [j for j, _ in in_neighbours(graph, i)]
                     for i in range(1, supervisor.N + 1)}
        self.widths = [slot_width([list(in_neighbours(graph, i)) for i in g])
                       for g in supervisor.groups]
        self.wires = [JointStateWire(topics.group_labels(g, timing_labels(w)))
                      for g, w in zip(supervisor.groups, self.widths, strict=True)]
        self.ages = []
        self.late = []
        self.overruns = self.stale = self.missing = 0
        self.hello = [False] * len(supervisor.groups)
        self.last_k = [-1] * len(supervisor.groups)
        self.log = None
        if log_path:
            self.log = open(log_path, "w", encoding="utf-8", buffering=1 << 16)  # noqa: SIM115
            self.log.write("k,t,agent,late_s,zeta_used_norm,overrun,stale,missing,neighbour,"
                           "age_s\n")

    def handler(self, h: int):
        group = self.sup.groups[h]
        wire, width, dt = self.wires[h], self.widths[h], self.sup.dt
        shape = (len(group), len(TIMING_FIELDS) + width)

        topic = timing_topic(group)

        def handle(buf, info):
            from deltasync_ros.ros.inbox import publisher_gid

            started = self.sup.tel_gids[h] is not None
            legitimate = self.sup.writers.get(topic)
            if started and legitimate and publisher_gid(info) != bytes.fromhex(legitimate):
                return  # a foreign writer's timing is not the run's
            try:
                frame, stamp, values = wire.decode(buf)
            except (ValueError, struct.error):
                return  # not ours to judge: the telemetry's checks fail a bad writer
            self.hello[h] = True
            if values is None:
                return
            k = topics.parse_step_frame_id(frame)
            if k is None:
                return
            self.last_k[h] = max(self.last_k[h], k)
            values = values.reshape(shape)
            self.late.append(values[:, 0].copy())
            self.overruns += int(np.count_nonzero(values[:, 2]))
            self.stale += int(values[:, 3].sum())
            self.missing += int(values[:, 4].sum())
            ages = values[:, len(TIMING_FIELDS):]
            self.ages.append(ages[np.isfinite(ages)])
            if self.log is not None:
                t = step_time(k, dt)
                lines = []
                for a, agent in enumerate(group):
                    late, used = float(values[a, 0]), float(values[a, 1])
                    over, stale, missing = (int(v) for v in values[a, 2:5])
                    head = f"{k},{t!r},{agent},{late!r},{used!r},{over},{stale},{missing}"
                    row = self.rows[agent]
                    if not row:
                        lines.append(f"{head},,\n")
                    for s, j in enumerate(row):
                        age = values[a, len(TIMING_FIELDS) + s]
                        shown = "" if not math.isfinite(age) else repr(float(age))
                        lines.append(f"{head},{j},{shown}\n")
                self.log.write("".join(lines))

        return handle

    def close(self) -> None:
        if self.log is not None:
            self.log.close()
            self.log = None

    def summary(self, rtf: float, w_sent_late: int) -> dict:
        """The ``realtime`` object of the run summary."""
        ages = np.concatenate(self.ages) if self.ages else np.zeros(0)
        late = np.concatenate(self.late) if self.late else np.zeros(0)

        def pct(values, q):
            return float(np.percentile(values, q)) if values.size else None

        return {"rtf": rtf, "phase": PHASE,
                "age_p50_s": pct(ages, 50), "age_p99_s": pct(ages, 99),
                "age_max_s": float(ages.max()) if ages.size else None,
                "age_min_s": float(ages.min()) if ages.size else None,
                "samples_used": int(ages.size),
                "late_p99_s": pct(late, 99),
                "late_max_s": float(late.max()) if late.size else None,
                "overruns": self.overruns, "agent_steps": int(late.size),
                "samples_stale": self.stale, "samples_missing": self.missing,
                "w_sent_late": w_sent_late}


def true_signals(wiring, C, outputs: dict) -> dict:
    """zeta_i(t_k) = sum_j a_ij (y_i - y_j) from every agent's current output (and ||C zeta~_i||
    from x_hat when collaborative): what the delta verdict is about."""
    sums = wiring.sums(outputs)
    degree = wiring.degree[:, None]
    zeta = degree * np.asarray(outputs["y"]) - sums["y"]
    out = {"zeta": zeta, "zeta_norm": np.linalg.norm(zeta, axis=1)}
    if "xhat" in outputs:
        tilde = degree * np.asarray(outputs["xhat"]) - sums["xhat"]
        out["czeta_tilde_norm"] = np.linalg.norm(tilde @ np.asarray(C).T, axis=1)
    return out


def run_supervisor(sup, bag, acc, last, wall0, live=None) -> None:
    """The supervisor's loop in real time: stream w on the wall clock, record what arrives."""
    from deltasync_ros.ros.supervisor_node import (
        PROGRESS_INTERVAL_S,
        RunFailure,
        _ids,
    )
    from deltasync_ros.wire.telemetry import unpack_telemetry

    steps, dt, window = sup.steps, sup.dt, sup.window
    clock = Clock(sup.epoch, sup.rtf, dt)
    wiring = sup.wiring  # the supervisor's (built once, on first use)
    C = sup.design.model.C
    sent = {}
    next_w = 0
    w_sent_late = 0
    next_k = 0
    last_progress = time.monotonic()
    last_emit = 0.0
    diverged_at = None
    while next_k <= steps:
        now = time.time()
        while next_w < steps and clock.due(next_w - window) <= now:
            if now > clock.due(next_w):
                w_sent_late += 1
            sent[next_w] = sup._send_w(next_w)
            next_w += 1
        wait = 0.05 if next_w >= steps else max(0.0, min(0.05, clock.due(next_w - window)
                                                          - time.time()))
        sup.inbox.poll(wait)
        sup._check_notes(next_k)
        advanced = False
        while True:
            slot = sup.pending.get(next_k)
            if slot is None or slot[1] < len(sup.groups):
                break
            del sup.pending[next_k]
            telemetry, outputs = unpack_telemetry(sup.fields, slot[0], sup.output_names)
            telemetry = dict(telemetry, **true_signals(wiring, C, outputs))
            acc.update(next_k, telemetry)
            t = step_time(next_k, dt)
            if bag is not None:
                bag.sample(next_k, t, outputs, telemetry)
            if live is not None:
                live.sample(next_k, t, outputs, telemetry)
            if next_k < steps:
                times, w_nodes = sent.pop(next_k)[:2]  # (times, w_nodes, dt_k)
                if bag is not None:
                    bag.disturbance(next_k, times, w_nodes)
                if live is not None:
                    live.disturbance(next_k, times, w_nodes)
            last["k"], last["telemetry"] = next_k, telemetry
            next_k += 1
            advanced = True
        mono = time.monotonic()
        if advanced:
            last_progress = mono
            if mono - last_emit >= PROGRESS_INTERVAL_S or next_k > steps:
                last_emit = mono
                sup.emit("progress", k=next_k - 1, steps=steps,
                         wall=time.perf_counter() - wall0)
            continue
        if bag is not None:
            bag.poll()
        diverged_at = sup.check_divergence(next_k, mono, diverged_at)
        if mono - last_progress > sup.progress_timeout + 2.0 * dt / clock.rtf:
            behind = [g for h, g in enumerate(sup.groups) if sup.tel_expected[h] <= next_k]
            missing = [i for g in behind for i in g]
            raise RunFailure(f"no progress for {sup.progress_timeout:g} s at step k={next_k}: "
                             f"no telemetry from agents {_ids(missing)} (hung or lost)",
                             kind="timeout", agents=missing, step=next_k)
    sup.w_sent_late = w_sent_late
    # an agent publishes its timing of t_k after its telemetry: wait for the last rows
    deadline = time.monotonic() + TIMING_GRACE_S
    while min(sup.timing.last_k) < steps and time.monotonic() < deadline:
        sup.inbox.poll(0.05)
