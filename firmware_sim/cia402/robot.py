"""`rhc-hil firmware --profile cia402`: the simulated robot with a CiA 402 drive per wheel.

Robot k's wheels are nodes 2k-1 (left) and 2k (right), as a real robot's two drives would
be. The loop core `Cia402Robot.step(now) -> next due` advances the robot's dynamics
(firmware_sim.dynamics, with the plant file's parameters) and then each drive
(firmware_sim.cia402.wheel_drive), whose velocity demand feeds that wheel's speed loop;
`main` only opens the bus, waits and calls. With --out it writes firmware.json and pose.csv,
the robot's true pose every 10 ms on the host's monotonic clock (the simulation's ground
truth, which no CANopen object carries).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import canopen
from rhc_hil.bus.canopen_network import close_canopen, open_canopen, stop_on_signals

from rhc_hil.params import load_params

from ..dynamics import MAX_CATCH_UP_S, MAX_STEP_S, DifferentialDrive
from ..plant import load_plant
from ..transport import TransportDelay
from .wheel_drive import EDS_FILE, WheelDrive


@dataclass(frozen=True)
class Cia402Config:
    """What the CiA 402 robot is told (rhc-hil firmware --profile cia402's options)."""

    interface: str | None = None
    channel: str | None = None
    node: int = 1                         # the robot: its drives are nodes 2k-1 and 2k
    rate: float = 500.0                   # the drives' loop, Hz
    delay: float = 0.0                    # injected transport delay of the frames to the drives (RPDOs), s
    jitter: float = 0.0                   # uniform +- on it, s
    delay_step: tuple[tuple[float, float], ...] | None = None  # (s after start, new delay)
    seed: int = 1
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration: float = 0.0                 # 0: run on
    config: str | None = None
    plant: str | None = None
    eds: str | None = None                # the drives' EDS (None: firmware_sim/cia402/wheel_drive.eds)
    out: str | None = None
    fd: bool = False                      # classic CAN frames: CANopen's PDOs are 8 bytes
    safe_torque_off: bool = False         # both drives' STO inputs open: they stay in SWITCH ON DISABLED


POSE_LOG_S = 0.01  # the true pose in the run's pose.csv, every 10 ms


def wheel_nodes(robot: int) -> tuple[int, int]:
    """The node ids of robot `robot`'s left and right wheel drives."""
    return 2 * robot - 1, 2 * robot


class Cia402Robot:
    """The loop core: one robot's dynamics and its two wheel drives, advanced by `step`."""

    def __init__(self, config: Cia402Config, network: canopen.Network, now: float) -> None:
        params = load_plant(load_params(config.config), config.plant)
        self.plant = DifferentialDrive(params, pose=config.start)
        left, right = wheel_nodes(config.node)
        eds = config.eds or EDS_FILE
        self.drives = tuple(WheelDrive(node, network, eds, TransportDelay(
            config.delay, config.jitter, tuple(config.delay_step or ()), config.seed + k, now))
            for k, node in enumerate((left, right)))
        for drive in self.drives:
            drive.safe_torque_off = config.safe_torque_off
        self.period_s = 1.0 / config.rate
        self.last = now
        self.next_due = now
        self.steps = 0
        self.overruns = 0
        self.poses: list[tuple[float, float, float, float]] = []  # (monotonic s, x, y, theta), every POSE_LOG_S
        self._next_pose_at = now

    def start(self, now: float) -> None:
        """Boot both drives (their boot-up messages, then their heartbeats)."""
        for drive in self.drives:
            drive.start(now)

    def step(self, now: float) -> float:
        """Advance the robot and its drives to `now`; returns when the next step is due (the
        deadlines a late call passed are skipped, each an overrun)."""
        plant = self.plant
        speeds = plant.wheel_speeds()
        angles = (plant.position_left, plant.position_right)
        for k, drive in enumerate(self.drives):
            drive.step(now, speeds[k], angles[k])
        # the time until `now` in steps of at most MAX_STEP_S, each under the demands of its
        # start: a late call (the host stalled) still ramps a stop as the drive would have
        elapsed = min(max(0.0, now - self.last), MAX_CATCH_UP_S)
        self.last = now
        steps = max(1, math.ceil(elapsed / MAX_STEP_S))
        for _ in range(steps):
            left, right = (drive.demand(elapsed / steps) for drive in self.drives)
            plant.powered_left, plant.powered_right = left is not None, right is not None
            plant.set_wheel_targets(left or 0.0, right or 0.0)
            plant.step(elapsed / steps)
        self.steps += 1
        if now >= self._next_pose_at:
            self.poses.append((now, *plant.pose))
            self._next_pose_at += POSE_LOG_S
        self.next_due += self.period_s
        if now - self.next_due >= self.period_s:
            missed = math.floor((now - self.next_due) / self.period_s)
            self.overruns += missed
            self.next_due += missed * self.period_s
        return self.next_due

    def summary(self) -> dict:
        """What the run did, for firmware.json."""
        plant = self.plant
        return {"profile": "cia402", "steps": self.steps, "overruns": self.overruns,
                "pose": list(plant.pose), "injected_delay_s": self.drives[0].transport.delay_s,
                "delay_changes": self.drives[0].transport.delay_changes,
                "drives": [{"node": d.id, "power": d.power.value, "nmt": d.node.nmt.state, "syncs": d.syncs,
                            "faults": d.faults, "emcy": [f"0x{c:04X}" for c in d.emcy_sent]} for d in self.drives]}


def main(config: Cia402Config) -> int:
    """Run the robot until its duration, SIGTERM or SIGINT; 2 with one line if the bus or
    the EDS cannot be had."""
    network = open_canopen(config, "firmware")
    if network is None:
        return 2
    stop = stop_on_signals()
    try:
        robot = Cia402Robot(config, network, time.monotonic())
    except ValueError as exc:
        print(f"rhc-hil firmware: error: {exc}", file=sys.stderr, flush=True)
        network.disconnect()
        return 2
    nodes = ", ".join(str(d.id) for d in robot.drives)
    print(f"rhc-hil firmware: CiA 402 drives, nodes {nodes}, on {config.interface or 'the configured bus'}",
          file=sys.stderr, flush=True)
    robot.start(time.monotonic())
    started = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            if config.duration and now - started >= config.duration:
                break
            due = robot.step(now)
            stop.wait(max(0.0, due - time.monotonic()))
    finally:
        for drive in robot.drives:
            drive.node.nmt.stop_heartbeat()
        if config.out:  # before the disconnect, which waits for the bus thread's last read
            Path(config.out).mkdir(parents=True, exist_ok=True)
            (Path(config.out) / "firmware.json").write_text(json.dumps(robot.summary(), indent=2) + "\n")
            with (Path(config.out) / "pose.csv").open("w", newline="") as handle:
                writer = csv.writer(handle)
                writer.writerow(("monotonic_s", "x", "y", "theta"))
                writer.writerows(robot.poses)
        close_canopen(network, "firmware")
    return 0
