"""``deltasync design SCENARIO [--json]``: the synthesized protocol and the checked assumptions."""

from __future__ import annotations

import numpy as np

from deltasync_ros.cli.common import dump_json

ASSUMPTION_LABELS = {
    "noncollaborative": {
        "stabilizable": "Assumption 1.1  (A, B) stabilizable",
        "detectable": "Assumption 1.1  (C, A) detectable",
        "im_E_in_im_B": "Assumption 1.2  Im E in Im B",
        "relative_degree_one": "Assumption 1.3  relative degree one",
        "left_invertible": "Assumption 1.4  left-invertible",
        "minimum_phase": "Assumption 1.5  minimum-phase",
    },
    "collaborative": {
        "stabilizable": "Assumption 2.1  (A, B) stabilizable",
        "observable": "Assumption 2.1  (C, A) observable",
        "right_invertible": "Assumption 2.2  right-invertible",
        "minimum_phase": "Assumption 2.2  minimum-phase",
        "uniform_rank": "Theorem 2       uniform rank",
    },
}


def add_parser(verbs) -> None:
    parser = verbs.add_parser("design", help="synthesize the protocol and check the assumptions")
    parser.add_argument("scenario", help="scenario YAML file")
    parser.add_argument("--json", action="store_true", help="print the design as JSON")
    parser.set_defaults(run=run)


def _matrix_text(name: str, M) -> str:
    M = np.atleast_2d(np.asarray(M, float))
    if M.size == 0:
        return f"  {name} = [] ({M.shape[0]}x{M.shape[1]})"
    rows = [" ".join(f"{v:10.4f}" for v in row) for row in M]
    pad = " " * (len(name) + 5)
    return f"  {name} = [" + ("\n" + pad).join(rows) + " ]"


def _graph_lines(scenario) -> list:
    from deltasync_ros.graphs import graph_summary

    info = graph_summary(scenario.build_graph())
    comps = info["basic_bicomponents"]
    return [
        f"graph: {scenario.graph['kind']}, N = {info['N']}, {info['edges']} edges, "
        f"{'directed' if info['directed'] else 'undirected'}",
        f"  directed spanning tree: {'yes' if info['has_directed_spanning_tree'] else 'no'}; "
        f"basic bi-components: {len(comps)} (sizes {', '.join(str(len(c)) for c in comps)})",
    ]


def _orders_text(orders) -> str:
    return ", ".join(str(k) for k in orders) if orders else "none"


def _zeros_text(zeros) -> str:
    if not len(zeros):
        return "none"
    return ", ".join(f"{complex(z).real:.6g}" if abs(complex(z).imag) < 1e-12
                     else f"{complex(z).real:.6g}{complex(z).imag:+.6g}j" for z in zeros)


def _assumption_lines(kind: str, flags: dict) -> list:
    lines = ["assumptions:"]
    for key, label in ASSUMPTION_LABELS[kind].items():
        lines.append(f"  {'✓' if flags[key] else '✗'} {label}")
    return lines


def _structure_line(model) -> str:
    from deltasync_ros.model import system_structure

    structure = system_structure(model.A, model.B, model.C)
    return (f"structure: infinite-zero orders {_orders_text(structure.infinite_zero_orders)}; "
            f"invariant zeros {_zeros_text(structure.invariant_zeros)}")


def _refusal_table(scenario) -> list:
    """Every check of the agent, for a refused design (the error follows on stderr)."""
    from deltasync_ros.design.collaborative import collaborative_assumptions
    from deltasync_ros.design.noncollaborative import noncollaborative_assumptions

    kind = scenario.protocol.kind
    checks = collaborative_assumptions if kind == "collaborative" else noncollaborative_assumptions
    flags, _ = checks(scenario.model)
    return [f"scenario: {scenario.name}", f"protocol: {kind}", _structure_line(scenario.model),
            *_assumption_lines(kind, flags)]


def _precompensator_lines(design) -> list:
    pre = getattr(design, "precompensator", None)  # collaborative only
    if pre is None:
        return []
    why = ("constructed, because the agent is not uniform rank" if pre.source == "auto"
           else "given in protocol.precompensator")
    plant = design.agent
    lines = [
        f"precompensator (Theorem 2a): {why}; the protocol is designed for the augmented agent",
        f"  x_p' = A_p x_p + B_p v, u = C_p x_p: {pre.n_p} states, "
        f"augmented agent n = {plant.n} + {pre.n_p}",
        f"  infinite-zero orders: {_orders_text(pre.orders_before)} (agent) -> "
        f"{_orders_text(pre.orders_after)} (augmented agent)",
        _matrix_text("A_p", pre.A_p),
        _matrix_text("B_p", pre.B_p),
        _matrix_text("C_p", pre.C_p),
        "  augmented agent (A~, B~, C~):",
    ]
    labels = ASSUMPTION_LABELS["collaborative"]
    for key, label in labels.items():
        lines.append(f"    {'✓' if pre.checks[key] else '✗'} {label}")
    from deltasync_ros.design.precompensator import same_zeros

    same = "the agent's" if same_zeros(pre.zeros_before, pre.zeros_after) else "changed"
    lines.append(f"    invariant zeros: {_zeros_text(pre.zeros_after)} ({same})")
    return lines


def run(args) -> int:
    from deltasync_ros.cli.common import load_scenario_or_bag, warn
    from deltasync_ros.design import synthesize
    from deltasync_ros.errors import AssumptionError, DesignError

    scenario = load_scenario_or_bag(args.scenario)
    try:
        design = synthesize(scenario.model, scenario.protocol)
    except (AssumptionError, DesignError):
        if not args.json:  # the whole table, then the one-line refusal last on stderr
            print("\n".join(_refusal_table(scenario)), flush=True)
        raise
    for message in design.warnings:
        warn("design", message)
    data = design.to_json()
    if args.json:
        from deltasync_ros.graphs import graph_summary

        data["graph"] = graph_summary(scenario.build_graph())
        print(dump_json(data))
        return 0
    lines = [f"scenario: {scenario.name}", f"protocol: {design.kind}",
             _structure_line(scenario.model), *_assumption_lines(design.kind,
                                                                 data["assumptions"])]
    lines.extend(_precompensator_lines(design))
    lines.append("design:")
    if design.kind == "noncollaborative":
        for name in ("S", "T", "A_tilde", "B_tilde", "C_tilde", "H1", "P", "PBBtP", "BtP"):
            lines.append(_matrix_text(name, data[name]))
        poles = np.round(np.linalg.eigvals(design.A11 + design.H1 @ design.C1), 6).tolist()
        lines.append(f"  eig(A11 + H1 C1) = {poles}")
        lines.append(f"  (eq-Riccati) relative residual = {design.riccati_residual:.2e}")
        lines.append(
            f"  lambda_min(P) = {design.lambda_min_P:.6g}, ||C S^-1|| = {design.norm_CSinv:.6g}"
        )
        rule = "delta = ||C S^-1|| sqrt(d / lambda_min(P))"
    else:
        lines.append(_matrix_text("Q", data["Q"]))
        lines.append(f"  eta = {design.eta:g} (Q: {design.Q_source}), eps = {design.epsilon:g}")
        if design.eta_loop is not None:
            choice = design.eta_loop
            lines.append(
                f"  eta: loop (loop_eta): the (are) loop at alpha0 has speed "
                f"{choice.loop_speed:.4g}, target {choice.target:.4g}, limited by "
                f"{choice.limited_by}; Q's eigenvalues in [{choice.q_range[0]:.3g}, "
                f"{choice.q_range[1]:.3g}]"
            )
        lines.append(_matrix_text("Q C^T", data["QCt"]))
        lines.append(
            f"  (are0) largest residual entry = {design.are0_residual:.3g}, "
            f"largest eigenvalue = {design.are0_residual_max_eig:+.3g}"
        )
        rule = "delta = 2 sqrt(d)  (dchoice2)"
    lines.append(f"guarantee: d = {design.d:.6g} gives delta = {design.delta:.6g}   [{rule}]")
    if design.delta_requested is not None:
        lines.append(
            f"  (delta requested {design.delta_requested:g}; d chosen with a 10 % margin)"
        )
    lines.extend(_graph_lines(scenario))
    print("\n".join(lines))
    return 0
