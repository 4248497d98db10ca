"""Wheel odometry: the robot's pose from its two wheels' angles, as a controller of real
drives has it (they report wheel positions, not a pose). Pure: each sample comes in as an
argument, with no clock; the caller keeps the instant it was sampled at (the SYNC's).

Between two samples each wheel turned by d_left, d_right; the robot moved
ds = r (d_left + d_right) / 2 along an arc that turned it by dtheta = r (d_right - d_left) / L,
which Eq. 7's exact solution under constant (v, w) integrates (controller.kinematics).
"""

from __future__ import annotations

from .kinematics import integrate_unicycle

INT32_SPAN = 2**32


def int32_step(new: int, old: int) -> int:
    """The change of a drive's 32-bit position counter from `old` to `new`, across its wrap."""
    return (new - old + INT32_SPAN // 2) % INT32_SPAN - INT32_SPAN // 2


class WheelOdometry:
    """The pose integrated from successive wheel angles (rad), from a start pose."""

    def __init__(self, track_width_m: float, wheel_radius_m: float,
                 pose: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.track_width_m = track_width_m
        self.wheel_radius_m = wheel_radius_m
        self.x, self.y, self.theta = pose
        self._last: tuple[float, float] | None = None

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, theta) as integrated so far."""
        return self.x, self.y, self.theta

    def update(self, left_rad: float, right_rad: float) -> tuple[float, float, float]:
        """Take the wheels' angles of a new sample; the first sample only sets where they
        start. Returns the pose."""
        if self._last is not None:
            d_left, d_right = left_rad - self._last[0], right_rad - self._last[1]
            r = self.wheel_radius_m
            ds = 0.5 * r * (d_left + d_right)
            dtheta = r * (d_right - d_left) / self.track_width_m
            self.x, self.y, self.theta = integrate_unicycle(self.x, self.y, self.theta, ds, dtheta, 1.0)
        self._last = (left_rad, right_rad)
        return self.pose
