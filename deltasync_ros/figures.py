"""Figures in the style of the paper's: ||zeta_i(t)|| with the delta band, rho_i(t), alpha_i(t),
and optionally the outputs y_i(t), ready to print in a control paper (PNG, PDF or SVG).

Labels are matplotlib mathtext (no TeX installation needed), in one style throughout. At small N
every agent gets its own colour and a legend entry; at large N the agents are coloured by their
index along a colour map, with a colour bar. A graph with several weakly connected parts (the
disconnected experiments) gets one column of panels per part, as the paper shows one sub-figure
per bi-component.
"""

from __future__ import annotations

import os

import numpy as np

from deltasync_ros.files import atomic_path

FORMATS = (".png", ".pdf", ".svg")
DEFAULT_DPI = 300  # raster output (PNG); PDF and SVG are vector graphics
LEGEND_MAX_AGENTS = 8  # up to this many agents per panel: a legend; beyond: a colour map
COLOUR_MAP = "viridis"
MAX_OUTPUT_ROWS = 3  # y_i has p components; at most this many get a panel each

# A print style: serif text with Computer Modern mathtext, thin lines, ticks inward, light grid.
PAPER_STYLE = {
    "font.family": "serif",
    "font.serif": ["DejaVu Serif"],
    "mathtext.fontset": "cm",
    "font.size": 8.0,
    "axes.titlesize": 8.0,
    "axes.labelsize": 8.0,
    "legend.fontsize": 7.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "axes.linewidth": 0.6,
    "lines.linewidth": 0.8,
    "xtick.direction": "in",
    "ytick.direction": "in",
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "xtick.top": True,
    "ytick.right": True,
    "axes.grid": True,
    "grid.linewidth": 0.4,
    "grid.alpha": 0.35,
    "legend.frameon": False,
    "savefig.bbox": "tight",
    "savefig.pad_inches": 0.02,
    "svg.fonttype": "none",  # text stays text in SVG
    "pdf.fonttype": 42,  # TrueType in PDF (editable, accepted by publishers)
}

PANEL_LABELS = {
    "zeta_norm": r"$\|\zeta_i(t)\|$",
    "czeta_tilde_norm": r"$\|C\tilde{\zeta}_i(t)\|$",
    "rho": r"$\rho_i(t)$",
    "alpha": r"$\alpha_i(t)$",
}


def figure_format(path: str) -> str:
    """'png', 'pdf' or 'svg' from the file name; ValueError for any other suffix."""
    suffix = os.path.splitext(str(path))[1].lower()
    if suffix not in FORMATS:
        raise ValueError(f"{path}: expected a file name ending in {', '.join(FORMATS)}")
    return suffix[1:]


def _rows(arrays: dict, outputs: bool) -> list:
    """(key, component or None, mathtext label) of every panel row, top to bottom."""
    rows = [("zeta_norm", None, PANEL_LABELS["zeta_norm"])]
    collaborative = arrays.get("alpha") is not None
    if collaborative and arrays.get("czeta_tilde_norm") is not None:
        rows.append(("czeta_tilde_norm", None, PANEL_LABELS["czeta_tilde_norm"]))
    rows.append(("rho", None, PANEL_LABELS["rho"]))
    if collaborative:
        rows.append(("alpha", None, PANEL_LABELS["alpha"]))
    if outputs and arrays.get("y") is not None:
        y = np.asarray(arrays["y"])
        p = 1 if y.ndim == 2 else y.shape[2]
        for c in range(min(p, MAX_OUTPUT_ROWS)):
            label = r"$y_i(t)$" if p == 1 else rf"$y_{{i,{c + 1}}}(t)$"
            rows.append(("y", c if y.ndim == 3 else None, label))
    return rows


def _values(arrays: dict, key: str, component, idx: list) -> np.ndarray:
    data = np.asarray(arrays[key], dtype=float)
    data = data[:, idx] if component is None else data[:, idx, component]
    return data


def _title(title: str, summary: dict) -> str:
    """Two lines: the scenario, then the verdict with its numbers (mathtext)."""
    delta = summary.get("delta")
    tail = summary.get("max_zeta_tail")
    if tail is None:
        verdict = r"no tail window reached: no $\delta$ verdict"
    else:
        reached = "reached" if summary.get("coherent") else "NOT reached"
        verdict = (rf"$\delta$-level coherence {reached}: "
                   rf"$\max_{{\mathrm{{tail}}}}\,\|\zeta_i\| = {tail:.3g}$")
        if delta is not None:
            verdict += rf", $\delta = {delta:.3g}$"
    safe = str(title).replace("$", r"\$")
    return f"{safe}\n{verdict}"


def plot_run(path: str, arrays: dict, summary: dict, *, title: str, groups=None,
             dpi: float | None = None, outputs: bool = False) -> None:
    """Write a figure of a run (PNG, PDF or SVG by the suffix of ``path``).

    Parameters
    ----------
    path : str
        Output file, ``.png``, ``.pdf`` or ``.svg`` (written atomically: a temporary file in
        the same folder, renamed at the end).
    arrays, summary, title, groups, outputs
        As for ``build_figure``.
    dpi : float, optional
        Raster resolution (PNG), default ``DEFAULT_DPI``.

    Raises
    ------
    ValueError
        For a suffix other than .png/.pdf/.svg, or a dpi that is not a positive number.
    """
    fmt = figure_format(path)
    dpi = DEFAULT_DPI if dpi is None else float(dpi)
    if not (np.isfinite(dpi) and dpi > 0):
        raise ValueError(f"dpi: expected a number > 0, found {dpi}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with plt.rc_context(PAPER_STYLE):
        fig = build_figure(arrays, summary, title=title, groups=groups, outputs=outputs)
        try:
            with atomic_path(path, "." + fmt) as tmp:
                fig.savefig(tmp, format=fmt, dpi=dpi)
        finally:
            plt.close(fig)


def build_figure(arrays: dict, summary: dict, *, title: str, groups=None,
                 outputs: bool = False):
    """The matplotlib figure of a run in the print style ``PAPER_STYLE`` (``plot_run`` saves
    it).

    Parameters
    ----------
    arrays : dict
        ``t`` (K+1,), ``zeta_norm`` (K+1, N), ``rho`` (K+1, N) and, collaborative, ``alpha``
        and ``czeta_tilde_norm``; ``y`` (K+1, N, p) for the output panel.
    summary : dict
        The run summary (``delta``, ``coherent``, ``max_zeta_tail``; a run that stopped before
        its tail window has ``max_zeta_tail`` None).
    title : str
        First line of the title (the scenario).
    groups : list of lists of agent ids (1..N), optional
        One column of panels per group.
    outputs : bool
        Add the y_i(t) panel(s), one per output component (at most ``MAX_OUTPUT_ROWS``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize

    with plt.rc_context(PAPER_STYLE):
        return _build(plt, Normalize, arrays, summary, title, groups, outputs)


def _build(plt, Normalize, arrays, summary, title, groups, outputs):
    t = np.asarray(arrays["t"], dtype=float)
    n_agents = np.asarray(arrays["zeta_norm"]).shape[1]
    groups = groups or [list(range(1, n_agents + 1))]
    rows = _rows(arrays, outputs)
    delta = summary.get("delta")
    legend = max(len(g) for g in groups) <= LEGEND_MAX_AGENTS
    cmap = plt.get_cmap(COLOUR_MAP)
    norm = Normalize(vmin=1, vmax=max(n_agents, 2))
    width = 3.5 if len(groups) == 1 else min(7.16, 2.6 * len(groups))  # IEEE column widths
    fig, axes = plt.subplots(len(rows), len(groups), figsize=(width, 1.35 * len(rows) + 0.6),
                             sharex=True, squeeze=False, layout="constrained")
    for col, group in enumerate(groups):
        idx = [i - 1 for i in group]
        for row, (key, component, label) in enumerate(rows):
            ax = axes[row][col]
            values = _values(arrays, key, component, idx)
            for j, agent in enumerate(group):
                colour = f"C{j % 10}" if legend else cmap(norm(agent))
                ax.plot(t[: len(values)], values[:, j], color=colour,
                        label=rf"agent ${agent}$" if legend and row == 0 else None,
                        linewidth=0.9 if legend else 0.6)
            if key in ("zeta_norm", "czeta_tilde_norm") and delta is not None:
                ax.axhline(delta, color="k", linestyle="--", linewidth=0.8,
                           label=rf"$\delta = {delta:.3g}$" if row == 0 else None)
                if row != 0:  # the band is named once, in the first panel's legend
                    ax.text(0.01, delta, r"$\delta$", transform=ax.get_yaxis_transform(),
                            ha="left", va="bottom", fontsize=7)
            if col == 0:
                ax.set_ylabel(label)
            if row == 0 and (legend or col == 0):
                # above the panel, never over the curves; a part's column names its agents
                heading = (rf"agents ${group[0]}$–${group[-1]}$" if len(groups) > 1
                           else None)
                entries = len(group) + 1 if legend else 1
                ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0),
                          ncol=(min(entries, 3) if len(groups) > 1 else
                                entries if entries <= 4 else -(-entries // 2)),
                          handlelength=1.4, columnspacing=0.9, borderaxespad=0.2,
                          title=heading, title_fontsize=8)
            elif row == 0 and len(groups) > 1:
                ax.set_title(rf"agents ${group[0]}$–${group[-1]}$")
        axes[-1][col].set_xlabel(r"$t$ [s]")
    if not legend:
        mappable = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        bar = fig.colorbar(mappable, ax=axes, location="right", shrink=0.6, aspect=30,
                           pad=0.01)
        bar.set_label(r"agent $i$")
    fig.suptitle(_title(title, summary), fontsize=8)
    return fig


def panel_groups(graph) -> list | None:
    """One group per weakly connected part when there are several, else None (one column)."""
    from deltasync_ros.graphs import weakly_connected_groups

    parts = weakly_connected_groups(graph)
    return parts if len(parts) > 1 else None
