"""What a bag gives back beyond its signals: the run summary recomputed, the stored scenario
and its graph (``deltasync inspect`` and re-running a bag's scenario use these).
"""

from __future__ import annotations

import os

import numpy as np

from deltasync_ros.bag.layout import SCENARIO_ATTACHMENT, Bag
from deltasync_ros.bag.reader import read_bag
from deltasync_ros.errors import InputError, RunFailed


def rebuild_summary(bag: Bag) -> dict:
    """The run summary (the README's summary keys) recomputed from the recorded signals.

    Over the complete prefix 0..K. A closed bag uses the planned horizon for the tail (as the
    engine did); a cut one the recovered horizon K dt. ``wall_s``/``steps_per_s`` come from the
    stored summary (null when there is none); ``topics`` maps topic -> recovered messages; and
    ``bag`` says status, reason, engine, complete_step/complete_t and whether it was cut.
    Like ``simulate --json`` it also has ``engine`` and ``graph`` (from the stored scenario).
    """
    from deltasync_ros.run.summary import SummaryAccumulator

    K = bag.complete_step
    meta = bag.metadata
    if K < 0:
        raise RunFailed(f"{bag.path}: no complete sample in the bag (nothing to summarize)")
    dt = bag.dt
    closed = bag.stored is not None
    steps = bag.planned_steps if (closed or K >= bag.planned_steps) else K
    times = bag.times(K + 1)
    if bag.step_times is not None and steps != bag.planned_steps:  # a cut adaptive bag
        steps = int(round(times[K] / dt))
    t_final = float(meta["t_final"]) if steps == bag.planned_steps else float(times[K])
    acc = SummaryAccumulator(n_agents=bag.n_agents, protocol=bag.protocol, steps=steps, dt=dt,
                             d=float(meta["d"]), delta=float(meta["delta"]))
    zeta_norm = bag.signals["zeta_norm"].values
    czeta = bag.signals.get("czeta_tilde_norm")
    rho, alpha = bag.signals["rho"].values, bag.signals.get("alpha")
    network = [bag.signals[n].values for n in ("lost", "sample_age", "zeta_used")] \
        if "lost" in bag.signals else None
    for k in range(K + 1):
        tel = {"zeta_norm": zeta_norm[k], "rho": rho[k]}  # the gains give gains_settled
        if network is not None:
            tel.update(lost=network[0][k], sample_age=network[1][k], zeta_used=network[2][k])
        if czeta is not None:
            tel["czeta_tilde_norm"] = czeta.values[k]
        if alpha is not None:
            tel["alpha"] = alpha.values[k]
        t = float(times[k])
        acc.update(k, tel, t=t, tick=int(round(t / dt)) if bag.step_times is not None else k)
    summary = acc.summary(rho_final=bag.signals["rho"].values[K],
                          alpha_final=None if alpha is None else alpha.values[K],
                          t_final=t_final, wall_s=0.0)
    if bag.step_times is not None:
        sizes = bag.step_sizes[:K] if bag.step_sizes is not None else []
        summary.update(step="adaptive", dt_min_used=float(min(sizes)) if len(sizes) else None,
                       dt_max_used=float(max(sizes)) if len(sizes) else None,
                       t_reached=float(times[K]))
    stored = (bag.stored or {}).get("summary") or {}
    summary["wall_s"] = stored.get("wall_s")
    summary["steps_per_s"] = stored.get("steps_per_s")
    summary["engine"] = meta.get("engine")
    summary["graph"] = _stored_graph_summary(bag)
    if "lost" in bag.signals:  # a network section: the realized loss pattern, checked
        summary["network"] = dict(summary.get("network") or {}, **(_network_report(bag, K)
                                                                   or {}))
    summary["topics"] = dict(bag.topics)
    summary["bag"] = {
        "status": bag.status, "reason": bag.reason, "engine": meta.get("engine"),
        "scenario": meta.get("scenario"), "complete_step": K, "complete_t": float(times[K]),
        "planned_steps": bag.planned_steps, "cut": not bag.finished,
        "consistent": bag.consistent,
    }
    return summary


def _network_report(bag: Bag, K: int) -> dict | None:
    """The loss pattern of steps 0..K counted and checked against the stored scenario's seed."""
    from deltasync_ros.network import loss_report
    from deltasync_ros.scenario import loads_scenario

    try:
        scenario = loads_scenario(bag.scenario_text)
    except Exception:
        return None
    if scenario.network is None:
        return None
    ticks = None  # adaptive: the step times in ticks (bag.dt), which decide the period's steps
    if bag.adaptive and bag.step_times is not None:
        ticks = np.rint(np.asarray(bag.times(K + 1)) / bag.dt).astype(np.int64)
    return loss_report(scenario.network, scenario.build_graph(), bag.dt,
                       bag.signals["lost"].values[: K + 1], ticks)


def _stored_graph_summary(bag: Bag) -> dict | None:
    """graph_summary of the stored scenario's graph (None when it cannot be rebuilt)."""
    import yaml

    from deltasync_ros.graphs import build_graph, graph_summary

    try:
        data = yaml.safe_load(bag.scenario_text)
        return graph_summary(build_graph(dict(data["graph"])))
    except Exception:
        return None


def stored_graph(bag: Bag):
    """The networkx graph of the stored scenario, or None."""
    import yaml

    from deltasync_ros.graphs import build_graph

    try:
        return build_graph(dict(yaml.safe_load(bag.scenario_text)["graph"]))
    except Exception:
        return None


def scenario_text(path) -> str:
    """The scenario YAML stored in a bag (InputError when it is not a deltasync bag)."""
    bag = read_bag(path, decode=False, stop_after_attachments=True)
    text = bag.scenario_text
    if not text.strip():
        raise InputError(f"{bag.path}: the bag stores no scenario text")
    return text


def load_stored_scenario(path):
    """The Scenario stored in a bag, validated again (name from the bag's metadata)."""
    from deltasync_ros.scenario import loads_scenario

    bag = read_bag(path, decode=False, stop_after_attachments=True)
    if SCENARIO_ATTACHMENT in bag.bad_attachments:
        raise InputError(f"{bag.path}: the bag's scenario attachment fails its CRC (it is "
                         f"damaged); refusing to run it")
    text = bag.scenario_text
    if not text.strip():
        raise InputError(f"{bag.path}: the bag stores no scenario text")
    source = bag.metadata.get("scenario_source") or ""
    base_dir = os.path.dirname(source) if source and os.path.isdir(os.path.dirname(source)) \
        else os.path.dirname(os.path.abspath(bag.path))
    return loads_scenario(text, name=bag.metadata.get("scenario") or "scenario",
                          source=os.path.abspath(bag.path), base_dir=base_dir)
