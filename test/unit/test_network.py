"""The network section (deltasync_ros.network): validation, the loss hash, and the semantics of
delay, loss and period on small cases computed by hand, in the reference engine."""

from __future__ import annotations

import numpy as np
import pytest
from contract import CHAIN2_HEAD

from deltasync_ros.design import synthesize
from deltasync_ros.errors import InputError, ScenarioError
from deltasync_ros.network import (
    NetworkHold,
    NetworkSpec,
    loss_pattern,
    loss_report,
    loss_uniform,
    newest_usable_steps,
    usable,
)
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.scenario import load_scenario, loads_scenario

NONCOLLAB = "config/paper/noncollab_vicsek_n5.yaml"
COLLAB = "config/paper/collab_vicsek_n5.yaml"

CHAIN = CHAIN2_HEAD + "simulation: {t_final: 0.3, dt: 0.01, seed: 4}\n"


def _run(text: str, t_final=None):
    scenario = loads_scenario(text)
    design = synthesize(scenario.model, scenario.protocol)
    sink = _Sink()
    result = run_lockstep(scenario, design, t_final=t_final, sink=sink)
    assert result.failure is None
    return scenario, result, sink


class _Sink:
    def __init__(self):
        self.outputs, self.telemetry = [], []

    def sample(self, k, t, outputs, telemetry):
        self.outputs.append({n: np.array(v) for n, v in outputs.items()})
        self.telemetry.append({n: np.array(v) for n, v in telemetry.items()})

    def disturbance(self, k, times, w_nodes):
        pass

    def series(self, name):
        source = self.outputs if name in self.outputs[0] else self.telemetry
        return np.stack([s[name] for s in source])


# -- the loss hash -----------------------------------------------------------------------------
def test_the_hash_is_splitmix64():
    from deltasync_ros.network import _GAMMA, _mix

    # splitmix64 seeded with 0: its first output is 0xE220A8397B1DCDAF (Vigna's reference)
    assert int(_mix(np.asarray(np.uint64(0)) + _GAMMA)) == 0xE220A8397B1DCDAF


def test_the_loss_pattern_is_a_pure_function_of_seed_edge_and_step():
    steps = np.arange(20000)
    u = loss_uniform(7, 3, 5, steps)
    assert u.shape == steps.shape and np.all((u >= 0) & (u < 1))
    # element by element, in any batch shape: the same bits
    single = np.array([float(loss_uniform(7, 3, 5, m)) for m in steps[:50]])
    assert np.array_equal(single, u[:50])
    grid = loss_uniform(7, np.array([[3], [4]]), 5, steps[None, :100])
    assert np.array_equal(grid[0], u[:100])
    # each of seed, source, target and step changes the pattern
    for other in (loss_uniform(8, 3, 5, steps), loss_uniform(7, 4, 5, steps),
                  loss_uniform(7, 3, 6, steps), loss_uniform(7, 3, 5, steps + 1)):
        assert np.mean(other == u) < 1e-3
    # uniform: the lost fraction at p is p within 5 standard deviations, per edge
    for p in (0.1, 0.5):
        lost = np.mean(u < p)
        assert abs(lost - p) < 5 * np.sqrt(p * (1 - p) / steps.size)


# -- validation: one line naming the key -------------------------------------------------------
@pytest.mark.parametrize("section, message", [
    ("network: {delay: 0.015}", "network.delay: expected a multiple of simulation.dt=0.01"),
    ("network: {delay: -0.01}", "network.delay: expected a number >= 0"),
    ("network: {loss: 1.5}", "network.loss: expected a probability in [0, 1]"),
    ("network: {loss: .nan}", "network.loss: expected a finite number"),
    ("network: {period: 0.025}", "network.period: expected a multiple of simulation.dt"),
    ("network: {period: 0}", "network.period: expected a number > 0"),
    ("network: {period: 0.001}", "network.period: expected a multiple of simulation.dt"),
    ("network: {seed: -1}", "network.seed: expected an integer >= 0"),
    ("network: {jitter: 1}", "network.jitter: unknown key"),
    ("network: [1]", "network: expected a mapping"),
    ("network: {edges: {from: 1}}", "network.edges: expected a list"),
    ("network: {edges: [{from: 2, to: 1, loss: 0.1}]}",
     "network.edges[0]: the graph has no edge 2->1"),
    ("network: {edges: [{from: 1, to: 9, loss: 0.1}]}", "network.edges[0].to: expected an "
                                                         "integer <= 2"),
    ("network: {edges: [{to: 2, loss: 0.1}]}", "network.edges[0].from: missing"),
    ("network: {edges: [{from: 1, to: 2}]}", "network.edges[0]: expected delay and/or loss"),
    ("network: {edges: [{from: 1, to: 2, loss: 0.1}, {from: 1, to: 2, delay: 0.02}]}",
     "network.edges[1]: edge 1->2 is given twice"),
    ("network: {edges: [{from: 1, to: 2, delay: 0.005}]}",
     "network.edges[0].delay: expected a multiple of simulation.dt"),
    ("network: {edges: [{from: 1, to: 2, loss: -0.5}]}",
     "network.edges[0].loss: expected a number >= 0"),
])
def test_bad_network_sections_are_one_line_naming_the_key(section, message):
    with pytest.raises(ScenarioError) as info:
        loads_scenario(CHAIN + section + "\n")
    text = str(info.value)
    assert message in text and "\n" not in text


def test_a_valid_section_and_its_defaults():
    spec = loads_scenario(CHAIN + "network: {delay: 0.03, edges: [{from: 1, to: 2, loss: 1}]}\n"
                          ).network
    assert spec == NetworkSpec(delay=0.03, loss=0.0, period=None, seed=4,
                               edges=spec.edges)  # seed: simulation.seed
    assert spec.edge(1, 2) == (0.03, 1.0)
    assert loads_scenario(CHAIN).network is None
    assert loads_scenario(CHAIN + "network:\n").network == NetworkSpec(seed=4)
    # the tolerance of "a multiple of dt": 1e-9 relative, like t_final / dt
    assert loads_scenario(CHAIN + "network: {delay: 0.0300000000001}\n").network is not None


# -- the semantics, by hand --------------------------------------------------------------------
@pytest.mark.parametrize("D", [1, 3, 7])
def test_a_chain_with_delay_uses_nothing_for_its_first_D_steps(D):
    """Agent 2 of 1->2 with delay D dt: for k < D it has no sample of agent 1, so zeta_used_2
    is 0 and rho_2 stays at 0 (its observer is driven by zeta_used alone); from k = D on it
    uses y_1(t_{k-D}), age D. The delta verdict's zeta_2 is y_2(t_k) - y_1(t_k) all along."""
    scenario, result, sink = _run(CHAIN + f"network: {{delay: {D * 0.01}}}\n")
    y = sink.series("y")
    used, zeta = sink.series("zeta_used"), sink.series("zeta")
    age, rho = sink.series("sample_age"), sink.series("rho")
    steps = result.summary["steps"]
    assert np.all(used[:D, 1] == 0.0) and np.all(age[:D, 1, 0] == -1)
    assert np.all(rho[: D + 1, 1] == 0.0)
    assert rho[-1, 1] > 0  # it did adapt once the samples arrived
    k = np.arange(D, steps + 1)
    assert np.all(age[D:, 1, 0] == D)
    np.testing.assert_allclose(used[D:, 1], y[k, 1] - y[k - D, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(zeta[:, 1], y[:, 1] - y[:, 0], rtol=0, atol=1e-14)
    # agent 1 is a root: nothing to use, no slot (NaN), zeta 0
    assert np.all(np.isnan(age[:, 0])) and np.all(used[:, 0] == 0)


def test_period_holds_the_last_published_sample():
    """period 3 dt: agent 1 publishes at k = 0, 3, 6, ...; agent 2 holds the last one (age
    k mod 3) and never records a loss flag for the steps between (NaN)."""
    _, result, sink = _run(CHAIN + "network: {period: 0.03}\n")
    y, used = sink.series("y"), sink.series("zeta_used")
    age, lost = sink.series("sample_age")[:, 1, 0], sink.series("lost")[:, 1, 0]
    k = np.arange(result.summary["steps"] + 1)
    assert np.array_equal(age, k % 3)
    np.testing.assert_allclose(used[:, 1], y[:, 1] - y[k - k % 3, 0], rtol=0, atol=1e-14)
    assert np.array_equal(np.isnan(lost), k % 3 != 0) and np.all(lost[k % 3 == 0] == 0)


def test_loss_keeps_the_newest_sample_that_arrived():
    """loss 0.5, delay 2 dt, seed 11: the hand rule, step by step from the hash."""
    _, result, sink = _run(CHAIN + "network: {loss: 0.5, delay: 0.02, seed: 11}\n")
    age, lost = sink.series("sample_age")[:, 1, 0], sink.series("lost")[:, 1, 0]
    steps = result.summary["steps"]
    gone = loss_uniform(11, 1, 2, np.arange(steps + 1)) < 0.5
    assert np.array_equal(lost, gone.astype(float))
    assert 5 < gone.sum() < 25  # both branches occur in 31 samples
    newest = -1
    for k in range(steps + 1):
        if k - 2 >= 0 and not gone[k - 2]:
            newest = k - 2
        assert age[k] == (-1 if newest < 0 else k - newest), k


def test_an_ideal_network_section_changes_nothing():
    """delay 0, loss 0, period dt: bit for bit the run without a section, both protocols."""
    for path in (NONCOLLAB, COLLAB):
        text = open(path).read()
        _, plain, a = _run(text, t_final=0.5)
        _, ideal, b = _run(text + "network: {period: 0.01, edges: [{from: 1, to: 2, loss: 0}]}\n",
                           t_final=0.5)
        for name in ("y", "zeta", "zeta_norm", "rho"):
            assert np.array_equal(a.series(name), b.series(name)), name
        assert np.array_equal(b.series("zeta_used"), b.series("zeta"))
        assert plain.summary["rho_final"] == ideal.summary["rho_final"]


def test_the_loss_pattern_does_not_depend_on_how_agents_are_batched():
    """The hold of all N agents at once, one agent per batch, and groups of 7: the same used
    sums, in-degrees, ages and loss flags, bit for bit (a process hosts any subset)."""
    from deltasync_ros.graphs import in_neighbour_rows

    scenario = load_scenario("config/paper/noncollab_vicsek_n25.yaml")
    spec = NetworkSpec(delay=0.03, loss=0.3, period=0.02, seed=5)
    rows = [list(r) for r in in_neighbour_rows(scenario.build_graph())]
    N, steps = len(rows), 40
    width = max(len(r) for r in rows)
    rng = np.random.default_rng(0)
    fresh = rng.standard_normal((steps + 1, N, 2))

    def run(batches):
        holds = [NetworkHold(spec, ids, [rows[i - 1] for i in ids], {"y": 2}, 0.01, steps,
                             slots=width) for ids in batches]
        out = []
        for k in range(steps + 1):
            parts = []
            for ids, hold in zip(batches, holds, strict=True):
                # what a process sees: its agents' in-neighbours' samples, slot by slot
                index = np.array([[j - 1 for j, _ in rows[i - 1]] + [0] * (width - len(
                    rows[i - 1])) for i in ids])
                used = hold.step(k, {"y": fresh[k][index].reshape(-1, 2)},
                                 np.arange(index.size).reshape(index.shape))
                parts.append((used.sums["y"], used.degree, used.age, used.lost))
            out.append([np.concatenate([p[c] for p in parts]) for c in range(4)])
        return out

    everyone = run([list(range(1, N + 1))])
    for batches in ([[i] for i in range(1, N + 1)],
                    [list(range(s, min(s + 7, N + 1))) for s in range(1, N + 1, 7)]):
        for k, (want, got) in enumerate(zip(everyone, run(batches), strict=True)):
            for a, b in zip(want, got, strict=True):
                assert np.array_equal(a, b, equal_nan=True), k
    lost = np.stack([e[3] for e in everyone])
    assert 0 < np.nansum(lost) < np.count_nonzero(~np.isnan(lost))


def test_edge_overrides_apply_to_their_edge_only():
    text = open("config/paper/noncollab_vicsek_n25.yaml").read()
    scenario = loads_scenario(text + "network: {delay: 0.02, edges: [{from: 1, to: 2, delay: "
                                     "0.05, loss: 1.0}]}\n")
    graph = scenario.build_graph()
    pattern = loss_pattern(scenario.network, graph, 0.01, 10)
    from deltasync_ros.graphs import in_neighbour_rows

    rows = [list(r) for r in in_neighbour_rows(graph)]
    slot = [j for j, _ in rows[1]].index(1)
    assert np.all(pattern[:, 1, slot] == 1.0)  # loss 1: every sample of 1->2 lost
    others = np.ones(pattern.shape[1:], bool)
    others[1, slot] = False
    assert np.nansum(pattern[:, others]) == 0
    hold = NetworkHold(scenario.network, list(range(1, 26)), rows, {"y": 2}, 0.01, 10)
    assert hold.delay[1, slot] == 5 and set(hold.delay[hold.mask].tolist()) == {2, 5}


def test_the_time_rule_is_the_integer_rule_on_a_fixed_grid():
    """``usable`` / ``newest_usable_steps``, the rule for step times that are not k dt, gives
    exactly k - D on t_k = k dt (where the hold evaluates it in integers), and the first step
    at or after t_m + delay on an uneven grid."""
    dt = 0.01
    times = np.arange(2001) * dt
    for D in (0, 1, 3, 10, 50):
        for k in (0, 1, 2, 9, 10, 49, 50, 51, 777, 2000):
            assert newest_usable_steps(times, k, [D * dt])[0] == k - D if k >= D else True
            assert usable(times[max(k - D, 0)], times[k], D * dt) == (k >= D)
    uneven = np.array([0.0, 0.1, 0.15, 0.4, 0.45, 0.5, 1.0])
    # delay 0.3: the sample of t = 0.1 is usable from t = 0.4 (k = 3) on, not at t = 0.15
    assert newest_usable_steps(uneven, 2, [0.3])[0] == -1
    assert newest_usable_steps(uneven, 3, [0.3])[0] == 1
    assert newest_usable_steps(uneven, 6, [0.3, 0.0])[0] == 5
    assert newest_usable_steps(uneven, 6, [0.3, 0.0])[1] == 6


def test_the_continuous_engine_refuses_a_network_section():
    from deltasync_ros.run.continuous import run_continuous

    scenario = loads_scenario(CHAIN + "network: {delay: 0.01}\n")
    design = synthesize(scenario.model, scenario.protocol)
    with pytest.raises(InputError, match="--engine continuous: the scenario has a network"):
        run_continuous(scenario, design, t_final=0.1)


def test_the_bag_records_the_loss_pattern_and_inspect_checks_it(tmp_path):
    from deltasync_ros.bag import BagWriter, read_bag, rebuild_summary

    text = CHAIN + "network: {loss: 0.4, delay: 0.02, period: 0.02, seed: 2}\n"
    scenario = loads_scenario(text)
    design = synthesize(scenario.model, scenario.protocol)
    path = tmp_path / "run.mcap"
    sink = _Sink()

    class Both:
        def __init__(self, writer):
            self.writer = writer

        def sample(self, *a):
            sink.sample(*a)
            self.writer.sample(*a)

        def disturbance(self, *a):
            self.writer.disturbance(*a)

    writer = BagWriter.for_run(path, scenario, design, engine="lockstep")
    writer.close_with(run_lockstep(scenario, design, sink=Both(writer)))
    bag = read_bag(path)
    assert not bag.problems and bag.metadata["network_slots"] == "1"
    for name in ("zeta_used", "sample_age", "lost"):
        assert np.array_equal(bag.signals[name].values, sink.series(name), equal_nan=True)
    assert bag.signals["sample_age"].labels == ["age1"]
    report = rebuild_summary(bag)["network"]
    lost = sink.series("lost")
    assert report["samples"] == 16 and report["lost"] == int(np.nansum(lost)) > 0
    assert report["pattern_matches_seed"]
    flipped = lost.copy()
    flipped[2, 1, 0] = 1 - flipped[2, 1, 0]
    assert not loss_report(scenario.network, scenario.build_graph(), 0.01,
                           flipped)["pattern_matches_seed"]


def test_a_hold_beyond_the_memory_limit_is_refused_before_the_run():
    text = open("config/paper/noncollab_vicsek_n25.yaml").read().replace("t_final: 100.0",
                                                                         "t_final: 100000.0")
    with pytest.raises(ScenarioError, match=r"network.delay: 9000000 steps of delay on .* GB"):
        loads_scenario(text + "network: {delay: 90000}\n")
    # a delay beyond the horizon keeps no more than the horizon's samples
    assert loads_scenario(CHAIN + "network: {delay: 1000}\n").network.delay == 1000


def _value():
    from hypothesis import strategies as st

    return st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 10**30),
                     st.sampled_from([0, 0.01, 0.02, 0.05, 1, 0.5, "0.1", None, True, [0.1]]))


def test_any_network_section_loads_or_is_one_line():
    """Fuzzed sections: a valid one loads and runs its hold; any other is one ScenarioError
    line naming a network key (never another exception)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    edge = st.dictionaries(st.sampled_from(["from", "to", "delay", "loss", "x"]),
                           st.one_of(st.integers(0, 3), _value()), max_size=4)
    section = st.dictionaries(st.sampled_from(["delay", "loss", "period", "seed", "edges"]),
                              st.one_of(_value(), st.lists(edge, max_size=3)), max_size=5)

    @settings(max_examples=60, deadline=None, database=None)
    @given(section)
    def check(data):
        import yaml

        text = CHAIN + yaml.safe_dump({"network": data})
        try:
            scenario = loads_scenario(text)
        except ScenarioError as exc:
            message = str(exc)
            assert "\n" not in message and message.startswith("network"), message
            return
        spec = scenario.network
        assert 0 <= spec.loss <= 1 and spec.delay >= 0
        hold = NetworkHold(spec, [1, 2], [[], [(1, 1.0)]], {"y": 2}, 0.01, 5)
        for k in range(6):
            used = hold.step(k, {"y": np.full((2, 2), float(k))}, np.zeros((2, 1), np.int64))
            assert np.all((used.age[1] == -1) | (used.age[1] >= hold.delay[1]))

    check()


def test_the_hold_takes_the_newest_non_lost_of_several_new_samples():
    """Step times that are not k dt (an adaptive step) can make several samples usable at once:
    the hold takes the newest published, non-lost one among them. Brute force on an uneven
    grid through ``newest_usable_steps``, the rule such a clock plugs in."""
    rng = np.random.default_rng(3)
    times = np.concatenate([[0.0], np.cumsum(rng.choice([0.01, 0.02, 0.04], size=60))])
    spec = NetworkSpec(delay=0.0, loss=0.5, seed=21)

    class Uneven(NetworkHold):
        def newest_usable(self, k):
            return np.broadcast_to(newest_usable_steps(times, k, [0.1]), self.mask.shape)

    hold = Uneven(spec, [2], [[(1, 1.0)]], {"y": 1}, 0.01, 60)
    hold.keep = 61  # every sample kept (a clock with a shortest step sizes it)
    hold._lost = np.zeros((61, 1, 1), bool)
    gone = loss_uniform(21, 1, 2, np.arange(61)) < 0.5
    held = -1
    for k in range(61):
        used = hold.step(k, {"y": np.array([[float(k)]])}, np.zeros((1, 1), np.int64))
        newest = int(newest_usable_steps(times, k, [0.1])[0])
        usable_now = [m for m in range(newest + 1) if not gone[m]]
        if usable_now:
            held = max(held, usable_now[-1])
        assert used.age[0, 0] == (-1 if held < 0 else k - held), k
        if held >= 0:
            assert used.sums["y"][0, 0] == float(held)
