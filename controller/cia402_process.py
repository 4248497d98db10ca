"""`rhc-hil controller --profile cia402`: the RHC law driving robots of two CiA 402 wheel
drives each, as their CANopen master (controller.cia402_master). One network has one master
and one SYNC producer: with `robots` N > 1 this one process masters robots node..node+N-1,
each following its own copy of the trajectory at its fleet offset (trajectory.fleet_offsets).

SYNC runs at Ts / sync_divisor (10 ms at the defaults); the drives sample their wheels at
each SYNC and take their targets at the next. Every Ts the law steps on the pose from wheel
odometry (controller.odometry), sampled at the latest SYNC, and its first move goes to both
drives as target velocities, numbered. A real drive holds its last target: there is no plan
buffer here, so a controller stall shows as it would on a real robot.

The latency D is measured, not assumed: each move's time from being sent until the left
drive shows it in force (0x2001 in TPDO1), the median over the last `latency_window`. The
robot stands still, with the law not yet stepping, until `latency_window` moves have been
timed; then the reference clock starts.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rhc_hil.bus.canopen_network import close_canopen, open_canopen, stop_on_signals

from rhc_hil.params import load_params

from .cia402_master import MasterError, WheelDrives, WheelSample, bring_up
from .cia402_master import stop as stop_all
from .config import HEARTBEAT_WAIT_S, PLAN_LEAD_S
from .factory import make_controller
from .kinematics import wheel_speeds
from .odometry import WheelOdometry
from .trajectory import Shifted, fleet_offsets
from .trajectory_file import make_trajectory

MOVE_NUMBERS = 65535  # 0x2000 is 16 bits; 0 is "not timed"


@dataclass(frozen=True)
class Cia402ControllerConfig:
    """What the CiA 402 master is told (rhc-hil controller --profile cia402's options)."""

    interface: str | None = None
    channel: str | None = None
    node: int = 1                         # the (first) robot: its drives are nodes 2K-1 and 2K
    robots: int = 1                       # robots node..node+robots-1, each at its fleet offset
    trajectory: str = "eight"
    mode: str = "robust"
    ts: float = 0.1
    sync_divisor: int = 10                # SYNC every ts / sync_divisor
    duration: float = 0.0
    latency_window: int = 20
    plan_lead: float = PLAN_LEAD_S
    heartbeat_timeout: float = HEARTBEAT_WAIT_S
    start: tuple[float, float, float] | None = None  # where the (first) robot stands at start (None: on the path)
    config: str | None = None
    eds: str | None = None
    out: str | None = None
    fd: bool = False


class Cia402Controller:
    """One robot's loop core: odometry from each SYNC's sample, the law every Ts, moves
    numbered. The robot follows the trajectory moved by `offset`, from `config.start` so moved."""

    def __init__(self, config: Cia402ControllerConfig, drives: WheelDrives,
                 offset: tuple[float, float] = (0.0, 0.0)) -> None:
        params = load_params(config.config).replace("rhc", sample_time_s=config.ts)
        self.params = params
        self.config = config
        self.drives = drives
        self.trajectory = make_trajectory(config.trajectory)
        start = config.start
        if start is None:
            ref = self.trajectory.sample(np.array([0.0]))
            start = (float(ref.x[0]), float(ref.y[0]), float(ref.theta[0]))
        start = (start[0] + offset[0], start[1] + offset[1], start[2])
        if offset != (0.0, 0.0):
            self.trajectory = Shifted(self.trajectory, *offset)
        self.offset = offset
        self.law = make_controller(params, self.trajectory, config.mode)
        robot = params.robot
        self.odometry = WheelOdometry(robot.track_width_m, robot.wheel_radius_m, start)
        self._sample: tuple[float, tuple[float, float, float]] | None = None
        self._lock = threading.Lock()
        self.move = 0
        self.t0: float | None = None          # the reference's start (monotonic s)
        self.rows: list[tuple] = []
        drives.listener = self._on_sample

    def _on_sample(self, sample: WheelSample) -> None:
        pose = self.odometry.update(sample.left_rad, sample.right_rad)
        with self._lock:
            self._sample = (sample.heard_at, pose)

    def latency_s(self) -> float | None:
        """The median of the last `latency_window` moves' times to be in force."""
        recent = self.drives.latencies[-self.config.latency_window:]
        return statistics.median(recent) if len(recent) >= self.config.latency_window else None

    def _send(self, left: float, right: float) -> None:
        self.move = self.move % MOVE_NUMBERS + 1
        self.drives.command(left, right, self.move)

    def step(self, now: float) -> None:
        """One control period at `now`: still while the latency is learnt, then the law."""
        with self._lock:
            sample = self._sample
        latency = self.latency_s()
        if sample is None or latency is None:
            self._send(0.0, 0.0)
            return
        if self.t0 is None:
            self.t0 = now
        self.law.set_delay(latency + self.config.plan_lead)
        heard_at, pose = sample
        t = now - self.t0
        result = self.law.step(t, pose, pose_age=max(0.0, now - heard_at))
        robot = self.params.robot
        left, right = wheel_speeds(result.v, result.w, robot.track_width_m, robot.wheel_radius_m)
        self._send(left, right)
        self.rows.append((now, t, heard_at, *pose, result.v, result.w, latency))

    def summary(self) -> dict:
        """What the run did, for controller.json."""
        latencies = self.drives.latencies
        return {"profile": "cia402", "nodes": [n.id for n in self.drives.nodes], "offset_m": list(self.offset),
                "mode": self.config.mode, "trajectory": self.config.trajectory,
                "reference_start_monotonic_s": self.t0, "steps": len(self.rows),
                "samples": self.drives.samples, "moves_timed": len(latencies),
                "latency_s_p50": statistics.median(latencies) if latencies else None,
                "latency_s_p99": sorted(latencies)[int(0.99 * (len(latencies) - 1))] if latencies else None,
                "latency_estimate_s": self.latency_s(), "sync_period_s": self.config.ts / self.config.sync_divisor,
                "odometry_pose": list(self.odometry.pose)}


STOP_WAIT_MAX_S = 4.0  # the stop at the end, at most: within the 5 s a run gives a process to end
LOG_COLUMNS = ("monotonic_s", "t", "sample_heard_s", "x", "y", "theta", "v", "w", "latency_s")


def main(config: Cia402ControllerConfig) -> int:
    """Run the master until its duration (counted from the last robot's start), SIGTERM or
    SIGINT. A drive that will not come up is one line and exit 1, with nothing driven; a bus
    that cannot be had, exit 2. Writes controller.json and log.csv per robot (in `out`, or
    out/robot<k> for more than one)."""
    from rhc_hil.firmware_sim.cia402.wheel_drive import EDS_FILE

    network = open_canopen(config, "controller")
    if network is None:
        return 2
    stop = stop_on_signals()
    sync_s = config.ts / config.sync_divisor
    robots = range(config.node, config.node + config.robots)
    try:
        drives = [WheelDrives(network, k, config.eds or str(EDS_FILE), sync_s) for k in robots]
        cores = [Cia402Controller(config, d, shift) for d, shift in zip(drives, fleet_offsets(config.robots),
                                                                        strict=True)]
        bring_up(network, drives, sync_s, config.heartbeat_timeout)
    except MasterError as exc:
        print(f"rhc-hil controller: error: {exc}", file=sys.stderr, flush=True)
        network.sync.stop()
        network.disconnect()
        return 1
    nodes = ", ".join(str(n.id) for d in drives for n in d.nodes)
    print(f"rhc-hil controller: CiA 402 master of nodes {nodes}, SYNC every {sync_s * 1000:g} ms",
          file=sys.stderr, flush=True)
    # each robot's law at its own phase of Ts, as independent robots' would be: N solves back
    # to back would hold the process (and its SYNC thread) for N solves at once
    began = time.monotonic()
    due = [began + k * config.ts / len(cores) for k in range(len(cores))]
    periods, overruns = [0] * len(cores), [0] * len(cores)
    try:
        while not stop.is_set():
            k = min(range(len(cores)), key=due.__getitem__)
            if stop.wait(max(0.0, due[k] - time.monotonic())):
                break
            now = time.monotonic()
            starts = [core.t0 for core in cores]
            if config.duration and None not in starts and now - max(starts) >= config.duration:
                break
            cores[k].step(now)
            periods[k] += 1
            due[k] += config.ts
            if due[k] < now:  # a stall: the periods it passed are gone
                overruns[k] += math.floor((now - due[k]) / config.ts) + 1
                due[k] = now + config.ts
    finally:
        # over a link that holds each frame back by D, the stop takes two of them
        latency = max((core.latency_s() or 0.0) for core in cores)
        stop_all(network, drives, sync_s, timeout_s=min(STOP_WAIT_MAX_S, 1.0 + 2.5 * latency))
        if config.out:  # before the disconnect, which waits for the bus thread's last read
            for k, core in enumerate(cores):
                out = Path(config.out) if config.robots == 1 else Path(config.out) / f"robot{robots[k]}"
                out.mkdir(parents=True, exist_ok=True)
                summary = {**core.summary(), "periods": periods[k], "overruns": overruns[k]}
                (out / "controller.json").write_text(json.dumps(summary, indent=2) + "\n")
                with (out / "log.csv").open("w", newline="") as handle:
                    writer = csv.writer(handle)
                    writer.writerow(LOG_COLUMNS)
                    writer.writerows(core.rows)
        close_canopen(network, "controller")
    return 0
