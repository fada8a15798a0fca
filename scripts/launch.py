#!/usr/bin/env python3
"""Thin wrapper: ``scripts/launch.py SCENARIO [options]`` is ``deltasync launch SCENARIO
[options]``, the distributed ROS 2 run (see ``deltasync launch --help``)."""

import os
import sys

REPO_ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
VENV_PYTHON = os.path.join(REPO_ROOT, ".venv", "bin", "python")
try:  # the runtime needs the ROS wheels of the README's .venv (its python spawns the nodes)
    import rclpy  # noqa: F401
except ImportError:
    venv = os.path.realpath(os.path.join(REPO_ROOT, ".venv"))
    if os.path.exists(VENV_PYTHON) and os.path.realpath(sys.prefix) != venv:
        os.execv(VENV_PYTHON, [VENV_PYTHON, *sys.argv])
    raise
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from deltasync_ros.cli.main import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["launch", *sys.argv[1:]]))
