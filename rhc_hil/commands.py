"""Subcommands beyond the offline ones: registered here so cli.py stays short."""

from __future__ import annotations

import argparse

STALL_TARGETS = ("controller", "firmware")


def parse_stall(text: str) -> tuple[str, float, float]:
    """argparse type for --stall: 'PROCESS:T:S', PROCESS controller or firmware, T >= 0, S > 0."""
    from .cli import nonnegative_seconds, positive_seconds

    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in STALL_TARGETS:
        raise argparse.ArgumentTypeError(f"must be PROCESS:T:S with PROCESS one of {', '.join(STALL_TARGETS)}, "
                                         f"got {text!r}")
    return parts[0], nonnegative_seconds(parts[1]), positive_seconds(parts[2])


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark module from bench/."""
    import importlib

    module = importlib.import_module(f"bench.{args.name}")
    return int(module.main(args.rest) or 0)


def cmd_firmware(args: argparse.Namespace) -> int:
    """The simulated motor driver process."""
    from firmware_sim.process import main

    return main(args)


def cmd_controller(args: argparse.Namespace) -> int:
    """The controller process."""
    from controller.process import main

    return main(args)


def cmd_estop(args: argparse.Namespace) -> int:
    """The operator's e-stop and its reset."""
    from .estop import cmd_estop as estop

    return estop(args)


def cmd_run(args: argparse.Namespace) -> int:
    """The main job."""
    from .run import cmd_run as run

    return run(args)


def cmd_bus_server(args: argparse.Namespace) -> int:
    """Host the loopback fallback bus until Ctrl-C or SIGTERM."""
    import signal
    import time

    from bus.connect import start_fallback_server

    from .cli import raise_interrupt

    signal.signal(signal.SIGTERM, raise_interrupt)  # so the finally below stops the server process too
    server = start_fallback_server(args.port)
    print(f"fallback bus on 127.0.0.1:{args.port}: use --interface remote --channel 127.0.0.1:{args.port}",
          flush=True)
    try:
        while server.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        server.terminate()
        server.wait(timeout=5)
    return 0


def cmd_record_bus(args: argparse.Namespace) -> int:
    """Record the bus to a python-can log file (.log candump, .asc, .blf)."""
    from bus.record import record

    return record(args)


def cmd_monitor(args: argparse.Namespace) -> int:
    """Live dashboard of the telemetry."""
    from .telemetry.monitor import cmd_monitor as monitor

    return monitor(args)


def cmd_record(args: argparse.Namespace) -> int:
    """Record telemetry to MCAP."""
    from .telemetry.record import cmd_record as record

    return record(args)


def cmd_plot(args: argparse.Namespace) -> int:
    """Figures from an MCAP recording."""
    from .telemetry.record import cmd_plot as plot

    return plot(args)


def cmd_inject(args: argparse.Namespace) -> int:
    """The latency and fault injection gateway."""
    from bus.gateway import run_gateway

    return run_gateway(args)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommands of this module to the parser."""
    from bus.connect import FALLBACK_PORT, add_bus_arguments
    from controller.params import MODES
    from controller.process import add_arguments as controller_arguments
    from firmware_sim.process import add_arguments as firmware_arguments
    from firmware_sim.process import parse_delay_step

    from .cli import node_id, nonnegative_seconds, port_number, positive_seconds
    from .telemetry.args import add_telemetry_arguments

    run = sub.add_parser("run", help="the main job: firmware + controller over CAN")
    add_bus_arguments(run)
    run.add_argument("--trajectory", default="eight")
    run.add_argument("--mode", choices=MODES, default="predictor")
    run.add_argument("--delay", type=nonnegative_seconds, default=0.56, help="injected actuation delay, s")
    run.add_argument("--jitter", type=nonnegative_seconds, default=0.0)
    run.add_argument("--delay-step", type=parse_delay_step, action="append", metavar="T:D",
                     help="the firmware injects D s from T s after its start (repeatable)")
    run.add_argument("--duration", type=nonnegative_seconds, default=40.0, help="s (0: until Ctrl-C or SIGTERM)")
    run.add_argument("--ts", type=positive_seconds, default=0.1)
    run.add_argument("--firmware-rate", type=positive_seconds, default=500.0,
                     help="the firmware's internal loop, Hz (lower it on a slow or emulated host)")
    run.add_argument("--feedback-rate", type=positive_seconds, default=100.0,
                     help="the firmware's wheel-state/pose/encoder/torque frames, Hz")
    run.add_argument("--node", type=node_id, default=1)
    run.add_argument("--start", default=None, help="X,Y,THETA (default: the trajectory's paper start pose)")
    run.add_argument("--port", type=port_number, default=0, help="fallback bus port (default: a free one)")
    run.add_argument("--config", default=None)
    run.add_argument("--out", default="out/run")
    run.add_argument("--record-bus", default=None, metavar="FILE",
                     help="record the controller's side of the bus (.log candump, .asc, .blf)")
    run.add_argument("--gateway", default=None, metavar="INJECT_OPTIONS",
                     help='put `rhc-hil inject` between controller and firmware, e.g. "--fwd-delay 0.3 --fwd-drop 5"')
    run.add_argument("--stall", type=parse_stall, action="append", metavar="PROCESS:T:S",
                     help="freeze PROCESS (controller or firmware) for S s from T s after it started, "
                          "with SIGSTOP/SIGCONT (repeatable)")
    add_telemetry_arguments(run)
    run.set_defaults(func=cmd_run)

    estop = sub.add_parser("estop", help="the operator's e-stop, or with --clear its reset")
    add_bus_arguments(estop)
    estop.add_argument("--node", type=node_id, default=1)
    estop.add_argument("--clear", action="store_true", help="reset a latched ESTOP (the drive stays still)")
    estop.add_argument("--timeout", type=positive_seconds, default=2.0, help="wait this long for the heartbeat, s")
    estop.set_defaults(func=cmd_estop)

    inject = sub.add_parser("inject", help="latency and fault injection gateway between two buses")
    from bus.gateway import add_arguments as gateway_arguments

    gateway_arguments(inject)
    inject.set_defaults(func=cmd_inject)

    monitor = sub.add_parser("monitor", help="live dashboard of every robot on Zenoh")
    monitor.add_argument("--json", action="store_true", help="print a machine-readable summary at the end")
    monitor.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    add_telemetry_arguments(monitor, publisher=False)
    monitor.set_defaults(func=cmd_monitor)

    record = sub.add_parser("record", help="record all telemetry to an MCAP file")
    record.add_argument("--out", required=True, help="FILE.mcap")
    record.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    add_telemetry_arguments(record, publisher=False)
    record.set_defaults(func=cmd_record)

    plot = sub.add_parser("plot", help="figures from an MCAP recording")
    plot.add_argument("file")
    plot.add_argument("--out", default=None, help="folder for the PNGs (default: next to the file)")
    plot.set_defaults(func=cmd_plot)

    firmware = sub.add_parser("firmware", help="the simulated motor driver / robot process")
    firmware_arguments(firmware)
    firmware.set_defaults(func=cmd_firmware)

    controller = sub.add_parser("controller", help="the RHC controller process")
    controller_arguments(controller)
    controller.set_defaults(func=cmd_controller)

    server = sub.add_parser("bus-server", help="host the loopback fallback CAN bus (python-can-remote)")
    server.add_argument("--port", type=port_number, default=FALLBACK_PORT)
    server.set_defaults(func=cmd_bus_server)

    rec = sub.add_parser("record-bus", help="record the bus to a python-can log file")
    add_bus_arguments(rec)
    rec.add_argument("--out", required=True, help="FILE.log (candump -L), FILE.asc or FILE.blf")
    rec.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    rec.set_defaults(func=cmd_record_bus)

    bench = sub.add_parser("bench", help="run a benchmark from bench/ (needs the bench extra)")
    bench.add_argument("name", choices=["controller", "hil", "telemetry"])
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(func=cmd_bench)
