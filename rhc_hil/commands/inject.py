"""`rhc-hil inject`: the latency and fault injection gateway between two buses."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import nonnegative_seconds

DIRECTIONS = (("fwd", "A -> B (commands)"), ("back", "B -> A (feedback)"))


def register(sub: argparse._SubParsersAction) -> None:
    """--from/--to buses and the impairments of each direction."""
    parser = sub.add_parser("inject", help="latency and fault injection gateway between two buses")
    parser.add_argument("--from", dest="from_bus", required=True,
                        help="INTERFACE:CHANNEL of side A (the controller's), e.g. remote:127.0.0.1:54701 or "
                             "socketcan:vcan0")
    parser.add_argument("--to", dest="to_bus", required=True, help="INTERFACE:CHANNEL of side B (the firmware's)")
    for prefix, label in DIRECTIONS:
        parser.add_argument(f"--{prefix}-delay", type=float, default=0.0, help=f"{label}: delay, s")
        parser.add_argument(f"--{prefix}-jitter", type=float, default=0.0, help=f"{label}: +- uniform jitter, s")
        parser.add_argument(f"--{prefix}-drop", type=float, default=0.0, help=f"{label}: drop %%")
        parser.add_argument(f"--{prefix}-corrupt", type=float, default=0.0, help=f"{label}: one-bit flip %%")
        parser.add_argument(f"--{prefix}-duplicate", type=float, default=0.0, help=f"{label}: duplicate %%")
        parser.add_argument(f"--{prefix}-reorder", type=float, default=0.0, help=f"{label}: reorder %%")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until stopped)")
    parser.add_argument("--report", default=None, help="write the counters to this JSON file at the end")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Build the gateway's config (its impairments check themselves) and run it."""
    from rhc_hil.bus.gateway import GatewayConfig, Impairment, run_gateway

    def impairment(prefix: str) -> Impairment:
        get = vars(args).get
        return Impairment(*(get(f"{prefix}_{key}") for key in ("delay", "jitter", "drop", "corrupt", "duplicate",
                                                                 "reorder")))

    return run_gateway(GatewayConfig(args.from_bus, args.to_bus, impairment("fwd"), impairment("back"), args.seed,
                                     args.duration, args.report))
