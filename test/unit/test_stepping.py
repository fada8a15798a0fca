"""The adaptive communication step (simulation.step: adaptive): the rule, its determinism, the
clock the supervisor runs on the same telemetry, and the bag that records dt_k."""

import numpy as np
import pytest
import yaml

from deltasync_ros.bag import BagWriter, read_bag, rebuild_summary
from deltasync_ros.cli.common import load_and_design
from deltasync_ros.errors import ScenarioError
from deltasync_ros.kernel import make_kernel
from deltasync_ros.run.lockstep import RunSetup, run_lockstep
from deltasync_ros.run.stepping import STEP_LAG, StepClock, own_spectral_radius
from deltasync_ros.run.wiring import Wiring
from deltasync_ros.scenario import loads_scenario

CIRCULANT = "config/paper/noncollab_circulant_n25.yaml"
COLLAB = "config/paper/collab_vicsek_n5.yaml"


def adaptive_text(path=CIRCULANT, n=6, **simulation):
    """The paper scenario on a small circulant with step: adaptive."""
    data = yaml.safe_load(open(path))
    if data["graph"]["kind"] == "circulant":
        data["graph"]["n"] = n
    sim = {"t_final": 1.0, "step": "adaptive", "seed": 1}
    sim.update(simulation)
    data["simulation"] = sim
    return yaml.safe_dump(data)


def scenario_and_design(text):
    from deltasync_ros.design import synthesize

    scenario = loads_scenario(text)
    return scenario, synthesize(scenario.model, scenario.protocol)


class Recorder:
    def __init__(self):
        self.t, self.dt, self.telemetry, self.outputs = [], [], [], []

    def sample(self, k, t, outputs, telemetry):
        self.t.append(t)
        self.outputs.append({name: np.array(v) for name, v in outputs.items()})
        self.telemetry.append({name: np.array(v) for name, v in telemetry.items()})

    def disturbance(self, k, times, w_nodes, dt=None):
        assert times[0] == self.t[-1]
        self.dt.append(dt)


def test_scenario_keys_and_defaults():
    sim = loads_scenario(adaptive_text()).simulation
    assert sim.step == "adaptive" and sim.dt == 0.01 and sim.tolerance == 0.0025
    assert sim.dt_min == 0.01 / 512  # dt_max / 512, a power-of-two fraction of dt_max
    odd = loads_scenario(adaptive_text(dt_max=0.02, dt_min=0.0003)).simulation
    assert odd.dt == 0.02 and odd.dt_min == 0.02 / 128  # 0.0003 rounded down to the grid
    fixed = yaml.safe_load(adaptive_text())
    fixed["simulation"]["step"] = "fixed"
    fixed["simulation"]["tolerance"] = 0.1
    with pytest.raises(ScenarioError, match="simulation.tolerance: only with step: adaptive"):
        loads_scenario(yaml.safe_dump(fixed))
    with pytest.raises(ScenarioError, match="simulation.dt_min: expected at most dt_max"):
        loads_scenario(adaptive_text(dt_min=0.1))
    with pytest.raises(ScenarioError, match="simulation.step: expected one of fixed, adaptive"):
        loads_scenario(adaptive_text(step="variable"))


def test_spectral_radius_is_that_of_the_frozen_gain_loop():
    scenario, design = load_and_design(CIRCULANT, "test")
    kernel = make_kernel(design)
    # at rho = 0 the loop is the plant with the observer: A's spectrum and A11 + H1 C1's
    A = scenario.model.A
    open_loop = max(abs(np.linalg.eigvals(A)).max(),
                    abs(np.linalg.eigvals(design.A11 + design.H1 @ design.C1)).max())
    assert own_spectral_radius(kernel, 0.0, 2.0) == pytest.approx(open_loop, rel=1e-12)
    # high gain: the radius grows linearly in rho d_i (it depends on the product only)
    r1, r2 = own_spectral_radius(kernel, 50.0, 2.0), own_spectral_radius(kernel, 100.0, 2.0)
    assert r2 / r1 == pytest.approx(2.0, rel=0.05)
    assert own_spectral_radius(kernel, 100.0, 1.0) == pytest.approx(r1, rel=1e-9)


@pytest.fixture(scope="module")
def circulant_run():
    scenario, design = scenario_and_design(adaptive_text(tolerance=0.002))
    recorder = Recorder()
    result = run_lockstep(scenario, design, sink=recorder)
    assert result.failure is None
    return scenario, design, result, recorder


def test_the_step_follows_the_run_and_lands_on_the_horizon(circulant_run):
    scenario, _, result, rec = circulant_run
    sim, t, dt = scenario.simulation, np.array(rec.t), np.array(rec.dt)
    assert t[-1] == 1.0 and len(t) == len(dt) + 1 == result.summary["steps"] + 1
    assert np.all(dt[:STEP_LAG + 1] == sim.dt_min)  # no telemetry yet: dt_min
    assert len(set(dt)) >= 4  # it varies
    ticks = np.rint(t / sim.dt_min).astype(int)
    assert np.array_equal(ticks * sim.dt_min, t)  # every t_k on the grid, from its tick
    spans = np.diff(ticks)
    assert np.array_equal(spans * sim.dt_min, dt)
    assert np.all(spans[1:] <= 2 * spans[:-1])  # at most doubled from one step to the next
    assert np.all(ticks[:-1] % spans == 0)  # a step of 2^j ticks starts on its own grid
    s = result.summary
    assert s["step"] == "adaptive" and s["dt_min_used"] == dt.min()
    assert s["dt_max_used"] == dt.max() and s["t_reached"] == 1.0
    assert sum(s["dt_limited_by"].values()) == len(dt) - (STEP_LAG + 1)


def test_the_rule_is_deterministic_and_the_supervisor_gets_the_same_steps(circulant_run):
    """Rerun: the same bits. A StepClock fed only the telemetry and outputs, as the supervisor
    is (it forms the neighbour sums itself), plans the same dt_k."""
    scenario, design, result, rec = circulant_run
    again = Recorder()
    second = run_lockstep(scenario, design, sink=again)
    assert again.t == rec.t and again.dt == rec.dt
    assert second.summary["rho_final"] == result.summary["rho_final"]
    for a, b in zip(rec.telemetry, again.telemetry, strict=True):
        assert all(np.array_equal(a[name], b[name]) for name in a)
    kernel = make_kernel(design, rho0=scenario.protocol.rho0)
    wiring = Wiring.from_graph(scenario.build_graph())
    clock = StepClock(scenario.simulation, kernel, wiring.degree, delta=design.delta)
    clock.plan(STEP_LAG - 1)
    for k, (telemetry, outputs) in enumerate(zip(rec.telemetry, rec.outputs, strict=True)):
        assert clock.t(k) == rec.t[k]
        clock.observe(k, telemetry, wiring.sums(outputs))
        clock.plan(k + STEP_LAG)
        if not clock.is_last(k):
            assert clock.dt(k) == rec.dt[k]
    assert clock.is_last(len(rec.t) - 1)


def test_the_summary_says_when_dt_min_held_the_step_back(monkeypatch):
    """dt_min close to dt_max on a run whose hold error wants smaller steps: the rule is cut at
    dt_min, the summary counts it and says by how much (dt_min over the accuracy bound, and how
    many of those steps were above the stability bound, as recomputed here from the bounds the
    clock planned with), and the human summary says the tolerance was not met."""
    from deltasync_ros.cli.simulate import human_summary

    planned = []
    pop = dict.pop

    class Bounds(dict):
        def pop(self, key, *default):
            value = pop(self, key, *default)
            planned.append(value)
            return value

    original = StepClock.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self.bounds = Bounds()

    monkeypatch.setattr(StepClock, "__init__", init)
    scenario, design = scenario_and_design(adaptive_text(t_final=0.5, dt_min=0.005))
    s = run_lockstep(scenario, design, keep_trajectory=False).summary
    assert s["dt_limited_by"]["dt_min"] > 0 and s["dt_min_used"] == 0.005
    held = [(acc, stab) for acc, stab in planned if min(acc, stab) < 0.005]
    excess = [0.005 / acc for acc, _ in held]
    assert len(excess) == s["dt_limited_by"]["dt_min"]
    assert s["dt_min_excess"] == {"max": max(excess), "mean": sum(excess) / len(excess),
                                  "stability": sum(stab < 0.005 for _, stab in held)}
    assert s["dt_min_excess"]["max"] >= s["dt_min_excess"]["mean"] > 1.0
    text = human_summary(s, scenario.name)
    assert f"held at dt_min on {s['dt_limited_by']['dt_min']} of" in text
    assert f"hold error up to {s['dt_min_excess']['max']:.3g} times the tolerance" in text
    assert "lower simulation.dt_min" in text
    scenario, design = scenario_and_design(adaptive_text(t_final=0.5))
    s = run_lockstep(scenario, design, keep_trajectory=False).summary
    assert s["dt_limited_by"]["dt_min"] == 0 and s["dt_min_excess"] is None
    assert "held at dt_min" not in human_summary(s, scenario.name)


def test_a_fixed_step_is_unchanged():
    """step: fixed keeps t_k = k dt and the summary keys (no step fields)."""
    scenario, design = load_and_design("config/paper/noncollab_vicsek_n5.yaml", "test")
    run = RunSetup.build(scenario, design, 0.1)
    assert not run.clock.adaptive and run.clock.t(7) == 7 * 0.01 and run.steps == 10
    summary = run_lockstep(scenario, design, t_final=0.1, keep_trajectory=False).summary
    assert "step" not in summary and summary["steps"] == 10


def test_the_bag_records_dt_k_and_inspect_reads_it_back(circulant_run, tmp_path):
    scenario, design, result, rec = circulant_run
    path = tmp_path / "adaptive.mcap"
    writer = BagWriter.for_run(path, scenario, design, engine="lockstep")
    run = run_lockstep(scenario, design, sink=writer, keep_trajectory=False)
    writer.close_with(run)
    bag = read_bag(path)
    assert bag.finished and not bag.problems, bag.problems
    assert bag.metadata["step"] == "adaptive" and float(bag.metadata["dt_max"]) == 0.01
    assert bag.complete_step == run.summary["steps"]
    assert np.array_equal(bag.step_times, rec.t) and list(bag.step_sizes) == rec.dt
    assert np.array_equal(bag.signals["rho"].t, rec.t)
    rebuilt = rebuild_summary(bag)
    for key in ("coherent_after", "max_zeta_tail", "coherent", "rho_final", "gains_settled",
                "dt_min_used", "dt_max_used", "t_reached", "steps"):
        assert rebuilt[key] == run.summary[key], key


def test_collaborative_adaptive_run_is_deterministic():
    scenario, design = scenario_and_design(adaptive_text(COLLAB, t_final=0.5, tolerance=0.005))
    a, b = Recorder(), Recorder()
    first = run_lockstep(scenario, design, sink=a, keep_trajectory=False)
    run_lockstep(scenario, design, sink=b, keep_trajectory=False)
    assert first.failure is None and a.t[-1] == 0.5 and a.dt == b.dt and len(set(a.dt)) >= 3
    assert first.summary["alpha_final"] is not None


def test_tail_window_and_coherent_after_use_the_step_times():
    """The tail is t_k >= 0.8 t_final on the tick grid; coherent_after is the time of the
    sample after the last violation, not (k + 1) dt."""
    from deltasync_ros.run.summary import SummaryAccumulator

    acc = SummaryAccumulator(n_agents=1, protocol="noncollaborative", steps=100, dt=0.01,
                             d=0.1, delta=1.0)
    samples = [(0, 2.0), (40, 2.0), (60, 0.5), (80, 3.0), (96, 0.5), (100, 0.5)]  # ticks
    for k, (tick, zeta) in enumerate(samples):
        acc.update(k, {"zeta_norm": np.array([zeta]), "rho": np.array([1.0])}, t=tick * 0.01,
                   tick=tick)
    s = acc.summary(rho_final=[1.0], alpha_final=None, t_final=1.0, wall_s=1.0)
    assert s["max_zeta_tail"] == 3.0  # tick 80 is in the tail
    assert s["coherent_after"] == 0.96 and not s["coherent"]


@pytest.mark.parametrize("step", ["fixed", "adaptive"])
def test_the_supervisor_builds_the_graph_only_for_the_adaptive_clock(monkeypatch, step):
    """The supervisor's start-up builds the graph (O(N + edges)) only when its clock needs the
    in-degrees; a fixed step's clock is the same without it (t_k, the last step)."""
    from deltasync_ros.ros.supervisor_node import run_clock

    scenario, design = scenario_and_design(adaptive_text(step=step, dt=0.01))
    kernel = make_kernel(design, rho0=scenario.protocol.rho0)
    wiring = Wiring.from_graph(scenario.build_graph())
    built = []
    original = type(scenario).build_graph
    monkeypatch.setattr(type(scenario), "build_graph",
                        lambda self: built.append(1) or original(self))
    steps = 100
    clock, kept = run_clock(scenario, design, kernel, steps)
    reference = StepClock(scenario.simulation, kernel, wiring.degree, delta=design.delta,
                          t_final=steps * scenario.simulation.dt)
    assert clock.adaptive == reference.adaptive == (step == "adaptive")
    if step == "fixed":
        assert built == [] and kept is None
        # what needs it later (the real-time supervisor's true zeta) builds it once, on use
        from types import SimpleNamespace

        from deltasync_ros.ros.supervisor_node import SupervisorNode

        sup = SimpleNamespace(_wiring=kept, scenario=scenario)
        first = SupervisorNode.wiring.fget(sup)
        assert SupervisorNode.wiring.fget(sup) is first and built == [1]
        assert np.array_equal(first.degree, wiring.degree)
        assert [clock.t(k) for k in range(steps + 1)] == [reference.t(k)
                                                          for k in range(steps + 1)]
        assert [k for k in range(steps + 2) if clock.is_last(k)] == [
            k for k in range(steps + 2) if reference.is_last(k)]
    else:
        assert built == [1] and np.array_equal(kept.degree, wiring.degree)
        assert np.array_equal(clock.degree, reference.degree)
