"""``uavtrack sim ...`` subcommands, registered through the ``uavtrack.commands`` entry point."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated world: record scenarios, run the mock autopilot")
    ss = p.add_subparsers(dest="sim_command", metavar="ACTION")
    ss.required = True
    from sim import autopilot, record, ros2bag

    record.register(ss)
    autopilot.register(ss)
    ros2bag.register(ss)
