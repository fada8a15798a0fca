"""Figures: every format opens with the size asked for, nothing is clipped, the style rules
(legend at small N, colour map at large N, y_i panel) hold, and a run without a tail plots."""

import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from deltasync_ros.design import synthesize
from deltasync_ros.figures import (
    DEFAULT_DPI,
    LEGEND_MAX_AGENTS,
    PAPER_STYLE,
    build_figure,
    figure_format,
    plot_run,
)
from deltasync_ros.run.lockstep import run_lockstep
from deltasync_ros.scenario import load_scenario


def _run(name: str, t_final: float):
    scenario = load_scenario(f"config/paper/{name}.yaml")
    design = synthesize(scenario.model, scenario.protocol)
    result = run_lockstep(scenario, design, t_final=t_final)
    return scenario, result


@pytest.fixture(scope="module")
def small_run():
    return _run("noncollab_vicsek_n5", 2.0)


@pytest.fixture(scope="module")
def large_run():
    return _run("collab_vicsek_n121", 0.3)


def _png_size(path):
    data = open(path, "rb").read(32)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = np.frombuffer(data[16:24], dtype=">u4")
    return int(width), int(height)


@pytest.mark.parametrize("suffix", [".png", ".pdf", ".svg"])
def test_every_format_opens_with_its_size(tmp_path, small_run, suffix):
    scenario, result = small_run
    path = tmp_path / f"fig{suffix}"
    plot_run(str(path), result.trajectory.arrays(), result.summary, title=scenario.name,
             dpi=150, outputs=True)
    data = path.read_bytes()
    if suffix == ".png":
        width, height = _png_size(path)
        # a 3.5 in column at 150 dpi (bbox tight trims a few pixels at most)
        assert 3.3 * 150 <= width <= 3.7 * 150
        assert height > width  # zeta, rho and two y panels stacked
        import matplotlib.image

        image = matplotlib.image.imread(str(path))
        assert image.shape[:2] == (height, width)
        assert image[..., :3].std() > 0.05  # not blank
    elif suffix == ".pdf":
        assert data.startswith(b"%PDF-")
        box = re.search(rb"/MediaBox\s*\[\s*0 0 ([\d.]+) ([\d.]+)\s*\]", data)
        assert box is not None
        assert 3.3 * 72 <= float(box.group(1)) <= 3.7 * 72
    else:
        root = ET.fromstring(data)
        assert root.tag.endswith("svg")
        width = float(root.attrib["width"].removesuffix("pt"))
        assert 3.3 * 72 <= width <= 3.7 * 72
        text = data.decode()
        assert scenario.name in text  # text stays text (svg.fonttype none)


def test_dpi_scales_the_raster(tmp_path, small_run):
    scenario, result = small_run
    sizes = []
    for dpi in (100, 200):
        path = tmp_path / f"fig{dpi}.png"
        plot_run(str(path), result.trajectory.arrays(), result.summary, title="x", dpi=dpi)
        sizes.append(_png_size(path)[0])
    assert abs(sizes[1] / sizes[0] - 2.0) < 0.05
    assert DEFAULT_DPI >= 300


def test_bad_suffix_and_dpi_are_refused(tmp_path, small_run):
    scenario, result = small_run
    with pytest.raises(ValueError, match="expected a file name ending in"):
        plot_run(str(tmp_path / "fig.jpg"), result.trajectory.arrays(), result.summary,
                 title="x")
    with pytest.raises(ValueError, match="dpi"):
        plot_run(str(tmp_path / "fig.png"), result.trajectory.arrays(), result.summary,
                 title="x", dpi=0)
    assert figure_format("A.SVG") == "svg"
    assert not list(tmp_path.iterdir())


def _inside_figure(fig) -> list:
    """Titles, labels and legend texts whose extent leaves the figure (clipped when saved)."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    out = []
    texts = list(fig.texts)
    if fig._suptitle is not None:
        texts.append(fig._suptitle)
    for ax in fig.axes:
        texts += [ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label,
                  *ax.texts]
        legend = ax.get_legend()
        if legend is not None:
            texts += [*legend.get_texts(), legend.get_title()]
    for text in texts:
        if not (text.get_visible() and text.get_text()):
            continue
        extent = text.get_window_extent(renderer)
        if (extent.x0 < box.x0 - 1 or extent.x1 > box.x1 + 1 or extent.y0 < box.y0 - 1
                or extent.y1 > box.y1 + 1):
            out.append(text.get_text())
    return out


def test_large_n_title_fits_and_uses_a_colour_map(large_run):
    import matplotlib.pyplot as plt

    scenario, result = large_run
    with plt.rc_context(PAPER_STYLE):
        fig = build_figure(result.trajectory.arrays(), result.summary,
                           title="collab_vicsek_n121_with_a_long_name", outputs=True)
        try:
            assert _inside_figure(fig) == []
            labels = [ax.get_ylabel() for ax in fig.axes]
            assert "agent $i$" in labels  # the colour bar of N = 121 agents
            legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
            assert len(legends) == 1
            assert len(legends[0].get_texts()) == 1  # only delta, no 121 entries
            # every label is mathtext, one style throughout
            assert all(label.startswith("$") for label in labels if label
                       and label != "agent $i$")
        finally:
            plt.close(fig)


def test_small_n_has_a_legend_per_agent_and_y_panels(small_run):
    import matplotlib.pyplot as plt

    scenario, result = small_run
    arrays = result.trajectory.arrays()
    n_agents = arrays["zeta_norm"].shape[1]
    assert n_agents <= LEGEND_MAX_AGENTS
    p = arrays["y"].shape[2]
    fig = build_figure(arrays, result.summary, title=scenario.name, outputs=True)
    try:
        assert _inside_figure(fig) == []
        legend = fig.axes[0].get_legend()
        texts = [t.get_text() for t in legend.get_texts()]
        assert texts[:n_agents] == [f"agent ${i}$" for i in range(1, n_agents + 1)]
        assert texts[-1].startswith(r"$\delta")
        ylabels = [ax.get_ylabel() for ax in fig.axes]
        assert ylabels == [r"$\|\zeta_i(t)\|$", r"$\rho_i(t)$"] + [
            rf"$y_{{i,{c}}}(t)$" for c in range(1, p + 1)]
    finally:
        plt.close(fig)
    fig = build_figure(arrays, result.summary, title=scenario.name)
    try:
        assert len(fig.axes) == 2  # no y panel unless asked for
    finally:
        plt.close(fig)


def test_a_run_without_a_tail_plots(tmp_path, small_run):
    scenario, result = small_run
    summary = dict(result.summary, max_zeta_tail=None, max_czeta_tilde_tail=None,
                   coherent=False, coherent_after=None)
    path = tmp_path / "cut.svg"
    plot_run(str(path), result.trajectory.arrays(), summary, title=scenario.name)
    assert "no tail window reached" in path.read_text()


def test_disconnected_graph_gets_one_column_per_part(tmp_path):
    from deltasync_ros.figures import panel_groups

    scenario, result = _run("noncollab_disconnected_n24", 0.2)
    groups = panel_groups(scenario.build_graph())
    assert len(groups) == 3
    fig = build_figure(result.trajectory.arrays(), result.summary, title=scenario.name,
                       groups=groups)
    try:
        assert _inside_figure(fig) == []
        assert len(fig.axes) == 2 * 3
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
