"""The ``uavtrack`` command line: one entry point, subcommands, one error handler.

Subcommands from other installed packages (the simulator's ``sim`` group) are found through
the ``uavtrack.commands`` entry-point group, so this package never imports ``sim``.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from typing import Callable, Sequence

from uavtrack import __version__
from uavtrack.errors import UavtrackError

Register = Callable[[argparse._SubParsersAction], None]


def build_parser() -> argparse.ArgumentParser:
    from uavtrack.cli import calibrate as calibrate_cmd
    from uavtrack.cli import replay as replay_cmd
    from uavtrack.cli import report as report_cmd
    from uavtrack.cli import rig as rig_cmd

    parser = argparse.ArgumentParser(prog="uavtrack", description="Multi-camera UAV tracking pipeline.")
    parser.add_argument("--version", action="version", version=f"uavtrack {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    rig_cmd.register(sub)
    calibrate_cmd.register(sub)
    replay_cmd.register(sub)
    report_cmd.register(sub)
    for ep in sorted(entry_points(group="uavtrack.commands"), key=lambda e: e.name):
        register: Register = ep.load()
        register(sub)
    return parser


def _quiet_broken_pipe() -> int:
    """stdout went away (``uavtrack ... | head``): exit as command-line tools do, without a
    traceback, and without Python's second error when it flushes stdout at exit."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141  # 128 + SIGPIPE, what a shell reports for a tool killed by it


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; known errors become ``uavtrack: error: ...`` and exit code 1; a stop by
    SIGINT / SIGTERM exits 128 + the signal number; a closed stdout exits quietly."""
    from uavtrack.signals import Interrupted

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
        sys.stdout.flush()
    except UavtrackError as e:
        print(f"uavtrack: error: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except Interrupted as e:
        print(f"uavtrack: interrupted ({signal_name(e.signum)} twice): stopped at once", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("uavtrack: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


def signal_name(signum: int) -> str:
    import signal

    return signal.Signals(signum).name


if __name__ == "__main__":
    sys.exit(main())
