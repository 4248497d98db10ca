"""`rhc-hil inject`: the latency and fault injection gateway between two buses."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import IMPAIRMENT_KEYS, add_impairment_arguments, nonnegative_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """--from/--to buses and the impairments of each direction."""
    parser = sub.add_parser("inject", help="latency and fault injection gateway between two buses")
    parser.add_argument("--from", dest="from_bus", required=True,
                        help="INTERFACE:CHANNEL of side A (the controller's), e.g. remote:127.0.0.1:54701 or "
                             "socketcan:vcan0")
    parser.add_argument("--to", dest="to_bus", required=True, help="INTERFACE:CHANNEL of side B (the firmware's)")
    add_impairment_arguments(parser)
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until stopped)")
    parser.add_argument("--report", default=None, help="write the counters to this JSON file at the end")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Build the gateway's config (its impairments check themselves) and run it."""
    from rhc_hil.bus.gateway import GatewayConfig, Impairment, run_gateway

    def impairment(prefix: str) -> Impairment:
        get = vars(args).get
        return Impairment(*(get(f"{prefix}_{key}") for key in IMPAIRMENT_KEYS))

    return run_gateway(GatewayConfig(args.from_bus, args.to_bus, impairment("fwd"), impairment("back"), args.seed,
                                     args.duration, args.report))
