"""The launcher's process plan: how N agents are grouped into agent processes."""

import pytest

from deltasync_ros.errors import InputError
from deltasync_ros.ros.launcher import grouping_threshold, plan_hosts


def test_launcher_groups_agents_into_processes_within_the_participant_limit():
    cores = grouping_threshold()
    assert plan_hosts(5, 1) == [[1], [2], [3], [4], [5]]
    assert plan_hosts(25, 7) == [list(range(1, 8)), list(range(8, 15)), list(range(15, 22)),
                                 list(range(22, 26))]
    assert len(plan_hosts(121)) <= cores < 100
    assert sorted(i for group in plan_hosts(121) for i in group) == list(range(1, 122))
    with pytest.raises(InputError, match="DDS participants"):
        plan_hosts(121, 1)  # 122 participants: Fast DDS would fail


def test_one_process_per_agent_up_to_the_threshold_then_one_per_core():
    from deltasync_ros.ros.launcher import ONE_PROCESS_PER_AGENT_MAX, describe_layout

    small = plan_hosts(5)
    assert small == [[1], [2], [3], [4], [5]]
    assert describe_layout(small) == "5 agent processes (1 agent each) + the supervisor"
    edge = plan_hosts(ONE_PROCESS_PER_AGENT_MAX)
    assert all(len(group) == 1 for group in edge)
    above = plan_hosts(ONE_PROCESS_PER_AGENT_MAX + 1)
    assert len(above) <= grouping_threshold()  # one process per core beyond it
    assert describe_layout(plan_hosts(25, 7)) == \
        "4 agent processes (7 agents each, the last 4) + the supervisor"


@pytest.mark.parametrize("groups", [
    [[1, 2, 3], [4, 5]], [[1], [2], [3]], [[1, 3], [2, 4, 5]], [list(range(1, 314)),
                                                              list(range(314, 626))]])
def test_groups_parameter_round_trips_in_its_compact_form(groups):
    from deltasync_ros.ros.params import format_groups, parse_groups

    text = format_groups(groups)
    assert parse_groups(text, sum(map(len, groups)), "test") == groups
    assert len(text) < 40  # runs of ids, not every id
    # the long form (what a hand-written supervisor parameter may say) is the same layout
    long_form = ";".join(",".join(map(str, g)) for g in groups)
    assert parse_groups(long_form, sum(map(len, groups)), "test") == groups


@pytest.mark.parametrize("text, message", [
    ("1-3;3-5", "expected a partition of 1..5"),
    ("1-2;4-5", "expected a partition of 1..5"),
    ("1-x;3-5", "expected ids like"),
])
def test_groups_parameter_refuses_what_is_no_partition(text, message):
    from deltasync_ros.ros.params import ParameterError, parse_groups

    with pytest.raises(ParameterError, match=message):
        parse_groups(text, 5, "agent_node")


def test_agent_sections_of_a_parameters_file_are_read_as_rcl_reads_them(tmp_path):
    """A process hosting several agents reads each agent's section of the file the launcher
    writes (fully qualified names), nested namespaces, and the /** wildcard; a later file wins."""
    from deltasync_ros.ros.agent_node import _parameter_sections
    from deltasync_ros.ros.launcher import write_params

    first, second = tmp_path / "a.yaml", tmp_path / "b.yaml"
    write_params(str(first), {"/deltasync/r/agent_2": {"agent_id": 2, "neighbours": [1],
                                                       "weights": [0.5], "steps": 3},
                              "/**": {"steps": 7}})
    second.write_text("deltasync:\n  r:\n    agent_2:\n      ros__parameters:\n"
                      "        steps: 9\n")
    argv = ["agent_node", "--agents", "2,3", "--ros-args", "--params-file", str(first),
            "--params-file", str(second)]
    sections = _parameter_sections(argv)
    assert sections["/deltasync/r/agent_2"] == {"agent_id": 2, "neighbours": [1],
                                                "weights": [0.5], "steps": 9}
    assert sections["/**"] == {"steps": 7}
    assert set(sections) == {"/deltasync/r/agent_2", "/**"}



def test_a_forked_agent_process_reports_like_a_popen_child(tmp_path):
    """``fork_agent``: the child runs ``agent_node.main`` on the argv it is given, writes its
    output to its log, and its exit code reaches ``poll``/``wait`` like a ``Popen`` child's (a
    bad --agents is agent_node's one-line error and exit 2). Its name and niceness are checked
    on 150 of them in test_ros_hosts."""
    import os

    from deltasync_ros.ros.forking import fork_agent

    log = tmp_path / "agents.log"
    child = fork_agent(["agent_node", "--agents", "0"], dict(os.environ), str(log))
    assert child.stdin is None and child.stdout is None
    assert child.wait(timeout=60) == 2 and child.poll() == 2
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    assert lines == ["agent_node: error: --agents: expected ids >= 1, found '0'"], lines


def test_a_start_up_stuck_in_discovery_rejoins_after_its_bounds_and_at_most_three_times():
    """An input from another agent process matched to a writer but without a hello (the
    writer's side lost us) rejoins after REJOIN_SILENT_S, one with no writer after
    REJOIN_UNSEEN_S, the supervisor's inputs (w, control) after REJOIN_SUPERVISOR_S, and one
    that has discovered nothing of the supervisor while it has some of its peers after
    REJOIN_DEAF_S (those two across hosts; on one host REJOIN_SUPERVISOR_ONE_HOST_S and no
    deaf rule); the clock restarts when the state changes, and after REJOIN_MAX rejoins the
    process waits (the supervisor's stall rule)."""
    from types import SimpleNamespace

    from deltasync_ros.ros import agent_node as A

    host = SimpleNamespace(rejoins=0, new_node=object(), host_agents=[3],  # across hosts
                           w_input=SimpleNamespace(label="agent_3/w"),
                           node=SimpleNamespace(get_namespace=lambda: "/deltasync/t"),
                           telemetry_pub=SimpleNamespace(
                               topic_name="/deltasync/t/agent_3/telemetry"))
    check = A.AgentHost._check_stuck

    def state(writers):
        return {"writers": writers, "readers": {}}

    def run(label, counts):  # (count, time) reports; the time of the rejoin, or None
        stuck = {}
        for count, now in counts:
            try:
                check(host, stuck, [label], state({label: count}), now)
            except A._Rejoin:
                return now
        return None

    silent, unseen, sup = A.REJOIN_SILENT_S, A.REJOIN_UNSEEN_S, A.REJOIN_SUPERVISOR_S
    assert run("agent_1/y", [(1, 0.0), (1, silent - 0.5), (1, silent + 0.5)]) == silent + 0.5
    # a writer matched late: its clock starts then, not at the first report
    assert run("agent_1/y", [(0, 0.0), (1, 30.0), (1, 30.0 + silent - 1)]) is None
    assert run("agent_1/y", [(0, 0.0), (0, unseen - 0.5), (0, unseen + 0.5)]) == unseen + 0.5
    for label in ("agent_3/w", "control"):  # the supervisor's inputs: one bound for both
        assert run(label, [(1, 0.0), (1, sup - 0.5), (1, sup + 0.5)]) == sup + 0.5
        assert run(label, [(0, 0.0), (0, sup - 0.5), (0, sup + 0.5)]) == sup + 0.5
    with pytest.raises(A._Rejoin, match="no hello on agent_1/y for 3.* with 1 writer"):
        check(host, {"agent_1/y": (True, 0.0)}, ["agent_1/y"], state({"agent_1/y": 1}),
              silent + 0.5)
    deaf = A.REJOIN_DEAF_S
    inputs = ["agent_1/y", "agent_3/w", "control"]

    def deaf_run(reports):  # (writers, readers, time) reports; (time, reason) of the rejoin
        stuck = {}
        for writers, readers, now in reports:
            try:
                check(host, stuck, inputs, {"writers": writers, "readers": readers}, now)
            except A._Rejoin as why:
                return now, str(why)
        return None

    nothing = {"agent_1/y": 0, "agent_3/w": 0, "control": 0}
    peer = {**nothing, "agent_1/y": 1}  # a peer's writer matched, nothing of the supervisor
    quiet = {"agent_3/y": 0, "agent_3/telemetry": 0, "status": 0}
    known = {**quiet, "agent_3/y": 2}  # a peer has matched our writer
    heard = {**quiet, "status": 1}  # the supervisor's status reader matched
    assert deaf_run([(peer, quiet, 0.0), (peer, quiet, deaf - 0.5), (peer, quiet, deaf + 0.5)]) \
        == (deaf + 0.5, f"nothing of the supervisor discovered for {deaf + 0.5:.0f} s while "
                        f"our peers' endpoints are")
    assert deaf_run([(nothing, known, 0.0), (nothing, known, deaf + 0.5)])[0] == deaf + 0.5
    # nothing discovered at all (starved, not half done), or some of the supervisor: not deaf
    assert deaf_run([(nothing, quiet, 0.0), (nothing, quiet, deaf + 0.5)]) is None
    assert deaf_run([(peer, heard, 0.0), (peer, heard, deaf + 0.5)]) is None
    # the clock restarts when something of the supervisor was seen in between
    assert deaf_run([(peer, quiet, 0.0), (peer, heard, 5.0), (peer, quiet, 6.0),
                     (peer, quiet, deaf + 0.5)]) is None
    # one host (the supervisor's endpoints per process): its inputs' bound is the long one,
    # and there is no deaf rule
    host.host_agents = []
    one = A.REJOIN_SUPERVISOR_ONE_HOST_S
    assert one > sup
    for label in ("agent_3/w", "control"):
        assert run(label, [(1, 0.0), (1, sup + 0.5), (1, one - 0.5), (1, one + 0.5)]) \
            == one + 0.5
    assert deaf_run([(peer, quiet, 0.0), (peer, quiet, deaf + 0.5)]) is None
    assert run("agent_1/y", [(1, 0.0), (1, silent - 0.5), (1, silent + 0.5)]) == silent + 0.5
    host.host_agents = [3]
    host.rejoins = A.REJOIN_MAX  # spent: no more rejoins
    assert run("agent_1/y", [(1, 0.0), (1, 1e6)]) is None
    assert deaf_run([(peer, quiet, 0.0), (peer, quiet, 1e6)]) is None
    assert deaf < silent <= sup < unseen
    from deltasync_ros.ros.supervisor_node import STARTUP_STALL_S

    assert STARTUP_STALL_S > sup + 30  # a rejoin gets its chance before the stall
