"""`rhc-hil estop`: the operator's e-stop, or with --clear its reset."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_bus_arguments, add_security_arguments, node_id, positive_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """The e-stop's options."""
    parser = sub.add_parser("estop", help="the operator's e-stop, or with --clear its reset")
    add_bus_arguments(parser)
    parser.add_argument("--node", type=node_id, default=1)
    parser.add_argument("--clear", action="store_true",
                        help="reset a latched ESTOP: the drive goes to HELD, still until `rhc-hil resume`")
    parser.add_argument("--timeout", type=positive_seconds, default=3.0, help="wait this long for the heartbeat, s")
    add_security_arguments(parser, intrusion=False)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Send it and wait for the heartbeat to confirm."""
    from rhc_hil.estop import operator_request

    return operator_request(args.interface, args.channel, args.node, "EstopClear" if args.clear else "Estop",
                            args.timeout, args.key, args.new_state)
