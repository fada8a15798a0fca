"""The shared step function: the boxed equations, batch exactness, determinism."""

import numpy as np
import pytest

from deltasync_ros.cli.common import load_and_design
from deltasync_ros.kernel import (
    AgentState,
    in_degree,
    make_kernel,
    step_times,
    weighted_sum,
)
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.run.wiring import Wiring

NONCOLLAB = "config/paper/noncollab_vicsek_n25.yaml"
COLLAB = "config/paper/collab_vicsek_n25.yaml"


def _naive_noncollab(design, x, xi1, rho, zeta, w):
    """(agent-g-noise) with (protocol), transcribed literally with plain numpy."""
    Tz = design.T @ zeta
    p1 = design.p1
    z1, z2 = Tz[:p1], Tz[p1:]
    xi_hat = np.concatenate([xi1, z2])
    level = xi_hat @ design.P @ xi_hat
    rho_dot = xi_hat @ design.PBBtP @ xi_hat if level >= design.d else 0.0
    u = -rho * design.BtP @ xi_hat
    xi1_dot = design.A11 @ xi1 + design.A12 @ z2 + design.H1 @ (design.C1 @ xi1 - z1)
    M = design.model
    return M.A @ x + M.B @ u + M.E @ w, xi1_dot, rho_dot


def _naive_collab(design, solver, x, xhat, rho, alpha, zeta, zeta_tilde, w):
    """(protocol2.1)-(protocol2.4) with P_alpha at the given alpha."""
    M = design.model
    P = solver.cold(alpha)
    u = -alpha * M.B.T @ P @ (xhat + zeta_tilde)
    e = M.C @ zeta_tilde - zeta
    xhat_dot = M.A @ xhat + M.B @ u - rho * design.Q @ M.C.T @ e
    rho_dot = e @ e if e @ e >= design.d else 0.0
    c = M.C @ zeta_tilde
    cc = c @ c
    alpha_dot = 1.0 if cc >= 1 else (cc if cc >= design.d else 0.0)
    return M.A @ x + M.B @ u + M.E @ w, xhat_dot, rho_dot, alpha_dot


def test_noncollaborative_rhs_is_the_box():
    scenario, design = load_and_design(NONCOLLAB, "test")
    kernel = make_kernel(design)
    rng = np.random.default_rng(3)
    k = 7
    state = kernel.initial_state(rng.standard_normal((k, design.model.n)))
    state.Z[kernel.layout["xi1"]] = rng.standard_normal((design.n1, k))
    state.Z[kernel.rho_row] = rng.uniform(0, 3, k)
    degree = rng.integers(0, 3, k).astype(float)
    sums = {"y": rng.standard_normal((k, design.model.p))}
    w = rng.standard_normal((k, design.model.q))
    state.Z[kernel.layout["xi1"], 0] = 0.01  # agent 1 near consensus: below d, rho_1' = 0
    degree[0], sums["y"][0] = 0.0, 0.0
    rates = kernel.derivatives(state, degree, sums, w)
    for i in range(k):
        x = state.Z[:4, i]
        zeta = degree[i] * (design.model.C @ x) - sums["y"][i]
        want = _naive_noncollab(design, x, state.Z[4:7, i], state.Z[7, i], zeta, w[i])
        assert np.allclose(rates[:4, i], want[0], rtol=1e-12, atol=1e-12)
        assert np.allclose(rates[4:7, i], want[1], rtol=1e-12, atol=1e-12)
        assert rates[7, i] == pytest.approx(want[2], rel=1e-12, abs=1e-14)
    assert np.any(rates[7] > 0) and np.any(rates[7] == 0)  # both branches of rho_i'


def test_collaborative_rhs_is_the_box_with_the_box_sign():
    """(protocol2.1) uses C zeta~ - zeta; the printed (protocol-example2) has a + (a typo)."""
    scenario, design = load_and_design(COLLAB, "test")
    kernel = make_kernel(design)
    rng = np.random.default_rng(4)
    k, n = 6, design.model.n
    state = kernel.initial_state(rng.standard_normal((k, n)))
    state.Z[kernel.layout["xhat"]] = rng.standard_normal((n, k))
    state.Z[kernel.rho_row] = rng.uniform(0, 3, k)
    state.Z[kernel.alpha_row] = rng.uniform(0.5, 4, k)
    state = kernel.prepare(state)
    degree = rng.integers(0, 3, k).astype(float)
    sums = {"y": 0.3 * rng.standard_normal((k, 1)), "xhat": 0.3 * rng.standard_normal((k, n))}
    w = rng.standard_normal((k, design.model.q))
    rates = kernel.derivatives(state, degree, sums, w)
    for i in range(k):
        x, xhat = state.Z[:n, i], state.Z[n : 2 * n, i]
        zeta = degree[i] * (design.model.C @ x) - sums["y"][i]
        zeta_tilde = degree[i] * xhat - sums["xhat"][i]
        want = _naive_collab(
            design,
            kernel.solver,
            x,
            xhat,
            state.Z[2 * n, i],
            state.Z[2 * n + 1, i],
            zeta,
            zeta_tilde,
            w[i],
        )
        assert np.allclose(rates[:n, i], want[0], rtol=1e-9, atol=1e-11)
        assert np.allclose(rates[n : 2 * n, i], want[1], rtol=1e-9, atol=1e-11)
        assert rates[2 * n, i] == pytest.approx(want[2], rel=1e-12, abs=1e-14)
        assert rates[2 * n + 1, i] == pytest.approx(want[3], rel=1e-12, abs=1e-14)


def _rate_sums(kernel, wiring, state):
    return None if kernel.hold == "zero" else wiring.sums(kernel.output_rates(state))


def _step_all(kernel, wiring, state, w_nodes, dt, substeps):
    outputs = kernel.outputs(state)
    sums = wiring.sums(outputs)
    return kernel.step(state, wiring.degree, sums, w_nodes, dt, substeps,
                       _rate_sums(kernel, wiring, state))


def _own_row_sums(kernel, row, values, name):
    """sum_j a_ij v_j from agent i's own row only (values: the agents' outputs or rates)."""
    weights = np.array([[a for _, a in row]]) if row else np.zeros((1, 0))
    if not row:
        return np.zeros((1, kernel.dims[name]))
    samples = np.array([[values[j - 1][name][0] for j, _ in row]]).reshape(1, len(row), -1)
    return weighted_sum(weights, samples)


@pytest.mark.parametrize("hold", ["zero", "first"])
@pytest.mark.parametrize(
    "path",
    [
        NONCOLLAB,
        COLLAB,
        "config/paper/noncollab_disconnected_n24.yaml",
        "config/paper/collab_circulant_n25.yaml",
    ],
)
def test_batch_of_all_agents_equals_each_agent_alone(path, hold):
    """The reference engine's batched step is bit-identical to N single-agent steps."""
    scenario, design = load_and_design(path, "test")
    kernel = make_kernel(design, hold=hold)
    graph = scenario.build_graph()
    wiring = Wiring.from_graph(graph)
    disturbance = scenario.build_disturbance()
    dt, substeps = 0.05, 2
    batch = kernel.initial_state(scenario.initial_states())
    singles = [
        kernel.initial_state(scenario.initial_states()[i : i + 1])
        for i in range(scenario.n_agents)
    ]
    for k in range(12):
        times = step_times(k, dt, substeps)
        w_nodes = np.stack([disturbance.sample_all(t) for t in times], axis=1)
        outputs = [kernel.outputs(s) for s in singles]
        rates = [kernel.output_rates(s) for s in singles]
        new = []
        for i, single in enumerate(singles):
            row = wiring.rows[i]  # the agent's own row only
            weights = np.array([[a for _, a in row]]) if row else np.zeros((1, 0))
            sums = {name: _own_row_sums(kernel, row, outputs, name) for name in kernel.exchanged}
            rate_sums = None if hold == "zero" else {
                name: _own_row_sums(kernel, row, rates, name) for name in kernel.exchanged}
            degree = in_degree(weights) if row else np.zeros(1)
            new.append(kernel.step(single, degree, sums, w_nodes[i : i + 1], dt, substeps,
                                   rate_sums))
        singles = new
        batch = _step_all(kernel, wiring, batch, w_nodes, dt, substeps)
        stacked = np.concatenate([s.Z for s in singles], axis=1)
        assert np.array_equal(stacked, batch.Z), f"step {k}"
        for name, value in kernel.output_rates(batch).items():
            alone = np.concatenate([kernel.output_rates(s)[name] for s in singles])
            assert np.array_equal(alone, value), f"step {k}: {name} rates"
            assert (hold == "first") == bool(np.any(value != 0.0))
    if design.kind == "collaborative":
        assert np.any(batch.Z[kernel.alpha_row] > design.alpha0)  # gains were refreshed


def test_weighted_sum_mask_equals_unpadded():
    rng = np.random.default_rng(1)
    weights = rng.uniform(0.5, 2, (1, 3))
    samples = rng.standard_normal((1, 3, 2))
    padded_w = np.concatenate([weights, np.zeros((1, 2))], axis=1)
    padded_s = np.concatenate([samples, rng.standard_normal((1, 2, 2))], axis=1)
    mask = np.array([[True, True, True, False, False]])
    assert np.array_equal(weighted_sum(weights, samples), weighted_sum(padded_w, padded_s, mask))


@pytest.mark.parametrize(
    "path", ["config/paper/noncollab_vicsek_n5.yaml", "config/paper/collab_vicsek_n5.yaml"]
)
def test_lockstep_is_deterministic(path):
    scenario, design = load_and_design(path, "test")
    a = run_lockstep(scenario, design, t_final=3.0).trajectory.arrays()
    b = run_lockstep(scenario, design, t_final=3.0).trajectory.arrays()
    for name in ("zeta", "rho", "y"):
        assert np.array_equal(a[name], b[name])


def test_step_times_are_rk4_nodes():
    assert np.array_equal(step_times(3, 0.01, 2), 3 * 0.01 + np.arange(5) * (0.01 / 4))


def test_state_container():
    state = AgentState(np.zeros((3, 4)))
    assert state.k == 4


@pytest.mark.parametrize("hold", ["zero", "first"])
@pytest.mark.parametrize("path", [NONCOLLAB, COLLAB])
def test_advance_is_telemetry_then_step_bit_for_bit(path, hold):
    """The engine's fused call equals the agent node's two calls."""
    scenario, design = load_and_design(path, "test")
    kernel = make_kernel(design, hold=hold)
    wiring = Wiring.from_graph(scenario.build_graph())
    disturbance = scenario.build_disturbance()
    a = kernel.initial_state(scenario.initial_states())
    b = kernel.initial_state(scenario.initial_states())
    for k in range(20):
        w_nodes = disturbance.sample_nodes(step_times(k, 0.02, 1))
        sums_a = wiring.sums(kernel.outputs(a))
        tel_a, a = kernel.advance(a, wiring.degree, sums_a, w_nodes, 0.02, 1,
                                  _rate_sums(kernel, wiring, a))
        sums_b = wiring.sums(kernel.outputs(b))
        tel_b = kernel.telemetry(b, wiring.degree, sums_b)
        b = kernel.step(b, wiring.degree, sums_b, w_nodes, 0.02, 1,
                        _rate_sums(kernel, wiring, b))
        assert np.array_equal(a.Z, b.Z)
        assert tel_a.keys() == tel_b.keys()
        for name in tel_a:
            assert np.array_equal(tel_a[name], tel_b[name]), name


def test_first_hold_extrapolates_the_neighbour_terms_linearly():
    """hold first: within a step the neighbour sum is sum_j a_ij (y_j + tau y_j'), so the
    field at tau equals the zero-hold field with the sums moved to t_k + tau."""
    scenario, design = load_and_design(NONCOLLAB, "test")
    first, zero = make_kernel(design, hold="first"), make_kernel(design)
    rng = np.random.default_rng(5)
    state = first.initial_state(rng.standard_normal((4, design.model.n)))
    sums = {"y": rng.standard_normal((4, design.model.p))}
    slopes = {"y": rng.standard_normal((4, design.model.p))}
    degree, w = np.ones(4), rng.standard_normal((design.model.q, 4))
    tau = 0.0037
    moved = {"y": sums["y"] + tau * slopes["y"]}
    got = first._field(state, degree, sums, slopes).rhs(state.Z, w, tau)
    want = zero._field(state, degree, moved).rhs(state.Z, w)
    assert np.allclose(got, want, rtol=1e-13, atol=1e-13)
    assert np.array_equal(first._field(state, degree, sums, slopes).rhs(state.Z, w, 0.0),
                          zero._field(state, degree, sums).rhs(state.Z, w))
    with pytest.raises(ValueError, match="rate_sums"):
        first.step(state, degree, sums, np.zeros((4, 3, design.model.q)), 0.01, 1)
    with pytest.raises(ValueError, match="hold: expected one of zero, first"):
        make_kernel(design, hold="second")


def test_linear_map_sums_the_same_bits_by_rows_and_by_columns():
    """Both ways of LinearMap (whole columns for small batches, nonzero entries row by row for
    large ones) give the same bits, zeros of either sign and entries of +-1 included."""
    from deltasync_ros.linalg import LinearMap

    rng = np.random.default_rng(7)
    M = rng.standard_normal((9, 6))
    M[rng.random(M.shape) < 0.4] = 0.0
    M[0] = [1.0, 0.0, -1.0, 0.0, 1.0, 0.0]
    M[3] = M[1]  # a duplicate row is copied
    M[5] = 0.0  # an empty row
    M[:, 4] = 0.0  # a zero column
    M[6, :] = [-1.0, 2.0, 0.0, 1.0, 0.0, -0.5]
    M[7, :] = [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]  # by rows v_2 itself; by columns 0 v_0 + ... + v_2
    v = rng.standard_normal((6, 700))
    v[:, :40] = 0.0
    v[::2, 20:60] = -0.0  # exact zeros of both signs: sums that are exactly zero
    v[1, 100:110] = -v[2, 100:110]
    linear = LinearMap(M)
    assert 0 < linear.row_batch < 700
    by_rows = linear(v)
    by_columns = linear._by_columns(v, v.shape[1:], None)
    assert by_rows.tobytes() == by_columns.tobytes()
    assert not np.any(np.signbit(by_rows) & (by_rows == 0.0))  # zeros are +0
    assert np.allclose(by_rows, M @ v, rtol=1e-12, atol=1e-12)
    # a sequence of rows and a caller's array give the same bits too
    out = np.empty_like(by_rows)
    assert linear(list(v), out=out) is out and out.tobytes() == by_rows.tobytes()
    # and one agent at a time (columns) equals the batch (rows)
    alone = np.concatenate([linear(v[:, i : i + 1]) for i in range(v.shape[1])], axis=1)
    assert alone.tobytes() == by_rows.tobytes()
    # rows of a 2-D trailing shape, (k1, k2) with k1 == r == 9 (where a column (r, 1) would
    # broadcast against k1 without an error): both ways give M v slice by slice
    cube = v[:, :630].reshape(6, 9, 70)
    for y in (linear(cube), linear._by_columns(cube, cube.shape[1:], None)):
        assert y.shape == (9, 9, 70)
        assert y.tobytes() == by_rows[:, :630].reshape(9, 9, 70).tobytes()


def test_a_batch_above_the_row_way_equals_each_agent_alone():
    """N = 200: the engine's maps sum by rows, every agent alone by columns; same bits."""
    import dataclasses
    from types import MappingProxyType

    scenario, design = load_and_design(NONCOLLAB, "test")
    n = 200
    graph = {"kind": "circulant", "n": n, "offsets": [1, 2], "directed": True}
    scenario = dataclasses.replace(scenario, graph=MappingProxyType(graph), n_agents=n,
                                   simulation=dataclasses.replace(scenario.simulation, x0=None))
    kernel = make_kernel(design)
    assert 1 < kernel.W.row_batch < n  # the batch takes the row way, one agent does not
    wiring = Wiring.from_graph(scenario.build_graph())
    disturbance = scenario.build_disturbance()
    dt, substeps = 0.01, 1
    batch = kernel.initial_state(scenario.initial_states())
    singles = [kernel.initial_state(scenario.initial_states()[i : i + 1]) for i in range(n)]
    for k in range(3):
        times = step_times(k, dt, substeps)
        w_nodes = np.stack([disturbance.sample_all(t) for t in times], axis=1)
        outputs = [kernel.outputs(s) for s in singles]
        new = []
        for i, single in enumerate(singles):
            row = wiring.rows[i]
            weights = np.array([[a for _, a in row]])
            sums = {"y": _own_row_sums(kernel, row, outputs, "y")}
            new.append(kernel.step(single, in_degree(weights), sums, w_nodes[i : i + 1], dt,
                                   substeps))
        singles = new
        batch = _step_all(kernel, wiring, batch, w_nodes, dt, substeps)
        stacked = np.concatenate([s.Z for s in singles], axis=1)
        assert stacked.tobytes() == batch.Z.tobytes(), f"step {k}"
