"""The compiled step: the robust RHC step in generated C (controller/c/), called through cffi.

`rhc-hil codegen` generates and builds the library for one horizon and weight set; this
module loads it and puts it behind the same `TrackingController` life as the Python step.
The C step does the whole `_compute` and the last guard (rhc_step.h says what is in it).
The timeline the step predicts through is kept in C (timeline_step.h) and mirrored here,
move for move, by `MirroredHistory`: the hidden-delay estimate reads the Python copy after
the command is out, and the step reads the C one without a copy. The counters stay here.

Each `StepLibrary` is a private copy of the shared library, so two compiled controllers in
one process (a comparison, a test) do not share the C step's static state.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
from cffi import FFI

from .base import StepResult
from .predictor import CommandHistory
from .qp import SOLVED
from .rhc import RecedingHorizonController
from .trajectory import Circle, FigureEight, Line, Shifted, Trajectory, TrajectoryError

MOVES_MAX = 4096  # the C timeline's moves (TIMELINE_MAX; the robust mode keeps ~3 s of them)
FALLBACKS = ("", "plan", "feedforward")
COMPILED_MODES = ("robust", "predictor")
TRAJECTORY_KINDS = {FigureEight: 0, Circle: 1, Line: 2}

TIMELINE_CDEF = """
typedef struct { double at_s; double v; double w; } rhc_move;
typedef struct { rhc_move moves[%(moves)d]; double planned_s[%(moves)d]; unsigned char reported[%(moves)d]; int n;
  double before_v; double before_w; double known_from_s; int reports_expected; double retain_s;
  double replayed_from_s; } timeline;
void timeline_init(timeline *tl);
void timeline_record(timeline *tl, double act_at_s, double v, double w);
int timeline_retime(timeline *tl, double planned_s, double actual_s);
void timeline_clear(timeline *tl);
void timeline_forget_before(timeline *tl, double t_s);
void timeline_record_plan(timeline *tl, double first_at_s, double ts_s, const double plan[][2], int n);
"""
STEP_CDEF = """
typedef struct { int trajectory; int reverse; double line_vx; double line_vy; double offset_x; double offset_y;
  double sample_time_s; double v_max; double w_max; double wheel_v_max; double accel_max; double ang_accel_max;
  double track_width; double filter_ratio; } rhc_config;
typedef struct { double t_s; double pose[3]; double pose_age_s; double delay_s; double hidden_delay_s;
  double known_from_s; double before_v; double before_w; const rhc_move *moves; int n_moves;
  double prev_v; double prev_w; } rhc_input;
typedef struct { double v; double w; int n_plan; int status; int iterations; int fallback; int guarded;
  double error[3]; double ref_pose[3]; double e_pred[3]; double plan[%(horizon)d][2]; } rhc_output;
int rhc_init(const rhc_config *config);
void rhc_reset(void);
int rhc_step(const rhc_input *input, rhc_output *output);
const char *rhc_status_text(void);
double rhc_nearest_time(double x, double y, double around_s, double window_s);
int timeline_step(timeline *tl, rhc_input *in, rhc_output *out);
"""
INIT_ERRORS = {1: "the trajectory is not one the C step samples", 2: "a limit is not > 0",
               3: "the sample time is not > 0"}


class CompiledStepError(ValueError):
    """The compiled step cannot serve this run; the message is one line."""


class StepLibrary:
    """One loaded copy of a built librhc_step.so for horizon `horizon`."""

    def __init__(self, path: Path, horizon: int) -> None:
        path = Path(path)
        if not path.is_file():
            raise CompiledStepError(f"{path}: no compiled step here (run `rhc-hil codegen`)")
        self.path = path
        self.horizon = horizon
        self.ffi = FFI()
        self.ffi.cdef((TIMELINE_CDEF + STEP_CDEF) % {"horizon": horizon, "moves": MOVES_MAX})
        handle, private = tempfile.mkstemp(prefix="rhc_step-", suffix=".so")
        os.close(handle)
        try:
            shutil.copyfile(path, private)
            self.lib = self.ffi.dlopen(private)
        finally:
            os.unlink(private)  # the loaded copy stays mapped; nothing is left on disk


def trajectory_config(trajectory: Trajectory) -> tuple[int, int, float, float, float, float]:
    """(kind, reverse, line_vx, line_vy, offset_x, offset_y) of a path the C step samples."""
    offset_x = offset_y = 0.0
    inner = trajectory
    while isinstance(inner, Shifted):
        offset_x, offset_y = offset_x + inner.dx, offset_y + inner.dy
        inner = inner.inner
    kind = TRAJECTORY_KINDS.get(type(inner))
    if kind is None:
        raise TrajectoryError(f"the compiled step samples eight, circle and line only, not {inner.name!r}: "
                              "use --solver osqp for this path")
    vx, vy = (inner.vx, inner.vy) if isinstance(inner, Line) else (0.0, 0.0)
    return kind, int(trajectory.reverse), vx, vy, offset_x, offset_y


def check_compiled_mode(mode: str) -> None:
    """A one-line error for a mode the C step does not run."""
    if mode not in COMPILED_MODES:
        raise CompiledStepError(f"the compiled step runs the {' and '.join(COMPILED_MODES)} modes, not {mode!r}: "
                                "use --solver osqp")


def step_config(controller: RecedingHorizonController) -> dict[str, float]:
    """The C step's run-time configuration (rhc_config, in its field order) for a controller."""
    kind, reverse, vx, vy, dx, dy = trajectory_config(controller.trajectory)
    lim = controller.limits
    return {"trajectory": kind, "reverse": reverse, "line_vx": vx, "line_vy": vy, "offset_x": dx, "offset_y": dy,
            "sample_time_s": controller.ts, "v_max": lim.v_max, "w_max": lim.w_max, "wheel_v_max": lim.wheel_v_max,
            "accel_max": lim.accel_max, "ang_accel_max": lim.ang_accel_max, "track_width": lim.track_width,
            "filter_ratio": controller.filter_ratio}


class MirroredHistory(CommandHistory):
    """A `CommandHistory` whose every move is also kept on a C timeline (timeline.h), for the
    compiled step: recorded, retimed, doubted and cleared alike. The C copy forgets in the
    step (`timeline_step`), by the same rule; this one when the step trims it."""

    def __init__(self, lib, timeline) -> None:
        self._lib, self._timeline = lib, timeline
        lib.timeline_init(timeline)
        super().__init__()

    @property
    def reports_expected(self) -> bool:
        """A move recorded waits for the drive's report (over CAN); else it is taken as acted."""
        return bool(self._timeline.reports_expected)

    @reports_expected.setter
    def reports_expected(self, value: bool) -> None:
        self._timeline.reports_expected = int(value)

    @property
    def retain_s(self) -> float:
        """How long after it was superseded a move is kept for replays, in both copies."""
        return self._timeline.retain_s

    @retain_s.setter
    def retain_s(self, value: float) -> None:
        self._timeline.retain_s = value

    def record(self, act_at: float, v: float, w: float) -> None:
        """A move acting from `act_at`, in both copies."""
        super().record(act_at, v, w)
        self._lib.timeline_record(self._timeline, act_at, v, w)

    def record_plan(self, first_at: float, ts: float, later_moves, plan) -> None:
        """The moves after a plan's first, one `ts` apart from `first_at`: `later_moves` here,
        and the same moves from `plan` (the C step's output, first move included) in C."""
        record = super().record
        for j, (v, w) in enumerate(later_moves, start=1):
            record(first_at + j * ts, v, w)
        self._lib.timeline_record_plan(self._timeline, first_at, ts, plan, len(later_moves) + 1)

    def retime(self, planned: float, actual: float) -> bool:
        """`CommandHistory.retime` in both copies; whether this one held the move."""
        self._lib.timeline_retime(self._timeline, planned, actual)
        return super().retime(planned, actual)

    def clear(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget every move in both copies (`CommandHistory.clear`)."""
        super().clear(initial)
        timeline = self._timeline
        self._lib.timeline_clear(timeline)
        timeline.before_v, timeline.before_w = initial

    def doubt(self, until: float) -> None:
        """`CommandHistory.doubt`, in both copies."""
        super().doubt(until)
        self._timeline.known_from_s = self.known_from


class CompiledRhc(RecedingHorizonController):
    """The robust (or predictor) RHC with its step in generated C: the same law, compiled."""

    solver = "codegen"

    def __init__(self, params, trajectory: Trajectory, library: StepLibrary, mode: str = "robust") -> None:
        check_compiled_mode(mode)
        if library.horizon != params.rhc.horizon:
            raise CompiledStepError(f"{library.path}: generated for h = {library.horizon}, the run has "
                                    f"h = {params.rhc.horizon}")
        super().__init__(params, trajectory, mode)
        self.library = library
        ffi, lib = library.ffi, library.lib
        self._lib = lib
        config = ffi.new("rhc_config *")
        for name, value in step_config(self).items():
            setattr(config, name, value)
        code = lib.rhc_init(config)
        if code:
            raise CompiledStepError(f"the compiled step refused its configuration: {INIT_ERRORS.get(code, code)}")
        self._timeline = ffi.new("timeline *")
        retain_s = self.history.retain_s
        self.history = MirroredHistory(lib, self._timeline)
        self.history.retain_s = retain_s
        self._input = ffi.new("rhc_input *")
        self._output = ffi.new("rhc_output *")
        self._output_plan = self._output.plan  # the C step's plan, read in place
        # the structs' fields as arrays: one slice write in, one slice read out, per step
        self._input_doubles = np.frombuffer(ffi.buffer(self._input), dtype=np.float64)
        self._output_doubles = np.frombuffer(ffi.buffer(self._output), dtype=np.float64)
        self._output_ints = np.frombuffer(ffi.buffer(self._output), dtype=np.int32)
        self._scalars_end = ffi.offsetof("rhc_input", "known_from_s") // 8  # t_s .. hidden_delay_s
        self._prev_at = ffi.offsetof("rhc_input", "prev_v") // 8
        self._ints_at = ffi.offsetof("rhc_output", "n_plan") // 4  # n_plan, status, iterations, fallback, guarded
        self._vectors_at = ffi.offsetof("rhc_output", "error") // 8  # error, ref_pose, e_pred: 9 doubles
        self._plan_at = ffi.offsetof("rhc_output", "plan") // 8
        self._status_texts: dict[int, str] = {}
        self._replayed_from = -math.inf  # the instant the last step's replays started from
        self._last_result: StepResult | None = None  # the result the C step's output holds

    def reset(self) -> None:
        """Forget the past commands, the last plan and the C step's filter."""
        super().reset()
        self._lib.rhc_reset()

    def _guarded(self, t: float, pose: tuple[float, float, float]) -> StepResult:
        """The whole step in C, its guards included: the command for time t and the plan after it."""
        self._keep_for_identification(t, pose)
        doubles, prev_at = self._input_doubles, self._prev_at
        doubles[:self._scalars_end] = (t, pose[0], pose[1], pose[2], self.pose_age, self.delay, self.hidden_delta_s)
        doubles[prev_at:prev_at + 2] = self.prev_command
        out = self._output
        self._lib.timeline_step(self._timeline, self._input, out)
        n_plan, status, iterations, fallback, guarded = self._output_ints[self._ints_at:self._ints_at + 5].tolist()
        if fallback:
            self.solver_failures += 1
        elif status != SOLVED:
            self.count_capped(t)
        output = self._output_doubles
        v, w = output[:2].tolist()
        vectors = output[self._vectors_at:self._vectors_at + 9].copy()
        plan_at = self._plan_at
        later_moves = output[plan_at + 2:plan_at + 2 * n_plan].reshape(-1, 2).tolist()
        result = self._last_result = StepResult(
            v=v, w=w, error=vectors[:3], ref_pose=vectors[3:6], status=self._status_text(status),
            fallback=FALLBACKS[fallback], iterations=iterations,
            solve_time_s=None,  # one C call: the step's time holds the QP's
            guarded=bool(guarded), later_moves=later_moves, extra={"e_pred": vectors[6:]})
        return result

    def record_later_moves(self, t: float, result: StepResult) -> None:
        """`TrackingController.record_later_moves`; the C copy takes the plan from the C step's
        output, in one call, when `result` is the last step's."""
        if result is self._last_result:
            self.history.record_plan(t + self.delay, self.ts, result.later_moves, self._output_plan)
        else:
            super().record_later_moves(t, result)

    def _keep_for_identification(self, t: float, pose) -> None:
        """What the Python step does to its timeline before it predicts: forget the moves no
        replay needs any longer (the C copy forgets in the step, by the same rule), and keep
        the pose for the hidden-delay estimate."""
        if self.delay == 0.0 and self.pose_age == 0.0:
            return
        measured_at = self.measured_at(t)
        starts_at = measured_at - self.hidden_delta_s
        self.history.forget_before(min(self._replayed_from, starts_at))
        self._replayed_from = starts_at
        self.defer_identification(measured_at, pose)

    def _status_text(self, status: int) -> str:
        text = self._status_texts.get(status)
        if text is None:
            text = self._status_texts[status] = self.library.ffi.string(self._lib.rhc_status_text()).decode()
        return text

