"""`rhc-hil paper`: rerun every scenario of the paper's Section 5 and tabulate them.

Both trajectories, time-free (D = 0) and time-delayed (D = 0.56 s), in every mode. The
literal `paper` mode is run twice at D = 0.56 s (docs/control-law.md): against a plant whose
delay is the true D, and against one delayed only by gamma, which is what applying the
QP's moves at once (Figs. 4-5) amounts to.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.progress import Progress

from rhc_hil.controller.error_model import split_delay
from rhc_hil.controller.factory import make_controller
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.params import MODES, Params

from .simulate import position_errors, simulate, write_outputs

PAPER_DELAY_S = 0.56
DURATION_S = 60.0
SETTLED_BELOW_M = 0.01  # "close to zero" (Section 5.3): 1 cm


@dataclass(frozen=True)
class Scenario:
    """One row of the results table."""

    trajectory: str
    delay: float
    mode: str
    plant_delay: float

    @property
    def slug(self) -> str:
        """A folder name for the scenario's figures."""
        return f"{self.trajectory}_D{self.delay:.2f}_{self.mode}_plant{self.plant_delay:.2f}"


def scenarios(ts: float) -> list[Scenario]:
    """Every scenario of Section 5, plus the paper mode against a gamma-only plant."""
    rows = []
    for trajectory in ("eight", "circle"):
        for delay in (0.0, PAPER_DELAY_S):
            for mode in MODES:
                rows.append(Scenario(trajectory, delay, mode, delay))
                if mode == "paper" and delay > 0:
                    rows.append(Scenario(trajectory, delay, mode, split_delay(delay, ts)[1]))
    return rows


def settle_time(t: np.ndarray, err: np.ndarray, bound: float) -> float:
    """First time after which the position error stays below bound (inf if never)."""
    above = np.nonzero(err >= bound)[0]
    if above.size == 0:
        return 0.0
    if above[-1] == err.size - 1:
        return math.inf
    return float(t[above[-1] + 1])


def run_paper(params: Params, out_dir: Path, figures: bool = True) -> list[dict]:
    """Run all scenarios, write results.md, results.json and one figure folder each."""
    out_dir.mkdir(parents=True, exist_ok=True)
    table = []
    todo = scenarios(params.rhc.sample_time_s)
    with Progress(transient=True) as progress:
        task = progress.add_task("paper scenarios", total=len(todo))
        for sc in todo:
            trajectory = make_trajectory(sc.trajectory)
            controller = make_controller(params.replace("rhc", delay_s=sc.delay), trajectory, sc.mode)
            result = simulate(controller, trajectory.start_pose, DURATION_S, sc.plant_delay)
            t, err = position_errors(result)
            row = dict(result.summary)
            row["settle_time_1cm_s"] = settle_time(t, err, SETTLED_BELOW_M)
            row["scenario"] = sc.slug
            table.append(row)
            if figures:
                write_outputs(result, out_dir / sc.slug,
                              title=f"{sc.trajectory} D={sc.delay:g} {sc.mode} (plant {sc.plant_delay:g})")
            progress.advance(task)
    (out_dir / "results.json").write_text(json.dumps(table, indent=2) + "\n")
    (out_dir / "results.md").write_text(results_markdown(table))
    return table


def results_markdown(table: list[dict]) -> str:
    """The results table in markdown."""
    lines = [
        "# Paper scenarios (Section 5): 60 s, Ts = 0.1 s, h = 4",
        "",
        "Errors are position errors over t >= 10 s. `settle` is when the error stays below 1 cm.",
        "",
        "| trajectory | D [s] | mode | plant delay [s] | RMS [mm] | max [mm] | settle [s] |"
        " solver failures | violations | step p50 [us] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in table:
        settle = row["settle_time_1cm_s"]
        lines.append(
            f"| {row['trajectory']} | {row['controller_delay_s']:.2f} | {row['mode']} | {row['plant_delay_s']:.2f} "
            f"| {row['rms_position_error_m'] * 1e3:.2f} | {row['max_position_error_m'] * 1e3:.2f} "
            f"| {'never' if math.isinf(settle) else f'{settle:.1f}'} | {row['solver_failures']} "
            f"| {row['constraint_violations']} | {row['step_time_us_p50']:.0f} |")
    return "\n".join(lines) + "\n"
