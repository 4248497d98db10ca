"""Safety checks shared by the fault tests (fallback bus and vcan lane).

- every wheel command in a python-can log is finite and within the wheel, v and w limits;
- each time the firmware's watchdog fired because commands stopped, the wheels stopped
  within the watchdog bound;
- a receiver's counters account for every frame it saw.
"""

from __future__ import annotations

import math
from pathlib import Path

import can
from rhc_hil.bus.protocol import database

from tests.bounds import PARAMS, watchdog_bound_s

LSB_RAD_S = 0.0025  # WheelCmd speed resolution in the DBC (bus/rhc.dbc)


def assert_commands_safe(capture: Path) -> int:
    """Every WheelCmd in a python-can log: finite, within w~max, |v| <= v_max, |w| <= w_max."""
    db = database()
    cmd = db.get_message_by_name("WheelCmd")
    r, track = PARAMS.robot.wheel_radius_m, PARAMS.robot.track_width_m
    count = 0
    for frame in can.LogReader(str(capture)):
        if frame.arbitration_id & 0x1F != cmd.frame_id & 0x1F or frame.dlc != 8:
            continue
        values = cmd.decode(frame.data)
        left, right = values["LeftSpeed"], values["RightSpeed"]
        assert math.isfinite(left) and math.isfinite(right)
        assert max(abs(left), abs(right)) <= PARAMS.limits.wheel_speed_max + LSB_RAD_S
        v, w = r * (left + right) / 2, r * (right - left) / track
        assert abs(v) <= PARAMS.limits.v_max + r * LSB_RAD_S
        assert abs(w) <= PARAMS.limits.w_max + 2 * r * LSB_RAD_S / track
        count += 1
    assert count > 0
    return count


def assert_watchdog_stops(firmware: dict, expect_stop: bool, host_gap_s: float) -> None:
    """After every watchdog trip, the wheels stopped within the bound after the buffered plan
    ran out, unless valid commands resumed first (then commands had not stopped). The
    firmware records the instants; the allowance for a stalled host is the longest gap that
    the bare sentinel beside the run measured, not anything the firmware says of itself."""
    events = firmware["watchdog_events"]
    if expect_stop:
        assert any(e["stopped_at_s"] is not None for e in events), events
    for event in events:
        deadline = event["plan_end_at_s"] + watchdog_bound_s(firmware["watchdog_s"], host_gap_s)
        if event["resumed_at_s"] is not None and event["resumed_at_s"] <= deadline:
            continue  # commands came back before the wheels had to be still
        if deadline > firmware["ended_at_s"]:
            continue  # the firmware itself was stopped (end of the run) before the deadline
        assert event["stopped_at_s"] is not None and event["stopped_at_s"] <= deadline, event


def assert_every_frame_accounted(report: dict) -> None:
    """Each frame a receiver saw was accepted, rejected (counted by kind) or another node's."""
    accepted = sum(report["frames_received"].values())
    rejected = sum(report["frames_rejected"].values())
    assert report["frames_seen"] == accepted + rejected + report["frames_other_node"]


def assert_nothing_unsafe(capture: Path, firmware: dict, controllers: list[dict], expect_stop: bool,
                          host: dict) -> None:
    """The three checks every fault test makes (see the module docstring); `host` is the
    sentinel's summary from beside the run."""
    assert_commands_safe(capture)
    assert_watchdog_stops(firmware, expect_stop, host["gap_max_s"])
    for report in (firmware, *controllers):
        assert_every_frame_accounted(report)
