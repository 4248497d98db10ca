"""Wheel odometry against the unicycle's equations integrated by scipy, written here:
x' = v cos(theta), y' = v sin(theta), theta' = w, with v = r (wl + wr) / 2 and
w = r (wr - wl) / L from the wheels' speeds."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rhc_hil.controller.odometry import WheelOdometry, int32_step
from scipy.integrate import solve_ivp

R, L = 0.03, 0.2


def wheel_speeds_at(t: float) -> tuple[float, float]:
    """A smooth, turning wheel profile (rad/s): both wheels forward, the difference swinging."""
    return 8.0 + 3.0 * math.sin(0.7 * t), 8.0 - 3.0 * math.sin(0.7 * t) + 2.0 * math.cos(0.3 * t)


def wheel_angles_at(t: float) -> tuple[float, float]:
    """The integrals of `wheel_speeds_at` from 0, in closed form."""
    left = 8.0 * t + 3.0 / 0.7 * (1 - math.cos(0.7 * t))
    right = 8.0 * t - 3.0 / 0.7 * (1 - math.cos(0.7 * t)) + 2.0 / 0.3 * math.sin(0.3 * t)
    return left, right


def true_pose(duration: float) -> np.ndarray:
    def rhs(t, state):
        wl, wr = wheel_speeds_at(t)
        v, w = R * (wl + wr) / 2, R * (wr - wl) / L
        return [v * math.cos(state[2]), v * math.sin(state[2]), w]
    return solve_ivp(rhs, (0.0, duration), [0.0, 0.0, 0.0], rtol=1e-10, atol=1e-12).y[:, -1]


# measured: 2.04e-5 m at 10 ms and 2.04e-7 m at 1 ms after 40 s (about 17 m of path)
@pytest.mark.parametrize(("period_s", "tolerance_m"), [(0.01, 5e-5), (0.001, 5e-7)])
def test_odometry_from_sampled_wheel_angles_follows_the_unicycle(period_s, tolerance_m):
    odometry = WheelOdometry(L, R)
    steps = round(40.0 / period_s)
    for k in range(steps + 1):
        odometry.update(*wheel_angles_at(k * period_s))
    x, y, theta = true_pose(40.0)
    # each sample's arc assumes (v, w) constant over the period: an error of order period^2
    # per unit of path, so a tenth of the period gives a hundredth of the error
    assert math.hypot(odometry.x - x, odometry.y - y) < tolerance_m
    assert abs(odometry.theta - theta) < 1e-9  # the heading is the wheels' difference: exact


def test_a_straight_line_and_a_turn_on_the_spot_are_exact():
    odometry = WheelOdometry(L, R)
    odometry.update(0.0, 0.0)
    assert odometry.update(10.0, 10.0) == pytest.approx((0.3, 0.0, 0.0))
    turn = math.pi / 2 * L / (2 * R)  # each wheel's angle for a quarter turn on the spot
    assert odometry.update(10.0 - turn, 10.0 + turn) == pytest.approx((0.3, 0.0, math.pi / 2))


def test_a_position_counter_that_wraps_steps_by_its_change():
    assert int32_step(-(2**31) + 4, 2**31 - 4) == 8
    assert int32_step(2**31 - 4, -(2**31) + 4) == -8
    assert int32_step(100, 40) == 60
