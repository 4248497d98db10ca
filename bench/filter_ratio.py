"""Why the robust filter's time constant is D: the worst tracking RMS over delay mismatch
for each ratio tau / D, offline, with the filter alone (the hidden-delay estimate off, the
case where it cannot help).

    python -m bench.filter_ratio [--duration 60] [--jobs 2] [--out DIR]

A campaign (rhc_hil.campaign) of offline runs: the robust mode with
rhc.prediction_filter_ratio = tau / D and rhc.hidden_delay_max_s = 0, at D = 0.2, 0.4,
0.56 and 0.8 s on both paths, the plant's delay D (1 + mismatch) for mismatches within
+-30 %. Writes bench/results/filter_ratio.json and its table in docs/results.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bench.docblock import marker, publish, write_block
from rhc_hil.campaign.orchestrate import run_campaign
from rhc_hil.campaign.plan import Campaign, campaign_from
from rhc_hil.campaign.results import read_rows
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "filter_ratio.json"
DOC = ROOT / "docs" / "results.md"
BEGIN, END = marker("filter_ratio", "python -m bench.filter_ratio", "bench/results/filter_ratio.json")
CAMPAIGN_DIR = ROOT / "out" / "bench" / "filter-ratio"
RATIOS = (0.6, 0.8, 1.0, 1.2, 1.5)
DELAYS_S = (0.2, 0.4, 0.56, 0.8)
MISMATCHES = (-0.3, -0.2, -0.1, 0.1, 0.2, 0.3)
PATHS = ("eight", "circle")
SPANS = (0.2, 0.3)      # the table's columns: the worst over |mismatch| <= each
LOST_M = 0.1            # an RMS past this over t >= 10 s: the track is lost (as bench.robustness)


def campaign(duration_s: float) -> Campaign:
    """One named cell per (ratio, path, D, mismatch)."""
    cells = [{"rhc.prediction_filter_ratio": ratio, "trajectory": path, "delay_s": delay_s, "delay_mismatch": mismatch}
             for ratio in RATIOS for path in PATHS for delay_s in DELAYS_S for mismatch in MISMATCHES]
    return campaign_from({"kind": "simulate", "name": "filter-ratio", "metrics": ["rms_position_error_m"],
                          "base": {"mode": "robust", "rhc.hidden_delay_max_s": 0.0, "duration_s": duration_s},
                          "cells": cells}, source="bench.filter_ratio")


def worst(rows: list[dict], ratio: float, span: float) -> dict:
    """The worst run of one ratio within |mismatch| <= span."""
    return max((r for r in rows if r["ratio"] == ratio and abs(r["mismatch"]) <= span + 1e-9),
               key=lambda r: r["rms_m"])


def doc_block(results: dict) -> str:
    """A row per ratio: the worst RMS within each span, the default's in bold."""
    def cell(row: dict) -> str:
        if row["rms_m"] > LOST_M:
            return (f"lost ({row['rms_m']:.2f} m, {row['path']} at D = {row['delay_s']:g} s, "
                    f"{row['mismatch']:+.0%})")
        return f"{row['rms_m'] * 1e3:.0f} mm"

    lines = ["| tau / D | " + " | ".join(f"worst RMS, +-{span:.0%}" for span in SPANS) + " |",
             "|---|" + "---|" * len(SPANS)]
    for ratio in RATIOS:
        cells = [f"{ratio:g}", *(cell(worst(results["rows"], ratio, span)) for span in SPANS)]
        if ratio == results["default_ratio"]:
            cells = [f"**{c}**" for c in cells]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines + ["", f"{len(results['rows'])} offline runs of {results['duration_s']:g} s, RMS over "
                                  f"t >= 10 s (`python -m bench.filter_ratio`, {results['date']})."])


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def main(argv: list[str] | None = None) -> int:
    """Run the sweep; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.filter_ratio", description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    parser.add_argument("--jobs", type=int, default=2, help="parallel workers (joblib)")
    parser.add_argument("--out", type=Path, default=CAMPAIGN_DIR, help="the campaign's folder")
    args = parser.parse_args(argv)
    planned = campaign(args.duration)
    print(f"{len(planned.runs)} offline runs of {args.duration:g} s on {args.jobs} workers, into {args.out}")
    result = run_campaign(planned, args.out, workers=args.jobs, restart=True, figures=False)
    if result.interrupted or result.failed:
        print(f"python -m bench.filter_ratio: {result.failed} runs failed"
              + (", interrupted" if result.interrupted else "") + "; nothing written", file=sys.stderr)
        return 130 if result.interrupted else 1
    rows = [{"ratio": row["rhc.prediction_filter_ratio"], "path": row["trajectory"], "delay_s": row["delay_s"],
             "mismatch": row["delay_mismatch"], "rms_m": row["rms_position_error_m"]} for row in read_rows(args.out)]
    results = {"date": time.strftime("%Y-%m-%d"), "duration_s": args.duration, "wall_time_s": result.wall_s,
               "default_ratio": load_params().rhc.prediction_filter_ratio, "rows": rows}
    print(doc_block(results))
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
