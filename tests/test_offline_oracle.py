"""Offline tracking judged by an oracle of the test's own: the unicycle's equations written
here, integrated with scipy's solve_ivp, and the paper's eight in closed form, written here.

The project's plant (rhc_hil.simulate) integrates with controller/kinematics.py, the function
the predictor uses; a wrong integration there would move the predictor and the plant alike,
and the tracking figures would not show it. Here nothing of the project's runs between the
controller's commands and the score.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rhc_hil.controller.factory import make_controller
from rhc_hil.controller.kinematics import body_speeds, integrate_unicycle, wheel_speeds
from rhc_hil.controller.trajectory_file import make_trajectory
from scipy.integrate import solve_ivp

from rhc_hil.simulate import position_errors, simulate, tracking_stats
from tests.bounds import OFFLINE_FIGURES_M, OFFLINE_REL_TOL

RTOL, ATOL = 1e-10, 1e-12
KINEMATICS_TOL = 1e-8   # the exact solution against solve_ivp at RTOL over one period


def unicycle(_t: float, state: np.ndarray, v: float, w: float) -> list[float]:
    """x' = v cos(theta), y' = v sin(theta), theta' = w."""
    return [v * math.cos(state[2]), v * math.sin(state[2]), w]


def integrated(pose: tuple[float, float, float], v: float, w: float, dt: float) -> np.ndarray:
    return solve_ivp(unicycle, (0.0, dt), pose, args=(v, w), method="DOP853", rtol=RTOL, atol=ATOL).y[:, -1]


def eight(t: float) -> tuple[float, float]:
    """Section 5.3: x_r = 0.8 sin(4 pi t / 30), y_r = sin(2 pi t / 30)."""
    return 0.8 * math.sin(4 * math.pi * t / 30), math.sin(2 * math.pi * t / 30)


@settings(max_examples=200, deadline=None)
@given(v=st.floats(-0.5, 0.5), w=st.one_of(st.floats(-5, 5), st.floats(-1e-8, 1e-8)), dt=st.floats(1e-4, 0.2),
       theta=st.floats(-math.pi, math.pi))
def test_the_project_s_unicycle_integration_is_the_ode_s_solution(v, w, dt, theta):
    ours = integrate_unicycle(0.3, -0.2, theta, v, w, dt)
    assert np.allclose(ours, integrated((0.3, -0.2, theta), v, w, dt), rtol=0, atol=KINEMATICS_TOL)


@given(v=st.floats(-0.5, 0.5), w=st.floats(-5, 5))
def test_wheel_speeds_are_the_differential_drive_s(v, w):
    track, radius = 0.2, 0.03
    left, right = wheel_speeds(v, w, track, radius)
    # each wheel's rim moves at the body's speed plus or minus the turn over half the track
    assert left * radius == pytest.approx(v - w * track / 2, abs=1e-12)
    assert right * radius == pytest.approx(v + w * track / 2, abs=1e-12)
    assert np.allclose(body_speeds(left, right, track, radius), (v, w), atol=1e-12)


def closed_loop(params, mode: str, delay_s: float, duration_s: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """The controller against the test's own plant: each command acts from its send time + D,
    held until the next one acts; the pose integrated with solve_ivp between those instants.
    Returns (t, position error against the closed-form eight)."""
    trajectory = make_trajectory("eight")
    controller = make_controller(params.replace("rhc", delay_s=delay_s), trajectory, mode)
    ts = controller.ts
    pose, now, acting = np.array(trajectory.start_pose, dtype=float), 0.0, (0.0, 0.0)
    pending: list[tuple[float, float, float]] = []
    times, errors = [], []
    for k in range(int(round(duration_s / ts)) + 1):
        t = k * ts
        while pending and pending[0][0] <= t:  # integrate to each command's instant, then switch
            t_apply, v, w = pending.pop(0)
            if t_apply > now:
                pose, now = integrated(tuple(pose), *acting, t_apply - now), t_apply
            acting = (v, w)
        if t > now:
            pose, now = integrated(tuple(pose), *acting, t - now), t
        step = controller.step(t, (float(pose[0]), float(pose[1]), float(pose[2])))
        controller.identify()
        pending.append((t + delay_s, step.v, step.w))
        x_r, y_r = eight(t)
        times.append(t)
        errors.append(math.hypot(pose[0] - x_r, pose[1] - y_r))
    return np.array(times), np.array(errors)


@pytest.mark.parametrize("mode,delay_s", [("predictor", 0.0), ("robust", 0.56)])
def test_offline_tracking_scored_by_the_test_s_own_plant_and_reference(params, mode, delay_s):
    t, errors = closed_loop(params, mode, delay_s)
    rms = float(np.sqrt(np.mean(errors[t >= 10.0] ** 2)))
    assert rms == pytest.approx(OFFLINE_FIGURES_M[("eight", mode, delay_s)], rel=OFFLINE_REL_TOL)
    # and the project's own loop (its plant, scored against the reference it logged) agrees
    trajectory = make_trajectory("eight")
    controller = make_controller(params.replace("rhc", delay_s=delay_s), trajectory, mode)
    result = simulate(controller, trajectory.start_pose, 60.0, delay_s)
    ours = tracking_stats(*position_errors(result), since=10.0)[0]
    assert ours == pytest.approx(rms, rel=1e-4)
