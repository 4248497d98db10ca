"""The drive's fixed-rate loop as a process: each frame at its DBC cycle time, and the
periods lost to a stall skipped, not sent afterwards in a burst."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
from rhc_hil.bus.protocol import cycle_time_s

from tests.hil_helpers import drive_on_its_own_bus

pytestmark = pytest.mark.slow

FEEDBACK_HZ = 100.0
STALL_S = 1.5


def test_a_stalled_drive_skips_the_periods_it_lost_and_keeps_every_frame_at_its_cycle(tmp_path):
    with drive_on_its_own_bus("--duration", "6", "--feedback-rate", str(FEEDBACK_HZ), "--watchdog", "10",
                              "--no-telemetry", "--out", str(tmp_path)) as (firmware, _):
        time.sleep(1.0)
        firmware.send_signal(signal.SIGSTOP)  # the host takes the drive's CPU away
        time.sleep(STALL_S)
        firmware.send_signal(signal.SIGCONT)
        _, err = firmware.communicate(timeout=60)
        assert firmware.returncode == 0, err
    report = json.loads((tmp_path / "firmware.json").read_text())
    sent = report["frames_sent"]
    assert report["loop_gap_max_s"] >= STALL_S - 0.1  # the loop saw the stall
    # a pose per period of the time the loop ran; the stalled periods are gone, as on a drive
    # whose loop overran (a burst would be ~STALL_S x 100 = 150 poses more)
    ran_s = report["ended_at_s"] - report["loop_gap_max_s"]
    assert sent["Pose"] <= FEEDBACK_HZ * ran_s + 3, (sent, report["ended_at_s"], report["loop_gap_max_s"])
    # each periodic frame at its DBC cycle time, relative to the pose; a late loop skips
    # periods of every kind alike, so the ratios hold to a few frames
    for name in ("WheelState", "Encoder", "Torques", "Heartbeat"):
        expected = sent["Pose"] / (FEEDBACK_HZ * cycle_time_s(name))
        assert sent[name] == pytest.approx(expected, rel=0.1, abs=4), (name, sent)


STUTTER_S = (0.009, 0.003)  # stopped, then running: nearly every loop iteration comes late
STUTTER_FOR_S = 4.0


def stutter(pid: int, until: float) -> None:
    """Take the drive's CPU away for 9 ms in every 12 ms until `until` (monotonic), as a host
    that runs the drive in short slices does."""
    stopped_s, running_s = STUTTER_S
    while time.monotonic() < until:
        os.kill(pid, signal.SIGSTOP)
        time.sleep(stopped_s)
        os.kill(pid, signal.SIGCONT)
        time.sleep(running_s)
    os.kill(pid, signal.SIGCONT)


def test_a_drive_late_in_every_iteration_still_sends_each_frame_at_its_cycle(tmp_path):
    """A loop late in every iteration skips ticks; each periodic frame is still due once per
    cycle it crosses. The WheelState (20 ms) and Heartbeat (100 ms) cycles are longer than the
    12 ms stutter, so none of their periods is lost to it."""
    with drive_on_its_own_bus("--duration", str(STUTTER_FOR_S + 1.0), "--feedback-rate", str(FEEDBACK_HZ),
                              "--watchdog", "10", "--no-telemetry", "--out", str(tmp_path)) as (firmware, _):
        stutter(firmware.pid, time.monotonic() + STUTTER_FOR_S)
        _, err = firmware.communicate(timeout=60)
        assert firmware.returncode == 0, err
    report = json.loads((tmp_path / "firmware.json").read_text())
    sent = report["frames_sent"]
    assert report["loop_late"] > 100, report["loop_late"]  # the stutter made the loop late
    for name in ("WheelState", "Heartbeat"):
        expected = report["ended_at_s"] / cycle_time_s(name)
        # 0.85: over 15 runs (4 of them beside two busy loops) the ratio was 0.971-0.990; a
        # loop that tested `tick % n == 0` sent 0.62-0.64 of them in the same test
        assert sent[name] >= 0.85 * expected, (name, sent[name], expected)
