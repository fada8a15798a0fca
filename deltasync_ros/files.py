"""How the package writes what it hands out: strict JSON and atomically replaced files."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile

import numpy as np


def clean_json(value):
    """``value`` with NaN/inf as None, numpy scalars and arrays as Python numbers and lists."""
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean_json(v) for v in value]
    if isinstance(value, np.ndarray):
        return clean_json(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def dumps_json(value, indent: int | None = None) -> str:
    """Strict JSON (NaN/inf as null, numpy scalars as numbers)."""
    return json.dumps(clean_json(value), indent=indent, allow_nan=False)


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


@contextlib.contextmanager
def atomic_path(path, suffix: str):
    """A temporary file next to ``path`` to write; on success it replaces ``path`` (with the
    umask's permissions), on failure it is removed: no half-written output."""
    folder = os.path.dirname(os.path.abspath(path))
    handle, tmp = tempfile.mkstemp(suffix=suffix, dir=folder)
    os.close(handle)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's file is private; our outputs are not
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
