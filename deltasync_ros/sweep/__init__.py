"""``deltasync sweep``: a grid of scenario variations, run in parallel, resumable, one table.

``spec`` validates a sweep spec and builds its cells, ``runner`` runs them (a local process
pool or Dask) into ``OUT/cells.jsonl`` and ``OUT/results.csv``, ``figures`` draws the maps.
"""

from deltasync_ros.sweep.runner import run_sweep
from deltasync_ros.sweep.spec import SpecError, SweepSpec, load_spec

__all__ = ["SpecError", "SweepSpec", "load_spec", "run_sweep"]
