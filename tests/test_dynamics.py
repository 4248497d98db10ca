"""The simulated drive: catching up on a late loop, and braking within the bound."""

from __future__ import annotations

import pytest
from rhc_hil.controller.params import load_params
from rhc_hil.firmware_sim.dynamics import (
    MAX_CATCH_UP_S,
    MAX_STEP_S,
    STOPPED_BELOW_RAD_S,
    DifferentialDrive,
    worst_stop_time,
)

from tests.bounds import DRIVE_TORQUE_MAX_NM, STOP_TIME_BOUND_S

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
