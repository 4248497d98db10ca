"""Baseline tracking laws on the same interface as the RHC.

Both use the same state prediction through the inputs in flight as the `predictor`
mode, so that a comparison at D > 0 compares the laws and not the delay handling.
"""

from __future__ import annotations

import math

import numpy as np

from .base import StepResult, TrackingController
from .error_model import tracking_error, wrap_angle


class KanayamaController(TrackingController):
    """Kanayama et al. (1990): v = v_r cos e3 + kx e1, w = w_r + v_r (ky e2 + ktheta sin e3)."""

    mode = "kanayama"

    def _compute(self, t: float, pose) -> StepResult:
        error_now, ref_now = self.measured_error(t, pose)
        t_pred, pose_pred = self.predicted_pose(t, pose)
        ref = self.trajectory.sample(t_pred)
        e = tracking_error(np.asarray(pose_pred, float), np.array([ref.x[0], ref.y[0], ref.theta[0]]))
        gains = self.params.kanayama
        v_r, w_r = float(ref.v[0]), float(ref.w[0])
        v = v_r * math.cos(e[2]) + gains.kx * e[0]
        w = w_r + v_r * (gains.ky * e[1] + gains.ktheta * math.sin(e[2]))
        return StepResult(v=v, w=w, error=error_now, ref_pose=ref_now)


class OneStepNonlinearController(TrackingController):
    """The one-step nonlinear optimal controller of Section 5.3.

    With the Euler model q(k+1) = q(k) + Ts S(theta) u(k) (of Eq. 7), the cost
    J = 1/2 [(q_r(k+1) - q(k+1))' Q (q_r(k+1) - q(k+1)) + u' R u] is quadratic in u, so
    its minimiser solves (Ts^2 S'QS + R) u = Ts S'Q (q_r(k+1) - q(k)).
    """

    mode = "nonlinear"

    def _compute(self, t: float, pose) -> StepResult:
        error_now, ref_now = self.measured_error(t, pose)
        t_pred, (x, y, theta) = self.predicted_pose(t, pose)
        ref = self.trajectory.sample(t_pred + self.ts)
        delta = np.array([ref.x[0] - x, ref.y[0] - y, float(wrap_angle(ref.theta[0] - theta))])
        s = np.array([[math.cos(theta), 0.0], [math.sin(theta), 0.0], [0.0, 1.0]])
        q = np.diag(self.params.nonlinear.q)
        r = np.diag(self.params.nonlinear.r)
        hessian = self.ts**2 * s.T @ q @ s + r
        gradient = self.ts * s.T @ q @ delta
        v, w = np.linalg.solve(hessian, gradient)
        return StepResult(v=float(v), w=float(w), error=error_now, ref_pose=ref_now)
