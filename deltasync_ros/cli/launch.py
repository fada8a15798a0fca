"""``deltasync launch SCENARIO``: the distributed ROS 2 run (supervisor + agent processes)."""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile

from deltasync_ros.cli.common import (
    StagedOutput,
    add_plot_arguments,
    check_output_path,
    check_plot_arguments,
    dump_json,
    load_and_design,
    run_progress,
    warn,
    write_plot,
)
from deltasync_ros.cli.simulate import check_dt, check_t_final, human_summary, place_bag
from deltasync_ros.errors import InputError, RunFailed, RunInterrupted


def add_parser(verbs) -> None:
    parser = verbs.add_parser("launch", help="run the distributed ROS 2 runtime")
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("--t-final", type=float, default=None, metavar="T",
                        help="override simulation.t_final (seconds)")
    parser.add_argument("--out", metavar="RUN.mcap", default=None, help="write an MCAP bag")
    add_plot_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the run summary as JSON")
    parser.add_argument("--check-dt", action="store_true",
                        help="afterwards, rerun at dt/2 in the lock-step reference engine and "
                             "report whether the verdict and every final gain (within 1 %%) "
                             "are unchanged")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress on stderr (the run identity, warnings and errors "
                             "still go there)")
    parser.add_argument("--run-id", default=None, metavar="NAME",
                        help="name the run: namespace /deltasync/NAME (refused while a run of "
                             "that name is live); default run_<pid>_<hex>")
    parser.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None,
                        metavar="PORT",
                        help="serve the run live over the Foxglove WebSocket protocol on "
                             "127.0.0.1:PORT (default 8765; 0: any free port)")
    parser.add_argument("--foxglove-rate", type=float, default=20.0, metavar="HZ",
                        help="sample times forwarded to Foxglove per second (default 20)")
    parser.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                        help="agents hosted by one process (default: one process per agent "
                             "up to N = 6, beyond that one agent process per CPU core)")
    parser.add_argument("--domain-id", type=int, default=None, metavar="D",
                        help="ROS domain id (default: a free one in 1..101, locked for the run)")
    parser.add_argument("--discovery", choices=("localhost", "subnet"), default="localhost",
                        help="ROS_AUTOMATIC_DISCOVERY_RANGE of the run (default localhost)")
    parser.add_argument("--transport", choices=("udp", "shm"), default="udp",
                        help="udp: Fast DDS over UDPv4 only, nothing in /dev/shm (default); "
                             "shm: Fast DDS's default, shared memory + UDP")
    parser.add_argument("--window", type=int, default=8, metavar="W",
                        help="flow control: w of step k is sent once every agent has "
                             "reported step k - W (default 8)")
    parser.add_argument("--progress-timeout", type=float, default=10.0, metavar="S",
                        help="fail when no step completes for S seconds (default 10)")
    parser.add_argument("--startup-timeout", type=float, default=None, metavar="S",
                        help="fail when the agents are not all matched after S seconds "
                             "(default 30 + N/4)")
    parser.add_argument("--startup-stall-timeout", type=float, default=100.0, metavar="S",
                        help="fail sooner when the start-up stops moving: no agent became "
                             "ready for S seconds while every missing agent's host is up "
                             "(default 100)")
    parser.add_argument("--hosts", default=None, metavar="HOSTS.yaml",
                        help="run across hosts: the hosts file (each host's name, address, "
                             "agents or share, optional ssh target); the supervisor runs here")
    parser.add_argument("--emulate-hosts", type=int, default=None, metavar="K",
                        help="run across K emulated hosts: network namespaces on a bridge "
                             "(needs root or CAP_NET_ADMIN; with --hosts, its K hosts)")
    parser.add_argument("--realtime", action="store_true",
                        help="free-running against the wall clock: every agent process steps "
                             "on its own timer and uses the newest samples that have arrived "
                             "(no lock-step, no flow control)")
    parser.add_argument("--rtf", type=float, default=None, metavar="R",
                        help="with --realtime: the real-time factor, sim seconds per wall "
                             "second (default 1; 0.5 is half speed)")
    parser.add_argument("--keep-logs", action="store_true",
                        help="keep the processes' logs (their folder is printed on stderr)")
    parser.add_argument("--exec-agents", action="store_true",
                        help="start every agent process as a fresh interpreter (default: "
                             "forked from the launcher once it has imported and designed what "
                             "they share, which saves each ~1.5 s of CPU and ~30 MB)")
    parser.add_argument("--inject-fault", action="append", default=[], metavar="I:KIND@K",
                        help=argparse.SUPPRESS)  # testing: ros/faults.py FAULT_KINDS
    parser.set_defaults(run=run)


def _faults(specs) -> dict:
    faults = {}
    for spec in specs:
        agent, sep, what = spec.partition(":")
        if not sep or not agent.isdigit():
            raise InputError(f"--inject-fault: expected AGENT:KIND@STEP, found {spec!r}")
        from deltasync_ros.ros.faults import parse_fault

        parse_fault(what, "--inject-fault")
        faults[int(agent)] = what
    return faults


def run(args) -> int:
    check_output_path(args.out, "--out", (".mcap",))
    check_plot_arguments(args)
    if args.t_final is not None and not args.t_final > 0:
        raise InputError(f"--t-final: expected a number > 0, found {args.t_final}")
    if args.agents_per_process is not None and args.agents_per_process < 1:
        raise InputError(f"--agents-per-process: expected an integer >= 1, found "
                         f"{args.agents_per_process}")
    if args.realtime and (args.hosts is not None or args.emulate_hosts is not None):
        # the hosts' plan carries no real-time parameters: its agents would run lock-step
        raise InputError("--realtime: not available with --hosts or --emulate-hosts yet "
                         "(one host only)")
    hosts = None
    if args.hosts is not None:
        from deltasync_ros.ros.hosts import load_hosts

        hosts = load_hosts(args.hosts)
    if args.emulate_hosts is not None:
        from deltasync_ros.ros.netns import unavailable

        if args.emulate_hosts < 1:
            raise InputError(f"--emulate-hosts: expected an integer >= 1, found "
                             f"{args.emulate_hosts}")
        why = unavailable()
        if why:
            raise InputError(why)
    if args.rtf is not None and not args.realtime:
        raise InputError("--rtf: only with --realtime")
    if args.rtf is not None and not (math.isfinite(args.rtf) and args.rtf > 0):
        raise InputError(f"--rtf: expected a number > 0, found {args.rtf}")
    scenario, design = load_and_design(args.scenario, "launch")
    if args.realtime and getattr(scenario.simulation, "step", "fixed") != "fixed":
        raise InputError("--realtime: needs simulation.step: fixed (each agent's timer ticks "
                         "at the communication step dt)")
    if args.realtime and scenario.simulation.hold != "zero":
        raise InputError("--realtime: needs simulation.hold: zero (the real-time exchange "
                         "carries no derivatives)")
    check_t_final(args.t_final, scenario)
    from deltasync_ros.ros.launcher import Launch, describe_layout

    scratch = staged = None
    out = args.out
    if args.plot and not out:  # the figure is drawn from the run's bag: a temporary one
        scratch = tempfile.mkdtemp(prefix="deltasync-launch-plot-")
        out = os.path.join(scratch, "run.mcap")
    elif out:  # written as RUN.partial-XXXX.mcap, moved into place when the run ends
        staged = StagedOutput(out)
        out = staged.tmp
    result = None
    try:
        launch = Launch(scenario, t_final=args.t_final, out=out,
                        agents_per_process=args.agents_per_process, domain_id=args.domain_id,
                        discovery=args.discovery, window=args.window,
                        progress_timeout=args.progress_timeout,
                        startup_timeout=args.startup_timeout,
                        startup_stall_timeout=args.startup_stall_timeout,
                        faults=_faults(args.inject_fault), keep_logs=args.keep_logs,
                        transport=args.transport, run_id=args.run_id,
                        foxglove_port=args.foxglove, foxglove_rate=args.foxglove_rate,
                        design=design, hosts=hosts, emulate_hosts=args.emulate_hosts,
                        realtime=args.realtime, rtf=1.0 if args.rtf is None else args.rtf,
                        bag_target=args.out if staged is not None else None,
                        fork=not args.exec_agents)
        bag = "none" if not args.out else os.path.abspath(args.out)
        print(f"deltasync launch: run {launch.run_id}: domain {launch.domain.domain_id}, "
              f"namespace {launch.namespace}, bag {bag}", file=sys.stderr)
        print(f"deltasync launch: layout: {describe_layout(launch.hosts)}; watch it with "
              f"'deltasync watch --run {launch.run_id}'", file=sys.stderr, flush=True)
        if launch.plan is not None:
            _describe_hosts(launch)
        progress = run_progress("launch", scenario, args.t_final, args.quiet)
        launch.progress = progress
        result = launch.run()
        if staged is not None:
            out = _place(staged, "bad input" if result.code == 2 else result.status)
        interrupted = result.status == "interrupted"
        progress.close("interrupted" if interrupted else None)
        for line in result.log_tail:
            print(f"deltasync launch: {line}", file=sys.stderr)
        if result.summary is not None and args.check_dt and not interrupted:
            failure = None if result.status == "ok" else (result.reason or "the run failed")
            result.summary["dt_check"] = check_dt(scenario, design, result.summary,
                                                  args.t_final, failure)
        if result.summary is not None:
            _report(args, scenario, result)
            if args.plot and out is not None:
                _plot(args, out, result.summary, scenario)
        sys.stdout.flush()
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        if staged is not None and result is None:  # refused or crashed before the run
            _place(staged, "failed")
    if interrupted:
        done = (result.summary or {}).get("steps")
        reached = (result.summary or {}).get("t_reached")  # step: adaptive
        raise RunInterrupted("" if done is None else
                             f"at t = {done * scenario.simulation.dt:.6g} s (step {done} of "
                             f"{launch.steps})" if reached is None else
                             f"at t = {reached:.6g} s (step {done})")
    if result.status != "ok":
        if result.code == 2:
            raise InputError(result.reason or "bad input")
        raise RunFailed(result.reason or "the run failed")
    return 0


def _place(staged: StagedOutput, status: str) -> str | None:
    """Place the run's bag (and its real-time log RUN.realtime.csv) like simulate's: a run
    that did not succeed keeps an existing RUN.mcap and leaves its own bag (and log) under the
    partial name. Returns where the bag is now, or None when the run left no bag."""
    log = os.path.splitext(staged.tmp)[0] + ".realtime.csv"
    target_log = os.path.splitext(staged.path)[0] + ".realtime.csv"
    if status == "bad input":  # found during the run (exit 2): nothing is left behind
        staged.discard()
    else:
        place_bag(staged, status, "launch")
    if os.path.exists(staged.tmp):  # kept under the partial name, beside an earlier bag
        if os.path.exists(log):
            warn("launch", f"its real-time log is {log}")
        return staged.tmp
    if not staged.committed:  # bad input, or the run ended before its bag was begun
        if os.path.exists(log):  # the run left no bag: its log goes with it
            os.unlink(log)
        return None
    if os.path.exists(log):
        os.replace(log, target_log)
    elif os.path.exists(target_log):  # the log of the bag this run replaced
        os.unlink(target_log)
    return staged.path


def _describe_hosts(launch) -> None:
    """One line per host: its agents, processes and the ports its firewall must accept."""
    from deltasync_ros.ros.host_runner import _ids
    from deltasync_ros.ros.hosts import describe_ports

    plan = launch.plan
    kind = " (emulated)" if launch.emulation is not None else ""
    print(f"deltasync launch: across {len(plan['hosts'])} hosts{kind}: supervisor on "
          f"{plan['launcher']['address']}, discovery by unicast initial peers, domain "
          f"{plan['domain_id']}", file=sys.stderr)
    ports = describe_ports(plan)
    for host, line in zip(plan["hosts"], ports, strict=False):
        agents = [i for p in host["processes"] for i in p["agents"]]
        print(f"deltasync launch:   {host['name']} ({host['address']}): agents {_ids(agents)} "
              f"in {len(host['processes'])} process{'es' if len(host['processes']) > 1 else ''}"
              f"; {line.split(': ', 1)[1]}", file=sys.stderr)
    for line in ports[len(plan["hosts"]):]:
        print(f"deltasync launch:   {line}", file=sys.stderr)
    sys.stderr.flush()


def _report(args, scenario, result) -> None:
    from deltasync_ros.graphs import graph_summary

    graph_info = graph_summary(scenario.build_graph())
    if args.json:
        print(dump_json({**result.summary, "engine": "ros2", "graph": graph_info,
                         "ros": result.runtime()}))
        return
    print(human_summary(result.summary, scenario.name))
    if result.summary.get("realtime") is not None:
        print(realtime_line(result.summary["realtime"]))
    comps = graph_info["basic_bicomponents"]
    tree = "yes" if graph_info["has_directed_spanning_tree"] else "no"
    print(f"  graph: {graph_info['edges']} edges, directed spanning tree: {tree}, "
          f"basic bi-components: {len(comps)}")
    rt = result.runtime()
    startup = "n/a" if rt["startup_s"] is None else f"{rt['startup_s']:.2f} s"
    per = rt["agents_per_process"]
    print(f"  ros: {rt['processes']} processes ({per} agent{'s' if per != 1 else ''} per "
          f"process), run {rt['run_id']}, domain {rt['domain_id']}, startup {startup}, "
          f"peak RSS {rt['peak_rss_mb']:.0f} MB")


def _plot(args, bag_path: str, summary: dict, scenario) -> None:
    """The figure from the run's bag (what the supervisor recorded), as simulate draws it."""
    from deltasync_ros.bag import read_bag

    bag = read_bag(bag_path)
    if bag.complete_step < 0:
        return
    write_plot(args, bag.arrays(), summary, scenario.name, scenario.build_graph())


def realtime_line(rt: dict) -> str:
    """The real-time figures in one line: R, sample ages and overruns."""
    def ms(value):
        return "n/a" if value is None else f"{1e3 * value:.3g} ms"

    return (f"  real time: R = {rt['rtf']:g}; age of the samples used (sim time) p50 "
            f"{ms(rt['age_p50_s'])}, p99 {ms(rt['age_p99_s'])}, max {ms(rt['age_max_s'])}; "
            f"overruns {rt['overruns']} of {rt['agent_steps']} agent steps; inputs taken late "
            f"by up to {ms(rt['late_max_s'])} (wall)")
