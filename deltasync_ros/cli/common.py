"""Helpers shared by the verbs: loading + designing a scenario, warnings, JSON, progress."""

from __future__ import annotations

import errno
import math
import os
import signal
import stat
import sys
import tempfile
import threading

from deltasync_ros.errors import InputError, RunFailed
from deltasync_ros.files import dumps_json
from deltasync_ros.inputs import shown_path


def warn(verb: str, message: str) -> None:
    print(f"deltasync {verb}: warning: {message}", file=sys.stderr)


def load_scenario_or_bag(path: str):
    """A scenario file, or the scenario stored in a bag (RUN.mcap) with the bag's horizon."""
    from deltasync_ros.scenario import load_scenario

    if not str(path).lower().endswith(".mcap"):
        return load_scenario(path)
    import dataclasses

    from deltasync_ros.bag import load_stored_scenario, read_bag
    from deltasync_ros.scenario import whole_steps

    scenario = load_stored_scenario(path)
    horizon = read_bag(path, decode=False, stop_after_attachments=True).metadata.get("t_final")
    if horizon:
        try:
            horizon = float(horizon)
        except ValueError:
            raise InputError(f"{shown_path(path)}: the bag's t_final {horizon[:40]!r} is not a "
                             f"number") from None
        sim = scenario.simulation
        if not (math.isfinite(horizon) and horizon > 0):
            raise InputError(f"{shown_path(path)}: the bag's t_final {horizon!r} is not a "
                             f"positive number")
        whole_steps(horizon, sim.dt, f"{shown_path(path)}: the bag's t_final", sim.substeps)
        sim = dataclasses.replace(sim, t_final=horizon)
        scenario = dataclasses.replace(scenario, simulation=sim)
    return scenario


def load_and_design(path: str, verb: str):
    """Load a scenario (or a bag's stored scenario) and synthesize its protocol.

    Warnings go to stderr.
    """
    from deltasync_ros.design import synthesize

    scenario = load_scenario_or_bag(path)
    design = synthesize(scenario.model, scenario.protocol)
    for message in design.warnings:
        warn(verb, message)
    return scenario, design


def dump_json(obj) -> str:
    """Strict JSON (no NaN/Infinity) of a summary or design object, indented."""
    return dumps_json(obj, indent=2)


def _os_reason(exc: OSError) -> str:
    return os.strerror(exc.errno) if exc.errno else type(exc).__name__


def probe_folder(folder: str, what: str) -> None:
    """Refuse a folder we cannot create files in (read-only mount, immutable, /proc, /sys).

    Permissions alone do not say it (root ignores them; a read-only mount is not in the mode
    bits): a temporary file is created and removed.
    """
    try:
        handle, probe = tempfile.mkstemp(prefix=".deltasync-probe-", dir=folder)
    except OSError as exc:
        raise InputError(f"{what}: cannot create files in {shown_path(folder)}: "
                         f"{_os_reason(exc)}") from None
    os.close(handle)
    try:
        os.unlink(probe)
    except OSError:
        pass


def check_output_path(path: str | None, option: str, suffixes: tuple[str, ...]) -> None:
    """Refuse, before any work, an output path that cannot be written.

    The folder must exist and take new files, the name must end in one of ``suffixes``, and an
    existing target must be a regular file (not a folder, a device or a FIFO). Outputs are
    written under a temporary name and renamed at the end, so the folder is what counts.
    """
    if path is None:
        return
    what = f"{option} {shown_path(path)}"
    try:
        folder = os.path.dirname(os.path.abspath(path))
        if not path.lower().endswith(suffixes):
            raise InputError(f"{what}: expected a file name ending in {' or '.join(suffixes)}")
        if not os.path.isdir(folder):
            raise InputError(f"{what}: folder {shown_path(folder)} does not exist")
        try:
            info = os.stat(path)
        except FileNotFoundError:
            info = None
        if info is not None and not stat.S_ISREG(info.st_mode):
            kind = "a folder" if stat.S_ISDIR(info.st_mode) else "not a regular file"
            raise InputError(f"{what}: exists and is {kind}")
    except OSError as exc:  # ENAMETOOLONG, ENOTDIR, ELOOP, ...
        raise InputError(f"{what}: {_os_reason(exc)}") from None
    probe_folder(folder, what)


class StagedOutput:
    """An output file written under a visible temporary name beside its target.

    ``RUN.mcap`` is written as ``RUN.partial-XXXX.mcap`` and renamed into place by
    ``commit``: an existing file is never truncated by a run that then fails, and a run that
    is killed leaves its partial bag under that name (``deltasync inspect`` salvages it).
    """

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        folder, base = os.path.split(self.path)
        stem, suffix = os.path.splitext(base)
        self.existed = os.path.exists(self.path)
        try:
            handle, self.tmp = tempfile.mkstemp(prefix=f"{stem}.partial-", suffix=suffix,
                                                dir=folder)
        except OSError as exc:
            raise InputError(f"{shown_path(path)}: cannot create files in "
                             f"{shown_path(folder)}: {_os_reason(exc)}") from None
        os.close(handle)
        self.shown = shown_path(path)
        self.committed = False

    def commit(self) -> None:
        """Move the finished file into place (with the umask's permissions)."""
        mask = os.umask(0o022)
        os.umask(mask)
        os.chmod(self.tmp, 0o666 & ~mask)
        os.replace(self.tmp, self.path)
        self.committed = True

    def discard(self) -> None:
        try:
            os.unlink(self.tmp)
        except FileNotFoundError:
            pass

    def write_failed(self, exc: OSError) -> RunFailed:
        """The one-line failure of a write that did not complete (a full disk, a lost mount)."""
        left = (f"; the partial bag is {shown_path(self.tmp)}"
                if os.path.exists(self.tmp) and os.path.getsize(self.tmp) > 0 else "")
        if not left:
            self.discard()
        kept = f"; {self.shown} was not changed" if self.existed else ""
        reason = "no space left on device" if exc.errno == errno.ENOSPC else _os_reason(exc)
        return RunFailed(f"cannot write {self.shown}: {reason}{left}{kept}")


def progress_for(verb: str, steps: int, dt: float, quiet: bool, **options):
    """The progress report of a run on stderr (``deltasync_ros.progress``)."""
    from deltasync_ros.progress import Progress

    return Progress(steps, dt=dt, label=f"deltasync {verb}", quiet=quiet, **options)


def run_progress(verb: str, scenario, t_final, quiet: bool, **options):
    """The progress report of a lock-step or distributed run: in steps of dt, or with
    ``step: adaptive`` in ticks of the step grid (the engines report t_k = ticks * tick)."""
    from deltasync_ros.scenario import horizon_steps

    sim = scenario.simulation
    steps = horizon_steps(sim.t_final if t_final is None else t_final, sim.dt)
    if sim.step == "adaptive":
        ticks = round(sim.dt / sim.dt_min)
        return progress_for(verb, steps * ticks, sim.dt_min, quiet, unit="tick", **options)
    return progress_for(verb, steps, sim.dt, quiet, **options)


class StopFlag:
    """SIGINT/SIGTERM set a flag that the engine checks at every step boundary, so a run stops
    cleanly with the summary of what completed; a second signal goes to the handler that was
    there before (the bag writer's, or KeyboardInterrupt). Use as a context manager."""

    def __init__(self):
        self.event = threading.Event()
        self.signum = None
        self._previous = {}

    def is_set(self) -> bool:
        return self.event.is_set()

    def _handle(self, signum, frame):
        if not self.event.is_set():
            self.signum = signum
            self.event.set()
            return
        previous = self._previous.get(signum)
        if callable(previous):
            previous(signum, frame)
        elif previous != signal.SIG_IGN:
            raise KeyboardInterrupt

    def __enter__(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


# -- figures -----------------------------------------------------------------------------------
def add_plot_arguments(parser) -> None:
    """--plot FIG.{png,pdf,svg}, --dpi and --plot-outputs (simulate, launch, inspect)."""
    parser.add_argument("--plot", metavar="FIG", default=None,
                        help="write a figure: FIG.png, FIG.pdf or FIG.svg")
    parser.add_argument("--dpi", type=float, default=None,
                        help="resolution of a PNG figure (default 300)")
    parser.add_argument("--plot-outputs", action="store_true",
                        help="add the y_i(t) panel(s) to the figure")


def check_plot_arguments(args) -> None:
    """Refuse a bad --plot path or --dpi before any work."""
    from deltasync_ros.figures import FORMATS

    check_output_path(args.plot, "--plot", FORMATS)
    if args.dpi is not None and not (args.dpi > 0 and args.dpi < 1e4):
        raise InputError(f"--dpi: expected a number in (0, 10000), found {args.dpi:g}")


def write_plot(args, arrays: dict, summary: dict, title: str, graph=None) -> None:
    """The figure of a run, as the --plot options ask (one column per weakly connected part)."""
    from deltasync_ros.figures import panel_groups, plot_run

    plot_run(args.plot, arrays, summary, title=title,
             groups=None if graph is None else panel_groups(graph), dpi=args.dpi,
             outputs=args.plot_outputs)


# -- the verdict, in words ---------------------------------------------------------------------
def verdict_lines(summary: dict) -> list:
    """'coherent after' and 'verdict' lines that cannot contradict each other.

    The verdict needs the whole tail window (the last 20 % of the horizon) within delta. A run
    can be within delta from some time on (``coherent_after``) and still miss the verdict when
    that time falls inside the window: the run is then too short for its tail window, and the
    lines say so, with the horizon that would put the window after it.
    """
    from deltasync_ros.run.summary import TAIL_FRACTION, tail_start_index
    from deltasync_ros.scenario import horizon_steps

    dt, horizon = summary["dt"], summary["t_final"]
    planned = horizon_steps(horizon, dt)
    tail_t = tail_start_index(planned) * dt
    window = f"the tail window t >= {tail_t:.4g} s (the last {TAIL_FRACTION:.0%})"
    after = summary.get("coherent_after")
    if summary.get("max_zeta_tail") is None:
        reached_t = summary.get("t_reached")
        if reached_t is None:  # a fixed step: t = steps dt
            reached_t = max(summary.get("steps") or 0, 0) * dt
        return [f"  coherent after: {'n/a' if after is None else f'{after:.4g} s'} (of the "
                f"{reached_t:.4g} s completed)",
                f"  verdict: none: the run stopped at t = {reached_t:.4g} s, before {window}"]
    if summary.get("coherent"):
        return [f"  coherent after: {after:.4g} s (within delta from then to the end)",
                "  verdict: delta-level coherence REACHED"]
    if after is None:
        return ["  coherent after: never (the last sample is outside delta)",
                f"  verdict: delta-level coherence NOT reached ({window} leaves delta)"]
    if after > tail_t:
        needed = dt * (int(after / (1.0 - TAIL_FRACTION) / dt - 1e-9) + 1)
        return [f"  coherent after: {after:.4g} s (within delta from then to the end, but "
                f"{window} starts earlier)",
                f"  verdict: delta-level coherence NOT reached: the run is too short for its "
                f"tail window; a horizon above {needed:.4g} s puts the window after "
                f"{after:.4g} s"]
    return [f"  coherent after: {after:.4g} s",
            f"  verdict: delta-level coherence NOT reached ({window} leaves delta)"]
