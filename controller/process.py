"""`rhc-hil controller`: the RHC as its own OS process, talking to the firmware over CAN.

Start-up waits for the firmware's heartbeat. Then, every Ts on absolute monotonic
deadlines: take the freshest pose, run the controller, convert (v, w) to wheel speeds,
send the command. The actuation latency is measured online: for each command the
firmware reports its hold time (receive -> apply) in CmdTiming; the controller adds the
one-way bus time, half of (round trip - hold), from its own monotonic clock. A median over
a window drives D in the RHC when it drifts past a threshold. No pose for N periods: zero
wheel speeds and hold until fresh feedback returns.
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from collections import deque
from pathlib import Path

import can
import numpy as np

from bus.connect import BusError, ReconnectingBus, add_bus_arguments, open_bus_or_report, start_receiver
from bus.protocol import STATE_NAMES, Decoder, Encoder, accepted_frames, clock_difference
from rhc_hil.telemetry.args import add_telemetry_arguments

from .kinematics import wheel_speeds
from .params import load_params
from .trajectory import make_trajectory

HEARTBEAT_WAIT_S = 10.0


def _all_beyond(values: list[float], centre: float, margin: float) -> bool:
    """Every value more than `margin` above `centre`, or every value more than `margin` below."""
    return all(v > centre + margin for v in values) or all(v < centre - margin for v in values)


def robust_latency(samples: deque[float], threshold: float, change_run: int) -> float:
    """The latency estimate: the median of the window, unless the newest `change_run` samples
    all sit on one side of it by more than `threshold` and 4 median absolute deviations
    (so jitter alone does not trigger it). Then the latency has stepped: the window restarts
    from those samples, and the estimate follows in `change_run` commands instead of half a
    window."""
    estimate = statistics.median(samples)
    if not change_run or len(samples) <= change_run:
        return estimate
    newest = [samples[i] for i in range(-change_run, 0)]
    if not _all_beyond(newest, estimate, threshold):  # a steady latency: no spread to compute
        return estimate
    spread = statistics.median(abs(s - estimate) for s in samples)
    if not _all_beyond(newest, estimate, max(threshold, 4 * spread)):
        return estimate
    samples.clear()
    samples.extend(newest)
    return statistics.median(samples)


def firmware_dropped_commands(previous: str | None, state: str, resynced: bool) -> bool:
    """Whether a heartbeat shows the firmware dropped the commands it held: it restarted
    (BOOT, a counter resynchronisation, READY straight after RUNNING) or it stopped on a
    fault or an e-stop (FAULT, ESTOP clear its queue)."""
    if previous is None:
        return False
    if resynced or (state == "READY" and previous == "RUNNING"):
        return True
    return state in ("BOOT", "FAULT", "ESTOP") and previous != state


class Feedback:
    """The latest feedback from the firmware, written by the receive thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.pose: tuple[float, float, float] | None = None
        self.pose_time = 0.0
        self.state: str | None = None
        self.faults = 0
        self.firmware_rejected = 0
        self.resyncs = 0  # heartbeats showing the firmware dropped the commands it held
        self.feedback_one_way: deque[float] = deque(maxlen=20)  # s, firmware send -> our receive
        # (seq, hold, receive time here, firmware receive time as a wrapped time stamp)
        self.timings: deque[tuple[int, float, float, float]] = deque(maxlen=1000)


class ControllerProcess:
    """The control loop, its receive thread and its measurements."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.bus: ReconnectingBus | None = None  # opened once the slow set-up is done (see main)
        params = load_params(args.config).replace("rhc", sample_time_s=args.ts, delay_s=args.initial_delay)
        self.params = params
        self.trajectory = make_trajectory(args.trajectory)
        # imported here: the solver stack is slow to import, and every command parses our flags
        from .factory import make_controller

        self.controller = make_controller(params, self.trajectory, args.mode)
        self.encoder = Encoder(args.node)
        self.decoder = Decoder(args.node, accept=frozenset({"Heartbeat", "WheelState", "Encoder", "Pose",
                                                            "CmdTiming", "Torques"}))
        self.feedback = Feedback()
        self.stop_event = threading.Event()
        self.sent_at: dict[int, float] = {}
        self.latency_samples: deque[float] = deque(maxlen=args.latency_window)
        self.all_latency: list[float] = []
        self.delay_updates = 0
        self.latency_measured: float | None = None  # the window's estimate; D follows it past the threshold
        self.delay_log: list[dict] = []  # each move of D, on CLOCK_MONOTONIC
        self.resyncs_handled = 0
        self.feedback_latency = 0.0  # s, firmware -> controller, updated with the command latency
        self.overruns = 0
        self.stale_periods = 0
        self.rows: list[dict] = []
        self.period_jitter: list[float] = []
        self.pose_to_cmd: list[float] = []
        self.round_trips: list[float] = []
        from rhc_hil.telemetry.publisher import Telemetry

        self.telemetry = Telemetry(args.robot or f"robot{args.node}", "controller", args.zenoh_config,
                                   enabled=not args.no_telemetry, queryables={"config": self.active_config})
        self.telemetry_every = max(1, round(1.0 / (args.ts * args.telemetry_rate))) if args.telemetry_rate else 1

    def active_config(self) -> dict:
        """The active parameters, for the rhc/<robot>/controller/config queryable."""
        from .params import params_as_dict

        return {"params": params_as_dict(self.params), "mode": self.controller.mode,
                "delay_s": self.controller.delay, "d": self.controller.d, "gamma_s": self.controller.gamma,
                "trajectory": self.trajectory.name, "node": self.args.node}

    def rx_loop(self) -> None:
        """Decode feedback frames; keep the freshest pose and the timing reports."""
        fb = self.feedback
        for frame, now in accepted_frames(self.bus, self.decoder, self.stop_event):
            s = frame.signals
            with fb.lock:
                if frame.name == "Pose":
                    fb.pose, fb.pose_time = (s["X"], s["Y"], s["Theta"]), now
                elif frame.name == "Heartbeat":
                    state = STATE_NAMES.get(int(s["State"]), "?")
                    if firmware_dropped_commands(fb.state, state, frame.resynced):
                        fb.resyncs += 1  # the commands in flight are gone: resynchronise
                    fb.state, fb.faults = state, int(s["Faults"])
                    fb.firmware_rejected = int(s["RxRejected"])
                    # the feedback's own one-way time (the Pose frames take the same path)
                    fb.feedback_one_way.append(clock_difference(now, float(s["SendTime"])))
                elif frame.name == "CmdTiming" and s["Applied"]:
                    fb.timings.append((int(s["Seq"]), float(s["HoldDelay"]), now, float(s["RecvTime"])))

    def wait_for_firmware(self) -> None:
        """Block until a heartbeat arrives; clear a latched fault."""
        deadline = time.monotonic() + self.args.heartbeat_timeout
        while time.monotonic() < deadline and not self.stop_event.is_set():
            with self.feedback.lock:
                state = self.feedback.state
            if state in ("READY", "RUNNING"):
                return
            if state in ("FAULT", "ESTOP"):
                self._send("ClearErrors")
            time.sleep(0.05)
        if not self.stop_event.is_set():
            raise BusError(f"no heartbeat from firmware node {self.args.node} within "
                           f"{self.args.heartbeat_timeout:.0f} s: is `rhc-hil firmware` running on this bus?")

    def _send(self, name: str, **signals: float) -> bool:
        try:
            self.bus.send(self.encoder.encode(name, **signals), timeout=0.02)
            return True
        except (can.CanError, OSError):
            return False

    def _feedback_latency(self) -> float:
        """Firmware -> controller one-way time: from the heartbeat's send time where the
        clocks are shared, else half the command round trip."""
        if self.args.clock == "shared":
            with self.feedback.lock:
                samples = list(self.feedback.feedback_one_way)
            return statistics.median(samples) if samples else 0.0
        recent = self.round_trips[-self.args.latency_window:]
        return statistics.median(recent) / 2 if recent else 0.0

    def _update_latency(self) -> None:
        """Fold new CmdTiming reports into the latency estimate; move D past the threshold;
        refresh the feedback's own latency."""
        fb = self.feedback
        with fb.lock:
            reports = list(fb.timings)
            fb.timings.clear()
        for seq, hold, received, firmware_received in reports:
            sent = self.sent_at.pop(seq, None)
            if sent is None:
                continue
            round_trip = max(0.0, received - sent - hold)
            self.round_trips.append(round_trip)
            if self.args.clock == "shared":  # same host: both ends read one CLOCK_MONOTONIC
                one_way = clock_difference(firmware_received, sent)
            else:  # a remote firmware: assume the two directions are alike
                one_way = round_trip / 2
            sample = hold + one_way
            self.latency_samples.append(sample)
            self.all_latency.append(sample)
        if len(self.latency_samples) >= 3:
            estimate = robust_latency(self.latency_samples, self.args.latency_threshold, self.args.latency_change_run)
            self.latency_measured = estimate
            if abs(estimate - self.controller.delay) > self.args.latency_threshold:
                self.controller.set_delay(estimate)
                self.delay_updates += 1
                self.delay_log.append({"monotonic_s": time.monotonic(), "delay_s": estimate})
        self.feedback_latency = self._feedback_latency()

    def run(self) -> None:
        """The control loop on absolute deadlines t0 + k Ts."""
        ts = self.args.ts
        robot = self.params.robot
        start = time.monotonic()
        steps = int(round(self.args.duration / ts)) if self.args.duration else None
        seq = 0
        k = 0
        previous_tick = None
        while not self.stop_event.is_set() and (steps is None or k <= steps):
            deadline = start + k * ts
            pause = deadline - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            tick = time.monotonic()
            previous_period = ts if previous_tick is None else tick - previous_tick
            if previous_tick is not None:
                self.period_jitter.append(previous_period - ts)
            previous_tick = tick
            self._update_latency()
            with self.feedback.lock:
                pose, pose_time, state = self.feedback.pose, self.feedback.pose_time, self.feedback.state
                resyncs = self.feedback.resyncs
            if resyncs != self.resyncs_handled:  # new firmware state: forget commands in flight
                self.resyncs_handled = resyncs
                self.controller.reset()
                self.sent_at.clear()
            t = k * ts
            stale = pose is None or tick - pose_time > self.args.stale_periods * ts
            if stale:
                self.stale_periods += 1
                v = w = 0.0
                self.controller.reset()
                row = {"t": t, "stale": 1}
            else:
                # the pose's age: since its frame arrived, plus the frame's own time on the way
                pose_age = tick - pose_time + self.feedback_latency
                result = self.controller.step(t, pose, pose_age=pose_age)
                v, w = result.v, result.w
                # ref_pose and error are at the instant the pose was measured, t - pose_age
                ref = result.ref_pose
                row = {"t": t, "x": pose[0], "y": pose[1], "theta": pose[2], "x_ref": ref[0], "y_ref": ref[1],
                       "theta_ref": ref[2], "pose_age_s": pose_age, "e1": result.error[0],
                       "e2": result.error[1], "e3": result.error[2], "qp_iterations": result.iterations,
                       "solve_time_us": result.solve_time_s * 1e6, "step_time_us": result.step_time_s * 1e6,
                       "fallback": result.fallback, "stale": 0}
            left, right = wheel_speeds(v, w, robot.track_width_m, robot.wheel_radius_m)
            seq = (seq + 1) % 65536
            if state == "FAULT":
                self._send("ClearErrors")
            sent = time.monotonic()  # before the send call: the firmware may read it before send returns
            self._send("WheelCmd", LeftSpeed=left, RightSpeed=right, Seq=seq)
            self.sent_at[seq] = sent
            if not stale:
                self.pose_to_cmd.append(sent - pose_time)
            if len(self.sent_at) > 4096:
                self.sent_at.pop(next(iter(self.sent_at)))
            row.update({"v": v, "w": w, "wheel_left": left, "wheel_right": right,
                        "delay_used_s": self.controller.delay, "torque_left": 0.0, "torque_right": 0.0})
            self.rows.append(row)
            if time.monotonic() > start + (k + 1) * ts:
                self.overruns += 1
            if k % self.telemetry_every == 0:
                self._publish_state(row, stale, None if stale else result, tick, previous_period)
            if k % max(1, round(1 / ts)) == 0:
                self.telemetry.publish("health", {
                    "t": tick, "frames_rejected": dict(self.decoder.rejected),
                    "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
                    "frames_received": dict(self.decoder.received), "frames_sent": dict(self.encoder.sent),
                    "solver_failures": self.controller.solver_failures, "overruns": self.overruns,
                    "stale_periods": self.stale_periods})
            k += 1
            if self.args.progress and k % round(1 / ts) == 0:
                print(json.dumps({"t": round(t, 2), "delay_est_s": round(self.controller.delay, 4)}), flush=True)
        # leave the wheels still
        for _ in range(3):
            self._send("WheelCmd", LeftSpeed=0.0, RightSpeed=0.0, Seq=(seq + 1) % 65536)
            seq += 1

    def _publish_state(self, row: dict, stale: bool, result, tick: float, period: float) -> None:
        """Queue one controller/state sample: raw values only; the worker builds the payload."""
        c = self.controller
        measured = None if result is None else (
            row["x_ref"], row["y_ref"], row["theta_ref"], row["x"], row["y"], row["theta"], result.error,
            result.status, result.iterations, result.solve_time_s)
        self.telemetry.publish("state", controller_state_payload, tick, stale, self.overruns, period, row["v"],
                               row["w"], row["wheel_left"], row["wheel_right"], c.delay, c.d, c.gamma, measured)

    def summary(self) -> dict:
        """Latency, timing and frame counts, for the run summary."""
        lat = np.array(self.all_latency) if self.all_latency else np.array([np.nan])
        jitter = np.abs(np.array(self.period_jitter)) if self.period_jitter else np.array([np.nan])
        p2c = np.array(self.pose_to_cmd) if self.pose_to_cmd else np.array([np.nan])
        rtt = np.array(self.round_trips) if self.round_trips else np.array([np.nan])
        return {
            "mode": self.controller.mode, "trajectory": self.trajectory.name, "sample_time_s": self.args.ts,
            "latency_estimate_s": self.controller.delay, "latency_measured_s": self.latency_measured,
            "latency_s_p50": float(np.median(lat)), "latency_s_p99": float(np.percentile(lat, 99)),
            "latency_samples": len(self.all_latency), "delay_updates": self.delay_updates,
            "periods": len(self.rows), "overruns": self.overruns, "stale_periods": self.stale_periods,
            "period_jitter_us_p50": float(np.median(jitter) * 1e6),
            "period_jitter_us_p99": float(np.percentile(jitter, 99) * 1e6),
            "pose_to_command_us_p50": float(np.median(p2c) * 1e6),
            "pose_to_command_us_p99": float(np.percentile(p2c, 99) * 1e6),
            "bus_round_trip_us_p50": float(np.median(rtt) * 1e6),
            "bus_round_trip_us_p99": float(np.percentile(rtt, 99) * 1e6),
            "solver_failures": self.controller.solver_failures,
            "frames_sent": dict(self.encoder.sent), "frames_received": dict(self.decoder.received),
            "frames_rejected": dict(self.decoder.rejected), "frames_lost": self.decoder.lost,
            "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
            "feedback_latency_s": self.feedback_latency, "delay_log": self.delay_log,
            "firmware_restarts_seen": self.resyncs_handled,
            "bus_outages": self.bus.outages,
            "bus_reconnects": self.bus.reconnects, "telemetry_published": self.telemetry.published,
            "telemetry_dropped": self.telemetry.dropped,
        }


def controller_state_payload(tick, stale, overruns, period, v, w, left, right, delay, d, gamma, measured) -> dict:
    """The controller/state payload (schema rhc-hil.controller.state.v1), built off the loop."""
    payload = {"t": tick, "stale": stale, "overruns": overruns, "loop_rate_hz": 1.0 / period if period > 0 else 0.0,
               "cmd": {"v": v, "w": w}, "wheels": {"left": left, "right": right},
               "latency": {"estimate_s": delay, "d": d, "gamma_s": gamma}}
    if measured is not None:
        x_ref, y_ref, theta_ref, x, y, theta, error, status, iterations, solve_time_s = measured
        payload.update({"ref": {"x": x_ref, "y": y_ref, "theta": theta_ref}, "pose": {"x": x, "y": y, "theta": theta},
                        "error": [float(e) for e in error],
                        "qp": {"status": status, "iterations": iterations, "solve_time_us": solve_time_s * 1e6}})
    return payload


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The controller's command-line options."""
    from rhc_hil.cli import nonnegative_seconds, positive_seconds

    from .params import MODES

    add_bus_arguments(parser)
    parser.add_argument("--node", type=int, default=1)
    parser.add_argument("--trajectory", default="eight")
    parser.add_argument("--mode", choices=MODES, default="predictor")
    parser.add_argument("--ts", type=positive_seconds, default=0.1, help="control period, s (0.01 .. 0.1)")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: run until stopped)")
    parser.add_argument("--initial-delay", type=nonnegative_seconds, default=0.0,
                        help="D to use until the first latency measurements arrive")
    parser.add_argument("--latency-window", type=int, default=20, help="commands in the median")
    parser.add_argument("--latency-change-run", type=int, default=5,
                        help="this many samples in a row past the threshold restart the window (0: off)")
    parser.add_argument("--latency-threshold", type=positive_seconds, default=0.005,
                        help="move D when the estimate drifts by more than this, s")
    parser.add_argument("--stale-periods", type=int, default=3, help="periods without a pose before holding")
    parser.add_argument("--clock", choices=("shared", "separate"), default="shared",
                        help="shared: firmware on this host (vcan, fallback bus): one-way latency from its "
                             "receive time; separate: a remote firmware: half the round trip")
    parser.add_argument("--heartbeat-timeout", type=positive_seconds, default=HEARTBEAT_WAIT_S)
    parser.add_argument("--config", default=None)
    parser.add_argument("--out", default=None, help="folder for log.csv and controller.json")
    parser.add_argument("--progress", action="store_true", help="print a JSON line every second")
    add_telemetry_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Run the controller until --duration, SIGTERM or SIGINT."""
    if not 0.01 <= args.ts <= 0.1 + 1e-12:
        print("rhc-hil controller: error: --ts must be between 0.01 and 0.1 s", flush=True)
        return 2
    # Set up first, then open the bus: frames arriving at an open socket that nobody reads
    # pile up until the kernel drops the newest, and the first poses read would be stale.
    # (The solver set-up takes 1 s here, and 20 s under emulation.)
    proc = ControllerProcess(args)
    proc.bus = open_bus_or_report(args, "controller")
    if proc.bus is None:
        proc.telemetry.close()
        return 2
    rx = start_receiver(proc.stop_event, proc.rx_loop)
    code = 0
    try:
        proc.wait_for_firmware()
        proc.run()
    except BusError as exc:
        print(f"rhc-hil controller: error: {exc}", flush=True)
        code = 2
    finally:
        proc.stop_event.set()
        proc.telemetry.close()
        rx.join(timeout=1.0)
        proc.bus.shutdown()
        if args.out:
            from rhc_hil.simulate import write_log

            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            if proc.rows:
                write_log(proc.rows, out / "log.csv")
            (out / "controller.json").write_text(json.dumps(proc.summary(), indent=2) + "\n")
    return code
