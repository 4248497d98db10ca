"""The receding-horizon tracking controller (Sections 4.3-4.4) in three delay modes.

* `predictor` (default): predict the error at t + D, the instant the new input starts to
  act, through the inputs in flight; then optimise over inputs that can still be chosen,
  with the delay-free model x_{j+1} = Phi_j x_j + Gamma_j u_j on the grid t + D + j Ts.
* `paper`: the literal scheme of Eqs. 30-50. U = [u(k-d) .. u(k-d+h)] (Eq. 31) with the
  fractional-delay model of Eq. 26; at the first step both leading moves are chosen, and
  from then on u(k-d) is the move chosen the step before (Eq. 44) and the first free move
  is sent (the two-moves rule of Figs. 4-5).
* `none`: delay-blind; the delay-free model from the measured error.
"""

from __future__ import annotations

import math

import numpy as np

from rhc_hil.params import HIDDEN_DELAY_GRID_S, Params

from .base import StepResult, TrackingController
from .delay_id import HiddenDelayEstimate
from .error_model import delay_free_rows, discretise, error_state
from .limits import saturate
from .predictor import FilteredStart
from .qp import TrackingQp
from .trajectory import Trajectory

RHC_MODES = ("robust", "predictor", "paper", "none")
HIDDEN_SPAN_S = 1.0
HIDDEN_MEMORY_S = 3.0
HIDDEN_CONTRAST = 4.0
HIDDEN_SETTLE_S = 2.0


class RecedingHorizonController(TrackingController):
    """OSQP-based RHC of Eq. 39 with an LTV prediction along the reference."""

    def __init__(self, params: Params, trajectory: Trajectory, mode: str) -> None:
        if mode not in RHC_MODES:
            raise ValueError(f"RHC mode must be one of {RHC_MODES}, got {mode!r}")
        self.mode = mode
        self.uses_prediction = mode in ("robust", "predictor")
        super().__init__(params, trajectory)
        rhc = params.rhc
        if mode == "robust":
            self.filter_ratio = rhc.prediction_filter_ratio
            self.start_filter = FilteredStart(self.filter_ratio * self.delay)
            if rhc.hidden_delay_max_s > 0:
                step = HIDDEN_DELAY_GRID_S
                count = int(round(rhc.hidden_delay_max_s / step))
                self.hidden_delay = HiddenDelayEstimate(np.arange(-count, count + 1) * step, HIDDEN_SPAN_S,
                                                        HIDDEN_MEMORY_S, HIDDEN_CONTRAST, HIDDEN_SETTLE_S)
                self.history.retain_s = self.hidden_delay.retain_s
        self.h = rhc.horizon
        self.qp = TrackingQp(rhc.horizon, mode == "paper", rhc.q, rhc.r, rhc.a_r, self.limits, self.ts, params.osqp)
        self.nu = self.qp.nu
        self.sent_index = 1 if mode == "paper" else 0
        # input i acts from grid step max(i - 1, 0) in the paper layout, from step i otherwise
        input_step = np.maximum(np.arange(self.nu) - 1, 0) if mode == "paper" else np.arange(self.nu)
        self._input_step = input_step.tolist()
        self._offsets = (np.arange(self.h) * self.ts).tolist()  # the grid t + D + j Ts, j < h
        self._feedforward = np.zeros((self.nu, 2))
        self._feedforward_flat = self._feedforward.reshape(-1)
        self._plan: list[list[float]] | None = None  # absolute (v, w) plan of the last good solve
        self._plan_next = 0                    # index in _plan of the next fallback move
        self._pinned = np.zeros(2)
        if mode != "paper":  # the rows of the delay-free model that never change, written once
            phi, _, gamma = discretise(np.zeros(self.h), np.zeros(self.h), self.ts, 0.0, fractional=False)
            self.qp.update(np.zeros(3), phi, gamma, None, self._feedforward, self.prev_command, None)

    def reset(self) -> None:
        """Forget the past commands and the last plan."""
        super().reset()
        self._plan = None

    def _compute(self, t: float, pose) -> StepResult:
        t_pred, pose_pred = self.predicted_pose(t, pose)
        # [measurement instant, horizon grid]: one call
        times = [t_pred + offset for offset in self._offsets]
        times.insert(0, self.measured_at(t))
        rows = self.trajectory.sample_rows(times)
        ref_now = rows[0][:3]
        error_now = error_state(pose, ref_now)
        e0 = error_state(pose_pred, rows[1][:3])
        grid = rows[1:]
        ref_v, ref_w = [row[3] for row in grid], [row[4] for row in grid]
        ff = self._feedforward
        ff[:, 0], ff[:, 1] = [ref_v[j] for j in self._input_step], [ref_w[j] for j in self._input_step]
        ff[self.sent_index, 0] *= math.cos(e0[2])  # Eq. 17: v_r cos e3 for the move sent now
        if self.mode == "paper":  # the fractional-delay model of Eq. 26
            phi, gamma_a, gamma_b = discretise(np.array(ref_v), np.array(ref_w), self.ts, self.gamma)
            pinned = None
            if self.steps > 0:
                self._pinned[:] = self.prev_command - ff[0]  # u(k-d): the move chosen last step
                pinned = self._pinned
            self.qp.update(np.array(e0), phi, gamma_a, gamma_b, ff, self.prev_command, pinned)
        else:  # the delay-free model on the grid t + D + j Ts
            self.qp.update_rows(e0, delay_free_rows(ref_v, ref_w, self.ts), self._feedforward_flat, self.prev_command)
        solution = self.qp.solve()
        result = StepResult(v=0.0, w=0.0, error=np.array(error_now), ref_pose=np.array(ref_now),
                            status=solution.status, iterations=solution.iterations,
                            solve_time_s=solution.solve_time_s, extra={"e_pred": np.array(e0)})
        if solution.solved:
            if solution.capped:
                self.count_capped(t)
            plan = (ff + solution.inputs).tolist()
            self._plan, self._plan_next = plan, self.sent_index + 1
            result.v, result.w = plan[self.sent_index]
            result.later_moves = plan[self.sent_index + 1:]
            return result
        self.solver_failures += 1
        if self._plan is not None and self._plan_next < self.nu:
            result.v, result.w = self._plan[self._plan_next]  # the shifted previous plan
            self._plan_next += 1
            result.fallback = "plan"
        else:
            result.v, result.w = saturate(*ff[self.sent_index].tolist(), self.limits)
            result.fallback = "feedforward"
        return result
