"""`rhc-hil firmware`: the simulated motor driver / robot process."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import (
    UsageError,
    add_bus_arguments,
    add_clock_offset_argument,
    add_fd_argument,
    add_realtime_arguments,
    add_security_arguments,
    add_telemetry_arguments,
    add_watchdog_argument,
    cia402_only_refusal,
    cia402_refusal,
    config_from,
    node_id,
    nonnegative_seconds,
    parse_delay_step,
    parse_pose,
    positive_hz,
)


def register(sub: argparse._SubParsersAction) -> None:
    """The firmware's options."""
    parser = sub.add_parser("firmware", help="the simulated motor driver / robot process")
    add_bus_arguments(parser)
    parser.add_argument("--profile", choices=("rhc", "cia402"), default="rhc",
                        help="rhc: this project's frames (bus/rhc.dbc); cia402: a CiA 402 drive per wheel, "
                             "nodes 2K-1 and 2K for --node K")
    parser.add_argument("--node", type=node_id, default=1)
    parser.add_argument("--eds", default=None, metavar="FILE",
                        help="with --profile cia402: the drives' EDS (default: firmware_sim/cia402/wheel_drive.eds)")
    parser.add_argument("--safe-torque-off", action="store_true",
                        help="with --profile cia402: the drives' STO inputs open, so they stay in SWITCH ON DISABLED")
    parser.add_argument("--delay", type=nonnegative_seconds, default=0.0, help="injected actuation delay, s")
    parser.add_argument("--jitter", type=nonnegative_seconds, default=0.0, help="uniform +- jitter on it, s")
    parser.add_argument("--delay-step", type=parse_delay_step, action="append", metavar="T:D",
                        help="from T s after start, inject D s instead (repeatable)")
    parser.add_argument("--rate", type=positive_hz, default=500.0, help="internal loop rate, Hz")
    parser.add_argument("--feedback-rate", type=positive_hz, default=100.0,
                        help="pose frames, Hz (wheel speeds, encoders, torques: their DBC cycle times, never faster)")
    add_watchdog_argument(parser)
    parser.add_argument("--start", type=parse_pose, default=(0.0, 0.0, 0.0), help="X,Y,THETA")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="stop after, s (0: run on)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--config", default=None)
    parser.add_argument("--plant", default=None, metavar="FILE",
                        help="the simulated robot's [robot] parameters (default: firmware_sim/plant.toml)")
    parser.add_argument("--out", default=None, help="folder for firmware.json")
    add_clock_offset_argument(parser)
    add_fd_argument(parser)
    add_security_arguments(parser)
    add_telemetry_arguments(parser)
    add_realtime_arguments(parser)
    parser.add_argument("--rack", default=None, metavar="FILE",
                        help="run several drives in this process, on this bus: FILE is a JSON list, one list of "
                             "this command's options per drive (its --node, --start, --out, ...)")
    parser.set_defaults(func=main, parser=parser)


def rack_configs(args: argparse.Namespace) -> list:
    """The drives of --rack FILE, each entry parsed as this command's own options (so each
    value gets the same checks), on the bus of the command line."""
    import json
    import sys
    from pathlib import Path

    from rhc_hil.firmware_sim.process import FirmwareConfig

    try:
        entries = json.loads(Path(args.rack).read_text())
    except (OSError, ValueError) as error:
        print(f"rhc-hil firmware: error: --rack {args.rack}: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    if not isinstance(entries, list) or not entries or not all(
            isinstance(e, list) and all(isinstance(a, str) for a in e) for e in entries):
        print(f"rhc-hil firmware: error: --rack {args.rack}: not a JSON list of option lists", file=sys.stderr)
        raise SystemExit(2)
    bus = ["--interface", args.interface] if args.interface else []
    bus += ["--channel", args.channel] if args.channel else []
    configs = [config_from(args.parser.parse_args([*bus, *entry]), FirmwareConfig) for entry in entries]
    nodes = [c.node for c in configs]
    if len(set(nodes)) != len(nodes):
        print(f"rhc-hil firmware: error: --rack {args.rack}: a node twice ({nodes})", file=sys.stderr)
        raise SystemExit(2)
    return configs


def main(args: argparse.Namespace) -> int:
    """Run the process."""
    from rhc_hil.firmware_sim.process import FirmwareConfig, main_rack
    from rhc_hil.firmware_sim.process import main as run_firmware
    from rhc_hil.runtime.realtime import request_of, require_privilege

    if args.profile == "cia402":
        return run_cia402(args)
    refusal = cia402_only_refusal(args, CIA402_ONLY)
    if refusal:
        raise UsageError(refusal)
    configs = rack_configs(args) if args.rack else [config_from(args, FirmwareConfig)]
    require_privilege(request_of(configs[0].realtime, configs[0].cpu))  # the loop is the first drive's
    if args.rack:
        return main_rack(configs)
    return run_firmware(configs[0])


# the options that mean something to the CiA 402 robot; any other given is one line, exit 2
CIA402_OPTIONS = ("interface", "channel", "node", "rate", "delay", "jitter", "delay_step", "seed", "start", "duration",
                  "config", "plant", "eds", "out", "safe_torque_off")
CIA402_ONLY = ("eds", "safe_torque_off")


def run_cia402(args: argparse.Namespace) -> int:
    """`--profile cia402`: the robot with a CiA 402 drive per wheel."""
    import sys

    from rhc_hil.firmware_sim.cia402.robot import Cia402Config
    from rhc_hil.firmware_sim.cia402.robot import main as run_robot

    refusal = cia402_refusal(args, args.parser, CIA402_OPTIONS)
    if refusal:
        print(f"rhc-hil firmware: error: {refusal}", file=sys.stderr)
        return 2
    return run_robot(config_from(args, Cia402Config))
