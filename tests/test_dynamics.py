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


def test_a_late_loop_still_brakes_in_the_worst_stop_time():
    """stop_now, then one late iteration of the worst stop time: the wheels are still."""
    drive = _moving_drive()
    drive.stop_now()
    drive.advance(worst_stop_time(PARAMS) + MAX_STEP_S)  # one step of slack: worst_stop_time integrates in 2 ms steps
    assert max(abs(s) for s in drive.wheel_speeds()) < STOPPED_BELOW_RAD_S
