"""Unicycle kinematics (Eq. 7): exact integration under constant (v, w), and wheel speeds."""

from __future__ import annotations

import math

SINC_SERIES_BELOW = 1e-4  # |half-turn| in rad below which sin(h)/h is 1 - h^2/6 (error < 1e-17)


def integrate_unicycle(x: float, y: float, theta: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Pose after dt seconds of constant (v, w): the exact solution of Eq. 7, as the chord
    v dt sin(h)/h along the mid heading theta + h, h = w dt / 2. Equal to the arc
    (v/w)(sin(theta + w dt) - sin(theta)), ..., and free of its cancellation at small w."""
    half = 0.5 * w * dt
    chord = v * dt * (1.0 - half * half / 6.0 if abs(half) < SINC_SERIES_BELOW else math.sin(half) / half)
    mid = theta + half
    return x + chord * math.cos(mid), y + chord * math.sin(mid), theta + w * dt


def wheel_speeds(v: float, w: float, track_width: float, wheel_radius: float) -> tuple[float, float]:
    """Wheel angular speeds (left, right): w_L = (v - w L/2)/r, w_R = (v + w L/2)/r."""
    half = 0.5 * w * track_width
    return (v - half) / wheel_radius, (v + half) / wheel_radius


def body_speeds(wheel_left: float, wheel_right: float, track_width: float, wheel_radius: float) -> tuple[float, float]:
    """(v, w) from wheel angular speeds: the inverse of `wheel_speeds`."""
    return 0.5 * wheel_radius * (wheel_left + wheel_right), wheel_radius * (wheel_right - wheel_left) / track_width
