"""``deltasync host PLAN --host NAME``: run one host's agent processes of a run across hosts."""

from __future__ import annotations

import sys

from deltasync_ros.errors import InputError


def add_parser(verbs) -> None:
    parser = verbs.add_parser("host", help="run one host's agents of a run across hosts "
                                           "(deltasync launch --hosts prints this command)")
    parser.add_argument("plan", help="the run's plan (JSON, written by deltasync launch "
                                     "--hosts), or '-' for the plan on the first line of stdin "
                                     "(EOF of stdin then stops the agents)")
    parser.add_argument("--host", required=True, metavar="NAME",
                        help="this host's name in the plan")
    parser.add_argument("--keep-logs", action="store_true",
                        help="keep the agent processes' logs (their folder is printed)")
    parser.add_argument("--exec-agents", action="store_true",
                        help="start every agent process as a fresh interpreter (default: "
                             "forked from this process once it has imported and designed "
                             "what they share, which saves each ~2 s of CPU and ~30 MB)")
    parser.set_defaults(run=run)


def run(args) -> int:
    from deltasync_ros.ros.host_runner import HostRun
    from deltasync_ros.ros.hosts import read_plan

    plan, entry = read_plan(args.plan, args.host, sys.stdin if args.plan == "-" else None)
    if not entry["processes"]:
        raise InputError(f"--host {args.host}: no agents on this host in the plan")
    runner = HostRun(plan, entry, watch_stdin=args.plan == "-", keep_logs=args.keep_logs,
                     fork=not args.exec_agents)
    return runner.run()
