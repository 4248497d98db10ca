"""`rhc-hil firmware`: the simulated motor driver and robot as its own OS process.

A thin shell around firmware_sim.driver: a fixed-rate loop (default 500 Hz) integrates the
dynamics over the measured elapsed time, then lets the driver apply the moves of the
buffered plan whose instants have come, and reports each in a CmdTiming frame. The pose
(with its sampling instant in PoseTime) goes out at the feedback rate (default 100 Hz); wheel
speeds, encoders, torques and the heartbeat at their DBC cycle times (GenMsgCycleTime), never
faster than the pose; a ClockSync request is answered with a ClockEcho on the next iteration.
"""

from __future__ import annotations

import json
import math
import secrets
import statistics
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
from rhc_hil.bus.connect import named_bus_can_be_there, open_bus_or_report, start_receiver
from rhc_hil.bus.keys import Security, open_security, stale_epoch_hint
from rhc_hil.bus.protocol import (
    ESTOP_REASON_INTRUSION,
    LATCH_NUMBERS,
    OBSERVER_FEEDBACK,
    STATE_CODES,
    Decoded,
    Decoder,
    Encoder,
    accepted_frames_of,
    cycle_time_s,
    node_filters,
    refusals_by_cause,
    send_frame,
    signal_lsb,
    wrapped_time,
)

from rhc_hil.params import load_params
from rhc_hil.runtime.heap import freeze_start_up_heap
from rhc_hil.runtime.periods import came_due
from rhc_hil.runtime.realtime import RealtimeLoop, request_of

from .driver import Driver, DriverConfig
from .dynamics import DifferentialDrive
from .plant import load_plant

# After the buffered plan runs out, its last move holds this long before the watchdog trips.
# With a plan of h moves Ts apart timed for a latency D, a controller stall of up to
# (h - 1) Ts + WATCHDOG_S + D is ridden out before the drive brakes (docs/protocol.md).
WATCHDOG_S = 0.1


@dataclass(frozen=True)
class FirmwareConfig:
    """What the firmware process is told (rhc-hil firmware's options)."""

    interface: str | None = None
    channel: str | None = None
    node: int = 1
    delay: float = 0.0                    # injected transport delay to the drive, s
    clock_offset: float = 0.0             # added to the drive's time base, s (see Firmware.clock)
    jitter: float = 0.0                   # uniform +- on it, s
    delay_step: tuple[tuple[float, float], ...] | None = None  # (s after start, new delay)
    rate: float = 500.0                   # internal loop, Hz
    feedback_rate: float = 100.0          # Hz
    watchdog: float = WATCHDOG_S
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration: float = 0.0                 # 0: run on
    seed: int = 1
    config: str | None = None             # TOML parameter file
    plant: str | None = None              # the simulated robot's plant file (None: firmware_sim/plant.toml)
    out: str | None = None
    zenoh_config: str | None = None
    robot: str | None = None
    telemetry_rate: float = 0.0
    no_telemetry: bool = False
    key: str | None = None                # key file (None: RHC_HIL_KEY_FILE, else unauthenticated)
    on_intrusion: str = "stop"            # stop | count
    intrusion_threshold: tuple[int, float] | None = None  # (evidence, window s); None: bus.secoc's default
    new_state: bool = False               # start the freshness state afresh (fail closed otherwise)
    fd: bool = False                      # a CAN FD bus: FD frames, the pose in one PoseSample
    realtime: str | None = None           # --realtime's value (rhc_hil.runtime.realtime); None: normal priority
    cpu: int | None = None                # the loop thread's CPU (None: any)

ACCEPTED = frozenset({"WheelCmd", "Estop", "EstopClear", "ClearErrors", "ClockSync", "Resume"})
# the feedback for observers, each at its DBC cycle time (the pose has a rate of its own)
PERIODIC_FEEDBACK = OBSERVER_FEEDBACK
HEARTBEAT_REJECTED_MAX = 4095  # Heartbeat.RxRejected's 12 bits
LATCH_BLOCK = 16            # latch numbers reserved in the freshness state at a time
STALE_EPOCH_HINT_AFTER = 3  # verified frames of a role below its epoch before the hint


class LatchNumbers:
    """Latch numbers no start under this key has used: reserved LATCH_BLOCK at a time in the
    drive's freshness state (a failed reservation mid-run is counted, and numbering goes on
    past the block). Without a key, from a random start."""

    def __init__(self, security: Security | None) -> None:
        self.security = security
        if security is None:
            self._next, self._end = secrets.randbelow(LATCH_NUMBERS) + 1, math.inf
        else:
            self._next = security.store.reserve_latches(LATCH_BLOCK)  # at start: a failure is one line
            self._end = self._next + LATCH_BLOCK

    def __call__(self) -> int:
        """The next latch number."""
        if self._next >= self._end:
            first = self.security.guarded(lambda: self.security.store.reserve_latches(LATCH_BLOCK))
            if first is None:
                self._end += LATCH_BLOCK
            else:
                self._next, self._end = first, first + LATCH_BLOCK
        number = self._next
        self._next += 1
        return number


class Firmware:
    """The process shell: bus, loop, feedback and summary around the Driver."""

    def __init__(self, config: FirmwareConfig, bus: can.BusABC | None = None) -> None:
        self.config = config
        self.bus = bus  # opened once the set-up (keys, state) is done: see main_rack
        self.realtime = RealtimeLoop(request_of(config.realtime, config.cpu),
                                     lambda line: print(f"rhc-hil firmware: {line}", file=sys.stderr, flush=True))
        params = load_params(config.config)
        self.clock_offset_s = config.clock_offset
        self.t0 = self.clock()
        self.security = open_security(config.key, config.node, "Firmware", ACCEPTED, new_state=config.new_state,
                                      threshold=config.intrusion_threshold)
        security = self.security
        driver_config = DriverConfig(delay_s=config.delay, jitter_s=config.jitter, watchdog_s=config.watchdog,
                              delay_steps=tuple(config.delay_step or ()), seed=config.seed)
        plant = load_plant(params, config.plant)  # the robot it moves: its own parameters
        self.driver = Driver(DifferentialDrive(plant, tuple(config.start)), driver_config, self.t0,
                             latches=LatchNumbers(security))
        self.encoder = Encoder(config.node, security.authenticator if security else None, fd=config.fd)
        # a command beyond w~max (plus one DBC LSB of rounding) is not clipped: it is refused
        wheel_max = params.limits.wheel_speed_max + signal_lsb("WheelCmd", "LeftSpeed")
        self.decoder = Decoder(config.node, accept=ACCEPTED,
                               limits={f"WheelCmd.{side}Speed": (-wheel_max, wheel_max) for side in ("Left", "Right")},
                               verifier=security.verifier if security else None, fd=config.fd)
        self.intrusions: list[dict] = []  # when and how each intrusion was met
        self._said: set[str] = set()
        self.lock = threading.Lock()
        self.clock_requests: list[tuple[float, float]] = []  # (ReqTime, our receive time)
        self.send_errors = 0
        self.stop_event = threading.Event()
        self.loop_gap_max_s = 0.0  # the longest time between two loop iterations
        self.loop_late = 0  # iterations that came more than two periods after the one before
        from rhc_hil.telemetry.publisher import Telemetry

        self.telemetry = Telemetry(config.robot or f"robot{config.node}", "firmware", config.zenoh_config,
                                   enabled=not config.no_telemetry)

    def clock(self) -> float:
        """The drive's time base: this host's monotonic clock plus --clock-offset. Every time
        it sends and every ActAt it reads is on it; its checks of authentication keep the
        monotonic clock that their frames' arrival times are on."""
        return time.monotonic() + self.clock_offset_s

    @property
    def drive(self) -> DifferentialDrive:
        """The simulated robot."""
        return self.driver.drive

    # ----- receive ------------------------------------------------------------
    def on_frame(self, frame: Decoded, read_at: float) -> None:
        """An accepted frame, read at monotonic `read_at`: hand it to the driver."""
        driver = self.driver
        now = read_at + self.clock_offset_s
        with self.lock:
            if frame.name == "WheelCmd":
                driver.receive_move(frame.signals, now)
            elif frame.name == "Estop":
                driver.estop(intrusion=int(frame.signals["Reason"]) == ESTOP_REASON_INTRUSION)
            elif frame.name == "ClearErrors":
                driver.clear_errors(int(frame.signals["Latch"]))
            elif frame.name == "EstopClear":
                if driver.clear_estop(int(frame.signals["Latch"])) and self.security is not None:
                    self.security.verifier.rearm(read_at)  # the operator cleared it: watch afresh
            elif frame.name == "Resume":
                driver.resume(int(frame.signals["Latch"]))
            elif frame.name == "ClockSync":
                self.clock_requests.append((float(frame.signals["ReqTime"]), now))

    # ----- loop ---------------------------------------------------------------
    def begin(self, start: float) -> None:
        """The loop starts at `start` (this drive's clock): BOOT and every time in the
        summary count from here, not from the set-up."""
        rate = self.config.rate
        self._pose_every = max(1, round(rate / self.config.feedback_rate))
        # every periodic frame at its DBC cycle time, and none faster than the pose
        self._every = {name: max(self._pose_every, round(rate * cycle_time_s(name))) for name in PERIODIC_FEEDBACK}
        self._heartbeat_every = max(1, round(rate * cycle_time_s("Heartbeat")))
        self._telemetry_every = max(1, round(rate / (self.config.telemetry_rate or 10.0)))
        self.t0 = self.driver.started = start
        self._last = start

    def step(self, previous_tick: int, tick: int, now: float) -> None:
        """One iteration of the loop at `now` (this drive's clock), after ticks
        previous_tick+1..tick (those between were missed): the dynamics, the moves that came
        due, and every frame due, each stamped `now`. It reads no clock itself."""
        driver = self.driver
        gap, self._last = now - self._last, now
        period = 1.0 / self.config.rate
        # the targets in force since the last iteration act over the whole gap, then the
        # moves that came due take effect: a late loop acts late, as it would
        self.drive.advance(gap)
        self.loop_gap_max_s = max(self.loop_gap_max_s, gap)
        self.loop_late += gap > 2 * period
        with self.lock:
            applied = driver.tick(now, gap)
            requests, self.clock_requests = self.clock_requests, []
        for move in applied:
            self._send("CmdTiming", Plan=move.plan, ActAt=move.stamp, AvailTime=wrapped_time(move.available),
                       ApplyTime=wrapped_time(now))
        for req_time, received in requests:
            self._send("ClockEcho", ReqTime=req_time, RecvTime=wrapped_time(received),
                       SendTime=wrapped_time(now))
        if came_due(previous_tick, tick, self._pose_every):
            self._send_pose(now)
        for name, due_every in self._every.items():
            if came_due(previous_tick, tick, due_every):
                self._send_periodic(name)
        if came_due(previous_tick, tick, self._telemetry_every):
            self._publish_state(now)
        if came_due(previous_tick, tick, self._heartbeat_every):
            self._watch_security(now)
            self._send("Heartbeat", State=STATE_CODES[driver.state], Faults=driver.faults, Latch=driver.latch_wire,
                       RxRejected=min(self.decoder.rejected_total(), HEARTBEAT_REJECTED_MAX),
                       SendTime=wrapped_time(now))

    def _say(self, key: str, line: str) -> None:
        if key not in self._said:
            self._said.add(key)
            print(f"rhc-hil firmware: {line}", flush=True)

    def _watch_security(self, now: float) -> None:
        """Ten times a second: react to each intrusion by the policy, and say once if the
        other side's key setting differs, if a role's frames come with old freshness, or if
        the freshness state could not be written."""
        rejected = self.decoder.rejected
        if self.security is None:
            if rejected["auth_without_key"]:
                self._say("one-sided", "frames on the bus carry authenticators, but this firmware has no --key: "
                                       "they are refused (give both sides the same key)")
            return
        with self.lock:
            verifier = self.security.verifier
            if rejected["unauthenticated"] >= 20 and not verifier.verified and not verifier.unpaired_tags:
                self._say("one-sided", "frames arrive without authenticators: is the controller running "
                                       "without --key? They are refused")
            for role, count in verifier.stale_epochs.items():
                if count >= STALE_EPOCH_HINT_AFTER:
                    self._say(f"stale-{role}", stale_epoch_hint(role, verifier.role_epochs[role]))
            if self.security.state_errors:
                self._say("state", f"the freshness state could not be written ({self.security.state_error}): "
                                   "counted, and the drive goes on; a restart may then take a replay")
            for detected in verifier.intrusions[len(self.intrusions):]:
                self._on_intrusion(detected, verifier)

    def _on_intrusion(self, detected: float, verifier) -> None:
        """One intrusion, detected at `detected` (monotonic): stop and latch, or count it and
        watch again once its window has passed."""
        self.intrusions.append({"detected_monotonic_s": detected,
                                "detected_at_s": detected + self.clock_offset_s - self.t0,
                                "policy": self.config.on_intrusion, "failures_so_far": verifier.failures_total})
        if self.config.on_intrusion == "stop":
            self.driver.estop(intrusion=True)
            self._say(f"intrusion-{len(self.intrusions)}",
                      "INTRUSION: a burst of authentication failures; the drive is stopped and latched until the "
                      "operator's `rhc-hil estop --clear`")
        else:
            verifier.rearm(detected + verifier.threshold[1])
            self._say("intrusion", "INTRUSION: a burst of authentication failures; --on-intrusion count: "
                                   "driving on the authenticated frames")

    def _publish_state(self, now: float) -> None:
        drive, driver = self.drive, self.driver
        left, right = drive.wheel_speeds()
        x, y, theta = drive.pose
        self.telemetry.publish("state", {
            "t": now, "pose": {"x": x, "y": y, "theta": theta}, "wheels": {"left": left, "right": right},
            "torques": {"left": drive.torque_left, "right": drive.torque_right}, "state": driver.state,
            "faults": driver.faults, "applied_delay_s": driver.holds[-1] if driver.holds else None})
        if driver.applied_moves % 10 == 0 or driver.state != "RUNNING":
            self.telemetry.publish("health", {
                "t": now, "frames_rejected": dict(self.decoder.rejected),
                "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
                "frames_received": dict(self.decoder.received), "frames_sent": dict(self.encoder.sent),
                "refusals_by_cause": refusals_by_cause(self.decoder.rejected),
                "intrusion": bool(self.intrusions), "intrusions": len(self.intrusions),
                "evictions": self.security.verifier.evictions if self.security else 0,
                "latch": self.driver.latch_wire, "send_errors": self.send_errors,
                "authenticated": self.security is not None})

    def _send_pose(self, now: float) -> None:
        """The pose as the robot was at `now`, then the instant it was sampled (on an FD bus
        both in one PoseSample frame)."""
        x, y, theta = self.drive.pose
        if self.config.fd:
            self._send("PoseSample", X=x, Y=y, Theta=math.remainder(theta, math.tau), SampleTime=wrapped_time(now))
        elif self._send("Pose", X=x, Y=y, Theta=math.remainder(theta, math.tau)):
            self._send("PoseTime", PoseCounter=self.encoder.last_counter("Pose"), SampleTime=wrapped_time(now))

    def _send_periodic(self, name: str) -> None:
        """One of the feedback frames an observer reads (see PERIODIC_FEEDBACK)."""
        drive = self.drive
        if name == "WheelState":
            left, right = drive.wheel_speeds()
            in_force = self.driver.in_force
            self._send("WheelState", LeftSpeed=left, RightSpeed=right, AppliedAt=in_force.stamp if in_force else 0.0)
        elif name == "Encoder":
            self._send("Encoder", LeftPosition=drive.position_left, RightPosition=drive.position_right)
        elif name == "Torques":
            self._send("Torques", LeftTorque=drive.torque_left, RightTorque=drive.torque_right)

    def _send(self, name: str, **signals: float) -> bool:
        sent = send_frame(self.bus, self.encoder, name, 0.01, **signals)
        self.send_errors += not sent
        return sent

    def summary(self) -> dict:
        """What the firmware measured, for the run summary."""
        driver = self.driver
        holds = sorted(driver.holds)
        return {
            "node": self.config.node, "started_monotonic_s": self.t0, "clock_offset_s": self.clock_offset_s,
            "realtime": self.realtime.summary(),
            "injected_delay_s": self.config.delay,
            "injected_jitter_s": self.config.jitter,
            "delay_changes": driver.delay_changes,
            "applied_commands": driver.applied_moves,
            "hold_delay_s_p50": statistics.median(holds) if holds else None,
            "hold_delay_s_p99": holds[int(0.99 * (len(holds) - 1))] if holds else None,
            "final_state": driver.state, "faults": driver.faults,
            "frames_sent": dict(self.encoder.sent), "frames_received": dict(self.decoder.received),
            "frames_rejected": dict(self.decoder.rejected), "frames_refused": dict(self.encoder.refused),
            "refusals_by_cause": refusals_by_cause(self.decoder.rejected),
            "authentication": self.security.summary() if self.security else None,
            "intrusion": self.intrusions[0] if self.intrusions else None, "intrusions": self.intrusions,
            "latch": driver.latch_wire, "latch_kind": driver.latch_kind, "latches": driver.latches_made,
            "resets_refused": dict(driver.resets_refused),
            "moves_refused_held": driver.moves_refused_held, "resumes": driver.resumes,
            "send_errors": self.send_errors,
            "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
            "frames_lost": self.decoder.lost, "frames_late": self.decoder.late,
            "plan_moves_refused": {"older_plan": driver.schedule.refused_old,
                                   "passed_in_plan": driver.schedule.refused_late,
                                   "duplicate": driver.schedule.duplicates},
            "watchdog_events": driver.watchdog_events, "watchdog_s": self.config.watchdog,
            "ended_at_s": self.clock() - self.t0,
            "loop_gap_max_s": self.loop_gap_max_s, "loop_late": self.loop_late,
            "bus_outages": self.bus.outages, "bus_reconnects": self.bus.reconnects,
            "frames_dropped_by_kernel": getattr(self.bus, "kernel_drops", None),
            "read_lag_s_max": self.decoder.read_lag_max_s,
        }


class RackLoop:
    """The drives' loop core: a fixed rate on absolute deadlines of the first drive's clock
    (its rate and duration), each drive stepped in turn. `step(now)` takes the instant and
    hands back when it is next due; it sleeps and reads no clock. A deadline missed by more
    than a period is skipped, not made up in a burst (the dynamics integrate over the real gap)."""

    def __init__(self, drives: list[Firmware], start: float) -> None:
        first = drives[0]
        self.drives = drives
        self.period = 1.0 / first.config.rate
        self.start = start
        self.end = start + first.config.duration if first.config.duration else None
        self.tick = 0
        for drive in drives:
            drive.begin(start)

    @property
    def due(self) -> float:
        """The instant of the next tick, on the first drive's clock."""
        return self.start + (self.tick + 1) * self.period

    def step(self, now: float) -> float | None:
        """The tick due at `now` (the first drive's clock; late by more than a period, the ticks
        missed are gone, as on a real drive); the next one's instant, or None once the
        duration is over."""
        if self.end is not None and now >= self.end:
            return None
        previous_tick = self.tick
        self.tick = max(previous_tick + 1, int((now - self.start) / self.period))
        for drive in self.drives:
            drive.step(previous_tick, self.tick, now)
        return self.due


def run_loop(drives: list[Firmware], stop_event: threading.Event) -> None:
    """The shell around the rack's loop core: sleep until it is due, call it with the first
    drive's clock. One loop for the rack: the first drive's scheduling, in every drive's
    summary; a tick called a period or more late counts towards the runaway guard."""
    first = drives[0]
    realtime = first.realtime
    for drive in drives:
        drive.realtime = realtime
    realtime.enter()  # the receiver and the telemetry run already, at normal priority
    rack = RackLoop(drives, first.clock())
    due: float | None = rack.due
    while due is not None and not stop_event.is_set():
        pause = due - first.clock()
        if pause > 0:
            time.sleep(pause)
        realtime.note(time.monotonic(), pause <= -rack.period)
        due = rack.step(first.clock())


def receive(bus: can.BusABC, drives: list[Firmware], stop_event: threading.Event) -> None:
    """Read the bus for every drive: validate each frame with its node's decoder, hand it to
    that drive."""
    by_node = {drive.config.node: drive for drive in drives}
    secured = [drive.security for drive in drives if drive.security is not None]

    def housekeeping(now: float, read_lag_s: float = 0.0) -> None:
        for security in secured:
            security.housekeeping(now, read_lag_s=read_lag_s)

    decoders = {node: drive.decoder for node, drive in by_node.items()}
    for node, frame, read_at in accepted_frames_of(bus, decoders, stop_event,
                                                   housekeeping=housekeeping if secured else None):
        by_node[node].on_frame(frame, read_at)


def main(config: FirmwareConfig) -> int:
    """Run the firmware until its duration, SIGTERM or SIGINT. The command line checked every
    value before this starts."""
    return main_rack([config])


def main_rack(configs: list[FirmwareConfig]) -> int:
    """Run several drives in this one process, as a rack of drives shares one bus: one bus
    connection (filtered for their nodes), one receiver, one loop. Bus, rate, duration, clock
    offset and FD are the first drive's; each drive keeps its own node, robot, key and out."""
    first = configs[0]
    filters = [f for config in configs for f in node_filters(config.node)]
    if not named_bus_can_be_there(first, "firmware"):  # before anything starts: no Zenoh session to end
        return 2
    drives = [Firmware(config) for config in configs]  # a bad key or state is a one-line error before the bus
    bus = open_bus_or_report(first, "firmware", can_filters=filters, fd=first.fd)
    if bus is None:
        for drive in drives:
            drive.telemetry.close()
        return 2
    for drive in drives:
        drive.bus = bus
    stop_event = threading.Event()
    for drive in drives:
        drive.stop_event = stop_event
    if any(drive.security is None for drive in drives):
        print("rhc-hil firmware: unauthenticated (no --key): E2E only, any node on the bus can drive it",
              file=sys.stderr, flush=True)
    freeze_start_up_heap()  # no full collection walks the start-up's objects inside the loop
    rx = start_receiver(stop_event, lambda: receive(bus, drives, stop_event))
    try:
        run_loop(drives, stop_event)
    finally:
        stop_event.set()
        for drive in drives:
            drive.telemetry.close()
            drive.drive.stop_now()
        rx.join(timeout=1.0)
        bus.shutdown()
        for drive in drives:
            if drive.security is not None:  # a failed write is counted, and the summary still written
                drive.security.housekeeping(time.monotonic(), final=True)
            if drive.config.out:
                Path(drive.config.out).mkdir(parents=True, exist_ok=True)
                (Path(drive.config.out) / "firmware.json").write_text(json.dumps(drive.summary(), indent=2) + "\n")
    return 0
