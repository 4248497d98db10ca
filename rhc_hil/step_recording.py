"""Recorded problems for the C step's `replay` check: a closed-loop run of the Python step,
with each step's inputs (as the C step takes them) and the outputs Python gave.

The file is little-endian binary: "RHCREC01", four int32 (h, steps, moves per record, 0),
the run's rhc_config as 14 doubles, then one record of doubles per step (replay.c reads it):

    reset, t, pose[3], pose_age, delay, hidden_delay, known_from, before_v, before_w,
    prev_v, prev_w, n_moves, 0, moves[moves per record][3], status, fallback, n_plan,
    plan[h][2]
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from rhc_hil.controller.compiled import FALLBACKS, MOVES_MAX, CompiledStepError, step_config
from rhc_hil.controller.rhc import RecedingHorizonController
from rhc_hil.controller.trajectory import Trajectory
from rhc_hil.params import Params
from rhc_hil.simulate import simulate

MAGIC = b"RHCREC01"
INPUT_FIELDS = 15


class RecordingRhc(RecedingHorizonController):
    """The Python robust step, keeping what the C step would be given and what it gave."""

    def __init__(self, params: Params, trajectory: Trajectory) -> None:
        super().__init__(params, trajectory, "robust")
        self.records: list[np.ndarray] = []
        self._reset_pending = False

    def reset(self) -> None:
        """Forget as the Python step does, and mark the next record as after a reset."""
        super().reset()
        self._reset_pending = True

    def step(self, t, pose, pose_age: float = 0.0):
        """The Python step, recorded."""
        self.identify()  # as step() would first: the inputs are those the step then sees
        self.pose_age = max(0.0, pose_age)
        scalars, moves = self._inputs(t, pose)
        inputs = [float(self._reset_pending), *scalars, float(len(moves)), 0.0]
        self._reset_pending = False
        result = super().step(t, pose, pose_age)
        plan = result.plan()
        outputs = [float(self.qp.last.status_val), float(FALLBACKS.index(result.fallback)), float(len(plan))]
        padded_plan = np.zeros((self.nu, 2))
        padded_plan[:len(plan)] = plan
        self.records.append((np.array(inputs), moves, np.array(outputs), padded_plan))
        return result

    def _inputs(self, t: float, pose) -> tuple[list[float], np.ndarray]:
        """The C step's inputs for the step at t: its scalar fields in rhc_input's order (t_s,
        pose, pose_age_s, delay_s, hidden_delay_s, known_from_s, before_v, before_w, prev_v,
        prev_w), and the timeline's moves as (at_s, v, w) rows. It changes nothing."""
        history = self.history
        moves = history.table()[:, :3]
        if len(moves) > MOVES_MAX:
            raise CompiledStepError(f"the timeline holds {len(moves)} moves, more than the C step takes ({MOVES_MAX})")
        return [t, *pose, self.pose_age, self.delay, self.hidden_delta_s, history.known_from, *history.before,
                *self.prev_command.tolist()], moves


def record_run(params: Params, trajectory: Trajectory, steps: int, delay_s: float) -> RecordingRhc:
    """A closed loop of `steps` steps on `trajectory`, the plant delayed by delay_s, recorded."""
    controller = RecordingRhc(params.replace("rhc", delay_s=delay_s, mode="robust"), trajectory)
    simulate(controller, trajectory.start_pose, (steps - 1) * controller.ts, delay_s)
    return controller


def write_recording(controller: RecordingRhc, path: Path) -> int:
    """Write the records to `path` in replay's format; the number of steps."""
    records = controller.records
    moves_per_record = max(len(moves) for _, moves, _, _ in records)
    config = list(step_config(controller).values())
    body = []
    for inputs, moves, outputs, plan in records:
        padded = np.zeros((moves_per_record, 3))
        padded[:len(moves)] = moves
        body.append(np.concatenate([inputs, padded.ravel(), outputs, plan.ravel()]))
    data = np.array(body, dtype="<f8")
    with Path(path).open("wb") as handle:
        handle.write(MAGIC + struct.pack("<4i", controller.h, len(records), moves_per_record, 0))
        handle.write(np.array(config, dtype="<f8").tobytes())
        handle.write(data.tobytes())
    return len(records)
