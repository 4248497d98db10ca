"""`rhc-hil record-bus`: the bus into a python-can log file (.log candump, .asc, .blf)."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_bus_arguments, nonnegative_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """The recorder's options."""
    parser = sub.add_parser("record-bus", help="record the bus to a python-can log file")
    add_bus_arguments(parser)
    parser.add_argument("--out", required=True, help="FILE.log (candump -L), FILE.asc or FILE.blf")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Record."""
    from rhc_hil.bus.record import record

    return record(args.interface, args.channel, args.out, args.duration)
