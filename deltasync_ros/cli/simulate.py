"""``deltasync simulate SCENARIO``: the in-process reference engine (lock-step or continuous)."""

from __future__ import annotations

import math
import sys

from deltasync_ros.cli.common import (
    StagedOutput,
    StopFlag,
    add_plot_arguments,
    check_output_path,
    check_plot_arguments,
    dump_json,
    load_and_design,
    progress_for,
    run_progress,
    verdict_lines,
    warn,
    write_plot,
)
from deltasync_ros.errors import InputError, RunFailed


def add_parser(verbs) -> None:
    parser = verbs.add_parser("simulate", help="run the in-process reference engine")
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("--t-final", type=float, default=None, metavar="T",
                        help="override simulation.t_final (seconds)")
    parser.add_argument("--engine", choices=("lockstep", "continuous"), default="lockstep",
                        help="lockstep (default; what the ROS runtime runs) or continuous "
                             "(solve_ivp accuracy reference)")
    parser.add_argument("--method", choices=("auto", "DOP853", "RK45", "Radau"), default="auto",
                        help="continuous engine: DOP853 or RK45 (explicit), Radau (implicit, "
                             "sparse Jacobian) or auto (default: explicit until stiff, then "
                             "Radau)")
    parser.add_argument("--switching", choices=("auto", "located", "corrected"),
                        default="auto",
                        help="continuous engine: how a switch of an adaptation law is handled: "
                             "located (the step is cut at every switch, exact), corrected "
                             "(noncollaborative: accounted for inside the step) or auto "
                             "(default: corrected from 100 agents on, else located)")
    parser.add_argument("--check-dt", action="store_true",
                        help="rerun at dt/2 in the lock-step engine and report whether the "
                             "verdict and every final gain (within 1 %%) are unchanged")
    parser.add_argument("--out", metavar="RUN.mcap", default=None, help="write an MCAP bag")
    add_plot_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the run summary as JSON")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (warnings and errors still go there)")
    parser.set_defaults(run=run)


def _fmt(value, spec: str = ".6g") -> str:
    return "n/a" if value is None else format(value, spec)


def _span(values) -> str:
    known = [v for v in values or [] if v is not None]
    return f"[{min(known):.6g}, {max(known):.6g}]" if known else "n/a (no step completed)"


def network_line(net: dict) -> str:
    """The run summary's ``network`` object as one line (a scenario with a network section)."""
    rate = "" if net.get("lost_fraction") is None else f" ({100 * net['lost_fraction']:.3g} %)"
    age = net.get("max_sample_age", -1)
    used = ("no neighbour sample was used" if age is None or age < 0 else
            f"oldest sample used: {age} steps")
    tail = net.get("max_zeta_used_tail")
    seen = "" if tail is None else f"; max ||zeta_used|| over the last 20 %: {tail:.6g}"
    return f"  network: {net['lost']} of {net['samples']} samples lost{rate}; {used}{seen}"


def dt_min_line(summary: dict) -> str | None:
    """With step: adaptive, when the rule asked for a step below dt_min on some steps: there
    the tolerance was not met (the summary's ``dt_limited_by``)."""
    counts = summary.get("dt_limited_by") or {}
    floor = counts.get("dt_min", 0)
    if not floor:
        return None
    excess = summary.get("dt_min_excess") or {}
    asked = "the rule asked for less"
    if excess:
        asked = (f"the hold error up to {excess['max']:.3g} times the tolerance, "
                 f"{excess['mean']:.3g} on average")
        if excess["stability"]:
            asked += f"; {excess['stability']} of them above the stability bound too"
    return (f"  adaptive step held at dt_min on {floor} of {sum(counts.values())} steps ({asked}"
            f"): the tolerance was not met there; lower simulation.dt_min")


def human_summary(summary: dict, name: str) -> str:
    """The run summary as a few lines of text (robust to runs that stopped early)."""
    if summary.get("step") == "adaptive":
        span = (f"{_fmt(summary.get('dt_min_used'), 'g')}..{_fmt(summary.get('dt_max_used'), 'g')}"
                f" s")
        steps = f"{summary['steps']} adaptive steps of {span}"
    else:
        steps = f"{summary['steps']} steps of {summary['dt']:g} s"
    lines = [
        f"scenario {name}: {summary['protocol']}, N = {summary['N']}, "
        f"{steps} (t_final = {summary['t_final']:g} s)",
        f"  d = {summary['d']:.6g}, delta = {summary['delta']:.6g}",
        f"  max ||zeta_i|| over the last 20 %: {_fmt(summary['max_zeta_tail'])}",
    ]
    if summary["protocol"] == "collaborative":
        czeta = summary["max_czeta_tilde_tail"]
        lines.append(f"  max ||C zeta~_i|| over the last 20 %: {_fmt(czeta)}")
    lines.extend(verdict_lines(summary))
    if summary.get("gains_settled") is False:
        lines.append(f"  gains still adapting at the end (a gain moved "
                     f"{100 * summary['gains_tail_change']:.3g} % over the last 20 %)")
    floor = dt_min_line(summary)
    if floor:
        lines.append(floor)
    lines.append(f"  rho_final in {_span(summary['rho_final'])}")
    if summary.get("alpha_final") is not None:
        lines.append(f"  alpha_final in {_span(summary['alpha_final'])}")
    if summary.get("network") is not None:
        lines.append(network_line(summary["network"]))
    rate = summary.get("steps_per_s")
    lines.append(f"  wall {summary['wall_s']:.3f} s" + (f" ({rate:.0f} steps/s)" if rate else ""))
    if summary.get("dt_check") is not None:
        lines.append(dt_check_line(summary["dt_check"]))
    return "\n".join(lines)


def check_t_final(t_final: float | None, scenario) -> None:
    """``--t-final`` follows the rule of ``simulation.t_final``: a whole number of steps of
    dt, within the step limits."""
    from deltasync_ros.inputs import finite_number
    from deltasync_ros.scenario import whole_steps

    if t_final is None:
        return
    if not (math.isfinite(t_final) and t_final > 0):
        raise InputError(f"--t-final: expected a finite number > 0, found {t_final}")
    finite_number(t_final, "--t-final", positive=True)
    sim = scenario.simulation
    whole_steps(t_final, sim.dt, "--t-final", sim.substeps)


def place_bag(staged: StagedOutput, status: str, verb: str = "simulate") -> None:
    """A finished bag replaces the target unless the run did not succeed and a file was there."""
    import os

    if not os.path.exists(staged.tmp):
        return
    if os.path.getsize(staged.tmp) == 0:  # the run ended before its bag was begun
        staged.discard()
        return
    if status == "ok" or not staged.existed:
        staged.commit()
    else:
        warn(verb, f"the run {status}: {staged.shown} was kept; the bag of this run is "
                   f"{staged.tmp}")


def _run_lockstep(args, scenario, design, progress):
    """The lock-step run; with --out its bag is written under a temporary name and moved into
    place at the end (a run that fails or is interrupted keeps an existing bag)."""
    import numpy as np

    from deltasync_ros.run.lockstep import run_lockstep

    def go(sink):
        # a diverging state is detected and reported by the engine: numpy's warnings would
        # only repeat it, on several lines
        with StopFlag() as stop, np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return run_lockstep(scenario, design, t_final=args.t_final, progress=progress,
                                sink=sink, interrupt=stop, keep_trajectory=bool(args.plot))

    if not args.out:
        return go(None)
    from deltasync_ros.bag import BagWriter

    staged = StagedOutput(args.out)
    result = None
    try:
        sink = BagWriter.for_run(staged.tmp, scenario, design, engine="lockstep",
                                 t_final=args.t_final, handle_signals=True)
        try:
            result = go(sink)
        finally:
            sink.close_with(result)
    except InputError:
        staged.discard()  # bad input found during the run: nothing is left behind
        raise
    except OSError as exc:
        raise staged.write_failed(exc) from None
    except KeyboardInterrupt:
        place_bag(staged, "interrupted")
        raise
    except BaseException:
        place_bag(staged, "failed")
        raise
    if result.failure is None:
        place_bag(staged, "ok")
    else:
        place_bag(staged, "interrupted" if isinstance(result.failure, KeyboardInterrupt)
                  else "failed")
    return result


DT_HINT = ("try simulation.step: adaptive (dt_k follows the gains), or halve simulation.dt "
           "again, or compare with --engine continuous (the continuous-time reference)")
DT_HINT_ADAPTIVE = ("lower simulation.tolerance (and dt_min), or compare with --engine "
                    "continuous (the continuous-time reference)")


def dt_check_line(check: dict) -> str:
    """One line: is the verdict the same at dt/2 (``--check-dt``)?"""
    change = check["max_gain_change"]
    moved = "n/a" if change is None else f"{100 * change:.3g} %"
    at = f"dt/2 = {check['dt']:g} s"
    if check.get("step") == "adaptive":
        at = (f"half the step (dt_max = {check['dt']:g} s, tolerance "
              f"{check['tolerance_half']:g})")
    if check["converged"]:
        return (f"  dt check: dt-converged (at {at} the verdict is unchanged "
                f"and the final gains moved by at most {moved})")
    if check["failure"] is not None:
        why = f"the run at {at} failed: {check['failure']}"
    elif not check["verdict_unchanged"]:
        verdict = "REACHED" if check["coherent"] else "NOT reached"
        why = f"at {at} the verdict is {verdict}, final gains moved {moved}"
    else:
        why = (f"at {at} the final gains moved by up to {moved} "
               f"(tolerance {100 * check['tolerance']:g} %)")
    hint = DT_HINT_ADAPTIVE if check.get("step") == "adaptive" else DT_HINT
    return f"  dt check: not dt-converged: {why}; {hint}"


def check_dt(scenario, design, summary: dict, t_final, failure) -> dict:
    """Rerun at dt/2 in the lock-step engine and compare (the ``dt_check`` summary object).

    With ``step: adaptive`` the rerun halves dt_max, dt_min and the tolerance."""
    import dataclasses

    from deltasync_ros.run.lockstep import run_lockstep
    from deltasync_ros.run.summary import compare_dt

    sim = scenario.simulation
    if sim.step == "adaptive":
        half = dataclasses.replace(sim, dt=sim.dt / 2, dt_min=sim.dt_min / 2,
                                   tolerance=sim.tolerance / 2)
    else:
        half = dataclasses.replace(sim, dt=sim.dt / 2)
    rerun = run_lockstep(dataclasses.replace(scenario, simulation=half), design,
                         t_final=summary["t_final"] if t_final is None else t_final,
                         keep_trajectory=False)
    check = compare_dt(summary, rerun.summary, dt_half=half.dt, failure=failure,
                       half_failure=rerun.failure)
    if sim.step == "adaptive":
        check.update(step="adaptive", tolerance_half=half.tolerance)
    return check


def run(args) -> int:
    import numpy as np

    check_plot_arguments(args)
    check_output_path(args.out, "--out", (".mcap",))
    if args.t_final is not None and not (math.isfinite(args.t_final) and args.t_final > 0):
        raise InputError(f"--t-final: expected a finite number > 0, found {args.t_final}")
    if args.out and args.engine == "continuous":
        raise InputError("--out: bags are written by the lockstep engine only")
    if args.engine == "continuous" and args.check_dt:
        raise InputError("--check-dt: the continuous engine has no communication step to check")
    if args.engine != "continuous" and args.method != "auto":
        raise InputError("--method: only the continuous engine has an integrator to choose")
    if args.engine != "continuous" and args.switching != "auto":
        raise InputError("--switching: only the continuous engine locates switches")
    scenario, design = load_and_design(args.scenario, "simulate")
    check_t_final(args.t_final, scenario)
    if args.engine == "continuous" and scenario.network is not None:
        from deltasync_ros.network import CONTINUOUS_REFUSAL

        raise InputError(CONTINUOUS_REFUSAL)
    if args.switching == "corrected" and design.kind != "noncollaborative":
        raise InputError("--switching corrected: for the noncollaborative protocol only "
                         "(use located or auto)")
    from deltasync_ros.scenario import horizon_steps

    sim = scenario.simulation
    steps = horizon_steps(sim.t_final if args.t_final is None else args.t_final, sim.dt)
    if args.engine == "continuous":
        progress = progress_for("simulate", steps, sim.dt, args.quiet, reached=True)
    else:
        progress = run_progress("simulate", scenario, args.t_final, args.quiet)
    if args.engine == "continuous":
        import dataclasses

        from deltasync_ros.run.continuous import run_continuous

        if sim.step == "adaptive":  # no communication step: sampled on the dt_max grid
            fixed = dataclasses.replace(sim, step="fixed", dt_min=None, tolerance=None)
            scenario = dataclasses.replace(scenario, simulation=fixed)

        with StopFlag() as stop, np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            # Ctrl-C: end after the current solver step, summarize
            result = run_continuous(scenario, design, t_final=args.t_final, progress=progress,
                                    interrupt=stop, method=args.method,
                                    switching=args.switching)
    else:  # Ctrl-C: stop at a step boundary, summarize, exit 130
        result = _run_lockstep(args, scenario, design, progress)
    interrupted = isinstance(result.failure, KeyboardInterrupt)
    progress.close("interrupted" if interrupted else None)
    summary = result.summary
    if args.check_dt and not interrupted:
        summary["dt_check"] = check_dt(scenario, design, summary, args.t_final, result.failure)
    from deltasync_ros.graphs import graph_summary

    graph_info = graph_summary(scenario.build_graph())
    if args.json:
        print(dump_json(dict(summary, engine=args.engine, graph=graph_info)))
    else:
        print(human_summary(summary, scenario.name))
        comps = graph_info["basic_bicomponents"]
        tree = "yes" if graph_info["has_directed_spanning_tree"] else "no"
        print(f"  graph: {graph_info['edges']} edges, directed spanning tree: {tree}, "
              f"basic bi-components: {len(comps)}")
    sys.stdout.flush()
    if args.plot and result.trajectory is not None:  # after the summary: it is never lost
        try:
            write_plot(args, result.trajectory.arrays(), summary, scenario.name,
                       scenario.build_graph())
        except OSError as exc:
            raise RunFailed(f"--plot {args.plot}: cannot write the figure: "
                            f"{exc.strerror or exc}") from None
        except Exception as exc:  # the run's own failure is the line that matters
            if result.failure is None:
                raise
            from deltasync_ros.inputs import one_line

            warn("simulate", f"--plot: no figure of this failed run "
                             f"({type(exc).__name__}: {one_line(exc, 100)})")
    if result.failure is not None:
        raise result.failure
    return 0
