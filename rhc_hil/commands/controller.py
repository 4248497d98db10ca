"""`rhc-hil controller`: the RHC controller process."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import (
    UsageError,
    add_bus_arguments,
    add_fd_argument,
    add_realtime_arguments,
    add_security_arguments,
    add_solver_argument,
    add_telemetry_arguments,
    cia402_only_refusal,
    cia402_refusal,
    config_from,
    node_id,
    nonnegative_count,
    nonnegative_seconds,
    offset_xy,
    parse_pose,
    positive_count,
    positive_seconds,
    robot_count,
)
from rhc_hil.controller.config import TS_RANGE_S
from rhc_hil.params import MODES


def check_ts(ts: float) -> None:
    """The control periods the controller supports."""
    low, high = TS_RANGE_S
    if not low <= ts <= high + 1e-12:
        raise UsageError(f"--ts must be between {low} and {high} s, got {ts:g}")


def register(sub: argparse._SubParsersAction) -> None:
    """The controller's options."""
    from rhc_hil.controller.config import HEARTBEAT_WAIT_S, PLAN_LEAD_S

    parser = sub.add_parser("controller", help="the RHC controller process")
    add_bus_arguments(parser)
    parser.add_argument("--profile", choices=("rhc", "cia402"), default="rhc",
                        help="rhc: this project's frames (bus/rhc.dbc); cia402: the CANopen master of robot K's "
                             "two CiA 402 drives, nodes 2K-1 and 2K for --node K (docs/cia402.md)")
    parser.add_argument("--node", type=node_id, default=1)
    parser.add_argument("--robots", type=robot_count, default=1,
                        help="with --profile cia402: master robots NODE..NODE+N-1 on one network (one SYNC "
                             "producer), each at its fleet offset")
    parser.add_argument("--start", type=parse_pose, default=None, metavar="X,Y,THETA",
                        help="with --profile cia402: where the (first) robot stands at start, its odometry's origin "
                             "(default: the trajectory's start on its path)")
    parser.add_argument("--eds", default=None, metavar="FILE",
                        help="with --profile cia402: the drives' EDS (default: firmware_sim/cia402/wheel_drive.eds)")
    parser.add_argument("--sync-divisor", type=positive_count, default=10,
                        help="with --profile cia402: SYNC every Ts / N")
    parser.add_argument("--trajectory", default="eight")
    parser.add_argument("--offset", type=offset_xy, default=(0.0, 0.0), metavar="DX,DY",
                        help="follow the trajectory moved by DX,DY m (a fleet's robots side by side)")
    parser.add_argument("--mode", choices=MODES, default="robust")
    parser.add_argument("--ts", type=positive_seconds, default=0.1, help="control period, s (0.01 .. 0.1)")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: run until stopped)")
    parser.add_argument("--initial-delay", type=nonnegative_seconds, default=0.0,
                        help="latency to assume until the first measurements arrive, s")
    parser.add_argument("--plan-lead", type=nonnegative_seconds, default=PLAN_LEAD_S,
                        help="the plan's first move acts this long after the measured latency, s")
    parser.add_argument("--latency-window", type=positive_count, default=20, help="samples in the median")
    parser.add_argument("--latency-change-run", type=nonnegative_count, default=5,
                        help="this many samples in a row past the threshold restart the window (0: off)")
    parser.add_argument("--latency-threshold", type=positive_seconds, default=0.005,
                        help="move D when the estimate drifts by more than this, s")
    parser.add_argument("--stale-periods", type=positive_count, default=3, help="periods without a pose before holding")
    parser.add_argument("--clock", choices=("shared", "separate"), default="shared",
                        help="shared: firmware on this host (vcan, fallback bus), one CLOCK_MONOTONIC; "
                             "separate: a remote firmware, whose clock is mapped by ClockSync exchanges")
    parser.add_argument("--fault-recovery", choices=("clear", "hold"), default="clear",
                        help="after a watchdog FAULT: clear: send ClearErrors, then drive on (counted); "
                             "hold: wait for someone else's ClearErrors. An ESTOP is never cleared here")
    parser.add_argument("--heartbeat-timeout", type=positive_seconds, default=HEARTBEAT_WAIT_S)
    parser.add_argument("--config", default=None)
    parser.add_argument("--out", default=None, help="folder for log.csv and controller.json")
    parser.add_argument("--progress", action="store_true", help="print a JSON line every second")
    parser.add_argument("--begin-on-signal", action="store_true",
                        help="once the latency is learnt, say 'ready' and hold the robot still until SIGUSR1: "
                             "the robots of a fleet start together, each process's start-up done")
    add_fd_argument(parser)
    add_solver_argument(parser)
    add_security_arguments(parser)
    add_telemetry_arguments(parser)
    add_realtime_arguments(parser)
    # a test's runaway: from this many s into the run, each step spins past its period (0: off)
    parser.add_argument("--spin-after", type=nonnegative_seconds, default=0.0, help=argparse.SUPPRESS)
    parser.set_defaults(func=main, parser=parser)


# the options that mean something to the CiA 402 master
CIA402_OPTIONS = ("interface", "channel", "node", "trajectory", "mode", "ts", "duration", "latency_window",
                  "plan_lead", "heartbeat_timeout", "config", "eds", "out", "sync_divisor", "robots", "start")
CIA402_ONLY = ("eds", "sync_divisor", "robots", "start")


def run_cia402(args: argparse.Namespace) -> int:
    """`--profile cia402`: the CANopen master of two CiA 402 drives."""
    import sys

    from rhc_hil.controller.cia402_process import Cia402ControllerConfig
    from rhc_hil.controller.cia402_process import main as run_master

    refusal = cia402_refusal(args, args.parser, CIA402_OPTIONS)
    if refusal:
        print(f"rhc-hil controller: error: {refusal}", file=sys.stderr)
        return 2
    return run_master(config_from(args, Cia402ControllerConfig))


def main(args: argparse.Namespace) -> int:
    """Check the values, then run the process."""
    from rhc_hil.controller.config import ControllerConfig
    from rhc_hil.controller.process import main as run_controller

    check_ts(args.ts)
    if args.profile == "cia402":
        return run_cia402(args)
    refusal = cia402_only_refusal(args, CIA402_ONLY)
    if refusal:
        raise UsageError(refusal)
    from rhc_hil.runtime.realtime import request_of, require_privilege

    require_privilege(request_of(args.realtime, args.cpu))
    if args.solver == "codegen":
        from rhc_hil.codegen import ensure_built
        from rhc_hil.controller.compiled import check_compiled_mode
        from rhc_hil.params import load_params

        check_compiled_mode(args.mode)
        args.compiled_library = str(ensure_built(load_params(args.config), lambda line: print(line, flush=True))[0])
    return run_controller(config_from(args, ControllerConfig))
