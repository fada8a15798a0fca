"""``deltasync sweep SPEC.yaml``: a grid of scenario variations (dotted keys as axes)."""

from __future__ import annotations

import os
import sys

from deltasync_ros.cli.common import StopFlag, probe_folder
from deltasync_ros.errors import InputError, RunInterrupted


def add_parser(verbs) -> None:
    parser = verbs.add_parser("sweep", help="run a grid of scenario variations")
    parser.add_argument("spec", help="sweep spec YAML (scenario, axes, out; see the README)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="override the spec's out folder")
    parser.add_argument("--workers", type=int, default=None, metavar="W",
                        help="parallel runs (default: the CPU cores less one, at least 1; "
                             "1 runs the cells in this process)")
    parser.add_argument("--dask", default=None, metavar="ADDRESS",
                        help="run the cells on a dask.distributed scheduler at ADDRESS "
                             "(e.g. tcp://host:8786), or 'local' for a LocalCluster of W "
                             "workers")
    parser.add_argument("--no-figures", action="store_true", help="write results.csv only")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--recompute-stale", action="store_true",
                        help="run again the stored cells that other code computed (default: "
                             "reuse them, with a warning)")
    parser.set_defaults(run=run)


def _check_out(out: str) -> None:
    """The out folder exists and takes files, or can be created (its parent does)."""
    if os.path.exists(out):
        if not os.path.isdir(out):
            raise InputError(f"out {out}: exists and is not a folder")
        probe_folder(out, f"out {out}")
        return
    parent = os.path.dirname(out)
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not parent or not os.path.isdir(parent):
        raise InputError(f"out {out}: cannot be created")
    probe_folder(parent, f"out {out}")


def run(args) -> int:
    from deltasync_ros.progress import Progress
    from deltasync_ros.sweep import load_spec, run_sweep
    from deltasync_ros.sweep.runner import RESULTS

    if args.workers is not None and not 1 <= args.workers <= 512:
        raise InputError(f"--workers: expected an integer in 1..512, found {args.workers}")
    spec = load_spec(args.spec, out=args.out)
    _check_out(spec.out)
    progress = Progress(len(spec.cells), label="deltasync sweep", unit="cell",
                        quiet=args.quiet)
    axes = " x ".join(f"{name} ({len(values)})" for name, values in spec.axes)
    print(f"deltasync sweep: {spec.name}: {len(spec.cells)} cells ({axes}), out {spec.out}",
          file=sys.stderr, flush=True)
    with StopFlag() as stop:
        outcome = run_sweep(spec, workers=args.workers, dask=args.dask, progress=progress,
                            stop=stop, figures=not args.no_figures,
                            recompute_stale=args.recompute_stale)
    progress.close("interrupted" if outcome.interrupted else None)
    if outcome.stale:
        print(f"deltasync sweep: warning: {outcome.stale} reused cells were computed by other "
              f"code than this deltasync_ros (--recompute-stale runs them again)",
              file=sys.stderr, flush=True)
    ok = sum(1 for row in outcome.rows if row["status"] == "ok")
    coherent = sum(1 for row in outcome.rows if row["summary"].get("coherent") is True)
    print(f"sweep {spec.name}: {len(outcome.rows)}/{len(spec.cells)} cells in "
          f"{os.path.join(spec.out, RESULTS)} ({outcome.ran} run now, {outcome.reused} reused; "
          f"{ok} ok, {outcome.failed} failed runs, {outcome.errors} errors; delta reached in "
          f"{coherent}); wall {outcome.wall_s:.1f} s")
    if outcome.interrupted:
        raise RunInterrupted(f"after {outcome.ran} cells (finished cells are kept; rerun to "
                             f"resume)")
    return 1 if outcome.errors else 0
