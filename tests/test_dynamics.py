"""The simulated drive: catching up on a late loop, and braking within the bound."""

from __future__ import annotations

import pytest
from rhc_hil.firmware_sim.dynamics import (
    MAX_CATCH_UP_S,
    MAX_STEP_S,
    STOPPED_BELOW_RAD_S,
    DifferentialDrive,
    worst_stop_time,
)

from rhc_hil.params import load_params
from tests.bounds import DRIVE_TORQUE_MAX_NM, STOP_TIME_BOUND_S, stop_closed_form

PARAMS = load_params()


def _moving_drive() -> DifferentialDrive:
    drive = DifferentialDrive(PARAMS)
    drive.set_body_targets(0.3, 0.5)
    drive.advance(2.0)  # settle on the targets
    return drive


def test_one_late_iteration_integrates_like_many_punctual_ones():
    """A loop that ran 0.8 s late advances the robot as far as punctual steps of MAX_STEP_S."""
    late, punctual = _moving_drive(), _moving_drive()
    late.advance(0.8)
    for _ in range(round(0.8 / MAX_STEP_S)):
        punctual.advance(MAX_STEP_S)
    # the same equal steps in the same order: equal to rounding (1e-12 is far above it)
    assert late.pose == pytest.approx(punctual.pose, abs=1e-12)
    assert late.wheel_speeds() == pytest.approx(punctual.wheel_speeds(), abs=1e-12)


def test_a_stall_longer_than_the_catch_up_limit_stalls_the_world_with_it():
    capped, exact = _moving_drive(), _moving_drive()
    capped.advance(10.0)
    exact.advance(MAX_CATCH_UP_S)
    assert capped.pose == pytest.approx(exact.pose, abs=1e-12)


def test_a_late_loop_still_brakes_within_the_stop_bound():
    """stop_now, then one late iteration as long as the stop bound: the wheels are still."""
    drive = _moving_drive()
    drive.stop_now()
    drive.advance(STOP_TIME_BOUND_S)
    assert max(abs(s) for s in drive.wheel_speeds()) < STOPPED_BELOW_RAD_S


def test_the_worst_stop_inside_the_limits_is_within_the_bound():
    assert worst_stop_time(PARAMS) <= STOP_TIME_BOUND_S


def test_braking_from_the_wheel_limit_decelerates_as_the_torque_limit_allows():
    """With I = m L^2 / 4 the wheels decouple: each brakes at 2 tau_max / (r^2 m) while its
    torque saturates (Eq. 10 for this robot, docs/control-law.md), 222 rad/s^2 for the drive's
    rated 0.5 N m."""
    rob, torque = PARAMS.robot, DRIVE_TORQUE_MAX_NM
    assert rob.inertia_kg_m2 == pytest.approx(rob.mass_kg * rob.track_width_m ** 2 / 4)
    closed_form = 2 * torque / (rob.wheel_radius_m ** 2 * rob.mass_kg)
    drive = DifferentialDrive(PARAMS)
    drive.set_wheel_targets(PARAMS.limits.wheel_speed_max, -PARAMS.limits.wheel_speed_max)  # the hardest spin
    drive.advance(2.0)
    before = drive.wheel_speeds()
    drive.stop_now()
    drive.advance(0.03)  # still saturated: 16.7 - 0.03 * 222 = 10 rad/s, above tau_max / kp = 3.3 rad/s
    after = drive.wheel_speeds()
    for was, now in zip(before, after, strict=True):
        # viscous friction adds a little to the torque's braking (0.2 % here)
        assert abs(was - now) / 0.03 == pytest.approx(closed_form, rel=0.01)


@pytest.mark.parametrize("v,w", [(0.4, 0.0), (0.25, 2.0), (0.1, 2.0), (0.0, 4.0), (-0.3, 1.0)])
def test_a_stop_is_within_its_closed_form_and_close_to_it(v, w):
    """The model's stop against tests/bounds.stop_closed_form, written from the drive's rated
    figures: each wheel rests below the threshold for good within the closed-form time, and
    turns on no further than the closed-form angle. From a fast wheel the saturated phase
    dominates and the bound is tight (within 3 %: a brake 30 % weaker turns 1.4x as far)."""
    drive = DifferentialDrive(PARAMS)
    drive.set_body_targets(v, w)
    drive.advance(2.0)
    speeds, start = drive.wheel_speeds(), (drive.position_left, drive.position_right)
    drive.stop_now()
    dt, t, last_turning, furthest = 0.001, 0.0, 0.0, [0.0, 0.0]
    while t < 1.0:
        drive.step(dt)
        t += dt
        if max(abs(s) for s in drive.wheel_speeds()) >= STOPPED_BELOW_RAD_S:
            last_turning = t
        for side, (now, was, speed) in enumerate(zip((drive.position_left, drive.position_right), start, speeds,
                                                     strict=True)):
            furthest[side] = max(furthest[side], (now - was) * (1 if speed >= 0 else -1))
    closed = [stop_closed_form(speed) for speed in speeds]
    assert last_turning <= max(time_s for time_s, _ in closed)
    for side, (_, travel_rad) in enumerate(closed):
        assert furthest[side] <= travel_rad
        if abs(speeds[side]) > 10.0:
            assert furthest[side] >= 0.97 * travel_rad
