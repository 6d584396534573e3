"""``uavtrack sim ...`` subcommands, registered through the ``uavtrack.commands`` entry point."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated world: record scenarios")
    ss = p.add_subparsers(dest="sim_command", metavar="ACTION")
    ss.required = True
    from sim import record

    record.register(ss)
