"""``deltasync inspect RUN.mcap``: the run summary, topics, CSV and figures, from the bag alone.

A cut bag is salvaged up to its last complete step, with a warning. Exit codes: 0 consistent
data, 1 an inconsistency or a recorded run that failed, 2 bad input (not MCAP, not ours, a bad
output path).
"""

from __future__ import annotations

import os
import sys

import numpy as np

from deltasync_ros.cli.common import (
    add_plot_arguments,
    check_plot_arguments,
    dump_json,
    verdict_lines,
    warn,
    write_plot,
)
from deltasync_ros.errors import InputError, RunFailed
from deltasync_ros.files import atomic_path
from deltasync_ros.wire import topics as T

COMPACT_N = 8  # list every agent's final gains up to this N


def add_parser(verbs) -> None:
    parser = verbs.add_parser("inspect", help="summarize a run bag (MCAP), export CSV or a figure")
    parser.add_argument("bag", metavar="RUN.mcap", help="a bag written by simulate/launch --out")
    parser.add_argument("--json", action="store_true",
                        help="print the run summary (and topic counts) as JSON")
    add_plot_arguments(parser)
    parser.add_argument("--csv", metavar="DIR", default=None,
                        help="write one CSV per signal (t, agent, components) into DIR")
    parser.set_defaults(run=run)


def check_csv_dir(path: str | None) -> None:
    """DIR may not exist yet, but its parent must; an existing non-folder is refused."""
    if path is None:
        return
    if os.path.exists(path) and not os.path.isdir(path):
        raise InputError(f"--csv {path}: exists and is not a folder")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise InputError(f"--csv {path}: folder {parent} does not exist")
    if os.path.isdir(path) and not os.access(path, os.W_OK):
        raise InputError(f"--csv {path}: folder is not writable")
    from deltasync_ros.cli.common import probe_folder

    probe_folder(path if os.path.isdir(path) else parent, f"--csv {path}")


def _fmt(value) -> str:
    return "null" if value is None else f"{value:.6g}"


def _gains_line(label: str, values) -> str:
    values = [float(v) for v in values]
    if len(values) <= COMPACT_N:
        return f"  {label}_final: " + ", ".join(
            f"{label}_{i} = {v:.6g}" for i, v in enumerate(values, start=1))
    arr = np.asarray(values)
    first = ", ".join(f"{label}_{i} = {v:.6g}" for i, v in enumerate(values[:4], start=1))
    return (f"  {label}_final: min {arr.min():.6g} (agent {int(arr.argmin()) + 1}), median "
            f"{np.median(arr):.6g}, max {arr.max():.6g} (agent {int(arr.argmax()) + 1}); "
            f"{first}, ...")


def _topic_lines(bag) -> list:
    """Topics grouped by signal: /agent_<i>/<signal> for i = 1..N, with their counts."""
    from deltasync_ros.wire import topics as T

    lines = []
    n_agents = bag.n_agents
    seen = set()
    for name in bag.signals:
        names = [T.recorded_topic(i, name) for i in range(1, n_agents + 1)]
        seen.update(names)
        counts = [bag.topics.get(t, 0) for t in names]
        kind = bag.topic_types.get(names[0], "")
        what = (f"{counts[0]} messages each" if min(counts) == max(counts)
                else f"{min(counts)}..{max(counts)} messages")
        lines.append(f"  /agent_<i>/{name:<17} {kind:<27} i = 1..{n_agents}: {what}")
    for topic, count in bag.topics.items():
        if topic not in seen:
            noun = "message" if count == 1 else "messages"
            lines.append(f"  {topic:<28} {bag.topic_types.get(topic, ''):<27} {count} {noun}")
    return lines


def human(bag, summary: dict) -> str:
    meta = bag.metadata
    info = summary["bag"]
    lines = [
        f"bag {bag.path}: scenario {meta.get('scenario')}, engine {meta.get('engine')}, "
        f"deltasync {meta.get('version')} (git {meta.get('git_revision', 'unknown')[:12]})",
        f"  status: {info['status']}" + (f" ({info['reason']})" if info["reason"] else "")
        + ("; the file was cut (no MCAP footer)" if info["cut"] else ""),
        (f"  duration: {summary['t_final']:g} s of sim time, dt = {summary['dt']:g} s; data "
         f"complete up to step {info['complete_step']} (t = {info['complete_t']:g} s) of "
         f"{info['planned_steps']} planned" if summary.get("step") != "adaptive" else
         f"  duration: {summary['t_final']:g} s of sim time, adaptive step dt_k in "
         f"[{_fmt(summary.get('dt_min_used'))}, {_fmt(summary.get('dt_max_used'))}] s (grid "
         f"{summary['dt']:g} s, dt_max {meta.get('dt_max')} s); data complete up to step "
         f"{info['complete_step']} (t = {info['complete_t']:g} s)"),
        f"  {summary['protocol']}, N = {summary['N']}, d = {summary['d']:.6g}, "
        f"delta = {summary['delta']:.6g}",
        *verdict_lines(summary),
        f"  max ||zeta_i|| over the last 20 %: {_fmt(summary['max_zeta_tail'])}"
        + (f"; max ||C zeta~_i||: {_fmt(summary['max_czeta_tilde_tail'])}"
           if summary.get("max_czeta_tilde_tail") is not None else ""),
        _gains_line("rho", summary["rho_final"]),
    ]
    if summary.get("gains_settled") is False:
        lines.append(f"  gains still adapting at the end (a gain moved "
                     f"{100 * summary['gains_tail_change']:.3g} % over the last 20 %)")
    if summary.get("alpha_final") is not None:
        lines.append(_gains_line("alpha", summary["alpha_final"]))
    if summary.get("wall_s") is not None:
        rate = summary.get("steps_per_s")
        lines.append(f"  wall {summary['wall_s']:.3f} s"
                     + (f" ({rate:.0f} steps/s)" if rate else ""))
    net = summary.get("network")
    if net is not None:
        from deltasync_ros.cli.simulate import network_line

        lines.append(network_line(net))
        if "pattern_matches_seed" in net:
            check = ("the pattern the scenario's seed gives" if net["pattern_matches_seed"] else
                     "NOT the pattern the scenario's seed gives")
            lines.append(f"    delay {net['delay']:g} s, loss {net['loss']:g}, period "
                         f"{'dt' if net['period'] is None else format(net['period'], 'g')}, "
                         f"seed {net['seed']}, {net['edges']} edges; recorded loss pattern: "
                         f"{check}")
    lines.append(f"topics ({sum(bag.topics.values())} messages):")
    lines.extend(_topic_lines(bag))
    faults = [e for e in bag.events if e.get("kind") not in ("start", "stop")]
    if faults:
        lines.append(f"events: {len(faults)} besides start/stop, first: {faults[0]}")
    return "\n".join(lines)


def write_csv(folder: str, bag) -> list:
    """One tidy CSV per signal over the complete prefix: t, agent, then the components."""
    os.makedirs(folder, exist_ok=True)
    K = bag.complete_step
    written = []
    for name, data in bag.signals.items():
        last = K if name == "w" else K + 1  # w of step k < K: the steps that were taken
        values = data.values[:last]
        steps, n_agents = values.shape[:2]
        if values.ndim == 2:
            columns = [name]
            values = values.reshape(steps, n_agents, 1)
        else:
            columns = list(data.labels or [f"{name}{c}" for c in range(1, values.shape[2] + 1)])
        t = np.repeat(bag.times(steps), n_agents)
        agent = np.tile(np.arange(1, n_agents + 1), steps)
        flat = values.reshape(steps * n_agents, -1)
        table = np.column_stack([t, agent, flat])
        path = os.path.join(folder, f"{name}.csv")
        with atomic_path(path, ".csv") as tmp, open(tmp, "w", encoding="utf-8") as out:
            out.write(",".join(["t", "agent", *columns]) + "\n")
            # t = k dt to 12 digits (0.07, not 0.070000000000000007); values exact
            fmt = ["%.12g", "%d"] + ["%.17g"] * flat.shape[1]
            np.savetxt(out, table, fmt=fmt, delimiter=",")
        written.append(path)
    if bag.step_sizes is not None:  # adaptive: the step times and dt_k
        path = os.path.join(folder, "step.csv")
        sizes = bag.step_sizes[:K]
        table = np.column_stack([np.arange(len(sizes)), bag.times(len(sizes)), sizes])
        with atomic_path(path, ".csv") as tmp, open(tmp, "w", encoding="utf-8") as out:
            out.write("k,t,dt\n")
            np.savetxt(out, table, fmt=["%d", "%.12g", "%.17g"], delimiter=",")
        written.append(path)
    return written


def run(args) -> int:
    from deltasync_ros.bag import read_bag, rebuild_summary

    check_plot_arguments(args)
    check_csv_dir(args.csv)
    bag = read_bag(args.bag)
    if bag.identity_source == "topics":
        warn("inspect", f"{args.bag}: the 'deltasync' metadata record and attachments are "
                        f"missing (a conversion tool drops them); the run was read from the "
                        f"latched {T.RECORDED_SCENARIO_TOPIC} and {T.RECORDED_DESIGN_TOPIC} "
                        f"topics and the start/stop events")
    if bag.cut_reason is not None:
        warn("inspect", f"{args.bag}: {bag.cut_reason}; salvaged: data complete up to step "
                        f"{bag.complete_step} (t = {bag.complete_t:g} s of "
                        f"{bag.planned_steps * bag.dt:g} s)")
    if bag.complete_step < 0:
        why = f" ({bag.problems[0]})" if bag.problems else ""
        raise RunFailed(f"{args.bag}: no step with every agent's signals was recovered{why}")
    summary = rebuild_summary(bag)
    print(dump_json(summary) if args.json else human(bag, summary))
    sys.stdout.flush()
    if args.csv:
        write_csv(args.csv, bag)
    if args.plot:
        from deltasync_ros.bag import stored_graph

        try:
            write_plot(args, bag.arrays(), summary, bag.metadata.get("scenario", "run"),
                       stored_graph(bag))
        except OSError:
            raise
        except Exception as exc:  # a recording that failed: its own line is what matters
            if not (bag.problems or bag.status == "failed"):
                raise
            from deltasync_ros.inputs import one_line

            warn("inspect", f"--plot: no figure of this recording "
                            f"({type(exc).__name__}: {one_line(exc, 100)})")
    net = summary.get("network")
    if net is not None and net.get("pattern_matches_seed") is False:
        bag.problems.append("the recorded loss pattern (/agent_<i>/lost) is not the one the "
                            "stored scenario's network seed gives")
    if bag.problems:
        more = f" (and {len(bag.problems) - 1} more)" if len(bag.problems) > 1 else ""
        raise RunFailed(f"{args.bag}: inconsistent recording: {bag.problems[0]}{more}")
    if bag.status == "failed":
        raise RunFailed(f"{args.bag}: the recorded run failed: {bag.reason}")
    if bag.status == "interrupted":
        warn("inspect", f"{args.bag}: the recorded run was interrupted at step "
                        f"{bag.complete_step}")
    return 0
