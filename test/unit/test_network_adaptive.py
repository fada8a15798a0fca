"""The network section with simulation.step: adaptive: delays and period in whole ticks of the
step times, on cases computed by hand, and the fixed-step rules unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from contract import CHAIN2_HEAD

from deltasync_ros.design import synthesize
from deltasync_ros.errors import ScenarioError
from deltasync_ros.network import NetworkHold, NetworkSpec, loss_pattern
from deltasync_ros.run import stepping
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.run.wiring import Wiring
from deltasync_ros.scenario import loads_scenario

CHAIN = CHAIN2_HEAD + (
    "simulation: {t_final: 0.3, step: adaptive, dt_max: 0.01, dt_min: 0.00125, seed: 4}\n")
TICK = 0.01 / 8


def chain(network: dict, **simulation) -> str:
    data = yaml.safe_load(CHAIN)
    data["simulation"].update(simulation)
    data["network"] = network
    return yaml.safe_dump(data)


def timed_hold(spec, ticks_count=40):
    """Agent 2 listening to agent 1 (one slot), the grid 0.01 s, timed."""
    return NetworkHold(spec, [1, 2], [[], [(1, 1.0)]], {"y": 1}, 0.01, ticks_count, timed=True)


def feed(hold, ticks):
    """Step the hold through ``ticks`` with y_1 = m at step m; the held step and lost flag of
    agent 2 at every step."""
    held, lost = [], []
    for k, n in enumerate(ticks):
        used = hold.step(k, {"y": np.array([[float(k)], [0.0]])}, np.zeros((2, 1), np.int64),
                         tick=n)
        age = used.age[1, 0]
        held.append(-1 if age < 0 else k - int(age))
        if age >= 0:  # what agent 2 sums is the sample of the step it holds
            assert used.sums["y"][1, 0] == float(k - int(age))
        lost.append(used.lost[1, 0])
    return held, lost


# -- the hold on step times given by hand ------------------------------------------------------
def test_the_first_usable_step_is_the_first_whose_time_is_past_the_delay():
    # step times in ticks of 0.01 s (dt_k = 1, 1, 2, 4, 4, 1, 1, 2, 8 ticks); delay 0.05 = 5:
    # the sample of step m is usable from the first k with n_k >= n_m + 5, by hand:
    #   k=4 (n=8):  n_m <= 3  -> m=2 (n=2)     k=7 (n=14): n_m <= 9  -> m=4 (n=8)
    #   k=5 (n=12): n_m <= 7  -> m=3 (n=4)     k=8 (n=16): n_m <= 11 -> m=4
    #   k=6 (n=13): n_m <= 8  -> m=4 (n=8)     k=9 (n=24): n_m <= 19 -> m=8 (n=16)
    ticks = [0, 1, 2, 4, 8, 12, 13, 14, 16, 24]
    held, _ = feed(timed_hold(NetworkSpec(delay=0.05)), ticks)
    assert held == [-1, -1, -1, -1, 2, 3, 4, 4, 4, 8]


def test_the_period_publishes_the_first_step_at_or_after_each_multiple():
    # period 0.04 = 4 ticks, no delay: published at step 0 and where (n_{m-1}, n_m] holds a
    # multiple of 4: n = 0, 5 (holds 4), 9 (holds 8); the others hold the last published one
    ticks = [0, 1, 2, 3, 5, 6, 7, 9, 10]
    held, lost = feed(timed_hold(NetworkSpec(period=0.04)), ticks)
    assert held == [0, 0, 0, 0, 4, 4, 4, 7, 7]
    sent = [not np.isnan(x) for x in lost]
    assert sent == [True, False, False, False, True, False, False, True, False]


def test_step_times_must_increase():
    hold = timed_hold(NetworkSpec(delay=0.02))
    hold.step(0, {"y": np.zeros((2, 1))}, np.zeros((2, 1), np.int64), tick=0)
    with pytest.raises(ValueError, match="tick 0 after tick 0"):
        hold.step(1, {"y": np.zeros((2, 1))}, np.zeros((2, 1), np.int64), tick=0)
    fixed = NetworkHold(NetworkSpec(), [2], [[(1, 1.0)]], {"y": 1}, 0.01, 5)
    with pytest.raises(ValueError, match="on a fixed step"):
        fixed.step(0, {"y": np.zeros((1, 1))}, np.zeros((1, 1), np.int64), tick=3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_timed_on_the_fixed_grid_is_the_fixed_hold(seed):
    """n_k = k: the timed rules are the fixed ones, bit for bit (delays, period, loss)."""
    rng = np.random.default_rng(seed)
    spec = NetworkSpec(delay=0.01 * int(rng.integers(0, 6)), loss=0.3,
                       period=0.01 * int(rng.integers(1, 4)), seed=seed)
    rows = [[(2, 1.0), (3, 0.5)], [(1, 2.0)], [(1, 1.0), (2, 1.0)]]
    holds = [NetworkHold(spec, [1, 2, 3], rows, {"y": 2}, 0.01, 30, timed=timed)
             for timed in (False, True)]
    source = np.array([[1, 2], [0, 0], [0, 1]])
    for k in range(31):
        y = rng.standard_normal((3, 2))
        fixed, timed = (h.step(k, {"y": y}, source, tick=k if h.timed else None)
                        for h in holds)
        assert np.array_equal(fixed.sums["y"], timed.sums["y"])
        assert np.array_equal(fixed.degree, timed.degree)
        assert np.array_equal(fixed.age, timed.age, equal_nan=True)
        assert np.array_equal(fixed.lost, timed.lost, equal_nan=True)


# -- the scenario ------------------------------------------------------------------------------
def test_delays_and_period_are_whole_ticks():
    spec = loads_scenario(chain({"delay": 0.00375, "period": 0.0025})).network
    assert spec.delay == 0.00375 and spec.period == 0.0025  # 3 and 2 ticks of dt_max / 8
    for section, message in (
            ({"delay": 0.001}, "network.delay: expected a multiple of the adaptive tick "
                               "dt_min=0.00125"),
            ({"period": 0.002}, "network.period: expected a multiple of the adaptive tick"),
            ({"edges": [{"from": 1, "to": 2, "delay": 0.0001}]},
             "network.edges\\[0\\].delay: expected a multiple of the adaptive tick")):
        with pytest.raises(ScenarioError, match=message):
            loads_scenario(chain(section))
    with pytest.raises(ScenarioError, match="simulation.hold: first"):
        loads_scenario(chain({"delay": 0.01}, hold="first"))


# -- the reference engine ----------------------------------------------------------------------
class Sink:
    def __init__(self):
        self.t, self.outputs, self.telemetry = [], [], []

    def sample(self, k, t, outputs, telemetry):
        self.t.append(t)
        self.outputs.append({n: np.array(v) for n, v in outputs.items()})
        self.telemetry.append({n: np.array(v) for n, v in telemetry.items()})

    def disturbance(self, k, times, w_nodes, dt=None):
        assert dt is not None and times[0] == self.t[-1]


def run_chain(network, monkeypatch=None):
    scenario = loads_scenario(chain(network))
    sink = Sink()
    result = run_lockstep(scenario, synthesize(scenario.model, scenario.protocol), sink=sink)
    assert result.failure is None
    return scenario, sink


def test_the_engine_uses_each_sample_from_the_first_step_past_its_delay(monkeypatch):
    observed = []  # what the adaptive clock is fed: the true neighbour sums
    original = stepping.StepClock.observe

    def observe(self, k, telemetry, sums):
        observed.append({n: np.array(v) for n, v in sums.items()})
        return original(self, k, telemetry, sums)

    monkeypatch.setattr(stepping.StepClock, "observe", observe)
    delay = 0.03  # 24 ticks
    scenario, sink = run_chain({"delay": delay, "loss": 0.2, "seed": 5})
    ticks = np.rint(np.asarray(sink.t) / TICK).astype(np.int64)
    assert np.array_equal(ticks * TICK, sink.t) and np.all(np.diff(ticks) > 0)
    assert len(set(np.diff(ticks).tolist())) > 1  # the steps did adapt
    D = 24
    age = np.stack([s["sample_age"] for s in sink.telemetry])[:, 1, 0]
    lost = np.stack([s["lost"] for s in sink.telemetry])[:, 1, 0]
    # by hand from the step times: the newest m with n_m + D <= n_k, not lost
    held = -1
    first = None
    for k, n in enumerate(ticks):
        candidates = [m for m in range(k + 1) if ticks[m] + D <= n and lost[m] == 0]
        if candidates:
            held = max(held, candidates[-1])
            first = k if first is None else first
        assert age[k] == (-1 if held < 0 else k - held), k
        y1, y2 = sink.outputs[held]["y"][0], sink.outputs[k]["y"][1]
        zeta_used = sink.telemetry[k]["zeta_used"][1]
        if held < 0:
            assert np.all(zeta_used == 0)
        else:
            assert np.allclose(zeta_used, y2 - y1, rtol=0, atol=1e-12)
    assert ticks[first] >= D and ticks[first - 1] < D  # the first step at or past t = 0.03
    # agent 1 listens to nobody; the recorded loss pattern is the seed's (with the step times)
    expected = loss_pattern(scenario.network, scenario.build_graph(), TICK, len(ticks) - 1,
                            ticks)
    recorded = np.stack([s["lost"] for s in sink.telemetry])
    assert np.array_equal(recorded, expected, equal_nan=True)
    # the clock reads the true sums, not the held ones
    wiring = Wiring.from_graph(scenario.build_graph())
    assert len(observed) == len(sink.outputs)
    for seen, outputs in zip(observed, sink.outputs, strict=True):
        assert np.array_equal(seen["y"], wiring.sums(outputs)["y"])
