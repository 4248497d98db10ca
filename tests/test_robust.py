"""The robust mode: the prediction-error filter, the hidden-delay estimate, and what the law
holds under a delay it does not know. Offline and deterministic: the bounds are the robust
mode's targets (docs/results.md, "Delay error"), not measured spreads."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rhc_hil.controller.delay_id import HiddenDelayEstimate
from rhc_hil.controller.factory import make_controller
from rhc_hil.controller.kinematics import integrate_unicycle, wheel_speeds
from rhc_hil.controller.predictor import CommandHistory, FilteredStart
from rhc_hil.controller.trajectory_file import make_trajectory

from rhc_hil.simulate import position_errors, simulate, tracking_stats

D = 0.56  # the paper's delayed case


def _run(params, path: str, mode: str, plant_delay: float, duration: float = 40.0, **rhc):
    trajectory = make_trajectory(path)
    controller = make_controller(params.replace("rhc", delay_s=D, **rhc), trajectory, mode)
    result = simulate(controller, trajectory.start_pose, duration, plant_delay)
    t, err = position_errors(result)
    return result, controller, tracking_stats(t, err, 10.0)[0]


def test_with_the_filter_and_the_estimate_off_it_is_the_plain_predictor(params):
    plain, _, _ = _run(params, "eight", "predictor", D * 1.1, duration=15.0)
    robust, _, _ = _run(params, "eight", "robust", D * 1.1, duration=15.0, prediction_filter_ratio=0.0,
                        hidden_delay_max_s=0.0)
    assert np.array_equal(plain.column("v"), robust.column("v"))
    assert np.array_equal(plain.column("w"), robust.column("w"))


def _history(moves: list[tuple[float, float, float]]) -> CommandHistory:
    history = CommandHistory(initial=moves[0][1:])  # the first move acts from long before
    history.retain_s = 100.0
    for at, v, w in moves:
        history.record(at, v, w)
    return history


MOVES = [(0.1 * k, 0.3 + 0.1 * math.sin(k / 3), 1.5 * math.cos(k / 5)) for k in range(120)]


def _true_pose(history: CommandHistory, t: float, lag: float = 0.0) -> tuple[float, float, float]:
    """The pose at t of a robot on which every move acts `lag` late."""
    return history.replay((0.0, 0.0, 0.0), -lag, t - lag)


def test_the_filter_passes_a_pose_that_the_model_explains_unchanged():
    history, start = _history(MOVES), FilteredStart(0.5)
    for k in range(1, 80):
        t = 0.1 * k
        measured = _true_pose(history, t)
        assert np.allclose(start.start(history, t, measured), measured, atol=1e-9)


@pytest.mark.parametrize("offset,checked", [((0.05, -0.02, 0.0), slice(0, 2)), ((0.0, 0.0, 0.1), slice(2, 3))])
def test_the_filter_is_a_first_order_lag_on_what_the_model_does_not_explain(offset, checked):
    # the measured pose sits off the model's by `offset` from t = 1 s. A position offset is
    # filtered as it is; with a heading offset the model's path turns away, so only the
    # heading itself follows the lag exactly.
    history, start = _history(MOVES), FilteredStart(0.5)
    start.start(history, 1.0, _true_pose(history, 1.0))
    for k in range(11, 21):  # 1 s = two time constants later
        t = 0.1 * k
        corrected = np.array(start.start(history, t, np.array(_true_pose(history, t)) + offset))
    moved = (corrected - np.array(_true_pose(history, 2.0)))[checked] / np.array(offset)[checked]
    assert np.allclose(moved, 1 - math.exp(-1.0 / 0.5), atol=1e-9)


def _estimate(lag: float, delay_s: float = D, moves=MOVES) -> HiddenDelayEstimate:
    history = _history(moves)
    estimate = HiddenDelayEstimate(np.arange(-25, 26) * 0.02, span_s=1.0, memory_s=3.0, contrast=4.0,
                                   settle_s=2.0)
    for k in range(1, 100):
        t = 0.1 * k
        estimate.add(history, t, _true_pose(history, t, lag), delay_s)
    return estimate


@pytest.mark.parametrize("lag", [-0.2, -0.05, 0.0, 0.033, 0.11, 0.3])
def test_the_hidden_delay_is_found_between_the_candidates(lag):
    estimate = _estimate(lag)
    assert estimate.trusted
    assert estimate.delta_s == pytest.approx(lag, abs=0.004)  # the parabola's refinement of a 20 ms grid


def test_a_hidden_delay_is_not_claimed_where_the_moves_tell_nothing():
    steady = [(0.1 * k, 0.3, 0.0) for k in range(120)]  # a straight line at one speed: every delta fits
    estimate = _estimate(0.2, moves=steady)
    assert not estimate.trusted and estimate.delta_s == 0.0


def test_no_move_is_taken_to_act_before_it_was_sent():
    estimate = _estimate(-0.3, delay_s=0.1)  # the truth is out of reach: D + delta >= 0
    assert estimate.delta_s >= -0.1


@pytest.mark.parametrize("path", ["eight", "circle"])
@pytest.mark.parametrize("mismatch,bound_m", [(-0.3, 0.03), (-0.2, 0.01), (0.0, 0.001), (0.2, 0.01), (0.3, 0.03)])
def test_robust_mode_holds_the_delay_error(params, path, mismatch, bound_m):
    # the targets at D = 0.56 s (docs/results.md, "Delay error"): nominal <= 1 mm, +-20 % <= 1 cm, +-30 % <= 3 cm
    _, _, rms = _run(params, path, "robust", D * (1 + mismatch))
    assert rms <= bound_m


def test_the_predictor_falls_where_the_robust_mode_holds(params):
    # the reason for the robust mode: +20 % loses the plain predictor on the eight (0.2 m RMS)
    _, _, rms = _run(params, "eight", "predictor", D * 1.2)
    assert rms > 0.1


@pytest.mark.parametrize("mismatch", [-0.5, -0.3, 0.3, 0.5])
@pytest.mark.parametrize("path", ["eight", "circle"])
def test_no_limit_is_broken_under_a_delay_error(params, path, mismatch):
    result, controller, _ = _run(params, path, "robust", D * (1 + mismatch), duration=30.0)
    lim, robot, ts = params.limits, params.robot, params.rhc.sample_time_s
    v, w = result.column("v"), result.column("w")
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(w))
    slack = 1e-9
    assert np.all(np.abs(v) <= lim.v_max + slack) and np.all(np.abs(w) <= lim.w_max + slack)
    left, right = wheel_speeds(v, w, robot.track_width_m, robot.wheel_radius_m)
    assert np.all(np.abs(left) <= lim.wheel_speed_max + 1e-6) and np.all(np.abs(right) <= lim.wheel_speed_max + 1e-6)
    assert np.all(np.abs(np.diff(v, prepend=0.0)) <= lim.accel_max * ts + 1e-9)
    assert np.all(np.abs(np.diff(w, prepend=0.0)) <= lim.ang_accel_max * ts + 1e-9)


def test_integration_helpers_agree():
    # the vectorised replay used by the estimate is the exact integration of Eq. 7
    history = _history(MOVES)
    starts, ends = np.array([0.05, 1.0, 3.33]), np.array([2.0, 1.05, 9.0])
    many = history.replay_many((0.2, -0.1, 0.4), starts, ends)
    for (a, b), row in zip(zip(starts, ends, strict=True), many, strict=True):
        x, y, theta = 0.2, -0.1, 0.4
        t = a
        for at, v, w in MOVES:
            nxt = at + 0.1
            if nxt <= a or at >= b:
                continue
            seg = min(nxt, b) - max(at, t)
            x, y, theta = integrate_unicycle(x, y, theta, v, w, seg)
            t = min(nxt, b)
        assert np.allclose(row, (x, y, theta), atol=1e-12)


def test_the_vectorised_replay_is_the_sequential_one_on_a_dense_timeline_with_retimed_moves():
    # 100 Hz moves, each a planned move of a plan; some acted early (retimed a hair before the
    # move they follow), as over CAN. The estimate's replays, 51 candidates over 1 s each,
    # must be `replay`'s, move for move.
    rng = np.random.default_rng(3)
    history = CommandHistory(initial=(0.2, 0.1))
    history.retain_s = 100.0
    for k in range(300):
        history.record(0.01 * k, 0.3 + 0.2 * rng.standard_normal(), 1.5 * rng.standard_normal())
    for k in range(5, 295, 17):  # acted 0.12 ms before the move before it was planned to
        assert history.retime(0.01 * k, 0.01 * (k - 1) - 1.2e-4)
    candidates = np.arange(-25, 26) * 0.02
    starts, ends = 1.2 - candidates, 2.2 - candidates
    many = history.replay_many((0.4, -0.3, 2.9), starts, ends)
    for row, start, end in zip(many, starts, ends, strict=True):
        assert np.allclose(row, history.replay((0.4, -0.3, 2.9), start, end), rtol=0, atol=1e-12)


def test_a_span_is_confirmed_only_when_every_move_acting_in_it_was_reported():
    history = CommandHistory()
    history.reports_expected = True  # moves wait for the drive's report
    history.retain_s = 100.0
    for k in range(10):
        history.record(0.1 * k, 0.3, 0.1 * k)
    for k in range(10):
        if k != 6:
            assert history.retime(0.1 * k, 0.1 * k)
    assert history.confirmed(0.05, 0.55)          # moves 0-5 reported
    assert not history.confirmed(0.05, 0.65)      # move 6 acts from 0.6: never reported
    assert not history.confirmed(0.65, 0.68)      # inside move 6
    assert history.confirmed(0.71, 0.95)          # move 6 gave way at 0.7
    # a move planned a hair after the one before (a sliver the drive merges) needs no report
    history.record(1.0, 0.2, 0.0)
    history.record(1.0005, 0.25, 0.0)
    assert history.retime(1.0005, 1.0005)
    assert history.confirmed(0.75, 1.5)
    history.record(1.6, 0.1, 0.0)                 # unreported, and more than a sliver long
    history.record(1.7, 0.1, 0.0)
    assert history.retime(1.7, 1.7)
    assert not history.confirmed(0.75, 1.65) and history.confirmed(1.75, 2.0)
    # after a clear, what acted before the first move recorded is not known
    history.clear()
    history.record(3.0, 0.1, 0.0)
    assert history.retime(3.0, 3.0)
    assert not history.confirmed(2.9, 3.1) and history.confirmed(3.0, 3.1)


def test_at_100_hz_the_estimate_scores_a_pose_every_50_ms_and_still_finds_the_hidden_delay(params):
    _, controller, _ = _run(params, "eight", "robust", D * 1.1, duration=12.0, sample_time_s=0.01)
    estimate = controller.hidden_delay
    # a pose every 10 ms; scored from the first one with half a span behind it, one per 50 ms
    # (the documented rate, written here, not read from the code under test)
    first = estimate.lag_s + 0.5 * estimate.span_s
    expected = (12.0 - first) / 0.05
    assert 0.9 * expected <= estimate.scored + estimate.unconfirmed <= expected + 1
    assert estimate.trusted and abs(estimate.delta_s - 0.1 * D) < 0.01
