"""`rhc-hil resume`: the operator's deliberate restart of a HELD drive (an e-stop reset) or
of a watchdog FAULT."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_bus_arguments, add_security_arguments, node_id, positive_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """The resume command's options."""
    parser = sub.add_parser("resume", help="the operator's restart of a HELD drive (after estop --clear)")
    add_bus_arguments(parser)
    parser.add_argument("--node", type=node_id, default=1)
    parser.add_argument("--timeout", type=positive_seconds, default=3.0, help="wait this long for the heartbeat, s")
    add_security_arguments(parser, intrusion=False)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Send Resume and wait for the heartbeat to confirm."""
    from rhc_hil.estop import operator_request

    return operator_request(args.interface, args.channel, args.node, "Resume", args.timeout, args.key,
                            args.new_state)
