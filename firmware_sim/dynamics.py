"""Robot and wheel dynamics: Eq. 10 with the robot of Eq. 8, driven by per-wheel PI speed loops.

For this robot Eq. 10 reduces to

    m dv/dt = (tau_r + tau_l) / r - b_v v
    I dw/dt = L (tau_r - tau_l) / (2 r) - b_w w

(docs/control-law.md), with viscous friction b_v, b_w standing in for F-bar. Each wheel has a PI
speed loop with anti-windup whose torque is limited to +-torque_max, and whose target is
limited to +-w~max. The pose follows the unicycle kinematics (Eq. 7), integrated here with
the drive's own rule (the midpoint heading over each step of at most MAX_STEP_S), apart from
the controller's exact solution of the same equations, which its predictor uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rhc_hil.params import Params

STOPPED_BELOW_RAD_S = 0.05  # a wheel slower than this counts as stopped (watchdog and e-stop bounds)
MAX_STEP_S = 0.01           # the longest single step: 0.6 rad at the PI loops' ~60 rad/s bandwidth
MAX_CATCH_UP_S = 2.0        # a longer stall (the process stopped) stalls the simulated world with it


@dataclass(frozen=True)
class DriveParams:
    """Wheel speed loop and friction. Defaults give about 60 rad/s of speed-loop bandwidth."""

    kp: float = 0.15            # N m per rad/s of wheel speed error
    ki: float = 2.0             # N m per rad of integrated error
    torque_max: float = 0.5     # N m per wheel
    viscous_v: float = 0.05     # N per m/s
    viscous_w: float = 0.002    # N m per rad/s


class DifferentialDrive:
    """The simulated motor drivers and robot body, advanced by `step(dt)`."""

    def __init__(self, params: Params, pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 drive: DriveParams | None = None) -> None:
        self.robot = params.robot
        self.wheel_limit = params.limits.wheel_speed_max
        self.drive = drive or DriveParams()
        self.x, self.y, self.theta = pose
        self.v = 0.0
        self.w = 0.0
        self.target_left = 0.0
        self.target_right = 0.0
        self.torque_left = 0.0
        self.torque_right = 0.0
        self.position_left = 0.0   # wheel encoder angles, rad
        self.position_right = 0.0
        self._integral_left = 0.0
        self._integral_right = 0.0
        self.powered_left = self.powered_right = True  # False: that wheel's power stage is off and it coasts

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, theta) of the robot."""
        return self.x, self.y, self.theta

    def wheel_speeds(self) -> tuple[float, float]:
        """Measured wheel angular speeds (left, right), rad/s: each rim at v -+ w L / 2."""
        return self._rim_speeds(self.v, self.w)

    def _rim_speeds(self, v: float, w: float) -> tuple[float, float]:
        rim, radius = 0.5 * w * self.robot.track_width_m, self.robot.wheel_radius_m
        return (v - rim) / radius, (v + rim) / radius

    def set_wheel_targets(self, left: float, right: float) -> None:
        """Set the wheel speed targets, clipped to +-w~max."""
        limit = self.wheel_limit
        self.target_left = min(max(left, -limit), limit)
        self.target_right = min(max(right, -limit), limit)

    def set_body_targets(self, v: float, w: float) -> None:
        """Set the wheel targets that realise (v, w)."""
        self.set_wheel_targets(*self._rim_speeds(v, w))

    def _pi(self, target: float, measured: float, integral: float, dt: float) -> tuple[float, float]:
        error = target - measured
        drive = self.drive
        torque = drive.kp * error + drive.ki * integral
        limit = drive.torque_max
        if torque > limit:
            torque = limit
        elif torque < -limit:
            torque = -limit
        else:
            integral += error * dt  # integrate only when not saturated (anti-windup)
        return torque, integral

    def step(self, dt: float) -> None:
        """Advance the PI loops, Eq. 10 and Eq. 7 by dt seconds (semi-implicit Euler)."""
        rob = self.robot
        left, right = self.wheel_speeds()
        self.torque_left, self._integral_left = self._pi(self.target_left, left, self._integral_left, dt) \
            if self.powered_left else (0.0, 0.0)
        self.torque_right, self._integral_right = self._pi(self.target_right, right, self._integral_right, dt) \
            if self.powered_right else (0.0, 0.0)
        force = (self.torque_right + self.torque_left) / rob.wheel_radius_m - self.drive.viscous_v * self.v
        moment = rob.track_width_m * (self.torque_right - self.torque_left) / (2 * rob.wheel_radius_m) \
            - self.drive.viscous_w * self.w
        self.v += dt * force / rob.mass_kg
        self.w += dt * moment / rob.inertia_kg_m2
        heading = self.theta + 0.5 * self.w * dt
        self.x += self.v * dt * math.cos(heading)
        self.y += self.v * dt * math.sin(heading)
        self.theta += self.w * dt
        left, right = self.wheel_speeds()
        self.position_left += left * dt
        self.position_right += right * dt

    def advance(self, elapsed: float) -> None:
        """Integrate `elapsed` seconds of wall-clock time in equal steps of at most MAX_STEP_S,
        so the simulated robot keeps real time even when its loop was not scheduled for a
        while (capped at MAX_CATCH_UP_S)."""
        elapsed = min(max(elapsed, 0.0), MAX_CATCH_UP_S)
        steps = max(1, math.ceil(elapsed / MAX_STEP_S))
        for _ in range(steps):
            self.step(elapsed / steps)

    def stop_now(self) -> None:
        """Zero the targets and the integrators (e-stop, watchdog)."""
        self.target_left = self.target_right = 0.0
        self._integral_left = self._integral_right = 0.0

def stop_time(params: Params, v: float, w: float, threshold: float = STOPPED_BELOW_RAD_S, dt: float = 0.002,
              drive: DriveParams | None = None) -> float:
    """Seconds the PI loops take to brake both wheels below `threshold` rad/s from steady (v, w)."""
    model = DifferentialDrive(params, drive=drive)
    model.set_body_targets(v, w)
    for _ in range(int(2.0 / dt)):  # settle on the targets first
        model.step(dt)
    model.stop_now()
    elapsed = 0.0
    while max(abs(s) for s in model.wheel_speeds()) >= threshold and elapsed < 5.0:
        model.step(dt)
        elapsed += dt
    return elapsed


def worst_stop_time(params: Params, threshold: float = STOPPED_BELOW_RAD_S, steps: int = 7) -> float:
    """The longest `stop_time` over a grid of (v, w) inside the velocity and wheel limits."""
    lim, rob = params.limits, params.robot
    worst = 0.0
    for i in range(steps):
        for j in range(steps):
            v = lim.v_max * (2 * i / (steps - 1) - 1)
            w = lim.w_max * (2 * j / (steps - 1) - 1)
            if abs(v) + 0.5 * rob.track_width_m * abs(w) <= rob.wheel_radius_m * lim.wheel_speed_max:
                worst = max(worst, stop_time(params, v, w, threshold))
    return worst
