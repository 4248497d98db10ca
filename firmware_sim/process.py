"""`rhc-hil firmware`: the simulated motor driver and robot as its own OS process.

A fixed-rate loop (default 500 Hz) integrates the dynamics by measured elapsed time. Each
valid wheel command is applied after an injected actuation delay (plus jitter), in real
time, and a CmdTiming frame reports when it was received and applied. Wheel state,
encoders, pose and torques go out at the feedback rate (default 100 Hz), a heartbeat at
10 Hz. State machine: BOOT -> READY -> RUNNING -> FAULT (watchdog) or ESTOP.
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import statistics
import threading
import time
from pathlib import Path

import can

from bus.connect import add_bus_arguments, open_bus_or_report, start_receiver
from bus.protocol import FAULT_ESTOP, FAULT_WATCHDOG, STATE_CODES, Decoder, Encoder, accepted_frames, wrapped_time
from controller.error_model import wrap_angle
from controller.params import load_params
from rhc_hil.telemetry.args import add_telemetry_arguments

from .dynamics import STOPPED_BELOW_RAD_S, DifferentialDrive

BOOT_TIME_S = 0.2


class Firmware:
    """The driver's state machine, command queue and dynamics."""

    def __init__(self, args: argparse.Namespace, bus: can.BusABC) -> None:
        self.args = args
        self.bus = bus
        params = load_params(args.config)
        self.drive = DifferentialDrive(params, tuple(args.start))
        self.encoder = Encoder(args.node)
        # a command beyond w~max (plus one DBC LSB of rounding) is not clipped: it is refused
        wheel_max = params.limits.wheel_speed_max + 0.001
        self.decoder = Decoder(args.node, accept=frozenset({"WheelCmd", "Estop", "ClearErrors"}),
                               limits={f"WheelCmd.{side}Speed": (-wheel_max, wheel_max) for side in ("Left", "Right")})
        self.state = "BOOT"
        self.faults = 0
        self.queue: list[tuple[float, int, float, float, float]] = []  # (apply_at, seq, left, right, recv)
        self.lock = threading.Lock()
        self.last_valid_cmd = None
        self.cleared = True
        self.holds: list[float] = []
        self.send_errors = 0
        self.rng = random.Random(args.seed)
        self.stop_event = threading.Event()
        self.last_seq = 0
        self.t0 = time.monotonic()
        self.delay = args.delay  # the injected actuation delay now; --delay-step changes it mid-run
        self.pending_delay_steps = sorted(args.delay_step or [])
        self.delay_changes: list[dict] = []  # each step as it happened, on CLOCK_MONOTONIC
        self.watchdog_events: list[dict] = []  # when it fired, the last command before, when the wheels stopped
        self.loop_gap_max_s = 0.0  # the longest time between two loop iterations
        self.loop_late = 0  # iterations that came more than two periods after the one before
        self.gap_since_command_s = 0.0
        from rhc_hil.telemetry.publisher import Telemetry

        self.telemetry = Telemetry(args.robot or f"robot{args.node}", "firmware", args.zenoh_config,
                                   enabled=not args.no_telemetry)

    # ----- receive ------------------------------------------------------------
    def rx_loop(self) -> None:
        """Read frames, validate them and queue commands with their injected delay."""
        for frame, now in accepted_frames(self.bus, self.decoder, self.stop_event):
            with self.lock:
                if frame.name == "WheelCmd":
                    self._on_command(frame.signals, now)
                elif frame.name == "Estop":
                    self.state = "ESTOP"
                    self.faults |= FAULT_ESTOP
                    self.queue.clear()
                    self.drive.stop_now()
                elif frame.name == "ClearErrors":
                    if self.state in ("FAULT", "ESTOP"):
                        self.state = "READY"
                    self.faults = 0
                    self.cleared = True

    def _on_command(self, signals: dict, now: float) -> None:
        if self.state in ("ESTOP", "BOOT") or (self.state == "FAULT" and not self.cleared):
            return
        jitter = self.rng.uniform(-1, 1) * self.args.jitter if self.args.jitter else 0.0
        delay = max(0.0, self.delay + jitter)
        heapq.heappush(self.queue, (now + delay, int(signals["Seq"]), signals["LeftSpeed"],
                                    signals["RightSpeed"], now))
        self.last_valid_cmd = now
        self.gap_since_command_s = 0.0
        if self.state in ("READY", "FAULT"):
            if self.watchdog_events and self.watchdog_events[-1]["resumed_at_s"] is None:  # after a trip
                self.watchdog_events[-1]["resumed_at_s"] = now - self.t0
            self.state = "RUNNING"

    # ----- loop ---------------------------------------------------------------
    def run(self) -> None:
        """The fixed-rate loop on absolute monotonic deadlines."""
        period = 1.0 / self.args.rate
        feedback_every = max(1, round(self.args.rate / self.args.feedback_rate))
        heartbeat_every = max(1, round(self.args.rate / 10))
        telemetry_every = max(1, round(self.args.rate / (self.args.telemetry_rate or 10.0)))
        start = time.monotonic()
        last = start
        tick = 0
        end = start + self.args.duration if self.args.duration else None
        while not self.stop_event.is_set():
            tick += 1
            deadline = start + tick * period
            pause = deadline - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            now = time.monotonic()
            if end is not None and now >= end:
                break
            gap, last = now - last, now
            # the targets in force since the last iteration act over the whole gap, then this
            # iteration's commands and watchdog take effect: a late loop acts late, as it would
            self.drive.advance(gap)
            with self.lock:
                self._note_gap(gap, period)
                self._step_delay(now)
                if self.state == "BOOT" and now - start >= BOOT_TIME_S:
                    self.state = "READY"
                self._apply_due(now)
                self._watchdog(now)
                self._note_stop(now)
            if tick % feedback_every == 0:
                self._send_feedback()
            if tick % telemetry_every == 0:
                self._publish_state(now)
            if tick % heartbeat_every == 0:
                self._send("Heartbeat", State=STATE_CODES[self.state], Faults=self.faults,
                           RxRejected=min(self.decoder.rejected_total(), 65535),
                           SendTime=wrapped_time(time.monotonic()))

    def _open_trip(self) -> dict | None:
        """The latest watchdog event while the wheels have neither stopped nor resumed."""
        event = self.watchdog_events[-1] if self.watchdog_events else None
        return event if event and event["stopped_at_s"] is None and event["resumed_at_s"] is None else None

    def _note_gap(self, gap: float, period: float) -> None:
        """Keep how late the loop ran: overall, and since the last valid command for the
        watchdog event that may follow (the firmware cannot act while it is not scheduled).
        No command is accepted while a trip is open, so its gap is the one since the command."""
        self.loop_gap_max_s = max(self.loop_gap_max_s, gap)
        self.loop_late += gap > 2 * period
        self.gap_since_command_s = max(self.gap_since_command_s, gap)
        trip = self._open_trip()
        if trip:
            trip["loop_gap_max_s"] = self.gap_since_command_s

    def _note_stop(self, now: float) -> None:
        """Record when the wheels came to a stop after the latest watchdog trip."""
        trip = self._open_trip()
        if trip and max(abs(s) for s in self.drive.wheel_speeds()) < STOPPED_BELOW_RAD_S:
            trip["stopped_at_s"] = now - self.t0

    def _apply_due(self, now: float) -> None:
        while self.queue and self.queue[0][0] <= now:
            _, seq, left, right, received = heapq.heappop(self.queue)
            hold = now - received
            if self.state == "RUNNING":
                self.drive.set_wheel_targets(left, right)
                self.holds.append(hold)
                self.last_seq = seq
                self._send("CmdTiming", Seq=seq, HoldDelay=hold, Applied=1, RecvTime=wrapped_time(received))

    def _step_delay(self, now: float) -> None:
        """Apply the --delay-step changes that have come due (commands received from now on)."""
        while self.pending_delay_steps and now - self.t0 >= self.pending_delay_steps[0][0]:
            at, delay = self.pending_delay_steps.pop(0)
            self.delay = delay
            self.delay_changes.append({"at_s": at, "monotonic_s": now, "delay_s": delay})

    def _watchdog(self, now: float) -> None:
        if self.state != "RUNNING" or self.last_valid_cmd is None:
            return
        if now - self.last_valid_cmd > self.args.watchdog:
            self.watchdog_events.append({"fired_at_s": now - self.t0,
                                         "last_command_at_s": self.last_valid_cmd - self.t0, "stopped_at_s": None,
                                         "resumed_at_s": None, "loop_gap_max_s": self.gap_since_command_s})
            self.state = "FAULT"
            self.faults |= FAULT_WATCHDOG
            self.cleared = False
            self.queue.clear()
            self.drive.stop_now()  # PI loops brake to zero within the torque limit

    def _publish_state(self, now: float) -> None:
        drive = self.drive
        left, right = drive.wheel_speeds()
        x, y, theta = drive.pose
        self.telemetry.publish("state", {
            "t": now, "pose": {"x": x, "y": y, "theta": theta}, "wheels": {"left": left, "right": right},
            "torques": {"left": drive.torque_left, "right": drive.torque_right}, "state": self.state,
            "faults": self.faults, "applied_delay_s": self.holds[-1] if self.holds else None})
        if len(self.holds) % 10 == 0 or self.state != "RUNNING":
            self.telemetry.publish("health", {
                "t": now, "frames_rejected": dict(self.decoder.rejected),
                "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
                "frames_received": dict(self.decoder.received), "frames_sent": dict(self.encoder.sent),
                "send_errors": self.send_errors})

    def _send_feedback(self) -> None:
        drive = self.drive
        left, right = drive.wheel_speeds()
        self._send("WheelState", LeftSpeed=left, RightSpeed=right, LastSeq=self.last_seq)
        self._send("Encoder", LeftPosition=drive.position_left, RightPosition=drive.position_right)
        x, y, theta = drive.pose
        self._send("Pose", X=x, Y=y, Theta=float(wrap_angle(theta)))
        self._send("Torques", LeftTorque=drive.torque_left, RightTorque=drive.torque_right)

    def _send(self, name: str, **signals: float) -> None:
        try:
            self.bus.send(self.encoder.encode(name, **signals), timeout=0.01)
        except (can.CanError, OSError):
            self.send_errors += 1

    def summary(self) -> dict:
        """What the firmware measured, for the run summary."""
        holds = sorted(self.holds)
        return {
            "node": self.args.node, "injected_delay_s": self.args.delay, "injected_jitter_s": self.args.jitter,
            "delay_changes": self.delay_changes,
            "applied_commands": len(holds),
            "hold_delay_s_p50": statistics.median(holds) if holds else None,
            "hold_delay_s_p99": holds[int(0.99 * (len(holds) - 1))] if holds else None,
            "final_state": self.state, "faults": self.faults,
            "frames_sent": dict(self.encoder.sent), "frames_received": dict(self.decoder.received),
            "frames_rejected": dict(self.decoder.rejected), "send_errors": self.send_errors,
            "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
            "frames_lost": self.decoder.lost, "watchdog_events": self.watchdog_events,
            "watchdog_s": self.args.watchdog, "ended_at_s": time.monotonic() - self.t0,
            "loop_gap_max_s": self.loop_gap_max_s, "loop_late": self.loop_late,
            "bus_outages": self.bus.outages, "bus_reconnects": self.bus.reconnects,
        }


def parse_delay_step(text: str) -> tuple[float, float]:
    """argparse type for --delay-step: 'T:D', both finite seconds >= 0."""
    from rhc_hil.cli import nonnegative_seconds

    at, sep, delay = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"must be T:D (seconds after start : new delay), got {text!r}")
    return nonnegative_seconds(at), nonnegative_seconds(delay)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The firmware's command-line options."""
    from rhc_hil.cli import nonnegative_seconds, parse_pose, positive_seconds

    add_bus_arguments(parser)
    parser.add_argument("--node", type=int, default=1)
    parser.add_argument("--delay", type=nonnegative_seconds, default=0.0, help="injected actuation delay, s")
    parser.add_argument("--jitter", type=nonnegative_seconds, default=0.0, help="uniform +- jitter on it, s")
    parser.add_argument("--delay-step", type=parse_delay_step, action="append", metavar="T:D",
                        help="from T s after start, inject D s instead (repeatable)")
    parser.add_argument("--rate", type=positive_seconds, default=500.0, help="internal loop rate, Hz")
    parser.add_argument("--feedback-rate", type=positive_seconds, default=100.0, help="feedback frames, Hz")
    # 3.5 periods at the default Ts = 0.1 s: 3 lost commands in a row trip it. At exactly 3
    # periods, 2 lost ones would too whenever the next was a hair late (it arrives 0.3 s
    # after the last valid one): a coin toss on every lost pair.
    parser.add_argument("--watchdog", type=positive_seconds, default=0.35,
                        help="command timeout, s (3 lost commands at Ts = 0.1 s)")
    parser.add_argument("--start", type=parse_pose, default=(0.0, 0.0, 0.0), help="X,Y,THETA")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="stop after, s (0: run on)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--config", default=None)
    parser.add_argument("--out", default=None, help="folder for firmware.json")
    add_telemetry_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Run the firmware until --duration, SIGTERM or SIGINT."""
    bus = open_bus_or_report(args, "firmware")
    if bus is None:
        return 2
    firmware = Firmware(args, bus)
    rx = start_receiver(firmware.stop_event, firmware.rx_loop)
    try:
        firmware.run()
    finally:
        firmware.stop_event.set()
        firmware.telemetry.close()
        firmware.drive.stop_now()
        rx.join(timeout=1.0)
        bus.shutdown()
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            (Path(args.out) / "firmware.json").write_text(json.dumps(firmware.summary(), indent=2) + "\n")
    return 0
