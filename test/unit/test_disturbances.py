"""Unit tests of deltasync_ros.disturbances: formulas, bounds, determinism and errors.

The key property is that ``sample_all(t)`` equals the stacked ``sample(i, t)`` bit for bit,
since the simulator and the per-agent nodes must see the same disturbance.
"""

import math

import numpy as np
import pytest

from deltasync_ros.disturbances import KINDS, RANDOM_TERMS, build_disturbance
from deltasync_ros.errors import DisturbanceError

TABLE = "t,agent,w1,w2\n0,0,0,10\n2,0,2,30\n1,2,5,5\n3,2,7,9\n"

SPECS = {
    "chirp": {"kind": "chirp"},
    "sawtooth": {"kind": "sawtooth"},
    "zero": {"kind": "zero"},
    "constant": {"kind": "constant", "value": [0.5, -1.0]},
    "sinusoid": {"kind": "sinusoid", "amplitude": 2.0, "frequency": 0.7, "phase_step": 0.3},
    "random": {"kind": "random", "amplitude": 0.4, "bandwidth": 3.0, "seed": 7},
    "table": {"kind": "table", "file": "w.csv"},
}


@pytest.fixture
def table_dir(tmp_path):
    (tmp_path / "w.csv").write_text(TABLE)
    return tmp_path


def _build(name, n_agents=6, q=2, base_dir=None):
    return build_disturbance(SPECS[name], n_agents, q, base_dir=base_dir)


def test_kinds():
    assert set(KINDS) == set(SPECS)


@pytest.mark.parametrize(
    ("agent", "t", "expected"),
    [
        (1, 0.0, 0.0),
        (1, 10.0, math.sin(2.0)),  # 0.1*1*10 + 0.01*100 = 2
        (2, 1.5, math.sin(0.3225)),  # 0.3 + 0.0225
        (5, 2.0, math.sin(1.04)),  # 1.0 + 0.04
        (3, -4.0, math.sin(-1.2 + 0.16)),
    ],
)
def test_chirp_values(agent, t, expected):
    disturbance = build_disturbance({"kind": "chirp"}, 5, 3)
    value = disturbance.sample(agent, t)
    assert value.shape == (3,)
    np.testing.assert_allclose(value, [expected] * 3, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize(
    ("agent", "t", "expected"),
    [
        (1, 0.25, 0.25),
        (2, 0.4, -0.2),  # 0.8 - 1
        (4, 1.1, 0.4),  # 4.4 - 4
        (3, 0.5, -0.5),  # 1.5 rounds to 2 (half to even)
        (1, 2.5, 0.5),  # 2.5 rounds to 2 (half to even)
        (2, 0.25, 0.5),  # 0.5 rounds to 0 (half to even)
        (1, -0.75, 0.25),  # -0.75 - (-1)
    ],
)
def test_sawtooth_values(agent, t, expected):
    disturbance = build_disturbance({"kind": "sawtooth"}, 4, 1)
    assert disturbance.sample(agent, t) == pytest.approx([expected], abs=1e-15)


def test_zero_constant_and_sinusoid_values():
    assert np.array_equal(_build("zero").sample_all(3.0), np.zeros((6, 2)))
    assert np.array_equal(_build("constant").sample(4, 9.0), [0.5, -1.0])
    assert np.array_equal(
        build_disturbance({"kind": "constant", "value": 2}, 3, 2).sample(1, 0.0), [2.0, 2.0]
    )
    sinusoid = _build("sinusoid")
    for agent, t in [(1, 0.0), (1, 1.0), (4, 2.5)]:
        expected = 2.0 * math.sin(0.7 * t + 0.3 * (agent - 1))
        assert sinusoid.sample(agent, t) == pytest.approx([expected] * 2, abs=1e-14)
    per_component = build_disturbance(
        {"kind": "sinusoid", "amplitude": [1.0, 3.0], "frequency": [1.0, 2.0], "phase": 0.5},
        2,
        2,
    )
    expected = [math.sin(1.0 + 0.5), 3.0 * math.sin(2.0 + 0.5)]
    assert per_component.sample(2, 1.0) == pytest.approx(expected, abs=1e-14)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_shapes_and_sample_all_equals_stacked_samples(name, table_dir):
    disturbance = _build(name, base_dir=table_dir)
    times = [0.0, -0.0, 0.1, 1.0, 1.7, 2.5, -3.25, 47.123, 1e4]
    for t in times:
        all_agents = disturbance.sample_all(t)
        assert all_agents.shape == (6, 2) and all_agents.dtype == np.float64
        stacked = np.stack([disturbance.sample(i, t) for i in range(1, 7)])
        assert np.array_equal(all_agents, stacked)
        assert np.array_equal(all_agents.view(np.uint64), stacked.view(np.uint64))  # bits
    grid = np.asarray(times)
    for agent in (1, 6):
        batch = disturbance.sample(agent, grid)
        assert batch.shape == (len(times), 2)
        assert np.array_equal(batch, np.stack([disturbance.sample(agent, t) for t in times]))
    # The returned arrays are copies: modifying one does not change later samples.
    first = disturbance.sample_all(1.0)
    first[:] = 123.0
    assert not np.array_equal(disturbance.sample_all(1.0), first)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_describe_is_one_line(name, table_dir):
    text = _build(name, base_dir=table_dir).describe()
    assert text.startswith(name) and "\n" not in text


def test_random_is_bounded_and_smooth():
    amplitude, bandwidth = 0.4, 3.0
    disturbance = build_disturbance(
        {"kind": "random", "amplitude": amplitude, "bandwidth": bandwidth, "seed": 11}, 5, 2
    )
    grid = np.linspace(0.0, 2000.0, 40_001)
    for agent in (1, 5):
        values = disturbance.sample(agent, grid)
        assert np.all(np.abs(values) <= amplitude)
        assert np.abs(values).max() > 0.3 * amplitude  # not trivially small
        # |dw/dt| <= amplitude * bandwidth
        slope = np.abs(np.diff(values, axis=0)) / (grid[1] - grid[0])
        assert slope.max() <= amplitude * bandwidth * (1 + 1e-6)
    assert RANDOM_TERMS >= 16


def test_random_is_deterministic_and_seeded():
    spec = {"kind": "random", "amplitude": 1.0, "bandwidth": 2.0, "seed": 3}
    grid = np.linspace(-5.0, 50.0, 1001)
    first = build_disturbance(spec, 4, 2)
    again = build_disturbance(dict(spec), 4, 2)
    assert np.array_equal(first.sample(2, grid), again.sample(2, grid))
    assert np.array_equal(first.sample(2, grid), first.sample(2, grid))  # across calls
    # Deterministic per (seed, agent, component): independent of N and q.
    larger = build_disturbance(spec, 25, 3)
    assert np.array_equal(first.sample(2, grid), larger.sample(2, grid)[:, :2])
    other_seed = build_disturbance({**spec, "seed": 4}, 4, 2)
    assert not np.allclose(first.sample(2, grid), other_seed.sample(2, grid))
    values = first.sample(2, grid)
    assert not np.allclose(values[:, 0], values[:, 1])  # components differ
    assert not np.allclose(values, first.sample(3, grid))  # agents differ


def test_table_interpolation(table_dir):
    disturbance = build_disturbance(SPECS["table"], 3, 2, base_dir=table_dir)
    # Agents 1 and 3 use the all-agent rows (agent 0), agent 2 its own rows.
    assert np.array_equal(disturbance.sample(1, 1.0), [1.0, 20.0])
    assert np.array_equal(disturbance.sample(3, 0.5), [0.5, 15.0])
    assert np.array_equal(disturbance.sample(1, -1.0), [0.0, 10.0])  # held before
    assert np.array_equal(disturbance.sample(1, 9.0), [2.0, 30.0])  # held after
    assert np.array_equal(disturbance.sample(2, 2.0), [6.0, 7.0])
    assert np.array_equal(disturbance.sample(2, 0.0), [5.0, 5.0])
    assert np.array_equal(disturbance.sample(2, 4.0), [7.0, 9.0])
    np.testing.assert_array_equal(
        disturbance.sample_all(1.5), [[1.5, 25.0], [5.5, 6.0], [1.5, 25.0]]
    )
    absolute = build_disturbance({"kind": "table", "file": str(table_dir / "w.csv")}, 3, 2)
    assert np.array_equal(absolute.sample_all(0.7), disturbance.sample_all(0.7))


def test_table_empty_agent_field_means_all_agents(tmp_path):
    (tmp_path / "w.csv").write_text("t, agent, w1\n0,,1\n1,,3\n\n")
    disturbance = build_disturbance({"kind": "table", "file": "w.csv"}, 2, 1, base_dir=tmp_path)
    assert np.array_equal(disturbance.sample_all(0.5), [[2.0], [2.0]])


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ({"kind": "gauss"}, "disturbance.kind: unknown kind 'gauss'; expected one of chirp"),
        ({}, "disturbance.kind: missing"),
        ({"kind": "constant"}, "disturbance.value: missing"),
        ({"kind": "constant", "value": [1.0, 2.0, 3.0]}, "disturbance.value: expected a number"),
        ({"kind": "constant", "value": "1"}, "disturbance.value: expected a finite number"),
        ({"kind": "constant", "value": [1.0, float("nan")]}, "disturbance.value: expected a"),
        ({"kind": "sinusoid", "frequency": 1.0}, "disturbance.amplitude: missing"),
        ({"kind": "sinusoid", "amplitude": 1.0}, "disturbance.frequency: missing"),
        ({"kind": "sinusoid", "amplitude": -1.0, "frequency": 1.0}, "disturbance.amplitude: exp"),
        ({"kind": "sinusoid", "amplitude": 1.0, "frequency": float("inf")},
         "disturbance.frequency: expected a finite number"),
        ({"kind": "sinusoid", "amplitude": 1.0, "frequency": 1.0, "phase": True},
         "disturbance.phase: expected a finite number"),
        ({"kind": "random", "amplitude": 1.0, "bandwidth": 1.0}, "disturbance.seed: expected an"),
        ({"kind": "random", "amplitude": 1.0, "bandwidth": 1.0, "seed": -1}, "disturbance.seed"),
        ({"kind": "random", "amplitude": 1.0, "bandwidth": 1.0, "seed": 1.5}, "disturbance.seed"),
        ({"kind": "random", "amplitude": 1.0, "bandwidth": 0.0, "seed": 1},
         "disturbance.bandwidth: expected a number > 0"),
        ({"kind": "random", "bandwidth": 1.0, "seed": 1}, "disturbance.amplitude: missing"),
        ({"kind": "table"}, "disturbance.file: expected a CSV file path, missing"),
        ({"kind": "table", "file": "absent.csv"}, "disturbance.file: no such file"),
    ],
)
def test_build_errors(spec, message, tmp_path):
    with pytest.raises(DisturbanceError) as caught:
        build_disturbance(spec, 4, 2, base_dir=tmp_path)
    text = str(caught.value)
    assert text.startswith(message), text
    assert "\n" not in text
    assert isinstance(caught.value, ValueError)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("time,agent,w1,w2\n0,0,1,1\n", "header 'time,agent,w1,w2'; expected 't,agent,w1,w2'"),
        ("t,agent,w1\n0,0,1\n", "header 't,agent,w1'; expected 't,agent,w1,w2'"),
        ("t,agent,w1,w2\n", "no data rows"),
        ("t,agent,w1,w2\n0,0,1\n", "line 2: 3 fields; expected 4"),
        ("t,agent,w1,w2\n0,0,1,x\n", "line 2: ['0', '0', '1', 'x'] has a non-numeric"),
        ("t,agent,w1,w2\n0,0,1,nan\n", "line 2: non-finite value"),
        ("t,agent,w1,w2\n0,0,1,1\n1,0,1,inf\n", "line 3: non-finite value"),
        ("t,agent,w1,w2\n0,0,1,1\n1,0,1,1\n1,0,2,2\n", "line 4: t=1.0 for agent 0 does not"),
        ("t,agent,w1,w2\n0,0,1,1\n2,1,0,0\n1,1,0,0\n", "line 4: t=1.0 for agent 1 does not"),
        ("t,agent,w1,w2\n0,5,1,1\n", "line 2: agent 5 out of range 0..4"),
        ("t,agent,w1,w2\n0,a,1,1\n", "line 2: agent 'a'; expected an integer in 0..4"),
        ("t,agent,w1,w2\n0,1,1,1\n0,2,1,1\n", "no rows for agent 3 and no rows for all agents"),
    ],
)
def test_table_errors(content, message, tmp_path):
    (tmp_path / "w.csv").write_text(content)
    with pytest.raises(DisturbanceError) as caught:
        build_disturbance({"kind": "table", "file": "w.csv"}, 4, 2, base_dir=tmp_path)
    text = str(caught.value)
    assert text.startswith("disturbance.file: "), text
    assert message in text, text
    assert "\n" not in text


def test_sample_errors():
    disturbance = build_disturbance({"kind": "chirp"}, 3, 1)
    with pytest.raises(DisturbanceError, match=r"agent 0 out of range 1\.\.3"):
        disturbance.sample(0, 1.0)
    with pytest.raises(DisturbanceError, match=r"agent 4 out of range"):
        disturbance.sample(4, np.array([1.0]))
    with pytest.raises(DisturbanceError, match=r"t=nan is not finite"):
        disturbance.sample(1, float("nan"))
    with pytest.raises(DisturbanceError, match=r"t=inf is not finite"):
        disturbance.sample_all(float("inf"))
    with pytest.raises(DisturbanceError, match=r"non-finite sample nan for agent 1 at t=1e\+200"):
        disturbance.sample_all(1e200)  # 0.01 t^2 overflows
    with pytest.raises(DisturbanceError, match=r"sample_all takes a scalar t"):
        disturbance.sample_all(np.array([1.0, 2.0]))
    with pytest.raises(DisturbanceError, match=r"disturbance: n_agents must be an integer >= 1"):
        build_disturbance({"kind": "zero"}, 0, 1)
    with pytest.raises(DisturbanceError, match=r"disturbance: q must be an integer >= 1"):
        build_disturbance({"kind": "zero"}, 2, 0)


NODE_SPECS = [
    {"kind": "chirp"},
    {"kind": "sawtooth"},
    {"kind": "random", "amplitude": 0.5, "bandwidth": 3.0, "seed": 4},
    {"kind": "sinusoid", "amplitude": 1.0, "frequency": 2.0},
]


@pytest.mark.parametrize("spec", NODE_SPECS)
def test_sample_nodes_equals_sample_all_bit_for_bit(spec):
    from deltasync_ros.kernel import step_times

    dist = build_disturbance(spec, 7, 2)
    for k in (0, 1, 999, 123456):
        times = step_times(k, 0.01, 2)
        nodes = dist.sample_nodes(times)
        assert nodes.shape == (7, 5, 2)
        for j, t in enumerate(times):
            assert np.array_equal(nodes[:, j], dist.sample_all(float(t)))
