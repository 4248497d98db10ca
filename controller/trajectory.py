"""Reference trajectories and their nominal inputs (Eqs. 19-21).

A trajectory supplies x_r(t), y_r(t) and their first two derivatives; the base
class turns those into the reference pose and inputs (theta_r, v_r, w_r) with a
forward/reverse sign. Where the speed is zero the heading is held at its last
value instead of dividing by zero. Before t = 0 a reference stands at its start.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

SPEED_EPS = 1e-9  # m/s: below this the reference is treated as standing still
POINTWISE_MAX = 64  # up to this many times, a closed-form path is sampled in floats, point by point
EIGHT_X_RAD_S, EIGHT_Y_RAD_S = 4 * math.pi / 30, 2 * math.pi / 30  # the eight's angular rates in x and y
CIRCLE_RAD_S = 2 * math.pi / 30  # the circle's
NEAREST_STEP_S = 1e-3  # the resolution of `Trajectory.nearest_time`


class TrajectoryError(ValueError):
    """The trajectory is unusable; the message is one line and names the culprit."""


@dataclass
class ReferenceSample:
    """Reference pose and nominal inputs at a set of times (arrays of equal length)."""

    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray


class Trajectory(ABC):
    """A twice-differentiable reference path (x_r(t), y_r(t))."""

    name: str = "trajectory"
    pointwise: bool = False  # `point` gives the derivatives at one float time (closed forms)

    def __init__(self, reverse: bool = False) -> None:
        self.reverse = reverse
        self._last_heading = 0.0
        self._heading_known = False

    @abstractmethod
    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """Return x, y, dx, dy, ddx, ddy at times t."""

    def point(self, t: float) -> tuple[float, float, float, float, float, float]:
        """x, y, dx, dy, ddx, ddy at one time t, in floats (where `pointwise` is true)."""
        raise NotImplementedError(f"{type(self).__name__} is sampled as arrays only")

    def sample(self, t: np.ndarray | float) -> ReferenceSample:
        """Reference pose and inputs at times t: Eq. 19 (v_r), Eq. 20 (theta_r), Eq. 21 (w_r).
        Before t = 0 the reference stands at its start, heading as at t = 0, v_r = w_r = 0."""
        times = np.atleast_1d(np.asarray(t, dtype=float))
        if self.pointwise and times.size <= POINTWISE_MAX:
            rows = self._rows_moving(times.tolist())
            if rows:
                x, y, heading, v, w = np.array(rows).T.copy()
                return ReferenceSample(x=x, y=y, theta=heading, v=v, w=w)
        waiting = bool(times.min() < 0.0) if times.size else False
        before = times < 0.0 if waiting else None
        x, y, dx, dy, ddx, ddy = self.derivatives(np.maximum(times, 0.0) if waiting else times)
        speed_sq = dx * dx + dy * dy
        speed = np.sqrt(speed_sq)
        moving = speed > SPEED_EPS
        sign = -1.0 if self.reverse else 1.0
        heading = np.arctan2(dy, dx) + (math.pi if self.reverse else 0.0)
        if moving.all():
            if times.size:
                self._last_heading = float(heading[-1])
                self._heading_known = True
            w = (dx * ddy - dy * ddx) / speed_sq
        else:
            heading = self._hold_heading(heading, moving)
            with np.errstate(divide="ignore", invalid="ignore"):
                w = np.where(moving, (dx * ddy - dy * ddx) / np.where(moving, speed_sq, 1.0), 0.0)
        v = sign * speed
        if waiting:
            v, w = np.where(before, 0.0, v), np.where(before, 0.0, w)
        return ReferenceSample(x=x, y=y, theta=heading, v=v, w=w)

    def nearest_time(self, x: float, y: float, around: float, window_s: float) -> float:
        """The time within `window_s` of `around` (and not before 0) at which the path passes
        nearest the point (x, y), to NEAREST_STEP_S: where a robot that stopped near its path
        at about `around` rejoins it."""
        first = max(around - window_s, 0.0)
        steps = max(int((around + window_s - first) / NEAREST_STEP_S), 0)
        times = first + NEAREST_STEP_S * np.arange(steps + 1)
        px, py = self.derivatives(times)[:2]
        return float(times[np.argmin(np.hypot(px - x, py - y))])

    def sample_rows(self, times: list[float]) -> list[tuple[float, float, float, float, float]]:
        """`sample` as rows of floats, (x, y, theta, v, w) at each time: what the control step
        reads, point by point."""
        if self.pointwise and len(times) <= POINTWISE_MAX:
            rows = self._rows_moving(times)
            if rows is not None:
                return rows
        ref = self.sample(np.array(times, dtype=float))
        return list(zip(*(column.tolist() for column in (ref.x, ref.y, ref.theta, ref.v, ref.w)), strict=True))

    def _rows_moving(self, times: list[float]) -> list[tuple[float, float, float, float, float]] | None:
        """`sample_rows` in floats, point by point, where every time is >= 0 and the path
        moves at each: the control step's case, whose few times make numpy's per-call cost
        larger than the arithmetic. None where a time waits or the path stands (`sample`
        handles those)."""
        flip, sign = (math.pi, -1.0) if self.reverse else (0.0, 1.0)
        rows = []
        point = self.point
        for t in times:
            if t < 0.0:
                return None
            x, y, dx, dy, ddx, ddy = point(t)
            speed_sq = dx * dx + dy * dy
            speed = math.sqrt(speed_sq)
            if not speed > SPEED_EPS:
                return None
            rows.append((x, y, math.atan2(dy, dx) + flip, sign * speed, (dx * ddy - dy * ddx) / speed_sq))
        if rows:
            self._last_heading = rows[-1][2]
            self._heading_known = True
        return rows

    def _hold_heading(self, heading: np.ndarray, moving: np.ndarray) -> np.ndarray:
        """Replace headings where the reference stands still by the last valid one."""
        index = np.where(moving, np.arange(moving.size), -1)
        np.maximum.accumulate(index, out=index)
        if not self._heading_known and moving.any():
            self._last_heading = float(heading[np.argmax(moving)])
        held = np.where(index >= 0, heading[np.maximum(index, 0)], self._last_heading)
        if moving.any():
            self._last_heading = float(held[-1])
            self._heading_known = True
        return held


class ClosedForm(Trajectory):
    """A path in closed form: one formula (`_terms`) gives its derivatives at an array of
    times (with numpy) and at one float time (with math)."""

    pointwise = True

    @abstractmethod
    def _terms(self, t, m) -> tuple:
        """x, y, dx, dy, ddx, ddy at t: an array with m = numpy, a float with m = math."""

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        return self._terms(t, np)

    def point(self, t: float) -> tuple[float, float, float, float, float, float]:
        return self._terms(t, math)


class FigureEight(ClosedForm):
    """The paper's eight: x_r = 0.8 sin(4 pi t / 30), y_r = sin(2 pi t / 30) (Section 5.3)."""

    name = "eight"
    start_pose = (-0.4, 0.1, 0.0)

    def _terms(self, t, m) -> tuple:
        a, b = EIGHT_X_RAD_S, EIGHT_Y_RAD_S
        sa, ca, sb, cb = m.sin(a * t), m.cos(a * t), m.sin(b * t), m.cos(b * t)
        return 0.8 * sa, sb, 0.8 * a * ca, b * cb, -0.8 * a * a * sa, -b * b * sb


class Circle(ClosedForm):
    """The paper's circle: x_r = 1.5 cos(2 pi t / 30), y_r = 1.5 sin(2 pi t / 30) (Section 5.3)."""

    name = "circle"
    start_pose = (1.6, -0.5, math.pi / 6)

    def _terms(self, t, m) -> tuple:
        b = CIRCLE_RAD_S
        s, c = m.sin(b * t), m.cos(b * t)
        return 1.5 * c, 1.5 * s, -1.5 * b * s, 1.5 * b * c, -1.5 * b * b * c, -1.5 * b * b * s


class Line(ClosedForm):
    """A straight line from the origin at constant speed along a fixed heading."""

    name = "line"
    start_pose = (0.0, -0.2, 0.0)

    def __init__(self, speed: float = 0.2, heading: float = 0.0, reverse: bool = False) -> None:
        super().__init__(reverse)
        self.vx, self.vy = speed * math.cos(heading), speed * math.sin(heading)

    def _terms(self, t, m) -> tuple:
        zeros = 0.0 * t  # an array of zeros, or 0.0 (t >= 0 here: sample clamps waiting times)
        return self.vx * t, self.vy * t, zeros + self.vx, zeros + self.vy, zeros, zeros


class SplineTrajectory(Trajectory):
    """A user path from a CSV of t,x,y, fitted with a smoothing spline (GCV-chosen smoothing).

    Before the first and after the last sample the reference stands still.
    """

    name = "csv"
    MIN_POINTS = 5

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, reverse: bool = False) -> None:
        super().__init__(reverse)
        self.t0, self.t1 = float(t[0]), float(t[-1])
        from scipy.interpolate import make_smoothing_spline  # here: it is slow to import, and only CSVs need it

        self._splines = [make_smoothing_spline(t, values) for values in (x, y)]
        self._derivs = [(s, s.derivative(1), s.derivative(2)) for s in self._splines]
        self.start_pose = (float(x[0]), float(y[0]), 0.0)

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        inside = (t >= self.t0) & (t <= self.t1)
        clamped = np.clip(t, self.t0, self.t1)
        (sx, dsx, ddsx), (sy, dsy, ddsy) = self._derivs
        return (
            sx(clamped), sy(clamped),
            np.where(inside, dsx(clamped), 0.0), np.where(inside, dsy(clamped), 0.0),
            np.where(inside, ddsx(clamped), 0.0), np.where(inside, ddsy(clamped), 0.0),
        )


class Shifted(Trajectory):
    """Another trajectory moved by a constant (dx, dy): a fleet's robots each follow their own
    copy of one path, side by side. Its inputs (v_r, w_r) are the original's."""

    def __init__(self, inner: Trajectory, dx: float, dy: float) -> None:
        super().__init__(inner.reverse)
        if not (math.isfinite(dx) and math.isfinite(dy)):
            raise TrajectoryError(f"a trajectory offset must be finite, not ({dx}, {dy})")
        self.inner, self.dx, self.dy = inner, float(dx), float(dy)
        self.name = inner.name
        self.pointwise = inner.pointwise
        x, y, theta = inner.start_pose
        self.start_pose = (x + dx, y + dy, theta)

    def derivatives(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        x, y, *rest = self.inner.derivatives(t)
        return (x + self.dx, y + self.dy, *rest)

    def point(self, t: float) -> tuple[float, float, float, float, float, float]:
        x, y, dx, dy, ddx, ddy = self.inner.point(t)
        return x + self.dx, y + self.dy, dx, dy, ddx, ddy


# a fleet's robots side by side: the eight spans 1.6 m x 2 m, so robots 2.5 m apart in x,
# four to a row, rows 3 m apart
FLEET_SPACING_M = (2.5, 3.0)
FLEET_ROW = 4


def fleet_offsets(robots: int) -> list[tuple[float, float]]:
    """Each robot's (dx, dy) from the trajectory as given, in a fleet of `robots`: robot 1
    follows it unmoved."""
    return [(FLEET_SPACING_M[0] * (k % FLEET_ROW), FLEET_SPACING_M[1] * (k // FLEET_ROW)) for k in range(robots)]


NAMED = {"eight": FigureEight, "circle": Circle, "line": Line}


def named_trajectory(name: str, reverse: bool = False) -> Trajectory:
    """One of the built-in paths: eight, circle or line."""
    if name not in NAMED:
        raise TrajectoryError(f"unknown trajectory {name!r}: use eight, circle, line or a CSV file of t,x,y")
    return NAMED[name](reverse=reverse)
