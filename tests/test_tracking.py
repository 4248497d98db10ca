"""Closed-loop tracking: the paper's claims, in the delay-free and the delayed case."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rhc_hil.controller.factory import make_controller
from rhc_hil.controller.trajectory_file import make_trajectory

from rhc_hil.params import MODES
from rhc_hil.simulate import position_errors, simulate, tracking_stats
from tests.bounds import (
    CIRCLE_BOUND_M,
    CIRCLE_SETTLE_S,
    OFFLINE_FIGURES_M,
    OFFLINE_REL_TOL,
    PAPER_DELAYED_OVER_FREE_MAX,
)


def run(params, trajectory, mode, delay, duration=60.0, plant_delay=None):
    traj = make_trajectory(trajectory)
    controller = make_controller(params.replace("rhc", delay_s=delay), traj, mode)
    result = simulate(controller, traj.start_pose, duration, delay if plant_delay is None else plant_delay)
    return result, position_errors(result)


def circle_settle_bound(params, delay: float) -> float:
    """When the circle must be within 1 cm: 5 s, plus the dead time D, plus the time the robot
    needs at its speed margin (v_max - v_r) to close the extra gap v_r D that the reference
    opens while no input can act yet. For D = 0 this is the paper's 5 s."""
    v_r = 1.5 * 2 * math.pi / 30
    margin = params.limits.v_max - v_r
    return CIRCLE_SETTLE_S + delay * (1 + v_r / margin)


@pytest.mark.parametrize("mode,delay", [("predictor", 0.0), ("predictor", 0.56), ("robust", 0.56)])
def test_eight_rms_is_its_exact_figure(params, mode, delay):
    result, (t, err) = run(params, "eight", mode, delay)
    rms, _ = tracking_stats(t, err, 10.0)
    assert rms == pytest.approx(OFFLINE_FIGURES_M[("eight", mode, delay)], rel=OFFLINE_REL_TOL)
    assert result.summary["constraint_violations"] == 0


@pytest.mark.parametrize("mode,delay", [("predictor", 0.0), ("predictor", 0.56), ("robust", 0.56)])
def test_circle_within_1cm_after_settling(params, mode, delay):
    result, (t, err) = run(params, "circle", mode, delay)
    bound_time = circle_settle_bound(params, delay)
    worst = np.max(err[t > bound_time])
    assert worst < CIRCLE_BOUND_M  # the paper's claim
    assert worst == pytest.approx(OFFLINE_FIGURES_M[("circle", mode, delay)], rel=OFFLINE_REL_TOL)
    assert result.summary["constraint_violations"] == 0


def test_delay_blind_loses_the_track_where_the_predictor_does_not(params):
    # docs/control-law.md: a delay-blind RHC loses the track at D = 0.56 s. "Loses" here: RMS 20x worse.
    _, (t, err_none) = run(params, "eight", "none", 0.56, duration=30.0)
    _, (_, err_pred) = run(params, "eight", "predictor", 0.56, duration=30.0)
    assert tracking_stats(t, err_none, 10.0)[0] > 20 * tracking_stats(t, err_pred, 10.0)[0]


def test_paper_mode_against_a_gamma_plant_is_almost_as_good_as_time_free(params):
    # docs/control-law.md: the literal scheme tracks when the plant is delayed by gamma only, and the
    # paper claims the delayed case is "almost as good as the time-free one" (Section 5.3)
    _, (t, err) = run(params, "eight", "paper", 0.56, duration=30.0, plant_delay=0.06)
    _, (t0, err0) = run(params, "eight", "paper", 0.0, duration=30.0)
    delayed, free = tracking_stats(t, err, 10.0)[0], tracking_stats(t0, err0, 10.0)[0]
    assert delayed == pytest.approx(OFFLINE_FIGURES_M[("eight", "paper-gamma", 0.56)], rel=OFFLINE_REL_TOL)
    assert free == pytest.approx(OFFLINE_FIGURES_M[("eight", "paper", 0.0)], rel=OFFLINE_REL_TOL)
    assert delayed / free <= PAPER_DELAYED_OVER_FREE_MAX


def _reference_pose(trajectory, t):
    ref = trajectory.sample(t)
    return ref.x[0], ref.y[0], ref.theta[0]


@settings(max_examples=30, deadline=None)
@given(mode=st.sampled_from(MODES), delay=st.floats(0.0, 1.0), trajectory=st.sampled_from(["eight", "circle"]),
       radius=st.floats(0.0, 1.0), bearing=st.floats(-math.pi, math.pi), heading=st.floats(-math.pi, math.pi))
def test_every_command_is_within_limits_and_finite(params, mode, delay, trajectory, radius, bearing, heading):
    traj = make_trajectory(trajectory)
    x_r, y_r, theta_r = _reference_pose(traj, 0.0)
    start = (x_r + radius * math.cos(bearing), y_r + radius * math.sin(bearing), theta_r + heading)
    controller = make_controller(params.replace("rhc", delay_s=delay), traj, mode)
    result = simulate(controller, start, 6.0, delay)
    lim = params.limits
    v, w = result.column("v"), result.column("w")
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(w))
    slack = 1e-9  # float rounding in the guard's scaling
    assert np.all(np.abs(v) <= lim.v_max + slack)
    assert np.all(np.abs(w) <= lim.w_max + slack)
    wheel = np.maximum(np.abs(result.column("wheel_left")), np.abs(result.column("wheel_right")))
    assert np.all(wheel <= lim.wheel_speed_max * (1 + slack))
    ts = params.rhc.sample_time_s
    assert np.all(np.abs(np.diff(v, prepend=0.0)) <= lim.accel_max * ts + slack)
    assert np.all(np.abs(np.diff(w, prepend=0.0)) <= lim.ang_accel_max * ts + slack)
