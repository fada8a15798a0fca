"""``deltasync watch [--domain D] [--run NAME]``: a live table of a running launch, from any
terminal: every agent's ||zeta_i||, rho_i (alpha_i) and step, read from the run's topics."""

from __future__ import annotations

import math
import shutil
import sys
import time

from deltasync_ros.errors import InputError, RunFailed

QUIET_END_S = 15.0  # without the registry: no telemetry for this long means the run ended


def add_parser(verbs) -> None:
    parser = verbs.add_parser("watch", help="live table of a running launch (another terminal)")
    parser.add_argument("--domain", type=int, default=None, metavar="D",
                        help="ROS domain of the run (default: from the live runs of this "
                             "machine)")
    parser.add_argument("--run", dest="run_name", default=None, metavar="NAME",
                        help="the run id (namespace /deltasync/NAME; default: the only live "
                             "run)")
    parser.add_argument("--interval", type=float, default=1.0, metavar="S",
                        help="seconds between refreshes (default 1)")
    parser.add_argument("--once", action="store_true",
                        help="print one table once every agent has reported, then exit")
    parser.add_argument("--timeout", type=float, default=30.0, metavar="S",
                        help="with --once, or to find the run: give up after S s (default 30)")
    parser.add_argument("--discovery", choices=("localhost", "subnet"), default=None,
                        help="discovery range (default: the run's, else localhost)")
    parser.set_defaults(run=run)


def _fmt(value, width: int, spec: str = ".4g") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-".rjust(width)
    return format(value, spec).rjust(width)


def _symbols() -> dict:
    encoding = (getattr(sys.stdout, "encoding", None) or "").lower()
    if "utf" in encoding:
        return {"zeta": "‖ζ_i‖", "czeta": "‖Cζ̃_i‖", "rho": "ρ_i", "alpha": "α_i", "delta": "δ",
                "le": "≤ δ"}
    return {"zeta": "||zeta_i||", "czeta": "||Czeta~_i||", "rho": "rho_i", "alpha": "alpha_i",
            "delta": "delta", "le": "<= delta"}


def render(table, identity: dict, *, max_rows: int | None = None) -> str:
    """The live table as text: a heading, then one row per agent (the worst ones when they do
    not all fit in max_rows)."""
    s = _symbols()
    rows = table.rows
    n = identity.get("N") or len(rows)
    delta = identity.get("delta")
    steps = identity.get("steps")
    collaborative = identity.get("protocol") == "collaborative" or any(
        "alpha" in r.values for r in rows.values())
    head = [f"run {identity.get('run_id')} (domain {identity.get('domain_id')}, "
            f"{identity.get('namespace', '/deltasync/' + str(identity.get('run_id')))})"]
    info = [identity.get("protocol"), f"N = {n}" if n else None,
            f"{s['delta']} = {delta:.4g}" if delta is not None else None,
            f"bag {identity['bag']}" if identity.get("bag") else None]
    head.append("  " + ", ".join(str(x) for x in info if x))
    k = table.step()
    if k is None:
        head.append("  waiting for telemetry ...")
        return "\n".join(head)
    newest = max(r.t for r in rows.values())
    worst = max(rows.values(), key=lambda r: r.values.get("zeta_norm", -1.0))
    line = f"  step {k}" + (f"/{steps}" if steps else "") + f", t = {newest:.2f} s, " \
        f"max {s['zeta']} = {worst.values.get('zeta_norm', float('nan')):.4g} " \
        f"(agent {worst.agent})"
    if delta is not None:
        within = sum(1 for r in rows.values() if r.values.get("zeta_norm", math.inf) <= delta
                     and r.values.get("czeta_tilde_norm", 0.0) <= delta)
        line += f", within {s['delta']}: {within}/{len(rows)}"
    if n and len(rows) < n:
        line += f" ({len(rows)} of {n} agents heard)"
    head.append(line)
    columns = [("agent", 5), ("k", 7), ("t [s]", 9), (s["zeta"], 10)]
    if collaborative:
        columns.append((s["czeta"], 10))
    columns.append((s["rho"], 9))
    if collaborative:
        columns.append((s["alpha"], 9))
    if delta is not None:
        columns.append((s["le"], 8))
    header = " ".join(name.rjust(width) for name, width in columns)
    ordered = sorted(rows.values(), key=lambda r: r.agent)
    note = None
    if max_rows is not None and len(ordered) > max_rows:
        keep = sorted(ordered, key=lambda r: -r.values.get("zeta_norm", 0.0))[:max_rows]
        ordered = sorted(keep, key=lambda r: r.agent)
        note = f"  ({max_rows} of {len(rows)} agents shown: the largest {s['zeta']})"
    lines = head + ["", header]
    for r in ordered:
        v = r.values
        cells = [str(r.agent).rjust(5), str(r.k).rjust(7), _fmt(r.t, 9, ".3f"),
                 _fmt(v.get("zeta_norm"), 10)]
        if collaborative:
            cells.append(_fmt(v.get("czeta_tilde_norm"), 10))
        cells.append(_fmt(v.get("rho"), 9))
        if collaborative:
            cells.append(_fmt(v.get("alpha"), 9))
        if delta is not None:
            ok = v.get("zeta_norm", math.inf) <= delta and v.get("czeta_tilde_norm", 0.0) <= delta
            cells.append(("yes" if ok else "NO").rjust(8))
        lines.append(" ".join(cells))
    if note:
        lines.append(note)
    return "\n".join(lines)


def _resolve(args) -> dict:
    from deltasync_ros.ros.registry import find_run

    identity = find_run(args.run_name, args.domain)
    if identity is not None:
        return identity
    if args.domain is None:
        if args.run_name:
            raise InputError(f"--run {args.run_name}: no live run of that name on this machine "
                             f"(for a run started elsewhere, give --domain D)")
        raise InputError("no live deltasync run on this machine (start one with "
                         "deltasync launch, or give --domain D)")
    return {"run_id": args.run_name, "domain_id": args.domain, "registered": False}


def run(args) -> int:
    if not (args.interval > 0 and math.isfinite(args.interval)):
        raise InputError(f"--interval: expected a number > 0, found {args.interval}")
    if not (args.timeout > 0 and math.isfinite(args.timeout)):
        raise InputError(f"--timeout: expected a number > 0, found {args.timeout}")
    if args.domain is not None and not 0 <= args.domain <= 232:
        raise InputError(f"--domain: expected 0..232, found {args.domain}")
    identity = _resolve(args)
    from deltasync_ros.ros.registry import find_run
    from deltasync_ros.ros.watcher import Watcher

    registered = identity.get("registered", True)
    if identity.get("hosts"):  # its participants talk only to the peers of its plan
        raise InputError(f"run {identity.get('run_id')} spans hosts: deltasync watch cannot "
                         f"join it (use --foxglove on its launch)")
    watcher = Watcher(identity["domain_id"],
                      discovery=args.discovery or identity.get("discovery", "localhost"),
                      transport=identity.get("transport", "udp"))
    tty = sys.stdout.isatty()
    start = time.monotonic()
    try:
        if identity.get("run_id") is None:  # a domain only: the run whose topics are there
            while True:
                found = watcher.runs()
                if len(found) > 1:
                    raise InputError(f"domain {args.domain}: {len(found)} runs "
                                     f"({', '.join(sorted(found))}); choose one with --run")
                if found:
                    identity["run_id"] = next(iter(found))
                    break
                if time.monotonic() - start > args.timeout:
                    raise RunFailed(f"domain {args.domain}: no deltasync run's telemetry "
                                    f"appeared within {args.timeout:g} s")
                watcher.poll(0.25)
        identity.setdefault("namespace", f"/deltasync/{identity['run_id']}")
        while True:
            watcher.follow(identity["run_id"])
            deadline = time.monotonic() + args.interval
            while (left := deadline - time.monotonic()) > 0:
                watcher.poll(min(left, 0.25))
            table = watcher.table
            if watcher.design and identity.get("delta") is None:  # a run found by its topics
                identity.setdefault("protocol", watcher.design.get("protocol"))
                identity["delta"] = watcher.design.get("delta")
            if watcher.n_agents and not identity.get("N"):
                identity["N"] = watcher.n_agents
            now = time.monotonic()
            ended = None
            if registered and find_run(identity["run_id"], identity["domain_id"]) is None:
                ended = "the run has ended"
            elif (not registered and table.last_sample is not None
                  and now - table.last_sample > QUIET_END_S):
                ended = f"no telemetry for {QUIET_END_S:g} s: the run has ended"
            followed = watcher.telemetry_topics
            complete = (bool(followed) and followed <= table.topics_heard
                        and len(table.rows) >= (identity.get("N") or 1))
            if args.once:
                if complete or (ended and table.rows):
                    print(render(table, identity))
                    return 0
                if ended or now - start > args.timeout:
                    raise RunFailed(ended or f"run {identity['run_id']}: no complete table "
                                    f"within {args.timeout:g} s")
                continue
            height = shutil.get_terminal_size((100, 40)).lines if tty else None
            text = render(table, identity, max_rows=None if height is None else
                          max(height - 8, 5))
            if tty:
                sys.stdout.write("\x1b[H\x1b[J" + text + "\n")
            else:
                sys.stdout.write(text + "\n\n")
            sys.stdout.flush()
            if ended:
                print(f"deltasync watch: {ended}", file=sys.stderr)
                return 0
    except KeyboardInterrupt:
        return 0  # Ctrl-C is how a watch ends
    finally:
        watcher.close()
