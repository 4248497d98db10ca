"""What every tracking controller shares: the delay D, the command history, the last
guard on each command, and the counters. Subclasses supply `_compute`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rhc_hil.params import Params

from .delay_id import HiddenDelayEstimate
from .error_model import split_delay, tracking_error
from .limits import CommandLimits, guard_plan
from .predictor import CommandHistory, FilteredStart
from .trajectory import Trajectory


@dataclass(slots=True)
class StepResult:
    """One control step: the command sent and what led to it."""

    v: float
    w: float
    error: np.ndarray            # e(k) at the measurement instant (Eq. 12)
    ref_pose: np.ndarray         # reference (x_r, y_r, theta_r) at the measurement instant
    status: str = "ok"           # "solved", OSQP's status on a fallback, or "ok" for closed-form laws
    fallback: str = ""           # "", "plan" or "feedforward"
    iterations: int = 0
    solve_time_s: float | None = 0.0  # None: not timed apart from the step (the C step's one call)
    step_time_s: float = 0.0     # set by the caller, who times the step (see timed_step)
    guarded: bool = False        # the last guard changed the command
    later_moves: list[tuple[float, float]] = field(default_factory=list)  # the plan after (v, w), one Ts apart
    extra: dict = field(default_factory=dict)

    def plan(self) -> list[tuple[float, float]]:
        """Every move of the plan, (v, w) first, each one Ts after the one before."""
        return [(self.v, self.w), *self.later_moves]


def timed_step(law: TrackingController, t: float, pose: tuple[float, float, float], pose_age: float,
               stopwatch: Callable[[], float]) -> StepResult:
    """`law.step(t, pose, pose_age)` timed by the caller's `stopwatch` (seconds): its
    step_time_s, and its solve_time_s where the law could not time the solve apart."""
    began = stopwatch()
    result = law.step(t, pose, pose_age=pose_age)
    result.step_time_s = stopwatch() - began
    if result.solve_time_s is None:
        result.solve_time_s = result.step_time_s
    return result


class TrackingController(ABC):
    """Common life of a controller: set_delay, step, reset. Commands are always within limits."""

    mode: str = "base"
    uses_prediction: bool = True

    def __init__(self, params: Params, trajectory: Trajectory) -> None:
        self.params = params
        self.trajectory = trajectory
        self.limits = CommandLimits.from_params(params)
        self.ts = params.rhc.sample_time_s
        self.history = CommandHistory()
        self.start_filter: FilteredStart | None = None  # the robustness filter, where the mode has one
        self.filter_ratio = 0.0  # its time constant / the delay
        self.hidden_delay: HiddenDelayEstimate | None = None  # the hidden-delay estimate, where the mode has one
        self.prev_command = np.zeros(2)
        self.steps = 0
        self.pose_age = 0.0  # s: how old the pose of the current step is (set by step)
        self.solver_failures = 0
        self.capped_solves = 0  # solves that reached osqp.max_iter and gave their last iterate
        self.capped_last_t_s: float | None = None  # the time of the last of them
        self.guard_activations = 0
        self._unscored: tuple[float, tuple[float, float, float], float] | None = None  # for the hidden delay
        self.set_delay(params.rhc.delay_s)

    def count_capped(self, t: float) -> None:
        """Count the step at t as one whose solve reached osqp.max_iter and gave its last iterate."""
        self.capped_solves += 1
        self.capped_last_t_s = t

    def set_delay(self, delay: float) -> None:
        """Set D (seconds); d and gamma follow from D = (d-1) Ts + gamma (Section 4.2)."""
        if not (math.isfinite(delay) and delay >= 0):
            raise ValueError(f"delay must be a finite number >= 0, got {delay!r}")
        self.delay = float(delay)
        self.d, self.gamma = split_delay(self.delay, self.ts)

    def reset(self) -> None:
        """Forget the past commands: the robot is taken to be at rest."""
        self.history.clear()
        self.prev_command[:] = 0.0
        self._unscored = None
        if self.start_filter is not None:
            self.start_filter.reset()
        if self.hidden_delay is not None:
            self.hidden_delay.forget_poses()

    def step(self, t: float, pose: tuple[float, float, float], pose_age: float = 0.0) -> StepResult:
        """Compute, guard and record the command to send at time t for the pose measured
        `pose_age` seconds before t (the age of the freshest feedback frame on a real bus).
        A pose the caller has not yet had `identify` score is scored first."""
        self.identify()
        self.pose_age = max(0.0, pose_age)
        result = self._guarded(t, pose)
        self.guard_activations += result.guarded
        self.prev_command[0], self.prev_command[1] = result.v, result.w
        self.history.record(t + self.delay, result.v, result.w)
        self.steps += 1
        return result

    def _guarded(self, t: float, pose: tuple[float, float, float]) -> StepResult:
        """`_compute`, then the last guard on the command and on each later move in turn."""
        result = self._compute(t, pose)
        result.v, result.w, result.guarded, result.later_moves = guard_plan(
            result.plan(), self.prev_command[0], self.prev_command[1], self.ts, self.limits)
        return result

    def predicted_pose(self, t: float, pose: tuple[float, float, float]) -> tuple[float, tuple[float, float, float]]:
        """(t + D, pose at t + D) through the inputs in flight, from the pose measured at
        t - pose_age; or (t, pose) without prediction."""
        if not self.uses_prediction or (self.delay == 0.0 and self.pose_age == 0.0):
            return t, tuple(pose)
        measured_at, delta = self.measured_at(t), self.hidden_delta_s
        self.defer_identification(measured_at, pose)
        # the pose reflects the moves up to delta before it was measured
        if self.start_filter is not None:  # its time constant follows the delay it spans
            self.start_filter.tau_s = self.filter_ratio * max(0.0, self.delay + delta)
            pose = self.start_filter.start(self.history, measured_at - delta, pose)
        return t + self.delay + delta, self.history.predict(measured_at - delta, pose, until=t + self.delay)

    @property
    def hidden_delta_s(self) -> float:
        """The hidden delay found (s): what the prediction adds to D; 0 where the mode has none."""
        return self.hidden_delay.delta_s if self.hidden_delay is not None else 0.0

    def defer_identification(self, measured_at: float, pose) -> None:
        """Keep this step's pose for the hidden-delay estimate, to be scored by `identify`."""
        if self.hidden_delay is not None:
            self._unscored = (measured_at, tuple(pose), self.delay)

    def identify(self) -> None:
        """Score the last step's pose for the hidden delay. Call it once the command is out:
        the estimate is not on the control path, and the next step uses what it found."""
        if self._unscored is not None:
            measured_at, pose, delay = self._unscored
            self._unscored = None
            self.hidden_delay.add(self.history, measured_at, pose, delay)

    def hidden_delay_summary(self) -> dict:
        """The hidden-delay estimate for a run summary: {} where the mode has none."""
        if self.hidden_delay is None:
            return {}
        estimate = self.hidden_delay
        return {"hidden_delay_s": estimate.delta_s, "hidden_delay_trusted": estimate.trusted,
                "hidden_delay_poses_scored": estimate.scored, "hidden_delay_poses_unconfirmed": estimate.unconfirmed}

    def record_later_moves(self, t: float, result: StepResult) -> None:
        """Put the rest of a step's plan on the timeline, one Ts apart after (v, w) at t + D:
        over CAN the drive follows it while no newer plan has arrived."""
        first_at = t + self.delay
        for j, (v, w) in enumerate(result.later_moves, start=1):
            self.history.record(first_at + j * self.ts, v, w)

    def measured_at(self, t: float) -> float:
        """The instant the pose of the step at t was measured: t - pose_age."""
        return t - self.pose_age

    def measured_error(self, t: float, pose) -> tuple[np.ndarray, np.ndarray]:
        """(e(k), reference pose) at the instant the pose was measured (Eq. 12)."""
        ref = self.trajectory.sample(self.measured_at(t))
        ref_pose = np.array([ref.x[0], ref.y[0], ref.theta[0]])
        return tracking_error(np.asarray(pose, dtype=float), ref_pose), ref_pose

    @abstractmethod
    def _compute(self, t: float, pose: tuple[float, float, float]) -> StepResult:
        """The unguarded command for time t."""
