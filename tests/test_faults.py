"""The fault campaign: bad buses, bad frames, dead and restarted peers, bad input.

Every fault test checks, besides its own claim, that nothing unsafe happened:
- every wheel command on the controller's side of the bus (recorded with python-can) is
  finite and within the wheel, v and w limits;
- each time the firmware's watchdog fired because commands stopped, the wheels stopped
  within the watchdog bound;
- the rejection counters account for every frame the gateway broke.

The checks live in tests/fault_checks.py; the vcan lane uses them too.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.protocol import OBSERVER_FEEDBACK, database, frame_id
from rhc_hil.bus.record import READY as RECORDING

from bench.spread import SCENARIOS
from tests.bounds import scenario_bound
from tests.fault_checks import assert_nothing_unsafe
from tests.hil_helpers import rhc_hil, tracking_from_log, wait_for_line


def _run(tmp_path: Path, scenario: str) -> dict:
    """bench.spread's `scenario` (a main-job run through the gateway), judged by its own
    --expect (no mid-run watchdog trip: loss, corruption, duplication and reordering never run
    the buffered plan out), then by the tracking against the closed-form eight, each bound the
    scenario's own, and the shared safety checks."""
    capture = tmp_path / "controller-side.log"
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *SCENARIOS[scenario][1], "--out", str(tmp_path),
                           "--record-bus", str(capture), "--expect", "trips==0"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    tracking = tracking_from_log(tmp_path)
    assert tracking["rms_last10s_m"] <= scenario_bound(scenario, "rms_last10s_mm"), tracking
    assert tracking["max_last10s_m"] <= scenario_bound(scenario, "max_last10s_mm"), tracking
    assert_nothing_unsafe(capture, summary["firmware"], summary, expect_stop=False, host=summary["host"])
    return summary


def resumed_after_first_trip(firmware: dict) -> bool:
    """The first watchdog trip was followed by valid commands (the firmware drove again).
    A later trip may be the end of the test: the controller is stopped before the firmware."""
    events = firmware["watchdog_events"]
    return bool(events) and events[0]["resumed_at_s"] is not None


@pytest.mark.slow
def test_lost_frames_are_lost_and_corrupted_ones_never_applied(tmp_path):
    """20 % of the frames lost each way, and 10 % of the rest corrupted (one bit each)."""
    summary = _run(tmp_path, "loss20_corrupt10")
    gw, fw = summary["gateway"], summary["firmware"]
    assert gw["a_to_b"]["dropped"] > 0 and gw["b_to_a"]["dropped"] > 0
    # CRC-8 J1850 catches every single-bit error: each corrupted frame is one CRC rejection,
    # and a lost frame is lost, not corrupted. The firmware listens for as long as commands
    # flow, so it sees every corrupted command the gateway passed on.
    assert fw["frames_rejected"].get("crc", 0) == gw["a_to_b"]["corrupted"] > 0
    # Feedback flows from before the controller opens its bus until after it closes it:
    # those corrupted frames reach nobody. 10 % of the 80 % of ~430 frames/s that pass is 34
    # corrupted frames a second; allow 2 s of start-up and shutdown. The controller's filter
    # leaves out the feedback for observers: those corrupted frames never reach it either.
    observers = {f"0x{frame_id(name, 1):03X}" for name in OBSERVER_FEEDBACK}
    taken = gw["b_to_a"]["corrupted"] - sum(n for i, n in gw["b_to_a"]["corrupted_by_id"].items() if i in observers)
    missed = taken - summary["frames_rejected"].get("crc", 0)
    assert 0 <= missed <= 2 * 34
    commands_sent = summary["frames_sent"]["WheelCmd"]
    assert fw["applied_commands"] <= commands_sent - gw["a_to_b"]["corrupted"]


@pytest.mark.slow
def test_duplicates_and_reordering_are_counted(tmp_path):
    summary = _run(tmp_path, "duplicate_reorder")
    gw, fw = summary["gateway"], summary["firmware"]
    # the gateway's own counts, frame for frame: a copy is repeated; a frame held back behind
    # the next one arrives late, and a plan move that arrives late is still taken
    assert fw["frames_rejected"].get("repeated", 0) == gw["a_to_b"]["duplicated"] > 0
    # (the gateway holds a frame back until the next one comes: if it held the last one the
    # controller sent, that frame never left it)
    assert fw["frames_late"] <= gw["a_to_b"]["reordered"] <= fw["frames_late"] + 1
    assert fw["frames_late"] > 0
    assert not fw["frames_rejected"].get("wrong_sequence", 0)


class Rig:
    """Fallback server, firmware and controller as separate processes, plus a bus recorder."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp = tmp_path
        self.port = free_port()
        self.server = start_fallback_server(self.port)
        self.bus = ["--interface", "remote", "--channel", f"127.0.0.1:{self.port}"]
        self.recorder = rhc_hil("record-bus", *self.bus, "--out", str(tmp_path / "capture.log"),
                                stdout=subprocess.PIPE, text=True)
        wait_for_line(self.recorder, RECORDING)  # the capture holds every frame from here on
        self.sentinel = subprocess.Popen([sys.executable, "-m", "rhc_hil.sentinel", "--out",
                                          str(tmp_path / "sentinel.json")])
        self.firmware = self.start_firmware("fw1")
        self.controller = self.start_controller("ctl1")

    def start_firmware(self, name: str):
        return rhc_hil("firmware", *self.bus, "--start=-0.4,0.1,0", "--no-telemetry", "--out", str(self.tmp / name))

    def start_controller(self, name: str):
        return rhc_hil("controller", *self.bus, "--trajectory", "eight", "--no-telemetry", "--initial-delay", "0",
                       "--out", str(self.tmp / name))

    def restart(self, which: str, down_s: float, new_name: str) -> None:
        """SIGKILL the firmware or the controller, wait, and start a fresh one as `new_name`."""
        old = getattr(self, which)
        old.kill()
        old.wait()
        time.sleep(down_s)
        start = self.start_firmware if which == "firmware" else self.start_controller
        setattr(self, which, start(new_name))

    def restart_server(self, down_s: float) -> None:
        self.server.kill()
        self.server.wait()
        time.sleep(down_s)
        self.server = start_fallback_server(self.port)

    def around(self, fault, after_s: float = 8.0) -> None:
        """5 s of driving, then `fault()`, then `after_s` more; everything stopped at the end."""
        try:
            time.sleep(5.0)
            fault()
            time.sleep(after_s)
        finally:
            self.stop()

    def stop(self) -> None:
        for proc in (self.controller, self.firmware, self.recorder, self.sentinel):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=30)
        self.server.terminate()
        self.server.wait(timeout=10)

    def host(self) -> dict:
        """What the bare sentinel beside the rig measured of the host's stalls."""
        return json.loads((self.tmp / "sentinel.json").read_text())

    def report(self, name: str, kind: str) -> dict:
        return json.loads((self.tmp / name / f"{kind}.json").read_text())


@pytest.mark.slow
def test_bus_disappears_and_comes_back(tmp_path):
    rig = Rig(tmp_path)
    rig.around(lambda: rig.restart_server(down_s=2.0))
    fw, ctl = rig.report("fw1", "firmware"), rig.report("ctl1", "controller")
    assert ctl["bus_reconnects"] >= 1 and fw["bus_reconnects"] >= 1
    assert resumed_after_first_trip(fw)  # cleared and driving again on valid commands
    # no commands while the bus was gone: the watchdog must have stopped the wheels
    assert_nothing_unsafe(tmp_path / "capture.log", fw, ctl, expect_stop=True, host=rig.host(), whole_capture=False)


@pytest.mark.slow
def test_firmware_restart_controller_resynchronises(tmp_path):
    rig = Rig(tmp_path)
    rig.around(lambda: rig.restart("firmware", down_s=1.0, new_name="fw2"), after_s=10.0)  # 5 s of it driving
    fw2, ctl = rig.report("fw2", "firmware"), rig.report("ctl1", "controller")
    assert ctl["firmware_plan_drops"] >= 1
    assert fw2["applied_commands"] > 50  # it drives on the running controller's commands
    # the restarted firmware's counters begin again: at most two frames per message are
    # rejected before RESYNC_RUN in-order frames resynchronise
    assert ctl["frames_rejected"].get("wrong_sequence", 0) <= 2 * len(database().messages)
    # the old firmware died mid-run: its report is lost with it, so check the new one
    assert_nothing_unsafe(tmp_path / "capture.log", fw2, ctl, expect_stop=False, host=rig.host())


@pytest.mark.slow
def test_controller_restart_firmware_resumes_on_valid_commands_only(tmp_path):
    rig = Rig(tmp_path)
    rig.around(lambda: rig.restart("controller", down_s=2.0, new_name="ctl2"))
    fw = rig.report("fw1", "firmware")
    assert resumed_after_first_trip(fw)
    rejected = fw["frames_rejected"]
    assert rejected.get("crc", 0) == 0
    # the new controller's counters start at 0: until RESYNC_RUN in-order frames resynchronise,
    # at most two frames per message (WheelCmd, ClearErrors, Estop) are rejected, as repeated
    # (0 is the old controller's last counter) or out of sequence
    assert rejected.get("repeated", 0) + rejected.get("wrong_sequence", 0) <= 2 * 3
    ctl2 = rig.report("ctl2", "controller")
    assert ctl2["frames_sent"]["WheelCmd"] > 50
    # the killed controller's commands stopped: the watchdog must have stopped the wheels
    assert_nothing_unsafe(tmp_path / "capture.log", fw, ctl2, expect_stop=True, host=rig.host(), whole_capture=False)


@pytest.mark.parametrize("argv,needle", [
    (["inject", "--from", "remote:127.0.0.1:1", "--to", "remote:127.0.0.1:2", "--fwd-drop", "150"],
     "--fwd-drop: must be a percentage"),
    (["inject", "--from", "nonsense", "--to", "remote:127.0.0.1:2"], "bus must be INTERFACE:CHANNEL"),
    (["run", "--duration", "-3"], "--duration"),
    (["record-bus", "--interface", "virtual", "--channel", "x", "--out", "/etc/passwd/x.log"], "Not a directory"),
    (["controller", "--ts", "0.5", "--interface", "virtual", "--channel", "x"], "--ts must be between"),
])
def test_bad_cli_values_are_one_line(argv, needle):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=60)
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 2 and needle in out and "Traceback" not in out


def test_malformed_config_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[limits]\nv_max = 'fast'\n")
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--config", str(bad), "--duration", "2",
                           "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 2 and "limits.v_max must be a number" in out and "Traceback" not in out


def test_a_run_whose_recorder_cannot_record_stops_before_anything_drives(tmp_path):
    """--record-bus to a file that cannot be made: the run says so in one line, exits 2, and
    no drive or controller ever started (a run asked to record is not driven unrecorded)."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = tmp_path / "o"
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--duration", "2", "--no-telemetry",
                           "--record-bus", str(blocker / "capture.log"), "--out", str(out)],
                          capture_output=True, text=True, timeout=60)
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(errors) == 1 and "the recorder ended before it was ready" in errors[0], proc.stderr
    assert not (out / "firmware.out").exists() and not (out / "controller.out").exists()
