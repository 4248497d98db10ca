"""The drive's logic with its clock passed in: time-stamped plans, the injected transport
delay, the watchdog on a plan that ran out, and the e-stop latch. No bus, no processes."""

from __future__ import annotations

import pytest
from rhc_hil.bus.protocol import wrapped_time
from rhc_hil.firmware_sim.driver import BOOT_TIME_S, Driver, DriverConfig
from rhc_hil.firmware_sim.dynamics import DifferentialDrive

T0 = 100.0      # the firmware's start on its monotonic clock
TICK = 0.002    # the firmware's 500 Hz loop
STEP = 0.1      # plan step (Ts)


def _driver(params, **config) -> Driver:
    driver = Driver(DifferentialDrive(params, (0.0, 0.0, 0.0)), DriverConfig(**config), started=T0)
    driver.tick(T0 + BOOT_TIME_S, TICK)
    assert driver.state == "READY"
    return driver


def _move(plan: int, remaining: int, speed: float, act_at: float) -> dict:
    """A WheelCmd frame's signals."""
    return {"Plan": plan % 16, "Remaining": remaining, "LeftSpeed": speed, "RightSpeed": speed,
            "ActAt": wrapped_time(act_at)}


def _send_plan(driver: Driver, now: float, first_at: float, speeds: list[float]) -> None:
    plan = getattr(driver, "_test_plan", -1) + 1
    driver._test_plan = plan
    for index, speed in enumerate(speeds):
        driver.receive_move(_move(plan, len(speeds) - 1 - index, speed, first_at + index * STEP), now)


def _run(driver: Driver, start: float, end: float) -> list[tuple[float, float]]:
    """Tick from start to end; (instant, left speed) of every move that took effect."""
    acted = []
    n = round((end - start) / TICK)
    for i in range(1, n + 1):
        now = start + i * TICK
        acted += [(now, m.left) for m in driver.tick(now, TICK)]
    return acted


def test_each_move_acts_at_its_own_instant_not_on_arrival(params):
    driver = _driver(params)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.05, [1.0, 2.0, 3.0, 4.0])
    acted = _run(driver, now, now + 0.6)
    assert [speed for _, speed in acted] == [1.0, 2.0, 3.0, 4.0]
    for j, (instant, _) in enumerate(acted):  # at the first loop tick at or after its instant
        assert 0.0 <= instant - (now + 0.05 + j * STEP) < TICK + 1e-4  # + the stamp's 0.1 ms


def test_no_move_acts_before_the_injected_delay_allows(params):
    driver = _driver(params, delay_s=0.25)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.1, [1.0, 2.0, 3.0, 4.0])  # asks for 0.1 s: the drive has it at 0.25 s
    acted = _run(driver, now, now + 0.6)
    first_instant, first_speed = acted[0]
    # moves 0 and 1 were both due when the frames arrived: the later one is in force
    assert first_instant == pytest.approx(now + 0.25, abs=TICK)
    assert driver.holds[0] == pytest.approx(0.25)
    assert [speed for _, speed in acted] == [1.0, 2.0, 3.0, 4.0]
    assert [t for t, _ in acted][:2] == [first_instant, first_instant]


def test_a_newer_plan_supersedes_the_older_from_its_first_instant_on(params):
    driver = _driver(params)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [1.0, 2.0, 3.0, 4.0])
    _send_plan(driver, now + 0.1, now + 0.11, [5.0, 6.0, 7.0, 8.0])  # from the old move 1's instant
    acted = _run(driver, now, now + 0.6)
    assert [speed for _, speed in acted] == [1.0, 5.0, 6.0, 7.0, 8.0]


def test_jitter_delays_frames_but_never_reorders_them(params):
    driver = _driver(params, delay_s=0.05, jitter_s=0.04, seed=3)
    now = T0 + 1.0
    for k in range(20):  # one-move plans 10 ms apart: jitter of +-40 ms would reorder them if it could
        driver.receive_move(_move(k, 0, float(k), now + 0.1 + k * 0.01), now + k * 0.01)
    acted = _run(driver, now, now + 0.6)
    assert [speed for _, speed in acted] == [float(k) for k in range(20)]


def test_a_stalled_controller_is_followed_until_the_plan_runs_out_then_the_watchdog_brakes(params):
    watchdog_s = 0.1
    driver = _driver(params, watchdog_s=watchdog_s)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [10.0, 10.0, 10.0, 10.0])
    plan_end = now + 0.01 + 4 * STEP
    _run(driver, now, plan_end + watchdog_s - 0.01)
    assert driver.state == "RUNNING" and not driver.watchdog_events  # the last move still holds
    _run(driver, plan_end + watchdog_s - 0.01, plan_end + watchdog_s + 0.01)
    assert driver.state == "FAULT"
    event = driver.watchdog_events[0]
    assert event["plan_end_at_s"] == pytest.approx(plan_end - T0, abs=1e-4)
    assert event["fired_at_s"] - event["plan_end_at_s"] == pytest.approx(watchdog_s, abs=TICK + 1e-4)
    # moves are refused until the fault is cleared; then the next valid move runs again
    assert not driver.receive_move(_move(1, 0, 1.0, 0.0), plan_end + 0.2)
    fault_latch = driver.latch_wire
    assert not driver.clear_errors(fault_latch + 1)  # a reset made for another stop
    assert driver.state == "FAULT" and driver.resets_refused == {"ClearErrors: another latch": 1}
    assert driver.clear_errors(fault_latch)
    assert driver.state == "READY"
    assert not _run(driver, plan_end + 0.2, plan_end + 0.3)  # cleared, and still without a new plan
    assert driver.receive_move(_move(2, 0, 1.0, plan_end + 0.2), plan_end + 0.2)
    assert driver.state == "RUNNING" and event["resumed_at_s"] is not None


def test_an_intrusion_stop_latches_like_an_estop_with_its_own_fault_bit(params):
    from rhc_hil.bus.protocol import FAULT_INTRUSION

    driver = _driver(params)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [10.0, 10.0])
    _run(driver, now, now + 0.05)
    driver.estop(intrusion=True)
    assert driver.state == "ESTOP" and driver.faults == FAULT_INTRUSION and driver.latch_kind == "intrusion"
    assert not driver.clear_errors(driver.latch_wire)
    assert driver.state == "ESTOP"
    assert driver.clear_estop(driver.latch_wire)
    assert driver.state == "HELD" and not driver.faults


def test_an_estop_latches_until_cleared_then_holds_every_plan_until_a_deliberate_resume(params):
    driver = _driver(params)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [10.0, 10.0, 10.0, 10.0])
    _run(driver, now, now + 0.05)
    driver.estop()
    latch = driver.latch_wire
    assert driver.state == "ESTOP" and len(driver.schedule) == 0
    assert not driver.receive_move(_move(1, 0, 5.0, now + 0.1), now + 0.06)
    assert not driver.clear_errors(latch)  # what a controller may send: it does not reset an e-stop
    assert driver.state == "ESTOP"
    assert _run(driver, now + 0.05, now + 0.6) == []
    assert not driver.resume(latch)  # a Resume before the reset does nothing
    assert driver.state == "ESTOP"
    assert driver.clear_estop(latch)  # the operator's own, distinct request
    assert driver.state == "HELD" and not driver.faults
    # a controller's plan that comes now is refused, however long it waits
    assert not driver.receive_move(_move(2, 0, 5.0, now + 0.7), now + 0.65)
    assert _run(driver, now + 0.6, now + 1.0) == [] and driver.moves_refused_held == 2
    assert not driver.clear_errors(latch)
    assert driver.state == "HELD"
    assert driver.resume(latch)  # the separate, deliberate restart
    assert driver.state == "READY"
    assert _run(driver, now + 1.0, now + 1.0) == []  # still: nothing is buffered
    _send_plan(driver, now + 1.0, now + 1.01, [3.0])
    assert [speed for _, speed in _run(driver, now + 1.0, now + 1.1)] == [3.0]
    assert driver.state == "RUNNING"
    assert driver.resets_refused == {"ClearErrors: not FAULT": 2, "Resume: not HELD or FAULT": 1}


def test_a_reset_is_taken_only_for_the_latch_in_force(params):
    """Each stop is a latch of its own: a reset made for an earlier one (a recording, or one
    withheld and delivered later) is refused and counted, and a new stop while stopped voids
    the resets made for the stop before it."""
    numbers = iter([7, 8, 65535, 65536])
    driver = Driver(DifferentialDrive(params), DriverConfig(), T0, latches=lambda: next(numbers))
    assert driver.latch_wire == 0  # no latch yet
    driver.estop()
    first = driver.latch_wire
    assert first == 7
    driver.estop()  # stopped again while stopped: a new latch
    assert driver.latch_wire == 8
    assert not driver.clear_estop(first) and driver.state == "ESTOP"
    assert driver.clear_estop(8) and driver.state == "HELD"
    assert not driver.resume(first) and driver.state == "HELD"
    assert driver.resume(8) and driver.state == "READY"
    driver.estop()
    assert driver.latch_wire == 65535  # the 16 bits on the wire skip 0, "no latch"
    driver.estop()
    assert driver.latch_wire == 1
    assert dict(driver.resets_refused) == {"EstopClear: another latch": 1, "Resume: another latch": 1}


def test_a_plan_that_arrives_late_runs_from_its_arrival_for_the_watchdog(params):
    """Before the latency is learnt, moves reach the drive after their instants: a one-move
    plan then lasts a step from its arrival, not from the instant it asked for."""
    watchdog_s = 0.1
    driver = _driver(params, watchdog_s=watchdog_s)
    now = T0 + 1.0
    for k in range(5):  # one move a period, each arriving 0.15 s after the instant it asks for
        arrival = now + k * STEP
        _run(driver, arrival - STEP, arrival)
        driver.receive_move(_move(k, 0, 1.0, arrival - 0.15), arrival)
    _run(driver, now + 4 * STEP, now + 4 * STEP + STEP)
    assert driver.state == "RUNNING" and not driver.watchdog_events


def test_a_late_move_of_an_older_plan_never_cuts_a_newer_plan_short(params):
    driver = _driver(params)
    now = T0 + 1.0
    driver.receive_move(_move(1, 3, 5.0, now + 0.11), now + 0.1)  # plan 1 arrives first ...
    for j, speed in enumerate((6.0, 7.0, 8.0), 1):
        driver.receive_move(_move(1, 3 - j, speed, now + 0.11 + j * STEP), now + 0.1)
    acted = _run(driver, now + 0.1, now + 0.15)
    driver.receive_move(_move(0, 1, 2.0, now + 0.01 + 2 * STEP), now + 0.15)  # ... then plan 0's move 2, late
    acted += _run(driver, now + 0.15, now + 0.6)
    assert [speed for _, speed in acted] == [5.0, 6.0, 7.0, 8.0]
    assert driver.schedule.refused_old == 1


def test_a_plan_that_lost_its_last_moves_still_runs_to_its_end(params):
    driver = _driver(params, watchdog_s=0.1)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [1.0, 1.0])  # the still plan: the drive learns the step
    driver.receive_move(_move(1, 3, 4.0, now + 0.21), now + 0.2)  # moves 1..3 of plan 1 lost
    _run(driver, now, now + 0.21 + 4 * STEP + 0.1 - 0.01)
    assert driver.state == "RUNNING"  # its end is 4 steps after its first move, the watchdog 0.1 s after that
    assert driver.schedule.plan_end == pytest.approx(now + 0.21 + 4 * STEP, abs=1e-4)


def test_after_eight_plans_lost_the_next_plan_is_taken_though_its_number_wrapped(params):
    driver = _driver(params)
    now = T0 + 1.0
    _send_plan(driver, now, now + 0.01, [1.0, 1.0])  # plan 0, to its end at now + 0.21
    _run(driver, now, now + 0.25)
    # plans 1..8 lost; plan 9 is 9 ahead, which modulo 16 reads as 7 behind
    driver.receive_move(_move(9, 0, 9.0, now + 0.27), now + 0.25)
    assert [speed for _, speed in _run(driver, now + 0.25, now + 0.3)] == [9.0]
