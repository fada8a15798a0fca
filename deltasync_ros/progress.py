"""Progress of long work on stderr: step k/K, sim time, steps/s and an ETA, throttled.

On a terminal it is a tqdm bar redrawn in place (about 5 times a second). Anywhere else (a log
file, CI, ``nohup``, a pipe) it is one plain line about every ``PLAIN_INTERVAL_S`` seconds, plus
a last line at the end, so a log shows that a run is alive and how far it got. ``quiet``
silences it. Nothing is ever written to stdout, which stays clean for ``--json``.

One ``Progress`` serves every long loop: the engines call it as ``progress(k, steps, wall)``
(``wall`` in seconds since the loop started), the launcher forwards the supervisor's reports
the same way, and a sweep or a script counts whole runs with ``unit="run"`` and no ``dt``.
"""

from __future__ import annotations

import math
import sys
import time

PLAIN_INTERVAL_S = 5.0  # one line per this many seconds when stderr is not a terminal
TTY_INTERVAL_S = 0.2


def format_duration(seconds: float) -> str:
    """'42 s', '3 min 05 s', '1 h 02 min'; '?' when unknown."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "?"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    if seconds < 3600:
        return f"{seconds // 60} min {seconds % 60:02d} s"
    return f"{seconds // 3600} h {(seconds % 3600) // 60:02d} min"


class Progress:
    """A throttled progress report on stderr.

    Parameters
    ----------
    total : int
        K, the number of steps (or runs) of the work.
    dt : float, optional
        The step's length in sim time: the report then gives t = k dt.
    label : str
        Prefix of every plain line, e.g. ``deltasync simulate``.
    unit : str
        ``step`` (default) or e.g. ``run``.
    quiet : bool
        Report nothing.
    tty : bool, optional
        Force the terminal (tqdm) or plain style; default: whether ``stream`` is a terminal.
    stream : file, optional
        Default ``sys.stderr``.
    interval : float, optional
        Seconds between plain lines (default ``PLAIN_INTERVAL_S``).
    reached : bool
        Say "t = ... s reached" (an adaptive integrator reports how far it got, not steps).
    clock : callable, optional
        Wall clock for the throttle and for calls without ``wall`` (tests pass a fake one).
    """

    def __init__(self, total: int, *, dt: float | None = None, label: str = "deltasync",
                 unit: str = "step", quiet: bool = False, tty: bool | None = None,
                 stream=None, interval: float | None = None, reached: bool = False,
                 clock=time.monotonic):
        self.total = max(int(total), 0)
        self.dt, self.label, self.unit, self.quiet = dt, label, unit, quiet
        self.reached = reached
        self.stream = sys.stderr if stream is None else stream
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.interval = (TTY_INTERVAL_S if tty else PLAIN_INTERVAL_S) if interval is None \
            else float(interval)
        self.clock = clock
        self.started = clock()
        self.k = 0
        self.t = None
        self.wall = 0.0
        # a terminal shows the bar at once; a log gets its first line after one interval
        self._last_report = None if tty else self.started
        self._printed_k = None
        self._bar = None
        self._closed = False

    # -- feeding ----------------------------------------------------------------------------
    def __call__(self, k: int, steps: int | None = None, wall: float | None = None,
                 t: float | None = None) -> None:
        """The engines' callback: k steps done of ``steps`` after ``wall`` seconds."""
        if steps is not None and int(steps) != self.total:
            self.total = max(int(steps), 0)
        self.update(k, wall=wall, t=t)

    def update(self, k: int, *, wall: float | None = None, t: float | None = None) -> None:
        """k units done; ``t`` the sim time reached (default k dt); reported when due."""
        now = self.clock()
        self.k = max(self.k, int(k))  # a trial step of solve_ivp may look back in time
        if t is not None:
            self.t = t if self.t is None else max(self.t, float(t))
        self.wall = (now - self.started) if wall is None else float(wall)
        if self.quiet or self._closed or self.k == 0:  # nothing done yet: nothing to say
            return
        due = self._last_report is None or now - self._last_report >= self.interval
        if due or (self.k >= self.total and self._printed_k is not None):
            self._last_report = now
            self._report(final=False)

    def close(self, note: str | None = None) -> None:
        """The last report (once): where the work got to, with ``note`` (e.g. 'interrupted')."""
        if self._closed:
            return
        self._closed = True
        if self.quiet:
            return
        if self._bar is not None:
            self._sync_bar()
            self._bar.close()
            self._bar = None
            if note:
                self.stream.write(f"{self.label}: {note} at {self.describe(final=True)}\n")
                self.stream.flush()
            return
        if note or (self._printed_k is not None and self._printed_k != self.k):
            self._report(final=True, note=note)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("interrupted" if exc_type is KeyboardInterrupt else None)

    # -- figures ----------------------------------------------------------------------------
    @property
    def sim_time(self) -> float | None:
        if self.t is not None:
            return self.t
        return None if self.dt is None else self.k * self.dt

    @property
    def rate(self) -> float | None:
        """Units per wall second so far (None before the first second of data)."""
        return self.k / self.wall if self.wall > 0 and self.k > 0 else None

    @property
    def eta(self) -> float | None:
        rate = self.rate
        return None if rate is None else max(self.total - self.k, 0) / rate

    def describe(self, final: bool = False) -> str:
        """'step 1200/40000 (3.0 %), t = 12.00 s, 810 steps/s, ETA 48 s'."""
        share = 100.0 * self.k / self.total if self.total else 100.0
        parts = [f"{self.unit} {self.k}/{self.total} ({share:.1f} %)"]
        if self.sim_time is not None:
            reached = self.reached or self.t is not None
            parts.append(f"t = {self.sim_time:.2f} s" + (" reached" if reached else ""))
        rate = self.rate
        if rate is None:
            parts.append(f"? {self.unit}s/s")
        else:
            parts.append(f"{rate:.3g} {self.unit}s/s" if rate < 10 else
                         f"{rate:.0f} {self.unit}s/s")
        if self.k < self.total and not final:
            parts.append(f"ETA {format_duration(self.eta)}")
        else:
            parts.append(f"done in {format_duration(self.wall)}")
        return ", ".join(parts)

    # -- output -----------------------------------------------------------------------------
    def _report(self, final: bool, note: str | None = None) -> None:
        if self.tty:
            self._draw_bar()
            return
        self._printed_k = self.k
        line = f"{self.label}: {self.describe(final=bool(note))}"
        if note:
            line += f" ({note})"
        self.stream.write(line + "\n")
        self.stream.flush()

    def _draw_bar(self) -> None:
        self._printed_k = self.k
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, file=self.stream, unit=self.unit, leave=True,
                             dynamic_ncols=True, mininterval=0, maxinterval=0,
                             desc=self.label.split(": ")[-1], smoothing=0.3)
        self._sync_bar()

    def _sync_bar(self) -> None:
        bar = self._bar
        bar.n = min(self.k, self.total)
        if self.sim_time is not None:
            bar.set_postfix_str(f"t = {self.sim_time:.2f} s", refresh=False)
        bar.refresh()


def noop(*_args, **_kwargs) -> None:
    """A progress callback that reports nothing."""
