"""The machine's registry of live runs: how ``deltasync watch`` finds a run, and how a run name
is kept unique.

A launch claims ``RUNS_DIR/<run_id>.json`` with an exclusive ``flock`` held for the whole run
and writes its identity into it (domain id, namespace, bag path, N, delta, ...). A run is live
exactly while that lock is held; the kernel drops it when the launcher dies, so a crash never
leaves a run that looks live. Pure Python (no rclpy).
"""

from __future__ import annotations

import fcntl
import json
import os

from deltasync_ros.errors import InputError

RUNS_DIR = "/tmp/deltasync-runs"


def _path(run_id: str, folder: str) -> str:
    return os.path.join(folder, f"{run_id}.json")


class RunClaim:
    """An exclusive claim on a run id among the live runs of this machine."""

    def __init__(self, run_id: str, folder: str = RUNS_DIR):
        self.run_id, self.folder = run_id, folder
        os.makedirs(folder, exist_ok=True)
        path = _path(run_id, folder)
        for _attempt in range(10):
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise InputError(f"--run-id {run_id}: a run of that name is live on this "
                                 f"machine (deltasync watch --run {run_id} shows it)") from None
            try:  # a releasing run may have unlinked the file we locked: lock the new one
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except OSError:
                same = False
            if same:
                self.fd, self.path = fd, path
                return
            os.close(fd)
        raise InputError(f"--run-id {run_id}: could not claim {path}")

    def publish(self, identity: dict) -> None:
        """Write the run's identity (JSON) for ``live_runs`` readers."""
        data = json.dumps({"run_id": self.run_id, **identity}, sort_keys=True).encode()
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, data, 0)

    def release(self) -> None:
        if getattr(self, "fd", None) is None:
            return
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self.fd)
        self.fd = None


def live_runs(folder: str = RUNS_DIR) -> list:
    """The identities of the runs live on this machine (oldest first)."""
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return []
    runs = []
    for name in names:
        if not name.endswith(".json"):
            continue
        path = os.path.join(folder, name)
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except OSError:  # held: the run is live
                text = os.pread(fd, 1 << 20, 0)
                try:
                    identity = json.loads(text)
                except ValueError:
                    continue  # being written: the next refresh sees it
                if isinstance(identity, dict) and identity.get("run_id"):
                    runs.append(identity)
            else:
                fcntl.flock(fd, fcntl.LOCK_UN)  # stale (not live): leave it to its next claim
        finally:
            os.close(fd)
    runs.sort(key=lambda r: r.get("started", 0))
    return runs


def find_run(run_id: str | None = None, domain_id: int | None = None,
             folder: str = RUNS_DIR) -> dict | None:
    """The live run named ``run_id`` (and/or in ``domain_id``); InputError when the choice is
    ambiguous; None when no live run matches."""
    runs = [r for r in live_runs(folder)
            if (run_id is None or r.get("run_id") == run_id)
            and (domain_id is None or r.get("domain_id") == domain_id)]
    if len(runs) > 1:
        names = ", ".join(f"{r['run_id']} (domain {r.get('domain_id')})" for r in runs)
        raise InputError(f"{len(runs)} live runs: {names}; choose one with --run NAME")
    return runs[0] if runs else None


def is_live(run_id: str, folder: str = RUNS_DIR) -> bool:
    """Whether a run of that id holds its claim on this machine now."""
    try:
        fd = os.open(_path(run_id, folder), os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return False
    finally:
        os.close(fd)
