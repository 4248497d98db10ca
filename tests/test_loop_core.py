"""The loop cores, `step(now) -> next due`, driven on a simulated clock: the controller's and
the simulated drive's (its rack loop) in this one process, on a python-can virtual bus, each
stepped at instants the test chooses and handed every frame at the instant it says. Nothing
sleeps (time.sleep raises here), so a stall, a watchdog trip, an operator's stop and the
rejoins after them are each seconds of robot time in a fraction of that.

The rule the stalls are held to is the plan buffer's (docs/protocol.md): the drive rides out
a stall of S < (h - 1) Ts + W + D, here (4 - 1) 0.1 + 0.1 + 0.1 = 0.5 s."""

from __future__ import annotations

import math
import random
import time
import uuid

import can
import numpy as np
import pytest
from rhc_hil.bus.protocol import COUNTER_MODULO, ESTOP_REASON_OPERATOR, Encoder, send_frame
from rhc_hil.controller.config import ControllerConfig
from rhc_hil.controller.process import ControllerProcess, Phase
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.firmware_sim.process import Firmware, FirmwareConfig, RackLoop

TS = 0.1
DRIVE_TICK_S = 0.01          # the drive's loop at 100 Hz, a pose each tick
DELAY_S = 0.1                # the drive's injected transport delay
WATCHDOG_S = 0.1
RIDE_OUT_S = (4 - 1) * TS + WATCHDOG_S + DELAY_S  # the plan buffer's rule (the module's docstring)
SHORT_STALLS_S = (0.15, 0.25)  # inside (h - 1) Ts: the plan followed as planned
LONG_STALL_S = 1.0           # beyond it
# The simulated clock makes every run the same (no host timing enters): the worst position
# error driven was 1.50 mm outside the 2 s after each start or rejoin. The bound is 3x that.
SETTLED_BOUND_M = 0.0045
SETTLE_S = 2.0
T0 = 5000.0                  # the simulated CLOCK_MONOTONIC at the start
EIGHT = make_trajectory("eight")


def _start_on_path() -> tuple[float, float, float]:
    ref = EIGHT.sample(np.array([0.0]))
    return float(ref.x[0]), float(ref.y[0]), float(ref.theta[0])


class Rig:
    """The controller's core and the drive on one virtual bus, on a clock of the test's."""

    def __init__(self, duration_s: float, ts: float = TS, delay_s: float = DELAY_S, config: str | None = None) -> None:
        channel = f"loop-core-{uuid.uuid4().hex}"
        self.now = T0
        clock = self.clock
        self.controller_bus = can.Bus(interface="virtual", channel=channel)
        self.drive_bus = can.Bus(interface="virtual", channel=channel)
        self.operator_bus = can.Bus(interface="virtual", channel=channel)
        self.core = ControllerProcess(ControllerConfig(ts=ts, duration=duration_s, no_telemetry=True, config=config),
                                      stopwatch=clock, send_clock=clock)
        self.core.attach(self.controller_bus)
        self.drive = Firmware(FirmwareConfig(delay=delay_s, rate=1 / DRIVE_TICK_S, feedback_rate=1 / DRIVE_TICK_S,
                                             watchdog=WATCHDOG_S, start=_start_on_path(), no_telemetry=True),
                              bus=self.drive_bus)
        self.rack = RackLoop([self.drive], self.now)  # the drive's own loop core
        self.tick = 0
        self.due: float | None = self.now
        self.errors: list[tuple[float, float]] = []  # (instant, |position error| m), each period driven
        self.operator = Encoder(1, None)

    def clock(self) -> float:
        return self.now

    def close(self) -> None:
        for bus in (self.controller_bus, self.drive_bus, self.operator_bus):
            bus.shutdown()

    def _deliver(self, bus: can.BusABC, decoder, on_frame) -> None:
        while (msg := bus.recv(timeout=0)) is not None:
            frame = decoder.decode(msg, self.now)
            if frame is not None:
                on_frame(frame, self.now)

    def run_until(self, until: float, controller_runs: bool = True) -> None:
        """The drive's ticks up to `until` (simulated s), each frame handed over at once;
        the core called whenever it is due, unless the controller is stalled."""
        while self.now < until - 1e-9:
            self.tick += 1
            self.now = T0 + self.tick * DRIVE_TICK_S
            assert self.rack.step(self.now) == pytest.approx(self.now + DRIVE_TICK_S)
            self._deliver(self.controller_bus, self.core.decoder, self.core.feedback.on_frame)
            if controller_runs and self.due is not None and self.now >= self.due - 1e-9:
                driving, held = self.core.phase is Phase.DRIVING, self.core.held_periods
                self.due = self.core.step(self.now)
                if driving and self.due is not None and self.core.held_periods == held:  # a period driven
                    self._note_error()
            self._deliver(self.drive_bus, self.drive.decoder, self.drive.on_frame)

    def _note_error(self) -> None:
        ref = EIGHT.sample(np.array([self.core.reference_t]))
        x, y, _ = self.drive.drive.pose  # the drive's own pose, now
        self.errors.append((self.now, math.hypot(x - float(ref.x[0]), y - float(ref.y[0]))))

    def operator_sends(self, name: str) -> None:
        """What `rhc-hil estop` / `resume` put on the bus without a key: the request on three
        consecutive E2E counters, naming the latch the drive's heartbeat shows."""
        signals = ({"Reason": ESTOP_REASON_OPERATOR} if name == "Estop" else {"Latch": self.drive.driver.latch_wire})
        self.operator.seed_counter(name, random.randrange(COUNTER_MODULO))
        for _ in range(3):
            assert send_frame(self.operator_bus, self.operator, name, 0.1, **signals)
        self._deliver(self.drive_bus, self.drive.decoder, self.drive.on_frame)

    def run_to_a_call(self) -> None:
        """On until the core was just called."""
        was = self.due
        while self.due == was:
            self.run_until(self.now + DRIVE_TICK_S)

    def driving_error(self, since: float, until: float) -> float:
        """The worst position error over the periods driven from instant `since` to `until`."""
        return max(e for at, e in self.errors if since <= at < until)


@pytest.fixture
def no_sleep(monkeypatch):
    def refuse(_seconds):
        raise AssertionError("the loop core slept")

    monkeypatch.setattr(time, "sleep", refuse)


assert max(SHORT_STALLS_S) < RIDE_OUT_S < LONG_STALL_S


def test_the_loop_core_rides_out_a_stall_trips_on_a_long_one_and_rejoins_after_a_stop(no_sleep):
    rig = Rig(duration_s=30.0)
    try:
        core, driver = rig.core, rig.drive.driver
        rig.run_until(T0 + 3.0)
        assert core.phase is Phase.DRIVING and core.latency.learnt
        assert core.latency.measured_s == pytest.approx(DELAY_S, abs=DRIVE_TICK_S + 1e-6)
        start, driving_began = core.start_monotonic, core.driving_began

        # stalls inside the plan buffer's rule, each from a call of the core: ridden out. The
        # first call after a stall of S comes S + one tick on: the deadline S - Ts behind it is
        # served late, each one a whole period or more behind it is skipped, an overrun.
        rig.run_until(T0 + 6.0)
        stalls_from = rig.now
        for stall_s, skipped in zip(SHORT_STALLS_S, (0, 1), strict=True):
            rig.run_to_a_call()
            before = core.overruns
            rig.run_until(rig.now + stall_s, controller_runs=False)
            rig.run_until(rig.now + 1.0)
            assert core.overruns - before == skipped, stall_s
        assert max(core.stats["lateness"].values()) == pytest.approx(0.06, abs=1e-6)  # the one served late
        assert driver.state == "RUNNING" and driver.watchdog_events == []
        assert core.held_periods == 0

        # a stall beyond it: the drive's watchdog trips, the controller clears the FAULT and rejoins
        long_from = rig.now
        rig.run_until(long_from + LONG_STALL_S, controller_runs=False)
        assert driver.state == "FAULT" and len(driver.watchdog_events) == 1
        paused = core.reference_paused_s
        rig.run_until(rig.now + 0.5)
        assert driver.state == "RUNNING" and core.policy.fault_clears == 1
        assert core.held_periods >= 1 and core.reference_paused_s > paused
        rejoined = rig.now
        rig.run_until(long_from + 4.0)

        # the operator's stop: held while stopped, and the reset restarts nothing by itself
        rig.run_until(long_from + 6.0)
        estop = rig.now
        rig.operator_sends("Estop")
        assert driver.state == "ESTOP"
        held = core.held_periods
        rig.run_until(rig.now + 1.0)
        rig.operator_sends("EstopClear")
        assert driver.state == "HELD"
        rig.run_until(rig.now + 1.5)
        assert driver.state == "HELD" and max(abs(s) for s in rig.drive.drive.wheel_speeds()) < 1e-3
        stopped_t = core.reference_t
        assert core.held_periods - held >= 20  # 2.5 s held: no plan went out
        rig.operator_sends("Resume")
        resumed = rig.now
        rig.run_until(rig.now + 5.0)
        assert driver.state == "RUNNING" and driver.resumes == 1
        assert core.reference_t > stopped_t + 4.0  # the reference went on after the resume

        rig.run_until(T0 + 60.0)
        assert core.phase is Phase.ENDED and rig.due is None
        assert core.loop_ended == pytest.approx(start + 30.0, abs=TS + DRIVE_TICK_S)  # the duration from t = 0
    finally:
        rig.close()
    # the tracking, the drive's own pose against the closed-form eight: through the short stalls
    # as before them, and again once each rejoin settled
    assert rig.driving_error(driving_began + SETTLE_S, long_from) < SETTLED_BOUND_M
    assert rig.driving_error(stalls_from, long_from) < SETTLED_BOUND_M
    assert rig.driving_error(rejoined + SETTLE_S, estop) < SETTLED_BOUND_M
    assert rig.driving_error(resumed + SETTLE_S, math.inf) < SETTLED_BOUND_M


def test_the_drive_s_loop_core_skips_the_ticks_a_late_call_missed_and_ends_with_its_duration(no_sleep):
    bus = can.Bus(interface="virtual", channel=f"loop-core-{uuid.uuid4().hex}")
    drive = Firmware(FirmwareConfig(rate=100.0, duration=1.0, no_telemetry=True), bus=bus)
    rack = RackLoop([drive], T0)
    assert rack.step(T0 + 0.01) == pytest.approx(T0 + 0.02) and rack.tick == 1
    # called 0.045 s late: ticks 2 to 5 are gone, and the dynamics integrate over the whole gap
    assert rack.step(T0 + 0.065) == pytest.approx(T0 + 0.07) and rack.tick == 6
    assert drive.loop_gap_max_s == pytest.approx(0.055) and drive.loop_late == 1
    assert rack.step(T0 + 1.0) is None and rack.tick == 6  # the duration is over: nothing more runs
    bus.shutdown()


def test_a_latency_longer_than_the_moves_the_core_remembers_ends_it_in_one_line_before_it_drives(tmp_path):
    """h = 40 at Ts = 0.01 s sends 16 moves a plan; 2.7 s of latency puts 270 plans of them in
    flight, more than the 4096 moves the link keeps to match the drive's reports, so no
    report could be matched: one line once the link has forgotten the first move, not the
    wait for reports that never come; and nothing driven."""
    from rhc_hil.bus.connect import BusError
    from rhc_hil.controller.link import SENT_KEPT

    config = tmp_path / "h40.toml"
    config.write_text("[rhc]\nhorizon = 40\n")
    rig = Rig(20.0, ts=0.01, delay_s=2.7, config=str(config))
    try:
        with pytest.raises(BusError, match=f"came back within the {SENT_KEPT} moves the controller remembers"):
            rig.run_until(T0 + 20.0)
        # 4096 moves of 16 are 256 periods of 0.01 s: it says so then, before the reports' 2.7 s
        assert rig.now - rig.core.learning_from < 2.7 and rig.core.phase is Phase.LEARNING and rig.core.periods == 0
    finally:
        rig.close()
