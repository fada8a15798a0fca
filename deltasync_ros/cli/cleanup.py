"""``deltasync cleanup``: remove what emulated runs that are no longer live left behind."""

from __future__ import annotations


def add_parser(verbs) -> None:
    parser = verbs.add_parser("cleanup", help="remove the network namespaces and links that "
                                              "dead emulated runs (--emulate-hosts) left")
    parser.add_argument("--dry-run", action="store_true",
                        help="only list what would be removed")
    parser.set_defaults(run=run)


def run(args) -> int:
    from deltasync_ros.ros import netns
    from deltasync_ros.ros.registry import is_live

    if args.dry_run:
        found = netns.leftovers(is_live)
        lines = [f"{kind} {name} (run {run_id})" for run_id, items in sorted(found.items())
                 for kind, names in (("network namespace", items["netns"]),
                                     ("link", items["links"])) for name in names]
        for line in lines:
            print(f"deltasync cleanup: would remove {line}")
        if not lines:
            print("deltasync cleanup: nothing to remove")
        return 0
    why = netns.unavailable()
    found = netns.leftovers(is_live) if why is None else {}
    if why is not None:
        print(f"deltasync cleanup: nothing removed: {why}")
        return 0
    removed = netns.cleanup(is_live)
    for line in removed:
        print(f"deltasync cleanup: removed {line}")
    if not removed:
        print("deltasync cleanup: nothing to remove" + (f" ({len(found)} run(s) seen)"
                                                        if found else ""))
    return 0
