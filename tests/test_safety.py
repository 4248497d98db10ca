"""Safety semantics over a real bus, with separate OS processes: an e-stop latches until the
operator clears it, whatever the controllers do, and a failed run never looks like a good one."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.firmware_sim.dynamics import STOPPED_BELOW_RAD_S

from tests.bounds import LOG_LOSS_BOUND_S, STOP_TIME_BOUND_S
from tests.hil_helpers import rhc_hil
from tests.resume_checks import Listener, assert_rejoined_after_the_resume, estop_reset_and_resume, rhc_cli, shut_down

pytestmark = pytest.mark.slow


def _estop(channel: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", "estop", "--interface", "remote", "--channel",
                           channel, "--node", "1", *extra], capture_output=True, text=True, timeout=60)


def _assert_told_how_to_clear_and_resume(stdout: str) -> None:
    """A waiting controller says once what clears the e-stop and once what resumes the drive."""
    lines = [line for line in stdout.splitlines() if "ESTOP" in line or "HELD" in line]
    assert len(lines) == 2 and "rhc-hil estop --clear --node 1" in lines[0] and "rhc-hil resume" in lines[1]


def test_estop_latches_through_a_new_controller_and_its_reset_holds_until_a_resume(tmp_path):
    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    bus_args = ["--interface", "remote", "--channel", channel]
    firmware = rhc_hil("firmware", *bus_args, "--delay", "0.1", "--start=-0.4,0.1,0", "--no-telemetry")
    controllers = [rhc_hil("controller", *bus_args, "--initial-delay", "0.1", "--no-telemetry")]
    listener = Listener(channel)
    try:
        _, fastest = listener.watch(20.0, until=lambda state, speed: speed > 1.0)
        assert fastest > 1.0, "the robot never moved"
        stopped = _estop(channel)
        assert stopped.returncode == 0 and "ESTOP" in stopped.stdout, stopped.stderr
        controllers[0].kill()
        controllers.append(rhc_hil("controller", *bus_args, "--initial-delay", "0.1", "--no-telemetry",
                                   "--out", str(tmp_path), stdout=subprocess.PIPE, text=True))
        listener.watch(STOP_TIME_BOUND_S + 0.2)  # the drive brakes
        # a fresh controller comes up, finds the e-stop and must not clear it
        states, fastest = listener.watch(8.0)
        assert states == {"ESTOP"} and fastest < STOPPED_BELOW_RAD_S
        cleared = _estop(channel, "--clear")
        assert cleared.returncode == 0 and "HELD" in cleared.stdout, cleared.stderr
        listener.drain()
        states, fastest = listener.watch(3.0)  # reset is not restart: the waiting controller is refused
        assert states == {"HELD"} and fastest < STOPPED_BELOW_RAD_S
        resumed = rhc_cli("resume", "--interface", "remote", "--channel", channel, "--node", "1")
        assert resumed.returncode == 0, resumed.stderr
        states, fastest = listener.watch(10.0, until=lambda state, speed: state == "RUNNING" and speed > 1.0)
        assert "RUNNING" in states and fastest > 1.0  # the waiting controller drives again
        controllers[1].send_signal(signal.SIGTERM)
        out, _ = controllers[1].communicate(timeout=30)
        _assert_told_how_to_clear_and_resume(out)
    finally:
        shut_down(listener, *controllers, firmware, server)


def test_after_an_authenticated_estop_and_reset_a_resume_rejoins_the_path_within_the_limits(tmp_path,
                                                                                             monkeypatch):
    """With --key on every process: the reset holds the robot still; `rhc-hil resume`
    restarts it within its limits, and it rejoins its path: its controller's reference clock
    stood still while it was held."""
    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    key = tmp_path / "key"
    assert rhc_cli("keygen", "--out", str(key)).returncode == 0
    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    bus_args = ["--interface", "remote", "--channel", channel, "--key", str(key)]
    start = ",".join(f"{v:g}" for v in make_trajectory("eight").start_pose)
    firmware = rhc_hil("firmware", *bus_args, "--delay", "0.1", f"--start={start}", "--no-telemetry")
    out = tmp_path / "ctrl"
    controllers = [rhc_hil("controller", *bus_args, "--initial-delay", "0.1", "--no-telemetry", "--out", str(out),
                           stdout=subprocess.PIPE, text=True)]
    listener = Listener(channel)
    try:
        watched = estop_reset_and_resume(listener, bus_args)
        controllers[0].send_signal(signal.SIGTERM)
        said, _ = controllers[0].communicate(timeout=30)
        _assert_told_how_to_clear_and_resume(said)
    finally:
        shut_down(listener, *controllers, firmware, server)
    assert_rejoined_after_the_resume(out / "log.csv", watched)


def test_estop_of_a_node_that_is_not_there_fails_in_one_line():
    port = free_port()
    server = start_fallback_server(port)
    try:
        proc = _estop(f"127.0.0.1:{port}", "--timeout", "0.5")
        assert proc.returncode == 1 and "no heartbeat was seen" in proc.stderr
        assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_a_run_whose_firmware_dies_ends_non_zero_naming_it(tmp_path):
    out = tmp_path / "run"
    run = rhc_hil("run", "--duration", "30", "--no-telemetry", "--out", str(out),
                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        log = out / "log.csv"
        while time.monotonic() < deadline and not (log.exists() and log.stat().st_size):  # rows: it is driving
            time.sleep(0.2)
        pids = subprocess.run(["pgrep", "-f", f"firmware .*--out {out}"], capture_output=True, text=True).stdout
        assert pids.split(), "no firmware process found"
        for pid in pids.split():
            subprocess.run(["kill", "-KILL", pid], check=False)
        _, err = run.communicate(timeout=90)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 1
    assert "rhc-hil run: error: firmware was killed by signal 9" in err


def test_a_run_on_an_impossible_node_is_refused_before_anything_starts(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--node", "64", "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "a node id must be in 0..63" in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and not (tmp_path / "o" / "firmware.out").exists()


def test_a_killed_controller_loses_at_most_the_last_second_of_its_log(tmp_path):
    import csv
    import json

    port = free_port()
    server = start_fallback_server(port)
    bus_args = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    firmware = rhc_hil("firmware", *bus_args, "--no-telemetry")
    controller = rhc_hil("controller", *bus_args, "--no-telemetry", "--progress", "--out", str(tmp_path),
                         stdout=subprocess.PIPE, text=True)
    try:
        started = json.loads(controller.stdout.readline())["started_monotonic_s"]
        time.sleep(4.0)  # four flush periods of the log
        controller.kill()
        killed = time.monotonic()
        controller.wait(timeout=10)
    finally:
        for proc in (controller, firmware, server):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    with (tmp_path / "log.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    last_logged = started + float(rows[-1]["t"])
    assert killed - last_logged <= LOG_LOSS_BOUND_S and len(rows) >= 28  # 4 s at 10 Hz, less the last 1.1 s
