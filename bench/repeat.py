"""Repeatability: the README's main job N times in a row, and the spread of what it reads.

    python -m bench.repeat [--runs 10] [--duration 20] [--delay 0.56] [--ts 0.1] [-- RUN OPTIONS]

Each run is `rhc-hil run --delay D --duration T` (firmware and controller as separate
processes over the fallback bus, telemetry on), with a bare timing sentinel
(rhc_hil.sentinel) beside it in its own process, so that every row says how badly the host
itself stalled during that run. Prints a table per run and the spread, and writes
bench/results/repeat.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "repeat.json"
SETTLED_S = 10.0

COLUMNS = (  # (key, heading, scale, unit)
    ("rms_mm", "RMS t>=10 s", 1, "mm"),
    ("max_mm", "max t>=10 s", 1, "mm"),
    ("step_ms_p99", "step p99", 1, "ms"),
    ("pose_age_ms_p99", "pose age p99", 1, "ms"),
    ("overruns", "overruns", 1, ""),
    ("watchdog_trips_mid_run", "mid-run trips", 1, ""),
    ("host_gap_max_ms", "host gap max", 1, "ms"),
    ("host_stalls_over_20ms", "host stalls >20 ms", 1, ""),
    ("sentinel_lateness_ms_p99", "sentinel late p99", 1, "ms"),
    ("controller_lateness_ms_p99", "ctl late p99", 1, "ms"),
)


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def run_once(out: Path, args: argparse.Namespace) -> dict:
    """One main-job run with a sentinel beside it; the row of figures."""
    sentinel_path = out / "bench-sentinel.json"
    out.mkdir(parents=True, exist_ok=True)
    sentinel = subprocess.Popen([sys.executable, "-m", "rhc_hil.sentinel", "--ts", str(args.ts),
                                 "--out", str(sentinel_path)])
    try:
        proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--delay", str(args.delay),
                               "--duration", str(args.duration), "--ts", str(args.ts), "--out", str(out),
                               *args.run_options], capture_output=True, text=True, timeout=args.duration + 180)
    finally:
        sentinel.send_signal(signal.SIGTERM)
        sentinel.wait(timeout=30)
    row: dict = {"exit_code": proc.returncode}
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        row["error"] = (proc.stderr.strip().splitlines() or ["no summary"])[-1]
        return row
    host = json.loads(sentinel_path.read_text())
    steps, ages, t, err = [], [], [], []
    with (out / "log.csv").open() as handle:
        for r in csv.DictReader(handle):
            if r.get("stale") != "0":
                continue
            t.append(float(r["t"]))
            err.append(math.hypot(float(r["x"]) - float(r["x_ref"]), float(r["y"]) - float(r["y_ref"])))
            steps.append(float(r["step_time_us"]) * 1e-3)
            ages.append(float(r["pose_age_s"]) * 1e3)
    t_arr, err_arr = np.array(t), np.array(err)
    settled = err_arr[t_arr >= SETTLED_S] if t_arr.size else err_arr
    late = summary.get("lateness_s_p99")
    row.update({
        "rms_mm": float(np.sqrt(np.mean(settled ** 2)) * 1e3) if settled.size else None,
        "max_mm": float(settled.max() * 1e3) if settled.size else None,
        "step_ms_p99": _percentile(steps, 99), "pose_age_ms_p99": _percentile(ages, 99),
        "overruns": summary.get("overruns"), "periods": summary.get("periods"),
        "watchdog_trips_mid_run": summary.get("watchdog_trips_mid_run"),
        "host_gap_max_ms": host["gap_max_s"] * 1e3, "host_stalls_over_20ms": host["stalls_over_20ms"],
        "sentinel_lateness_ms_p99": None if host["lateness_s_p99"] is None else host["lateness_s_p99"] * 1e3,
        "sentinel_overruns": host["overruns"], "sentinel_periods": host["periods"],
        "controller_lateness_ms_p99": None if late is None else late * 1e3,
        "solver_failures": summary.get("solver_failures"),
    })
    return row


def _cell(value) -> str:
    if value is None:
        return "n/a"
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def spread(rows: list[dict]) -> dict:
    """Median, min and max of every column over the runs that produced figures."""
    result = {}
    for key, *_ in COLUMNS:
        values = [r[key] for r in rows if r.get(key) is not None]
        if values:
            result[key] = {"median": float(np.median(values)), "min": float(min(values)), "max": float(max(values))}
    return result


def main(argv: list[str] | None = None) -> int:
    """Run N times, tabulate, write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.repeat", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--delay", type=float, default=0.56)
    parser.add_argument("--ts", type=float, default=0.1)
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--keep", default=None, help="keep each run's folder under this folder")
    parser.add_argument("run_options", nargs="*", help="more `rhc-hil run` options, after --")
    args = parser.parse_args(argv)
    if args.runs < 1 or not args.duration > 0:
        print("bench.repeat: error: --runs must be >= 1 and --duration > 0", file=sys.stderr)
        return 2
    console = Console(width=max(160, Console().width))  # every column whole
    rows = []
    began = time.monotonic()
    try:
        for i in range(args.runs):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(args.keep) / f"run{i}" if args.keep else Path(tmp)
                row = run_once(out, args)
            rows.append(row)
            console.print(f"run {i + 1}/{args.runs} ({time.monotonic() - began:.0f} s): "
                          + ", ".join(f"{key}={_cell(row.get(key))}" for key, *_ in COLUMNS))
    except KeyboardInterrupt:
        console.print(f"interrupted after {len(rows)} runs")
    table = Table(title=f"rhc-hil run --delay {args.delay} --duration {args.duration:g} --ts {args.ts}"
                        f" {' '.join(args.run_options)}: {len(rows)} runs")
    table.add_column("run", justify="right")
    for _, heading, _, unit in COLUMNS:
        table.add_column(f"{heading}{' (' + unit + ')' if unit else ''}", justify="right")
    for i, row in enumerate(rows):
        table.add_row(str(i + 1), *[_cell(row.get(key)) for key, *_ in COLUMNS])
    stats = spread(rows)
    for label in ("median", "min", "max"):
        table.add_row(label, *[_cell(stats.get(key, {}).get(label)) for key, *_ in COLUMNS])
    console.print(table)
    failed = [i + 1 for i, r in enumerate(rows) if r.get("exit_code") != 0 or "error" in r]
    result = {"command": {"delay_s": args.delay, "duration_s": args.duration, "ts_s": args.ts,
                          "run_options": args.run_options}, "runs": rows, "spread": stats, "failed_runs": failed}
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"wrote {args.results}" + (f"; runs {failed} failed" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
