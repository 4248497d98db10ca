"""The `rhc-hil` command line: every subcommand (rhc_hil/commands/, one module each), and
every expected failure turned into a one-line error, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from rhc_hil.argtypes import OneLineArgumentParser, UsageError
from rhc_hil.bus.connect import BusError
from rhc_hil.bus.keys import KeyFileError
from rhc_hil.bus.lifetime import stop_with_parent
from rhc_hil.bus.secoc import SecOCError
from rhc_hil.codegen import CodegenError
from rhc_hil.controller.compiled import CompiledStepError
from rhc_hil.controller.params import ConfigError
from rhc_hil.controller.trajectory import TrajectoryError
from rhc_hil.telemetry.session import TelemetryConfigError


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    from .commands import register_all

    parser = OneLineArgumentParser(prog="rhc-hil", description="Delay-compensating RHC for a "
                                   "differential-drive robot, offline and over CAN.")
    register_all(parser.add_subparsers(dest="command", required=True))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    stop_with_parent()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, TrajectoryError, UsageError, BusError, TelemetryConfigError, KeyFileError,
            SecOCError, CodegenError, CompiledStepError) as exc:
        print(f"rhc-hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("rhc-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # `python -m rhc_hil.cli` runs this file as __main__: take main (and so the error classes
    # the subcommands raise) from the one imported module, or those errors would not match
    from rhc_hil.cli import main as installed_main

    sys.exit(installed_main())
