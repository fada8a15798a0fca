"""The network model: delay, loss and publishing period of the exchanged samples (no rclpy).

The one home of the semantics of the scenario's ``network:`` section (README, "The network
model"), used by the reference engine and by the ROS agents' inboxes alike, so that every
engine and every process layout agrees bit for bit:

- a sample of agent j taken at step m travels on edge j->i and is usable by agent i from the
  first step whose time is >= t_m + delay_ji (``usable``; with a fixed dt: step m + D_ji; with
  ``simulation.step: adaptive`` the comparison is made in whole ticks, see ``NetworkHold``);
- it is lost with probability loss_ji, a pure function of (seed, j, i, m) (``loss_uniform``);
- agents publish at the first step whose time is >= each multiple of the period: step 0, and
  step m when (t_{m-1}, t_m] holds a multiple of it (``publishes``; a fixed dt: m % P == 0);
- agent i uses the newest usable, non-lost sample of each in-neighbour (``NetworkHold``); an
  edge with nothing yet contributes nothing to zeta_i, nor to the in-degree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from deltasync_ros.errors import ScenarioError
from deltasync_ros.kernel import in_degree, weighted_sum

NETWORK_KEYS = ("delay", "loss", "period", "seed", "edges")
EDGE_KEYS = ("from", "to", "delay", "loss")
# delay and period must be whole multiples of simulation.dt to this relative tolerance (the
# rule of t_final / dt): |x/dt - round(x/dt)| <= STEP_TOLERANCE * max(1, x/dt)
STEP_TOLERANCE = 1e-9
NETWORK_SIGNALS = ("zeta_used", "sample_age", "lost")  # telemetry and bag, with a network
MAX_HOLD_BYTES = 2 << 30  # the samples in transit that a run may keep (a delay of D steps
# keeps the last min(D, steps) + 1 samples of every slot)
# the continuous engine couples the agents' live signals: it has no samples to delay or lose
CONTINUOUS_REFUSAL = ("--engine continuous: the scenario has a network section (delay, loss, "
                      "period act on the exchanged samples of the lock-step engines); run it "
                      "with --engine lockstep or launch")


# -- the loss pattern: a counter-based hash ----------------------------------------------------
_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_MUL1 = np.uint64(0xBF58476D1CE4E5B9)
_MUL2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's output function (Steele, Lea and Flood 2014) on uint64, wrapping."""
    with np.errstate(over="ignore"):
        z = (z ^ (z >> _S30)) * _MUL1
        z = (z ^ (z >> _S27)) * _MUL2
        return z ^ (z >> _S31)


def _edge_key(seed: int, source, target) -> np.ndarray:
    """The step-independent part of ``loss_uniform``: h after seed, source and target."""
    with np.errstate(over="ignore"):  # the additions wrap modulo 2^64 by design
        h = _mix(np.asarray(np.uint64(int(seed))) + _GAMMA)
        for value in (source, target):
            h = _mix((h ^ np.asarray(value, dtype=np.int64).astype(np.uint64)) + _GAMMA)
    return h


def _uniform(key: np.ndarray, step) -> np.ndarray:
    with np.errstate(over="ignore"):  # wraps modulo 2^64 by design
        h = _mix((key ^ np.asarray(step, dtype=np.int64).astype(np.uint64)) + _GAMMA)
    return (h >> _S11).astype(np.float64) * (2.0 ** -53)


def loss_uniform(seed: int, source, target, step) -> np.ndarray:
    """u in [0, 1) of the sample of ``source`` taken at ``step`` on edge source->target.

    h = mix(seed + g); then h = mix((h ^ v) + g) for v = source, target, step (1-based agent
    ids, the 0-based step index; g = 0x9E3779B97F4A7C15, mix = splitmix64's output function),
    u = (h >> 11) 2^-53. A sample is lost when u < loss. Arrays broadcast; integer arithmetic
    only, so every engine, process and machine gets the same pattern.
    """
    return _uniform(_edge_key(seed, source, target), step)


# -- the one rule of when a sample is usable ---------------------------------------------------
def usable(t_sample: float, t_step: float, delay: float) -> bool:
    """Whether a sample taken at t_sample is usable at a step at t_step: t_step >= t_sample +
    delay (to STEP_TOLERANCE of the delay, for step times that are sums of step sizes).

    With a fixed dt this is exactly ``k >= m + D`` (D = delay / dt), which ``NetworkHold``
    evaluates in integers; this function is the rule for step times that are not k dt."""
    return t_step - t_sample >= delay * (1.0 - STEP_TOLERANCE)


def newest_usable_steps(times, k: int, delays) -> np.ndarray:
    """Per delay, the newest step m <= k whose sample is usable at step k by ``usable`` (-1:
    none), for the step times t_0..t_k (``times``, increasing)."""
    times = np.asarray(times[: k + 1], dtype=np.float64)
    limits = times[k] - np.asarray(delays, dtype=np.float64) * (1.0 - STEP_TOLERANCE)
    return np.searchsorted(times, limits, side="right") - 1


# -- the scenario section ----------------------------------------------------------------------
@dataclass(frozen=True)
class EdgeOverride:
    """One entry of ``network.edges``: the edge source->target (1-based ids) and what it
    overrides (None: the section's value)."""

    source: int
    target: int
    delay: float | None = None
    loss: float | None = None


@dataclass(frozen=True)
class NetworkSpec:
    """The validated ``network`` section; delays and period in seconds."""

    delay: float = 0.0
    loss: float = 0.0
    period: float | None = None  # None: every step (dt)
    seed: int = 0
    edges: tuple = ()  # EdgeOverride, in file order

    def __post_init__(self):
        object.__setattr__(self, "_by_edge", {(e.source, e.target): e for e in self.edges})

    def edge(self, source: int, target: int) -> tuple[float, float]:
        """(delay, loss) of the edge source->target."""
        override = self._by_edge.get((source, target))
        if override is None:
            return self.delay, self.loss
        return (self.delay if override.delay is None else override.delay,
                self.loss if override.loss is None else override.loss)

    def to_json(self) -> dict:
        return {"delay": self.delay, "loss": self.loss, "period": self.period,
                "seed": self.seed,
                "edges": [{"from": e.source, "to": e.target, "delay": e.delay, "loss": e.loss}
                          for e in self.edges]}


def whole_multiple(value: float, dt: float, path: str, unit: str = "simulation.dt") -> int:
    """value / dt as an integer, refused unless within STEP_TOLERANCE of one (``unit`` names
    dt in the message: simulation.dt, or the tick of an adaptive step)."""
    ratio = value / dt
    steps = round(ratio)
    if not math.isfinite(ratio) or abs(ratio - steps) > STEP_TOLERANCE * max(1.0, ratio):
        raise ScenarioError(f"{path}: expected a multiple of {unit}={dt:g} (to "
                            f"{STEP_TOLERANCE:g} relative), found {value:g} ({path.split('.')[-1]}"
                            f"/dt = {ratio:.6g})")
    return int(steps)


def check_hold_size(delay_steps: int, steps: int, slots: int, width: int, path: str) -> None:
    """Refuse a hold above MAX_HOLD_BYTES: (min(D, steps) + 1) samples of ``width`` floats in
    each of ``slots`` slots (agents times in-neighbours)."""
    nbytes = (min(int(delay_steps), int(steps)) + 1) * int(slots) * int(width) * 8
    if nbytes > MAX_HOLD_BYTES:
        raise ScenarioError(f"{path}: {delay_steps} steps of delay on {slots} edge slots keep "
                            f"~{nbytes / 1e9:.3g} GB of samples in transit; the limit is "
                            f"{MAX_HOLD_BYTES / 1e9:.3g} GB")


def parse_network(section, *, graph, dt: float, seed: int, steps: int = 0,
                  width: int = 1, unit: str = "simulation.dt") -> NetworkSpec | None:
    """Validate the ``network`` section (None when absent). ``graph`` checks the edges; the
    scenario's ``steps`` and the exchanged ``width`` (floats per sample) bound the hold.

    ``dt`` is the time grid the delays and the period must be whole multiples of: simulation.dt,
    or with ``step: adaptive`` the tick dt_min (``unit`` names it in the messages); ``steps``
    then counts the horizon in ticks (the most steps the run can take)."""
    from deltasync_ros.inputs import MAX_SEED, MAX_STEPS
    from deltasync_ros.scenario import _check_keys, _fail, _integer, _mapping, _number

    if section is None:
        return None
    section = _mapping(section, "network")
    _check_keys(section, NETWORK_KEYS, "network")

    def delay_of(value, path):
        delay = _number(value, path, nonnegative=True)
        if whole_multiple(delay, dt, path, unit) > MAX_STEPS:
            raise ScenarioError(f"{path}: {delay:g} s is more than {MAX_STEPS} steps of "
                                f"{unit}={dt:g}")
        return delay

    def loss_of(value, path):
        loss = _number(value, path, nonnegative=True)
        if loss > 1:
            raise _fail(path, "a probability in [0, 1]", value)
        return loss

    delay = delay_of(section.get("delay", 0.0), "network.delay")
    loss = loss_of(section.get("loss", 0.0), "network.loss")
    period = None
    if "period" in section:
        period = _number(section["period"], "network.period", positive=True)
        if whole_multiple(period, dt, "network.period", unit) < 1:
            raise _fail("network.period", f"at least {unit}={dt:g}", section["period"])
        if period / dt > MAX_STEPS:
            raise ScenarioError(f"network.period: {period:g} s is more than {MAX_STEPS} steps")
    net_seed = seed
    if "seed" in section:
        net_seed = _integer(section["seed"], "network.seed", minimum=0, maximum=MAX_SEED)
    edges = section.get("edges", [])
    if not isinstance(edges, list):
        raise _fail("network.edges", "a list of {from, to, delay, loss} mappings", edges)
    overrides, seen = [], set()
    for e, entry in enumerate(edges):
        path = f"network.edges[{e}]"
        entry = _mapping(entry, path)
        _check_keys(entry, EDGE_KEYS, path)
        for key in ("from", "to"):
            if key not in entry:
                raise ScenarioError(f"{path}.{key}: missing; expected an agent id 1..N")
        n = graph.number_of_nodes()
        source = _integer(entry["from"], f"{path}.from", minimum=1, maximum=n)
        target = _integer(entry["to"], f"{path}.to", minimum=1, maximum=n)
        if not graph.has_edge(source, target):
            raise ScenarioError(f"{path}: the graph has no edge {source}->{target} (agent "
                                f"{target} does not listen to agent {source})")
        if (source, target) in seen:
            raise ScenarioError(f"{path}: edge {source}->{target} is given twice")
        seen.add((source, target))
        if "delay" not in entry and "loss" not in entry:
            raise ScenarioError(f"{path}: expected delay and/or loss to override, found neither")
        overrides.append(EdgeOverride(
            source, target,
            delay_of(entry["delay"], f"{path}.delay") if "delay" in entry else None,
            loss_of(entry["loss"], f"{path}.loss") if "loss" in entry else None))
    spec = NetworkSpec(delay, loss, period, net_seed, tuple(overrides))
    longest = max([delay] + [e.delay for e in overrides if e.delay is not None])
    check_hold_size(whole_multiple(longest, dt, "network.delay", unit), steps,
                    graph.number_of_nodes() * max_in_degree(graph), width, "network.delay")
    return spec


# -- the hold: what the receiving agents use ---------------------------------------------------
@dataclass(frozen=True)
class UsedSamples:
    """What a batch of agents uses at step k: the sums and in-degrees for ``kernel.step``, and
    what is logged (ages in steps, the loss flags of the samples taken at step k)."""

    sums: dict
    degree: np.ndarray
    age: np.ndarray  # (agents, slots): k - m of the sample used; -1 none yet; NaN padding
    lost: np.ndarray  # (agents, slots): 1 lost, 0 delivered, NaN no sample (period, padding)


class NetworkHold:
    """The network as seen by a batch of receiving agents: per slot (in-neighbour j of agent
    i) a hold of the newest usable, non-lost sample of j.

    Parameters
    ----------
    spec : NetworkSpec
    agents : sequence of int
        The receiving agents' ids (1-based), one row each.
    rows : sequence of [(j, a_ij), ...]
        Each agent's own adjacency row, in-neighbours in increasing id order (the slots).
    dims : dict
        Exchanged signal -> its width (y: p, and xhat: n when collaborative).
    dt : float
        The time grid: the step (fixed), or the tick dt_min (``timed``); delay and period are
        whole multiples of it (D and P below count grid points).
    steps : int
        The most steps of the run (bounds how long a sample is kept): the horizon's steps, or
        with ``timed`` its ticks (every step at least one tick long).
    slots : int, optional
        Pad the slot dimension to this width (the bag's width: the graph's largest in-degree).
    timed : bool, optional
        Step times that are not k dt (``simulation.step: adaptive``): ``step`` then takes the
        time of step k as a whole number of ticks n_k, and the rules compare ticks exactly (no
        float sums): the sample of step m is usable at step k when n_m + D <= n_k, and published
        when m = 0 or (n_{m-1}, n_m] holds a multiple of P (the first step at or after each
        multiple of the period). With n_k = k both reduce to the fixed-step rules.

    ``step(k, sources, source_of, tick)`` is called once per step k = 0, 1, ... in order with
    the fresh samples of step k (``sources[name]``: (n_sources, width)) and the slot -> source
    row map; it returns the ``UsedSamples`` of step k. Only the slot order, the ids, the samples
    (and the step ticks) enter, so one agent alone and the same agent in any batch get the
    same bits.
    """

    def __init__(self, spec: NetworkSpec, agents, rows, dims: dict, dt: float, steps: int,
                 slots: int | None = None, timed: bool = False):
        from deltasync_ros.kernel import neighbour_slots

        self.spec = spec
        index, self.weights, self.mask = neighbour_slots(rows)
        width = self.weights.shape[1] if slots is None else max(int(slots), 1)
        if width < self.weights.shape[1]:
            raise ValueError(f"slots={slots}: below the largest in-degree {index.shape[1]}")
        pad = width - self.weights.shape[1]
        if pad:
            index = np.pad(index, ((0, 0), (0, pad)))
            self.weights = np.pad(self.weights, ((0, 0), (0, pad)))
            self.mask = np.pad(self.mask, ((0, 0), (0, pad)))
        count = len(rows)
        self.source_ids = np.where(self.mask, index + 1, 0)  # 1-based j of each slot
        self.target_ids = np.repeat(np.asarray(agents, np.int64)[:, None], width, axis=1)
        self.delay = np.zeros((count, width), np.int64)
        self.loss = np.zeros((count, width))
        for a, row in enumerate(rows):
            for s, (j, _w) in enumerate(row):
                delay, loss = spec.edge(int(j), int(agents[a]))
                self.delay[a, s] = whole_multiple(delay, dt, "network.delay")
                self.loss[a, s] = loss
        self.period = 1 if spec.period is None else whole_multiple(spec.period, dt,
                                                                   "network.period")
        # a sample is kept until it is usable: at most min(D, steps) steps (timed: every step is
        # at least one tick, so D ticks of delay hold at most D samples in transit)
        longest = int(self.delay.max(initial=0))
        check_hold_size(longest, steps, count * width, sum(dims.values()) or 1, "network.delay")
        self.keep = int(min(longest, int(steps))) + 1
        self.dims = dict(dims)
        self.ring = {name: None for name in dims}
        self.held = {name: np.zeros((count, width, d)) for name, d in dims.items()}
        self.held_step = np.full((count, width), -1, np.int64)
        self.next_k = 0
        self._key = _edge_key(spec.seed, self.source_ids, self.target_ids)  # per slot
        # the loss flags of the last ``keep`` steps: drawn once, when the sample is taken
        self._lost = np.zeros((self.keep, count, width), bool)
        self._rows = np.arange(count)[:, None]
        self._examined = np.full((count, width), -1, np.int64)  # newest step looked at
        self._cols = np.arange(width)[None, :]
        self.timed = bool(timed)
        # timed: n_m of the steps k - keep .. k (what the usable and published rules read)
        self._ticks = np.zeros(self.keep + 1, np.int64)
        self._last_tick = -1

    @property
    def slots(self) -> int:
        return self.weights.shape[1]

    def publishes(self, m) -> np.ndarray:
        """Whether agents publish the sample of step m (m a multiple of the period in steps;
        timed: the first step at or after a multiple of the period, ``published``). Timed, m
        must be one of the steps k - keep + 1 .. k of the last ``step(k, ...)``."""
        m = np.asarray(m)
        if not self.timed:
            return m % self.period == 0
        ring = self.keep + 1
        before = np.where(m > 0, self._ticks[(m - 1) % ring], -1)
        return published(self._ticks[m % ring], before, self.period)

    def lost(self, m) -> np.ndarray:
        """(agents, slots) bool: the sample of step m (per slot, an int array or a scalar) is
        lost on the slot's edge. Padding slots are never lost."""
        return self.mask & (_uniform(self._key, np.maximum(m, 0)) < self.loss)

    def newest_usable(self, k: int) -> np.ndarray:
        """Per slot, the newest step m whose sample is usable at step k (negative: none yet):
        k - D with a fixed dt (the integer form of ``usable``); timed, the largest m with
        n_m + D <= n_k (``newest_usable_steps`` in whole ticks). Every step is at least one
        tick, so that m >= k - D lies within the ``keep`` steps held."""
        if not self.timed:
            return k - self.delay
        ring = self.keep + 1
        low = max(0, k - self.keep + 1)
        a, b = low % ring, k % ring
        limit = self._ticks[b] - self.delay
        # the steps low..k in the ring: one or two increasing runs, counted without a copy
        if a <= b:
            count = np.searchsorted(self._ticks[a : b + 1], limit, side="right")
        else:
            count = (np.searchsorted(self._ticks[a:], limit, side="right")
                     + np.searchsorted(self._ticks[: b + 1], limit, side="right"))
        return low + count - 1

    def step(self, k: int, sources: dict, source_of: np.ndarray,
             tick: int | None = None) -> UsedSamples:
        """The samples used at step k, given the fresh samples of step k (see the class);
        ``tick``: n_k, the time of step k in ticks (timed only, increasing)."""
        if k != self.next_k:
            raise ValueError(f"network hold: step {k} after step {self.next_k - 1}")
        if self.timed:
            if tick is None or int(tick) <= self._last_tick:
                raise ValueError(f"network hold: step {k} at tick {tick} after tick "
                                 f"{self._last_tick}")
            self._last_tick = int(tick)
            self._ticks[k % (self.keep + 1)] = self._last_tick
        elif tick is not None and int(tick) != k:
            raise ValueError(f"network hold: step {k} at tick {tick} on a fixed step")
        self.next_k = k + 1
        source_of = np.asarray(source_of, np.int64)
        if source_of.shape[1] < self.slots:  # padding slots (masked) read row 0
            source_of = np.pad(source_of, ((0, 0), (0, self.slots - source_of.shape[1])))
        for name, values in sources.items():
            values = np.asarray(values, np.float64)
            if self.ring[name] is None:
                self.ring[name] = np.zeros((self.keep,) + values.shape)
            self.ring[name][k % self.keep] = values
        lost_now = self.lost(k)
        self._lost[k % self.keep] = lost_now
        # the samples that became usable since the last step: m in (examined, newest], the
        # newest published, non-lost one wins (a fixed dt: exactly one, m = k - D)
        newest = self.newest_usable(k)
        span = np.where(self.mask, newest - self._examined, 0)
        pick = np.full(newest.shape, -1, np.int64)
        for back in range(int(span.max(initial=0))):
            m = newest - back
            open_ = (back < span) & (pick < 0) & (m >= 0)
            m = np.where(open_, m, 0)
            ok = open_ & self.publishes(m) & ~self._lost[m % self.keep, self._rows, self._cols]
            pick = np.where(ok, m, pick)
        self._examined = np.maximum(self._examined, newest)
        delivered = pick >= 0
        if delivered.any():
            a, s = np.nonzero(delivered)
            taken = pick[a, s]
            for name in self.held:
                self.held[name][a, s] = self.ring[name][taken % self.keep, source_of[a, s]]
            self.held_step[a, s] = taken
        has = self.held_step >= 0  # implies mask
        sums = {name: weighted_sum(self.weights, held, has) for name, held in self.held.items()}
        degree = in_degree(self.weights, has)
        age = np.where(has, k - self.held_step, -1).astype(np.float64)
        age[~self.mask] = np.nan
        lost = lost_now.astype(np.float64)
        lost[~(self.mask & self.publishes(k))] = np.nan
        return UsedSamples(sums, degree, age, lost)


def network_telemetry(kernel, state, degree, true_sums, used_telemetry, used) -> dict:
    """The telemetry of t_k under a network section: the kernel's telemetry of the true
    neighbour sums (every agent's current output: what the delta verdict is about), plus
    ``zeta_used`` (the zeta_i the protocol used), ``sample_age`` and ``lost`` (``UsedSamples``).
    The agent nodes call it too, so both engines log the same bits."""
    telemetry = dict(kernel.telemetry(state, degree, true_sums))
    telemetry["zeta_used"] = used_telemetry["zeta"]
    telemetry["sample_age"] = used.age
    telemetry["lost"] = used.lost
    return telemetry


def published(tick, tick_before, period: int) -> np.ndarray:
    """Whether the sample of a step at ``tick`` (whose previous step is at ``tick_before``, -1
    for step 0) is published: (tick_before, tick] holds a multiple of ``period`` (all three in
    grid points). A fixed dt (tick = m) gives m % period == 0."""
    return np.asarray(tick) // period > np.asarray(tick_before) // period


def max_in_degree(graph) -> int:
    """The graph's largest in-degree, at least 1: the slot width of the network topics."""
    return max([d for _node, d in graph.in_degree()] + [1])


def loss_pattern(spec: NetworkSpec, graph, dt: float, steps: int, ticks=None) -> np.ndarray:
    """The ``lost`` flags of steps 0..steps for all N agents, (steps + 1, N, slots): what a
    bag of the run must record (1 lost, 0 delivered, NaN no sample), from the pure function.
    ``ticks``: n_0..n_steps, the step times in grid points dt (adaptive; default n_k = k)."""
    from deltasync_ros.graphs import in_neighbour_rows

    rows = [list(row) for row in in_neighbour_rows(graph)]
    hold = NetworkHold(spec, list(range(1, len(rows) + 1)), rows, {}, dt, steps,
                       slots=max_in_degree(graph))
    out = np.empty((steps + 1,) + hold.mask.shape)
    for k in range(steps + 1):
        lost = hold.lost(k).astype(np.float64)
        if ticks is None:
            sent = hold.publishes(k)
        else:
            sent = published(int(ticks[k]), int(ticks[k - 1]) if k else -1, hold.period)
        lost[~(hold.mask & sent)] = np.nan
        out[k] = lost
    return out


def loss_report(spec: NetworkSpec, graph, dt: float, lost: np.ndarray, ticks=None) -> dict:
    """What ``inspect`` adds to the summary's ``network`` object: the section's values, and the
    recorded loss pattern (steps 0..K) counted and checked against the one its seed gives
    (``ticks``: the step times in grid points dt, adaptive runs)."""
    lost = np.asarray(lost, np.float64)
    expected = loss_pattern(spec, graph, dt, lost.shape[0] - 1, ticks)
    sent = int(np.count_nonzero(~np.isnan(lost)))
    count = int(np.nansum(lost))
    same = bool(np.array_equal(np.isnan(lost), np.isnan(expected))
                and np.array_equal(np.nan_to_num(lost, nan=-1.0),
                                   np.nan_to_num(expected, nan=-1.0)))
    return {"samples": sent, "lost": count, "lost_fraction": count / sent if sent else None,
            "delay": spec.delay, "loss": spec.loss, "period": spec.period, "seed": spec.seed,
            "edge_overrides": len(spec.edges), "edges": int(graph.number_of_edges()),
            "pattern_matches_seed": same}

