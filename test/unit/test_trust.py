"""Verdicts that say when they are not to be trusted: gains_settled and --check-dt."""

import json
import subprocess
import sys

import numpy as np
import yaml

from deltasync_ros.run.summary import SummaryAccumulator, compare_dt

PAPER_N5 = "config/paper/noncollab_vicsek_n5.yaml"


def deltasync(*args):
    return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", *args],
                          capture_output=True, text=True)


def _scenario(tmp_path, **simulation):
    data = yaml.safe_load(open(PAPER_N5))
    data["simulation"].update(simulation)
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def _gains(rho_tail):
    acc = SummaryAccumulator(n_agents=2, protocol="noncollaborative", steps=9, dt=1.0, d=0.1,
                             delta=1.0)
    for k in range(10):
        rho = rho_tail[k - 8] if k >= 8 else [0.0, 0.0]  # tail = k 8, 9
        acc.update(k, {"zeta_norm": np.array([0.1, 0.1]), "rho": np.array(rho)})
    return acc.summary(rho_final=rho_tail[-1], alpha_final=None, t_final=9.0, wall_s=1.0)


def test_gains_settled_is_a_one_percent_move_over_the_tail():
    settled = _gains([[0.0, 2.0], [0.0, 2.02]])  # 0.99 % of 2.02
    assert settled["gains_settled"] is True
    assert abs(settled["gains_tail_change"] - 0.02 / 2.02) < 1e-15
    moving = _gains([[0.0, 2.0], [0.0, 2.03]])  # 1.48 %
    assert moving["gains_settled"] is False
    from_zero = _gains([[0.0, 0.0], [1e-9, 2.0]])  # a gain that starts moving from 0
    assert from_zero["gains_settled"] is False


def test_gains_settled_on_a_run_that_settles_and_on_one_that_does_not(tmp_path):
    settles = deltasync("simulate", PAPER_N5)  # the paper's 100 s: rho_i constant after ~60 s
    assert settles.returncode == 0, settles.stderr
    assert "gains still adapting" not in settles.stdout
    assert json.loads(deltasync("simulate", PAPER_N5, "--json").stdout)["gains_settled"] is True
    moving = deltasync("simulate", _scenario(tmp_path, t_final=20.0))  # the chirp's rising
    assert moving.returncode == 0, moving.stderr  # frequency re-excites rho_i at 16-20 s
    assert "gains still adapting at the end" in moving.stdout


def test_check_dt_on_a_converged_run_and_on_one_that_is_not(tmp_path):
    fine = deltasync("simulate", _scenario(tmp_path, t_final=5.0), "--check-dt", "--json")
    assert fine.returncode == 0, fine.stderr
    check = json.loads(fine.stdout)["dt_check"]
    assert check["converged"] and check["verdict_unchanged"] and check["dt"] == 0.005
    assert check["max_gain_change"] < 0.01
    coarse = deltasync("simulate", _scenario(tmp_path, t_final=5.0, dt=0.1), "--check-dt")
    assert coarse.returncode == 0, coarse.stderr
    line = [t for t in coarse.stdout.splitlines() if "dt check" in t][0]
    assert "not dt-converged" in line and "halve simulation.dt" in line, line
    assert "step: adaptive" in line, line


def test_compare_dt_needs_the_verdict_and_every_gain():
    base = {"coherent": True, "rho_final": [0.0, 10.0], "alpha_final": None}
    same = compare_dt(base, {"coherent": True, "rho_final": [0.0, 10.09], "alpha_final": None},
                      dt_half=0.005)
    assert same["converged"]
    gain = compare_dt(base, {"coherent": True, "rho_final": [0.0, 10.2], "alpha_final": None},
                      dt_half=0.005)
    assert not gain["converged"] and gain["verdict_unchanged"]
    verdict = compare_dt(base, {"coherent": False, "rho_final": [0.0, 10.0],
                                "alpha_final": None}, dt_half=0.005)
    assert not verdict["converged"] and not verdict["verdict_unchanged"]
    failed = compare_dt(base, base, dt_half=0.005, half_failure=RuntimeError("diverged"))
    assert not failed["converged"] and failed["failure"] == "diverged"


def test_check_dt_is_refused_for_the_continuous_engine():
    proc = deltasync("simulate", PAPER_N5, "--engine", "continuous", "--check-dt")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
