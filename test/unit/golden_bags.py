"""Golden bags: small bags written with a frozen clock, kept in test/data/ to pin the bag bytes.

Regenerate them only when a change of the bag bytes is intended (a new field, a new record),
and say so in the commit: ``.venv/bin/python test/unit/golden_bags.py --write``.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "test" / "data"
# name -> (scenario, horizon): two short paper runs through the lock-step engine
RUNS = {
    "noncollab_vicsek_n5": ("config/paper/noncollab_vicsek_n5.yaml", 0.1),
    "collab_vicsek_n5": ("config/paper/collab_vicsek_n5.yaml", 0.1),
}
SYNTHETIC = "synthetic_n3"  # writer calls with exact values: no design, no arithmetic
NAMES = (*RUNS, SYNTHETIC)
FROZEN_NS = 1_700_000_000_000_000_000


@contextlib.contextmanager
def frozen_clock():
    """Wall-clock fields (created/closed times, wall_s, the git revision) fixed: bytes repeat."""
    from deltasync_ros.bag import BagWriter

    writer_module = sys.modules[BagWriter.__module__]
    saved = time.time_ns, time.gmtime, time.perf_counter, writer_module._git_revision
    real_gmtime = time.gmtime
    time.time_ns = lambda: FROZEN_NS
    time.perf_counter = lambda: 0.0  # the run summary's wall_s
    time.gmtime = lambda *_: real_gmtime(FROZEN_NS // 1_000_000_000)
    writer_module._git_revision = lambda: "0" * 40
    try:
        yield
    finally:
        time.time_ns, time.gmtime, time.perf_counter, writer_module._git_revision = saved


def _write_run(path: Path, scenario_path: str, t_final: float) -> None:
    from deltasync_ros.bag import BagWriter
    from deltasync_ros.design import synthesize
    from deltasync_ros.run.lockstep import run_lockstep
    from deltasync_ros.scenario import loads_scenario

    source = ROOT / scenario_path
    scenario = loads_scenario(source.read_text(), name=source.stem, source=scenario_path,
                              base_dir=str(source.parent))
    design = synthesize(scenario.model, scenario.protocol)
    writer = BagWriter.for_run(path, scenario, design, engine="lockstep", t_final=t_final,
                               flush_wall_s=1e9)
    result = None
    try:
        result = run_lockstep(scenario, design, t_final=t_final, keep_trajectory=False,
                              sink=writer)
    finally:
        writer.close_with(result)


def _write_synthetic(path: Path) -> None:
    from deltasync_ros.bag import BagLayout, BagWriter

    layout = BagLayout(n_agents=3, protocol="collaborative", p=1, n=2, q=1, nodes_per_step=3,
                       dt=0.01)
    writer = BagWriter(path, layout, metadata={"format": "golden", "N": "3"},
                       attachments=[("scenario.yaml", "application/yaml", b"name: golden\n")],
                       chunk_sim_s=0.05, flush_wall_s=1e9)
    agents = np.arange(1.0, 4.0)
    for k in range(13):
        t = k * 0.01
        outputs = {"y": (agents * 0.5 + k)[:, None], "xhat": np.stack([agents, -agents * k], 1)}
        telemetry = {"zeta": (agents - k * 0.25)[:, None], "zeta_norm": agents * 0.125,
                     "rho": agents + k, "alpha": agents * 2.0 ** -k,
                     "czeta_tilde_norm": np.full(3, 0.75)}
        writer.sample(k, t, outputs, telemetry)
        if k == 6:
            writer.event(t, "fault", agent=2, detail="golden")
        if k < 12:
            writer.disturbance(k, (t, t + 0.005, t + 0.01), np.full((3, 3, 1), k / 8.0))
    writer.close({"delta_met": True, "final_rho": [1.5, 2.5, float("nan")]}, "ok")


def write_golden(name: str, path: Path) -> None:
    """Write the golden bag ``name`` to ``path`` with the current code and a frozen clock."""
    with frozen_clock():
        if name == SYNTHETIC:
            _write_synthetic(path)
        else:
            _write_run(path, *RUNS[name])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true",
                        help="overwrite the golden bags in test/data/ (deliberately)")
    args = parser.parse_args()
    if not args.write:
        parser.error("nothing to do without --write (the check is test_bag_bytes.py)")
    DATA.mkdir(parents=True, exist_ok=True)
    for name in NAMES:
        out = DATA / f"{name}.mcap"
        write_golden(name, out)
        print(f"{out.relative_to(ROOT)}: {out.stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
