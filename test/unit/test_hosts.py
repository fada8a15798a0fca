"""A run across hosts without processes: the hosts file, the placement, the plan (participant
ids, peers, ports) and the Fast DDS profile; the emulation's names and its refusal."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from deltasync_ros.errors import InputError
from deltasync_ros.ros import hosts as H
from deltasync_ros.ros import netns
from deltasync_ros.scenario import load_scenario


def _hosts(text: str, tmp_path):
    path = tmp_path / "hosts.yaml"
    path.write_text(text)
    return H.load_hosts(str(path))


@pytest.mark.parametrize("text, message", [
    ("hosts: []", "hosts: expected a non-empty list of hosts"),
    ("hosts: [{name: a, address: 10.0.0.1}]", "hosts[0]: expected exactly one of agents and "
                                              "share, found neither"),
    ("hosts: [{name: a, address: 10.0.0.1, agents: 2, share: 1}]", "found both"),
    ("hosts: [{name: a, address: 10.0.0.300, agents: 2}]",
     "hosts[0].address: expected an IPv4 address, found '10.0.0.300'"),
    ("hosts: [{name: a, address: 224.0.0.1, agents: 2}]", "expected a unicast IPv4 address"),
    ("hosts: [{name: 1a, address: 10.0.0.1, agents: 2}]", "hosts[0].name: expected a name"),
    ("hosts: [{name: a, address: 10.0.0.1, agents: 0}]",
     "hosts[0].agents: expected an integer >= 1, found 0"),
    ("hosts: [{name: a, address: 10.0.0.1, share: -1}]", "hosts[0].share: expected"),
    ("hosts: [{name: a, address: 10.0.0.1, share: 1, port: 3}]", "unknown key 'port'"),
    ("hosts: [{name: a, address: 10.0.0.1, share: 1}, {name: a, address: 10.0.0.2, share: 1}]",
     "hosts[1].name: host a is listed twice"),
    ("hosts: [{name: a, address: 10.0.0.1, share: 1}, {name: b, address: 10.0.0.1, share: 1}]",
     "hosts[1].address: 10.0.0.1 is the address of another host"),
    ("hosts: [{name: a, address: 10.0.0.1, share: 1, ssh: ''}]", "hosts[0].ssh: expected"),
    ("launcher: nowhere\nhosts: [{name: a, address: 10.0.0.1, share: 1}]",
     "launcher: expected an IPv4 address"),
    ("hosts: {a: 1}", "hosts: expected a non-empty list"),
])
def test_a_bad_hosts_file_is_one_line(tmp_path, text, message):
    with pytest.raises(InputError) as caught:
        _hosts(text, tmp_path)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def _spec(name, **kw):
    return H.HostSpec(name, f"10.0.0.{len(name) + ord(name[0]) % 200}", **kw)


def test_agent_counts_fixed_then_shares():
    hosts = [H.HostSpec("a", "10.0.0.1", agents=10), H.HostSpec("b", "10.0.0.2", share=1.0),
             H.HostSpec("c", "10.0.0.3", share=2.0)]
    assert H.agent_counts(hosts, 25) == [10, 5, 10]
    equal = [H.HostSpec(f"h{k}", f"10.0.0.{k}", share=1.0) for k in range(1, 5)]
    assert H.agent_counts(equal, 121) == [31, 30, 30, 30]
    assert sum(H.agent_counts(equal, 150)) == 150
    with pytest.raises(InputError, match="add up to 10, the scenario has N = 25"):
        H.agent_counts([H.HostSpec("a", "10.0.0.1", agents=10)], 25)
    with pytest.raises(InputError, match="2 agents left for 3 hosts"):
        H.agent_counts([H.HostSpec("a", "10.0.0.1", agents=23)] + equal[:3], 25)


@pytest.fixture
def n25(paper):
    return load_scenario(paper("noncollab_vicsek_n25"))


def _plan(scenario, hosts, **kw):
    return H.build_plan(hosts=hosts, scenario=scenario, run_id="unit", namespace="/deltasync/unit",
                        domain_id=17, steps=50, agents_per_process=kw.get("per"), faults={},
                        emulated=True, default_per_process=lambda n: 1 if n <= 6 else 5)


def test_the_plan_places_contiguous_agents_and_fixes_every_port(n25):
    hosts = H.HostsFile([H.HostSpec(f"h{k}", f"10.1.0.{10 + k}", share=1.0)
                         for k in range(1, 4)], launcher="10.1.0.1")
    plan = _plan(n25, hosts)
    assert json.loads(json.dumps(plan)) == plan  # travels as JSON
    assert H.plan_groups(plan) == [list(range(1, 6)), list(range(6, 10)),
                                   list(range(10, 15)), list(range(15, 18)),
                                   list(range(18, 23)), list(range(23, 26))]
    assert [[p["participant"] for p in h["processes"]] for h in plan["hosts"]] == \
        [[0, 1], [0, 1], [0, 1]]
    # the supervisor announces itself to every agent process; each process to the supervisor
    # and to the processes of its agents' in-neighbours (never to itself)
    assert len(plan["launcher"]["peers"]) == 6
    graph = n25.build_graph()
    from deltasync_ros.graphs import in_neighbours

    where = {i: (h["address"], p["participant"]) for h in plan["hosts"]
             for p in h["processes"] for i in p["agents"]}
    for host in plan["hosts"]:
        for proc in host["processes"]:
            peers = {tuple(p) for p in proc["peers"]}
            assert ("10.1.0.1", 0) in peers
            assert (host["address"], proc["participant"]) not in peers
            for i in proc["agents"]:
                row = in_neighbours(graph, i)
                assert proc["params"][str(i)]["neighbours"] == [j for j, _ in row]
                assert all(where[j] in peers for j, _ in row
                           if where[j] != (host["address"], proc["participant"]))
    # RTPS 2.2 well-known ports: 7400 + 250 d + 10 + 2 p (discovery), + 11 (user)
    assert H.rtps_ports(17, 0) == (11660, 11661) and H.rtps_ports(17, 3) == (11666, 11667)
    assert H.describe_ports(plan)[0] == "host h1 (10.1.0.11): UDP 11660-11663"
    assert H.describe_ports(plan)[-1] == "launcher (10.1.0.1): UDP 11660-11661"


def test_a_host_on_the_launching_machine_starts_at_participant_1(n25):
    hosts = H.HostsFile([H.HostSpec("here", "10.1.0.1", agents=5),
                         H.HostSpec("there", "10.1.0.2", share=1.0)], launcher="10.1.0.1")
    plan = _plan(n25, hosts, per=5)
    assert [p["participant"] for p in plan["hosts"][0]["processes"]] == [1]
    assert [p["participant"] for p in plan["hosts"][1]["processes"]] == [0, 1, 2, 3]


def test_too_many_participants_on_one_host_is_refused(paper):
    scenario = load_scenario(paper("noncollab_vicsek_n121"))
    hosts = H.HostsFile([H.HostSpec("a", "10.1.0.2", share=1.0)], launcher="10.1.0.1")
    with pytest.raises(InputError, match="host a: 121 DDS participants, at most 64 per host"):
        _plan(scenario, hosts, per=1)


def test_the_fastdds_profile_is_unicast_only_on_the_hosts_address():
    xml = H.fastdds_profile("10.1.0.11", 2, 17, [("10.1.0.1", 0), ("10.1.0.12", 1)])
    root = ET.fromstring(xml)
    ns = {"d": "http://www.eprosima.com"}
    rtps = root.find("d:profiles/d:participant/d:rtps", ns)
    assert rtps.find("d:participantID", ns).text == "2"
    assert rtps.find("d:useBuiltinTransports", ns).text == "false"
    builtin = rtps.find("d:builtin", ns)
    meta = builtin.find("d:metatrafficUnicastLocatorList/d:locator/d:udpv4", ns)
    assert (meta.find("d:address", ns).text, meta.find("d:port", ns).text) == \
        ("10.1.0.11", "11664")
    assert builtin.find("d:metatrafficMulticastLocatorList", ns) is None  # no multicast
    peers = [(p.find("d:address", ns).text, int(p.find("d:port", ns).text))
             for p in builtin.findall("d:initialPeersList/d:locator/d:udpv4", ns)]
    assert peers == [("10.1.0.1", 11660), ("10.1.0.12", 11662)]
    user = rtps.find("d:defaultUnicastLocatorList/d:locator/d:udpv4/d:port", ns)
    assert user.text == "11665"
    lease = builtin.find("d:discovery_config/d:leaseDuration/d:sec", ns)
    assert int(lease.text) == H.LEASE_S > H.HOST_SILENT_S  # a starved peer is not dropped


def test_a_stalled_run_loses_the_hosts_whose_processes_went_silent():
    """While stalled, the supervisor fails the agents of processes not heard (telemetry,
    status) for HOST_SILENT_S, naming the host when all of it is silent; a process heard
    within the bound is not lost."""
    import time
    from types import SimpleNamespace

    from deltasync_ros.ros.supervisor_node import RunFailure, SupervisorNode

    now = time.monotonic()
    silent = H.HOST_SILENT_S

    def check(heard_ago, expected=(5, 5, 5)):  # seconds since each of 3 processes ([1, 2],
        # [3], [4]) was heard; the step each owes next (the run waits for step 5)
        sup = SimpleNamespace(groups=[[1, 2], [3], [4]], host_agents={"a": [1, 2, 3], "b": [4]},
                              heard_at=[now - ago for ago in heard_ago],
                              tel_expected=list(expected))
        sup._lost = lambda *args: SupervisorNode._lost(sup, *args)
        try:
            SupervisorNode._check_hosts(sup, 5)
        except RunFailure as failure:
            return str(failure)
        return None

    assert check([silent - 1, silent - 1, 0.0]) is None
    assert check([silent + 1, silent + 1, 0.0]) == (
        f"host a lost (agents 1, 2, 3) at step k=5: its processes not heard for {silent:g} s "
        f"(they died or hung, or its link is down)")
    assert check([0.0, silent + 1, 0.0]) == (
        f"agent 3 (host a) lost at step k=5: not heard for {silent:g} s (died or hung, or "
        f"unreachable)")
    # done (or ahead) and silent: owes nothing, never named; the host that owes is
    assert check([silent + 1, silent + 1, 0.0], expected=(6, 6, 5)) is None
    assert check([silent + 1, silent + 1, silent + 1], expected=(6, 6, 5)) == (
        f"host b lost (agents 4) at step k=5: its processes not heard for {silent:g} s "
        f"(they died or hung, or its link is down)")
    assert check([silent + 1, 0.0, 0.0], expected=(5, 6, 6)) == (
        f"agents 1, 2 (host a) lost at step k=5: not heard for {silent:g} s (died or hung, "
        f"or unreachable)")


def test_rejoin_orders_are_cumulative_until_the_participant_has_a_writer_or_left():
    """A half-discovered participant (a reader on our w, no writer known) is due once after
    the bound; every order names every ordered participant still in the graph without a
    writer, so a lost latched sample is repaired by the next round's."""
    from deltasync_ros.ros.supervisor_node import rejoin_due

    a, b, c = b"a" * 12, b"b" * 12, b"c" * 12
    seen, ordered = {}, set()
    assert rejoin_due({a, b}, set(), seen, ordered, 0.0, 5.0) == ([], [])
    assert rejoin_due({a, b, c}, {b}, seen, ordered, 5.0, 5.0) == ([a], [a])
    ordered.add(a)
    assert rejoin_due({a, b, c}, {b}, seen, ordered, 8.0, 5.0) == ([], [a])  # sent again
    assert rejoin_due({a, b, c}, {b}, seen, ordered, 10.0, 5.0) == ([c], [a, c])
    ordered.add(c)
    assert rejoin_due({a, b, c}, {b, c}, seen, ordered, 11.0, 5.0) == ([], [a])  # c has one
    assert rejoin_due({b, c}, {b, c}, seen, ordered, 12.0, 5.0) == ([], [])  # a left


def test_a_plan_names_what_is_wrong(tmp_path):
    path = tmp_path / "plan.json"
    path.write_text("{}")
    with pytest.raises(InputError, match="expected a deltasync plan of version 1"):
        H.read_plan(str(path), "h1")
    path.write_text(json.dumps({"version": 1, "run_id": "r", "namespace": "/deltasync/r",
                                "domain_id": 3, "steps": 1, "scenario": {}, "launcher": {},
                                "hosts": [{"name": "h1", "processes": []}]}))
    with pytest.raises(InputError, match=r"--host h9: not in the plan \(its hosts: h1\)"):
        H.read_plan(str(path), "h9")
    path.write_text("not json")
    with pytest.raises(InputError, match="not a deltasync plan"):
        H.read_plan(str(path), "h1")


def test_emulation_names_carry_the_run_and_fit_linux_limits():
    found = netns.names("run_123_abcdef", 12)
    assert found["netns"][0] == "deltasync-run_123_abcdef-h1"
    assert all(len(link) <= 15 for link in [found["bridge"], *found["veth"]])
    assert found["bridge"].startswith("dsb") and found["veth"][11].endswith("h12")


def test_emulation_is_refused_without_cap_net_admin(monkeypatch):
    import builtins
    import io

    real_open = builtins.open

    def fake_open(path, *args, **kwargs):
        if path == "/proc/self/status":
            return io.StringIO("Name:\tx\nCapEff:\t0000000000000000\n")
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    why = netns.unavailable()
    assert why == ("--emulate-hosts needs root or CAP_NET_ADMIN (it creates network namespaces "
                   "and veth links)")
    with pytest.raises(InputError, match="needs root or CAP_NET_ADMIN"):
        netns.Emulation("unit", 3, 17)


def test_a_preloaded_design_is_used_only_while_its_file_is_unchanged(paper, tmp_path):
    """``deltasync host`` designs once before forking its agent processes (agent_node.preload):
    they reuse that design, equal to the one they would synthesize; an edited file is
    loaded and designed afresh."""
    import numpy as np

    from deltasync_ros.design import synthesize
    from deltasync_ros.ros import agent_node

    path = tmp_path / "scenario.yaml"
    text = open(paper("noncollab_vicsek_n5"), encoding="utf-8").read()
    path.write_text(text)
    agent_node.preload(str(path))
    try:
        scenario, design = agent_node.designed(str(path))
        assert design is agent_node._DESIGNED[str(path)][2]
        fresh = synthesize(load_scenario(str(path), check_graph=False).model,
                           scenario.protocol)
        assert np.array_equal(design.P, fresh.P) and design.delta == fresh.delta
        path.write_text(text.replace("d: 0.5", "d: 0.25"))
        scenario2, design2 = agent_node.designed(str(path))
        assert design2 is not design and design2.d == 0.25
    finally:
        agent_node._DESIGNED.pop(str(path), None)


def test_the_start_waits_while_a_ready_counted_a_replaced_writers_hello():
    """A "ready" names the writer GIDs of the hellos it counted; while the producer's current
    writer (its latest "ready": it rejoined) is not among them, the start is held."""
    from deltasync_ros.ros.supervisor_node import stale_hellos

    writers = {"agent_1/y": "aa01", "agent_2/y": "bb02", "host_1to2/telemetry": "cc"}
    heard = {2: {"agent_1/y": ["aa01"]}, 3: {"agent_1/y": ["aa01", "ff"], "agent_2/y": ["bb02"]}}
    assert stale_hellos(heard, writers) == []  # a foreign writer's hello (ff) is harmless
    writers["agent_1/y"] = "aa09"  # agent 1 rejoined: a new participant, a new writer
    assert stale_hellos(heard, writers) == [(2, "agent_1/y"), (3, "agent_1/y")]
    heard[2]["agent_1/y"] = ["aa01", "aa09"]  # agent 2's process heard the new one's hello
    assert stale_hellos(heard, writers) == [(3, "agent_1/y")]
    del heard[3]  # agent 3's process withdrew its ready ("waiting")
    assert stale_hellos(heard, writers) == []
    assert stale_hellos({4: {"agent_5/y": ["ee"]}}, {"agent_5/y": None}) == []  # no GID known


def test_an_agent_carries_out_a_resent_rejoin_order_once_per_participant():
    """Across hosts the supervisor sends its cumulative rejoin order again every round: the
    participant it names rejoins once per (participant, order); after the rejoin (a new
    prefix) the orders naming the old one do not apply; any control sample is control heard."""
    import json
    from types import SimpleNamespace

    from deltasync_ros.ros.agent_node import AgentHost, _Rejoin

    agent = SimpleNamespace(started=False, ids=[7], participant="aa", rejoin_orders=set(),
                            control_hello=False)

    def control(**data):
        try:
            AgentHost._on_control(agent, SimpleNamespace(data=json.dumps(data)))
        except _Rejoin:
            return True
        return False

    assert not control(kind="rejoin", participants=["bb"], order=1)
    assert agent.control_hello  # the latched order may be the first control sample we get
    assert control(kind="rejoin", participants=["bb", "aa"], order=2)
    assert not control(kind="rejoin", participants=["bb", "aa"], order=2)  # the same sample
    agent.participant = "cc"  # rejoined: a new participant
    assert not control(kind="rejoin", participants=["aa"], order=3)
    assert control(kind="rejoin", participants=["cc"], order=4)
    assert control(kind="rejoin", agents=[7], order=1)  # one host: by agents
    assert not control(kind="rejoin", agents=[7], order=1)


def test_a_done_or_busy_agent_process_says_alive_after_a_second_without_a_word():
    """After the start (across hosts) a process that has sent nothing for ALIVE_EVERY_S says
    "alive" with its step and whether it is done; one that spoke recently says nothing."""
    import threading
    import time
    from types import SimpleNamespace

    from deltasync_ros.ros import agent_node
    from deltasync_ros.ros.agent_node import AgentHost

    said = []
    agent = SimpleNamespace(k=12, done=True, said_at=time.monotonic() + 3600)  # spoke "now"

    def status(kind, **fields):
        said.append((time.monotonic(), kind, fields))
        agent.said_at = time.monotonic()

    agent._status = status
    stop = threading.Event()
    thread = threading.Thread(target=AgentHost._alive_loop, args=(agent, stop))
    thread.start()
    try:
        time.sleep(agent_node.ALIVE_EVERY_S)
        assert said == []  # it spoke less than ALIVE_EVERY_S ago
        agent.said_at = time.monotonic() - agent_node.ALIVE_EVERY_S  # silent since
        deadline = time.monotonic() + 30
        while len(said) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        thread.join()
    assert [(kind, fields) for _, kind, fields in said[:2]] == [
        ("alive", {"k": 12, "done": True})] * 2
    assert said[1][0] - said[0][0] >= agent_node.ALIVE_EVERY_S  # not more than once a second
