"""The README documents the contracts: every flag of every verb, every key of ``design --json``
and of the run summary (``simulate --json``: the lock-step engine, with a fixed and an adaptive
step, ``--check-dt`` and a network section, and the continuous engine; ``inspect --json``).
A key or a flag added without its documentation fails here.

A key counts as documented when it stands in the README's text in backticks, alone (`key`) or
as the first word of a span (`key: ...`); a flag when it stands anywhere in the README.
"""

from __future__ import annotations

import argparse
import json
import os
import re

import pytest
import yaml
from conftest import PAPER, REPO
from contract import CHAIN2_HEAD, run_cli

EXAMPLES = os.path.join(REPO, "config", "examples")
# objects keyed by values, not by names: alpha, topic name, integrator method
VALUE_KEYED = ("P_alpha_samples", "topics", "method_steps")
ETA_LOOP = "collab_mixed_degrees_n4.yaml with protocol.eta: loop"


@pytest.fixture(scope="module")
def readme_names() -> set:
    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as handle:
        text = handle.read()
    names = set(re.findall(r"--[a-z][a-z0-9-]*", text))  # a flag anywhere (code blocks too)
    text = re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)  # inline spans only, below
    for span in re.findall(r"`([^`]+)`", text):  # a span may wrap over a line break
        span = " ".join(span.split())
        names.add(span.strip())
        first = span.split()[0] if span.split() else ""
        names.add(first.rstrip(":,"))
    return names


def _flags(parser: argparse.ArgumentParser) -> dict:
    """Every non-hidden long option of every verb: {verb: [flags]}."""
    out = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for verb, sub in action.choices.items():
                out[verb] = [flag for a in sub._actions if a.help != argparse.SUPPRESS
                             for flag in a.option_strings
                             if flag.startswith("--") and flag != "--help"]
    return out


def test_every_flag_of_every_verb_is_in_the_readme(readme_names):
    from deltasync_ros.cli.main import build_parser

    flags = _flags(build_parser())
    assert set(flags) >= {"design", "simulate", "launch", "inspect", "sweep", "watch", "host",
                          "cleanup"}
    missing = sorted(f"{verb} {flag}" for verb, names in flags.items() for flag in names
                     if flag not in readme_names)
    assert not missing, f"flags not documented in the README: {missing}"


def _keys(obj, prefix="") -> set:
    """The keys of a JSON object and of the objects under it (not under lists)."""
    keys = set()
    for key, value in obj.items():
        keys.add(key)
        if isinstance(value, dict) and key not in VALUE_KEYED:
            keys |= _keys(value)
    return keys


def _json_of(argv) -> dict:
    outcome = run_cli(argv)
    assert outcome.code == 0, outcome.stderr[-500:]
    return json.loads(outcome.stdout)


@pytest.mark.parametrize("scenario", [
    os.path.join(PAPER, "noncollab_vicsek_n5.yaml"),
    os.path.join(PAPER, "collab_vicsek_n5.yaml"),
    os.path.join(EXAMPLES, "collab_mixed_degrees_n4.yaml"),  # with Theorem 2a's precompensator
    ETA_LOOP,  # that example with protocol.eta: loop (eta_rule, eta_loop and its keys)
])
def test_every_design_json_key_is_in_the_readme(readme_names, scenario, tmp_path):
    if scenario == ETA_LOOP:
        with open(os.path.join(EXAMPLES, "collab_mixed_degrees_n4.yaml"), encoding="utf-8") as f:
            doc = yaml.safe_load(f)
        doc["protocol"]["eta"] = "loop"
        scenario = tmp_path / "eta_loop.yaml"
        scenario.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = _json_of(["design", scenario, "--json"])
    keys = _keys(out)
    if scenario == tmp_path / "eta_loop.yaml":
        assert out["eta_rule"] == "loop" and isinstance(out["eta_loop"], dict), out.get("eta_rule")
    # the assumptions' names and the precompensator's keys are part of the contract too
    assert "assumptions" in keys and keys >= set(out["assumptions"])
    missing = sorted(keys - readme_names)
    assert not missing, f"design --json keys not documented in the README: {missing}"


def test_every_summary_key_is_in_the_readme(readme_names, tmp_path):
    bag = tmp_path / "run.mcap"
    scenario = os.path.join(PAPER, "noncollab_vicsek_n5.yaml")
    keys = set()
    keys |= _keys(_json_of(["simulate", scenario, "--t-final", "0.5", "--json", "--quiet",
                            "--out", bag]))
    keys |= _keys(_json_of(["simulate", scenario, "--t-final", "0.2", "--engine",
                            "continuous", "--json", "--quiet"]))
    keys |= _keys(_json_of(["inspect", bag, "--json"]))
    # the keys of an adaptive step (and its dt check) and of a network section
    adaptive = tmp_path / "adaptive.yaml"
    adaptive.write_text(CHAIN2_HEAD + "simulation: {t_final: 0.2, dt: 0.01, seed: 4, "
                        "step: adaptive}\n")
    keys |= _keys(_json_of(["simulate", adaptive, "--json", "--quiet", "--check-dt"]))
    network = tmp_path / "network.yaml"
    network.write_text(CHAIN2_HEAD + "simulation: {t_final: 0.2, dt: 0.01, seed: 4}\n"
                       "network: {delay: 0.02, loss: 0.2}\n")
    keys |= _keys(_json_of(["simulate", network, "--json", "--quiet"]))
    assert {"dt_limited_by", "dt_check", "tolerance_half", "network"} <= keys
    assert {"rho_final", "graph", "bag", "topics"} <= keys
    missing = sorted(keys - readme_names)
    assert not missing, f"summary keys not documented in the README: {missing}"


def test_every_scenario_key_is_in_the_readme_scenario_section():
    from deltasync_ros import network, scenario

    with open(os.path.join(REPO, "README.md"), encoding="utf-8") as handle:
        text = handle.read()
    section = text[text.index("## Scenario files"):text.index("## Protocol synthesis")]
    tables = [scenario.TOP_LEVEL_KEYS, scenario.MODEL_KEYS, scenario.SIMULATION_KEYS,
              network.NETWORK_KEYS, network.EDGE_KEYS,
              *scenario.PROTOCOL_KEYS.values(), *scenario.GRAPH_KEYS.values(),
              *scenario.DISTURBANCE_KEYS.values()]
    kinds = [*scenario.PROTOCOL_KINDS, *scenario.GRAPH_KEYS, *scenario.DISTURBANCE_KEYS,
             *scenario.STEP_KINDS, *scenario.HOLDS]
    missing = sorted({name for names in [*tables, kinds] for name in names
                      if not re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", section)})
    assert not missing, f"scenario keys or kinds not in the README's scenario section: {missing}"
