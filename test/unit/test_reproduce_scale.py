"""scripts/reproduce_scale: rows resume, a CPU-limited row is recorded as partial (how far it
got, not skipped), and a rerun with more CPU time replaces it."""

import json
import os

import pytest
from script_modules import load_script

scale = load_script("reproduce_scale")

CASE = ["--graph", "vicsek", "--n", "5", "--protocol", "noncollaborative", "--quiet"]


def rows_of(out):
    with open(os.path.join(out, "rows.jsonl"), encoding="utf-8") as handle:
        return [json.loads(line) for line in handle if line.strip()]


@pytest.fixture(scope="module")
def complete(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("scale"))
    assert scale.main(["--out", out, "--t-final", "0.2"] + CASE) == 0
    return out


def test_a_row_is_complete_and_a_rerun_skips_it(complete, capsys):
    (row,) = rows_of(complete)
    assert not row["partial"] and row["t_reached"] == pytest.approx(0.2)
    assert row["recent"] is None and row["dt_min"] == 0.01 / 512
    assert sum(row["dt_limited_by"].values()) > 0 and row["dt_min_excess"] is None
    assert row["cpu_s"] > 0 and row["steps"] > 0 and row["N"] == 5
    assert os.path.exists(os.path.join(complete, "scale.png"))
    assert scale.main(["--out", complete, "--t-final", "0.2"] + CASE) == 0
    assert len(rows_of(complete)) == 1  # nothing run again
    assert "| noncollaborative | vicsek | 5 |" in capsys.readouterr().out


def test_a_cpu_limited_row_is_partial_and_more_time_replaces_it(tmp_path, capsys):
    out = str(tmp_path)
    assert scale.main(["--out", out, "--t-final", "5", "--cpu-limit", "0.3"] + CASE) == 0
    (row,) = rows_of(out)
    assert row["partial"] and 0 < row["t_reached"] < 5 and row["cpu_limit_s"] == 0.3
    assert row["failure"].startswith("at t = ")
    # the rate it ended with: no step is shorter than dt_min, and the bracket is ordered
    recent = row["recent"]
    assert 0 <= recent["t_from"] < recent["t_to"] <= row["t_reached"]
    assert 0 < recent["steps_per_sim_s"] <= 1.0 / row["dt_min"] * (1 + 1e-12)
    at_rate, at_floor, traced = scale.estimates(row)
    assert traced and row["cpu_s"] < at_rate <= at_floor
    table = open(os.path.join(out, "table.md"), encoding="utf-8").read()
    assert "Stopped before the horizon" in table and "| noncollaborative | vicsek | 5 |" in table
    assert row["stopped_by"] == "cpu_limit"
    assert not os.path.exists(os.path.join(out, "scale.png"))  # the figure has final rows only
    # the same limit again: done; a larger one: rerun, and the later row wins
    assert scale.main(["--out", out, "--t-final", "5", "--cpu-limit", "0.3"] + CASE) == 0
    assert len(rows_of(out)) == 1
    assert scale.main(["--out", out, "--t-final", "5", "--cpu-limit", "0.6"] + CASE) == 0
    first, second = rows_of(out)
    assert second["t_reached"] > first["t_reached"]
    assert [r["cpu_limit_s"] for r in scale.load_rows(os.path.join(out, "rows.jsonl"))] == [0.6]


def test_a_bad_cpu_limit_is_refused(tmp_path):
    with pytest.raises(SystemExit) as exc:
        scale.main(["--out", str(tmp_path), "--cpu-limit", "0"] + CASE)
    assert exc.value.code == 2


def test_a_signal_ends_the_row_as_partial_and_no_further_row_runs(tmp_path, capsys):
    """SIGTERM during a row: it ends at a step boundary, is recorded (stopped_by), and the
    next case (collaborative) is not started; a rerun without a limit runs the row again."""
    import signal
    import threading

    out = str(tmp_path)
    before = signal.getsignal(signal.SIGTERM)
    timer = threading.Timer(1.5, os.kill, (os.getpid(), signal.SIGTERM))
    timer.start()
    try:
        assert scale.main(["--out", out, "--t-final", "30", "--graph", "vicsek", "--n", "5",
                           "--quiet"]) == 0
    finally:
        timer.cancel()
    (row,) = rows_of(out)
    assert row["partial"] and row["stopped_by"] == "SIGTERM" and row["cpu_limit_s"] is None
    assert 0 < row["t_reached"] < 30 and row["protocol"] == "noncollaborative"
    assert "stopped by SIGTERM" in capsys.readouterr().out
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is restored
    assert not scale.is_done(row, None)
