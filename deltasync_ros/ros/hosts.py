"""A run across hosts: the hosts file, the placement of agents on hosts, the plan that every
host's ``deltasync host`` runs from, and the Fast DDS profile of each participant.

Discovery is unicast to initial peers (no multicast): every participant listens on the
well-known RTPS ports of its own participant id, bound to its host's address, and sends its
announcements to the ports of the participants it must reach (the supervisor: all of them; an
agent process: the supervisor and the processes of its agents' in-neighbours). The plan fixes
every participant id, so every port of a run is known before it starts (README, "Running across
machines"). Pure Python (no rclpy).
"""

from __future__ import annotations

import ipaddress
import json
import math
import os
import re
import shlex
import socket
from dataclasses import dataclass

from deltasync_ros import inputs
from deltasync_ros.errors import InputError

PLAN_VERSION = 1
HOST_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
HOST_KEYS = ("name", "address", "agents", "share", "ssh", "command", "agents_per_process")
MAX_HOSTS = 64
MAX_HOSTS_BYTES = 1 << 20
# participants announce themselves every LEASE_ANNOUNCEMENT_S and are dropped by their peers
# LEASE_S after the last announcement. Long (Fast DDS's default): a participant starved of the
# CPU for longer than its peers' lease drops them and rediscovers them, and Fast DDS does not
# always resend a peer's endpoints then, which leaves the pair half matched for good (README,
# "Running across machines"); with 4 s, 150 agent processes on 2 cores hit that in every
# start-up. A lost host or link is noticed by the supervisor instead: while the run is
# stalled, every live agent process says "waiting" each second, and a host's processes not
# heard for HOST_SILENT_S are lost.
LEASE_S = 20
LEASE_ANNOUNCEMENT_S = 1
HOST_SILENT_S = 4.0
MAX_PARTICIPANTS_PER_HOST = 64  # as on one host (Fast DDS fails near 100)


def rtps_ports(domain: int, participant: int) -> tuple:
    """(discovery unicast, user unicast) UDP ports of a participant (RTPS 2.2, 9.6.1.1:
    PB = 7400, DG = 250, PG = 2, d1 = 10, d3 = 11)."""
    base = 7400 + 250 * domain
    return base + 10 + 2 * participant, base + 11 + 2 * participant


def port_range(domain: int, participants: int) -> tuple:
    """The UDP ports a host with ``participants`` participants of a run must accept."""
    return rtps_ports(domain, 0)[0], rtps_ports(domain, participants - 1)[1]


@dataclass
class HostSpec:
    """One entry of a hosts file."""

    name: str
    address: str
    agents: int | None = None
    share: float | None = None
    ssh: str | None = None
    command: str = "deltasync"
    agents_per_process: int | None = None


@dataclass
class HostsFile:
    hosts: list
    launcher: str | None = None
    source: str | None = None


def _address(value, where: str) -> str:
    if not isinstance(value, str):
        raise InputError(f"{where}: expected an IPv4 address, found {inputs.shown(value)}")
    try:
        address = ipaddress.IPv4Address(value)
    except ValueError:
        raise InputError(f"{where}: expected an IPv4 address, found {inputs.shown(value)}") \
            from None
    if address.is_multicast or address.is_unspecified:
        raise InputError(f"{where}: expected a unicast IPv4 address, found {value}")
    return str(address)


def _positive_int(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InputError(f"{where}: expected an integer >= 1, found {inputs.shown(value)}")
    return value


def parse_hosts(data, where: str = "hosts file") -> HostsFile:
    """Validate a hosts file's document (one line per error, naming the key path)."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected a mapping with 'hosts', found "
                         f"{type(data).__name__}")
    unknown = sorted(set(data) - {"hosts", "launcher"})
    if unknown:
        raise InputError(f"{where}: unknown key {inputs.shown(unknown[0])} (expected hosts, "
                         f"launcher)")
    entries = data.get("hosts")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{where}: hosts: expected a non-empty list of hosts")
    if len(entries) > MAX_HOSTS:
        raise InputError(f"{where}: hosts: at most {MAX_HOSTS} hosts, found {len(entries)}")
    launcher = data.get("launcher")
    if launcher is not None:
        launcher = _address(launcher, f"{where}: launcher")
    hosts, names, addresses = [], set(), set()
    for index, entry in enumerate(entries):
        at = f"{where}: hosts[{index}]"
        if not isinstance(entry, dict):
            raise InputError(f"{at}: expected a mapping, found {type(entry).__name__}")
        unknown = sorted(set(entry) - set(HOST_KEYS))
        if unknown:
            raise InputError(f"{at}: unknown key {inputs.shown(unknown[0])} (expected "
                             f"{', '.join(HOST_KEYS)})")
        name = entry.get("name")
        if not isinstance(name, str) or not HOST_NAME.match(name):
            raise InputError(f"{at}.name: expected a name of letters, digits, '_' and '-' "
                             f"(at most 32, starting with a letter), found {inputs.shown(name)}")
        if name in names:
            raise InputError(f"{at}.name: host {name} is listed twice")
        names.add(name)
        address = _address(entry.get("address"), f"{at}.address")
        if address in addresses:
            raise InputError(f"{at}.address: {address} is the address of another host (list "
                             f"a host once, with all its agents)")
        addresses.add(address)
        if ("agents" in entry) == ("share" in entry):
            raise InputError(f"{at}: expected exactly one of agents and share, found "
                             f"{'both' if 'agents' in entry else 'neither'}")
        spec = HostSpec(name, address)
        if "agents" in entry:
            spec.agents = _positive_int(entry["agents"], f"{at}.agents")
        else:
            share = entry["share"]
            spec.share = inputs.finite_number(share, f"{at}.share", low=0.0)
            if not spec.share > 0:
                raise InputError(f"{at}.share: expected a number > 0, found {share}")
        for key in ("ssh", "command"):
            if key in entry:
                value = entry[key]
                if not isinstance(value, str) or not value.strip() or not value.isprintable():
                    raise InputError(f"{at}.{key}: expected a non-empty string, found "
                                     f"{inputs.shown(value)}")
                setattr(spec, key, value.strip())
        if "agents_per_process" in entry:
            spec.agents_per_process = _positive_int(entry["agents_per_process"],
                                                    f"{at}.agents_per_process")
        hosts.append(spec)
    return HostsFile(hosts, launcher)


def load_hosts(path: str) -> HostsFile:
    """Read and validate a hosts file (YAML)."""
    text = inputs.read_text_file(path, "--hosts", MAX_HOSTS_BYTES)
    where = inputs.shown_path(path)
    hosts = parse_hosts(inputs.load_yaml(text, where), where)
    hosts.source = os.path.abspath(path)
    return hosts


def agent_counts(hosts: list, n_agents: int) -> list:
    """Agents per host: the fixed counts, then the rest split by share (largest remainder)."""
    fixed = sum(h.agents for h in hosts if h.agents is not None)
    shared = [h for h in hosts if h.share is not None]
    rest = n_agents - fixed
    if rest < 0 or (not shared and rest != 0):
        raise InputError(f"--hosts: the hosts' agents add up to {fixed}, the scenario has "
                         f"N = {n_agents}" + (" (give one host a share for the rest)"
                                              if rest > 0 else ""))
    if shared and rest < len(shared):
        raise InputError(f"--hosts: {rest} agents left for {len(shared)} hosts with a share "
                         f"(every host needs at least one)")
    total = sum(h.share for h in shared)
    quotas = {h.name: rest * h.share / total for h in shared}
    counts = {h.name: max(1, math.floor(quotas[h.name])) for h in shared}
    left = rest - sum(counts.values())
    order = sorted(shared, key=lambda h: (-(quotas[h.name] - math.floor(quotas[h.name])),
                                          hosts.index(h)))
    while left != 0:
        for h in order if left > 0 else reversed(order):
            if left > 0:
                counts[h.name] += 1
                left -= 1
            elif counts[h.name] > 1:
                counts[h.name] -= 1
                left += 1
            if left == 0:
                break
    return [h.agents if h.agents is not None else counts[h.name] for h in hosts]


def local_addresses() -> set:
    """The IPv4 addresses of this machine's interfaces (in this network namespace)."""
    found = set()
    try:
        import subprocess

        out = subprocess.run(["ip", "-o", "-4", "addr", "show"], capture_output=True,
                             text=True, timeout=10).stdout
        for line in out.splitlines():
            parts = line.split()
            if "inet" in parts:
                found.add(parts[parts.index("inet") + 1].split("/")[0])
    except (OSError, ValueError):
        pass
    return found


def is_local(address: str) -> bool:
    """Whether ``address`` belongs to this machine (a socket can be bound to it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind((address, 0))
        except OSError:
            return False
    return True


def route_source(address: str) -> str:
    """The address this machine sends from towards ``address`` (no packet is sent)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect((address, 9))
            return probe.getsockname()[0]
        except OSError as exc:
            raise InputError(f"--hosts: no route to {address} from this machine "
                             f"({exc.strerror}); give the launcher's own address as "
                             f"'launcher:'") from None


def groups_of(agents: list, per_process: int) -> list:
    return [agents[s:s + per_process] for s in range(0, len(agents), per_process)]


def build_plan(*, hosts: HostsFile, scenario, run_id: str, namespace: str, domain_id: int,
               steps: int, agents_per_process: int | None, faults: dict, emulated: bool,
               default_per_process) -> dict:
    """The plan of a run across hosts: who runs which agents in which process, with which
    participant id and peers. It travels to every host (``deltasync host PLAN --host NAME``)."""
    from deltasync_ros.graphs import in_neighbours

    counts = agent_counts(hosts.hosts, scenario.n_agents)
    launcher = hosts.launcher or route_source(hosts.hosts[0].address)
    entries, start = [], 1
    # participant ids are per machine (they fix the ports): the hosts on the launching machine
    # (any of its addresses) share one id space after the supervisor's 0
    here = 1
    for spec, count in zip(hosts.hosts, counts, strict=True):
        agents = list(range(start, start + count))
        start += count
        per = spec.agents_per_process or agents_per_process or default_per_process(count)
        groups = groups_of(agents, min(per, count))
        local = spec.address == launcher or (not emulated and is_local(spec.address))
        first = here if local else 0
        if local:
            here += len(groups)
        if first + len(groups) > MAX_PARTICIPANTS_PER_HOST:
            raise InputError(f"--hosts: host {spec.name}: {first + len(groups)} DDS "
                             f"participants, at most {MAX_PARTICIPANTS_PER_HOST} per host are "
                             f"allowed (Fast DDS fails near 100); give it agents_per_process "
                             f">= {math.ceil(count / max(1, MAX_PARTICIPANTS_PER_HOST - first))}")
        entries.append({"name": spec.name, "address": spec.address, "ssh": spec.ssh,
                        "command": spec.command,
                        "processes": [{"agents": g, "participant": first + p}
                                      for p, g in enumerate(groups)]})
    graph = scenario.build_graph()
    where = {}  # agent -> (address, participant)
    for entry in entries:
        for proc in entry["processes"]:
            for i in proc["agents"]:
                where[i] = (entry["address"], proc["participant"])
    for entry in entries:
        for proc in entry["processes"]:
            peers = {(launcher, 0)}
            params = {}
            for i in proc["agents"]:
                row = in_neighbours(graph, i)
                peers |= {where[j] for j, _ in row}
                params[str(i)] = {"neighbours": [j for j, _ in row],
                                  "weights": [float(a) for _, a in row]}
                if i in faults:
                    params[str(i)]["fault"] = faults[i]
            peers.discard((entry["address"], proc["participant"]))
            proc["peers"] = sorted([a, p] for a, p in peers)
            proc["params"] = params
    supervisor_peers = sorted({(e["address"], p["participant"]) for e in entries
                               for p in e["processes"]})
    return {"version": PLAN_VERSION, "run_id": run_id, "namespace": namespace,
            "domain_id": domain_id, "steps": steps, "emulated": emulated,
            "scenario": {"name": scenario.name, "text": scenario.text,
                         "source": os.path.abspath(scenario.source)},
            "launcher": {"address": launcher, "participant": 0,
                         "peers": [list(p) for p in supervisor_peers]},
            "hosts": entries}


def plan_groups(plan: dict) -> list:
    """Every agent process's agents, in host order (the supervisor's groups)."""
    return [proc["agents"] for host in plan["hosts"] for proc in host["processes"]]


def host_of_agents(plan: dict) -> dict:
    return {i: host["name"] for host in plan["hosts"] for proc in host["processes"]
            for i in proc["agents"]}


def check_plan(plan, host: str | None = None) -> dict:
    """The plan's host entry named ``host`` (or the plan), after checking its structure."""
    try:
        if not isinstance(plan, dict) or plan.get("version") != PLAN_VERSION:
            raise InputError(f"plan: expected a deltasync plan of version {PLAN_VERSION}")
        for key in ("run_id", "namespace", "domain_id", "steps", "scenario", "launcher",
                    "hosts"):
            if key not in plan:
                raise InputError(f"plan: missing key {key!r}")
        if host is None:
            return plan
        for entry in plan["hosts"]:
            if entry["name"] == host:
                for proc in entry["processes"]:
                    if not proc["agents"]:
                        raise InputError(f"plan: host {host}: a process without agents")
                return entry
    except (TypeError, KeyError, AttributeError):
        raise InputError("plan: not a valid deltasync plan") from None
    names = ", ".join(e.get("name", "?") for e in plan["hosts"])
    raise InputError(f"--host {host}: not in the plan (its hosts: {names})")


def read_plan(path: str, host: str | None = None, stream=None) -> tuple:
    """(plan, host entry): from a file, or from the first line of ``stream`` for '-'."""
    if path == "-":
        line = stream.readline() if stream is not None else ""
        where = "plan on stdin"
        text = line
    else:
        text = inputs.read_text_file(path, "plan", 64 << 20)
        where = inputs.shown_path(path)
    try:
        plan = json.loads(text)
    except ValueError:
        raise InputError(f"{where}: not a deltasync plan (not JSON)") from None
    return plan, check_plan(plan, host)


def fastdds_profile(address: str, participant: int, domain: int, peers) -> str:
    """A Fast DDS XML profile (the default participant profile): UDPv4 only, no multicast, the
    participant's fixed id and both unicast locators on ``address``, announcements to
    ``peers`` ((address, participant id) pairs), and the run's lease."""
    meta, user = rtps_ports(domain, participant)

    def locator(addr, port):
        return (f"<locator><udpv4><address>{addr}</address><port>{port}</port></udpv4>"
                f"</locator>")

    initial = "".join(locator(a, rtps_ports(domain, p)[0]) for a, p in peers)
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- deltasync: a participant of a run across hosts (generated; README "Running across
     machines") -->
<dds xmlns="http://www.eprosima.com">
 <profiles>
  <transport_descriptors>
   <transport_descriptor>
    <transport_id>deltasync_udp</transport_id>
    <type>UDPv4</type>
   </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="deltasync" is_default_profile="true">
   <rtps>
    <participantID>{participant}</participantID>
    <userTransports><transport_id>deltasync_udp</transport_id></userTransports>
    <useBuiltinTransports>false</useBuiltinTransports>
    <builtin>
     <discovery_config>
      <leaseDuration><sec>{LEASE_S}</sec></leaseDuration>
      <leaseAnnouncement><sec>{LEASE_ANNOUNCEMENT_S}</sec></leaseAnnouncement>
     </discovery_config>
     <initialPeersList>{initial}</initialPeersList>
     <metatrafficUnicastLocatorList>{locator(address, meta)}</metatrafficUnicastLocatorList>
    </builtin>
    <defaultUnicastLocatorList>{locator(address, user)}</defaultUnicastLocatorList>
   </rtps>
  </participant>
 </profiles>
</dds>
"""


def participant_env(env: dict, domain: int, profile_path: str) -> dict:
    """The environment of a participant of a run across hosts."""
    env = dict(env)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # the profile decides: unicast peers only
    for key in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "FASTDDS_BUILTIN_TRANSPORTS",
                "ROS_DISCOVERY_SERVER", "FASTRTPS_DEFAULT_PROFILES_FILE"):
        env.pop(key, None)
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = profile_path
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["PYTHONUNBUFFERED"] = "1"
    return env


def host_command(entry: dict, plan_path: str) -> str:
    """The command to run on a host without ``ssh:`` (printed by the launcher)."""
    return (f"{entry['command']} host {shlex.quote(plan_path)} --host "
            f"{shlex.quote(entry['name'])}")


def ssh_argv(entry: dict) -> list:
    """ssh to the host, running its ``deltasync host - --host NAME`` (the plan on stdin)."""
    remote = f"{entry['command']} host - --host {shlex.quote(entry['name'])}"
    return ["ssh", "-o", "BatchMode=yes", "-o", "ServerAliveInterval=1", "-o",
            "ServerAliveCountMax=3", entry["ssh"], remote]


def describe_ports(plan: dict) -> list:
    """One line per host: the UDP ports its firewall must accept from the run's hosts."""
    domain = plan["domain_id"]
    lines = []
    supervisor_here = {plan["launcher"]["address"]}
    for host in plan["hosts"]:
        count = max(p["participant"] for p in host["processes"]) + 1
        low, high = port_range(domain, count)
        lines.append(f"host {host['name']} ({host['address']}): UDP {low}-{high}")
    if not any(h["address"] in supervisor_here for h in plan["hosts"]):
        low, high = port_range(domain, 1)
        lines.append(f"launcher ({plan['launcher']['address']}): UDP {low}-{high}")
    return lines
