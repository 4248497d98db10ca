"""The state prediction through the inputs in flight, from a pose of a given age."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rhc_hil.bus.protocol import PLAN_MODULO
from rhc_hil.controller.kinematics import integrate_unicycle
from rhc_hil.controller.predictor import CommandHistory
from rhc_hil.firmware_sim.schedule import Move, PlanSchedule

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


def _drive_and_timeline(lateness_s, tick_s: float = 0.002, tick_phase_s: float = 0.0007, ts: float = 0.01,
                        moves_per_plan: int = 4):
    """Plans sent every `ts` (late by `lateness_s[k]`) to the drive's own plan schedule,
    which acts on ticks every `tick_s`; each move it applies is reported at once, and the
    controller's timeline retimes it. Returns the timeline and what truly acted, as
    [(from, v, w)]: a plan's later moves differ from the next plan's, as in a transient."""
    history = CommandHistory()
    history.reports_expected = True
    schedule = PlanSchedule()
    acted: list[tuple[float, float, float]] = [(-math.inf, 0.0, 0.0)]
    pending = [(k * ts + late, k) for k, late in enumerate(lateness_s)]  # (sent at, plan)
    now = tick_phase_s
    end = pending[-1][0] + 0.1
    while now < end:
        while pending and pending[0][0] <= now - 0.05:  # each plan reaches the drive 50 ms after it is sent
            sent, k = pending.pop(0)
            for j in range(moves_per_plan):
                act_at = sent + 0.05 + 0.01 + j * ts
                v, w = 0.1 + 0.01 * k + 0.05 * j, (0.3 if k % 2 else -0.3) + 0.2 * j
                history.record(act_at, v, w)
                stamp = round(act_at, 4)  # the frames carry instants to 0.1 ms
                schedule.add(Move(stamp, v, w, k % PLAN_MODULO, moves_per_plan - 1 - j, stamp, now, now))
        for move in schedule.due(now):
            acted.append((now, move.left, move.right))
            assert history.retime(move.stamp, now)
        now += tick_s
    return history, acted


def _integrate_acted(acted, pose, t_from: float, t_to: float):
    x, y, theta = pose
    for (start, v, w), (next_start, _, _) in zip(acted, [*acted[1:], (math.inf, 0.0, 0.0)], strict=True):
        a, b = max(start, t_from), min(next_start, t_to)
        if b > a:
            x, y, theta = integrate_unicycle(x, y, theta, v, w, b - a)
    return x, y, theta


@pytest.mark.parametrize("lateness", ["steady", "jittered"])
def test_the_timeline_replays_what_the_drive_applied_when_plans_overlap_on_its_ticks(lateness):
    """The drive acts on its own 2 ms ticks: a plan that has begun by a tick drops the older
    one, whose next move, due a sliver (or a late period) before it, never acts. The
    timeline must replay what the drive applied, not that move from its planned instant."""
    rng = np.random.default_rng(7)
    count = 200
    late = np.full(count, 0.0003) if lateness == "steady" else rng.uniform(0.0, 0.004, count)
    history, acted = _drive_and_timeline(late.tolist())
    pose = (0.1, -0.2, 0.4)
    t_from, t_to = 0.5, 1.8
    expected = _integrate_acted(acted, pose, t_from, t_to)
    assert history.replay(pose, t_from, t_to) == pytest.approx(expected, abs=1e-9)
    many = history.replay_many(pose, np.array([t_from]), np.array([t_to]))
    assert many[0] == pytest.approx(expected, abs=1e-9)
    # the moves the drive dropped need no report: the span is known
    assert history.confirmed(t_from, t_to)


def test_a_sliver_before_a_move_a_stalled_drive_applied_late_acts_for_no_time():
    """The drive's loop stalled 12 ms: the newer plan's first move acted late, and the older
    plan's move planned a sliver before it was dropped. It must not act in the replay."""
    history = CommandHistory()
    history.reports_expected = True
    history.record(1.0, 0.2, 0.0)
    history.record(1.01, 0.9, 2.0)       # the older plan's next move
    history.record(1.01003, 0.3, 0.5)    # the newer plan's first, a sliver after it
    assert history.retime(1.0, 1.0)
    assert history.retime(1.01003, 1.022)
    expected = integrate_unicycle(*integrate_unicycle(0.0, 0.0, 0.0, 0.2, 0.0, 0.022), 0.3, 0.5, 0.028)
    assert history.replay((0.0, 0.0, 0.0), 1.0, 1.05) == pytest.approx(expected, abs=1e-12)
    assert history.confirmed(1.0, 1.05)
