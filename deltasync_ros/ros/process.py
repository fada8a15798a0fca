"""Start-up and shutdown of a runtime node process, shared by agent_node and supervisor_node.

rclpy without its signal handlers: SIGINT/SIGTERM set ``interrupted`` on the running object, so
its loop ends cleanly; bad input is one line and exit 2; the nodes are destroyed on the way out.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import rclpy
import rclpy.executors
from rclpy.signals import SignalHandlerOptions

from deltasync_ros.errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_OK, InputError


def process_age() -> float | None:
    """Seconds since this process started (its exec, from /proc), None where unknown."""
    try:
        with open("/proc/self/stat", encoding="ascii") as handle:
            started = int(handle.read().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - started / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class StartupClock:
    """Where a node process's start-up went: at each named mark, [seconds since its exec, CPU
    seconds used by then] (reported in "ready" and in the supervisor's "started" event)."""

    def __init__(self):
        self.marks = {}

    def mark(self, name: str) -> None:
        age = process_age()
        self.marks[name] = [None if age is None else round(age, 3),
                            round(time.process_time(), 3)]


CLOCK = StartupClock()


def node_main(prog: str, args, build) -> int:
    """Run one node process: ``build(argv, nodes)`` creates the nodes (appending them to
    ``nodes``) and returns the object whose ``run()`` gives the exit code, or an exit code."""
    argv = list(sys.argv if args is None else args)
    CLOCK.mark("imported")
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    running = None
    nodes = []

    def interrupt(signum, frame):
        if running is None:
            raise KeyboardInterrupt
        running.interrupted = True

    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    try:
        built = build(argv, nodes)
        if isinstance(built, int):
            return built
        running = built
        return running.run()
    except InputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except rclpy.executors.ExternalShutdownException:
        return EXIT_OK
    finally:
        for node in nodes:
            try:
                node.destroy_node()
            except Exception:
                pass
        rclpy.try_shutdown()
