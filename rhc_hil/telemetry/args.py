"""The telemetry options every Zenoh-using command shares."""

from __future__ import annotations

import argparse


def add_telemetry_arguments(parser: argparse.ArgumentParser, publisher: bool = True) -> None:
    """--zenoh-config (all); --robot, --telemetry-rate, --no-telemetry (publishing processes)."""
    parser.add_argument("--zenoh-config", default=None,
                        help="Zenoh json5 config (router, TLS, access control); default: peer on 127.0.0.1")
    if publisher:
        parser.add_argument("--robot", default=None, help="robot name in the key expressions (default robotN)")
        from rhc_hil.cli import nonnegative_seconds

        parser.add_argument("--telemetry-rate", type=nonnegative_seconds, default=0.0,
                            help="state messages per second (default: the control rate; firmware 10 Hz)")
        parser.add_argument("--no-telemetry", action="store_true", help="publish nothing on Zenoh")
