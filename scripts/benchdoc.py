"""The bench scripts' ``--doc`` option: what a bench prints also becomes its section of
docs/benchmarks.md (between ``<!-- begin NAME -->`` and ``<!-- end NAME -->``)."""

from __future__ import annotations

import contextlib
import io
import os
import platform
import shlex
import sys
import time

DOC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "benchmarks.md")


class _Tee(io.TextIOBase):
    def __init__(self, stream):
        self.stream, self.text = stream, io.StringIO()

    def write(self, data):
        self.text.write(data)
        return self.stream.write(data)

    def flush(self):
        self.stream.flush()


def write_section(name: str, body: str, path: str = DOC) -> None:
    """Replace the section ``name`` of docs/benchmarks.md with ``body`` (appended if absent)."""
    begin, end = f"<!-- begin {name} -->", f"<!-- end {name} -->"
    with open(path, encoding="utf-8") as handle:
        text = handle.read()
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        head, rest = text.split(begin, 1)
        text = head + block + rest.split(end, 1)[1]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.replace(tmp, path)


@contextlib.contextmanager
def recorded(name: str, enabled: bool):
    """Run the bench; with ``enabled``, its printed output becomes section ``name``."""
    if not enabled:
        yield
        return
    tee = _Tee(sys.stdout)
    sys.stdout = tee
    try:
        yield
    finally:
        sys.stdout = tee.stream
    command = " ".join(shlex.quote(a) for a in [f"scripts/{name}", *sys.argv[1:]])
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    head = (f"`{command}` on {platform.node() or 'this machine'} ({os.cpu_count()} cores, "
            f"Python {platform.python_version()}), {stamp}:")
    write_section(name, f"{head}\n\n```\n{tee.text.getvalue().rstrip()}\n```")
