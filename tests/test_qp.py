"""The sparse OSQP problem against an independent dense (condensed) solve of Eq. 39."""

from __future__ import annotations

import numpy as np
import pytest
from rhc_hil.controller.error_model import discretise, transition
from rhc_hil.controller.limits import violations
from rhc_hil.controller.rhc import RecedingHorizonController
from rhc_hil.controller.trajectory_file import make_trajectory
from scipy.optimize import minimize

from tests.bounds import AGREE_TOL


def condensed_solution(e0, phi, g_old, g_new, ff, prev, q, r, a_r, lim, ts, two_input, pinned):
    """Minimise Eq. 40 in the condensed form E = F e0 + G U (Eqs. 30-34) with dense SLSQP.

    H = 2 (G' Qbar G + Rbar) and f = -2 G' Qbar (E_r - F e0) as in Eq. 41; the velocity,
    wheel and acceleration limits are written as dense rows C U <= d.
    """
    h = phi.shape[0]
    nu = h + 1 if two_input else h
    n_u = 2 * nu
    big_f = np.zeros((3 * h, 3))
    big_g = np.zeros((3 * h, n_u))
    state_map, input_map = np.eye(3), np.zeros((3, n_u))
    for j in range(h):  # e(j+1) = Phi_j e(j) + input terms, by explicit recursion (Eq. 30)
        state_map = phi[j] @ state_map
        input_map = phi[j] @ input_map
        if two_input:
            input_map[:, 2 * j:2 * j + 2] += g_old[j]
            input_map[:, 2 * j + 2:2 * j + 4] += g_new[j]
        else:
            input_map[:, 2 * j:2 * j + 2] += g_new[j]
        big_f[3 * j:3 * j + 3] = state_map
        big_g[3 * j:3 * j + 3] = input_map
    e_ref = np.concatenate([np.asarray(a_r) ** (j + 1) * e0 for j in range(h)])
    q_bar, r_bar = np.diag(np.tile(q, h)), np.diag(np.tile(r, nu))
    hess = 2 * (big_g.T @ q_bar @ big_g + r_bar)
    lin = -2 * big_g.T @ q_bar @ (e_ref - big_f @ e0)
    rows, bounds = [], []
    half = 0.5 * lim.track_width
    for i in range(nu):
        for coeffs, limit, offset in (((1, 0), lim.v_max, ff[i, 0]), ((0, 1), lim.w_max, ff[i, 1]),
                                      ((1, half), lim.wheel_v_max, ff[i, 0] + half * ff[i, 1]),
                                      ((1, -half), lim.wheel_v_max, ff[i, 0] - half * ff[i, 1])):
            row = np.zeros(n_u)
            row[2 * i:2 * i + 2] = coeffs
            rows += [row, -row]
            bounds += [limit - offset, limit + offset]
        for k, step in ((0, lim.accel_max * ts), (1, lim.ang_accel_max * ts)):
            row = np.zeros(n_u)
            row[2 * i + k] = 1
            if i == 0:
                offset = ff[0, k] - prev[k]
            else:
                row[2 * (i - 1) + k] = -1
                offset = ff[i, k] - ff[i - 1, k]
            rows += [row, -row]
            bounds += [step - offset, step + offset]
    c, d = np.array(rows), np.array(bounds)
    constraints = [{"type": "ineq", "fun": lambda u: d - c @ u, "jac": lambda u: -c}]
    if pinned is not None:
        pin = np.zeros((2, n_u))
        pin[0, 0] = pin[1, 1] = 1
        constraints.append({"type": "eq", "fun": lambda u: pin @ u - pinned, "jac": lambda u: pin})
    res = minimize(lambda u: 0.5 * u @ hess @ u + lin @ u, np.zeros(n_u), jac=lambda u: hess @ u + lin,
                   method="SLSQP", constraints=constraints, options={"ftol": 1e-15, "maxiter": 1000})
    assert res.success, res.message
    return res.x.reshape(nu, 2)


@pytest.mark.parametrize("mode", ["predictor", "paper"])
@pytest.mark.parametrize("pose", [(-0.4, 0.1, 0.0), (0.01, -0.005, 0.6)])
def test_osqp_matches_dense_solve(params, mode, pose):
    p = params.replace("osqp", eps_abs=1e-9, eps_rel=1e-9, max_iter=100000).replace("rhc", delay_s=0.56)
    traj = make_trajectory("eight")
    ctrl = RecedingHorizonController(p, traj, mode)
    captured = {}
    original_update, original_update_rows = ctrl.qp.update, ctrl.qp.update_rows

    def capture(*args):
        captured["args"] = [None if a is None else np.array(a, copy=True) for a in args]
        original_update(*args)

    def capture_rows(e0, rows, ff, prev):  # rows 0 and 1 of each Phi_j and Gamma_j; rows 2 fixed
        rows = np.array(rows).reshape(-1, 10)
        phi = np.zeros((rows.shape[0], 3, 3))
        gamma = np.zeros((rows.shape[0], 3, 2))
        phi[:, :2, :], phi[:, 2] = rows[:, :6].reshape(-1, 2, 3), (0.0, 0.0, 1.0)
        gamma[:, :2, :], gamma[:, 2] = rows[:, 6:].reshape(-1, 2, 2), (0.0, -p.rhc.sample_time_s)
        captured["args"] = [np.array(e0), phi, gamma, None, np.array(ff).reshape(-1, 2), np.array(prev), None]
        original_update_rows(e0, rows.reshape(-1), ff, prev)

    ctrl.qp.update, ctrl.qp.update_rows = capture, capture_rows
    solution = {}
    original_solve = ctrl.qp.solve

    def keep():
        solution["s"] = original_solve()
        return solution["s"]

    ctrl.qp.solve = keep
    ctrl.step(0.0, pose)
    e0, phi, g_a, g_b, ff, prev, pinned = captured["args"]
    # Rebuild Phi and Gamma independently of the controller from the reference
    t_pred = 0.0 + (0.56 if mode == "predictor" else 0.0)
    ref = traj.sample(t_pred + np.arange(p.rhc.horizon) * p.rhc.sample_time_s)
    gamma = 0.06 if mode == "paper" else 0.0
    phi_i, g1, g0 = discretise(ref.v, ref.w, p.rhc.sample_time_s, gamma)
    assert np.allclose(phi_i, phi) and np.allclose(transition(ref.v, ref.w, 0.1), phi)
    dense = condensed_solution(e0, phi_i, g1, g0, ff, prev, np.array(p.rhc.q), np.array(p.rhc.r), p.rhc.a_r,
                               ctrl.limits, p.rhc.sample_time_s, mode == "paper", pinned)
    assert solution["s"].solved
    assert np.max(np.abs(solution["s"].inputs - dense)) < AGREE_TOL


def test_solver_failure_falls_back_and_is_counted(params):
    p = params.replace("osqp", max_iter=1, on_max_iter="fallback")  # one ADMM iteration never reaches "solved"
    ctrl = RecedingHorizonController(p, make_trajectory("circle"), "predictor")
    for k in range(5):
        out = ctrl.step(k * 0.1, (1.6, -0.5, 0.5))
        assert out.fallback in ("plan", "feedforward")
        assert np.isfinite(out.v) and np.isfinite(out.w)
        assert abs(out.v) <= p.limits.v_max and abs(out.w) <= p.limits.w_max
    assert ctrl.solver_failures == 5


def test_a_solve_at_its_iteration_budget_gives_its_iterate_and_is_counted(params):
    """The default: a solve that uses all of osqp.max_iter gives its last iterate, which the
    guard bounds; it is counted as capped, not as failed."""
    p = params.replace("osqp", max_iter=1)
    ctrl = RecedingHorizonController(p, make_trajectory("circle"), "predictor")
    prev = (0.0, 0.0)
    for k in range(5):
        out = ctrl.step(k * 0.1, (1.6, -0.5, 0.5))
        assert out.fallback == "" and out.status == "maximum iterations reached" and out.iterations == 1
        assert not violations(out.v, out.w, *prev, p.rhc.sample_time_s, ctrl.limits)
        prev = (out.v, out.w)
    assert ctrl.capped_solves == 5 and ctrl.solver_failures == 0


def test_delay_can_change_between_steps(params):
    ctrl = RecedingHorizonController(params, make_trajectory("eight"), "predictor")
    for k, delay in enumerate([0.0, 0.3, 0.56, 0.1, 0.9]):
        ctrl.set_delay(delay)
        out = ctrl.step(k * 0.1, (0.0, 0.0, 0.5))
        assert out.fallback == "" and out.iterations > 0  # a QP result (this far off, often the capped iterate)
    assert (ctrl.d, ctrl.gamma) == (10, pytest.approx(0.0, abs=1e-9))


@pytest.mark.parametrize("mode", ["predictor", "paper", "none"])
def test_the_qp_itself_keeps_its_constraints_before_any_guard(params, mode):
    """OSQP's own answer, not the guarded command: every row of A z within [l, u] to the
    solver's primal tolerance, eps_abs + eps_rel max(|A z|, |proj A z|), over a closed loop
    that starts far off the track (so the limits bind) and then tracks. OSQP runs to
    convergence here: an iterate taken at the iteration budget need not keep its rows."""
    from rhc_hil.simulate import simulate

    p = params.replace("rhc", delay_s=0.56).replace("osqp", max_iter=4000, on_max_iter="fallback")
    ctrl = RecedingHorizonController(p, make_trajectory("eight"), mode)
    checked = []
    original_solve = ctrl.qp.solve

    def solve_and_check():
        solution = original_solve()
        if solution.solved:
            _, _, a, lower, upper = ctrl.qp.matrices()
            az = a @ solution.z
            tol = p.osqp.eps_abs + p.osqp.eps_rel * max(np.max(np.abs(az)), np.max(np.abs(np.clip(az, lower, upper))))
            worst = max(np.max(lower - az), np.max(az - upper))
            checked.append(worst <= tol)
        return solution

    ctrl.qp.solve = solve_and_check
    simulate(ctrl, (0.6, -0.5, 2.0), 15.0, 0.56)
    assert len(checked) > 100 and all(checked)


def test_the_prediction_rows_are_the_model_along_the_reference(params):
    """The equality rows as the step fills them, against the model built independently
    from the reference at the step's grid (Eqs. 27-29): for any z, the rows' residual is
    Phi_j x_j + Gamma_j u_j - x_{j+1}, with x_0 = e0 (the predicted error), to rounding."""
    from rhc_hil.simulate import simulate

    p = params.replace("rhc", delay_s=0.56)
    traj = make_trajectory("eight")
    ctrl = RecedingHorizonController(p, traj, "predictor")
    simulate(ctrl, (-0.3, 0.05, 0.3), 7.3, 0.56)  # mid-run: the timeline full, the error not small
    t = ctrl.steps * p.rhc.sample_time_s
    result = ctrl.step(t, (0.41, 0.52, 0.9))
    e0 = result.extra["e_pred"]
    h, ts = ctrl.h, p.rhc.sample_time_s
    ref = traj.sample(t + 0.56 + np.arange(h) * ts)
    phi, _, gamma = discretise(ref.v, ref.w, ts, 0.0, fractional=False)
    _, _, a, lower, upper = ctrl.qp.matrices()
    nx = 3 * h
    rng = np.random.default_rng(3)
    for _ in range(3):
        z = rng.normal(size=a.shape[1])
        x = np.vstack([e0, z[:nx].reshape(h, 3)])
        u = z[nx:].reshape(h, 2)
        expected = np.concatenate([phi[j] @ x[j] + gamma[j] @ u[j] - x[j + 1] for j in range(h)])
        expected[:3] -= phi[0] @ e0  # x_0 = e0 is not in z: the first rows' bound carries it
        assert np.max(np.abs((a @ z)[:nx] - expected)) < 1e-12
        assert np.max(np.abs(lower[:nx] - upper[:nx])) == 0.0
        assert np.max(np.abs(lower[:nx] - np.concatenate([-phi[0] @ e0, np.zeros(nx - 3)]))) < 1e-15


def test_the_solver_runs_with_every_configured_osqp_setting(params):
    """What the [osqp] table says is what OSQP itself is set up with (read back from the
    solver), not OSQP's own defaults."""
    p = params.replace("osqp", eps_abs=2e-5, eps_rel=3e-5, max_iter=77, scaling=3, check_termination=7)
    controller = RecedingHorizonController(p, make_trajectory("eight"), "robust")
    controller.step(0.0, make_trajectory("eight").start_pose)
    settings = controller.qp.solver_handle().settings
    assert (settings.eps_abs, settings.eps_rel, settings.max_iter, settings.scaling, settings.check_termination) == (
        2e-5, 3e-5, 77, 3, 7)
    assert not settings.polishing and settings.warm_starting
