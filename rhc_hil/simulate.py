"""The offline closed loop: a controller against a plant with an exact pure input delay.

The plant is the unicycle of Eq. 7 integrated exactly between events, with each command
acting from its send time plus the plant delay (not rounded to Ts). Optionally the plant
is the wheel dynamics of Eq. 10 (firmware_sim.dynamics) at 1 kHz. It is deterministic.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rhc_hil.controller.base import TrackingController, timed_step
from rhc_hil.controller.kinematics import integrate_unicycle, wheel_speeds
from rhc_hil.controller.limits import violations
from rhc_hil.firmware_sim.dynamics import DifferentialDrive
from rhc_hil.params import Params

LOG_COLUMNS = ("t", "x", "y", "theta", "x_ref", "y_ref", "theta_ref", "e1", "e2", "e3", "v", "w",
               "wheel_left", "wheel_right", "torque_left", "torque_right", "qp_iterations",
               "solve_time_us", "step_time_us", "fallback")
SETTLE_TIME_S = 10.0  # summary errors are over t >= this: past the start-up transient
DYNAMICS_DT = 1e-3    # s, integration step of the wheel-dynamics plant


class KinematicPlant:
    """Exact unicycle with a queue of delayed commands."""

    def __init__(self, pose: tuple[float, float, float]) -> None:
        self.x, self.y, self.theta = pose
        self.t = 0.0
        self.v = self.w = 0.0
        self.queue: deque[tuple[float, float, float]] = deque()

    def schedule(self, t_apply: float, v: float, w: float) -> None:
        """Apply (v, w) from t_apply on."""
        self.queue.append((t_apply, v, w))

    def advance(self, t_end: float) -> None:
        """Integrate to t_end, switching commands exactly at their apply times."""
        while self.queue and self.queue[0][0] <= t_end:
            t_apply, v, w = self.queue.popleft()
            if t_apply > self.t:
                self._integrate(t_apply - self.t)
                self.t = t_apply
            self._apply(v, w)
        if t_end > self.t:
            self._integrate(t_end - self.t)
            self.t = t_end

    def _integrate(self, dt: float) -> None:
        self.x, self.y, self.theta = integrate_unicycle(self.x, self.y, self.theta, self.v, self.w, dt)

    def _apply(self, v: float, w: float) -> None:
        self.v, self.w = v, w

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, theta)."""
        return self.x, self.y, self.theta


class DynamicPlant(KinematicPlant):
    """Eq. 10 wheel dynamics with PI speed loops, integrated in 1 ms steps."""

    def __init__(self, pose: tuple[float, float, float], params: Params) -> None:
        super().__init__(pose)
        self.drive = DifferentialDrive(params, pose)

    def _integrate(self, dt: float) -> None:
        while dt > 1e-12:
            step = min(DYNAMICS_DT, dt)
            self.drive.step(step)
            dt -= step
        self.x, self.y, self.theta = self.drive.pose
        self.v, self.w = self.drive.v, self.drive.w

    def _apply(self, v: float, w: float) -> None:
        self.drive.set_body_targets(v, w)


@dataclass
class SimResult:
    """Log rows and the summary of one run."""

    rows: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def column(self, name: str) -> np.ndarray:
        """One log column as an array."""
        return np.array([row[name] for row in self.rows], dtype=float)


def simulate(controller: TrackingController, start: tuple[float, float, float], duration: float,
             plant_delay: float, wheel_dynamics: bool = False) -> SimResult:
    """Run the closed loop for `duration` seconds with the plant delaying inputs by plant_delay."""
    params = controller.params
    ts = controller.ts
    plant: KinematicPlant = DynamicPlant(start, params) if wheel_dynamics else KinematicPlant(start)
    robot = params.robot
    result = SimResult()
    prev = (0.0, 0.0)
    applied_prev = (0.0, 0.0)
    violation_count = 0
    steps = int(round(duration / ts))
    for k in range(steps + 1):
        t = k * ts
        plant.advance(t)
        pose = plant.pose
        step = timed_step(controller, t, pose, 0.0, time.perf_counter)
        plant.schedule(t + plant_delay, step.v, step.w)
        controller.identify()
        violation_count += bool(violations(step.v, step.w, prev[0], prev[1], ts, controller.limits))
        prev = (step.v, step.w)
        if wheel_dynamics:
            torque_left, torque_right = plant.drive.torque_left, plant.drive.torque_right
        else:
            # Eq. 10 with the robot of Eq. 8 for the velocity change applied over the last step:
            # tau_r + tau_l = r m dv/dt, tau_r - tau_l = (2 r I / L) dw/dt.
            dv, dw = (plant.v - applied_prev[0]) / ts, (plant.w - applied_prev[1]) / ts
            total = robot.wheel_radius_m * robot.mass_kg * dv
            diff = 2 * robot.wheel_radius_m * robot.inertia_kg_m2 / robot.track_width_m * dw
            torque_left, torque_right = 0.5 * (total - diff), 0.5 * (total + diff)
        applied_prev = (plant.v, plant.w)
        wheel_left, wheel_right = wheel_speeds(step.v, step.w, robot.track_width_m, robot.wheel_radius_m)
        result.rows.append({
            "t": t, "x": pose[0], "y": pose[1], "theta": pose[2],
            "x_ref": step.ref_pose[0], "y_ref": step.ref_pose[1], "theta_ref": step.ref_pose[2],
            "e1": step.error[0], "e2": step.error[1], "e3": step.error[2], "v": step.v, "w": step.w,
            "wheel_left": wheel_left, "wheel_right": wheel_right,
            "torque_left": torque_left, "torque_right": torque_right,
            "qp_iterations": step.iterations, "solve_time_us": step.solve_time_s * 1e6,
            "step_time_us": step.step_time_s * 1e6, "fallback": step.fallback,
        })
    result.summary = summarise(result, controller, violation_count, plant_delay)
    return result


def position_errors(result: SimResult) -> tuple[np.ndarray, np.ndarray]:
    """(t, |p - p_ref|) for every logged step."""
    t = result.column("t")
    err = np.hypot(result.column("x") - result.column("x_ref"), result.column("y") - result.column("y_ref"))
    return t, err


def tracking_stats(t: np.ndarray, err: np.ndarray, since: float) -> tuple[float, float]:
    """(RMS, max) of the position error over t >= since; NaN where there are no samples."""
    mask = t >= since
    if not mask.any():
        return math.nan, math.nan
    return float(np.sqrt(np.mean(err[mask] ** 2))), float(np.max(err[mask]))


def summarise(result: SimResult, controller: TrackingController, violation_count: int,
              plant_delay: float) -> dict:
    """The summary.json fields of a run."""
    t, err = position_errors(result)
    rms, worst = tracking_stats(t, err, SETTLE_TIME_S)
    step_us = result.column("step_time_us")
    return {
        "mode": controller.mode,
        "trajectory": controller.trajectory.name,
        "controller_delay_s": controller.delay,
        "plant_delay_s": plant_delay,
        "sample_time_s": controller.ts,
        "horizon": controller.params.rhc.horizon,
        "duration_s": float(t[-1]) if t.size else 0.0,
        "rms_position_error_m": rms,
        "max_position_error_m": worst,
        "max_position_error_whole_run_m": float(np.max(err)) if err.size else math.nan,
        "constraint_violations": violation_count,
        "solver_failures": controller.solver_failures,
        "capped_solves": controller.capped_solves,
        "capped_last_t_s": controller.capped_last_t_s,
        "guard_activations": controller.guard_activations,
        **controller.hidden_delay_summary(),
        "step_time_us_p50": float(np.percentile(step_us, 50)),
        "step_time_us_p99": float(np.percentile(step_us, 99)),
    }


def write_outputs(result: SimResult, out_dir: Path, title: str = "", figures: bool = True) -> None:
    """Write log.csv, summary.json and (with `figures`) the figures into out_dir."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_log(result.rows, out_dir / "log.csv")
    (out_dir / "summary.json").write_text(json.dumps(result.summary, indent=2) + "\n")
    if not figures:
        return
    from .figures import plot_run

    plot_run(result.rows, out_dir, title or f"{result.summary.get('trajectory')} / {result.summary.get('mode')}")


def write_log(rows: list[dict], path: Path) -> None:
    """One CSV row per control step, columns LOG_COLUMNS first."""
    columns = list(LOG_COLUMNS) + [c for c in (rows[0].keys() if rows else []) if c not in LOG_COLUMNS]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})
