"""`rhc-hil run`: the main job. Pick a bus, start the firmware and the controller as
separate OS processes, show progress, stop everything cleanly, summarise.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from bus.connect import FALLBACK_HOST, BusError, free_port, port_open, start_fallback_server, vcan_exists
from controller.params import load_params
from controller.trajectory import make_trajectory

from .cli import raise_interrupt
from .simulate import SETTLE_TIME_S, tracking_stats

STOP_GRACE_S = 5.0
LAST_WINDOW_S = 10.0


def choose_bus(args: argparse.Namespace) -> tuple[str, str, subprocess.Popen | None]:
    """(interface, channel, server process or None): vcan0 if present, else the fallback."""
    if args.interface:
        return args.interface, args.channel or "", None
    if os.environ.get("CAN_INTERFACE"):
        return os.environ["CAN_INTERFACE"], os.environ.get("CAN_CHANNEL", ""), None
    if vcan_exists("vcan0"):
        return "socketcan", "vcan0", None
    port = args.port or free_port()
    if port_open(FALLBACK_HOST, port):
        return "remote", f"{FALLBACK_HOST}:{port}", None
    server = start_fallback_server(port)
    return "remote", f"{FALLBACK_HOST}:{port}", server


def second_bus(interface: str) -> tuple[str, str, subprocess.Popen | None]:
    """The firmware's side of a gateway run: vcan1 next to vcan0, or a second fallback server."""
    if interface == "socketcan":
        if not vcan_exists("vcan1"):
            raise BusError("--gateway on SocketCAN needs vcan1 too: run bus/vcan-up.sh vcan1")
        return "socketcan", "vcan1", None
    if interface == "remote":
        port = free_port()
        return "remote", f"{FALLBACK_HOST}:{port}", start_fallback_server(port)
    raise BusError(f"--gateway needs SocketCAN or the fallback bus, not {interface}")


def _spawn(argv: list[str], log_path: Path) -> subprocess.Popen:
    handle = log_path.open("w")
    return subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", *argv], stdout=handle, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def stop_process(proc: subprocess.Popen | None, grace: float = STOP_GRACE_S) -> None:
    """SIGTERM, wait, then SIGKILL: leave no process behind."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=grace)


def cmd_run(args: argparse.Namespace) -> int:
    """Run firmware and controller over CAN, then write log.csv, summary.json and figures."""
    console = Console(stderr=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_params(args.config)  # a bad file is a one-line error here, before any process starts
    trajectory = make_trajectory(args.trajectory)
    start = args.start or ",".join(f"{v:g}" for v in trajectory.start_pose)
    interface, channel, server = choose_bus(args)
    servers = [server]
    console.print(f"bus: {interface} {channel}" + (" (fallback server started)" if server else ""))
    bus_args = firmware_bus = ["--interface", interface, "--channel", channel]
    gateway_argv = None
    if args.gateway is not None:  # controller on one bus, firmware on a second, the gateway between
        second_interface, second_channel, second_server = second_bus(interface)
        servers.append(second_server)
        firmware_bus = ["--interface", second_interface, "--channel", second_channel]
        console.print(f"gateway: {interface}:{channel} <-> {second_interface}:{second_channel}: {args.gateway}")
        gateway_argv = ["inject", "--from", f"{interface}:{channel}", "--to", f"{second_interface}:{second_channel}",
                        "--report", str(out / "gateway.json"), *shlex.split(args.gateway)]
    config = ["--config", args.config] if args.config else []
    config += ["--zenoh-config", args.zenoh_config] if args.zenoh_config else []
    config += ["--robot", args.robot] if args.robot else []
    config += ["--no-telemetry"] if args.no_telemetry else []
    firmware = controller = gateway = recorder = None
    interrupted = False
    signal.signal(signal.SIGTERM, raise_interrupt)  # SIGTERM stops as cleanly as Ctrl-C
    try:
        if gateway_argv:
            gateway = _spawn(gateway_argv, out / "gateway.out")
        if args.record_bus:  # what the controller's side of the bus carried, as python-can logs it
            recorder = _spawn(["record-bus", *bus_args, "--out", args.record_bus], out / "record-bus.out")
        firmware = _spawn(["firmware", *firmware_bus, "--node", str(args.node), "--delay", str(args.delay),
                           "--jitter", str(args.jitter), "--rate", str(args.firmware_rate),
                           "--feedback-rate", str(args.feedback_rate), f"--start={start}",
                           "--out", str(out), *config,
                           *[f"--delay-step={at:g}:{delay:g}" for at, delay in args.delay_step or []]],
                          out / "firmware.out")
        controller = _spawn(["controller", *bus_args, "--node", str(args.node), "--trajectory", args.trajectory,
                             "--mode", args.mode, "--ts", str(args.ts), "--duration", str(args.duration),
                             "--out", str(out), *config], out / "controller.out")
        columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), TimeRemainingColumn()]
        # one refresh a second: the bar moves in whole seconds, and the processes need the CPU
        with Progress(*columns, console=console, transient=True, refresh_per_second=1) as progress:
            task = progress.add_task("HIL run", total=args.duration)
            began = time.monotonic()
            while controller.poll() is None:
                if firmware.poll() is not None:
                    console.print("firmware exited early; see firmware.out")
                    break
                progress.update(task, completed=min(time.monotonic() - began, args.duration))
                time.sleep(0.5)
    except KeyboardInterrupt:
        interrupted = True
        console.print("interrupted: stopping the processes")
    finally:
        stop_process(controller)
        stop_process(firmware)
        stop_process(gateway)
        stop_process(recorder)
        for server in servers:
            stop_process(server)
    summary = write_run_summary(out, args)
    if summary is None:
        text = (out / "controller.out").read_text().strip().splitlines() if (out / "controller.out").exists() else []
        raise BusError(text[-1] if text else "the controller wrote no summary")
    print_summary(summary)
    return 130 if interrupted else 0


def write_run_summary(out: Path, args: argparse.Namespace) -> dict | None:
    """Merge controller.json and firmware.json, add tracking errors; figures from log.csv."""
    try:
        ctrl = json.loads((out / "controller.json").read_text())
    except (OSError, ValueError):
        return None
    try:
        fw = json.loads((out / "firmware.json").read_text())
    except (OSError, ValueError):
        fw = {}
    try:
        gateway = json.loads((out / "gateway.json").read_text())
    except (OSError, ValueError):
        gateway = None
    rows = []
    if (out / "log.csv").exists():
        with (out / "log.csv").open() as handle:
            rows = [r for r in csv.DictReader(handle) if r.get("stale") == "0"]
    t = np.array([float(r["t"]) for r in rows])
    err = np.array([math.hypot(float(r["x"]) - float(r["x_ref"]), float(r["y"]) - float(r["y_ref"])) for r in rows])
    t_end = float(t[-1]) if t.size else 0.0
    rms, worst = (_none_if_nan(v) for v in tracking_stats(t, err, SETTLE_TIME_S))
    rms_last, worst_last = (_none_if_nan(v) for v in tracking_stats(t, err, t_end - LAST_WINDOW_S))
    summary = {**ctrl, "rms_position_error_m": rms, "max_position_error_m": worst,
               "rms_position_error_last10s_m": rms_last, "max_position_error_last10s_m": worst_last,
               "injected_delay_s": args.delay, "firmware": fw,
               "firmware_hold_delay_s_p50": fw.get("hold_delay_s_p50"), "gateway": gateway}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if rows:
        from .figures import plot_run

        for r in rows:
            r.setdefault("torque_left", 0.0)
            r.setdefault("torque_right", 0.0)
        plot_run(rows, out, f"HIL {ctrl.get('trajectory')} / {ctrl.get('mode')}")
    return summary


def _none_if_nan(value: float) -> float | None:
    return None if math.isnan(value) else value


def print_summary(summary: dict) -> None:
    """The run summary as a rich table."""
    def mm(value):
        return "n/a" if value is None else f"{value * 1e3:.2f} mm"
    table = Table(title="rhc-hil run")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row("tracking RMS / max (t >= 10 s)",
                  f"{mm(summary['rms_position_error_m'])} / {mm(summary['max_position_error_m'])}")
    table.add_row("tracking RMS (last 10 s)", mm(summary["rms_position_error_last10s_m"]))
    table.add_row("latency p50 / p99 (controller)",
                  f"{summary['latency_s_p50'] * 1e3:.1f} / {summary['latency_s_p99'] * 1e3:.1f} ms")
    hold = summary.get("firmware_hold_delay_s_p50")
    table.add_row("injected / firmware-measured delay",
                  f"{summary['injected_delay_s'] * 1e3:.1f} / {'n/a' if hold is None else f'{hold * 1e3:.1f}'} ms")
    measured = summary.get("latency_measured_s")
    table.add_row("latency measured / D used at the end",
                  f"{'n/a' if measured is None else f'{measured * 1e3:.1f}'} / "
                  f"{summary['latency_estimate_s'] * 1e3:.1f} ms")
    table.add_row("overruns", f"{summary['overruns']} of {summary['periods']} periods")
    table.add_row("solver failures", str(summary["solver_failures"]))
    fw = summary.get("firmware", {})
    table.add_row("frames sent (controller / firmware)",
                  f"{sum(summary['frames_sent'].values())} / {sum(fw.get('frames_sent', {}).values())}")
    table.add_row("frames received (controller / firmware)",
                  f"{sum(summary['frames_received'].values())} / {sum(fw.get('frames_received', {}).values())}")
    rejected = {**{f"ctrl.{k}": v for k, v in summary["frames_rejected"].items()},
                **{f"fw.{k}": v for k, v in fw.get("frames_rejected", {}).items()}}
    table.add_row("frames rejected", ", ".join(f"{k}={v}" for k, v in rejected.items()) or "none")
    Console().print(table)
