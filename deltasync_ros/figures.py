"""Figures in the style of the paper's: ||zeta_i(t)|| with the delta band, rho_i(t), alpha_i(t).

For a graph with several weakly connected parts (the disconnected experiments) every part gets
its own column of panels, as the paper shows one sub-figure per bi-component.
"""

from __future__ import annotations

import numpy as np

from deltasync_ros.files import atomic_path


def plot_run(path: str, arrays: dict, summary: dict, *, title: str, groups=None) -> None:
    """Write a PNG figure of a run.

    Parameters
    ----------
    path : str
        Output file (written atomically: a temporary file renamed at the end).
    arrays : dict
        ``t`` (K+1,), ``zeta_norm`` (K+1, N), ``rho`` (K+1, N) and, collaborative, ``alpha``
        and ``czeta_tilde_norm``.
    summary : dict
        The run summary (``delta``, ``protocol``).
    groups : list of lists of agent ids (1..N), optional
        One column of panels per group.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(arrays["t"])
    n_agents = np.asarray(arrays["zeta_norm"]).shape[1]
    groups = groups or [list(range(1, n_agents + 1))]
    collaborative = arrays.get("alpha") is not None
    rows = [("zeta_norm", r"$\|\zeta_i(t)\|$")]
    if collaborative:
        rows.append(("czeta_tilde_norm", r"$\|C\tilde\zeta_i(t)\|$"))
    rows.append(("rho", r"$\rho_i(t)$"))
    if collaborative:
        rows.append(("alpha", r"$\alpha_i(t)$"))
    delta = summary["delta"]
    fig, axes = plt.subplots(
        len(rows),
        len(groups),
        figsize=(5.5 * len(groups), 2.4 * len(rows)),
        sharex=True,
        squeeze=False,
    )
    for col, group in enumerate(groups):
        idx = [i - 1 for i in group]
        for row, (key, label) in enumerate(rows):
            ax = axes[row][col]
            values = np.asarray(arrays[key])[:, idx]
            ax.plot(t, values, linewidth=0.8)
            if key in ("zeta_norm", "czeta_tilde_norm"):
                ax.axhline(
                    delta,
                    color="k",
                    linestyle="--",
                    linewidth=1.0,
                    label=rf"$\delta = {delta:.3g}$",
                )
                ax.legend(loc="upper right", fontsize=8)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            if row == 0 and len(groups) > 1:
                ax.set_title(f"agents {group[0]}..{group[-1]}", fontsize=9)
        axes[-1][col].set_xlabel("t [s]")
    verdict = "reached" if summary.get("coherent") else "NOT reached"
    fig.suptitle(
        f"{title}: delta-level coherence {verdict} "
        f"(max tail ||zeta|| = {summary['max_zeta_tail']:.3g})",
        fontsize=10,
    )
    fig.tight_layout()
    try:
        with atomic_path(path, ".png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)


def panel_groups(graph) -> list | None:
    """One group per weakly connected part when there are several, else None (one column)."""
    from deltasync_ros.graphs import weakly_connected_groups

    parts = weakly_connected_groups(graph)
    return parts if len(parts) > 1 else None
