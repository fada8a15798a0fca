"""``deltasync launch SCENARIO``: the distributed ROS 2 run (supervisor + agent processes)."""

from __future__ import annotations

import argparse
import sys

from deltasync_ros.cli.common import (
    TerminalProgress,
    check_output_path,
    dump_json,
    load_and_design,
)
from deltasync_ros.cli.simulate import human_summary
from deltasync_ros.errors import InputError, RunFailed


def add_parser(verbs) -> None:
    parser = verbs.add_parser("launch", help="run the distributed ROS 2 runtime")
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("--t-final", type=float, default=None, metavar="T",
                        help="override simulation.t_final (seconds)")
    parser.add_argument("--out", metavar="RUN.mcap", default=None, help="write an MCAP bag")
    parser.add_argument("--json", action="store_true", help="print the run summary as JSON")
    parser.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                        help="agents hosted by one process (default: one agent process per "
                             "CPU core, at least 2 and at most 32: ceil(N / cores))")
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
    parser.add_argument("--keep-logs", action="store_true",
                        help="keep the processes' logs (their folder is printed on stderr)")
    parser.add_argument("--inject-fault", action="append", default=[], metavar="I:KIND@K",
                        help=argparse.SUPPRESS)  # testing: crash|hang|drop|duplicate|nostart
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
    if args.t_final is not None and not args.t_final > 0:
        raise InputError(f"--t-final: expected a number > 0, found {args.t_final}")
    if args.agents_per_process is not None and args.agents_per_process < 1:
        raise InputError(f"--agents-per-process: expected an integer >= 1, found "
                         f"{args.agents_per_process}")
    scenario, _design = load_and_design(args.scenario, "launch")
    from deltasync_ros.ros.launcher import Launch

    launch = Launch(scenario, t_final=args.t_final, out=args.out,
                    agents_per_process=args.agents_per_process, domain_id=args.domain_id,
                    discovery=args.discovery, window=args.window,
                    progress_timeout=args.progress_timeout,
                    startup_timeout=args.startup_timeout,
                    progress=TerminalProgress(scenario.simulation.dt),
                    faults=_faults(args.inject_fault), keep_logs=args.keep_logs,
                    transport=args.transport)
    result = launch.run()
    for line in result.log_tail:
        print(f"deltasync launch: {line}", file=sys.stderr)
    if result.status == "interrupted":
        raise KeyboardInterrupt
    if result.summary is not None:
        from deltasync_ros.graphs import graph_summary

        graph_info = graph_summary(scenario.build_graph())
        if args.json:
            print(dump_json({**result.summary, "engine": "ros2", "graph": graph_info,
                             "ros": result.runtime()}))
        else:
            print(human_summary(result.summary, scenario.name))
            comps = graph_info["basic_bicomponents"]
            tree = "yes" if graph_info["has_directed_spanning_tree"] else "no"
            print(f"  graph: {graph_info['edges']} edges, directed spanning tree: {tree}, "
                  f"basic bi-components: {len(comps)}")
            rt = result.runtime()
            startup = "n/a" if rt["startup_s"] is None else f"{rt['startup_s']:.2f} s"
            print(f"  ros: {rt['processes']} processes ({rt['agents_per_process']} agents per "
                  f"process), domain {rt['domain_id']}, startup {startup}, "
                  f"peak RSS {rt['peak_rss_mb']:.0f} MB")
    sys.stdout.flush()
    if result.status != "ok":
        if result.code == 2:
            raise InputError(result.reason or "bad input")
        raise RunFailed(result.reason or "the run failed")
    return 0
