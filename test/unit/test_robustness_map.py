"""scripts/robustness_map: the non-adaptive delay bound of the paper's examples, and the
generated reading (counts per example and N) and summary figure, from hand-made cells."""

import math
import os

import numpy as np
from script_modules import ROOT, load_script

from deltasync_ros.scenario import load_scenario

rmap = load_script("robustness_map")


def test_delay_bound_of_the_paper_examples():
    """Example 1's A has eigenvalues +-i, 0, -2: omega_max = 1, bound pi/2. Example 2's A is
    Hurwitz: no bound. An unstable A: none either."""
    a1 = load_scenario(os.path.join(ROOT, "config/paper/noncollab_vicsek_n5.yaml")).model.A
    bound, note = rmap.delay_bound(a1)
    assert math.isclose(bound, math.pi / 2, rel_tol=1e-9) and note == "omega_max = 1"
    a2 = load_scenario(os.path.join(ROOT, "config/paper/collab_vicsek_n5.yaml")).model.A
    assert rmap.delay_bound(a2) == (None, "A is Hurwitz (no imaginary-axis eigenvalue)")
    assert math.isclose(rmap.delay_bound(np.array([[0.0, 1.0], [-4.0, 0.0]]))[0], math.pi / 4)
    assert rmap.delay_bound(np.array([[1.0]]))[0] is None


def _cell(delay, loss, coherent, ratio, rho, settled, status="ok"):
    return {"network.delay": delay, "network.loss": loss, "status": status,
            "summary": {"coherent": coherent, "gains_settled": settled},
            "derived": {"zeta_tail_over_delta": ratio, "rho_final_max": rho}}


def _period(period, coherent, ratio, rho, settled):
    return {"network.period": period, "status": "ok",
            "summary": {"coherent": coherent, "gains_settled": settled},
            "derived": {"zeta_tail_over_delta": ratio, "rho_final_max": rho}}


def test_reading_counts_and_figure(tmp_path):
    grid = [_cell(0.0, 0.0, True, 0.3, 3.6, True), _cell(0.5, 0.0, False, 1.2, 3.9, True),
            _cell(0.0, 0.5, True, 0.31, 3.7, False),
            _cell(0.5, 0.5, None, None, None, None, status="failed")]
    results = [{"example": "noncollab", "n": 5, "bound": math.pi / 2,
                "bound_note": "omega_max = 1", "delay_loss": grid, "cells": 4,
                "period": [_period(0.02, True, 0.3, 3.6, True), _period(0.5, False, 1.4, 9.0,
                                                                         False)],
                "period_cells": 2}]
    text = rmap.reading(results, 40.0)
    summary = next(line for line in text.splitlines()
                   if line.startswith("| example 1 (noncollaborative) | 5 |"))
    # 2 of 4 cells reach delta (1 diverged); largest delay with delta at no loss 0, largest
    # loss with delta at no delay 0.5; 1 cell not settled; max rho 3.9; the bound
    assert summary == ("| example 1 (noncollaborative) | 5 | 2/4 (1 diverged) | 0 | 0.5 | "
                       "1/4 | 3.9 | – | 1.57 s |"), summary
    assert "| 50% | **yes**, 0.31, 3.7, d | diverged, –, –, – |" in text
    assert "| example 1 (noncollaborative) | 5 | yes / settled / 3.6 | no / drifting / 9 |" in text
    figure = tmp_path / "map.png"
    rmap.summary_figure(results, str(figure))
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]  # no temporary file left


def test_the_bound_is_drawn_where_it_falls_on_the_delay_axis():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots()
    try:
        rmap.overlay_for(math.pi / 2)(ax, "network.delay", [0.0, 0.5, 1.0, 1.6],
                                      "network.loss", [0.0, 0.5])
        (line,) = ax.lines
        x = line.get_xdata()
        assert math.isclose(x[0], 2 + (math.pi / 2 - 1.0) / 0.6) and x[0] == x[1]
        assert [t.get_text() for t in ax.texts] == [r"$\pi/(2\omega_{max})$ = 1.57 s"]
        for bound, axis in ((None, "network.delay"), (math.inf, "network.delay"),
                            (math.pi / 2, "network.loss"), (5.0, "network.delay")):
            other = fig.add_subplot(2, 2, 4)
            rmap.overlay_for(bound)(other, axis, [0.0, 0.5, 1.0, 1.6], "y", [0.0])
            assert not other.lines, (bound, axis)  # undefined, or off the axis
            other.remove()
    finally:
        plt.close(fig)


def test_alpha_is_reported_for_the_collaborative_example():
    cell = _cell(0.0, 0.0, True, 0.9, 5.4, False)
    cell["derived"]["alpha_final_max"] = 1.2
    results = [{"example": "collab", "n": 25, "bound": None, "bound_note": "A is Hurwitz",
                "delay_loss": [cell], "cells": 1, "period": [], "period_cells": 0}]
    text = rmap.reading(results, 40.0)
    assert "| example 2 (collaborative) | 25 | 1/1 | 0 | 0 | 1/1 | 5.4 | 1.2 | A is Hurwitz |" \
        in text
    assert "| 0% | **yes**, 0.9, 5.4 / 1.2, d |" in text
