"""Theorem 2a on the distributed runtime: a precompensated agent, launch == simulate bit for bit.

The agents run the augmented plant x~ = [x; x_p] (the precompensator is part of each agent's
controller), exchange the augmented observer state x_hat_j, and log x_p on /agent_i/xp.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from conftest import REPO
from test_ros_runtime import assert_summary_matches, reference

from deltasync_ros.bag import read_bag

EXAMPLE = os.path.join(REPO, "config", "examples", "collab_mixed_degrees_n4.yaml")


@pytest.mark.parametrize("options", [["--agents-per-process", "1"], []])
def test_launch_equals_reference_with_a_precompensator(ros_runner, tmp_path, options):
    bag_path = tmp_path / "run.mcap"
    t_final = 0.25
    result = ros_runner.launch(EXAMPLE, "--t-final", t_final, "--json", "--out", bag_path,
                               *options)
    assert result.returncode == 0, result.stderr
    expected, recorder = reference(EXAMPLE, t_final)
    assert_summary_matches(json.loads(result.stdout), expected.summary)
    bag = read_bag(bag_path)
    assert bag.finished and not bag.problems, bag.problems
    assert set(bag.signals) == {"y", "zeta", "zeta_norm", "rho", "w", "xhat", "alpha",
                                "czeta_tilde_norm", "xp"}
    steps = expected.summary["steps"]
    for name, data in bag.signals.items():
        want = recorder.series(name)
        rows = steps + 1 if name != "w" else steps
        assert np.array_equal(data.values[:rows], want[:rows]), f"{name} differs"
    xp = bag.signals["xp"].values
    assert xp.shape == (steps + 1, 4, 3) and np.all(xp[0] == 0.0)  # x_p(0) = 0
    assert np.any(xp[-1] != 0.0)
    assert bag.signals["xhat"].values.shape[2] == 4 + 3  # the augmented observer state
    assert bag.metadata["n_p"] == "3"
