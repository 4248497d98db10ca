"""The injection matrix: actuation delay D injected at the firmware and at the gateway, and
the link's impairments combined.

    python -m bench.injection [--duration 25] [--modes robust,predictor] [--delays 0,0.1,0.3,0.56,0.8]
    python -m bench.injection --combined-only [--runs 3] [--expect "rms<=5mm,max<=1cm,trips==0"]

For each place, D and mode it runs `rhc-hil run` (firmware and controller as separate
processes over the fallback bus) and records the controller's latency estimate, the
tracking error and the timing counters. One run steps D from 0.1 s to 0.5 s mid-run and
measures how long the estimate takes to follow. Then every combination of impairments in
rhc_hil.campaign.injection.IMPAIRMENTS, on a 0.3 s / 0.01 s link, runs --runs times with the
--expect verdict. Prints tables and writes bench/results/injection.json (or --results).
tests/test_injection.py runs a subset with the same functions.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from bench.docblock import Block, marker
from rhc_hil.campaign.injection import IMPAIRMENTS, LINK, case_row, run_case, run_step

RESULTS = Path(__file__).with_name("results") / "injection.json"
COMBINED_RESULTS = RESULTS.with_name("injection-combined.json")
DOC = Path(__file__).resolve().parents[1] / "docs" / "operations.md"
LOST_M = 0.5  # a run whose max error over its last 10 s exceeds this has left the track
MATRIX_MODES = ("predictor", "paper", "none", "kanayama", "nonlinear")
DELAYS_S = (0.0, 0.1, 0.3, 0.56, 0.8)
PLACES = ("firmware", "gateway")
# What a combined cell must read: the single-run figures stay within these on a lossy link
COMBINED_EXPECT = "rms<=5mm,max<=1cm,trips==0"
COMBINED_DURATION_S = 30.0


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def matrix_cell(row: dict) -> str:
    """One cell of the matrix: RMS / max over the last 10 s in mm; the RMS in m where the robot
    never settles (1 cm or more), and "lost" where it has left the track."""
    rms, worst = row["rms_last10s_m"], row["max_last10s_m"]
    if rms < 0.01:
        return f"{rms * 1e3:.1f} / {worst * 1e3:.0f}"
    return f"{rms:.2f} m" + (", lost" if worst > LOST_M else "")


def matrix_block(results: dict) -> str:
    """The matrix as docs/operations.md shows it: a table per place, a row per mode."""
    rows, out = results["rows"], []
    delays = sorted({r["delay_s"] for r in rows})
    for place in PLACES:
        here = [r for r in rows if r["place"] == place]
        if not here:
            continue
        errors = [r["estimate_error_ms"] for r in here if r["estimate_error_ms"] is not None]
        out += [f"D injected at the {place} (latency measured minus D, all modes: {min(errors):+.1f} to "
                f"{max(errors):+.1f} ms):", "", "| mode | " + " | ".join(f"D = {d:g} s" for d in delays) + " |",
                "|---|" + "---|" * len(delays)]
        for mode in (m for m in MATRIX_MODES if any(r["mode"] == m for r in here)):
            cells = {r["delay_s"]: matrix_cell(r) for r in here if r["mode"] == mode}
            out.append(f"| {mode} | " + " | ".join(cells.get(d, "-") for d in delays) + " |")
        out.append("")
    return "\n".join(out)


def _span_mm(values: list[float]) -> str:
    return f"{min(values) * 1e3:.2f}-{max(values) * 1e3:.2f} mm"


def combined_block(results: dict) -> str:
    """The combined impairments as docs/operations.md shows them: a row per combination."""
    rows = results["combined"]
    lines = [f"| impairments (`rhc-hil inject` options) | RMS, {results.get('runs', 3)} runs | max | mid-run trips | "
             "verdict |", "|---|---|---|---|---|"]
    for name in dict.fromkeys(r["impairments"] for r in rows):
        runs = [r for r in rows if r["impairments"] == name]
        met = sum(1 for r in runs if not r["missed"])
        lines.append(f"| {name}: `{IMPAIRMENTS[name]}` | {_span_mm([r['rms_m'] for r in runs])} | "
                     f"{_span_mm([r['max_m'] for r in runs])} | {sum(r['watchdog_trips_mid_run'] or 0 for r in runs)} "
                     f"| {met} of {len(runs)} met |")
    return "\n".join(lines)


BLOCKS = (Block("injection", DOC, *marker("injection", "python -m bench.injection", "bench/results/injection.json"),
                RESULTS, matrix_block),
          Block("injection_combined", DOC, *marker("injection_combined", "python -m bench.injection --combined-only",
                                                   "bench/results/injection-combined.json"),
                COMBINED_RESULTS, combined_block))


def _matrix(args, progress, task, tmp: Path) -> list[dict]:
    rows = []
    for place in args.places:
        for mode in args.modes:
            for delay in args.delays:
                progress.update(task, description=f"{place} {mode} D={delay:g}")
                summary = run_case(tmp / f"{place}-{mode}-{delay:g}", delay, place, mode, args.duration)
                rows.append(case_row(summary, delay, place, mode))
                progress.advance(task)
    return rows


def _combined(args, progress, task, tmp: Path) -> list[dict]:
    rows = []
    for name in args.impairments:
        for run in range(args.runs):
            progress.update(task, description=f"{name} run {run + 1}/{args.runs}")
            summary = run_case(tmp / f"{name}-{run}", 0.0, "firmware", duration_s=COMBINED_DURATION_S,
                               gateway=f"{LINK} {IMPAIRMENTS[name]}", expect=args.expect)
            rows.append({"impairments": name, "gateway": f"{LINK} {IMPAIRMENTS[name]}", "run": run + 1,
                         **case_row(summary, 0.0, "firmware", "robust")})
            progress.advance(task)
    return rows


def _print_matrix(console: Console, rows: list[dict], args) -> None:
    for place in args.places:
        table = Table(title=f"D injected at the {place}: RMS / max position error over the last 10 s (mm) "
                            "and latency estimate error (ms)")
        table.add_column("mode")
        for delay in args.delays:
            table.add_column(f"D = {delay:g} s", justify="right")
        for mode in args.modes:
            cells = []
            for delay in args.delays:
                r = next(r for r in rows if (r["place"], r["mode"], r["delay_s"]) == (place, mode, delay))
                cells.append(f"{r['rms_last10s_m'] * 1e3:.1f} / {r['max_last10s_m'] * 1e3:.0f} "
                             f"({_fmt(r['estimate_error_ms'], '+.1f')})")
            table.add_row(mode, *cells)
        console.print(table)


def _print_combined(console: Console, rows: list[dict], expect: str) -> None:
    table = Table(title=f"Combined impairments on a {LINK} link, eight, t >= 10 s of {COMBINED_DURATION_S:g} s "
                        f"(verdict: {expect})")
    for heading in ("impairments", "run", "RMS (mm)", "max (mm)", "mid-run trips", "host gap max (ms)", "verdict"):
        table.add_column(heading, justify="left" if heading in ("impairments", "verdict") else "right")
    for r in rows:
        table.add_row(r["impairments"], str(r["run"]), f"{r['rms_m'] * 1e3:.2f}", f"{r['max_m'] * 1e3:.2f}",
                      str(r["watchdog_trips_mid_run"]), _fmt(r["host_gap_max_s"] and r["host_gap_max_s"] * 1e3, ".0f"),
                      "; ".join(r["missed"]) or "met")
    console.print(table)


def main(argv: list[str] | None = None) -> int:
    """Run the matrix, the step and the combined cells; tabulate and write the JSON. Exit 1 if
    a combined cell missed its verdict."""
    parser = argparse.ArgumentParser(prog="python -m bench.injection")
    parser.add_argument("--duration", type=float, default=25.0, help="s per matrix run (errors over its last 10 s)")
    parser.add_argument("--modes", default="robust,predictor,paper,none,kanayama,nonlinear")
    parser.add_argument("--delays", default=",".join(f"{d:g}" for d in DELAYS_S))
    parser.add_argument("--places", default=",".join(PLACES))
    parser.add_argument("--no-step", action="store_true", help="skip the 0.1 -> 0.5 s step run")
    parser.add_argument("--combined-only", action="store_true", help="only the combined impairments")
    parser.add_argument("--no-combined", action="store_true", help="skip the combined impairments")
    parser.add_argument("--impairments", default=",".join(IMPAIRMENTS), help="combined cells to run")
    parser.add_argument("--runs", type=int, default=3, help="runs per combined cell")
    parser.add_argument("--expect", default=COMBINED_EXPECT, help="the verdict of each combined run")
    parser.add_argument("--results", default=str(RESULTS), help="the JSON to write")
    args = parser.parse_args(argv)
    args.modes, args.places = args.modes.split(","), args.places.split(",")
    args.delays = [float(d) for d in args.delays.split(",")]
    args.impairments = args.impairments.split(",")
    unknown = [name for name in args.impairments if name not in IMPAIRMENTS]
    if unknown or args.runs < 1:
        parser.error(f"unknown impairments {unknown}; known: {', '.join(IMPAIRMENTS)}" if unknown
                     else "--runs must be >= 1")
    matrix = not args.combined_only
    combined = not args.no_combined
    total = (len(args.modes) * len(args.places) * len(args.delays) + (not args.no_step)) * matrix \
        + len(args.impairments) * args.runs * combined
    rows, combined_rows, step, console = [], [], None, Console(width=max(140, Console().width))
    began = time.monotonic()
    with Progress(console=console, transient=True) as progress, tempfile.TemporaryDirectory() as tmp:
        task = progress.add_task("injection", total=total)
        if matrix:
            rows = _matrix(args, progress, task, Path(tmp))
            if not args.no_step:
                progress.update(task, description="step 0.1 -> 0.5 s")
                step = run_step(Path(tmp) / "step")
                progress.advance(task)
        if combined:
            combined_rows = _combined(args, progress, task, Path(tmp))
    if rows:
        _print_matrix(console, rows, args)
    if step:
        console.print(f"step {step['before_s']} -> {step['after_s']} s at t = {step['at_s']} s: estimate within "
                      f"10 ms after {_fmt(step['follow_time_s'], '.2f')} s, RMS last 10 s "
                      f"{step['rms_last10s_m'] * 1e3:.1f} mm")
    if combined_rows:
        _print_combined(console, combined_rows, args.expect)
    results = Path(args.results)
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps({"duration_s": args.duration, "wall_time_s": time.monotonic() - began,
                                   "rows": rows, "step": step, "combined_expect": args.expect,
                                   "combined_duration_s": COMBINED_DURATION_S, "combined": combined_rows},
                                  indent=2) + "\n")
    missed = [r for r in combined_rows if r["missed"]]
    print(f"wrote {results}" + (f"; {len(missed)} combined runs missed {args.expect}" if missed else ""))
    for block in BLOCKS:  # a results file of the documents' own: its table too
        if results == block.results:
            block.write()
            print(f"wrote its table into {block.doc}")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
