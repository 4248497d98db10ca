"""Safety checks shared by the fault tests (fallback bus and vcan lane), each against a
separate bus listener's capture (python-can's log of the controller's side of the bus):

- every wheel command in the capture is finite and within the wheel, v and w limits;
- each time the firmware's watchdog fired because commands stopped, the wheels stopped
  within the watchdog bound, as the WheelState frames in the capture show;
- every frame the controller says it sent is in the capture, message by message.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from pathlib import Path

import can
from rhc_hil.bus.protocol import database
from rhc_hil.firmware_sim.dynamics import STOPPED_BELOW_RAD_S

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


def wheel_states(capture: Path) -> list[tuple[float, float]]:
    """(CLOCK_MONOTONIC instant, larger wheel speed) of every WheelState frame in the capture.
    python-can stamps frames with the wall clock; on one host the two clocks differ by an
    offset read here (NTP slews it by microseconds over a test)."""
    offset = time.time() - time.monotonic()
    message = database().get_message_by_name("WheelState")
    states = []
    for frame in can.LogReader(str(capture)):
        if frame.arbitration_id & 0x1F == message.frame_id & 0x1F and frame.dlc == 8:
            values = message.decode(frame.data)
            states.append((frame.timestamp - offset, max(abs(values["LeftSpeed"]), abs(values["RightSpeed"]))))
    return states


def assert_watchdog_stops(capture: Path, firmware: dict, expect_stop: bool, host_gap_s: float) -> None:
    """After every watchdog trip, the wheels stopped within the bound after the buffered plan
    ran out, unless valid commands resumed first (then commands had not stopped). When they
    stopped is read from the WheelState frames in the capture, not from the firmware's own
    report; the allowance for a stalled host is the longest gap that the bare sentinel beside
    the run measured, or the firmware's own longest loop gap around the trip if that was
    longer (a starved VM schedules its processes unevenly, and a firmware that is not
    scheduled cannot brake). Only frames before valid commands returned count (after it the
    wheels may turn again). While the capture holds no frame (the bus was gone), the first
    frame after the deadline must show still wheels."""
    events = firmware["watchdog_events"]
    started = firmware["started_monotonic_s"]
    states = wheel_states(capture)
    if expect_stop:
        assert events, "the watchdog never fired"
    for event in events:
        stall_s = max(host_gap_s, event.get("loop_gap_max_s") or 0.0)
        deadline = event["plan_end_at_s"] + watchdog_bound_s(firmware["watchdog_s"], stall_s)
        if event["resumed_at_s"] is not None and event["resumed_at_s"] <= deadline:
            continue  # commands came back before the wheels had to be still
        if deadline > firmware["ended_at_s"]:
            continue  # the firmware itself was stopped (end of the run) before the deadline
        fired, due = started + event["fired_at_s"], started + deadline
        resumed = math.inf if event["resumed_at_s"] is None else started + event["resumed_at_s"]
        after = [(t, speed) for t, speed in states if fired <= t < resumed]
        stopped = next((t for t, speed in after if speed < STOPPED_BELOW_RAD_S), None)
        seen_by_deadline = [t for t, _ in after if t <= due]
        assert after, (f"no WheelState frame in the capture between the trip at {event['fired_at_s']:.2f} s "
                       "and the commands' return")
        if seen_by_deadline:
            assert stopped is not None and stopped <= due, (
                f"the wheels still turned {None if stopped is None else stopped - due:.3f} s past the bound", event)
        else:
            assert after[0][1] < STOPPED_BELOW_RAD_S, ("the first frame after the bus came back shows turning wheels",
                                                       event)


def captured_counts(capture: Path) -> Counter:
    """Frames in the capture, by message name (node 1's ids)."""
    by_cmd = {m.frame_id & 0x1F: m.name for m in database().messages}
    return Counter(by_cmd.get(f.arbitration_id & 0x1F, "other") for f in can.LogReader(str(capture))
                   if not f.is_error_frame)


def assert_sent_frames_captured(capture: Path, controller: dict) -> None:
    """Every frame the controller says it sent reached the bus: the capture holds exactly as
    many of each message (less those whose send the bus refused)."""
    captured = captured_counts(capture)
    refused = controller.get("send_failures", 0)
    for name, sent in controller["frames_sent"].items():
        assert sent - refused <= captured[name] <= sent, (name, sent, refused, captured[name])


def assert_nothing_unsafe(capture: Path, firmware: dict, controller: dict, expect_stop: bool, host: dict,
                          whole_capture: bool = True) -> None:
    """The checks every fault test makes (see the module docstring); `host` is the sentinel's
    summary from beside the run. `whole_capture`: the capture saw all of `controller`'s life
    and nobody else's commands (no bus outage, no second controller), so its sent frames
    are reconciled with it."""
    assert_commands_safe(capture)
    assert_watchdog_stops(capture, firmware, expect_stop, host["gap_max_s"])
    if whole_capture:
        assert_sent_frames_captured(capture, controller)
