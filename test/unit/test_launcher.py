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
