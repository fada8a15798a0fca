"""The pure parts of ``launch --realtime``: the clock, and the true zeta the supervisor judges."""

from __future__ import annotations

import numpy as np
import pytest

from deltasync_ros.ros.realtime import PHASE, Clock, timing_labels, true_signals
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.run.wiring import Wiring


def test_clock_maps_sim_time_to_wall_time():
    clock = Clock(epoch=1000.0, rtf=0.25, dt=0.01)
    assert clock.due(0) == 1000.0
    assert clock.due(100) == pytest.approx(1004.0)  # 1 s of sim time is 4 s of wall time
    # a sample of t_m = 0.5 s used half a period after t_k = 0.5 s is PHASE dt old (sim s)
    used = clock.due(50) + PHASE * clock.dt / clock.rtf
    assert clock.sim_age(used, 0.5) == pytest.approx(PHASE * 0.01)
    assert timing_labels(2) == ["late_s", "zeta_used_norm", "overrun", "stale", "missing",
                                "age_1", "age_2"]


class Keep:
    def __init__(self):
        self.samples = []

    def sample(self, k, t, outputs, telemetry):
        self.samples.append(({n: np.array(v) for n, v in outputs.items()},
                             {n: np.array(v) for n, v in telemetry.items()}))

    def disturbance(self, *args):
        pass


@pytest.mark.parametrize("stem", ["noncollab_vicsek_n25", "collab_vicsek_n5",
                                  "collab_circulant_n25"])
def test_true_zeta_from_the_outputs_is_the_kernels(load_paper, stem):
    # in lock-step every agent uses y_j(t_k): the zeta the supervisor forms from the outputs
    # must then be the zeta the kernel computed (to rounding: another order of the sums)
    scenario, design = load_paper(stem)
    keep = Keep()
    run_lockstep(scenario, design, t_final=0.2, keep_trajectory=False, sink=keep)
    wiring = Wiring.from_graph(scenario.build_graph())
    for outputs, telemetry in keep.samples[::5]:
        true = true_signals(wiring, design.model.C, outputs)
        scale = 1.0 + np.max(np.abs(telemetry["zeta"]))
        assert np.max(np.abs(true["zeta"] - telemetry["zeta"])) <= 1e-12 * scale
        assert np.allclose(true["zeta_norm"], telemetry["zeta_norm"], rtol=1e-12, atol=1e-12)
        if "czeta_tilde_norm" in telemetry:
            assert np.allclose(true["czeta_tilde_norm"], telemetry["czeta_tilde_norm"],
                               rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("key, value, pattern", [
    ("step", "adaptive", r"^deltasync launch: error: --realtime: needs simulation\.step: fixed"),
    ("hold", "first", r"^deltasync launch: error: --realtime: needs simulation\.hold: zero"),
])
def test_realtime_refuses_what_its_timers_cannot_run(tmp_path, paper, key, value, pattern):
    """Each agent's timer ticks at a fixed dt and the real-time exchange carries positions only,
    so an adaptive step or the first-order hold is refused in one line (exit 2), before any
    process starts."""
    import re

    import yaml
    from contract import run_cli

    data = yaml.safe_load(open(paper("noncollab_vicsek_n5")))
    data.setdefault("simulation", {})[key] = value
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    outcome = run_cli(["launch", str(path), "--realtime", "--t-final", "0.1"])
    assert outcome.code == 2, outcome.stderr
    errors = [line for line in outcome.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and re.match(pattern, errors[0]), outcome.stderr


@pytest.mark.parametrize("option", [["--hosts", "hosts.yaml"], ["--emulate-hosts", "2"]])
def test_realtime_refuses_a_run_across_hosts(tmp_path, paper, option):
    """The plan of a run across hosts carries no real-time parameters (its agent processes
    would run lock-step against a real-time supervisor): refused in one line, exit 2."""
    from contract import run_cli

    outcome = run_cli(["launch", paper("noncollab_vicsek_n5"), "--realtime", *option,
                       "--t-final", "0.1"])
    assert outcome.code == 2, outcome.stderr
    errors = [line for line in outcome.stderr.splitlines() if line.strip()]
    assert errors == ["deltasync launch: error: --realtime: not available with --hosts or "
                      "--emulate-hosts yet (one host only)"], outcome.stderr


# -- the agents' hold of neighbour samples with a network section (AgentLoop, no rclpy) ----------
def _loop(spec, rows, ids=(1, 2), group=(3, 4)):
    """An AgentLoop on a stand-in host: agents ``ids`` listen (``rows``) to the agents of one
    remote process ``group``, exchanging y only (p = 1)."""
    from collections import deque
    from types import SimpleNamespace

    from deltasync_ros.kernel import neighbour_slots
    from deltasync_ros.network import NetworkHold
    from deltasync_ros.ros.realtime import AgentLoop

    dims = {"y": 1}
    index, weights, mask = neighbour_slots(rows)
    row_of = {j: len(ids) + r for r, j in enumerate(group)}
    gather = np.zeros(weights.shape, np.int64)
    for a, row in enumerate(rows):
        for s, (j, _w) in enumerate(row):
            gather[a, s] = row_of[j]
    host = SimpleNamespace(
        rtf=1.0, dt=0.01, weights=weights, mask=mask, ids=list(ids), remote_groups=[group],
        gather=gather, kernel=SimpleNamespace(exchanged=("y",), dims=dims),
        network=NetworkHold(spec, list(ids), rows, dims, 0.01, 10_000),
        inputs={("y", group): SimpleNamespace(queue=deque())})
    return AgentLoop(host, epoch=0.0), host.inputs[("y", group)].queue


def _feed(loop, queue, k, group=(3, 4)):
    """The sample of step k of every agent of ``group`` arrives (long before it is used)."""
    queue.append((k, np.arange(len(group), dtype=float) + k, -1e9))
    loop._select(k, 1e9, {})


ROWS = [[(3, 1.0), (4, 1.0)], [(3, 1.0), (4, 1.0)]]


@pytest.mark.parametrize("overrides", [
    dict(loss=1.0),  # no edge ever delivers
    dict(edges=((4, 1, 1.0),)),  # one edge never delivers, the others always do
])
def test_realtime_queue_keeps_only_what_a_slot_can_still_use(overrides):
    """An edge that never delivers holds no sample (held step -1); the remote queue must not
    keep every sample for it: with delay 0 every sample is used (or lost) the step it arrives,
    so at most the newest one stays."""
    from deltasync_ros.network import EdgeOverride, NetworkSpec

    overrides = dict(overrides)
    edges = tuple(EdgeOverride(j, i, loss=loss) for j, i, loss in overrides.pop("edges", ()))
    loop, queue = _loop(NetworkSpec(edges=edges, seed=7, **overrides), ROWS)
    for k in range(200):
        _feed(loop, queue, k)
        assert len(queue) <= 1, (k, len(queue))
    expected = np.full((2, 2), -1 if overrides else 199)
    if not overrides:
        expected[0, 1] = -1  # edge 4->1 never delivers
    assert np.array_equal(loop.held_m, expected)


def test_realtime_hold_hashes_each_step_once_and_keeps_the_pattern(monkeypatch):
    """The loss flags of the samples of step m are hashed once for every slot (not once per
    sample, slot and step looked at), and the sample each slot holds is the newest one the
    loss pattern of the lock-step engine and the bag (``NetworkHold.lost``) delivers."""
    from deltasync_ros import network
    from deltasync_ros.network import NetworkSpec

    spec = NetworkSpec(loss=0.5, seed=11)
    loop, queue = _loop(spec, ROWS)
    reference = loop.net
    lost = np.array([reference.lost(np.full(reference.mask.shape, m)) for m in range(120)])
    hashed = []
    uniform = network._uniform

    def counted(key, step):
        hashed.append(int(np.max(step)))
        return uniform(key, step)

    monkeypatch.setattr(network, "_uniform", counted)
    for k in range(0, 120, 3):  # three samples arrive per step: each looked at by every slot
        for m in range(k, k + 3):
            queue.append((m, np.zeros(2) + m, -1e9))
        loop._select(k + 2, 1e9, {})
        delivered = np.where(~lost[: k + 3], np.arange(k + 3)[:, None, None], -1)
        assert np.array_equal(loop.held_m, delivered.max(axis=0)), k
    assert len(hashed) == len(set(hashed)) <= 120
