"""`rhc-hil run --profile cia402`: the main job with a CiA 402 drive per wheel (docs/cia402.md).

Robot k's wheels are nodes 2k-1 and 2k, each robot's drives one process (`rhc-hil firmware
--profile cia402 --node k`). One CANopen network has one NMT master and one SYNC producer,
so one `rhc-hil controller --profile cia402 --robots N` masters every robot, each at its
fleet offset. The run hears every SYNC on the bus itself.

A robot's figures are judged from the drive's side: the true pose its drive process logged
(pose.csv) against the reference, from the instant the master started it; the master's
latency estimate against the injected delay; the SYNC period on the bus against 0x1006; the
odometry against the true pose. A single robot's files are in the run's folder, a fleet's in
robot<k>/, with fleet.json beside them.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import threading
import time
from bisect import bisect_left
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from rhc_hil.bus.connect import ReconnectingBus
from rhc_hil.controller.cia402_process import Cia402ControllerConfig
from rhc_hil.controller.trajectory import Shifted, fleet_offsets
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.firmware_sim.cia402.robot import Cia402Config

from .child_argv import options_of
from .fleet import _fleet_summary, _robot_entry, print_fleet, process_cpu_s
from .run import (
    LAST_WINDOW_S,
    Staller,
    _spawn,
    bus_rows,
    child_failure,
    judged,
    length_text,
    outcome,
    run_frame,
    show_progress,
    start_recorder,
    stop_process,
    stop_processes,
)
from .run_spec import RunSpec, RunSummary
from .simulate import SETTLE_TIME_S, tracking_stats

SYNC_COB_ID = 0x080
# the master's stop takes up to 4 s over a delayed link, and a python-canopen process takes
# a second or more to leave its bus on a loaded host (5 s were not enough once in 10 fleets)
STOP_GRACE_S = 10.0


class SyncHeard:
    """Every SYNC on the bus, stamped as this process hears it (monotonic s)."""

    def __init__(self, interface: str, channel: str) -> None:
        self.times: list[float] = []
        self._bus = ReconnectingBus(interface, channel, can_filters=[{"can_id": SYNC_COB_ID, "can_mask": 0x7FF}])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._hear, daemon=True)
        self._thread.start()

    def _hear(self) -> None:
        while not self._stop.is_set():
            frame = self._bus.recv(0.1)
            if frame is not None and frame.arbitration_id == SYNC_COB_ID:
                self.times.append(time.monotonic())

    def stop(self) -> dict:
        """Stop hearing; the SYNCs' count, mean period and p99 interval (s)."""
        self._stop.set()
        self._thread.join(timeout=2)
        self._bus.shutdown()
        times = self.times
        if len(times) < 3:
            return {"syncs": len(times)}
        gaps = sorted(b - a for a, b in zip(times, times[1:], strict=False))
        return {"syncs": len(times), "sync_period_on_bus_s": (times[-1] - times[0]) / (len(times) - 1),
                "sync_interval_p99_s": gaps[int(0.99 * (len(gaps) - 1))]}


def _rows(path: Path) -> list[dict]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def true_pose_at(true: list[tuple[float, float, float, float]], times: list[float], at: float) -> tuple[float, float]:
    """The drive's true (x, y) at monotonic `at`, between the logged poses around it
    (`times`: the poses' own, in order)."""
    k = min(max(bisect_left(times, at), 1), len(true) - 1)
    a, b = true[k - 1], true[k]
    f = (at - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
    return a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])


def robot_figures(folder: Path, trajectory, injected_s: float) -> dict | None:
    """One robot's figures from its folder (controller.json, log.csv, firmware.json,
    pose.csv) against `trajectory` (the robot's own, shifted): tracking of the true pose
    over t >= 10 s and the last 10 s of the master's run, latency, odometry. None if the
    master wrote nothing."""
    master, drive = _read(folder / "controller.json"), _read(folder / "firmware.json") or {}
    if master is None:
        return None
    figures = {**master, "injected_delay_s": injected_s, "firmware": drive,
               "latency_measured_s": master.get("latency_estimate_s")}
    t0, log = master.get("reference_start_monotonic_s"), _rows(folder / "log.csv")
    true = [(float(r["monotonic_s"]), float(r["x"]), float(r["y"]), float(r["theta"]))
            for r in _rows(folder / "pose.csv")] if (folder / "pose.csv").exists() else []
    if t0 is None or not log or len(true) < 2:
        return figures
    end = float(log[-1]["t"])
    t = np.array([m - t0 for m, *_ in true if 0.0 <= m - t0 <= end])
    at = np.array([(x, y) for m, x, y, _ in true if 0.0 <= m - t0 <= end])
    if not t.size:
        return figures
    ref = trajectory.sample(t)
    err = np.hypot(at[:, 0] - ref.x, at[:, 1] - ref.y)
    # NaN (no samples in the window: a run shorter than it) is written as None
    rms, worst, rms_last, worst_last = (None if math.isnan(v) else float(v) for v in (
        *tracking_stats(t, err, SETTLE_TIME_S), *tracking_stats(t, err, end - LAST_WINDOW_S)))
    times = [p[0] for p in true]
    along = [math.hypot(float(r["x"]) - x, float(r["y"]) - y)
             for r in log for x, y in [true_pose_at(true, times, float(r["sample_heard_s"]))]]
    odometry, final = master["odometry_pose"], drive.get("pose")
    figures.update({
        "rms_position_error_m": rms, "max_position_error_m": worst, "rms_position_error_last10s_m": rms_last,
        "max_position_error_last10s_m": worst_last, "tracked_s": end,
        "odometry_worst_along_m": max(along),
        "odometry_end_error_m": math.hypot(odometry[0] - final[0], odometry[1] - final[1]) if final else None,
        "odometry_end_heading_error_rad": abs(odometry[2] - final[2]) if final else None,
        "watchdog_trips_mid_run": sum(1 for d in drive.get("drives", []) for code in d["emcy"] if code != "0x0000"),
        "latency_samples": master.get("moves_timed", 0)})
    return figures


def drive_argv(spec: RunSpec, robot: int, start: tuple[float, float, float], out: Path, bus: list[str]) -> list[str]:
    """Robot `robot`'s drives' command line: the run's delay, plant and loop rate."""
    drive = spec.drive
    config = Cia402Config(node=robot, rate=drive.rate, delay=drive.delay, jitter=drive.jitter,
                          delay_step=drive.delay_step, seed=drive.seed + 2 * (robot - 1), start=start,
                          config=drive.config, plant=drive.plant, eds=spec.eds, out=str(out))
    return ["firmware", "--profile", "cia402", *bus, *options_of("firmware", config)]


def master_argv(spec: RunSpec, start: tuple[float, float, float] | None, out: Path, bus: list[str]) -> list[str]:
    """The master's command line: every robot of the run, from `spec.node` on."""
    control = spec.controller
    config = Cia402ControllerConfig(node=spec.node, robots=spec.robots, trajectory=control.trajectory,
                                    mode=control.mode, ts=control.ts, sync_divisor=spec.sync_divisor,
                                    duration=control.duration, latency_window=control.latency_window,
                                    plan_lead=control.plan_lead, heartbeat_timeout=control.heartbeat_timeout,
                                    start=start, config=control.config, eds=spec.eds, out=str(out))
    return ["controller", "--profile", "cia402", *bus, *options_of("controller", config)]


MASTER_UP = "rhc-hil controller: CiA 402 master of nodes"  # the master's line once every drive is enabled


def run_cia402(spec: RunSpec) -> RunSummary:
    """Run the spec's robots as CiA 402 drives under one master; write each robot's
    summary.json (and a fleet's fleet.json); what it measured."""
    console = Console(stderr=True, quiet=not spec.report)
    out = Path(spec.out)
    trajectory = make_trajectory(spec.controller.trajectory)
    shifts = fleet_offsets(spec.robots)
    robots = range(spec.node, spec.node + spec.robots)
    folders = {k: out if spec.robots == 1 else out / f"robot{k}" for k in robots}
    start = spec.start or trajectory.start_pose
    drives: dict[int, subprocess.Popen] = {}
    master = staller = recorder = None
    interrupted, died = False, set()
    cpu: dict[str, float] = {}
    cpu_at_start: dict[str, float] | None = None  # when every drive was enabled
    enabled_at = None
    nodes = f"nodes {2 * spec.node - 1}..{2 * (spec.node + spec.robots - 1)}"
    with run_frame(spec, out, console, f"; CiA 402, {nodes}") as frame:
        console.print("unauthenticated: CANopen has no authentication, any node on the bus can drive the robots"
                      + (" (RHC_HIL_KEY_FILE is not used)" if os.environ.get("RHC_HIL_KEY_FILE") else ""))
        if not spec.drive.no_telemetry:
            console.print("telemetry: none (the CiA 402 processes publish nothing on Zenoh)")
        frame.watch(spec, out, console.print)
        syncs = SyncHeard(frame.interface, frame.channel)
        try:
            recorder = start_recorder(spec, frame, out)
            for k, (dx, dy) in zip(robots, shifts, strict=True):
                folders[k].mkdir(parents=True, exist_ok=True)
                drives[k] = _spawn(drive_argv(spec, k, (start[0] + dx, start[1] + dy, start[2]), folders[k],
                                              frame.bus_args), folders[k] / "firmware.out")
            drives_started = time.monotonic()
            master = _spawn(master_argv(spec, start, out, frame.bus_args), out / "controller.out")
            if spec.stall:
                staller = Staller(list(spec.stall), {"controller": (master, time.monotonic()),
                                                     "firmware": (drives[spec.node], drives_started)})
                staller.start()
            columns = [TextColumn("[progress.description]{task.description}"), BarColumn(), TimeRemainingColumn()]
            with Progress(*columns, console=console, transient=True, refresh_per_second=1) as progress:
                task = progress.add_task("CiA 402 run: bringing the drives up", total=spec.duration or None)
                while master.poll() is None:
                    died |= {k for k, proc in drives.items() if proc.poll() is not None}
                    if died:
                        break
                    cpu.update({f"firmware{k}": process_cpu_s(p.pid) or 0.0 for k, p in drives.items()})
                    cpu["controller"] = process_cpu_s(master.pid) or cpu.get("controller", 0.0)
                    if enabled_at is None and MASTER_UP in (out / "controller.out").read_text(errors="replace"):
                        enabled_at, cpu_at_start = time.monotonic(), dict(cpu)
                        progress.update(task, description="CiA 402 run" if spec.duration else
                                        "CiA 402 run (until Ctrl-C)")
                    if enabled_at is None:
                        time.sleep(0.5)
                    else:
                        show_progress(progress, task, enabled_at, spec.duration)
        except KeyboardInterrupt:
            interrupted = True
            console.print("interrupted: stopping the processes")
        finally:
            if staller is not None:
                staller.stop()
            stop_process(master, STOP_GRACE_S)  # the master first: it brings the wheels to rest, then stops SYNC
            stop_processes([*drives.values(), recorder], STOP_GRACE_S)
            bus_syncs = syncs.stop()
            ended_at = time.monotonic()
    failures = [f for f in [child_failure("controller", master, out / "controller.out", stopped_by_us=interrupted)]
                + [child_failure(f"robot {k}'s drives", p, folders[k] / "firmware.out", stopped_by_us=k not in died)
                   for k, p in drives.items()] if f]
    failures += [f"robot {k}'s drives ended before the controller" for k in sorted(died)
                 if not any(f.startswith(f"robot {k}'s") for f in failures)]
    summaries = {}
    for k, (dx, dy) in zip(robots, shifts, strict=True):
        figures = robot_figures(folders[k], Shifted(trajectory, dx, dy), spec.drive.delay)
        if figures is None:
            if not failures:
                failures.append("controller wrote no summary")
            continue
        figures.update({"node": k, **bus_syncs, "host": _read(out / "sentinel.json"),
                        "bus": _read(out / "bus.json") if spec.bus.bitrate else None})
        if not figures.get("latency_samples") and not failures:
            failures.append(f"robot {k}: its drives never showed a move in force (0x2001)")
        failures += [f"robot {k}: node {d['node']} sent EMCY {' '.join(d['emcy'])} and ended in {d['power']}"
                     for d in (figures.get("firmware") or {}).get("drives", []) if d["emcy"]]
        (folders[k] / "summary.json").write_text(json.dumps(figures, indent=2) + "\n")
        summaries[k] = figures
    if spec.robots > 1:
        run_cpu = {name: used - (cpu_at_start or {}).get(name, 0.0) for name, used in cpu.items()}
        entries = [_robot_entry(k, tuple(s["offset_m"]), s, {}, {
            "controller": run_cpu.get("controller", 0.0) / spec.robots, "firmware": run_cpu.get(f"firmware{k}", 0.0)},
            []) for k, s in summaries.items()]
        fleet = {**_fleet_summary(out, spec, entries), "profile": "cia402", **bus_syncs,
                 "cpu_window_s": None if enabled_at is None else ended_at - enabled_at}
        (out / "fleet.json").write_text(json.dumps(fleet, indent=1) + "\n")
        if spec.report:
            print_fleet(fleet)
        return outcome(out, failures, interrupted, fleet)
    summary = summaries.get(spec.node)
    if summary is not None and spec.report:
        print_cia402(summary)
    if interrupted or failures or summary is None:
        return outcome(out, failures, interrupted, summary)
    return outcome(out, failures, interrupted, summary, judged(spec, summary, out / "summary.json", console))


def print_cia402(summary: dict) -> None:
    """A CiA 402 run's summary as a rich table."""
    mm = length_text

    def ms(value):
        return "n/a" if value is None else f"{value * 1e3:.1f} ms"

    table = Table(title="rhc-hil run --profile cia402")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_row("tracking of the true pose, RMS / max (t >= 10 s)",
                  f"{mm(summary.get('rms_position_error_m'))} / {mm(summary.get('max_position_error_m'))}")
    last = (summary.get("rms_position_error_last10s_m"), summary.get("max_position_error_last10s_m"))
    table.add_row("tracking RMS / max (last 10 s)", f"{mm(last[0])} / {mm(last[1])}")
    table.add_row("latency measured / injected", f"{ms(summary.get('latency_measured_s'))} / "
                                                  f"{ms(summary.get('injected_delay_s'))}")
    table.add_row("SYNC period: 0x1006 / on the bus (p99 interval)",
                  f"{ms(summary.get('sync_period_s'))} / {ms(summary.get('sync_period_on_bus_s'))} "
                  f"({ms(summary.get('sync_interval_p99_s'))})")
    table.add_row("odometry off the true pose: at the end / worst along",
                  f"{mm(summary.get('odometry_end_error_m'))} / {mm(summary.get('odometry_worst_along_m'))}")
    table.add_row("master periods overrun", f"{summary.get('overruns')} of {summary.get('periods')}")
    host = summary.get("host")
    if host:
        table.add_row("sentinel: overruns, longest gap", f"{host['overruns']} of {host['periods']}, "
                                                          f"{host['gap_max_s'] * 1e3:.1f} ms")
    drives = (summary.get("firmware") or {}).get("drives", [])
    table.add_row("EMCY sent by the drives", ", ".join(f"node {d['node']}: {' '.join(d['emcy'])}" for d in drives
                                                        if d["emcy"]) or "none")
    table.add_row("authentication", "none: CANopen has none")
    bus = summary.get("bus")
    if bus:
        for row in bus_rows(bus):
            table.add_row(*row)
    Console().print(table)
