"""The robustness map: tracking RMS against delay mismatch and D, for every mode, offline.

    python -m bench.robustness [--duration 60] [--jobs 2] [--out DIR] [--results FILE] [--figure FILE]

A campaign (rhc_hil.campaign) of offline runs, one named cell per (mode, path, D, mismatch):
the plant delays every input by D (1 + mismatch) while the controller plans for D. RMS
and max of the position error over t >= 10 s (the simulator's settling time), and over the
whole run. `robust (filter only)` is the robust mode with the hidden-delay estimate off
(rhc.hidden_delay_max_s = 0): what the prediction-error filter alone holds. Runs on joblib
workers into --out (out/bench/robustness: every run's log.csv, results.csv), prints the
D = 0.56 s table per path, writes bench/results/robustness.json and the figure
docs/figures/robustness.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from rhc_hil.campaign.orchestrate import run_campaign
from rhc_hil.campaign.plan import Campaign, campaign_from
from rhc_hil.campaign.results import read_rows
from rhc_hil.simulate import SETTLE_TIME_S

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).with_name("results") / "robustness.json"
FIGURE = ROOT / "docs" / "figures" / "robustness.png"
CAMPAIGN_DIR = ROOT / "out" / "bench" / "robustness"
METRICS = ("rms_position_error_m", "max_position_error_m", "max_position_error_whole_run_m", "solver_failures",
           "constraint_violations", "step_time_us_p50")
MISMATCHES = (-0.5, -0.3, -0.2, -0.1, -0.05, 0.0, 0.05, 0.1, 0.2, 0.3, 0.5)
DELAYS_S = (0.0, 0.1, 0.2, 0.4, 0.56, 0.8)
PATHS = ("eight", "circle")
VARIANTS = {  # name -> (mode, [rhc] overrides)
    "robust": ("robust", {}),
    "robust (filter only)": ("robust", {"hidden_delay_max_s": 0.0}),
    "predictor": ("predictor", {}),
    "paper": ("paper", {}),
    "none": ("none", {}),
    "kanayama": ("kanayama", {}),
    "nonlinear": ("nonlinear", {}),
}
LOST_M = 0.1  # an RMS past this over t >= 10 s: the track is lost, not followed badly


def campaign(duration_s: float) -> Campaign:
    """The map as a campaign: one named cell per (variant, path, D, mismatch); at D = 0 a
    mismatch is no mismatch, so that cell is run once."""
    cells = []
    for mode, overrides in VARIANTS.values():
        for path in PATHS:
            for delay_s in DELAYS_S:
                for mismatch in (MISMATCHES if delay_s > 0 else (0.0,)):
                    cells.append({"mode": mode, **{f"rhc.{k}": v for k, v in overrides.items()}, "trajectory": path,
                                  "delay_s": delay_s, "delay_mismatch": mismatch})
    return campaign_from({"kind": "simulate", "name": "robustness", "metrics": list(METRICS),
                          "base": {"duration_s": duration_s}, "cells": cells}, source="bench.robustness")


def variant_of(row: dict) -> str:
    """The variant a campaign row ran (its mode, and the filter-only override)."""
    overrides = {"hidden_delay_max_s": row["rhc.hidden_delay_max_s"]} if row["rhc.hidden_delay_max_s"] is not None \
        else {}
    return next(name for name, held in VARIANTS.items() if held == (row["mode"], overrides))


def map_row(row: dict) -> dict:
    """A campaign row as the map's row."""
    return {"variant": variant_of(row), "mode": row["mode"], "path": row["trajectory"], "delay_s": row["delay_s"],
            "mismatch": row["delay_mismatch"], "plant_delay_s": row["delay_s"] * (1.0 + row["delay_mismatch"]),
            "rms_m": row["rms_position_error_m"], "max_m": row["max_position_error_m"],
            "max_whole_run_m": row["max_position_error_whole_run_m"],
            "solver_failures": int(row["solver_failures"]), "constraint_violations": int(row["constraint_violations"]),
            "step_time_us_p50": row["step_time_us_p50"]}


def cell_text(row: dict) -> str:
    """mm to two figures, or the RMS in m and "lost" past LOST_M."""
    rms = row["rms_m"]
    if not math.isfinite(rms) or rms > LOST_M:
        return f"{rms:.2f} m, lost"
    return f"{rms * 1e3:.2f}" if rms < 0.01 else f"{rms * 1e3:.1f}"


def table(rows: list[dict], path: str, delay_s: float) -> Table:
    """The RMS (mm) of each variant against mismatch at one D, on one path."""
    out = Table(title=f"{path}, D = {delay_s} s: RMS over t >= 10 s, mm (plant delay = D (1 + mismatch))")
    out.add_column("mode")
    for m in MISMATCHES:
        out.add_column(f"{m:+.0%}", justify="right")
    for variant in VARIANTS:
        by = {r["mismatch"]: r for r in rows if (r["variant"], r["path"], r["delay_s"]) == (variant, path, delay_s)}
        out.add_row(variant, *[cell_text(by[m]) if m in by else "" for m in MISMATCHES])
    return out


def markdown(rows: list[dict], path: str, delay_s: float) -> str:
    """The same table in Markdown, for docs/guide.md."""
    lines = ["| mode | " + " | ".join(f"{m:+.0%}" for m in MISMATCHES) + " |",
             "|---|" + "---|" * len(MISMATCHES)]
    for variant in VARIANTS:
        by = {r["mismatch"]: r for r in rows if (r["variant"], r["path"], r["delay_s"]) == (variant, path, delay_s)}
        lines.append(f"| {variant} | " + " | ".join(cell_text(by[m]) if m in by else "" for m in MISMATCHES) + " |")
    return "\n".join(lines)


def figure(rows: list[dict], out: Path) -> None:
    """One heat map per variant and path: log10 RMS over (mismatch, D), lost cells hatched."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(len(PATHS), len(VARIANTS), figsize=(3.0 * len(VARIANTS), 3.2 * len(PATHS)),
                             sharex=True, sharey=True, constrained_layout=True)
    norm = LogNorm(vmin=1e-4, vmax=1.0)
    image = None
    for i, path in enumerate(PATHS):
        for j, variant in enumerate(VARIANTS):
            ax = axes[i, j]
            grid = np.full((len(DELAYS_S), len(MISMATCHES)), np.nan)
            for r in rows:
                if (r["variant"], r["path"]) != (variant, path):
                    continue
                di = DELAYS_S.index(r["delay_s"])
                if r["delay_s"] == 0.0:
                    grid[di, :] = r["rms_m"]
                else:
                    grid[di, MISMATCHES.index(r["mismatch"])] = r["rms_m"]
            shown = np.clip(np.nan_to_num(grid, nan=1.0), 1e-4, 1.0)
            image = ax.imshow(shown, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            for di in range(len(DELAYS_S)):
                for mi in range(len(MISMATCHES)):
                    if not grid[di, mi] <= LOST_M:
                        ax.text(mi, di, "x", ha="center", va="center", color="white", fontsize=8)
            ax.set_title(f"{variant}\n{path}", fontsize=9)
            ax.set_xticks(range(len(MISMATCHES)), [f"{m:+.0%}" for m in MISMATCHES], rotation=90, fontsize=7)
            ax.set_yticks(range(len(DELAYS_S)), [f"{d:g}" for d in DELAYS_S], fontsize=7)
            if j == 0:
                ax.set_ylabel("D, s")
            if i == len(PATHS) - 1:
                ax.set_xlabel("plant delay vs D")
    fig.colorbar(image, ax=axes, shrink=0.8, label="RMS position error over t >= 10 s, m (x: lost)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run the map, print the tables, write the JSON and the figure."""
    parser = argparse.ArgumentParser(prog="python -m bench.robustness", description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per cell")
    parser.add_argument("--jobs", type=int, default=2, help="parallel workers (joblib)")
    parser.add_argument("--out", type=Path, default=CAMPAIGN_DIR, help="the campaign's folder (its runs and tables)")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--figure", type=Path, default=FIGURE)
    args = parser.parse_args(argv)
    console = Console()
    planned = campaign(args.duration)
    console.print(f"{len(planned.runs)} offline runs of {args.duration:g} s on {args.jobs} workers, into {args.out}")
    result = run_campaign(planned, args.out, workers=args.jobs, restart=True, figures=False)
    if result.interrupted:
        console.print("interrupted: nothing written")
        return 130
    with (args.out / "results.csv").open() as handle:
        failed = [r for r in csv.DictReader(handle) if r["status"] != "done"]
    if failed:
        console.print(f"{len(failed)} runs failed, e.g. {failed[0]['id']}: {failed[0]['error']}")
        return 1
    rows = [map_row(row) for row in read_rows(args.out)]
    for path in PATHS:
        console.print(table(rows, path, 0.56))
    args.results.parent.mkdir(parents=True, exist_ok=True)
    args.results.write_text(json.dumps({"duration_s": args.duration, "wall_time_s": result.wall_s, "jobs": args.jobs,
                                        "lost_rms_m": LOST_M, "settle_time_s": SETTLE_TIME_S, "rows": rows},
                                       indent=1) + "\n")
    figure(rows, args.figure)
    console.print(f"wrote {args.results} and {args.figure} ({result.wall_s:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
