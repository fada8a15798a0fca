"""Helpers shared by the verbs: loading + designing a scenario, warnings, JSON, progress."""

from __future__ import annotations

import os
import sys

from deltasync_ros.errors import InputError
from deltasync_ros.files import dumps_json


def warn(verb: str, message: str) -> None:
    print(f"deltasync {verb}: warning: {message}", file=sys.stderr)


def load_scenario_or_bag(path: str):
    """A scenario file, or the scenario stored in a bag (RUN.mcap) with the bag's horizon."""
    from deltasync_ros.scenario import load_scenario

    if not str(path).lower().endswith(".mcap"):
        return load_scenario(path)
    import dataclasses

    from deltasync_ros.bag import load_stored_scenario, read_bag

    scenario = load_stored_scenario(path)
    horizon = read_bag(path, decode=False, stop_after_attachments=True).metadata.get("t_final")
    if horizon:
        sim = dataclasses.replace(scenario.simulation, t_final=float(horizon))
        scenario = dataclasses.replace(scenario, simulation=sim)
    return scenario


def load_and_design(path: str, verb: str):
    """Load a scenario (or a bag's stored scenario) and synthesize its protocol.

    Warnings go to stderr.
    """
    from deltasync_ros.design import synthesize

    scenario = load_scenario_or_bag(path)
    design = synthesize(scenario.model, scenario.protocol)
    for message in design.warnings:
        warn(verb, message)
    return scenario, design


def dump_json(obj) -> str:
    """Strict JSON (no NaN/Infinity) of a summary or design object, indented."""
    return dumps_json(obj, indent=2)


def check_output_path(path: str | None, option: str, suffixes: tuple[str, ...]) -> None:
    """Refuse, before any work, an output path whose folder does not exist or wrong suffix."""
    if path is None:
        return
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise InputError(f"{option} {path}: folder {folder} does not exist")
    if not path.lower().endswith(suffixes):
        raise InputError(
            f"{option} {path}: expected a file name ending in {' or '.join(suffixes)}"
        )


class TerminalProgress:
    """A progress line on stderr (sim time, steps/s, ETA), only when stderr is a terminal."""

    def __init__(self, dt: float, enabled: bool | None = None):
        self.dt = dt
        self.enabled = sys.stderr.isatty() if enabled is None else enabled

    def __call__(self, k: int, steps: int, wall: float) -> None:
        if not self.enabled:
            return
        rate = k / wall if wall > 0 else 0.0
        eta = (steps - k) / rate if rate > 0 else float("nan")
        sys.stderr.write(
            f"\r  t = {k * self.dt:9.3f} s  step {k}/{steps}  {rate:8.0f} steps/s"
            f"  ETA {eta:6.1f} s "
        )
        if k == steps:
            sys.stderr.write("\n")
        sys.stderr.flush()
