"""The exact fractional-delay discretisation against numerical integration of Eq. 24."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from rhc_hil.controller.error_model import (
    continuous_model,
    delay_free_rows,
    discretise,
    split_delay,
    tracking_error,
    wrap_angle,
)
from scipy.integrate import solve_ivp

from tests.bounds import MATCH_TOL

# The closed form that the RHC calls (controller.rhc uses discretise for both of its models)
# must match integration to <= 1e-9. The integrator runs at rtol 1e-12 / atol 1e-14, so its
# own error is far below that.


def integrate_eq24(v_r, w_r, ts, gamma, e0, u_old, u_new):
    """e(Ts) of de/dt = A_c e + B_c u(t - D): u_old on [0, gamma), u_new on [gamma, Ts)."""
    a_c, b_c = continuous_model(v_r, w_r)
    state = np.array(e0, dtype=float)
    for start, end, u in ((0.0, gamma, u_old), (gamma, ts, u_new)):
        if end - start <= 0:
            continue
        sol = solve_ivp(lambda _t, e, u=u: a_c @ e + b_c @ u, (start, end), state, method="DOP853",
                        rtol=1e-12, atol=1e-14)
        state = sol.y[:, -1]
    return state


@pytest.mark.parametrize("v_r,w_r,ts,gamma_frac", list(itertools.product(
    (-0.4, 0.0, 0.31), (-3.0, 0.0, 1e-7, 0.42, 2.5), (0.01, 0.1), (0.0, 0.3, 0.6, 1.0))))
def test_discretisation_matches_integration(v_r, w_r, ts, gamma_frac):
    gamma = gamma_frac * ts
    rng = np.random.default_rng(7)
    e0, u_old, u_new = rng.normal(size=3), rng.normal(size=2), rng.normal(size=2)
    phi, gamma1, gamma0 = discretise(np.array([v_r]), np.array([w_r]), ts, gamma)
    closed_form = phi[0] @ e0 + gamma1[0] @ u_old + gamma0[0] @ u_new
    numeric = integrate_eq24(v_r, w_r, ts, gamma, e0, u_old, u_new)
    assert np.max(np.abs(closed_form - numeric)) <= MATCH_TOL


def test_small_turn_rate_branch_is_continuous():
    # Either side of the series switch the matrices agree to rounding (1e-12 is 10^4 eps).
    below, above = discretise(np.array([0.3, 0.3]), np.array([0.0999e-1 / 0.1, 0.1001e-1 / 0.1]), 0.1, 0.04)[0]
    assert np.max(np.abs(below - above)) < 1e-3  # 0.0002 rad/s apart: entries move by ~1e-5


@pytest.mark.parametrize("delay,ts,d,gamma", [
    (0.56, 0.1, 6, 0.06), (0.0, 0.1, 1, 0.0), (0.3, 0.1, 4, 0.0), (0.05, 0.1, 1, 0.05), (0.1, 0.01, 11, 0.0)])
def test_split_delay(delay, ts, d, gamma):
    got_d, got_gamma = split_delay(delay, ts)
    assert got_d == d
    assert got_gamma == pytest.approx(gamma, abs=1e-12)
    assert (got_d - 1) * ts + got_gamma == pytest.approx(delay, abs=1e-12)


def test_tracking_error_is_in_robot_frame():
    # Reference 1 m straight ahead of a robot facing +y: e1 = 1, e2 = 0.
    e = tracking_error(np.array([0.0, 0.0, np.pi / 2]), np.array([0.0, 1.0, np.pi / 2]))
    assert e == pytest.approx([1.0, 0.0, 0.0], abs=1e-12)
    assert wrap_angle(3 * np.pi) == pytest.approx(-np.pi)


@pytest.mark.parametrize("v_r,w_r", [(0.31, 0.42), (-0.4, -3.0), (0.2, 0.0)])
def test_the_delay_free_model_is_the_fractional_one_at_gamma_zero(v_r, w_r):
    phi, gamma1, gamma0 = discretise(np.array([v_r]), np.array([w_r]), 0.1, 0.0)
    phi_free, none, gamma0_free = discretise(np.array([v_r]), np.array([w_r]), 0.1, 0.0, fractional=False)
    assert none is None and np.max(np.abs(gamma1)) == 0.0
    assert np.array_equal(phi, phi_free) and np.array_equal(gamma0, gamma0_free)


def test_the_steps_model_in_floats_is_the_closed_form():
    """delay_free_rows (the control step's, in floats, a step at a time) against
    discretise's arrays: the same rows 0 and 1 of Phi_j and Gamma_j, turning, straight and
    near the series; rows 2 are the ones that never change."""
    rng = np.random.default_rng(7)
    v_r = np.concatenate([rng.uniform(-0.5, 0.5, 20), [0.3, 0.3, -0.2]])
    w_r = np.concatenate([rng.uniform(-5.0, 5.0, 20), [0.0, 1e-4, -0.099]])
    ts = 0.1
    phi, _, gamma = discretise(v_r, w_r, ts, 0.0, fractional=False)
    rows = np.array(delay_free_rows(v_r.tolist(), w_r.tolist(), ts)).reshape(-1, 10)
    assert rows.shape == (v_r.size, 10)
    got_phi, got_gamma = phi.copy(), gamma.copy()
    got_phi[:, :2, :] = rows[:, :6].reshape(-1, 2, 3)
    got_gamma[:, :2, :] = rows[:, 6:].reshape(-1, 2, 2)
    assert np.all(phi[:, 2] == (0.0, 0.0, 1.0)) and np.all(gamma[:, 2] == (0.0, -ts))
    assert np.max(np.abs(got_phi - phi)) <= 1e-15 and np.max(np.abs(got_gamma - gamma)) <= 1e-15
