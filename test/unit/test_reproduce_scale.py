"""scripts/reproduce_scale: rows resume, a CPU-limited row is recorded as partial (how far it
got, not skipped), and a rerun with more CPU time replaces it; SIGINT / SIGTERM (raised at a
chosen step, never on a timer) end the running row as partial, start no further row and exit
130, and a row they stopped runs again on a rerun."""

import json
import os
import signal

import pytest
from script_modules import load_script

scale = load_script("reproduce_scale")
IS_SET = scale.CpuLimit.is_set  # unpatched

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


def signal_at_step(monkeypatch, k, signum):
    """Every row's k-th step (the engine's k-th interrupt check) raises ``signum`` in this
    process: deterministic, and only with reproduce_scale's handler installed (checked first:
    SIGTERM's default action would end the whole pytest run). A later call replaces it."""
    is_set = IS_SET

    def at_step(self):
        if self.steps == k - 1:
            assert isinstance(signal.getsignal(signum), scale.Stop), signal.getsignal(signum)
            signal.raise_signal(signum)  # its handler runs before raise_signal returns
        return is_set(self)

    monkeypatch.setattr(scale.CpuLimit, "is_set", at_step)


def test_a_signal_ends_the_row_as_partial_and_no_further_row_runs(tmp_path, monkeypatch,
                                                                   capsys):
    """SIGTERM during a row: it ends at that step boundary, is recorded (stopped_by), the next
    case (collaborative) is not started, the table is written, and the exit code is 130; the
    row is not done for a rerun, with or without a CPU limit."""
    out = str(tmp_path)
    before = signal.getsignal(signal.SIGTERM)
    signal_at_step(monkeypatch, 200, signal.SIGTERM)
    assert scale.main(["--out", out, "--t-final", "30", "--graph", "vicsek", "--n", "5",
                       "--quiet"]) == scale.INTERRUPTED == 130
    (row,) = rows_of(out)
    assert row["partial"] and row["stopped_by"] == "SIGTERM" and row["cpu_limit_s"] is None
    assert row["steps"] == 200 - 1 and row["failure"].startswith("at t = ")
    assert 0 < row["t_reached"] < 30 and row["protocol"] == "noncollaborative"
    printed = capsys.readouterr().out
    assert "stopped by SIGTERM: the row that was running is recorded as partial" in printed
    assert "exit 130" in printed and "| noncollaborative | vicsek | 5 | " in printed
    assert "Stopped before the horizon" in open(os.path.join(out, "table.md")).read()
    assert signal.getsignal(signal.SIGTERM) == before  # the handler is restored
    assert not scale.is_done(row, None) and not scale.is_done(row, 1e9)


def test_a_row_stopped_by_a_signal_runs_again_under_the_same_cpu_limit(tmp_path, monkeypatch):
    """A row that SIGINT stopped long before its --cpu-limit is not done for a rerun with the
    same limit: the rerun runs it again (here stopped again, later) and the later row wins."""
    out = str(tmp_path)
    args = ["--out", out, "--t-final", "30", "--cpu-limit", "600"] + CASE
    signal_at_step(monkeypatch, 100, signal.SIGINT)
    assert scale.main(args) == 130
    (first,) = rows_of(out)
    assert first["stopped_by"] == "SIGINT" and first["cpu_limit_s"] == 600
    assert not scale.is_done(first, 600)
    signal_at_step(monkeypatch, 300, signal.SIGINT)
    assert scale.main(args) == 130
    earlier, later = rows_of(out)
    assert earlier == first and later["steps"] == 300 - 1 > first["steps"]
    assert later["t_reached"] > first["t_reached"]
    assert scale.load_rows(os.path.join(out, "rows.jsonl")) == [later]


def test_a_signal_after_a_row_completed_leaves_it_complete(tmp_path, monkeypatch, capsys):
    """SIGTERM after the row's run returned: the row is complete (not partial, no stopped_by),
    no further row starts, and the exit code is still 130."""
    out = str(tmp_path)
    run_lockstep = scale.run_lockstep

    def then_signal(*args, **kwargs):
        result = run_lockstep(*args, **kwargs)
        assert isinstance(signal.getsignal(signal.SIGTERM), scale.Stop)
        signal.raise_signal(signal.SIGTERM)
        return result

    monkeypatch.setattr(scale, "run_lockstep", then_signal)
    assert scale.main(["--out", out, "--t-final", "0.2", "--graph", "vicsek", "--n", "5",
                       "--quiet"]) == 130
    (row,) = rows_of(out)  # the collaborative case did not start
    assert row["protocol"] == "noncollaborative" and row["failure"] is None
    assert not row["partial"] and row["stopped_by"] is None and row["recent"] is None
    assert row["t_reached"] == pytest.approx(0.2)
    assert "stopped by SIGTERM: no row was interrupted" in capsys.readouterr().out
    assert scale.is_done(row, None)
