"""`rhc-hil monitor`: the live dashboard of every robot on Zenoh."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_telemetry_arguments, nonnegative_seconds


def register(sub: argparse._SubParsersAction) -> None:
    """The monitor's options."""
    parser = sub.add_parser("monitor", help="live dashboard of every robot on Zenoh")
    parser.add_argument("--json", action="store_true", help="print a machine-readable summary at the end")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    add_telemetry_arguments(parser, publisher=False)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the monitor."""
    from rhc_hil.telemetry.monitor import run_monitor

    return run_monitor(args.zenoh_config, args.duration, args.json)
