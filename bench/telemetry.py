"""Does telemetry slow the control loop? Step timing with publishing on and off, in one run.

    python -m bench.telemetry

The closed loop (eight, D = 0.56 s) runs paced on absolute deadlines as the controller
process does, at Ts = 0.01 s (the fastest supported rate), with a real Zenoh session and
a real subscriber process (`rhc-hil monitor`). Blocks of steps alternate between
publishing a controller/state sample every step and not publishing, so both see the same
machine load. Measured per step: the compute time (step + publish call) and the wake-up
lateness past the deadline. Prints a table and writes bench/results/telemetry.json.
Target: < 5 % difference.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from rhc_hil.controller.factory import make_controller
from rhc_hil.controller.report import controller_state_payload
from rhc_hil.controller.trajectory_file import make_trajectory
from rich.console import Console
from rich.table import Table

from rhc_hil.params import load_params
from rhc_hil.simulate import KinematicPlant
from rhc_hil.telemetry.publisher import Telemetry

RESULTS = Path(__file__).with_name("results") / "telemetry.json"
BLOCK, BLOCKS = 200, 12
DELAY_S = 0.56
PERIOD_S = 0.01


def main(argv: list[str] | None = None) -> int:
    """Run the interleaved blocks and report."""
    monitor = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "monitor", "--json", "--duration", "600"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    telemetry = Telemetry("bench", "controller")
    time.sleep(2.0)  # let the sessions mesh
    traj = make_trajectory("eight")
    controller = make_controller(load_params().replace("rhc", delay_s=DELAY_S), traj)
    plant = KinematicPlant(traj.start_pose)
    times = {True: [], False: []}
    lateness = {True: [], False: []}
    k = 0
    origin = time.monotonic()
    try:
        for block in range(2 * BLOCKS):
            publishing = block % 2 == 0
            for _ in range(BLOCK):
                t = k * controller.ts
                pause = origin + k * PERIOD_S - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                lateness[publishing].append(time.monotonic() - (origin + k * PERIOD_S))
                plant.advance(t)
                start = time.perf_counter()
                result = controller.step(t, plant.pose)
                if publishing:  # exactly what the controller process queues each step
                    x, y, theta = plant.pose
                    measured = (result.ref_pose[0], result.ref_pose[1], result.ref_pose[2], x, y, theta,
                                result.error, result.status, result.iterations, result.solve_time_s,
                                result.step_time_s)
                    telemetry.publish("state", controller_state_payload, time.monotonic(), False, 0, PERIOD_S,
                                      result.v, result.w, 0.0, 0.0, controller.delay, controller.d,
                                      controller.gamma, measured, 0.0, DELAY_S)
                times[publishing].append(time.perf_counter() - start)
                plant.schedule(t + DELAY_S, result.v, result.w)
                k += 1
    finally:
        telemetry.close()
        monitor.terminate()
        monitor.wait(timeout=10)
    rows = {}
    for publishing, label in ((False, "off"), (True, "on")):
        arr = np.array(times[publishing]) * 1e6
        late = np.array(lateness[publishing]) * 1e6
        rows[label] = {"steps": int(arr.size), "step_us_p50": float(np.median(arr)),
                       "step_us_p99": float(np.percentile(arr, 99)), "wake_late_us_p50": float(np.median(late)),
                       "wake_late_us_p99": float(np.percentile(late, 99))}
    diff = rows["on"]["step_us_p50"] / rows["off"]["step_us_p50"] - 1
    table = Table(title="control step with telemetry on / off (interleaved blocks, one run)")
    for col in ("telemetry", "steps", "step p50 [us]", "step p99 [us]", "wake late p50 [us]", "wake late p99 [us]"):
        table.add_column(col, justify="right")
    for label, row in rows.items():
        table.add_row(label, str(row["steps"]), f"{row['step_us_p50']:.1f}", f"{row['step_us_p99']:.1f}",
                      f"{row['wake_late_us_p50']:.1f}", f"{row['wake_late_us_p99']:.1f}")
    console = Console()
    console.print(table)
    console.print(f"median difference: {diff * 100:+.1f} % (target < 5 %); published {telemetry.published}, "
                  f"dropped {telemetry.dropped}")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"rows": rows, "median_difference": diff, "published": telemetry.published,
                                   "dropped": telemetry.dropped}, indent=2) + "\n")
    console.print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
