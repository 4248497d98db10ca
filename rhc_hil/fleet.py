"""`rhc-hil run --robots N`: N robots on one bus, node ids 1..N, each with its own firmware
(drive) and controller process, each following its own copy of the trajectory moved by a
constant offset. Writes DIR/robot<k>/ (the files of a single run) and DIR/fleet.json, prints
one table, and exits non-zero naming every robot that failed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from rhc_hil.controller.trajectory import fleet_offsets as offsets
from rhc_hil.controller.trajectory_file import make_trajectory

from .child_argv import options_of
from .run import (
    _spawn,
    bus_rows,
    child_failure,
    controller_for,
    drive_for,
    intrusion_lines,
    outcome,
    run_frame,
    show_progress,
    stop_processes,
    write_run_summary,
)
from .run_keys import RunKeys
from .run_spec import RunSpec, RunSummary

# how long the fleet waits for all its controllers to be ready before starting those that are
# (16 robots' 32 processes started up in 19-22 s on this 2-core host, bench/results/fleet.json)
READY_WAIT_S = 120.0
READY_LINE = "rhc-hil controller: ready"
def process_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process so far (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class FleetStart:
    """The fleet's common start: each controller says "ready" once its start-up is over and
    its latency learnt, and holds its robot still; when every one is ready or has ended (or
    after READY_WAIT_S), each ready one gets SIGUSR1 and its reference starts. One ready
    after that starts at once. So no robot is driven while another process is starting up.
    The signals go Ts / N apart, so that the controllers' periods are spread over Ts, as
    independent robots' are, instead of all N waking at one instant."""

    def __init__(self, controllers: list[subprocess.Popen], outputs: list[Path], ts: float) -> None:
        self.controllers, self.outputs = controllers, outputs
        self.spacing_s = ts / max(1, len(controllers))
        self.began = time.monotonic()
        self.started: set[int] = set()
        self.all_started = False

    def _ready(self, k: int) -> bool:
        try:
            text = self.outputs[k].read_text(errors="replace")
        except OSError:
            return False
        return READY_LINE in text or '{"ready": true}' in text

    def poll(self, now: float) -> bool:
        """Start whom it is time to start; True once the fleet has started."""
        waiting = [k for k, c in enumerate(self.controllers) if k not in self.started and c.poll() is None]
        ready = [k for k in waiting if self._ready(k)]
        if not self.all_started and (len(ready) == len(waiting) or now - self.began > READY_WAIT_S):
            self.all_started = True
        if self.all_started:
            for i, k in enumerate(ready):
                if i:
                    time.sleep(self.spacing_s)
                self.controllers[k].send_signal(signal.SIGUSR1)
                self.started.add(k)
        return self.all_started


def run_fleet(spec: RunSpec, keys: RunKeys) -> RunSummary:
    """Run the fleet of `spec` (its robots, each its own drive and controller, on one bus),
    then summarise each robot and the bus; the fleet's outcome."""
    console = Console(stderr=True, quiet=not spec.report)
    out = Path(spec.out)
    trajectory = make_trajectory(spec.controller.trajectory)
    shifts = offsets(spec.robots)
    firmwares: list[subprocess.Popen] = []
    controllers: list[subprocess.Popen] = []
    cpu: list[dict] = [{} for _ in shifts]  # CPU s of each robot's processes, so far
    cpu_at_start: list[dict] = [{} for _ in shifts]  # and when the fleet started
    server_cpu = [None, None]  # the bus server's CPU s when the fleet started, and last read
    spawned_at, began = time.monotonic(), None  # when the processes were started, and the robots
    interrupted = False
    died: set[int] = set()
    racked = spec.drive_rack
    share = len(shifts) if racked else 1  # a rack's CPU is split evenly among its drives
    with run_frame(spec, out, console, f"; {spec.robots} robots, nodes 1..{spec.robots}") as frame:
        server = frame.servers[0]
        if not spec.drive.no_telemetry:
            console.print(f"telemetry: rhc/{spec.robot(1)}/** .. rhc/{spec.robot(spec.robots)}/** on Zenoh")
        frame.watch(spec, out, console.print)
        try:
            x0, y0, theta0 = trajectory.start_pose
            drives = []
            for k, (dx, dy) in enumerate(shifts, start=1):
                robot_out = out / f"robot{k}"
                robot_out.mkdir(exist_ok=True)
                start = tuple(float(f"{v:g}") for v in (x0 + dx, y0 + dy, theta0))
                drive = drive_for(spec, k, start, robot_out, keys.key_file("Firmware", k), spec.drive.zenoh_config)
                drives.append(options_of("firmware", drive))
            if racked:
                (out / "rack.json").write_text(json.dumps(drives, indent=1) + "\n")
                firmwares = [_spawn(["firmware", *frame.bus_args, "--rack", str(out / "rack.json")],
                                    out / "drives.out")] * share
            else:
                firmwares = [_spawn(["firmware", *frame.bus_args, *drive], out / f"robot{k}" / "firmware.out")
                             for k, drive in enumerate(drives, start=1)]
            for k, (dx, dy) in enumerate(shifts, start=1):
                robot_out = out / f"robot{k}"
                control = controller_for(spec, k, robot_out, keys.key_file("Controller", k), spec.drive.zenoh_config,
                                         frame.interface, frame.channel, offset=(float(f"{dx:g}"), float(f"{dy:g}")),
                                         begin_on_signal=True)
                controllers.append(_spawn(["controller", *options_of("controller", control)],
                                          robot_out / "controller.out"))
            columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), TimeRemainingColumn()]
            with Progress(*columns, console=console, transient=True, refresh_per_second=1) as progress:
                task = progress.add_task(f"fleet of {spec.robots}: starting", total=spec.duration or None)
                start = FleetStart(controllers, [out / f"robot{k}" / "controller.out"
                                                 for k in range(1, spec.robots + 1)], spec.controller.ts)
                while any(c.poll() is None for c in controllers):
                    for k, firmware in enumerate(firmwares, start=1):
                        if firmware.poll() is not None and k not in died:
                            died.add(k)
                            console.print(f"robot {k}: its firmware ended early (code {firmware.returncode})")
                    for k, proc in enumerate(controllers):
                        for name, p, part in (("controller", proc, 1), ("firmware", firmwares[k], share)):
                            used = process_cpu_s(p.pid)
                            if used is not None:
                                cpu[k][name] = used / part
                    if server is not None and (used := process_cpu_s(server.pid)) is not None:
                        server_cpu[1] = used
                    if began is None and start.poll(time.monotonic()):
                        began = time.monotonic()
                        cpu_at_start = [dict(c) for c in cpu]
                        server_cpu[0] = server_cpu[1]
                        progress.update(task, description=f"fleet of {spec.robots}")
                    elif began is not None:
                        start.poll(time.monotonic())  # one that came ready late starts at once
                    if began is None:
                        time.sleep(0.5)
                    else:
                        show_progress(progress, task, began, spec.duration)
        except KeyboardInterrupt:
            interrupted = True
            console.print("interrupted: stopping the fleet")
        finally:
            for k, firmware in enumerate(firmwares):
                used = process_cpu_s(firmware.pid)
                if used is not None:
                    cpu[k]["firmware"] = used / share
            stop_processes(controllers)
            stop_processes(list(dict.fromkeys(firmwares)))  # a rack is every robot's firmware
    robots, failures = [], []
    for k in range(1, len(controllers) + 1):
        robot_out = out / f"robot{k}"
        problems = [f for f in (
            child_failure("controller", controllers[k - 1], robot_out / "controller.out", stopped_by_us=interrupted),
            child_failure("firmware", firmwares[k - 1], out / "drives.out" if racked else robot_out / "firmware.out",
                          stopped_by_us=k not in died))
            if f]
        if k in died and not problems:
            problems.append("firmware ended before the controller")
        summary = write_run_summary(robot_out, spec, shared=out)
        if summary is None:
            problems.append("controller wrote no summary")
        elif not summary.get("latency_samples"):
            problems.append("the firmware never reported a move it applied")
        if summary is not None and spec.controller.on_intrusion == "stop":
            problems += intrusion_lines(summary)
        run_cpu = {name: used - cpu_at_start[k - 1].get(name, 0.0) for name, used in cpu[k - 1].items()}
        robots.append(_robot_entry(k, shifts[k - 1], summary, cpu[k - 1], run_cpu, problems))
        failures += [f"robot {k}: {p}" for p in problems]
    fleet = _fleet_summary(out, spec, robots)
    fleet["start_up_s"] = None if began is None else began - spawned_at  # spawned to started together
    if None not in server_cpu:
        fleet["bus_server_cpu_run_s"] = server_cpu[1] - server_cpu[0]
    (out / "fleet.json").write_text(json.dumps(fleet, indent=1) + "\n")
    if spec.report:
        print_fleet(fleet)
    return outcome(out, failures, interrupted, fleet)


def _robot_entry(k: int, shift: tuple[float, float], summary: dict | None, cpu: dict, run_cpu: dict,
                 problems: list[str]) -> dict:
    summary = summary or {}
    fw = summary.get("firmware") or {}
    return {"robot": k, "node": k, "offset_m": list(shift),
            "rms_position_error_m": summary.get("rms_position_error_m"),
            "max_position_error_m": summary.get("max_position_error_m"),
            "latency_s_p50": summary.get("latency_s_p50"), "latency_s_p99": summary.get("latency_s_p99"),
            "latency_measured_s": summary.get("latency_measured_s"),
            "overruns": summary.get("overruns"), "periods": summary.get("periods"),
            "watchdog_trips_mid_run": summary.get("watchdog_trips_mid_run"),
            "frames_rejected": {**{f"ctrl.{cause}": n for cause, n in summary.get("frames_rejected", {}).items()},
                                **{f"fw.{cause}": n for cause, n in fw.get("frames_rejected", {}).items()}},
            "cpu_s": cpu, "cpu_run_s": run_cpu, "failures": problems}


def _fleet_summary(out: Path, spec: RunSpec, robots: list[dict]) -> dict:
    def read(name: str) -> dict | None:
        try:
            return json.loads((out / name).read_text())
        except (OSError, ValueError):
            return None

    def worst(key: str) -> float | None:
        values = [r[key] for r in robots if r.get(key) is not None]
        return max(values) if values else None

    # the worst robot's tracking and the fleet's trips, under the names a single run's summary uses
    trips = sum(r.get("watchdog_trips_mid_run") or 0 for r in robots)
    return {"rms_position_error_m": worst("rms_position_error_m"),
            "max_position_error_m": worst("max_position_error_m"), "watchdog_trips_mid_run": trips,
            "robots": robots, "count": len(robots), "duration_s": spec.duration, "ts": spec.controller.ts,
            "delay_s": spec.drive.delay, "trajectory": spec.controller.trajectory, "host": read("sentinel.json"),
            "bus": read("bus.json") if spec.bus.bitrate else None}


def _mm(value: float | None) -> str:
    return "n/a" if value is None else f"{value * 1e3:.2f}"


def _ms(value: float | None) -> str:
    return "n/a" if value is None else f"{value * 1e3:.1f}"


def print_fleet(fleet: dict) -> None:
    """One table: a row per robot, then the host's and the bus's figures."""
    table = Table(title=f"rhc-hil run: {fleet['count']} robots")
    for column in ("robot", "RMS / max mm (t >= 10 s)", "latency p50 / p99 ms", "overruns", "mid-run trips",
                   "CPU in the run, % of a core (ctl / fw)", "status"):
        table.add_column(column, justify="right" if column != "status" else "left")
    ran_s = max(1e-9, fleet["duration_s"] or 1e-9)
    for robot in fleet["robots"]:
        cpu = robot["cpu_run_s"]
        table.add_row(str(robot["robot"]),
                      f"{_mm(robot['rms_position_error_m'])} / {_mm(robot['max_position_error_m'])}",
                      f"{_ms(robot['latency_s_p50'])} / {_ms(robot['latency_s_p99'])}",
                      f"{robot['overruns']} of {robot['periods']}" if robot["periods"] is not None else "n/a",
                      str(robot["watchdog_trips_mid_run"]),
                      f"{100 * cpu.get('controller', 0) / ran_s:.0f} / {100 * cpu.get('firmware', 0) / ran_s:.0f}",
                      "; ".join(robot["failures"]) or "ok")
    Console().print(table)
    host, bus = fleet.get("host"), fleet.get("bus")
    if fleet.get("start_up_s") is not None:
        print(f"start-up: the robots started together {fleet['start_up_s']:.1f} s after their processes")
    if fleet.get("bus_server_cpu_run_s") is not None:
        print(f"bus server CPU in the run: {100 * fleet['bus_server_cpu_run_s'] / ran_s:.0f} % of a core")
    if host:
        print(f"sentinel beside the fleet: {host['overruns']} of {host['periods']} periods overran, "
              f"longest gap {host['gap_max_s'] * 1e3:.1f} ms")
    if bus:
        for name, value in bus_rows(bus):
            print(f"{name}: {value}")
