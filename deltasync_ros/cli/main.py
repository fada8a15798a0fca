"""Entry point of the ``deltasync`` console script: argument parsing, exit codes, the last guard.

Exit codes (``errors.EXIT_*``): 0 success, 1 the run failed, 2 bad input (usage, a scenario,
a violated assumption), 130 interrupted (SIGINT or SIGTERM). Every error is one line on stderr.
Anything that escapes as another exception is a bug: it is reported as one line "internal
error: ...; please report" with exit 1, and with its traceback only when ``DELTASYNC_DEBUG=1``.

This module imports only the standard library (and ``errors``) at load time, so that an
interrupt during the (slow) imports of numpy and scipy is already inside the guard.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading

from deltasync_ros.errors import (
    EXIT_FAILED,
    EXIT_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    RunInterrupted,
    one_line,
)

DEBUG_VARIABLE = "DELTASYNC_DEBUG"


class OneLineParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2): the verb, the problem, where to look
    (also the scripts' parser)."""

    def error(self, message: str):
        self.exit(EXIT_INPUT, f"{self.prog}: error: {one_line(message)} "
                              f"(see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    from deltasync_ros import __version__
    from deltasync_ros.cli import cleanup, design, host, inspect, launch, simulate, sweep, watch

    parser = OneLineParser(
        prog="deltasync",
        description="Scale-free delta-level coherent output synchronization (adaptive protocols).",
    )
    parser.add_argument("--version", action="version", version=f"deltasync {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    # rclpy only when run
    for module in (design, simulate, launch, host, inspect, watch, cleanup, sweep):
        module.add_parser(verbs)
    return parser


def _terminate(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _one_line_warnings(verb: str):
    """Any Python warning that still reaches the user is one line naming its category."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"deltasync {verb}: warning: {category.__name__}: {one_line(message, 200)}",
              file=sys.stderr)

    warnings.showwarning = show


def _say(verb: str, kind: str, exc) -> None:
    print(f"deltasync {verb}: {kind}{one_line(exc)}", file=sys.stderr)


def main(argv=None) -> int:
    """Run ``deltasync``; returns the process exit code."""
    debug = os.environ.get(DEBUG_VARIABLE) == "1"
    verb = "?"
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)  # SIGTERM ends a run like SIGINT: exit 130
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        verb = args.verb
        from deltasync_ros.errors import InputError, RunFailed

        _one_line_warnings(verb)
        try:
            return int(args.run(args) or EXIT_OK)
        except InputError as exc:
            _say(verb, "error: ", exc)
            return EXIT_INPUT
        except RunFailed as exc:
            _say(verb, "run failed: ", exc)
            return EXIT_FAILED
    except KeyboardInterrupt as exc:
        if argv is None and threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):  # one interrupt ends it: no second
                signal.signal(signum, signal.SIG_IGN)
        detail = one_line(exc) if isinstance(exc, RunInterrupted) else ""  # where it stopped
        print(f"deltasync {verb}: interrupted" + (f" {detail}" if detail else ""),
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # stdout closed early (| head): nothing more to say
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except OSError:
            pass
        return EXIT_OK
    except SystemExit:
        raise
    except MemoryError:
        print(f"deltasync {verb}: run failed: out of memory", file=sys.stderr)
        return EXIT_FAILED
    except OSError as exc:  # an output that cannot be written (a full disk, a lost mount)
        if debug:
            raise
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        _say(verb, "run failed: ", f"{where}{exc.strerror or type(exc).__name__}")
        return EXIT_FAILED
    except Exception as exc:
        if debug:
            raise
        _say(verb, "internal error: ", f"{type(exc).__name__}: {one_line(exc, 200)}; please "
                                       f"report it (set {DEBUG_VARIABLE}=1 for the traceback)")
        return EXIT_FAILED


def console() -> None:
    sys.exit(main())


if __name__ == "__main__":
    console()
