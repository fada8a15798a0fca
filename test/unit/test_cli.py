"""The deltasync command line: JSON contracts, exit codes, figures."""

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

NONCOLLAB_KEYS = {
    "protocol",
    "assumptions",
    "S",
    "T",
    "A_tilde",
    "B_tilde",
    "C_tilde",
    "H1",
    "P",
    "d",
    "delta",
}
COLLAB_KEYS = {"protocol", "assumptions", "Q", "eta", "epsilon", "d", "delta"}

def deltasync(*args):
    return subprocess.run(
        [sys.executable, "-m", "deltasync_ros.cli.main", *args], capture_output=True, text=True
    )


def test_design_json_noncollaborative():
    proc = deltasync("design", "config/paper/noncollab_vicsek_n5.yaml", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert NONCOLLAB_KEYS <= set(data)
    assert set(data["assumptions"]) == {
        "stabilizable",
        "detectable",
        "im_E_in_im_B",
        "relative_degree_one",
        "left_invertible",
        "minimum_phase",
    }
    assert all(data["assumptions"].values())
    assert np.array(data["P"]).shape == (4, 4)
    assert data["delta"] == pytest.approx(1.46734, abs=1e-5)


def test_design_json_collaborative_warns_about_published_Q():
    proc = deltasync("design", "config/paper/collab_vicsek_n5.yaml", "--json")
    assert proc.returncode == 0
    data = json.loads(proc.stdout)
    assert COLLAB_KEYS <= set(data)
    assert set(data["assumptions"]) == {
        "stabilizable",
        "observable",
        "right_invertible",
        "minimum_phase",
        "uniform_rank",
    }
    assert data["eta"] == 1.0 and data["delta"] == pytest.approx(np.sqrt(2))
    assert "warning: protocol.Q is an override" in proc.stderr


def test_design_human_output_marks_assumptions():
    proc = deltasync("design", "config/paper/noncollab_vicsek_n5.yaml")
    assert proc.returncode == 0
    assert proc.stdout.count("✓") == 6 and "delta = 1.46734" in proc.stdout


def test_violated_assumption_exits_2_naming_it(tmp_path):
    scenario = yaml.safe_load(open("config/paper/noncollab_vicsek_n5.yaml"))
    scenario["model"] = {
        "A": [[0.5, 1.0], [1.0, -1.0]],
        "B": [[0.0], [1.0]],
        "C": [[0.0, 1.0]],
        "E": [[0.0], [1.0]],
    }
    del scenario["protocol"]["S"], scenario["protocol"]["T"], scenario["protocol"]["H1"]
    path = tmp_path / "nmp.yaml"
    path.write_text(yaml.safe_dump(scenario))
    proc = deltasync("design", str(path))
    # every check first (stdout), then the one-line refusal on stderr
    assert proc.returncode == 2
    table = [line for line in proc.stdout.splitlines() if line.startswith(("  ✓", "  ✗"))]
    assert len(table) == 6 and "  ✗ Assumption 1.5  minimum-phase" in table
    assert proc.stderr.strip() == (
        "deltasync design: error: Assumption 1.5 (minimum-phase) fails: invariant zero at +0.5"
    )
    assert deltasync("design", str(path), "--json").stdout == ""


def test_simulate_json_summary_and_plot(tmp_path, summary_keys):
    fig = tmp_path / "run.png"
    proc = deltasync(
        "simulate",
        "config/paper/noncollab_vicsek_n5.yaml",
        "--t-final",
        "5",
        "--json",
        "--plot",
        str(fig),
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary_keys <= set(summary)
    assert summary["steps"] == 500 and summary["N"] == 5 and summary["alpha_final"] is None
    assert len(summary["rho_final"]) == 5
    assert fig.stat().st_size > 10_000 and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulate_collaborative_summary():
    proc = deltasync("simulate", "config/paper/collab_vicsek_n5.yaml", "--t-final", "2", "--json")
    assert proc.returncode == 0
    summary = json.loads(proc.stdout)
    assert len(summary["alpha_final"]) == 5 and summary["max_czeta_tilde_tail"] is not None


def test_divergence_exits_1_naming_agent_and_time(tmp_path):
    scenario = yaml.safe_load(open("config/paper/noncollab_vicsek_n5.yaml"))
    scenario["simulation"].update(dt=0.5, t_final=50.0)  # RK4 unstable for the growing gain
    scenario["protocol"]["rho0"] = 50.0
    path = tmp_path / "diverge.yaml"
    path.write_text(yaml.safe_dump(scenario))
    proc = deltasync("simulate", str(path), "--json")
    assert proc.returncode == 1
    assert "run failed: agent" in proc.stderr and "diverged at t=" in proc.stderr
    assert "smaller simulation.dt" in proc.stderr
    json.loads(proc.stdout)  # the summary of what completed is still printed


def test_bad_output_path_exits_2_before_running():
    proc = deltasync(
        "simulate", "config/paper/noncollab_vicsek_n5.yaml", "--plot", "/nonexistent/dir/fig.png"
    )
    assert proc.returncode == 2 and "does not exist" in proc.stderr


def test_usage_error_exits_2():
    assert deltasync("simulate").returncode == 2
    assert deltasync("frobnicate", "x").returncode == 2


def test_simulate_reruns_a_scenario_from_its_bag_alone(tmp_path):
    bag = tmp_path / "run.mcap"
    first = deltasync("simulate", "config/paper/collab_vicsek_n5.yaml", "--t-final", "1.5",
                      "--out", str(bag), "--json")
    assert first.returncode == 0, first.stderr
    again = deltasync("simulate", str(bag), "--json")
    assert again.returncode == 0, again.stderr
    a, b = json.loads(first.stdout), json.loads(again.stdout)
    for key in set(a) - {"wall_s", "steps_per_s"}:
        assert a[key] == b[key], key
