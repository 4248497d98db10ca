"""The injection matrix: actuation delay D injected at the firmware and at the gateway.

    python -m bench.injection [--duration 25] [--modes robust,predictor,paper,none] [--delays 0,0.1,0.3,0.56,0.8]

For each place, D and mode it runs `rhc-hil run` (firmware and controller as separate
processes over the fallback bus) and records the controller's latency estimate, the
tracking error over the last 10 s and the timing counters. Then one run steps D from 0.1 s
to 0.5 s mid-run and measures how long the estimate takes to follow. Prints tables and
writes bench/results/injection.json. tests/test_injection.py runs a subset with the
same functions.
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

from rhc_hil.campaign import case_row, run_case, run_step

RESULTS = Path(__file__).with_name("results") / "injection.json"
DELAYS_S = (0.0, 0.1, 0.3, 0.56, 0.8)
PLACES = ("firmware", "gateway")
def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> int:
    """Run the matrix and the step, tabulate, and write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.injection")
    parser.add_argument("--duration", type=float, default=25.0, help="s per run (errors over its last 10 s)")
    parser.add_argument("--modes", default="robust,predictor,paper,none,kanayama,nonlinear")
    parser.add_argument("--delays", default=",".join(f"{d:g}" for d in DELAYS_S))
    parser.add_argument("--places", default=",".join(PLACES))
    parser.add_argument("--no-step", action="store_true", help="skip the 0.1 -> 0.5 s step run")
    parser.add_argument("--results", default=str(RESULTS), help="the JSON to write")
    args = parser.parse_args(argv)
    modes, places = args.modes.split(","), args.places.split(",")
    delays = [float(d) for d in args.delays.split(",")]
    rows, console = [], Console()
    began = time.monotonic()
    with Progress(console=console, transient=True) as progress, tempfile.TemporaryDirectory() as tmp:
        task = progress.add_task("injection matrix", total=len(modes) * len(places) * len(delays) + 1)
        for place in places:
            for mode in modes:
                for delay in delays:
                    out = Path(tmp) / f"{place}-{mode}-{delay:g}"
                    progress.update(task, description=f"{place} {mode} D={delay:g}")
                    rows.append(case_row(run_case(out, delay, place, mode, args.duration), delay, place, mode))
                    progress.advance(task)
        step = None
        if not args.no_step:
            progress.update(task, description="step 0.1 -> 0.5 s")
            step = run_step(Path(tmp) / "step")
        progress.advance(task)
    for place in places:
        table = Table(title=f"D injected at the {place}: RMS / max position error over the last 10 s (mm) "
                            "and latency estimate error (ms)")
        table.add_column("mode")
        for delay in delays:
            table.add_column(f"D = {delay:g} s", justify="right")
        for mode in modes:
            cells = []
            for delay in delays:
                r = next(r for r in rows if (r["place"], r["mode"], r["delay_s"]) == (place, mode, delay))
                cells.append(f"{r['rms_last10s_m'] * 1e3:.1f} / {r['max_last10s_m'] * 1e3:.0f} "
                             f"({_fmt(r['estimate_error_ms'], '+.1f')})")
            table.add_row(mode, *cells)
        console.print(table)
    if step:
        console.print(f"step {step['before_s']} -> {step['after_s']} s at t = {step['at_s']} s: estimate within "
                      f"10 ms after {_fmt(step['follow_time_s'], '.2f')} s, RMS last 10 s "
                      f"{step['rms_last10s_m'] * 1e3:.1f} mm (bound {step['rms_bound_m'] * 1e3:.1f})")
    results = Path(args.results)
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps({"duration_s": args.duration, "wall_time_s": time.monotonic() - began,
                                   "rows": rows, "step": step}, indent=2) + "\n")
    print(f"wrote {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
