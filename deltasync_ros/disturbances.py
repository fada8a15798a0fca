"""Bounded disturbances w_i(t) in R^q acting on the agents (q = number of columns of E).

``build_disturbance`` turns a scenario's ``disturbance`` section into a ``Disturbance`` that the
simulator (``sample_all``) and each agent (``sample``) evaluate with bit-identical results.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from deltasync_ros.errors import DisturbanceError
from deltasync_ros.inputs import (
    MAX_MAGNITUDE,
    MAX_SEED,
    MAX_TABLE_BYTES,
    decode_text,
    read_input_file,
    shown,
    shown_path,
)

KINDS = ("chirp", "sawtooth", "zero", "constant", "sinusoid", "random", "table")
RANDOM_TERMS = 32  # sinusoids per component of the "random" disturbance

_MISSING = object()


class Disturbance:
    """A disturbance w_i(t) in R^q for agents i = 1..N.

    Subclasses implement ``_evaluate`` with elementwise float64 operations only (no
    reductions across samples), so every entry is computed by the same sequence of
    operations whatever the batch: ``sample(i, t)`` is moreover taken from the very array
    that ``sample_all(t)`` returns, so ``sample_all(t)`` equals the stacked ``sample(i, t)``
    bit for bit.

    Attributes
    ----------
    kind : str
        One of ``KINDS``.
    n_agents : int
        Number of agents N.
    q : int
        Dimension of each w_i.
    """

    kind = ""

    def __init__(self, n_agents: int, q: int):
        self.n_agents = n_agents
        self.q = q
        self._all_agents = np.arange(1, n_agents + 1, dtype=np.int64)
        self._last_all: tuple[str, np.ndarray] | None = None  # (t.hex(), sample_all(t))

    def _evaluate(self, agents: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Values for agent ids ``agents`` (shape (k,)) at times ``t`` (shape (m,)): (m, k, q)."""
        raise NotImplementedError

    def describe(self) -> str:
        """One line describing the disturbance, for logs."""
        raise NotImplementedError

    def _checked(self, agents: np.ndarray, t: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            values = np.asarray(self._evaluate(agents, t), dtype=np.float64)
        finite = np.isfinite(values)
        if not finite.all():
            where = np.argwhere(~finite)[0]
            raise DisturbanceError(
                f"disturbance: non-finite sample {float(values[tuple(where)])!r} for agent "
                f"{int(agents[where[1]])} at t={float(t[where[0]])!r} ({self.kind})"
            )
        return values

    @staticmethod
    def _times(t) -> np.ndarray:
        times = np.asarray(t, dtype=np.float64)
        if times.ndim > 1:
            raise DisturbanceError(
                f"disturbance: t must be a number or a 1-D array, got shape {times.shape}"
            )
        times = times.reshape(-1)
        if not np.isfinite(times).all():
            bad = float(times[~np.isfinite(times)][0])
            raise DisturbanceError(f"disturbance: sample time t={bad!r} is not finite")
        return times

    def sample_all(self, t: float) -> np.ndarray:
        """w_i(t) of every agent.

        Parameters
        ----------
        t : float
            Time.

        Returns
        -------
        numpy.ndarray, shape (N, q), float64
            Row i - 1 is w_i(t); identical (bit for bit) to ``sample(i, t)``.
        """
        if np.ndim(t) != 0:
            raise DisturbanceError(
                f"disturbance: sample_all takes a scalar t, got shape {np.shape(t)}"
            )
        times = self._times(t)
        key = float(times[0]).hex()  # exact, and tells -0.0 from 0.0
        cached = self._last_all
        if cached is None or cached[0] != key:
            values = self._checked(self._all_agents, times)[0]
            values.flags.writeable = False
            self._last_all = cached = (key, values)
        return cached[1].copy()

    def sample_nodes(self, times: np.ndarray) -> np.ndarray:
        """w_i at several times for every agent, shape (N, len(times), q), in one evaluation.

        The same elementwise formula as ``sample_all``, so ``out[:, j]`` equals
        ``sample_all(times[j])`` bit for bit (the engines use it for the RK4 nodes of a step).
        """
        values = self._checked(self._all_agents, self._times(times))
        return np.ascontiguousarray(np.transpose(values, (1, 0, 2)))

    def sample(self, agent: int, t: float | np.ndarray) -> np.ndarray:
        """w_agent(t).

        Parameters
        ----------
        agent : int
            Agent id in 1..N.
        t : float or numpy.ndarray of shape (m,)
            Time or times.

        Returns
        -------
        numpy.ndarray
            Shape (q,) for a scalar ``t`` (row ``agent - 1`` of ``sample_all(t)``), shape
            (m, q) for an array ``t``.

        Raises
        ------
        DisturbanceError
            For a bad agent id, a non-finite time or a non-finite sample.
        """
        is_integer = isinstance(agent, numbers.Integral) and not isinstance(agent, bool)
        if not (is_integer and 1 <= agent <= self.n_agents):
            shown = int(agent) if is_integer else repr(agent)
            raise DisturbanceError(f"disturbance: agent {shown} out of range 1..{self.n_agents}")
        if np.ndim(t) == 0:
            return self.sample_all(t)[int(agent) - 1]
        times = self._times(t)
        return self._checked(np.array([int(agent)], dtype=np.int64), times)[:, 0, :]


def _repeat_components(values: np.ndarray, q: int) -> np.ndarray:
    """(m, k) -> (m, k, q): the same value on every component."""
    return np.repeat(values[:, :, np.newaxis], q, axis=2)


class ChirpDisturbance(Disturbance):
    """The paper's (w_i): w_i(t) = sin(0.1 i t + 0.01 t^2) on every component."""

    kind = "chirp"

    def _evaluate(self, agents, t):
        i = agents.astype(np.float64)[np.newaxis, :]
        tt = t[:, np.newaxis]
        return _repeat_components(np.sin(0.1 * i * tt + 0.01 * (tt * tt)), self.q)

    def describe(self):
        return f"chirp: w_i(t) = sin(0.1 i t + 0.01 t^2) on each of q={self.q} components"


class SawtoothDisturbance(Disturbance):
    """The paper's (w_i2): w_i(t) = i t - round(i t) on every component.

    ``round`` is ``numpy.round``: halves go to the even integer, so the value at i t = k + 1/2
    is +1/2 for even k and -1/2 for odd k. The values lie in [-1/2, 1/2].
    """

    kind = "sawtooth"

    def _evaluate(self, agents, t):
        it = agents.astype(np.float64)[np.newaxis, :] * t[:, np.newaxis]
        return _repeat_components(it - np.round(it), self.q)

    def describe(self):
        return (
            f"sawtooth: w_i(t) = i t - round(i t) (round half to even) on each of "
            f"q={self.q} components"
        )


class ConstantDisturbance(Disturbance):
    """w_i(t) = value for every agent and time (``zero`` is the case value = 0)."""

    def __init__(self, n_agents: int, q: int, value: np.ndarray, kind: str = "constant"):
        super().__init__(n_agents, q)
        self.kind = kind
        self.value = value

    def _evaluate(self, agents, t):
        return np.broadcast_to(self.value, (len(t), len(agents), self.q)).copy()

    def describe(self):
        if self.kind == "zero":
            return f"zero: w_i(t) = 0 (q={self.q})"
        return f"constant: w_i(t) = {self.value.tolist()}"


class SinusoidDisturbance(Disturbance):
    """w_i(t) = amplitude sin(frequency t + phase + (i - 1) phase_step), per component."""

    kind = "sinusoid"

    def __init__(self, n_agents, q, amplitude, frequency, phase, phase_step):
        super().__init__(n_agents, q)
        self.amplitude = amplitude
        self.frequency = frequency
        self.phase = phase
        self.phase_step = phase_step
        # Row i - 1: the phase of agent i, computed once.
        self._agent_phase = phase + (self._all_agents - 1).astype(np.float64)[:, None] * phase_step

    def _evaluate(self, agents, t):
        tt = t[:, np.newaxis, np.newaxis]
        phase = self._agent_phase[agents - 1][np.newaxis, :, :]
        return self.amplitude * np.sin(self.frequency * tt + phase)

    def describe(self):
        return (
            f"sinusoid: amplitude {self.amplitude.tolist()}, frequency "
            f"{self.frequency.tolist()} rad/s, phase {self.phase.tolist()} + (i-1) * "
            f"{self.phase_step.tolist()}"
        )


class RandomDisturbance(Disturbance):
    """Seeded bounded band-limited noise: a finite sum of sinusoids per agent and component.

    w_i,c(t) = sum_k a_k sin(omega_k t + phi_k), k = 1..RANDOM_TERMS, with omega_k uniform
    in (0, bandwidth], phi_k uniform in [0, 2 pi) and a_k > 0 drawn uniformly in [0.5, 1)
    and scaled so that sum_k a_k = amplitude, hence |w_i,c(t)| <= amplitude for all t. The
    parameters of (agent i, component c) come from ``numpy.random.default_rng([seed, i, c])``
    (c = 1..q): deterministic, independent of N, and w is smooth in t, so an integrator can
    sample it anywhere. The terms are added one by one in a fixed order (never with a
    reduction, whose order depends on the array layout).
    """

    kind = "random"
    _CHUNK = 2048  # times evaluated at once, bounds the (times, terms, agents, q) temporary

    def __init__(self, n_agents, q, amplitude: float, bandwidth: float, seed: int):
        super().__init__(n_agents, q)
        self.amplitude = amplitude
        self.bandwidth = bandwidth
        self.seed = seed
        shape = (RANDOM_TERMS, n_agents, q)  # term first: term slices are contiguous
        self._frequency = np.empty(shape)
        self._phase = np.empty(shape)
        self._weight = np.empty(shape)
        for agent in range(1, n_agents + 1):
            for component in range(1, q + 1):
                rng = np.random.default_rng([seed, agent, component])
                raw = rng.uniform(0.5, 1.0, RANDOM_TERMS)
                cell = (slice(None), agent - 1, component - 1)
                self._frequency[cell] = bandwidth * (1.0 - rng.random(RANDOM_TERMS))
                self._phase[cell] = rng.uniform(0.0, 2.0 * np.pi, RANDOM_TERMS)
                self._weight[cell] = amplitude * raw / raw.sum()

    def _evaluate(self, agents, t):
        if len(agents) == self.n_agents and np.array_equal(agents, self._all_agents):
            frequency, phase, weight = self._frequency, self._phase, self._weight
        else:
            rows = agents - 1
            frequency = self._frequency[:, rows, :]
            phase = self._phase[:, rows, :]
            weight = self._weight[:, rows, :]
        total = np.empty((len(t), len(agents), self.q))
        for start in range(0, len(t), self._CHUNK):
            chunk = t[start : start + self._CHUNK, np.newaxis, np.newaxis, np.newaxis]
            waves = np.sin(frequency * chunk + phase)  # (times, terms, agents, q)
            partial = weight[0] * waves[:, 0]
            for term in range(1, RANDOM_TERMS):
                partial = partial + weight[term] * waves[:, term]
            total[start : start + self._CHUNK] = partial
        return total

    def describe(self):
        return (
            f"random: band-limited noise, |w| <= {self.amplitude:g}, bandwidth "
            f"{self.bandwidth:g} rad/s, seed {self.seed}, {RANDOM_TERMS} sinusoids per component"
        )


class TableDisturbance(Disturbance):
    """Tabulated w_i(t): linear interpolation in t, held constant outside the table's range.

    Each agent uses its own rows if the file has any, otherwise the rows with agent 0 (or an
    empty agent field), which apply to all agents.
    """

    kind = "table"

    def __init__(self, n_agents, q, path: Path, tables: dict[int, tuple[np.ndarray, np.ndarray]]):
        super().__init__(n_agents, q)
        self.path = path
        self._tables = tables  # agent (0 = all) -> (times (r,), values (r, q))
        self._source = {
            agent: (agent if agent in tables else 0) for agent in range(1, n_agents + 1)
        }

    def _evaluate(self, agents, t):
        values = np.empty((len(t), len(agents), self.q))
        computed: dict[int, np.ndarray] = {}
        for column, agent in enumerate(agents.tolist()):
            source = self._source[agent]
            if source not in computed:
                times, table = self._tables[source]
                computed[source] = np.stack(
                    [np.interp(t, times, table[:, c]) for c in range(self.q)], axis=-1
                )
            values[:, column, :] = computed[source]
        return values

    def describe(self):
        rows = sum(len(times) for times, _ in self._tables.values())
        own = sorted(agent for agent in self._tables if agent != 0)
        shared = "rows for all agents" if 0 in self._tables else "no shared rows"
        return (
            f"table: {self.path} ({rows} rows, {shared}, own rows for {len(own)} agents, "
            f"linear interpolation, held outside the range)"
        )


# ----------------------------------------------------------------------------- spec parsing


def _number(spec: Mapping, key: str, default=_MISSING, minimum=None, positive=False) -> float:
    value = spec.get(key, default)
    if value is _MISSING:
        raise DisturbanceError(f"disturbance.{key}: missing; expected a finite number")
    is_real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    try:
        finite = is_real and math.isfinite(value)
    except OverflowError:  # an integer beyond float range
        finite = False
    if not finite:
        raise DisturbanceError(f"disturbance.{key}: expected a finite number, got {shown(value)}")
    value = float(value)
    if abs(value) > MAX_MAGNITUDE:
        raise DisturbanceError(
            f"disturbance.{key}: expected a number in [-{MAX_MAGNITUDE:g}, {MAX_MAGNITUDE:g}], "
            f"got {value!r}"
        )
    if positive and value <= 0.0:
        raise DisturbanceError(f"disturbance.{key}: expected a number > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise DisturbanceError(f"disturbance.{key}: expected a number >= {minimum}, got {value!r}")
    return value


def _vector(spec: Mapping, key: str, q: int, default=_MISSING, minimum=None) -> np.ndarray:
    """A number or a list of q numbers as a float64 array of shape (q,)."""
    value = spec.get(key, default)
    if value is _MISSING:
        raise DisturbanceError(
            f"disturbance.{key}: missing; expected a number or a list of {q} numbers"
        )
    if isinstance(value, (list, tuple, np.ndarray)):
        if len(value) != q:
            raise DisturbanceError(
                f"disturbance.{key}: expected a number or a list of {q} numbers, "
                f"got {len(value)} entries"
            )
        entries = [_number({key: entry}, key, minimum=minimum) for entry in value]
        return np.array(entries, dtype=np.float64)
    return np.full(q, _number({key: value}, key, minimum=minimum), dtype=np.float64)


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise DisturbanceError(f"disturbance: {name} must be an integer >= 1, got {value!r}")
    return int(value)


def _read_table(path: Path, n_agents: int, q: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Parse and validate a disturbance table (header ``t,agent,w1[,w2,...]``).

    The file must be a regular UTF-8 file of at most MAX_TABLE_BYTES; every value finite and
    |value| <= MAX_MAGNITUDE.
    """
    if not path.exists():
        raise DisturbanceError(f"disturbance.file: no such file {shown_path(path)}")
    where = f"disturbance.file: {shown_path(path)}"
    data = read_input_file(path, "disturbance table", MAX_TABLE_BYTES, error=DisturbanceError)
    text = decode_text(data, where, "disturbance table", error=DisturbanceError)
    try:
        return _parse_table(text, where, n_agents, q)
    except csv.Error as exc:
        raise DisturbanceError(f"{where}: not a CSV table: {exc}") from None


def _parse_table(text: str, where: str, n_agents: int, q: int) -> dict:
    expected = ["t", "agent"] + [f"w{c}" for c in range(1, q + 1)]
    with io.StringIO(text, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader, None)
        header = [name.strip() for name in header] if header is not None else None
        if header != expected:
            raise DisturbanceError(
                f"{where}: header {shown(','.join(header or []))}; expected "
                f"{','.join(expected)!r}"
            )
        rows: dict[int, list[tuple[float, list[float]]]] = {}
        for line, record in enumerate(reader, start=2):
            if not record or all(not field.strip() for field in record):
                continue
            if len(record) != len(expected):
                raise DisturbanceError(
                    f"{where} line {line}: {len(record)} fields; expected {len(expected)}"
                )
            try:
                numbers_ = [float(record[0])] + [float(field) for field in record[2:]]
            except ValueError:
                raise DisturbanceError(
                    f"{where} line {line}: {shown(record)} has a non-numeric t or w value"
                ) from None
            if not all(math.isfinite(x) for x in numbers_):
                raise DisturbanceError(
                    f"{where} line {line}: non-finite value in {shown(record)}")
            if not all(abs(x) <= MAX_MAGNITUDE for x in numbers_):
                raise DisturbanceError(
                    f"{where} line {line}: a value above {MAX_MAGNITUDE:g} in magnitude in "
                    f"{shown(record)}")
            agent_field = record[1].strip()
            try:
                agent = int(agent_field) if agent_field else 0
            except ValueError:
                raise DisturbanceError(
                    f"{where} line {line}: agent {shown(agent_field)}; expected an integer in "
                    f"0..{n_agents} (0 or empty = all agents)"
                ) from None
            if not 0 <= agent <= n_agents:
                raise DisturbanceError(
                    f"{where} line {line}: agent {agent} out of range 0..{n_agents}"
                )
            previous = rows.setdefault(agent, [])
            if previous and numbers_[0] <= previous[-1][0]:
                raise DisturbanceError(
                    f"{where} line {line}: t={numbers_[0]!r} for agent {agent} does not "
                    f"increase (previous t={previous[-1][0]!r}); expected strictly increasing t"
                )
            previous.append((numbers_[0], numbers_[1:]))
    if not rows:
        raise DisturbanceError(f"{where}: no data rows; expected at least one")
    if 0 not in rows:
        missing = [agent for agent in range(1, n_agents + 1) if agent not in rows]
        if missing:
            raise DisturbanceError(
                f"{where}: no rows for agent {missing[0]} and no rows for all agents (agent 0)"
            )
    return {
        agent: (
            np.array([time for time, _ in entries], dtype=np.float64),
            np.array([values for _, values in entries], dtype=np.float64).reshape(-1, q),
        )
        for agent, entries in rows.items()
    }


def build_disturbance(
    spec: Mapping, n_agents: int, q: int, base_dir: str | Path | None = None
) -> Disturbance:
    """Build the disturbance described by a scenario's ``disturbance`` section.

    Parameters
    ----------
    spec : mapping
        ``spec["kind"]`` is one of ``KINDS``:

        * ``"chirp"``: w_i(t) = sin(0.1 i t + 0.01 t^2) on every component (the paper's w_i).
        * ``"sawtooth"``: w_i(t) = i t - round(i t), numpy rounding (half to even), on every
          component (the paper's w_i2).
        * ``"zero"``: w_i(t) = 0.
        * ``"constant"``: ``value`` (a number or a list of q numbers).
        * ``"sinusoid"``: ``amplitude`` (>= 0), ``frequency`` (rad/s), optional ``phase``
          (default 0) and ``phase_step`` (default 0): w_i(t) = amplitude sin(frequency t +
          phase + (i - 1) phase_step); each a number or a list of q numbers.
        * ``"random"``: ``amplitude`` (>= 0), ``bandwidth`` (rad/s, > 0), ``seed`` (int >= 0):
          see :class:`RandomDisturbance`; |w| <= amplitude.
        * ``"table"``: ``file``, a CSV with header ``t,agent,w1[,w2,...]`` (q w-columns;
          agent 0 or empty = all agents), relative to ``base_dir``; see
          :class:`TableDisturbance`.
    n_agents : int
        Number of agents N.
    q : int
        Dimension of w_i (columns of E).
    base_dir : str or Path, optional
        Directory that a relative ``file`` is resolved against (default: the working
        directory).

    Returns
    -------
    Disturbance

    Raises
    ------
    DisturbanceError
        For an unknown kind or a missing or bad parameter (one line, naming
        ``disturbance.<key>``).
    """
    if not isinstance(spec, Mapping):
        raise DisturbanceError(
            f"disturbance: expected a mapping with a 'kind' key, got {shown(spec)}")
    n_agents = _positive_int(n_agents, "n_agents")
    q = _positive_int(q, "q")
    kind = spec.get("kind", _MISSING)
    if kind is _MISSING:
        raise DisturbanceError(f"disturbance.kind: missing; expected one of {', '.join(KINDS)}")
    if kind == "chirp":
        return ChirpDisturbance(n_agents, q)
    if kind == "sawtooth":
        return SawtoothDisturbance(n_agents, q)
    if kind == "zero":
        return ConstantDisturbance(n_agents, q, np.zeros(q), kind="zero")
    if kind == "constant":
        return ConstantDisturbance(n_agents, q, _vector(spec, "value", q))
    if kind == "sinusoid":
        return SinusoidDisturbance(
            n_agents,
            q,
            amplitude=_vector(spec, "amplitude", q, minimum=0.0),
            frequency=_vector(spec, "frequency", q),
            phase=_vector(spec, "phase", q, default=0.0),
            phase_step=_vector(spec, "phase_step", q, default=0.0),
        )
    if kind == "random":
        seed = spec.get("seed", _MISSING)
        if (isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0
                or seed > MAX_SEED):
            found = "missing" if seed is _MISSING else f"got {shown(seed)}"
            raise DisturbanceError(
                f"disturbance.seed: expected an integer in 0..{MAX_SEED}, {found}")
        return RandomDisturbance(
            n_agents,
            q,
            amplitude=_number(spec, "amplitude", minimum=0.0),
            bandwidth=_number(spec, "bandwidth", positive=True),
            seed=int(seed),
        )
    if kind == "table":
        file = spec.get("file", _MISSING)
        if not isinstance(file, (str, Path)) or not str(file):
            found = "missing" if file is _MISSING else f"got {shown(file)}"
            raise DisturbanceError(f"disturbance.file: expected a CSV file path, {found}")
        path = Path(file)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return TableDisturbance(n_agents, q, path, _read_table(path, n_agents, q))
    raise DisturbanceError(
        f"disturbance.kind: unknown kind {shown(kind)}; expected one of {', '.join(KINDS)}"
    )
