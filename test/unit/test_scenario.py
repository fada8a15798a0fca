"""Scenario schema: every paper file loads; every kind of bad input is one precise line."""

import glob
import os
import subprocess
import sys

import pytest
import yaml

from deltasync_ros.errors import ScenarioError
from deltasync_ros.scenario import load_scenario, loads_scenario

PAPER = sorted(glob.glob("config/paper/*.yaml"))
BASE = "config/paper/noncollab_vicsek_n5.yaml"


def _base():
    with open(BASE, encoding="utf-8") as handle:
        return yaml.safe_load(handle)


def _error(data) -> str:
    with pytest.raises(ScenarioError) as info:
        loads_scenario(yaml.safe_dump(data), name="t")
    message = str(info.value)
    assert "\n" not in message
    return message


def test_sixteen_paper_scenarios_named_by_the_rule():
    names = {os.path.basename(p)[:-5] for p in PAPER}
    expected = {
        f"{proto}_{graph}"
        for proto in ("noncollab", "collab")
        for graph in (
            "vicsek_n5",
            "vicsek_n25",
            "vicsek_n121",
            "vicsek_undirected_n25",
            "circulant_n25",
            "disconnected_n24",
            "vicsek_n25_sawtooth",
            "vicsek_n25_d02",
        )
    }
    assert names == expected


@pytest.mark.parametrize("path", PAPER)
def test_paper_scenarios_load(path):
    scenario = load_scenario(path)
    assert scenario.name == os.path.basename(path)[:-5]
    expected_n = int(scenario.name.split("_n")[1].split("_")[0])
    assert scenario.n_agents == expected_n
    assert scenario.initial_states().shape == (expected_n, scenario.model.n)
    assert scenario.protocol.d == (0.2 if scenario.name.endswith("d02") else 0.5)
    assert scenario.disturbance["kind"] == ("sawtooth" if "sawtooth" in scenario.name else "chirp")


def test_name_defaults_to_the_stem(tmp_path):
    data = _base()
    del data["name"]
    path = tmp_path / "my_run.yaml"
    path.write_text(yaml.safe_dump(data))
    assert load_scenario(path).name == "my_run"


@pytest.mark.parametrize(
    "mutate,pattern",
    [
        (lambda d: d.update(extra=1), r"^scenario.extra: unknown key"),
        (lambda d: d["protocol"].update(foo=2), r"^protocol.foo: unknown key; expected one of"),
        (lambda d: d.pop("graph"), r"^graph: missing section"),
        (
            lambda d: d["protocol"].update(delta=1.0),
            r"^protocol: expected exactly one of d and delta, found both",
        ),
        (lambda d: d["protocol"].pop("d"), r"found neither"),
        (
            lambda d: d["model"].update(B=[[0], [1], [0]]),
            r"^model.B: expected shape \(4, any\), found \(3, 1\)",
        ),
        (lambda d: d["model"].update(A=[[0, 1], [1]]), r"^model.A: expected rows of equal"),
        (
            lambda d: d["model"]["A"][0].__setitem__(1, float("nan")),
            r"^model.A\[0\]\[1\]: expected a finite number, found float nan",
        ),
        (
            lambda d: d["model"]["C"][1].__setitem__(0, "x"),
            r"^model.C\[1\]\[0\]: expected a number, found string 'x'",
        ),
        (
            lambda d: d["protocol"].update(d=-1),
            r"^protocol.d: expected a number > 0, found int -1",
        ),
        (lambda d: d["protocol"].update(kind="magic"), r"^protocol.kind: expected one of"),
        (lambda d: d["protocol"].update(H1=[[1, 2]]), r"^protocol.H1: expected shape \(3, 1\)"),
        (lambda d: d["graph"].update(kind="star"), r"^graph.kind: expected one of"),
        (lambda d: d["graph"].update(n=7), r"graph"),
        (lambda d: d["graph"].update(directed="yes"), r"^graph.directed: expected true or false"),
        (lambda d: d["disturbance"].update(kind="sinusoid"), r"^disturbance"),
        (lambda d: d["disturbance"].update(amplitude=1), r"^disturbance.amplitude: unknown key"),
        (
            lambda d: d["simulation"].update(dt=0.03),
            r"^simulation.dt: expected a divisor of t_final",
        ),
        (
            lambda d: d["simulation"].update(t_final=float("inf")),
            r"^simulation.t_final: expected a finite number",
        ),
        (
            lambda d: d["simulation"].update(substeps=0),
            r"^simulation.substeps: expected an integer >= 1",
        ),
        (
            lambda d: d["simulation"].update(x0=[[0, 0, 0, 0]]),
            r"^simulation.x0: expected shape \(5, 4\)",
        ),
        (
            lambda d: d["simulation"].update(seed=True),
            r"^simulation.seed: expected an integer, found boolean",
        ),
        (
            lambda d: d["simulation"].update(hold="second"),
            r"^simulation.hold: expected one of zero, first, found string 'second'$",
        ),
        (
            lambda d: d["simulation"].update(hold=1),
            r"^simulation.hold: expected one of zero, first, found int 1$",
        ),
        (
            lambda d: d["simulation"].update(hold="first", step="adaptive"),
            r"^simulation.hold: first is not available with step: adaptive yet; use hold: zero$",
        ),
    ],
)
def test_bad_input_is_one_line_naming_the_key(mutate, pattern):
    data = _base()
    mutate(data)
    assert pytest.importorskip("re").search(pattern, _error(data)), _error(data)


def test_yaml_syntax_error_names_the_line():
    with pytest.raises(ScenarioError, match=r"not valid YAML at line 3, column 1"):
        loads_scenario("model:\n  A: [[1, 2]\nprotocol: {}\n", name="t")


def test_missing_file_is_one_line():
    with pytest.raises(ScenarioError, match=r"no such scenario file"):
        load_scenario("does/not/exist.yaml")


def test_cli_bad_scenario_exits_2_with_nothing_written(tmp_path):
    data = _base()
    data["protocol"]["oops"] = 1
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    fig = tmp_path / "fig.png"
    for verb in (["design"], ["simulate", "--plot", str(fig)]):
        proc = subprocess.run(
            [sys.executable, "-m", "deltasync_ros.cli.main", *verb, str(path)],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 2
        assert proc.stdout == ""
        assert proc.stderr.count("\n") == 1 and "protocol.oops: unknown key" in proc.stderr
    assert not fig.exists()
