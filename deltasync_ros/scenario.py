"""Scenario files: the YAML schema (documented in the README), validated as a whole.

``load_scenario`` reads a file, checks every key of every section (even those that only later
stages consume) and returns frozen dataclasses. Every problem is one ``ScenarioError`` line
naming the key path, what was expected and what was found.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from deltasync_ros import inputs
from deltasync_ros.errors import DisturbanceError, GraphError, ModelError, ScenarioError
from deltasync_ros.inputs import (
    MAX_AGENTS,
    MAX_EDGES,
    MAX_MAGNITUDE,
    MAX_MODEL_ORDER,
    MAX_RK4_STEPS,
    MAX_SEED,
    MAX_STEPS,
    MAX_SUBSTEPS,
    finite_number,
    shown,
)

PROTOCOL_KINDS = ("noncollaborative", "collaborative")
TOP_LEVEL_KEYS = ("name", "description", "model", "protocol", "graph", "disturbance", "simulation",
                  "network")
REQUIRED_SECTIONS = ("model", "protocol", "graph", "disturbance")
MODEL_KEYS = ("A", "B", "C", "E")
PROTOCOL_KEYS = {
    "noncollaborative": ("kind", "d", "delta", "S", "T", "H1", "rho0"),
    "collaborative": ("kind", "d", "delta", "eta", "epsilon", "Q", "rho0", "alpha0",
                      "precompensator"),
}
GRAPH_KEYS = {
    "vicsek": ("kind", "n", "directed"),
    "circulant": ("kind", "n", "offsets", "directed"),
    "disconnected": ("kind", "n"),
    "edges": ("kind", "n", "edges", "directed"),
}
DISTURBANCE_KEYS = {
    "chirp": ("kind",),
    "sawtooth": ("kind",),
    "zero": ("kind",),
    "constant": ("kind", "value"),
    "sinusoid": ("kind", "amplitude", "frequency", "phase", "phase_step"),
    "random": ("kind", "amplitude", "bandwidth", "seed"),
    "table": ("kind", "file"),
}
SIMULATION_KEYS = ("t_final", "dt", "seed", "x0", "substeps", "divergence_bound", "hold", "step",
                   "dt_max", "dt_min", "tolerance")
STEP_KINDS = ("fixed", "adaptive")
ADAPTIVE_KEYS = ("dt_max", "dt_min", "tolerance")
DT_MIN_RATIO = 512  # step: adaptive: dt_min defaults to dt_max / 512
DEFAULT_TOLERANCE = 2.5e-3  # step: adaptive: the hold error per step, relative (docs)
SIMULATION_DEFAULTS = MappingProxyType(
    {"t_final": 100.0, "dt": 0.01, "seed": 0, "substeps": 1, "divergence_bound": 1e8,
     "hold": "zero"}
)
HOLDS = ("zero", "first")  # simulation.hold: the neighbour samples within a step (kernel)


def horizon_steps(t_final: float, dt: float) -> int:
    """Steps of a horizon, the one rule every engine and node counts by: max(1, round(t / dt))."""
    return max(1, int(round(t_final / dt)))


def _describe(value: Any) -> str:
    """Short description of a found value for error messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean {value}"
    if isinstance(value, int) and abs(value) > 10**40:
        return f"int {shown(value)}"
    if isinstance(value, (int, float)):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, str):
        text = value if len(value) <= 30 else value[:27] + "..."
        return f"string {text!r}"

    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _fail(path: str, expected: str, found: Any) -> ScenarioError:
    return ScenarioError(f"{path}: expected {expected}, found {_describe(found)}")


def _key(key) -> str:
    """A key as written when it is a short plain word, else its bounded repr."""
    text = str(key)
    return text if len(text) <= 40 and text.isprintable() and "." not in text else shown(text)


def _check_keys(section: dict, allowed: tuple[str, ...], path: str) -> None:
    for key in section:
        if key not in allowed:
            raise ScenarioError(
                f"{path}.{_key(key)}: unknown key; expected one of {', '.join(allowed)}"
            )


def _mapping(value: Any, path: str) -> dict:
    if not isinstance(value, dict):
        raise _fail(path, "a mapping", value)
    for key in value:
        if not isinstance(key, str):
            raise ScenarioError(f"{path}: keys must be strings, found {_describe(key)}")
    return value


def _number(value: Any, path: str, *, positive: bool = False, nonnegative: bool = False,
            high: float | None = None) -> float:
    """A finite number in a stated range: |x| <= MAX_MAGNITUDE (or ``high``); ``positive``
    means x >= MIN_POSITIVE, ``nonnegative`` x >= 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _fail(path, "a number", value)
    try:
        number = float(value)
    except OverflowError:  # an integer beyond float range
        number = math.inf
    if not math.isfinite(number):
        raise _fail(path, "a finite number", value)
    if positive and number <= 0:
        raise _fail(path, "a number > 0", value)
    if nonnegative and number < 0:
        raise _fail(path, "a number >= 0", value)
    low = 0.0 if nonnegative else None
    return finite_number(number, path, low=low, high=high, positive=positive,
                         error=ScenarioError)


def _integer(value: Any, path: str, *, minimum: int | None = None,
             maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, "an integer", value)
    if minimum is not None and value < minimum:
        raise _fail(path, f"an integer >= {minimum}", value)
    if maximum is not None and value > maximum:
        raise _fail(path, f"an integer <= {maximum}", value)
    return int(value)


def _boolean(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(path, "true or false", value)
    return value


def matrix(
    value: Any, path: str, shape: tuple[int | None, int | None] = (None, None)
) -> np.ndarray:
    """Parse a list of rows of finite numbers into a read-only float64 matrix.

    Parameters
    ----------
    value : Any
        The YAML value: a list of equally long lists of numbers.
    path : str
        Key path used in error messages, e.g. ``"model.A"``.
    shape : tuple
        Expected (rows, columns); ``None`` accepts any size.

    Raises
    ------
    ScenarioError
        With the key path, the expected shape and what was found.
    """
    if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
        raise _fail(path, "a non-empty list of rows (lists of numbers)", value)
    widths = {len(row) for row in value}
    if len(widths) != 1 or 0 in widths:
        raise ScenarioError(
            f"{path}: expected rows of equal, non-zero length, found lengths {sorted(widths)}"
        )
    for r, row in enumerate(value):
        for c, entry in enumerate(row):
            if isinstance(entry, bool) or not isinstance(entry, (int, float)):
                raise _fail(f"{path}[{r}][{c}]", "a number", entry)
            try:
                magnitude = abs(float(entry))
            except OverflowError:
                magnitude = math.inf
            if not math.isfinite(magnitude):
                raise _fail(f"{path}[{r}][{c}]", "a finite number", entry)
            if magnitude > MAX_MAGNITUDE:
                raise _fail(f"{path}[{r}][{c}]", f"a number in [-{MAX_MAGNITUDE:g}, "
                                                 f"{MAX_MAGNITUDE:g}]", entry)
    array = np.array(value, dtype=np.float64)
    rows, cols = shape
    if (rows is not None and array.shape[0] != rows) or (
        cols is not None and array.shape[1] != cols
    ):
        want = f"({'any' if rows is None else rows}, {'any' if cols is None else cols})"
        raise ScenarioError(f"{path}: expected shape {want}, found {array.shape}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class ProtocolSpec:
    """The ``protocol`` section: which box of the paper, d or delta, and validated overrides."""

    kind: str
    d: float | None
    delta: float | None
    rho0: float = 0.0
    alpha0: float = 1.0
    S: np.ndarray | None = None
    T: np.ndarray | None = None
    H1: np.ndarray | None = None
    eta: float | str | None = None  # a number, "loop" (collaborative.loop_eta) or the default
    epsilon: float | None = None
    Q: np.ndarray | None = None
    precompensator: Any = "auto"  # "auto", "none" or (A_p, B_p, C_p), collaborative only


@dataclass(frozen=True)
class SimulationSpec:
    """The ``simulation`` section: horizon, communication step, integrator sub-steps, x0."""

    t_final: float
    dt: float
    seed: int
    substeps: int
    divergence_bound: float
    x0: np.ndarray | None = None
    step: str = "fixed"  # or "adaptive": dt is then dt_max, the largest step
    dt_min: float | None = None  # adaptive only
    tolerance: float | None = None  # adaptive only
    hold: str = "zero"  # "zero": samples held over the step; "first": extrapolated linearly

    @property
    def steps(self) -> int:
        """Number of communication steps of the scenario's own horizon (``horizon_steps``);
        with ``step: adaptive`` the steps of dt_max (the run takes at least that many)."""
        return horizon_steps(self.t_final, self.dt)


def whole_steps(t_final: float, dt: float, what: str, substeps: int = 1) -> int:
    """The number of communication steps t_final / dt, refused unless whole and in the limits.

    Shared by ``simulation.t_final`` and the ``--t-final`` option, so that both follow one
    rule: dt must divide t_final (to 1e-9 relative), at most MAX_STEPS steps and at most
    MAX_RK4_STEPS RK4 sub-steps in all.
    """
    steps = t_final / dt
    if not math.isfinite(steps) or steps > MAX_STEPS * (1 + 1e-9):
        raise ScenarioError(
            f"{what}: {t_final:g} s is {steps:.3g} steps of dt={dt:g}; the limit is "
            f"{MAX_STEPS} steps"
        )
    if steps < 1 - 1e-9:
        raise ScenarioError(f"{what}: expected at least one step of dt={dt:g}, found {t_final:g}")
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise ScenarioError(
            f"{what}: expected a whole number of steps of dt={dt:g}, found {t_final:g} "
            f"(t_final/dt = {steps:.6g})"
        )
    steps = int(round(steps))
    if steps * substeps > MAX_RK4_STEPS:
        raise ScenarioError(
            f"{what}: {steps} steps of {substeps} substeps is {steps * substeps:.3g} RK4 steps; "
            f"the limit is {MAX_RK4_STEPS:.3g}"
        )
    return steps


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. ``graph`` and ``disturbance`` keep their (validated) raw specs."""

    name: str
    model: Any  # deltasync_ros.model.AgentModel
    protocol: ProtocolSpec
    graph: MappingProxyType
    disturbance: MappingProxyType
    simulation: SimulationSpec
    n_agents: int
    source: str | None = None
    text: str = field(default="", repr=False)
    base_dir: str | None = None
    network: Any = None  # deltasync_ros.network.NetworkSpec, or None (an ideal network)

    def initial_states(self) -> np.ndarray:
        """x_i(0) for i = 1..N, shape (N, n): the given x0, else N(0, I) from simulation.seed."""
        if self.simulation.x0 is not None:
            return np.array(self.simulation.x0, dtype=np.float64)
        rng = np.random.default_rng(self.simulation.seed)
        return rng.standard_normal((self.n_agents, self.model.n))

    def build_graph(self):
        """The networkx DiGraph of the scenario (nodes 1..N)."""
        from deltasync_ros.graphs import build_graph

        return build_graph(dict(self.graph))

    def build_disturbance(self):
        """The disturbance generator w_i(t) of the scenario."""
        from deltasync_ros.disturbances import build_disturbance

        return build_disturbance(
            dict(self.disturbance), self.n_agents, self.model.q, base_dir=self.base_dir
        )


def _parse_model(section: Any):
    from deltasync_ros.model import AgentModel

    section = _mapping(section, "model")
    _check_keys(section, MODEL_KEYS, "model")
    for key in MODEL_KEYS:
        if key not in section:
            raise ScenarioError(f"model.{key}: missing; expected a list of rows")
    for key in MODEL_KEYS:  # sizes first: nothing of an absurd size is converted
        value = section[key]
        if isinstance(value, list) and (
            len(value) > MAX_MODEL_ORDER
            or any(isinstance(row, list) and len(row) > MAX_MODEL_ORDER for row in value)
        ):
            raise ScenarioError(
                f"model.{key}: more than {MAX_MODEL_ORDER} rows or columns; the limit on the "
                f"model's order and dimensions is {MAX_MODEL_ORDER}"
            )
    A = matrix(section["A"], "model.A")
    n = A.shape[0]
    if A.shape != (n, n):
        raise ScenarioError(f"model.A: expected a square matrix, found shape {A.shape}")
    B = matrix(section["B"], "model.B", (n, None))
    C = matrix(section["C"], "model.C", (None, n))
    E = matrix(section["E"], "model.E", (n, None))
    try:
        return AgentModel.from_matrices(A, B, C, E)
    except ModelError as exc:
        raise ScenarioError(f"model: {exc}") from None


def _parse_protocol(section: Any, model) -> ProtocolSpec:
    section = _mapping(section, "protocol")
    if "kind" not in section:
        raise ScenarioError(f"protocol.kind: missing; expected one of {', '.join(PROTOCOL_KINDS)}")
    kind = section["kind"]
    if not isinstance(kind, str) or kind not in PROTOCOL_KINDS:
        raise _fail("protocol.kind", f"one of {', '.join(PROTOCOL_KINDS)}", kind)
    _check_keys(section, PROTOCOL_KEYS[kind], "protocol")
    has_d, has_delta = "d" in section, "delta" in section
    if has_d == has_delta:
        found = "both" if has_d else "neither"
        raise ScenarioError(f"protocol: expected exactly one of d and delta, found {found}")
    d = _number(section["d"], "protocol.d", positive=True) if has_d else None
    delta = _number(section["delta"], "protocol.delta", positive=True) if has_delta else None
    rho0 = _number(section.get("rho0", 0.0), "protocol.rho0", nonnegative=True)
    n, m, p = model.n, model.m, model.p
    if kind == "noncollaborative":
        S = matrix(section["S"], "protocol.S", (n, n)) if "S" in section else None
        T = matrix(section["T"], "protocol.T", (p, p)) if "T" in section else None
        H1 = None
        if "H1" in section:
            H1 = matrix(section["H1"], "protocol.H1", (n - m, p - m))
        return ProtocolSpec(kind, d, delta, rho0=rho0, S=S, T=T, H1=H1)
    alpha0 = _number(section.get("alpha0", 1.0), "protocol.alpha0", nonnegative=True)
    eta = _parse_eta(section["eta"]) if "eta" in section else None
    epsilon = None
    if "epsilon" in section:
        epsilon = _number(section["epsilon"], "protocol.epsilon", positive=True)
    Q = matrix(section["Q"], "protocol.Q", (n, n)) if "Q" in section else None
    if Q is not None and eta is None:
        raise ScenarioError("protocol.Q: an override of Q needs protocol.eta, the eta it is for")
    if Q is not None and isinstance(eta, str):
        raise ScenarioError(f"protocol.Q: an override of Q needs a numeric protocol.eta, the eta "
                            f"it is for, found {eta}")
    precompensator = _parse_precompensator(section.get("precompensator", "auto"), m)
    return ProtocolSpec(kind, d, delta, rho0=rho0, alpha0=alpha0, eta=eta, epsilon=epsilon, Q=Q,
                        precompensator=precompensator)


ETA_RULES = ("loop",)  # protocol.eta given by name: collaborative.loop_eta


def _parse_eta(value: Any):
    """protocol.eta: a number > 0, or ``loop`` (eta chosen by collaborative.loop_eta)."""
    if isinstance(value, str):
        if value not in ETA_RULES:
            raise _fail("protocol.eta", f"a number > 0 or {' or '.join(ETA_RULES)}", value)
        return value
    return _number(value, "protocol.eta", positive=True)


PRECOMPENSATOR_KEYS = ("A_p", "B_p", "C_p")


def _parse_precompensator(value: Any, m: int):
    """protocol.precompensator: auto | none | {A_p, B_p, C_p} (Theorem 2a)."""
    path = "protocol.precompensator"
    if isinstance(value, str):
        if value not in ("auto", "none"):
            raise _fail(path, "auto, none or a mapping with A_p, B_p, C_p", value)
        return value
    if not isinstance(value, dict):
        raise _fail(path, "auto, none or a mapping with A_p, B_p, C_p", value)
    section = _mapping(value, path)
    _check_keys(section, PRECOMPENSATOR_KEYS, path)
    for key in PRECOMPENSATOR_KEYS:
        if key not in section:
            raise ScenarioError(f"{path}.{key}: missing; expected a list of rows")
    A_p = matrix(section["A_p"], f"{path}.A_p")
    n_p = A_p.shape[0]
    if A_p.shape != (n_p, n_p):
        raise ScenarioError(f"{path}.A_p: expected a square matrix, found shape {A_p.shape}")
    B_p = matrix(section["B_p"], f"{path}.B_p", (n_p, None))
    C_p = matrix(section["C_p"], f"{path}.C_p", (m, n_p))
    return (A_p, B_p, C_p)


def _parse_graph(section: Any, build: bool = True) -> tuple[MappingProxyType, int, Any]:
    """(section, N, the networkx graph, or None when not ``build``)."""
    section = _mapping(section, "graph")
    kind = section.get("kind")
    if not isinstance(kind, str) or kind not in GRAPH_KEYS:
        raise _fail("graph.kind", f"one of {', '.join(GRAPH_KEYS)}", kind)
    _check_keys(section, GRAPH_KEYS[kind], "graph")
    if "n" not in section:
        raise ScenarioError("graph.n: missing; expected the number of agents")
    n = _integer(section["n"], "graph.n", minimum=1)
    if "directed" in section:
        _boolean(section["directed"], "graph.directed")
    _check_graph_size(section, kind, n)
    if not build:
        return MappingProxyType(dict(section)), n, None
    from deltasync_ros.graphs import build_graph

    try:
        graph = build_graph(dict(section))
    except GraphError as exc:
        message = str(exc)
        raise ScenarioError(
            message if message.startswith("graph") else f"graph: {message}"
        ) from None
    return MappingProxyType(dict(section)), graph.number_of_nodes(), graph


def graph_bytes(nodes: int, edges: int) -> int:
    """Rough memory of a networkx DiGraph plus its wiring (measured: ~500 B/node, ~400 B/edge)."""
    return 600 * nodes + 450 * edges


def _size_text(nbytes: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{nbytes / 1e3:.3g} kB"


def _check_graph_size(section: dict, kind: str, n: int) -> None:
    """Refuse, before anything is built, a graph above MAX_AGENTS nodes or MAX_EDGES edges."""
    both_ways = 1 if section.get("directed", True) is True else 2
    if kind == "circulant":
        offsets = section.get("offsets", (1, 2))
        edges = n * (len(offsets) if isinstance(offsets, list) else 2) * both_ways
    elif kind == "edges":
        listed = section.get("edges")
        edges = (len(listed) if isinstance(listed, list) else 0) * both_ways
    else:
        edges = 2 * n
    if n > MAX_AGENTS:
        raise ScenarioError(
            f"graph.n: {n} agents is above the limit of {MAX_AGENTS} (the graph alone would "
            f"need ~{_size_text(graph_bytes(n, edges))})"
        )
    if edges > MAX_EDGES:
        raise ScenarioError(
            f"graph: {edges} edges is above the limit of {MAX_EDGES} (the graph alone would "
            f"need ~{_size_text(graph_bytes(n, edges))})"
        )


def _parse_disturbance(section: Any, n_agents: int, q: int, base_dir: str | None):
    from deltasync_ros.disturbances import build_disturbance

    section = _mapping(section, "disturbance")
    kind = section.get("kind")
    if not isinstance(kind, str) or kind not in DISTURBANCE_KEYS:
        raise _fail("disturbance.kind", f"one of {', '.join(DISTURBANCE_KEYS)}", kind)
    _check_keys(section, DISTURBANCE_KEYS[kind], "disturbance")
    try:
        generator = build_disturbance(dict(section), n_agents, q, base_dir=base_dir)
        sample = generator.sample_all(0.0)
    except DisturbanceError as exc:
        message = str(exc)
        prefix = "" if message.startswith("disturbance") else "disturbance: "
        raise ScenarioError(prefix + message) from None
    if np.shape(sample) != (n_agents, q):
        raise ScenarioError(
            f"disturbance: expected samples of shape ({n_agents}, {q}), found {np.shape(sample)}"
        )
    return MappingProxyType(dict(section))


def _parse_simulation(section: Any, n_agents: int, n: int) -> SimulationSpec:
    section = _mapping({} if section is None else section, "simulation")
    _check_keys(section, SIMULATION_KEYS, "simulation")
    values = dict(SIMULATION_DEFAULTS)
    values.update(section)
    t_final = _number(values["t_final"], "simulation.t_final", positive=True)
    step = values.get("step", "fixed")
    if not isinstance(step, str) or step not in STEP_KINDS:
        raise _fail("simulation.step", f"one of {', '.join(STEP_KINDS)}", step)
    adaptive = step == "adaptive"
    if not adaptive:
        for key in ADAPTIVE_KEYS:
            if key in section:
                raise ScenarioError(f"simulation.{key}: only with step: adaptive (the step is "
                                    f"fixed: simulation.dt)")
    dt_key = "dt_max" if adaptive and "dt_max" in section else "dt"
    if adaptive and "dt_max" in section and "dt" in section:
        raise ScenarioError("simulation.dt_max: expected either dt or dt_max with step: "
                            "adaptive (both are the largest step), found both")
    dt = _number(values[dt_key], f"simulation.{dt_key}", positive=True)
    if dt > t_final:
        raise ScenarioError(f"simulation.{dt_key}: expected at most t_final={t_final}, "
                            f"found {dt}")
    steps = t_final / dt
    if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
        raise ScenarioError(
            f"simulation.{dt_key}: expected a divisor of t_final={t_final}, found {dt} "
            f"(t_final/dt = {steps:.6g})"
        )
    dt_min = tolerance = None
    if adaptive:
        dt_min = _number(values.get("dt_min", dt / DT_MIN_RATIO), "simulation.dt_min",
                         positive=True)
        if dt_min > dt:
            raise ScenarioError(f"simulation.dt_min: expected at most dt_max={dt}, found "
                                f"{dt_min}")
        tolerance = _number(values.get("tolerance", DEFAULT_TOLERANCE), "simulation.tolerance",
                            positive=True, high=1.0)
        from deltasync_ros.run.stepping import adaptive_grid

        levels, tick = adaptive_grid(dt, dt_min)
        if levels > 40:
            raise ScenarioError(f"simulation.dt_min: dt_max / dt_min = {dt / dt_min:.3g}; the "
                                f"limit is 2^40")
        dt_min = tick
    seed = _integer(values["seed"], "simulation.seed", minimum=0, maximum=MAX_SEED)
    substeps = _integer(values["substeps"], "simulation.substeps", minimum=1,
                        maximum=MAX_SUBSTEPS)
    whole_steps(t_final, dt_min if adaptive else dt, "simulation.t_final", substeps)
    bound = _number(values["divergence_bound"], "simulation.divergence_bound", positive=True,
                    high=1e300)
    x0 = None
    if "x0" in section:
        x0 = matrix(section["x0"], "simulation.x0", (n_agents, n))
    hold = values["hold"]
    if not isinstance(hold, str) or hold not in HOLDS:
        raise _fail("simulation.hold", f"one of {', '.join(HOLDS)}", hold)
    if hold == "first" and step == "adaptive":  # the pair has no launch == simulate test yet
        raise ScenarioError("simulation.hold: first is not available with step: adaptive yet; "
                            "use hold: zero")
    return SimulationSpec(t_final, dt, seed, substeps, bound, x0, step, dt_min, tolerance, hold)


def parse_scenario(
    data: Any,
    *,
    name: str,
    source: str | None = None,
    text: str = "",
    base_dir: str | None = None,
    check_graph: bool = True,
) -> Scenario:
    """Validate an already-parsed YAML document. See ``load_scenario``."""
    data = _mapping(data, "scenario")
    _check_keys(data, TOP_LEVEL_KEYS, "scenario")
    for section in REQUIRED_SECTIONS:
        if section not in data:
            raise ScenarioError(f"{section}: missing section; expected a mapping")
    if "name" in data:
        if not isinstance(data["name"], str) or not data["name"].strip():
            raise _fail("name", "a non-empty string", data["name"])
        name = data["name"]
    if "description" in data and not isinstance(data["description"], str):
        raise _fail("description", "a string", data["description"])
    model = _parse_model(data["model"])
    protocol = _parse_protocol(data["protocol"], model)
    # the network section checks its edges against the graph: built for it in any case
    graph, n_agents, built = _parse_graph(data["graph"], check_graph or "network" in data)
    disturbance = _parse_disturbance(data["disturbance"], n_agents, model.q, base_dir)
    simulation = _parse_simulation(data.get("simulation"), n_agents, model.n)
    network = None
    if "network" in data:
        from deltasync_ros.network import parse_network

        grid, steps, unit = simulation.dt, simulation.steps, "simulation.dt"
        if simulation.step == "adaptive":  # delays and period in ticks; at most a step a tick
            grid, unit = simulation.dt_min, "the adaptive tick dt_min"
            steps = simulation.steps * round(simulation.dt / simulation.dt_min)
        network = parse_network(data["network"] if data["network"] is not None else {},
                                graph=built, dt=grid, seed=simulation.seed, steps=steps,
                                width=model.p + model.n, unit=unit)
        if network is not None and simulation.hold == "first":
            # a delayed or lost sample would have to be extrapolated from its own time
            raise ScenarioError("simulation.hold: first is not available with a network "
                                "section; use hold: zero")
    return Scenario(
        name=name,
        model=model,
        protocol=protocol,
        graph=graph,
        disturbance=disturbance,
        simulation=simulation,
        n_agents=n_agents,
        source=source,
        text=text,
        base_dir=base_dir,
        network=network,
    )


def load_scenario(path: str | os.PathLike, *, check_graph: bool = True) -> Scenario:
    """Read and validate a scenario YAML file.

    Parameters
    ----------
    path : path-like
        The scenario file. ``name`` defaults to the file's stem.
    check_graph : bool
        Build the graph to validate it (networkx). The runtime nodes, which get their
        adjacency rows as parameters, skip it: N is then ``graph.n``, checked for range only.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        One line: the file or key path, what was expected and what was found.
    """
    path = os.fspath(path)
    text = inputs.read_text_file(path, "scenario", inputs.MAX_SCENARIO_BYTES, error=ScenarioError)
    return loads_scenario(
        text,
        name=os.path.splitext(os.path.basename(path))[0],
        source=os.path.abspath(path),
        base_dir=os.path.dirname(os.path.abspath(path)),
        check_graph=check_graph,
    )


def loads_scenario(
    text: str,
    *,
    name: str = "scenario",
    source: str | None = None,
    base_dir: str | None = None,
    check_graph: bool = True,
) -> Scenario:
    """Validate a scenario given as YAML text (as stored in a bag's attachment)."""
    where = inputs.shown_path(source or name)
    data = inputs.load_yaml(text, where, error=ScenarioError)
    if data is None:
        raise ScenarioError(
            f"{where}: empty scenario; expected a mapping with sections "
            f"{', '.join(REQUIRED_SECTIONS)}"
        )
    return parse_scenario(
        data, name=name, source=source, text=text, base_dir=base_dir, check_graph=check_graph
    )
