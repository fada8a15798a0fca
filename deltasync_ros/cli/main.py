"""Entry point of the ``deltasync`` console script: argument parsing and exit codes.

Exit codes (``errors.EXIT_*``): 0 success, 1 the run failed, 2 bad input (usage, a
scenario, a violated assumption), 130 interrupted. Errors are one line on stderr.
"""

from __future__ import annotations

import argparse
import sys

from deltasync_ros import __version__
from deltasync_ros.errors import (
    EXIT_FAILED,
    EXIT_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    InputError,
    RunFailed,
)


def build_parser() -> argparse.ArgumentParser:
    from deltasync_ros.cli import design, inspect, launch, simulate, watch

    parser = argparse.ArgumentParser(
        prog="deltasync",
        description="Scale-free delta-level coherent output synchronization (adaptive protocols).",
    )
    parser.add_argument("--version", action="version", version=f"deltasync {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    for module in (design, simulate, launch, inspect, watch):  # rclpy only when run
        module.add_parser(verbs)
    return parser


def main(argv=None) -> int:
    """Run ``deltasync``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or EXIT_OK)
    except InputError as exc:
        print(f"deltasync {args.verb}: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except RunFailed as exc:
        print(f"deltasync {args.verb}: run failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt as exc:
        detail = str(exc)  # RunInterrupted: where the run stopped
        print(f"deltasync {args.verb}: interrupted" + (f" {detail}" if detail else ""),
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


def console() -> None:
    sys.exit(main())


if __name__ == "__main__":
    console()
