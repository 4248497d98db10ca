"""`rhc-hil record`: all telemetry into an MCAP file (with JSON schemas), and the Foxglove views
beside it (opens in Foxglove as `rhc-hil foxglove` shows it live)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rhc_hil.argtypes import UsageError, add_telemetry_arguments, nonnegative_seconds, robot_name


def register(sub: argparse._SubParsersAction) -> None:
    """The recorder's options."""
    parser = sub.add_parser("record", help="record all telemetry to an MCAP file")
    parser.add_argument("--out", required=True, help="FILE.mcap")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    parser.add_argument("--tag", type=robot_name, default=None,
                        help="the Foxglove views of one run's robots only (robotN-TAG), each as robotN, as "
                             "docs/foxglove-layout.json expects (the raw topics are all recorded)")
    add_telemetry_arguments(parser, publisher=False)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Record, then print the message counts as JSON."""
    from rhc_hil.telemetry.record import record_telemetry

    out = Path(args.out)
    if out.suffix != ".mcap":
        raise UsageError(f"--out must end in .mcap, got {out}")
    counts = record_telemetry(out, args.duration, args.zenoh_config, args.tag)
    print(json.dumps({"file": str(out), "messages": counts}))
    return 0
