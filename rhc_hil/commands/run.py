"""`rhc-hil run`: the main job, firmware and controller over CAN."""

from __future__ import annotations

import argparse
import sys

from rhc_hil.argtypes import (
    RUN_DELAY_S,
    RUN_DURATION_S,
    UsageError,
    add_bus_arguments,
    add_clock_offset_argument,
    add_fd_argument,
    add_figures_argument,
    add_realtime_arguments,
    add_security_arguments,
    add_solver_argument,
    add_telemetry_arguments,
    add_watchdog_argument,
    add_wire_arguments,
    expectations,
    gateway_options,
    node_id,
    nonnegative_seconds,
    parse_delay_step,
    parse_stall,
    port_number,
    positive_count,
    positive_hz,
    positive_seconds,
    robot_count,
    wants_figures,
)
from rhc_hil.commands.foxglove import DEFAULT_PORT as FOXGLOVE_PORT
from rhc_hil.params import MODES


def netns_pair(text: str) -> tuple[str, str]:
    """argparse type: CTL:DRV, two network namespace names."""
    ctl, _, drv = text.partition(":")
    if not ctl or not drv or ctl == drv:
        raise argparse.ArgumentTypeError(f"expected CTL:DRV, two different namespace names, got {text!r}")
    return ctl, drv


def register(sub: argparse._SubParsersAction) -> None:
    """The main job's options."""
    run = sub.add_parser("run", help="the main job: firmware + controller over CAN")
    add_bus_arguments(run)
    run.add_argument("--profile", choices=("rhc", "cia402"), default="rhc",
                     help="rhc: this project's frames (bus/rhc.dbc); cia402: a CiA 402 drive per wheel (robot K's "
                          "are nodes 2K-1 and 2K) under one CANopen master (docs/cia402.md)")
    run.add_argument("--eds", default=None, metavar="FILE",
                     help="with --profile cia402: the drives' EDS (default: firmware_sim/cia402/wheel_drive.eds)")
    run.add_argument("--sync-divisor", type=positive_count, default=10,
                     help="with --profile cia402: SYNC every Ts / N")
    run.add_argument("--trajectory", default="eight")
    run.add_argument("--mode", choices=MODES, default="robust")
    run.add_argument("--delay", type=nonnegative_seconds, default=RUN_DELAY_S, help="injected actuation delay, s")
    run.add_argument("--jitter", type=nonnegative_seconds, default=0.0)
    run.add_argument("--delay-step", type=parse_delay_step, action="append", metavar="T:D",
                     help="the firmware injects D s from T s after its start (repeatable)")
    run.add_argument("--duration", type=nonnegative_seconds, default=RUN_DURATION_S,
                     help="s (0: until Ctrl-C or SIGTERM)")
    run.add_argument("--ts", type=positive_seconds, default=0.1)
    run.add_argument("--firmware-rate", type=positive_hz, default=500.0,
                     help="the firmware's internal loop, Hz (lower it on a slow or emulated host)")
    run.add_argument("--feedback-rate", type=positive_hz, default=100.0,
                     help="the firmware's pose frames, Hz (wheel speeds, encoders, torques: their DBC cycle "
                          "times, never faster)")
    run.add_argument("--node", type=node_id, default=1)
    run.add_argument("--robots", type=robot_count, default=1,
                     help="run N robots on one bus, nodes 1..N, each its own drive and controller (1..16)")
    run.add_argument("--drive-rack", action=argparse.BooleanOptionalAction, default=True,
                     help="with --robots: the drives share one process, as a rack of drives shares one bus "
                          "connection (each controller keeps its own process)")
    run.add_argument("--start", default=None, help="X,Y,THETA (default: the trajectory's paper start pose)")
    run.add_argument("--port", type=port_number, default=0, help="fallback bus port (default: a free one)")
    run.add_argument("--netns", type=netns_pair, default=None, metavar="CTL:DRV",
                     help="two hosts: the controller in network namespace CTL; the drive, the bus server and a "
                          "Zenoh router in DRV (bus/netns-up.sh makes them)")
    add_wire_arguments(run)
    run.add_argument("--config", default=None)
    run.add_argument("--plant", default=None, metavar="FILE",
                     help="the simulated robot's [robot] parameters, for the firmware alone (default: "
                          "firmware_sim/plant.toml, the controller's robot)")
    run.add_argument("--out", default=None, help="the run's folder (default out/run-TAG, TAG the run's own, "
                                                 "as in its robots' Zenoh names robotN-TAG)")
    add_figures_argument(run)
    run.add_argument("--record-bus", default=None, metavar="FILE",
                     help="record the controller's side of the bus (.log candump, .asc, .blf)")
    run.add_argument("--foxglove", type=port_number, nargs="?", const=FOXGLOVE_PORT, default=None, metavar="PORT",
                     help=f"serve the run live to Foxglove beside it (`rhc-hil foxglove`, port {FOXGLOVE_PORT} "
                          "unless given)")
    run.add_argument("--gateway", type=gateway_options, default=None, metavar="INJECT_OPTIONS",
                     help='put `rhc-hil inject` between controller and firmware, e.g. "--fwd-delay 0.3 --fwd-drop 5"')
    run.add_argument("--stall", type=parse_stall, action="append", metavar="PROCESS:T:S",
                     help="freeze PROCESS (controller or firmware) for S s from T s after it started, "
                          "with SIGSTOP/SIGCONT (repeatable)")
    run.add_argument("--expect", type=expectations, default=None, metavar="BOUNDS",
                     help='a verdict: exit 1 if the run misses a bound, e.g. "rms<=5mm,max<=1cm,trips==0" '
                          "(quantities: rms max rms_last10s max_last10s trips latency latency_error overruns "
                          "solver_failures rejected)")
    run.add_argument("--clock", choices=("shared", "separate"), default="shared",
                     help="the controller's view of the drive's clock: shared (one host's monotonic clock) or "
                          "separate (mapped by ClockSync exchanges, as for a drive with a clock of its own)")
    add_clock_offset_argument(run)
    add_watchdog_argument(run)
    add_fd_argument(run)
    add_solver_argument(run)
    run.add_argument("--controller", choices=("python", "c"), default="python",
                     help="c: the controller process in C (rhc-controller, built by rhc-hil codegen on first use): "
                          "the same protocol and law, compiled; robust mode, no key, one robot, one clock")
    add_security_arguments(run)
    add_telemetry_arguments(run)
    add_realtime_arguments(run, cpu=False)  # the drive's, the controller's and the sentinel's loops
    run.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Check the values that argparse cannot, build the run's spec, then run it."""
    from rhc_hil.run import run, with_compiled
    from rhc_hil.run_spec import spec_from_options
    from rhc_hil.sim_spec import SpecError

    try:
        spec = spec_from_options(args, figures=wants_figures(args))
    except SpecError as exc:
        raise UsageError(str(exc)) from None
    return run(with_compiled(spec, lambda line: print(line, file=sys.stderr))).exit_code
