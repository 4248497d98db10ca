"""`rhc-hil bus-load`: the load that a recorded bus (a python-can log file) put on a bus of a
given bit rate, as can-utils' `canbusload -e` computes it live."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rhc_hil.argtypes import UsageError, bit_rate, positive_seconds

TOP_IDS = 10


def register(sub: argparse._SubParsersAction) -> None:
    """The load's options."""
    parser = sub.add_parser("bus-load", help="the bus load of a recorded log file (candump -L, .asc, .blf)")
    parser.add_argument("file", help="a python-can log: FILE.log (candump -L), FILE.asc or FILE.blf")
    parser.add_argument("--bitrate", type=bit_rate, required=True, help="the bus's bit rate (e.g. 500k)")
    parser.add_argument("--data-bitrate", type=bit_rate, default=None, help="the CAN FD data phase's bit rate")
    parser.add_argument("--window", type=positive_seconds, default=1.0, help="s per load window (default 1)")
    parser.add_argument("--json", default=None, metavar="FILE", help="write the figures here too")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Read the log, print the load and the identifiers that take most of it."""
    import can
    from rich.console import Console
    from rich.table import Table

    from rhc_hil.bus.load import capture_load

    path = Path(args.file)
    if not path.is_file():
        raise UsageError(f"{path} does not exist")
    if args.data_bitrate is not None and args.data_bitrate < args.bitrate:
        raise UsageError(f"--data-bitrate ({args.data_bitrate}) is below --bitrate ({args.bitrate})")
    try:
        load = capture_load(can.LogReader(str(path)), args.bitrate, args.data_bitrate, args.window)
    except (ValueError, OSError, EOFError) as error:
        raise UsageError(f"{path} is not a log python-can reads ({error})") from None
    if not load["frames"]:
        raise UsageError(f"{path} holds no CAN frames")
    table = Table(title=f"{path.name} at {args.bitrate} bit/s"
                  + (f", data {args.data_bitrate} bit/s" if args.data_bitrate else ""))
    for column in ("frames", "bits", "span s", "load %", f"{args.window:g} s windows p50 / max %"):
        table.add_column(column, justify="right")
    table.add_row(str(load["frames"]), str(load["bits_nominal"] + load["bits_data"]), f"{load['span_s']:.2f}",
                  f"{load['load_pct']:.2f}", f"{load['load_pct_window_p50']:.1f} / {load['load_pct_window_max']:.1f}")
    ids = Table(title=f"the {TOP_IDS} identifiers with most bits")
    for column in ("id", "frames", "bits", "share %"):
        ids.add_column(column, justify="right")
    total = load["bits_nominal"] + load["bits_data"]
    for ident, counts in sorted(load["per_id"].items(), key=lambda kv: -kv[1]["bits"])[:TOP_IDS]:
        ids.add_row(ident, str(counts["frames"]), str(counts["bits"]), f"{100.0 * counts['bits'] / total:.1f}")
    console = Console()
    console.print(table)
    console.print(ids)
    if args.json:
        Path(args.json).write_text(json.dumps(load, indent=1))
    return 0
