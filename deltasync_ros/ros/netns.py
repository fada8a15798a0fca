"""Emulated hosts: K network namespaces on one bridge (veth pairs, one /24 subnet), so that a
run across hosts is tested on one machine (``deltasync launch --emulate-hosts K``).

Every name carries the run: namespaces are ``deltasync-<run_id>-h<k>``; links (15 characters at
most) are ``dsb<tag>`` (the bridge) and ``dsv<tag>h<k>`` (the root end of host k's veth), with
``tag`` a digest of the run id, and their alias is ``deltasync:<run_id>``. A state file
``STATE_DIR/<run_id>.json`` lists what was created. ``cleanup()`` removes what belongs to runs
that are no longer live (the run registry's lock is free) and nothing else. Pure Python (runs
``ip``); needs root or CAP_NET_ADMIN.
"""

from __future__ import annotations

import glob
import hashlib
import ipaddress
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time

from deltasync_ros.errors import InputError

NETNS_PREFIX = "deltasync-"
LINK_ALIAS_PREFIX = "deltasync:"
STATE_DIR = "/tmp/deltasync-emulation"
SUBNET_BASE = "10.213.{domain}.0/24"  # one /24 per run, from its (machine-unique) domain
CAP_NET_ADMIN = 12


def unavailable() -> str | None:
    """Why network namespaces cannot be built here (None when they can)."""
    try:
        with open("/proc/self/status", encoding="ascii") as handle:
            caps = next(int(line.split()[1], 16) for line in handle if line.startswith("CapEff"))
    except (OSError, StopIteration, ValueError):
        caps = 0
    if not caps >> CAP_NET_ADMIN & 1:
        return ("--emulate-hosts needs root or CAP_NET_ADMIN (it creates network namespaces "
                "and veth links)")
    if _ip("netns", "list", check=False)[0] != 0:
        return "--emulate-hosts needs iproute2's 'ip netns' (not found or not permitted)"
    return None


def _ip(*args, check: bool = True, netns: str | None = None) -> tuple:
    cmd = ["ip"] + (["-n", netns] if netns else []) + list(args)
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        if check:
            raise InputError(f"emulation: {' '.join(cmd)}: {exc}") from None
        return 1, str(exc)
    if check and done.returncode != 0:
        raise InputError(f"emulation: {' '.join(cmd)}: {done.stderr.strip()[:200]}")
    return done.returncode, done.stdout


def tag(run_id: str) -> str:
    return hashlib.sha1(run_id.encode()).hexdigest()[:6]


def names(run_id: str, count: int) -> dict:
    t = tag(run_id)
    return {"bridge": f"dsb{t}",
            "netns": [f"{NETNS_PREFIX}{run_id}-h{k}" for k in range(1, count + 1)],
            "veth": [f"dsv{t}h{k}" for k in range(1, count + 1)]}


def _state_path(run_id: str) -> str:
    return os.path.join(STATE_DIR, f"{run_id}.json")


def _subnet_in_use(subnet) -> str | None:
    _code, out = _ip("-o", "-4", "addr", "show", check=False)
    for line in out.splitlines():
        parts = line.split()
        if "inet" in parts:
            iface = ipaddress.IPv4Interface(parts[parts.index("inet") + 1])
            if iface.network.overlaps(subnet):
                return f"{parts[1]} has {iface}"
    _code, out = _ip("-4", "route", "show", check=False)
    for line in out.splitlines():
        first = line.split()[0] if line.split() else ""
        if first and first != "default":
            try:
                if ipaddress.IPv4Network(first, strict=False).overlaps(subnet):
                    return f"route {first}"
            except ValueError:
                continue
    return None


class Emulation:
    """K emulated hosts of one run: create(), then the hosts' addresses, then destroy()."""

    def __init__(self, run_id: str, count: int, domain: int):
        if not 1 <= count <= 50:
            raise InputError(f"--emulate-hosts: expected 1..50 hosts, found {count}")
        why = unavailable()
        if why:
            raise InputError(why)
        self.run_id, self.count = run_id, count
        self.subnet = ipaddress.IPv4Network(SUBNET_BASE.format(domain=domain % 256))
        hosts = list(self.subnet.hosts())
        self.launcher_address = str(hosts[0])  # the bridge: the launching host
        self.addresses = [str(hosts[9 + k]) for k in range(1, count + 1)]
        self.names = names(run_id, count)
        self.created = {"netns": [], "links": []}

    def create(self) -> None:
        busy = _subnet_in_use(self.subnet)
        if busy:
            raise InputError(f"--emulate-hosts: subnet {self.subnet} is in use on this machine "
                             f"({busy})")
        os.makedirs(STATE_DIR, exist_ok=True)
        self._save()
        alias = f"{LINK_ALIAS_PREFIX}{self.run_id}"
        bridge = self.names["bridge"]
        _ip("link", "add", bridge, "type", "bridge")
        self.created["links"].append(bridge)
        self._save()
        _ip("link", "set", "dev", bridge, "alias", alias)
        _ip("addr", "add", f"{self.launcher_address}/{self.subnet.prefixlen}", "dev", bridge)
        _ip("link", "set", bridge, "up")
        for netns, veth, address in zip(self.names["netns"], self.names["veth"],
                                        self.addresses, strict=True):
            _ip("netns", "add", netns)
            self.created["netns"].append(netns)
            self._save()
            _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", netns)
            self.created["links"].append(veth)
            self._save()
            _ip("link", "set", "dev", veth, "alias", alias)
            _ip("link", "set", veth, "master", bridge, "up")
            _ip("addr", "add", f"{address}/{self.subnet.prefixlen}", "dev", "eth0", netns=netns)
            _ip("link", "set", "eth0", "up", netns=netns)
            _ip("link", "set", "lo", "up", netns=netns)

    def _save(self) -> None:
        data = {"run_id": self.run_id, "pid": os.getpid(), "subnet": str(self.subnet),
                **self.created}
        tmp = _state_path(self.run_id) + ".tmp"
        with open(tmp, "w", encoding="utf-8") as handle:
            json.dump(data, handle)
        os.replace(tmp, _state_path(self.run_id))

    def netns_of(self, index: int) -> str:
        return self.names["netns"][index]

    def link_down(self, index: int) -> None:
        """Take host ``index``'s link down (tests: a lost link)."""
        _ip("link", "set", self.names["veth"][index], "down")

    def destroy(self, hosts=()) -> list:
        """Remove everything created (processes left in the namespaces are killed), and the
        folders of ``hosts``' runners that were killed before they could remove them."""
        removed = _remove(self.created.get("netns", []), self.created.get("links", []))
        for host in hosts:
            for folder in glob.glob(os.path.join(tempfile.gettempdir(),
                                                 f"deltasync-{self.run_id}-{host}-*")):
                shutil.rmtree(folder, ignore_errors=True)
        try:
            os.unlink(_state_path(self.run_id))
        except OSError:
            pass
        self.created = {"netns": [], "links": []}
        return removed


def netns_pids(netns: str) -> list:
    _code, out = _ip("netns", "pids", netns, check=False)
    return [int(p) for p in out.split() if p.isdigit()]


def _remove(namespaces, links) -> list:
    removed = []
    for netns in namespaces:
        pids = netns_pids(netns)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 5.0
        while netns_pids(netns) and time.monotonic() < deadline:
            time.sleep(0.05)
        if _ip("netns", "del", netns, check=False)[0] == 0:
            removed.append(f"network namespace {netns}" +
                           (f" (killed {len(pids)} process{'es' if len(pids) != 1 else ''})"
                            if pids else ""))
    existing = _links()
    for link in links:
        if link in existing and _ip("link", "del", link, check=False)[0] == 0:
            removed.append(f"link {link}")
    return removed


def _links() -> dict:
    """{link name: alias} of this network namespace."""
    code, out = _ip("-o", "link", "show", check=False)
    found = {}
    if code != 0:
        return found
    for line in out.splitlines():
        parts = line.split()
        if len(parts) < 2:
            continue
        name = parts[1].rstrip(":").split("@")[0]
        alias = parts[parts.index("alias") + 1] if "alias" in parts else ""
        found[name] = alias
    return found


def leftovers(is_live) -> dict:
    """What dead runs left: {run_id: {"netns": [...], "links": [...], "state": path|None}}."""
    runs = {}
    _code, out = _ip("netns", "list", check=False)
    for line in out.splitlines():
        name = line.split()[0] if line.split() else ""
        if name.startswith(NETNS_PREFIX) and "-h" in name:
            run_id = name[len(NETNS_PREFIX):].rsplit("-h", 1)[0]
            runs.setdefault(run_id, {"netns": [], "links": [], "state": None})["netns"].append(
                name)
    for link, alias in _links().items():
        if alias.startswith(LINK_ALIAS_PREFIX) and link.startswith(("dsb", "dsv")):
            run_id = alias[len(LINK_ALIAS_PREFIX):]
            if link.startswith(("dsb" + tag(run_id), "dsv" + tag(run_id))):
                runs.setdefault(run_id, {"netns": [], "links": [], "state": None})[
                    "links"].append(link)
    try:
        states = os.listdir(STATE_DIR)
    except OSError:
        states = []
    for name in states:
        if name.endswith(".json"):
            run_id = name[:-5]
            runs.setdefault(run_id, {"netns": [], "links": [], "state": None})["state"] = (
                os.path.join(STATE_DIR, name))
    return {run_id: found for run_id, found in runs.items() if not is_live(run_id)}


def cleanup(is_live) -> list:
    """Remove what dead runs' emulations left; one line per thing removed."""
    removed = []
    for _run_id, found in sorted(leftovers(is_live).items()):
        # veth ends go with their namespace; the bridge last
        links = sorted(found["links"], key=lambda n: n.startswith("dsb"))
        removed += _remove(found["netns"], links)
        if found["state"]:
            try:
                os.unlink(found["state"])
                removed.append(f"state file {found['state']}")
            except OSError:
                pass
        # the folders of its launcher and host runners (params, profiles, logs)
        for folder in sorted(glob.glob(os.path.join(tempfile.gettempdir(),
                                                    f"deltasync-{_run_id}-*"))):
            if os.path.isdir(folder) and not os.path.islink(folder):
                shutil.rmtree(folder, ignore_errors=True)
                removed.append(f"folder {folder}")
    return removed
