"""``deltasync sweep``: a 2x2 grid equal to the runs it stands for, resume, failures as rows,
bad specs refused (exit 2, nothing written), the process pool and a Dask LocalCluster."""

from __future__ import annotations

import csv
import io
import json
import os
import time
from contextlib import redirect_stderr, redirect_stdout

import pytest

from deltasync_ros.cli.main import main
from deltasync_ros.sweep import load_spec, run_sweep
from deltasync_ros.sweep.runner import RESULTS, STORE, Store, code_fingerprint

TIMING = ("wall_s", "steps_per_s")


def _spec(tmp_path, paper, body: str, name: str = "spec.yaml") -> str:
    path = tmp_path / name
    path.write_text(f"scenario: {paper('noncollab_vicsek_n5')}\n" + body)
    return str(path)


GRID = """\
t_final: 2
axes:
  simulation.dt: [0.01, 0.02]
  protocol.d: [0.5, 0.2]
out: {out}
"""


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def _table(path) -> list:
    with open(path, newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def test_grid_rows_are_the_runs_they_stand_for(tmp_path, paper):
    import dataclasses

    from deltasync_ros.design import synthesize
    from deltasync_ros.run.lockstep import run_lockstep
    from deltasync_ros.scenario import load_scenario

    out = tmp_path / "out"
    spec = load_spec(_spec(tmp_path, paper, GRID.format(out=out)))
    outcome = run_sweep(spec, workers=1, figures=True)
    assert (outcome.ran, outcome.reused, outcome.failed) == (4, 0, 0)
    rows = _table(out / RESULTS)
    assert [r["simulation.dt"] for r in rows] == ["0.01", "0.01", "0.02", "0.02"]
    assert [r["protocol.d"] for r in rows] == ["0.5", "0.2", "0.5", "0.2"]
    header = list(rows[0])
    assert header[:5] == ["simulation.dt", "protocol.d", "cell", "status", "failure"]
    base = load_scenario(paper("noncollab_vicsek_n5"))
    for row in rows:  # each row is the summary of the scenario with the axis values set
        sim = dataclasses.replace(base.simulation, dt=float(row["simulation.dt"]), t_final=2.0)
        protocol = dataclasses.replace(base.protocol, d=float(row["protocol.d"]))
        scenario = dataclasses.replace(base, simulation=sim, protocol=protocol)
        summary = run_lockstep(scenario, synthesize(scenario.model, protocol),
                               keep_trajectory=False).summary
        for key, value in summary.items():
            if key in TIMING:
                continue
            text = row[key]
            if isinstance(value, bool):
                assert text == ("true" if value else "false"), key
            elif isinstance(value, float):
                assert float(text) == value, key  # repr: the same bits
            elif isinstance(value, list):
                assert json.loads(text) == value, key
            elif value is None:
                assert text == "", key
            else:
                assert text == str(value), key
        assert float(row["zeta_tail_over_delta"]) == summary["max_zeta_tail"] / summary["delta"]
        assert float(row["rho_final_max"]) == max(summary["rho_final"])
    # the verdict differs across d (delta 1.47 vs 0.93): the grid is not constant
    assert {r["coherent"] for r in rows} == {"true", "false"}
    assert (out / "sweep.png").stat().st_size > 0


def test_resume_does_no_work_and_gives_the_same_csv(tmp_path, paper):
    out = tmp_path / "out"
    path = _spec(tmp_path, paper, GRID.format(out=out))
    code, stdout, _ = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert code == 0, stdout
    first = (out / RESULTS).read_bytes()
    started = time.perf_counter()
    code, stdout, _ = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert code == 0
    assert "0 run now, 4 reused" in stdout
    assert (out / RESULTS).read_bytes() == first
    assert time.perf_counter() - started < 30  # no run: only the spec's validation
    # a crash in the middle of an append: the torn line is dropped, exactly that cell reruns
    store = out / STORE
    lines = store.read_bytes().split(b"\n")
    store.write_bytes(b"\n".join(lines[:3]) + b"\n" + lines[3][:40])
    spec = load_spec(path)
    outcome = run_sweep(spec, workers=1, figures=False)
    assert (outcome.ran, outcome.reused) == (1, 3)
    again, before = _table(out / RESULTS), list(csv.DictReader(io.StringIO(first.decode())))
    for new, old in zip(again, before, strict=True):
        assert {k: v for k, v in new.items() if k not in TIMING} == \
            {k: v for k, v in old.items() if k not in TIMING}
    assert len(store.read_bytes().split(b"\n")) == 5  # 4 records and the final newline


def test_cells_of_other_code_are_reused_with_a_warning_or_recomputed(tmp_path, paper):
    out = tmp_path / "out"
    path = _spec(tmp_path, paper, GRID.format(out=out))
    code, _, _ = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert code == 0
    store = out / STORE
    records = [json.loads(line) for line in store.read_text().splitlines()]
    assert {r["code"] for r in records} == {code_fingerprint()}
    assert len(code_fingerprint()) == 20
    # two cells as an older deltasync_ros left them: another fingerprint, and none at all
    records[0]["code"] = "0" * 20
    del records[2]["code"]
    store.write_text("".join(json.dumps(r) + "\n" for r in records))
    code, stdout, stderr = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert code == 0 and "0 run now, 4 reused" in stdout
    assert "warning: 2 reused cells were computed by other code" in stderr
    code, stdout, stderr = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures",
                                "--recompute-stale")
    assert code == 0 and "2 run now, 2 reused" in stdout and "warning" not in stderr
    reader = Store(str(out))
    latest = reader.records  # the new lines supersede the stale ones
    reader.close()
    assert len(latest) == 4 and {r["code"] for r in latest.values()} == {code_fingerprint()}
    code, stdout, stderr = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert "0 run now, 4 reused" in stdout and "warning" not in stderr


def test_a_diverging_cell_is_a_row_with_its_failure(tmp_path, paper):
    out = tmp_path / "out"
    path = _spec(tmp_path, paper, f"""\
t_final: 0.2
axes:
  simulation.divergence_bound: [1.0e+8, 1.0]
out: {out}
""")
    code, stdout, _ = _cli("sweep", path, "--workers", "1", "--quiet")
    assert code == 0, stdout  # a failed run is a result of the sweep
    rows = _table(out / RESULTS)
    assert [r["status"] for r in rows] == ["ok", "failed"]
    assert "diverged" in rows[1]["failure"]
    assert rows[1]["coherent"] == "false" and rows[0]["failure"] == ""
    spec = load_spec(path)
    assert run_sweep(spec, workers=1, figures=False).ran == 0  # a failure is not rerun


@pytest.mark.parametrize("body, message", [
    ("axes: {simulation.dt: [0.01]}\n", "out: missing"),
    ("out: x\n", "axes: missing"),
    ("axes: {simulation.dt: 0.01}\nout: x\n", "axes.simulation.dt: expected a non-empty list"),
    ("axes: {simulation.dt: []}\nout: x\n", "expected a non-empty list"),
    ("axes: {graph..n: [5]}\nout: x\n", "expected a dotted scenario key"),
    ("axes: {graph.n: [5, -1]}\nout: x\n", "cell (graph.n=-1): graph.n"),
    ("axes: {graph.n: [5, 5]}\nout: x\n", "given twice"),
    ("axes: {model.A.x: [1]}\nout: x\n", "axes.model.A.x: model.A is a list"),
    ("axes: {graph: [{kind: vicsek}], graph.n: [5]}\nout: x\n", "overlaps axes.graph"),
    ("axes: {nonsense.key: [1]}\nout: x\n", "cell (nonsense.key=1): scenario.nonsense"),
    ("axes: {simulation.dt: [0.03]}\nt_final: 1\nout: x\n", "expected a divisor of t_final"),
    ("axes: {simulation.dt: [0.01]}\nt_final: -1\nout: x\n", "t_final: expected a number > 0"),
    ("axes: {simulation.dt: [0.01]}\nout: x\nengine: ros\n", "engine: expected one of"),
    ("axes: {simulation.dt: [0.01]}\nout: x\ncolour: red\n", "colour: unknown key"),
    ("axes: {protocol.d: [.nan]}\nout: x\n", "expected finite values"),
    ("axes: {network.delay: [0, 0.1]}\nout: x\nengine: continuous\n",
     "cell (network.delay=0): engine: continuous refuses a network section"),
])
def test_bad_specs_are_one_line_and_write_nothing(tmp_path, paper, body, message):
    path = _spec(tmp_path, paper, body)
    before = set(os.listdir(tmp_path))
    code, stdout, stderr = _cli("sweep", path, "--quiet")
    assert code == 2
    assert stdout == ""
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert message in stderr
    assert set(os.listdir(tmp_path)) == before


def test_bad_spec_files_and_options(tmp_path, paper):
    missing = tmp_path / "spec.yaml"
    missing.write_text("scenario: nowhere.yaml\naxes: {protocol.d: [1]}\nout: x\n")
    code, _, stderr = _cli("sweep", str(missing))
    assert code == 2 and "nowhere.yaml" in stderr and len(stderr.splitlines()) == 1
    code, _, stderr = _cli("sweep", str(tmp_path / "absent.yaml"))
    assert code == 2 and len(stderr.splitlines()) == 1
    blocked = tmp_path / "file"
    blocked.write_text("")
    path = _spec(tmp_path, paper, f"axes: {{protocol.d: [1]}}\nout: {blocked}\n", "s2.yaml")
    code, _, stderr = _cli("sweep", path)
    assert code == 2 and "not a folder" in stderr
    code, _, stderr = _cli("sweep", path, "--workers", "0")
    assert code == 2 and "--workers" in stderr


def test_the_issue_spec_network_delay_by_loss(tmp_path, paper):
    # the minimal spec of the README: network keys on a scenario without a network section
    out = tmp_path / "out"
    path = _spec(tmp_path, paper, f"""\
t_final: 1
axes:
  network.delay: [0, 0.1]
  network.loss: [0, 0.5]
out: {out}
""")
    code, stdout, stderr = _cli("sweep", path, "--workers", "1", "--quiet", "--no-figures")
    assert code == 0, stderr
    rows = _table(out / RESULTS)
    assert [(r["network.delay"], r["network.loss"]) for r in rows] == [
        ("0", "0"), ("0", "0.5"), ("0.1", "0"), ("0.1", "0.5")]
    for row in rows:
        lost = float(row["network.lost_fraction"])
        if row["network.loss"] == "0":
            assert lost == 0.0
        else:
            assert 0.4 < lost < 0.6  # 400 samples of p = 0.5
        age = int(row["network.max_sample_age"])
        assert age >= (10 if row["network.delay"] == "0.1" else 0)


def test_a_stopped_sweep_keeps_its_finished_cells(tmp_path, paper):
    import threading

    out = tmp_path / "out"
    spec = load_spec(_spec(tmp_path, paper, GRID.format(out=out)))
    stop = threading.Event()

    def progress(done, total, wall):
        stop.set()  # Ctrl-C after the first cell

    outcome = run_sweep(spec, workers=1, progress=progress, stop=stop, figures=False)
    assert outcome.interrupted and outcome.ran == 1
    assert len(_table(out / RESULTS)) == 1
    outcome = run_sweep(spec, workers=1, figures=False)
    assert (outcome.ran, outcome.reused) == (3, 1)


def test_one_sweep_per_out_folder(tmp_path):
    first = Store(str(tmp_path))
    try:
        with pytest.raises(Exception, match="another sweep"):
            Store(str(tmp_path))
    finally:
        first.close()


def test_process_pool_and_dask_give_the_in_process_rows(tmp_path, paper):
    def table(out):
        return [{k: v for k, v in r.items() if k not in TIMING} for r in _table(out / RESULTS)]

    body = """\
t_final: 0.3
axes:
  simulation.seed: [1, 2]
out: {out}
"""
    serial = tmp_path / "serial"
    run_sweep(load_spec(_spec(tmp_path, paper, body.format(out=serial), "a.yaml")), workers=1,
              figures=False)
    pool = tmp_path / "pool"
    outcome = run_sweep(load_spec(_spec(tmp_path, paper, body.format(out=pool), "b.yaml")),
                        workers=2, figures=False)
    assert outcome.ran == 2
    assert table(pool) == table(serial)
    dask = tmp_path / "dask"
    outcome = run_sweep(load_spec(_spec(tmp_path, paper, body.format(out=dask), "c.yaml")),
                        workers=1, dask="local", figures=False)
    assert outcome.ran == 2
    assert table(dask) == table(serial)
