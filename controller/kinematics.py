"""Unicycle kinematics (Eq. 7): exact integration under constant (v, w), and wheel speeds."""

from __future__ import annotations

import math

TURN_EPS = 1e-9  # rad/s: below this a segment is integrated as a straight line


def integrate_unicycle(x: float, y: float, theta: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Pose after dt seconds of constant (v, w): the exact solution of Eq. 7."""
    if abs(w) < TURN_EPS:
        mid = theta + 0.5 * w * dt
        return x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), theta + w * dt
    theta_end = theta + w * dt
    radius = v / w
    return (
        x + radius * (math.sin(theta_end) - math.sin(theta)),
        y - radius * (math.cos(theta_end) - math.cos(theta)),
        theta_end,
    )


def wheel_speeds(v: float, w: float, track_width: float, wheel_radius: float) -> tuple[float, float]:
    """Wheel angular speeds (left, right): w_L = (v - w L/2)/r, w_R = (v + w L/2)/r."""
    half = 0.5 * w * track_width
    return (v - half) / wheel_radius, (v + half) / wheel_radius


def body_speeds(wheel_left: float, wheel_right: float, track_width: float, wheel_radius: float) -> tuple[float, float]:
    """(v, w) from wheel angular speeds: the inverse of `wheel_speeds`."""
    return 0.5 * wheel_radius * (wheel_left + wheel_right), wheel_radius * (wheel_right - wheel_left) / track_width
