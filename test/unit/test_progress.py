"""Progress reports: throttled plain lines off a terminal, a bar on one, nothing when quiet;
each report gives step k/K, sim time, steps/s and an ETA."""

import io

from deltasync_ros.progress import PLAIN_INTERVAL_S, Progress, format_duration


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def _feed(progress, clock, steps, rate, until=None):
    """Steps at ``rate`` steps per wall second, calling back every 10 steps."""
    for k in range(0, (until or steps) + 1, 10):
        clock.now = k / rate
        progress(k, steps, clock.now)


def test_plain_lines_every_interval_with_all_figures():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(4000, dt=0.01, label="deltasync simulate", stream=out, clock=clock)
    _feed(progress, clock, 4000, rate=200.0)  # 20 s of wall time
    progress.close()
    lines = out.getvalue().splitlines()
    # one line per 5 s of wall time (none at once), then the last one
    assert len(lines) == int(20 / PLAIN_INTERVAL_S)
    first = lines[0]
    assert first.startswith("deltasync simulate: step 1000/4000 (25.0 %)")
    assert "t = 10.00 s" in first and "200 steps/s" in first and "ETA 15 s" in first
    assert lines[-1].endswith("done in 20 s")
    assert "\r" not in out.getvalue()


def test_quiet_writes_nothing_and_a_short_run_no_line():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(100, dt=0.01, quiet=True, stream=out, clock=clock)
    _feed(progress, clock, 100, rate=10.0)
    progress.close("interrupted")
    assert out.getvalue() == ""
    progress = Progress(100, dt=0.01, stream=out, clock=clock)
    clock.now = 0.0
    progress.started = 0.0
    _feed(progress, clock, 100, rate=1000.0)  # 0.1 s: the summary follows at once
    progress.close()
    assert out.getvalue() == ""


def test_interrupted_run_says_where_it_stopped():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(1000, dt=0.01, label="deltasync launch", stream=out, clock=clock)
    _feed(progress, clock, 1000, rate=100.0, until=700)
    progress.close("interrupted")
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("deltasync launch: step 700/1000 (70.0 %), t = 7.00 s")
    assert last.endswith("(interrupted)") and "ETA" not in last


def test_continuous_engine_reports_the_sim_time_reached():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(2000, dt=0.01, label="deltasync simulate", stream=out, clock=clock)
    for t in (0.0, 3.0, 2.5, 6.0):  # solve_ivp's trial steps may look back
        clock.now += 3.0
        progress(int(t / 0.01), 2000, clock.now, t=t)
    progress.close()
    lines = out.getvalue().splitlines()
    assert "t = 3.00 s reached" in lines[0]
    assert "step 600/2000" in lines[-1] and "t = 6.00 s reached" in lines[-1]
    assert progress.k == 600


def test_terminal_bar_redraws_in_place():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(500, dt=0.01, label="deltasync simulate", stream=out, tty=True,
                        clock=clock)
    _feed(progress, clock, 500, rate=100.0)
    progress.close()
    text = out.getvalue()
    assert "\r" in text and "500/500" in text and "t = 5.00 s" in text


def test_runs_as_units_without_sim_time():
    clock, out = FakeClock(), io.StringIO()
    progress = Progress(16, label="reproduce_paper", unit="run", stream=out, clock=clock)
    for k in range(1, 17):
        clock.now = 10.0 * k
        progress.update(k)
    progress.close()
    first = out.getvalue().splitlines()[0]
    assert first.startswith("reproduce_paper: run 1/16") and "t =" not in first
    assert "0.1 runs/s" in first and "ETA 2 min 30 s" in first
    assert format_duration(3725) == "1 h 02 min" and format_duration(float("nan")) == "?"
