"""``deltasync design`` for Theorem 2a: the structure, the precompensator, and every check.

A refused design prints the whole assumption table first and the one-line error last on
stderr (exit 2). ``protocol.precompensator`` is validated like every other key.
"""

import json
import subprocess
import sys

import pytest
import yaml

from deltasync_ros.errors import ScenarioError
from deltasync_ros.scenario import loads_scenario

EXAMPLE = "config/examples/collab_mixed_degrees_n4.yaml"


def deltasync(*args):
    return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", *args],
                          capture_output=True, text=True)


def _variant(tmp_path, name, **protocol):
    data = yaml.safe_load(open(EXAMPLE))
    data["protocol"].update(protocol)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_design_prints_the_precompensator_and_the_orders():
    proc = deltasync("design", EXAMPLE)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "structure: infinite-zero orders 1, 2; invariant zeros -2" in out
    assert "✗ Theorem 2       uniform rank" in out
    assert "precompensator (Theorem 2a): constructed" in out
    assert "infinite-zero orders: 1, 2 (agent) -> 3, 3 (augmented agent)" in out
    for name in ("A_p", "B_p", "C_p"):
        assert f"  {name} = [" in out
    section = out.split("augmented agent (A~, B~, C~):")[1].split("design:")[0]
    assert section.count("✓") == 5 and "✗" not in section
    assert "invariant zeros: -2 (the agent's)" in section


def test_design_json_has_the_structure_and_the_precompensator():
    data = json.loads(deltasync("design", EXAMPLE, "--json").stdout)
    assert data["infinite_zero_orders"] == [1, 2]
    assert data["invariant_zeros"] == [[pytest.approx(-2.0), 0.0]]
    pre = data["precompensator"]
    assert {"A_p", "B_p", "C_p", "infinite_zero_orders"} <= set(pre)
    assert pre["infinite_zero_orders"] == [3, 3] and pre["source"] == "auto"
    assert data["assumptions"]["uniform_rank"] is False
    paper = json.loads(deltasync("design", "config/paper/collab_vicsek_n5.yaml", "--json").stdout)
    assert paper["precompensator"] is None and paper["infinite_zero_orders"] == [1]
    assert len(paper["invariant_zeros"]) == 2
    assert all(len(pair) == 2 for pair in paper["invariant_zeros"])
    noncollab = json.loads(
        deltasync("design", "config/paper/noncollab_vicsek_n5.yaml", "--json").stdout)
    assert noncollab["precompensator"] is None and noncollab["infinite_zero_orders"] == [1]


def test_none_is_allowed_with_a_warning(tmp_path):
    proc = deltasync("design", _variant(tmp_path, "none", precompensator="none"), "--json")
    assert proc.returncode == 0, proc.stderr
    assert "Theorem 2 does not cover this agent" in proc.stderr
    assert json.loads(proc.stdout)["precompensator"] is None


def test_a_bad_given_precompensator_is_refused_in_one_line(tmp_path):
    given = {"A_p": [[0.0, 0.0], [0.0, 0.0]], "B_p": [[1.0, 0.0], [0.0, 1.0]],
             "C_p": [[1.0, 0.0], [0.0, 1.0]]}
    proc = deltasync("design", _variant(tmp_path, "bad", precompensator=given))
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("deltasync design: error: protocol.precompensator: the augmented "
                           "agent is not uniform rank (infinite-zero orders 2, 3)")
    assert "assumptions:" in proc.stdout  # the table came first


@pytest.mark.parametrize("kind, failing, rows", [
    ("collaborative", "Assumption 2.2  minimum-phase", 5),
    ("noncollaborative", "Assumption 1.2  Im E in Im B", 6),
])
def test_a_refused_design_prints_every_check_then_the_error(tmp_path, kind, failing, rows):
    data = yaml.safe_load(open(EXAMPLE))
    data["protocol"] = {"kind": kind, "d": 0.5}
    if kind == "collaborative":  # x4' = +2 x4 + x1: the invariant zero moves to +2
        data["model"]["A"][3][3] = 2.0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = deltasync("design", str(path))
    assert proc.returncode == 2
    table = [line for line in proc.stdout.splitlines() if line.startswith(("  ✓", "  ✗"))]
    assert len(table) == rows, proc.stdout
    assert f"  ✗ {failing}" in table
    errors = proc.stderr.strip().splitlines()
    assert errors[-1].startswith("deltasync design: error: Assumption")
    assert deltasync("design", str(path), "--json").stdout == ""


BASE = """
model: {A: [[0, 1], [0, 0]], B: [[0], [1]], C: [[1, 0]], E: [[0], [1]]}
graph: {kind: vicsek, n: 5, directed: true}
disturbance: {kind: chirp}
"""


@pytest.mark.parametrize("value, message", [
    ("sometimes", "protocol.precompensator: expected auto, none or a mapping with A_p, B_p, "
                  "C_p, found string 'sometimes'"),
    ("{A_p: [[0]], B_p: [[1]]}", "protocol.precompensator.C_p: missing"),
    ("{A_p: [[0]], B_p: [[1]], C_p: [[1]], D_p: [[0]]}", "protocol.precompensator.D_p: unknown"),
    ("{A_p: [[0, 1]], B_p: [[1]], C_p: [[1]]}", "protocol.precompensator.A_p: expected a square"),
    ("{A_p: [[0]], B_p: [[1]], C_p: [[1, 2]]}", "protocol.precompensator.C_p: expected shape"),
])
def test_the_scenario_key_is_validated(value, message):
    text = BASE + f"protocol: {{kind: collaborative, d: 0.5, precompensator: {value}}}\n"
    with pytest.raises(ScenarioError) as info:
        loads_scenario(text)
    assert str(info.value).startswith(message), str(info.value)


def test_the_scenario_key_is_collaborative_only():
    with pytest.raises(ScenarioError, match="protocol.precompensator: unknown key"):
        loads_scenario(BASE + "protocol: {kind: noncollaborative, d: 0.5, precompensator: auto}")
    given = loads_scenario(
        BASE + "protocol: {kind: collaborative, d: 0.5, precompensator: "
               "{A_p: [[0]], B_p: [[1]], C_p: [[1]]}}").protocol.precompensator
    assert [M.shape for M in given] == [(1, 1), (1, 1), (1, 1)]
