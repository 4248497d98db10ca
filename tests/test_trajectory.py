"""Reference trajectories (Section 5) and the user CSV path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rhc_hil.controller.trajectory import POINTWISE_MAX, Circle, FigureEight, Line, Shifted, TrajectoryError
from rhc_hil.controller.trajectory_file import make_trajectory, read_spline


def test_figure_eight_matches_section_5():
    t = np.array([0.0, 3.7, 11.0])
    ref = FigureEight().sample(t)
    assert ref.x == pytest.approx(0.8 * np.sin(4 * np.pi * t / 30))
    assert ref.y == pytest.approx(np.sin(2 * np.pi * t / 30))
    dx, dy = 0.8 * 4 * np.pi / 30 * np.cos(4 * np.pi * t / 30), 2 * np.pi / 30 * np.cos(2 * np.pi * t / 30)
    assert ref.v == pytest.approx(np.hypot(dx, dy))  # Eq. 19
    assert ref.theta == pytest.approx(np.arctan2(dy, dx))  # Eq. 20


def test_circle_turn_rate_is_constant():
    ref = Circle().sample(np.linspace(0, 30, 7))
    assert ref.w == pytest.approx(2 * np.pi / 30)  # Eq. 21 on a circle: v/R
    assert ref.v == pytest.approx(1.5 * 2 * np.pi / 30)


def test_reverse_flips_speed_and_heading():
    fwd, rev = Line().sample(1.0), Line(reverse=True).sample(1.0)
    assert rev.v[0] == pytest.approx(-fwd.v[0])
    assert math.cos(rev.theta[0] - fwd.theta[0]) == pytest.approx(-1.0)


@pytest.mark.parametrize("make", [FigureEight, Circle, lambda: Line(0.2, 0.3), lambda: FigureEight(reverse=True),
                                  lambda: Shifted(Circle(reverse=True), 0.5, -0.2)],
                         ids=["eight", "circle", "line", "reverse", "shifted"])
def test_a_few_times_in_floats_give_what_the_array_path_gives(make):
    """The control step's few times are sampled in floats, point by point; more than
    POINTWISE_MAX, or a time before the start, take the array path. Both give Eqs. 19-21."""
    times = np.linspace(0.05, 29.0, 6)
    pointwise = make().sample(times)
    padded = np.concatenate([times, np.linspace(30.0, 40.0, POINTWISE_MAX)])
    arrays = make().sample(padded)
    waiting = make().sample(np.concatenate([[-0.5], times]))  # a time before the start: arrays too
    for name in ("x", "y", "theta", "v", "w"):
        expected = getattr(arrays, name)[:times.size]
        assert np.max(np.abs(getattr(pointwise, name) - expected)) <= 1e-12, name
        assert np.max(np.abs(getattr(waiting, name)[1:] - expected)) <= 1e-12, name


def test_csv_spline_follows_points_and_holds_heading_when_stopped(tmp_path):
    t = np.linspace(0, 10, 51)
    path = tmp_path / "path.csv"
    path.write_text("t,x,y\n" + "".join(f"{a},{0.1 * a},{0.05 * a}\n" for a in t))
    traj = read_spline(path)
    inside = traj.sample(np.array([2.0, 5.0]))
    assert inside.x == pytest.approx([0.2, 0.5], abs=1e-6)
    assert inside.theta == pytest.approx(np.arctan2(0.05, 0.1), abs=1e-6)
    after = traj.sample(np.array([12.0, 13.0]))  # beyond the last sample: standing still
    assert after.v == pytest.approx([0.0, 0.0])
    assert after.theta == pytest.approx(np.arctan2(0.05, 0.1), abs=1e-6)  # held, not atan2(0, 0)
    assert np.all(np.isfinite(after.w))


@pytest.mark.parametrize("body,needle", [
    ("t,x,y\n0,0,0\n1,1,1\n", "needs at least"),
    ("t,x,y\n0,0,0\n1,1,1\n1,2,2\n3,3,3\n4,4,4\n5,5,5\n", ":4: time 1.0 does not increase"),
    ("0,0,0\n1,1,1\n2,nan,2\n3,3,3\n4,4,4\n5,5,5\n", ":3: NaN"),
    ("0,0,0\n1,1\n", ":2: expected 3 columns"),
    ("0,0,0\n1,a,1\n", ":2: not a number"),
])
def test_bad_csv_gets_one_line_error_naming_the_line(tmp_path, body, needle):
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(TrajectoryError) as info:
        make_trajectory(str(path))
    assert needle in str(info.value)
    assert "\n" not in str(info.value)


def test_unknown_trajectory_name():
    with pytest.raises(TrajectoryError, match="unknown trajectory"):
        make_trajectory("spiral")


@pytest.mark.parametrize("make", [FigureEight, Circle, lambda: Shifted(FigureEight(), 0.5, -0.2)])
def test_a_robot_stopped_beside_its_path_rejoins_it_at_the_instant_it_stands_beside(make):
    """A point a few centimetres off the path, square to it at t, is nearest the path at t."""
    trajectory = make()
    for t in (2.5, 7.3, 14.0, 21.9):
        x, y, dx, dy, _, _ = (float(value[0]) for value in trajectory.derivatives(np.array([t])))
        speed = math.hypot(dx, dy)
        beside = (x - 0.03 * dy / speed, y + 0.03 * dx / speed)
        found = trajectory.nearest_time(*beside, around=t + 0.6, window_s=1.0)
        assert found == pytest.approx(t, abs=1.5e-3)


def test_the_search_for_where_to_rejoin_keeps_to_its_window_and_to_the_path_s_times():
    trajectory = FigureEight()
    x, y, *_ = (float(value[0]) for value in trajectory.derivatives(np.array([9.0])))
    assert trajectory.nearest_time(x, y, around=5.0, window_s=1.0) == pytest.approx(6.0, abs=1e-9)
    x0, y0, dx0, dy0, _, _ = (float(value[0]) for value in trajectory.derivatives(np.array([0.0])))
    behind_the_start = (x0 - 0.03 * dx0 / math.hypot(dx0, dy0), y0 - 0.03 * dy0 / math.hypot(dx0, dy0))
    assert trajectory.nearest_time(*behind_the_start, around=0.3, window_s=1.0) == 0.0
    assert trajectory.nearest_time(x0, y0, around=-2.5, window_s=1.0) == 0.0  # a hold before the path began
