"""The daily loop on the command line: progress off a terminal, --quiet, Ctrl-C summaries, the
verdict wording of a run too short for its tail window, figure formats."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from deltasync_ros.cli.common import verdict_lines

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def deltasync(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "deltasync_ros.cli.main", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, **kwargs)


def test_progress_lines_off_a_terminal_and_quiet(tmp_path):
    # a stderr that is a pipe gets plain lines (no carriage return); the first after 5 s
    args = ("simulate", "config/paper/collab_vicsek_n121.yaml", "--t-final", "3", "--json")
    proc = deltasync(*args)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)  # stdout stays clean JSON
    lines = [line for line in proc.stderr.splitlines() if "step " in line]
    assert "\r" not in proc.stderr
    if summary["wall_s"] > 6.0:
        assert lines, proc.stderr
        assert lines[-1].startswith("deltasync simulate: step 300/300 (100.0 %), t = 3.00 s")
        assert "steps/s" in lines[-1] and "done in" in lines[-1]
        assert all("ETA" in line for line in lines[:-1])
    quiet = deltasync(*args, "--quiet")
    assert quiet.returncode == 0
    assert not [line for line in quiet.stderr.splitlines() if "step " in line]


def test_ctrl_c_prints_the_summary_of_what_completed_and_exits_130(tmp_path):
    bag = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "deltasync_ros.cli.main", "simulate",
                             "config/paper/noncollab_vicsek_n121.yaml", "--out", str(bag),
                             "--json"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    # the identity (605 channels) is ~0.3 MB; then a chunk per 0.5 s of sim time: wait for two
    # the bag is written as cut.partial-XXXX.mcap and renamed when the run ends
    while max([p.stat().st_size for p in tmp_path.glob("cut.partial-*.mcap")] or [0]) \
            < 3_000_000:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    summary = json.loads(out)
    done = summary["steps"]
    assert 0 < done < 10_000
    assert summary["max_zeta_tail"] is None and summary["coherent"] is False  # no tail yet
    assert f"interrupted at t = {done * 0.01:.6g} s (step {done} of 10000)" in err
    inspect = deltasync("inspect", bag, "--json")
    assert inspect.returncode == 0, inspect.stderr
    recovered = json.loads(inspect.stdout)
    assert recovered["bag"]["status"] == "interrupted"
    assert recovered["bag"]["complete_step"] == done
    assert recovered["rho_final"] == summary["rho_final"]


def _summary(t_final, after, tail, coherent, steps=None):
    return {"dt": 0.01, "t_final": t_final, "steps": steps if steps is not None else
            round(t_final / 0.01), "coherent_after": after, "max_zeta_tail": tail,
            "coherent": coherent}


def test_verdict_lines_never_contradict_each_other():
    # within delta from 4.71 s on, but the tail window of a 5 s run starts at 4 s
    short = verdict_lines(_summary(5.0, 4.71, 1.9, False))
    assert "4.71 s" in short[0] and "t >= 4 s" in short[0]
    assert "NOT reached: the run is too short for its tail window" in short[1]
    assert "5.89 s" in short[1]
    reached = verdict_lines(_summary(10.0, 4.71, 0.9, True))
    assert reached[1] == "  verdict: delta-level coherence REACHED"
    never = verdict_lines(_summary(10.0, None, 1.9, False))
    assert "never" in never[0] and "NOT reached" in never[1]
    cut = verdict_lines(_summary(100.0, 1.0, None, False, steps=300))
    assert cut[1].startswith("  verdict: none: the run stopped at t = 3 s, before the tail")


def test_a_short_run_says_why_its_verdict_is_not_reached():
    proc = deltasync("simulate", "config/paper/noncollab_vicsek_n25.yaml", "--t-final", "5",
                     "--quiet")
    assert proc.returncode == 0, proc.stderr
    after = [line for line in proc.stdout.splitlines() if "coherent after" in line][0]
    verdict = [line for line in proc.stdout.splitlines() if "verdict" in line][0]
    if "REACHED" not in verdict:
        assert "tail window" in after and "too short for its tail window" in verdict


@pytest.mark.parametrize("suffix", [".pdf", ".svg"])
def test_simulate_and_inspect_write_vector_figures(tmp_path, suffix):
    figure, bag = tmp_path / f"run{suffix}", tmp_path / "run.mcap"
    proc = deltasync("simulate", "config/paper/collab_vicsek_n5.yaml", "--t-final", "1",
                     "--plot", figure, "--plot-outputs", "--out", bag, "--quiet")
    assert proc.returncode == 0, proc.stderr
    head = figure.read_bytes()[:5]
    assert head == (b"%PDF-" if suffix == ".pdf" else b"<?xml")
    again = tmp_path / f"again{suffix}"
    assert deltasync("inspect", bag, "--plot", again).returncode == 0
    assert again.stat().st_size > 1000


def test_bad_figure_options_are_refused_before_any_work(tmp_path):
    proc = deltasync("simulate", "config/paper/noncollab_vicsek_n5.yaml", "--plot",
                     tmp_path / "fig.jpg", "--out", tmp_path / "run.mcap")
    assert proc.returncode == 2
    assert "--plot" in proc.stderr and ".png, .pdf, .svg" in proc.stderr.replace(" or", ",")
    assert not (tmp_path / "run.mcap").exists()
    proc = deltasync("simulate", "config/paper/noncollab_vicsek_n5.yaml", "--plot",
                     tmp_path / "fig.png", "--dpi", "0")
    assert proc.returncode == 2 and "--dpi" in proc.stderr


def test_ctrl_c_of_the_continuous_engine_summarizes_the_time_reached():
    proc = subprocess.Popen([sys.executable, "-m", "deltasync_ros.cli.main", "simulate",
                             "config/paper/noncollab_vicsek_n25.yaml", "--engine", "continuous",
                             "--json"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    first = proc.stderr.readline()  # the first progress line: it is integrating
    assert "deltasync simulate: step " in first and proc.poll() is None, first
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    err = first + err
    assert proc.returncode == 130, err
    summary = json.loads(out)
    assert 0 < summary["steps"] < 10_000
    assert "interrupted at t = " in err and "s reached (of 100 s)" in err
