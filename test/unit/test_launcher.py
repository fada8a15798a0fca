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
