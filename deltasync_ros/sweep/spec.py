"""A sweep spec: a base scenario, dotted scenario keys as axes, and the grid of cells.

``load_spec`` validates the whole spec before any work: every cell's resolved scenario is
parsed (and each distinct protocol synthesized), so a bad axis value is one line, exit 2, with
nothing written. A cell is keyed by the hash of its resolved scenario, horizon and engine.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
from dataclasses import dataclass

from deltasync_ros import inputs
from deltasync_ros.errors import InputError, one_line

SPEC_KEYS = ("scenario", "t_final", "axes", "out", "engine", "name", "description")
ENGINES = ("lockstep", "continuous")
MAX_CELLS = 100_000
MAX_AXIS_VALUES = 10_000
MAX_SPEC_BYTES = 1 << 20
KEY_FORMAT = "deltasync-sweep-cell/1"  # changes only if what a cell means changes


class SpecError(InputError):
    """A sweep spec that cannot be run: one line naming the key."""


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its axis values, its resolved scenario document and its key."""

    index: int
    values: tuple  # one per axis, in axis order
    document: dict
    text: str  # the resolved scenario as YAML (what the worker parses)
    key: str


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: the base scenario, the axes, the horizon, the engine and the cells."""

    path: str
    name: str
    scenario_path: str
    base_dir: str
    t_final: float | None
    engine: str
    axes: tuple  # ((dotted key, (values...)), ...)
    out: str
    cells: tuple

    @property
    def axis_names(self) -> tuple:
        return tuple(name for name, _ in self.axes)


def _describe(value) -> str:
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, (int, float)):
        return f"{type(value).__name__} {value!r}"
    if isinstance(value, str):
        return f"string {inputs.shown(value)}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


def _axis_value(value, path: str):
    """What a scenario key takes: a scalar (number, boolean, string, null), or a list or a
    mapping of them (e.g. a whole ``disturbance`` section)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise SpecError(f"{path}: expected finite values, found {value!r}")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, list):
        return [_axis_value(v, path) for v in value]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {k: _axis_value(v, path) for k, v in value.items()}
    raise SpecError(f"{path}: expected numbers, strings, booleans, lists or mappings, found "
                    f"{_describe(value)}")


def _axis_name(name, where: str) -> str:
    if not isinstance(name, str) or not name:
        raise SpecError(f"{where}: expected dotted scenario keys like network.delay, found "
                        f"{_describe(name)}")
    parts = name.split(".")
    if any(not part for part in parts) or not name.isprintable():
        raise SpecError(f"{where}.{inputs.shown(name)}: expected a dotted scenario key like "
                        f"network.delay")
    return name


def set_dotted(document: dict, dotted: str, value) -> None:
    """document[a][b][c] = value for "a.b.c"; missing sections are created as mappings."""
    parts = dotted.split(".")
    node = document
    for depth, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            where = ".".join(parts[: depth + 1])
            raise SpecError(f"axes.{dotted}: {where} is {_describe(child)} in the scenario, "
                            f"not a section")
        node = child
    node[parts[-1]] = copy.deepcopy(value)


def cell_key(document: dict, t_final, engine: str) -> str:
    """SHA-256 of the canonical JSON of what decides a cell's result."""
    canonical = json.dumps({"format": KEY_FORMAT, "scenario": document, "t_final": t_final,
                            "engine": engine}, sort_keys=True, separators=(",", ":"),
                           allow_nan=False)
    return hashlib.sha256(canonical.encode()).hexdigest()[:20]


def _dump_yaml(document: dict) -> str:
    # JSON is YAML 1.2 and the bounded loader reads it; floats keep their repr (exact)
    return json.dumps(document, indent=1, allow_nan=False) + "\n"


def _parse_mapping(data, where: str) -> dict:
    if not isinstance(data, dict):
        raise SpecError(f"{where}: expected a mapping with keys scenario, axes, out, found "
                        f"{_describe(data)}")
    for key in data:
        if key not in SPEC_KEYS:
            raise SpecError(f"{inputs.shown(key) if not isinstance(key, str) else key}: unknown "
                            f"key; expected one of {', '.join(SPEC_KEYS)}")
    for key in ("scenario", "axes", "out"):
        if key not in data:
            raise SpecError(f"{key}: missing; a sweep spec needs scenario, axes and out")
    return data


def load_spec(path: str, *, out: str | None = None, check_designs: bool = True) -> SweepSpec:
    """Read and validate a sweep spec (see the README's "Sweeps").

    Parameters
    ----------
    path : str
        The spec file (YAML). ``scenario`` is relative to it; ``out`` to the working directory.
    out : str, optional
        Overrides the spec's ``out``.
    check_designs : bool
        Synthesize every distinct (model, protocol) of the grid up front, so that a violated
        assumption is refused before any run.

    Raises
    ------
    SpecError (an InputError)
        One line: the key, what was expected and what was found.
    """
    from deltasync_ros.scenario import parse_scenario

    text = inputs.read_text_file(path, "sweep spec", MAX_SPEC_BYTES, error=SpecError)
    where = inputs.shown_path(path)
    data = _parse_mapping(inputs.load_yaml(text, where, error=SpecError), where)
    spec_dir = os.path.dirname(os.path.abspath(path))
    scenario_rel = data["scenario"]
    if not isinstance(scenario_rel, str) or not scenario_rel.strip():
        raise SpecError(f"scenario: expected the path of a scenario file, found "
                        f"{_describe(scenario_rel)}")
    scenario_path = os.path.normpath(os.path.join(spec_dir, scenario_rel))
    scenario_text = inputs.read_text_file(scenario_path, "scenario", inputs.MAX_SCENARIO_BYTES,
                                          error=SpecError)
    base = inputs.load_yaml(scenario_text, inputs.shown_path(scenario_path), error=SpecError)
    if not isinstance(base, dict):
        raise SpecError(f"scenario {inputs.shown_path(scenario_path)}: expected a mapping")
    base.setdefault("name", os.path.splitext(os.path.basename(scenario_path))[0])
    t_final = data.get("t_final")
    if t_final is not None:
        if isinstance(t_final, bool) or not isinstance(t_final, (int, float)) or not (
                math.isfinite(t_final) and t_final > 0):
            raise SpecError(f"t_final: expected a number > 0, found {_describe(t_final)}")
        t_final = float(t_final)
    engine = data.get("engine", "lockstep")
    if engine not in ENGINES:
        raise SpecError(f"engine: expected one of {', '.join(ENGINES)}, found "
                        f"{_describe(engine)}")
    name = data.get("name", os.path.splitext(os.path.basename(path))[0])
    if not isinstance(name, str) or not name.strip():
        raise SpecError(f"name: expected a non-empty string, found {_describe(name)}")
    if "description" in data and not isinstance(data["description"], str):
        raise SpecError(f"description: expected a string, found "
                        f"{_describe(data['description'])}")
    out = data["out"] if out is None else out
    if not isinstance(out, str) or not out.strip():
        raise SpecError(f"out: expected a folder path, found {_describe(out)}")
    axes = _parse_axes(data["axes"])
    cells = _build_cells(base, axes, t_final, engine, scenario_path, parse_scenario,
                         check_designs)
    return SweepSpec(os.path.abspath(path), name, scenario_path, os.path.dirname(scenario_path),
                     t_final, engine, axes, os.path.abspath(out), cells)


def _parse_axes(axes) -> tuple:
    if not isinstance(axes, dict) or not axes:
        raise SpecError(f"axes: expected a mapping of dotted scenario keys to lists of values, "
                        f"found {_describe(axes)}")
    parsed = []
    count = 1
    for name, values in axes.items():
        name = _axis_name(name, "axes")
        where = f"axes.{name}"
        if not isinstance(values, list) or not values:
            raise SpecError(f"{where}: expected a non-empty list of values, found "
                            f"{_describe(values)}")
        if len(values) > MAX_AXIS_VALUES:
            raise SpecError(f"{where}: {len(values)} values; at most {MAX_AXIS_VALUES}")
        values = [_axis_value(v, where) for v in values]
        seen = set()
        for value in values:
            marker = json.dumps(value, sort_keys=True)
            if marker in seen:
                raise SpecError(f"{where}: the value {inputs.shown(value)} is given twice")
            seen.add(marker)
        count *= len(values)
        if count > MAX_CELLS:
            raise SpecError(f"axes: the grid has more than {MAX_CELLS} cells")
        parsed.append((name, tuple(values)))
    names = [name for name, _ in parsed]
    for a in names:  # "graph" and "graph.n" cannot both be axes: one would undo the other
        for b in names:
            if a != b and b.startswith(a + "."):
                raise SpecError(f"axes.{b}: overlaps axes.{a}")
    return tuple(parsed)


def _build_cells(base, axes, t_final, engine, scenario_path, parse_scenario, check_designs):
    cells = []
    designs = {}
    names = [name for name, _ in axes]
    for index, values in enumerate(itertools.product(*[v for _, v in axes])):
        document = copy.deepcopy(base)
        if t_final is not None:
            sim = document.get("simulation")
            if sim is None:
                sim = document["simulation"] = {}
            if isinstance(sim, dict):
                sim["t_final"] = t_final
        for name, value in zip(names, values, strict=True):
            set_dotted(document, name, value)
        label = ", ".join(f"{n}={inputs.shown(v)}" for n, v in zip(names, values, strict=True))
        try:
            text = _dump_yaml(document)
        except ValueError as exc:
            raise SpecError(f"cell ({label}): {exc}") from None
        try:
            scenario = parse_scenario(document, name=str(document.get("name")),
                                      source=scenario_path, text=text,
                                      base_dir=os.path.dirname(scenario_path))
        except InputError as exc:
            raise SpecError(f"cell ({label}): {one_line(exc, 300)}") from None
        if engine == "continuous" and scenario.network is not None:  # run_continuous refuses it
            raise SpecError(f"cell ({label}): engine: continuous refuses a network section "
                            f"(delay, loss and period act on the lock-step engines' samples); "
                            f"use engine: lockstep")
        if check_designs:
            marker = json.dumps({"model": document.get("model"),
                                 "protocol": document.get("protocol")}, sort_keys=True)
            if marker not in designs:
                from deltasync_ros.design import synthesize

                try:
                    designs[marker] = synthesize(scenario.model, scenario.protocol)
                except InputError as exc:
                    raise SpecError(f"cell ({label}): {one_line(exc, 300)}") from None
        cells.append(Cell(index, tuple(values), document, text,
                          cell_key(document, t_final, engine)))
    return tuple(cells)
