"""`rhc-hil plot`: the run figures from an MCAP recording."""

from __future__ import annotations

import argparse
from pathlib import Path

from rhc_hil.argtypes import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    """The plot's options."""
    parser = sub.add_parser("plot", help="figures from an MCAP recording")
    parser.add_argument("file")
    parser.add_argument("--out", default=None, help="folder for the PNGs (default: next to the file)")
    parser.add_argument("--robot", default=None, help="the robot to draw (default: the recording's only one)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Draw the figures; print their paths."""
    from rhc_hil.figures import plot_run
    from rhc_hil.telemetry.record import RecordingError, rows_from_mcap

    path = Path(args.file)
    if not path.exists():
        raise UsageError(f"{path} does not exist")
    try:
        rows = rows_from_mcap(path, args.robot)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if not rows:
        raise UsageError(f"{path} holds no controller state messages" + (f" of {args.robot}" if args.robot else ""))
    out = Path(args.out or path.with_suffix(""))
    out.mkdir(parents=True, exist_ok=True)
    for figure in plot_run(rows, out, f"recording {path.name}" + (f", {args.robot}" if args.robot else "")):
        print(figure)
    return 0
