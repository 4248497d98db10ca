"""The period held on a loaded host: `rhc-hil run` at Ts = 0.01 s beside CPU hogs of its own,
with --realtime and without, alternated, each run beside its sentinel (at the run's own
scheduling: `run --realtime` puts the sentinel at SCHED_FIFO too).

    python -m bench.load [--runs 5] [--hogs 2] [--duration 20] [--ts 0.01]

Each hog is a plain Python busy loop in a process of its own, at normal priority, for the
run's length. Prints a row per run and writes bench/results/load.json and the table in
docs/operations.md.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish
from rhc_hil.campaign.injection import CaseFailed, run_case
from rhc_hil.runtime.periods import overrun_fraction

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "load.json"
DOC = ROOT / "docs" / "operations.md"
BEGIN, END = marker("load", "python -m bench.load", "bench/results/load.json")
DELAY_S = 0.56


@contextlib.contextmanager
def hogs(count: int):
    """`count` busy-looping processes, for the length of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield procs
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(timeout=10)


def run_once(realtime: bool, hog_count: int, ts: float, duration_s: float) -> dict:
    """One run beside `hog_count` hogs; its timing beside its sentinel's, and its tracking."""
    row = {"realtime": realtime, "hogs": hog_count, "ts": ts}
    extra = ("--ts", str(ts), "--no-figures", *(("--realtime",) if realtime else ()))
    with tempfile.TemporaryDirectory() as tmp, hogs(hog_count):
        try:
            summary = run_case(Path(tmp), DELAY_S, "firmware", duration_s=duration_s, extra=extra)
        except CaseFailed as failure:
            return {**row, "error": str(failure).splitlines()[-1]}
    host = summary.get("host") or {}
    row.update({"periods": summary["periods"], "overruns": summary["overruns"],
                "overrun_pct": 100 * (overrun_fraction(summary["periods"], summary["overruns"]) or 0.0),
                "lateness_p99_ms": summary["lateness_s_p99"] * 1e3,
                "sentinel_overrun_pct": 100 * (host.get("overrun_fraction") or 0.0),
                "sentinel_lateness_p99_ms": host["lateness_s_p99"] * 1e3 if host.get("lateness_s_p99") else None,
                "rms_mm": summary["rms_position_error_m"] * 1e3 if summary["rms_position_error_m"] else None,
                "granted": bool((summary.get("realtime") or {}).get("granted"))})
    return row


def doc_block(results: dict) -> str:
    """The medians with and without --realtime, then every run."""
    lines = ["| scheduling | runs | overruns, % of periods (sentinel's) | wake-up lateness p99 (sentinel's) "
             "| RMS t >= 10 s |", "|---|---|---|---|---|"]

    def median(rows: list, key: str) -> float | None:
        values = [r[key] for r in rows if r.get(key) is not None]
        return statistics.median(values) if values else None

    for realtime in (True, False):
        rows = [r for r in results["rows"] if r["realtime"] == realtime and "error" not in r]
        if not rows:
            continue
        lines.append(f"| {'SCHED_FIFO 50 (--realtime)' if realtime else 'normal'} | {len(rows)} "
                     f"| {median(rows, 'overrun_pct'):.2f} % ({median(rows, 'sentinel_overrun_pct'):.2f} %) "
                     f"| {median(rows, 'lateness_p99_ms'):.2f} ms ({median(rows, 'sentinel_lateness_p99_ms'):.2f} ms) "
                     f"| {median(rows, 'rms_mm'):.2f} mm |")
    failed = [r for r in results["rows"] if "error" in r]
    note = f"; {len(failed)} run(s) failed: {failed[0]['error']}" if failed else ""
    return "\n".join(lines + ["", f"Medians of {results['runs']} runs each, alternated, Ts = {results['ts']:g} s, "
                                  f"D = {DELAY_S} s, {results['duration_s']:g} s each, beside {results['hogs']} "
                                  f"CPU hogs on this {results['cpus']}-CPU host (`python -m bench.load`, "
                                  f"{results['date']}){note}."])


def main(argv: list[str] | None = None) -> int:
    """Alternate runs with and without --realtime beside the hogs; write the JSON and the table."""
    import os

    parser = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="runs of each scheduling")
    parser.add_argument("--hogs", type=int, default=2, help="CPU hogs beside each run")
    parser.add_argument("--duration", type=float, default=20.0, help="s per run")
    parser.add_argument("--ts", type=float, default=0.01, help="control period, s")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.hogs < 0 or args.duration <= 10:
        parser.error("--runs >= 1, --hogs >= 0 and --duration > 10 s (the RMS is over t >= 10 s)")
    rows = []
    for i in range(args.runs):
        for realtime in (True, False):
            row = {"run": i + 1, **run_once(realtime, args.hogs, args.ts, args.duration)}
            rows.append(row)
            print(f"run {i + 1} {'realtime' if realtime else 'normal  '}: "
                  + (row["error"] if "error" in row else
                     f"overruns {row['overrun_pct']:.2f} % (sentinel {row['sentinel_overrun_pct']:.2f} %), "
                     f"lateness p99 {row['lateness_p99_ms']:.2f} ms "
                     f"(sentinel {row['sentinel_lateness_p99_ms']:.2f} ms), RMS {row['rms_mm']:.2f} mm"), flush=True)
    results = {"date": time.strftime("%Y-%m-%d"), "runs": args.runs, "hogs": args.hogs, "ts": args.ts,
               "duration_s": args.duration, "cpus": len(os.sched_getaffinity(0)), "rows": rows}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
