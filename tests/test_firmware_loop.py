"""The drive's fixed-rate loop as a process: each frame at its DBC cycle time, and the
periods lost to a stall skipped, not sent afterwards in a burst."""

from __future__ import annotations

import json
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
