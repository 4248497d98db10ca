"""HIL over the real fallback bus: separate OS processes, python-can, cantools, OSQP, no mocks."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rhc_hil.bus.connect import free_port, open_bus, start_fallback_server
from rhc_hil.bus.protocol import FAULT_ESTOP, FAULT_WATCHDOG, STATE_NAMES, Decoder, Encoder
from rhc_hil.firmware_sim.dynamics import STOPPED_BELOW_RAD_S

from bench.spread import EIGHT_START_ON_PATH
from tests.bounds import (
    DRIVE_LOG_AGREE_M,
    PARAMS,
    plan_buffer_s,
    scenario_bound,
    scenario_option,
    stop_closed_form,
    watchdog_bound_s,
)
from tests.hil_helpers import (
    orphans_mentioning,
    processes_mentioning,
    rhc_hil,
    sample_timed_poses,
    tracking_from_bus,
    tracking_from_log,
)

pytestmark = pytest.mark.slow



def test_hil_run_tracks_and_measures_latency(tmp_path):
    """The main job (bench.spread's "clean" scenario), judged from the drive's side: the poses
    the drive put on the bus at its own sample instants against the closed-form eight, each
    bound 3x the scenario's own worst run; the controller's log must agree with the drive."""
    out = tmp_path / "run"
    orphans_before = set(orphans_mentioning("rhc_hil.bus.wire_server"))
    injected_s = 0.56
    latency_bound_s = scenario_bound("clean", "latency_error_ms")
    wall_minus_monotonic_s = time.time() - time.monotonic()
    duration_s = float(scenario_option("clean", "--duration"))
    assert float(scenario_option("clean", "--delay")) == injected_s
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--trajectory", "eight",
                           "--delay", str(injected_s), "--duration", str(duration_s), "--out", str(out), "--figures",
                           "--record-bus", str(out / "capture.log"),
                           "--expect", f"trips==0,latency_error<={latency_bound_s:.4f}s"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    controller = json.loads((out / "controller.json").read_text())
    # against what was injected: the bus and the drive's loop only add to it
    assert 0.0 <= summary["latency_measured_s"] - injected_s <= latency_bound_s
    planned = summary["latency_measured_s"] + summary["latency_spread_s"] + summary["plan_lead_s"]
    assert summary["delay_s"] == pytest.approx(planned, abs=0.0051)  # D moves past a 5 ms drift
    assert controller["reference_paused_s"] == 0.0  # the reference's t is the time since its start
    drive = tracking_from_bus(out / "capture.log", controller["start_monotonic_s"], wall_minus_monotonic_s)
    assert drive["poses"] > 0.95 * 100 * duration_s  # 100 Hz over the run
    assert drive["rms_last10s_m"] <= scenario_bound("clean", "rms_last10s_mm")
    assert drive["max_last10s_m"] <= scenario_bound("clean", "max_last10s_mm")
    logged = tracking_from_log(out)  # the controller's poses, at the instants it logged
    assert abs(logged["rms_last10s_m"] - drive["rms_last10s_m"]) <= DRIVE_LOG_AGREE_M
    assert summary["watchdog_trips_mid_run"] == 0
    assert sum(summary["frames_rejected"].values()) == 0
    # telemetry on, with no Zenoh peer to hear it: it published, and tracked within the bounds
    # that bench.spread's runs of this scenario without telemetry set
    assert summary["telemetry_published"] > 0
    assert (out / "log.csv").exists() and (out / "path.png").exists()
    assert processes_mentioning(str(out)) == []  # no orphan after a normal end
    assert set(orphans_mentioning("rhc_hil.bus.wire_server")) <= orphans_before  # and no stale bus server


def test_a_missed_expectation_exits_1_naming_the_bound(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--delay", "0", "--duration", "3",
                           "--no-telemetry", "--out", str(tmp_path), "--expect", "latency<=1us,trips==0"],
                          capture_output=True, text=True, timeout=120)
    lines = [line for line in proc.stderr.splitlines() if "expectation not met" in line]
    assert proc.returncode == 1, proc.stderr
    assert lines == [lines[0]] and "latency<=1us missed: latency = " in lines[0]  # trips==0 was met
    assert json.loads((tmp_path / "summary.json").read_text())["expect"]["missed"]
    assert (tmp_path / "log.csv").exists() and not list(tmp_path.glob("*.png"))  # RHC_HIL_FIGURES=0 (conftest)


@pytest.mark.parametrize("stop_signal", [signal.SIGINT, signal.SIGTERM])
def test_run_leaves_no_child_after_sigint(tmp_path, stop_signal):
    out = tmp_path / "interrupted"
    orphans_before = set(orphans_mentioning("rhc_hil.bus.wire_server"))
    proc = rhc_hil("run", "--duration", "60", "--out", str(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    log = out / "log.csv"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (log.exists() and log.read_text().count("\n") > 10):
        time.sleep(0.2)  # until the controller is in its loop: its log has rows
    assert len(processes_mentioning(str(out))) >= 2  # firmware and controller are up
    proc.send_signal(stop_signal)
    # stopping takes at most 2 x 5 s of grace for the controller and 2 x 5 s for the rest
    # (rhc_hil.run.stop_processes), plus the figures
    proc.wait(timeout=60)
    assert proc.returncode == 130
    time.sleep(0.5)
    assert processes_mentioning(str(out)) == []
    assert set(orphans_mentioning("rhc_hil.bus.wire_server")) <= orphans_before


@pytest.mark.parametrize("stop_by", ["controller_sigkill", "estop_frame"])
def test_wheels_stop_on_a_dead_controller_or_an_estop(tmp_path, stop_by):
    """A SIGKILLed controller trips the watchdog (FAULT); an Estop frame stops the robot at
    once (ESTOP) and keeps it still while the live controller goes on commanding. From the
    stop on, the wheels come to rest within the closed-form bounds of tests/bounds.py, in
    time and in the distance the robot goes on (its sample-timed poses on the bus)."""
    watchdog_s = 0.3
    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    bus_args = ["--interface", "remote", "--channel", channel]
    sentinel = subprocess.Popen([sys.executable, "-m", "rhc_hil.sentinel", "--out", str(tmp_path / "sentinel.json")])
    # from on the path: at the stop the wheels are tracking the eight, not sprinting onto it
    firmware = rhc_hil("firmware", *bus_args, "--delay", "0.1", "--watchdog", str(watchdog_s),
                       f"--start={EIGHT_START_ON_PATH}", "--no-telemetry", "--out", str(tmp_path))
    controller = rhc_hil("controller", *bus_args, "--trajectory", "eight", "--initial-delay", "0.1", "--no-telemetry")
    listener = open_bus("remote", channel)
    frames = []  # (monotonic receipt, message, signals)
    try:
        decoder = Decoder(1, accept=frozenset({"Heartbeat", "WheelState", "Pose", "PoseTime", "Encoder",
                                               "CmdTiming", "Torques"}))

        def receive_until(end: float) -> None:
            while time.monotonic() < end:
                msg = listener.recv(timeout=0.1)
                frame = decoder.decode(msg) if msg else None
                if frame is not None:
                    frames.append((time.monotonic(), frame.name, frame.signals))

        receive_until(time.monotonic() + 6.0)  # let it drive
        assert any(n == "WheelState" and abs(v["LeftSpeed"]) > 1.0 for _, n, v in frames), "it never moved"
        if stop_by == "controller_sigkill":
            controller.kill()
        else:
            listener.send(Encoder(1).encode("Estop", Reason=1))
        stop_at = time.monotonic()
        receive_until(stop_at + 3.0)
    finally:
        listener.shutdown()
        for proc in (controller, firmware, sentinel, server):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=10)
    speeds = [(t, max(abs(v["LeftSpeed"]), abs(v["RightSpeed"]))) for t, n, v in frames if n == "WheelState"]
    after = [(t, speed) for t, speed in speeds if t > stop_at]
    stopped_at = next((t for t, speed in after if speed < STOPPED_BELOW_RAD_S), None)
    states = [STATE_NAMES[int(v["State"])] for t, n, v in frames
              if t > stop_at and n == "Heartbeat" and v["Faults"] & (FAULT_WATCHDOG | FAULT_ESTOP)]
    # Bound (tests/fault_checks): a dead controller's last plan drives on for the latency,
    # the lead and h moves, then its last move holds for the watchdog time; an e-stop acts
    # at once. Then the drive's closed-form stop, plus 0.1 s for the 50 Hz WheelState period,
    # the bus and this test's own receive loop.
    if stop_by == "controller_sigkill":
        bound = plan_buffer_s(0.1) + watchdog_bound_s(watchdog_s, margin_s=0.1)
    else:
        bound = watchdog_bound_s(0.0, margin_s=0.1)
    assert stopped_at is not None and stopped_at - stop_at <= bound
    assert states and states[-1] == ("FAULT" if stop_by == "controller_sigkill" else "ESTOP")
    assert all(speed < STOPPED_BELOW_RAD_S for t, speed in after if t >= stopped_at)  # it latches

    # The brake itself, from the instant it began: the e-stop's sending (it reaches the drive
    # within the bus's hop and one 2 ms loop), or the watchdog's trip as the drive reports it.
    firmware_report = json.loads((tmp_path / "firmware.json").read_text())
    host_gap_s = json.loads((tmp_path / "sentinel.json").read_text())["gap_max_s"]
    if stop_by == "controller_sigkill":
        trips = firmware_report["watchdog_events"]
        assert len(trips) == 1
        braked_at, reaction_s = firmware_report["started_monotonic_s"] + trips[0]["fired_at_s"], 0.002
    else:
        braked_at, reaction_s = stop_at, 0.007
    reaction_s += 2 * host_gap_s  # a drive that is not scheduled acts late
    # the wheels' speeds as the brake began: the last WheelState before it (20 ms old at most;
    # the eight's wheels change speed by well under 5 % in that time)
    before = [v for t, n, v in frames if n == "WheelState" and t <= braked_at]
    wheel_speeds = [1.05 * abs(before[-1][side]) for side in ("LeftSpeed", "RightSpeed")]
    closed = [stop_closed_form(w) for w in wheel_speeds]
    last_turning = max((t for t, speed in after if speed >= STOPPED_BELOW_RAD_S), default=braked_at)
    # the WheelState that shows a wheel still turning was sampled before its receipt
    assert last_turning - braked_at <= max(c[0] for c in closed) + reaction_s + 0.005
    poses = sample_timed_poses(frames)
    times, xs, ys = zip(*poses, strict=True)
    x0, y0 = float(np.interp(braked_at, times, xs)), float(np.interp(braked_at, times, ys))  # the pose at the brake
    went_on_m = max(math.dist((x0, y0), (x, y)) for t, x, y in poses if t >= braked_at)  # the furthest it got
    # the robot's centre goes at most as far as its faster wheel's rim; Pose's X and Y are in
    # whole mm, so each end of the distance may be off by half a mm in each
    rim_rad = [w * reaction_s + travel_rad for w, (_, travel_rad) in zip(wheel_speeds, closed, strict=True)]
    went_on_bound_m = PARAMS.robot.wheel_radius_m * max(rim_rad) + math.sqrt(2) * 0.001
    print(f"{stop_by}: braking from {max(wheel_speeds) / 1.05:.2f} rad/s, the robot went on {went_on_m * 1e3:.1f} mm "
          f"(closed-form bound {went_on_bound_m * 1e3:.1f} mm), a wheel turned {last_turning - braked_at:.3f} s")
    assert went_on_m <= went_on_bound_m


def test_record_bus_writes_a_candump_log_that_cantools_decodes(tmp_path):
    import can
    from rhc_hil.bus.protocol import database

    port = free_port()
    server = start_fallback_server(port)
    bus_args = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    firmware = rhc_hil("firmware", *bus_args, "--duration", "4")
    log_path = tmp_path / "capture.log"
    recorder = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "record-bus", *bus_args, "--duration", "2",
                               "--out", str(log_path)], capture_output=True, text=True, timeout=60)
    try:
        assert recorder.returncode == 0, recorder.stderr
        frames = list(can.LogReader(str(log_path)))
        # 2 s of firmware output: 400 feedback frames/s and 10 heartbeats/s, less start-up.
        assert len(frames) > 200
        db = database()
        for frame in frames:  # every frame decodes with the project's DBC (node 1 ids)
            db.decode_message(frame.arbitration_id, frame.data)
    finally:
        firmware.wait(timeout=20)
        server.terminate()
        server.wait(timeout=10)
