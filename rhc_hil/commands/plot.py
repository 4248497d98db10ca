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
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Draw the figures; print their paths."""
    from rhc_hil.figures import plot_run
    from rhc_hil.telemetry.record import rows_from_mcap

    path = Path(args.file)
    if not path.exists():
        raise UsageError(f"{path} does not exist")
    rows = rows_from_mcap(path)
    if not rows:
        raise UsageError(f"{path} holds no controller state messages")
    out = Path(args.out or path.with_suffix(""))
    out.mkdir(parents=True, exist_ok=True)
    for figure in plot_run(rows, out, f"recording {path.name}"):
        print(figure)
    return 0
