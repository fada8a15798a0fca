"""Running a sweep: the cells on a process pool or a Dask cluster, resumable, one tidy table.

Finished cells are appended to ``OUT/cells.jsonl`` one JSON line each (a single write, then
fsync), keyed by the cell's hash, so a crashed or interrupted sweep loses at most the cells
that were running, and a rerun skips every finished cell. ``results.csv`` is rewritten
atomically from that store, in grid order, so a rerun that does no work gives the same bytes.
"""

from __future__ import annotations

import csv
import fcntl
import functools
import io
import json
import math
import os
import time

from deltasync_ros.errors import InputError, RunFailed, one_line
from deltasync_ros.files import atomic_path, clean_json

STORE = "cells.jsonl"
RESULTS = "results.csv"
LOCK = ".sweep.lock"


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """SHA-256 (20 hex digits) of the installed package's Python sources: the code that computed
    a cell. Stored in each cell's record, so that a resumed sweep can tell results of other code
    (the cell key leaves the code out on purpose: results stay shared across versions)."""
    import hashlib

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    digest = hashlib.sha256()
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d != "__pycache__")
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                digest.update(os.path.relpath(path, root).encode() + b"\0")
                with open(path, "rb") as handle:
                    digest.update(handle.read() + b"\0")
    return digest.hexdigest()[:20]
STATUSES = ("ok", "failed", "error")  # error: not the run's failure but ours; rerun on resume
FIXED_COLUMNS = ("cell", "status", "failure")
DERIVED_COLUMNS = ("zeta_tail_over_delta", "czeta_tail_over_delta", "rho_final_max",
                   "rho_final_min", "alpha_final_max", "alpha_final_min")


def default_workers(cells: int) -> int:
    """One worker per core but one (the sweep's own process and the machine need a core),
    at least 1, at most the cells to run."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(cells, cores - 1))


# -- one cell (runs in a worker process) -------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _design(model_protocol: str, text: str, base_dir: str):
    from deltasync_ros.design import synthesize
    from deltasync_ros.scenario import loads_scenario

    scenario = loads_scenario(text, base_dir=base_dir)
    return synthesize(scenario.model, scenario.protocol)


def run_cell(text: str, base_dir: str, engine: str) -> dict:
    """Run one resolved scenario; a divergence is a result ({"status": "failed"}), not an error.

    Only the scenario text travels, so a Dask worker on another machine needs the package, not
    the files (a ``table`` disturbance still reads its CSV from ``base_dir``).
    """
    import numpy as np

    from deltasync_ros.scenario import loads_scenario

    start = time.perf_counter()
    try:
        scenario = loads_scenario(text, base_dir=base_dir)
        marker = json.dumps({"model": [m.tolist() for m in (scenario.model.A, scenario.model.B,
                                                             scenario.model.C,
                                                             scenario.model.E)],
                             "protocol": repr(scenario.protocol)})
        design = _design(marker, text, base_dir)
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            if engine == "continuous":
                from deltasync_ros.run.continuous import run_continuous

                result = run_continuous(scenario, design)
            else:
                from deltasync_ros.run.lockstep import run_lockstep

                result = run_lockstep(scenario, design, keep_trajectory=False)
        failure = result.failure
        status = "ok" if failure is None else "failed"
        if isinstance(failure, KeyboardInterrupt):
            raise failure
        return {"status": status, "failure": None if failure is None else one_line(failure, 300),
                "summary": clean_json(result.summary), "wall_s": time.perf_counter() - start,
                "code": code_fingerprint()}
    except (RunFailed, InputError) as exc:
        return {"status": "failed", "failure": one_line(exc, 300), "summary": None,
                "wall_s": time.perf_counter() - start, "code": code_fingerprint()}
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # a bug: a row that says so; resume runs the cell again
        return {"status": "error", "failure": f"internal error: {type(exc).__name__}: "
                                              f"{one_line(exc, 200)}",
                "summary": None, "wall_s": time.perf_counter() - start}


# -- the store ---------------------------------------------------------------------------------
class Store:
    """OUT/cells.jsonl: one line per finished cell, appended atomically; locked while in use."""

    def __init__(self, folder: str):
        self.folder = folder
        self.path = os.path.join(folder, STORE)
        self._lock = os.open(os.path.join(folder, LOCK), os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._lock)
            raise InputError(f"out {folder}: another sweep is writing there now") from None
        self.records = self._read()

    def _read(self) -> dict:
        records = {}
        try:
            with open(self.path, "rb") as handle:
                data = handle.read()
        except FileNotFoundError:
            return records
        good = 0
        for line in data.split(b"\n"):
            if not line:
                good += 1
                continue
            try:
                record = json.loads(line)
                key = record["cell"]
            except (ValueError, KeyError, TypeError):
                break  # a line cut by a crash: it and anything after it are dropped
            if record.get("status") in ("ok", "failed"):
                records[key] = record
            good += len(line) + 1
        if good < len(data):  # cut the torn tail so that the next append starts a clean line
            with open(self.path, "r+b") as handle:
                handle.truncate(min(good, len(data)))
        return records

    def append(self, record: dict) -> None:
        line = (json.dumps(clean_json(record), allow_nan=False) + "\n").encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        if record["status"] in ("ok", "failed"):  # as the next reader will see it
            self.records[record["cell"]] = json.loads(line)

    def close(self) -> None:
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None


# -- the table ---------------------------------------------------------------------------------
def _cell_text(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, dict)):
        return json.dumps(value, sort_keys=True, separators=(",", ":"))
    return str(value)


def _flatten(summary: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in summary.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _finite(values) -> list:
    return [v for v in values or [] if isinstance(v, (int, float)) and math.isfinite(v)]


def derived(summary: dict | None) -> dict:
    """Columns computed from the summary: tail / delta, extremes of the final gains."""
    out = dict.fromkeys(DERIVED_COLUMNS)
    if not summary:
        return out
    delta = summary.get("delta")
    if delta and summary.get("max_zeta_tail") is not None:
        out["zeta_tail_over_delta"] = summary["max_zeta_tail"] / delta
    if delta and summary.get("max_czeta_tilde_tail") is not None:
        out["czeta_tail_over_delta"] = summary["max_czeta_tilde_tail"] / delta
    for gain in ("rho", "alpha"):
        values = _finite(summary.get(f"{gain}_final"))
        if values:
            out[f"{gain}_final_max"], out[f"{gain}_final_min"] = max(values), min(values)
    return out


def rows(spec, records: dict) -> list:
    """One dict per cell of the spec that has a record, in grid order."""
    table = []
    for cell in spec.cells:
        record = records.get(cell.key)
        if record is None:
            continue
        row = dict(zip(spec.axis_names, cell.values, strict=True))
        row.update(cell=cell.key, status=record["status"], failure=record.get("failure"))
        summary = record.get("summary") or {}
        row["summary"] = _flatten(summary)
        row["derived"] = derived(summary)
        table.append(row)
    return table


def write_csv(spec, records: dict, path: str) -> list:
    """results.csv: axis values, cell, status, failure, every summary key (nested ones as
    ``parent.key``), then the derived columns. Written atomically; returns the rows."""
    table = rows(spec, records)
    summary_keys = []
    for row in table:
        for key in row["summary"]:
            if key not in summary_keys:
                summary_keys.append(key)
    # a summary key spelled like an axis (both dotted) gets a prefix: column names are unique
    shown_keys = [f"summary.{k}" if k in spec.axis_names or k in FIXED_COLUMNS else k
                  for k in summary_keys]
    columns = [*spec.axis_names, *FIXED_COLUMNS, *shown_keys, *DERIVED_COLUMNS]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in table:
        values = [row[name] for name in spec.axis_names]
        values += [row[name] for name in FIXED_COLUMNS]
        values += [row["summary"].get(key) for key in summary_keys]
        values += [row["derived"][key] for key in DERIVED_COLUMNS]
        writer.writerow([_cell_text(v) for v in values])
    with atomic_path(path, ".csv") as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as handle:
            handle.write(buffer.getvalue())
    return table


def _worker_signals() -> None:
    """Ctrl-C is the sweep's to handle: its workers finish or are cancelled, never torn."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


# -- the run -----------------------------------------------------------------------------------
class Outcome:
    """What ``run_sweep`` did: cells run now, reused, failed, and the table's rows."""

    def __init__(self):
        self.ran = self.reused = self.failed = self.errors = 0
        self.stale = 0  # reused cells whose record names other code (or none: older stores)
        self.rows = []
        self.interrupted = False
        self.wall_s = 0.0


def _executor(workers: int, dask: str | None):
    """(submit(fn, *args) -> future, wait(pending, timeout) -> (done, pending), close(now)) of
    the chosen backend; close(now=True) drops the running cells (Ctrl-C)."""
    if dask is not None:
        try:
            from distributed import Client, LocalCluster
            from distributed import wait as dask_wait
        except ImportError as exc:  # pragma: no cover - distributed is pinned
            raise InputError(f"--dask: dask.distributed is not installed ({exc})") from None
        cluster = None
        try:
            if dask == "local":
                cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
                client = Client(cluster)
            else:
                client = Client(dask, timeout=10)
        except (OSError, TimeoutError, ValueError) as exc:
            if cluster is not None:
                cluster.close()
            raise InputError(f"--dask {dask}: cannot connect: {one_line(exc, 200)}") from None

        def wait(pending, timeout):
            try:
                done, rest = dask_wait(list(pending), timeout=timeout,
                                       return_when="FIRST_COMPLETED")
            except TimeoutError:
                return set(), set(pending)
            return set(done), set(rest)

        def close(now=False):
            client.close()
            if cluster is not None:
                cluster.close()

        return (lambda fn, *a: client.submit(fn, *a, pure=False)), wait, close
    if workers <= 1:
        class Done:  # in-process: each cell runs when it is waited for
            def __init__(self, fn, args):
                self.fn, self.args = fn, args

            def result(self):
                return self.fn(*self.args)

            def cancel(self):
                return True

        def wait(pending, timeout):
            first = min(pending, key=lambda future: future.order)
            return {first}, set(pending) - {first}

        count = iter(range(1 << 62))

        def submit(fn, *args):
            future = Done(fn, args)
            future.order = next(count)
            return future

        return submit, wait, (lambda now=False: None)
    import concurrent.futures as cf
    import multiprocessing

    pool = cf.ProcessPoolExecutor(max_workers=workers, initializer=_worker_signals,
                                  mp_context=multiprocessing.get_context("spawn"))

    def wait(pending, timeout):
        done, rest = cf.wait(pending, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return set(done), set(rest)

    def close(now=False):
        if now:  # our own workers: the cells they run are dropped, a rerun resumes them
            for process in list(getattr(pool, "_processes", {}).values()):
                process.terminate()
        pool.shutdown(wait=True, cancel_futures=True)

    return pool.submit, wait, close


def run_sweep(spec, *, workers: int | None = None, dask: str | None = None, progress=None,
              stop=None, figures: bool = True, recompute_stale: bool = False) -> Outcome:
    """Run every cell of ``spec`` not yet in OUT/cells.jsonl, then write results.csv and the
    figures. ``stop`` (an Event-like) ends it early: running cells are dropped, finished
    ones stay (a rerun resumes). A stored cell computed by other code (its record's ``code``
    is not ``code_fingerprint()``) is reused and counted in ``Outcome.stale``, or run again
    with ``recompute_stale``; its new record then supersedes the old line."""
    os.makedirs(spec.out, exist_ok=True)
    store = Store(spec.out)
    outcome = Outcome()
    start = time.perf_counter()
    try:
        errors = {}  # this run's internal errors: in the table, not in the store
        todo = []
        seen = set()
        here = code_fingerprint()
        for cell in spec.cells:
            record = store.records.get(cell.key)
            stale = record is not None and record.get("code") != here
            if record is not None and not (stale and recompute_stale):
                outcome.reused += 1
                outcome.stale += stale
            elif cell.key not in seen:  # two axis values can resolve to one scenario
                seen.add(cell.key)
                todo.append(cell)
        if progress is not None:
            progress.total = len(todo)
        if todo:
            count = default_workers(len(todo)) if workers is None else max(1, int(workers))
            submit, wait, close = _executor(count, dask)
            futures = {}
            interrupted = False
            try:
                for cell in todo:
                    futures[submit(run_cell, cell.text, spec.base_dir, spec.engine)] = cell
                pending = set(futures)
                done_count = 0
                while pending:
                    if stop is not None and stop.is_set():
                        interrupted = True
                        break
                    done, pending = wait(pending, 0.5)
                    for future in done:
                        cell = futures[future]
                        result = future.result()
                        record = {"cell": cell.key, "axes": dict(zip(spec.axis_names,
                                                                     cell.values, strict=True)),
                                  **result}
                        store.append(record)
                        if result["status"] == "error":
                            errors[cell.key] = record
                        outcome.ran += 1
                        outcome.failed += result["status"] == "failed"
                        outcome.errors += result["status"] == "error"
                        done_count += 1
                        if progress is not None:
                            progress(done_count, len(todo), time.perf_counter() - start)
            except KeyboardInterrupt:
                interrupted = True
            finally:
                for future in futures:
                    future.cancel()
                close(now=interrupted)
            outcome.interrupted = interrupted
        outcome.rows = write_csv(spec, {**errors, **store.records},
                                 os.path.join(spec.out, RESULTS))
        if figures and outcome.rows:
            from deltasync_ros.sweep.figures import sweep_figures

            sweep_figures(spec, outcome.rows)
    finally:
        store.close()
    outcome.wall_s = time.perf_counter() - start
    return outcome
