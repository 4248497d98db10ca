"""The `rhc-hil` command line: every subcommand (rhc_hil/commands/, one module each), and
every expected failure turned into a one-line error, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from rhc_hil.argtypes import OneLineArgumentParser, take_stop_signals
from rhc_hil.bus.lifetime import stop_with_parent

# The expected failures, each a one-line error and exit 2: (module, class). They are looked up
# among the modules loaded when something is raised: a class whose module was never imported
# cannot have been raised, and a drive's process need not import the solver's modules for them.
ONE_LINE_ERRORS = (
    ("rhc_hil.argtypes", "UsageError"), ("rhc_hil.bus.connect", "BusError"), ("rhc_hil.bus.keys", "KeyFileError"),
    ("rhc_hil.bus.secoc", "SecOCError"), ("rhc_hil.codegen", "CodegenError"),
    ("rhc_hil.controller.compiled", "CompiledStepError"), ("rhc_hil.params", "ConfigError"),
    ("rhc_hil.controller.trajectory", "TrajectoryError"), ("rhc_hil.telemetry.session", "TelemetryConfigError"),
    ("rhc_hil.sim_spec", "SpecError"), ("rhc_hil.runtime.realtime", "RealtimeRefused"),
)


def one_line_errors() -> tuple[type[BaseException], ...]:
    """The classes of ONE_LINE_ERRORS whose modules are loaded."""
    return tuple(getattr(sys.modules[module], name) for module, name in ONE_LINE_ERRORS if module in sys.modules)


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
    take_stop_signals()  # Ctrl-C stops any command, even one started with SIGINT ignored; so does SIGTERM
    try:
        return int(args.func(args) or 0)
    except one_line_errors() as exc:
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
