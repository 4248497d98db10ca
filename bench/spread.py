"""The spread behind the tests' bounds: each HIL scenario the suite runs, N times in a row.

    python -m bench.spread [--runs 10] [--scenarios clean,startup_on_path,...] [--results FILE]

Each scenario is the `rhc-hil run` that a test in tests/ runs, with the same options. Every
run records the figures the tests bound (tracking over t >= 10 s and over the last 10 s,
the whole run's worst error, the latency estimate against the injected delay, mid-run
watchdog trips, solver failures, the host's longest stall from the sentinel beside it).
Prints the spread per scenario and writes bench/results/spread.json; tests/bounds.py
takes each bound from the worst run here plus a stated margin.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "spread.json"
EIGHT_START_ON_PATH = f"0,0,{math.atan2(2 * math.pi / 30, 0.8 * 4 * math.pi / 30):.6f}"  # x_r, y_r, theta_r at t = 0

# name -> (injected delay D, `rhc-hil run` options): the scenarios of tests/test_hil.py,
# tests/test_injection.py and tests/test_faults.py
SCENARIOS = {
    "clean": (0.56, ["--delay", "0.56", "--duration", "22"]),
    "firmware_d0": (0.0, ["--delay", "0", "--duration", "20"]),
    "firmware_d08": (0.8, ["--delay", "0.8", "--duration", "20"]),
    "gateway_d0": (0.0, ["--delay", "0", "--duration", "20", "--gateway", "--fwd-delay 0"]),
    "gateway_d08": (0.8, ["--delay", "0", "--duration", "20", "--gateway", "--fwd-delay 0.8"]),
    "startup_on_path": (0.8, ["--delay", "0.8", "--duration", "8", f"--start={EIGHT_START_ON_PATH}"]),
    "startup_paper": (0.8, ["--delay", "0.8", "--duration", "8", "--start=-0.4,0.1,0"]),
    "loss5": (0.56, ["--duration", "20", "--gateway", "--fwd-drop 5 --back-drop 5 --seed 3"]),
    "loss20": (0.56, ["--duration", "20", "--gateway", "--fwd-drop 20 --back-drop 20 --seed 3"]),
    "corrupt10": (0.56, ["--duration", "20", "--gateway", "--fwd-corrupt 10 --back-corrupt 10 --seed 5"]),
    "duplicate_reorder": (0.56, ["--duration", "20", "--gateway", "--fwd-duplicate 10 --fwd-reorder 5 --seed 7"]),
    "step": (0.5, ["--delay", "0.1", "--delay-step=12:0.5", "--duration", "30"]),
}
FIGURES = ("rms_mm", "max_mm", "rms_last10s_mm", "max_last10s_mm", "run_max_mm", "latency_error_ms",
           "learnt_after_s", "trips_mid_run", "solver_failures", "host_gap_max_ms")


def run_once(out: Path, delay_s: float, options: list[str]) -> dict:
    """One run of a scenario; its figures, or {"error": ...} if it did not complete."""
    argv = [sys.executable, "-m", "rhc_hil.cli", "run", "--no-telemetry", "--out", str(out), *options]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return {"error": (proc.stderr.strip().splitlines() or ["no summary"])[-1], "exit_code": proc.returncode}
    with (out / "log.csv").open() as handle:
        errors = [math.hypot(float(r["x"]) - float(r["x_ref"]), float(r["y"]) - float(r["y_ref"]))
                  for r in csv.DictReader(handle) if r["stale"] == "0"]

    def mm(value):
        return None if value is None else value * 1e3

    measured = s.get("latency_measured_s")
    return {
        "exit_code": proc.returncode, "rms_mm": mm(s["rms_position_error_m"]), "max_mm": mm(s["max_position_error_m"]),
        "rms_last10s_mm": mm(s["rms_position_error_last10s_m"]),
        "max_last10s_mm": mm(s["max_position_error_last10s_m"]), "run_max_mm": mm(max(errors)) if errors else None,
        "latency_error_ms": None if measured is None else (measured - delay_s) * 1e3,
        "learnt_after_s": s.get("latency_learnt_after_s"), "trips_mid_run": s.get("watchdog_trips_mid_run"),
        "solver_failures": s.get("solver_failures"),
        "host_gap_max_ms": mm((s.get("host") or {}).get("gap_max_s")),
    }


def spread(rows: list[dict]) -> dict:
    """min, max and median of every figure over the runs that have it."""
    result = {}
    for key in FIGURES:
        values = sorted(r[key] for r in rows if r.get(key) is not None)
        if values:
            result[key] = {"min": values[0], "max": values[-1], "median": values[len(values) // 2]}
    return result


def main(argv: list[str] | None = None) -> int:
    """Run every scenario N times, print the spread, write the JSON (merged into an existing one)."""
    parser = argparse.ArgumentParser(prog="python -m bench.spread", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--results", default=str(RESULTS))
    args = parser.parse_args(argv)
    names = args.scenarios.split(",")
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or args.runs < 1:
        parser.error(f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}" if unknown else "--runs >= 1")
    results_path = Path(args.results)
    results = json.loads(results_path.read_text()) if results_path.exists() else {"scenarios": {}}
    console = Console(width=max(150, Console().width))
    began = time.monotonic()
    try:
        with Progress(console=console, transient=True) as progress, tempfile.TemporaryDirectory() as tmp:
            task = progress.add_task("spread", total=len(names) * args.runs)
            for name in names:
                delay_s, options = SCENARIOS[name]
                rows = []
                for run in range(args.runs):
                    progress.update(task, description=f"{name} {run + 1}/{args.runs}")
                    rows.append(run_once(Path(tmp) / f"{name}-{run}", delay_s, options))
                    progress.advance(task)
                results["scenarios"][name] = {"options": options, "injected_delay_s": delay_s, "runs": rows,
                                              "spread": spread(rows), "measured_at": time.strftime("%Y-%m-%d")}
                results_path.parent.mkdir(parents=True, exist_ok=True)
                results_path.write_text(json.dumps(results, indent=2) + "\n")  # kept as each scenario ends
    except KeyboardInterrupt:
        console.print("interrupted: the scenarios finished so far are written")
    table = Table(title=f"spread over {args.runs} runs per scenario ({time.monotonic() - began:.0f} s): min / max")
    table.add_column("scenario")
    for key in FIGURES:
        table.add_column(key, justify="right")
    for name in names:
        stats = results["scenarios"].get(name, {}).get("spread", {})
        table.add_row(name, *[f"{stats[k]['min']:.3g} / {stats[k]['max']:.3g}" if k in stats else "n/a"
                              for k in FIGURES])
    console.print(table)
    failed = {n: sum(1 for r in results["scenarios"].get(n, {}).get("runs", []) if "error" in r) for n in names}
    console.print(f"wrote {results_path}" + (f"; runs that did not complete: {failed}" if any(failed.values()) else ""))
    return 1 if any(failed.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
