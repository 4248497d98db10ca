"""`rhc-hil estop`: the operator's e-stop, or with --clear its reset."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_bus_arguments, node_id, positive_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """The e-stop's options."""
    parser = sub.add_parser("estop", help="the operator's e-stop, or with --clear its reset")
    add_bus_arguments(parser)
    parser.add_argument("--node", type=node_id, default=1)
    parser.add_argument("--clear", action="store_true", help="reset a latched ESTOP (the drive stays still)")
    parser.add_argument("--timeout", type=positive_seconds, default=2.0, help="wait this long for the heartbeat, s")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Send it and wait for the heartbeat to confirm."""
    from rhc_hil.estop import estop

    return estop(args.interface, args.channel, args.node, args.clear, args.timeout)
