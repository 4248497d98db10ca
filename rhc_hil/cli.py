"""The `rhc-hil` command line. Each subcommand lives in its own module; this one parses
arguments and turns every expected failure into a one-line error (exit 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from bus.connect import BusError
from controller.params import MODES, ConfigError, load_params
from controller.trajectory import TrajectoryError
from rhc_hil.telemetry.session import TelemetryConfigError


class UsageError(ValueError):
    """A bad command-line value; the message is one line."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """argparse, with a bad value reported in one line (exit 2) instead of usage + error.
    Subcommand parsers inherit it."""

    def error(self, message: str):
        """Print `prog: error: message` alone and exit 2."""
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def raise_interrupt(*_) -> None:
    """A signal handler that stops as Ctrl-C does (for SIGTERM: the finally blocks run)."""
    raise KeyboardInterrupt


def parse_pose(text: str) -> tuple[float, float, float]:
    """Parse 'X,Y,THETA' into three finite floats."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--start must be X,Y,THETA numbers, got {text!r}") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise UsageError(f"--start must be three finite numbers X,Y,THETA, got {text!r}")
    return values  # type: ignore[return-value]


def nonnegative_seconds(text: str) -> float:
    """argparse type: a finite number of seconds >= 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0."""
    value = nonnegative_seconds(text)
    if value == 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def _whole(text: str, low: int, high: int | None, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < low or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"{what} must be in {low}..{'' if high is None else high}, got {value}")
    return value


def node_id(text: str) -> int:
    """argparse type: a CAN node id, 0..63 (id = node << 5 | cmd)."""
    return _whole(text, 0, 63, "a node id")


def port_number(text: str) -> int:
    """argparse type: a TCP port, 0 (pick a free one) .. 65535."""
    return _whole(text, 0, 65535, "a port")


def positive_count(text: str) -> int:
    """argparse type: a whole number >= 1."""
    return _whole(text, 1, None, "a count")


def nonnegative_count(text: str) -> int:
    """argparse type: a whole number >= 0."""
    return _whole(text, 0, None, "a count")


def cmd_simulate(args: argparse.Namespace) -> int:
    """Offline closed loop: log.csv, summary.json and figures in --out."""
    from controller.factory import make_controller
    from controller.trajectory import make_trajectory

    from .simulate import simulate, write_outputs

    params = load_params(args.config)
    params = params.replace("rhc", delay_s=args.delay, mode=args.mode)
    trajectory = make_trajectory(args.trajectory, reverse=args.reverse)
    start = parse_pose(args.start) if args.start else trajectory.start_pose
    plant_delay = args.delay if args.plant_delay is None else args.plant_delay
    controller = make_controller(params, trajectory, args.mode)
    result = simulate(controller, start, args.duration, plant_delay, wheel_dynamics=args.wheel_dynamics)
    write_outputs(result, Path(args.out))
    print(json.dumps(result.summary, indent=2))
    return 0


def cmd_paper(args: argparse.Namespace) -> int:
    """Rerun the paper's scenarios and write results.md and figures."""
    from rich.console import Console
    from rich.markdown import Markdown

    from .paper import results_markdown, run_paper

    table = run_paper(load_params(args.config), Path(args.out), figures=not args.no_figures)
    Console().print(Markdown(results_markdown(table)))
    print(f"wrote {Path(args.out) / 'results.md'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = OneLineArgumentParser(prog="rhc-hil", description="Delay-compensating RHC for a "
                                     "differential-drive robot, offline and over CAN.")
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="offline closed loop with an exact input delay")
    sim.add_argument("--trajectory", default="eight", help="eight, circle, line or a CSV of t,x,y")
    sim.add_argument("--reverse", action="store_true", help="drive the trajectory backwards (Eq. 19 sign)")
    sim.add_argument("--delay", type=nonnegative_seconds, default=0.0, help="input delay D, seconds")
    sim.add_argument("--plant-delay", type=nonnegative_seconds, default=None,
                     help="delay of the simulated plant if not D (e.g. gamma, for the paper's figures)")
    sim.add_argument("--mode", choices=MODES, default="predictor")
    sim.add_argument("--duration", type=positive_seconds, default=60.0)
    sim.add_argument("--start", default=None, help="X,Y,THETA (default: the trajectory's paper start pose)")
    sim.add_argument("--wheel-dynamics", action="store_true", help="plant with Eq. 10 dynamics and PI wheel loops")
    sim.add_argument("--config", default=None, help="TOML parameter file")
    sim.add_argument("--out", default="out/simulate")
    sim.set_defaults(func=cmd_simulate)

    paper = sub.add_parser("paper", help="rerun every scenario of the paper")
    paper.add_argument("--out", default="out/paper")
    paper.add_argument("--config", default=None)
    paper.add_argument("--no-figures", action="store_true")
    paper.set_defaults(func=cmd_paper)

    from . import commands

    commands.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, TrajectoryError, UsageError, BusError, TelemetryConfigError) as exc:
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
