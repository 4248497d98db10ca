"""The state prediction through the inputs in flight, from a pose of a given age."""

from __future__ import annotations

import math

import pytest
from rhc_hil.controller.kinematics import integrate_unicycle
from rhc_hil.controller.predictor import CommandHistory

DELAY = 0.3


def _history() -> CommandHistory:
    history = CommandHistory()
    for k in range(10):  # a command every 0.1 s: v grows, w alternates
        history.record(0.1 * k + DELAY, 0.05 * k, 0.4 if k % 2 else -0.4)  # acts D after it is sent
    return history


def _piecewise(pose, t_from: float, t_to: float) -> tuple[float, float, float]:
    """Integrate the unicycle over [t_from, t_to] with command k acting on [0.1 k + D, 0.1 (k + 1) + D)."""
    x, y, theta = pose
    t = t_from
    while t < t_to - 1e-12:
        k = math.floor((t - DELAY) / 0.1 + 1e-9)
        v, w = (0.05 * k, 0.4 if k % 2 else -0.4) if k >= 0 else (0.0, 0.0)
        step_end = min(t_to, 0.1 * (k + 1) + DELAY)
        x, y, theta = integrate_unicycle(x, y, theta, v, w, step_end - t)
        t = step_end
    return x, y, theta


@pytest.mark.parametrize("age", [0.0, 0.01, 0.04, 0.15])
def test_prediction_from_an_aged_pose_integrates_the_commands_that_acted_since(age):
    t = 0.9
    pose = (0.2, -0.1, 0.3)
    predicted = _history().predict(t - age, pose, until=t + DELAY)
    expected = _piecewise(pose, t - age, t + DELAY)
    # both sides are the same exact unicycle arcs: equal to rounding
    assert predicted == pytest.approx(expected, abs=1e-12)


def test_a_newer_plan_supersedes_the_older_from_its_first_instant_on():
    history = CommandHistory()
    for j, (v, w) in enumerate([(0.1, 0.0), (0.2, 0.5), (0.3, -0.5), (0.4, 0.0)]):  # plan A from t = 1.0
        history.record(1.0 + 0.1 * j, v, w)
    for j, (v, w) in enumerate([(0.5, 1.0), (0.6, 0.0)]):  # plan B from t = 1.15
        history.record(1.15 + 0.1 * j, v, w)
    pose = (0.0, 0.0, 0.0)
    predicted = history.predict(0.95, pose, until=1.5)
    expected = pose
    for start, end, v, w in [(0.95, 1.0, 0.0, 0.0), (1.0, 1.1, 0.1, 0.0), (1.1, 1.15, 0.2, 0.5),
                             (1.15, 1.25, 0.5, 1.0), (1.25, 1.5, 0.6, 0.0)]:
        expected = integrate_unicycle(*expected, v, w, end - start)
    assert predicted == pytest.approx(expected, abs=1e-12)


def test_a_move_retimed_to_when_it_acted_is_integrated_from_then():
    history = CommandHistory()
    history.record(1.0, 0.2, 0.0)
    history.record(1.1, 0.4, 1.0)
    assert history.retime(1.1 + 0.00004, 1.13)  # named by its stamp, to 0.1 ms
    assert not history.retime(1.05, 1.06)  # no move was planned then
    predicted = history.predict(1.0, (0.0, 0.0, 0.0), until=1.2)
    expected = integrate_unicycle(*integrate_unicycle(0.0, 0.0, 0.0, 0.2, 0.0, 0.13), 0.4, 1.0, 0.07)
    assert predicted == pytest.approx(expected, abs=1e-12)
