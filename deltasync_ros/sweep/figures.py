"""Figures of a sweep: heat maps over the first two axes (lines for one axis), one panel per
metric (the verdict, tail max||zeta|| / delta, max rho_final, max alpha_final, gains_settled).

Axis values are shown as categories, evenly spaced; ``position`` maps a number onto such an
axis (linear between the values), so that a bound can be drawn across it.
"""

from __future__ import annotations

import itertools
import math
import os

import numpy as np

from deltasync_ros.files import atomic_path

MAX_FIGURES = 64
MAX_ANNOTATED = 100  # heat maps of at most this many cells show each cell's value
METRICS = (  # (column, title, kind)
    ("coherent", r"$\delta$ reached", "bool"),
    ("zeta_tail_over_delta", r"tail $\max\|\zeta_i\|/\delta$", "ratio"),
    ("czeta_tail_over_delta", r"tail $\max\|C\tilde\zeta_i\|/\delta$", "ratio"),
    ("rho_final_max", r"$\max_i \rho_i(t_f)$", "gain"),
    ("alpha_final_max", r"$\max_i \alpha_i(t_f)$", "gain"),
    ("gains_settled", "gains settled", "bool"),
)


def _value(row: dict, column: str):
    if column in row["derived"]:
        return row["derived"][column]
    return row["summary"].get(column)


def _number(value) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool):
        return float(value)
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _label(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def position(values, value: float) -> float | None:
    """Where ``value`` falls on a categorical axis of numeric ``values`` (index units), by
    linear interpolation; None outside their range or when the values are not numbers."""
    try:
        numbers = np.array([float(v) for v in values])
    except (TypeError, ValueError):
        return None
    order = np.argsort(numbers)
    numbers = numbers[order]
    if not numbers[0] <= value <= numbers[-1] or len(numbers) < 2:
        return None
    return float(np.interp(value, numbers, np.arange(len(numbers))[order]))


def _panels(rows) -> list:
    present = []
    for column, title, kind in METRICS:
        if any(_value(r, column) is not None for r in rows):
            present.append((column, title, kind))
    return present


def sweep_figures(spec, rows, *, overlay=None, suffix: str = ".png", dpi: int = 200) -> list:
    """Write the sweep's figures into spec.out; returns their paths.

    ``overlay(ax, x_axis, x_values, y_axis, y_values)`` may draw on every heat-map panel (the
    robustness map draws the delay bound with it).
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from deltasync_ros.figures import PAPER_STYLE

    axes = list(spec.axes)
    panels = _panels(rows)
    if not panels:
        return []
    by_values = {tuple(r[name] for name in spec.axis_names): r for r in rows}
    rest = axes[2:]
    combos = list(itertools.product(*[values for _, values in rest]))[:MAX_FIGURES]
    written = []
    with plt.rc_context(PAPER_STYLE):
        for combo in combos:
            fixed = dict(zip([name for name, _ in rest], combo, strict=True))
            tag = "".join(f"_{name}={_label(v)}" for name, v in fixed.items())
            path = os.path.join(spec.out, f"sweep{tag}{suffix}")
            fig, grid = plt.subplots(1, len(panels), figsize=(2.3 * len(panels) + 0.4, 2.4),
                                     squeeze=False)
            for ax, (column, title, kind) in zip(grid[0], panels, strict=True):
                if len(axes) == 1:
                    _line(ax, axes[0], by_values, column, kind)
                else:
                    _heat(ax, axes[0], axes[1], fixed, spec.axis_names, by_values, column, kind)
                    if overlay is not None:
                        overlay(ax, axes[0][0], axes[0][1], axes[1][0], axes[1][1])
                ax.set_title(title)
            if fixed:
                fig.suptitle(", ".join(f"{k} = {_label(v)}" for k, v in fixed.items()),
                             fontsize=8)
            fig.tight_layout()
            with atomic_path(path, suffix) as tmp:
                fig.savefig(tmp, format=suffix[1:], dpi=dpi)
            plt.close(fig)
            written.append(path)
    return written


def _line(ax, axis, by_values, column, kind) -> None:
    name, values = axis
    ys = [_number(_value(by_values[(v,)], column)) if (v,) in by_values else math.nan
          for v in values]
    xs = np.arange(len(values))
    ax.plot(xs, ys, marker="o", markersize=3)
    failed = [i for i, v in enumerate(values)
              if (v,) in by_values and by_values[(v,)]["status"] != "ok"]
    if failed:
        ax.plot(failed, [0.0] * len(failed), "x", color="crimson", label="run failed")
        ax.legend()
    if kind == "ratio":
        ax.axhline(1.0, color="k", linewidth=0.6, linestyle="--")
    if kind == "bool":
        ax.set_ylim(-0.1, 1.1)
        ax.set_yticks([0, 1], ["no", "yes"])
    ax.set_xticks(xs, [_label(v) for v in values], rotation=45)
    ax.set_xlabel(name)


def _heat(ax, x_axis, y_axis, fixed, names, by_values, column, kind) -> None:
    x_name, x_values = x_axis
    y_name, y_values = y_axis
    grid = np.full((len(y_values), len(x_values)), math.nan)
    failed = []
    for (i, yv), (j, xv) in itertools.product(enumerate(y_values), enumerate(x_values)):
        point = {x_name: xv, y_name: yv, **fixed}
        row = by_values.get(tuple(point[n] for n in names))
        if row is None:
            continue
        grid[i, j] = _number(_value(row, column))
        if row["status"] != "ok":
            failed.append((j, i))
    if kind == "bool":
        cmap, vmin, vmax = "RdYlGn", 0.0, 1.0
    elif kind == "ratio":
        cmap, vmin = "magma_r", 0.0
        finite = grid[np.isfinite(grid)]
        vmax = max(2.0, float(np.max(finite))) if finite.size else 2.0
        vmax = min(vmax, 10.0)
    else:
        cmap, vmin, vmax = "viridis", None, None
    image = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax,
                      interpolation="nearest")
    if grid.size <= MAX_ANNOTATED:  # small grids: the value in each cell
        for (i, j), value in np.ndenumerate(grid):
            if math.isfinite(value):
                text = ("yes" if value else "no") if kind == "bool" else f"{value:.3g}"
                r, g, b, _ = image.cmap(image.norm(value))  # dark text on light cells
                light = 0.299 * r + 0.587 * g + 0.114 * b > 0.5
                ax.text(j, i, text, ha="center", va="center", fontsize=5.5,
                        color="0.1" if light else "0.95")
    for j, i in failed:
        ax.plot(j, i, "x", color="crimson", markersize=5)
    if kind == "ratio":  # the delta level: where the ratio crosses 1
        finite = np.where(np.isfinite(grid), grid, 0.0)
        if grid.shape[0] > 1 and grid.shape[1] > 1 and np.nanmin(grid) < 1 < np.nanmax(grid):
            ax.contour(finite, levels=[1.0], colors="w", linewidths=0.8)
    if kind != "bool":
        ax.figure.colorbar(image, ax=ax, fraction=0.05, pad=0.03)
    ax.set_xticks(range(len(x_values)), [_label(v) for v in x_values], rotation=45)
    ax.set_yticks(range(len(y_values)), [_label(v) for v in y_values])
    ax.set_xlabel(x_name)
    ax.set_ylabel(y_name)
    ax.grid(False)
