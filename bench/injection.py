"""The injection matrix: actuation delay D injected at the firmware and at the gateway.

    python -m bench.injection [--duration 25] [--modes predictor,paper,none] [--delays 0,0.1,0.3,0.56,0.8]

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
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "injection.json"
DELAYS_S = (0.0, 0.1, 0.3, 0.56, 0.8)
PLACES = ("firmware", "gateway")
ESTIMATE_TOLERANCE_S = 0.010    # the issue's +-10 ms
HIL_RMS_BOUND_M = 0.02          # the CAN HIL issue's bound at D = 0.56 s (tests/test_hil.py)
PAPER_DELAY_S = 0.56


def predictor_rms_bound_m(delay_s: float) -> float:
    """The HIL tracking bound scaled for D: the predictor rolls the pose forward over D, so
    pose-age and loop-jitter errors, which set the HIL bound at D = 0.56 s, grow in
    proportion to the prediction length beyond it."""
    return HIL_RMS_BOUND_M * max(1.0, delay_s / PAPER_DELAY_S)


def run_case(out: Path, delay_s: float, place: str, mode: str = "predictor", duration_s: float = 25.0,
             extra: tuple[str, ...] = ()) -> dict:
    """One `rhc-hil run` with D injected at `place` ("firmware" or "gateway"); its summary."""
    argv = [sys.executable, "-m", "rhc_hil.cli", "run", "--mode", mode, "--duration", str(duration_s),
            "--out", str(out), "--no-telemetry", *extra]
    if place == "firmware":
        argv += ["--delay", str(delay_s)]
    elif place == "gateway":
        argv += ["--delay", "0", "--gateway", f"--fwd-delay {delay_s}"]
    else:
        raise ValueError(f"place must be firmware or gateway, got {place!r}")
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=duration_s + 120)
    if proc.returncode != 0:
        raise RuntimeError(f"rhc-hil run failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    return json.loads((out / "summary.json").read_text())


def case_row(summary: dict, delay_s: float, place: str, mode: str) -> dict:
    """The matrix row of one run."""
    estimate = summary["latency_measured_s"]
    return {
        "place": place, "delay_s": delay_s, "mode": mode, "latency_measured_s": estimate,
        "estimate_error_ms": None if estimate is None else (estimate - delay_s) * 1e3,
        "rms_last10s_m": summary["rms_position_error_last10s_m"],
        "max_last10s_m": summary["max_position_error_last10s_m"],
        "rms_bound_m": predictor_rms_bound_m(delay_s) if mode == "predictor" else None,
        "overruns": summary["overruns"], "solver_failures": summary["solver_failures"],
        "watchdog_trips": len(summary["firmware"].get("watchdog_events", [])),
    }


def step_follow_time(summary: dict, new_delay_s: float) -> float | None:
    """Seconds from the firmware's delay step to the controller's D within +-10 ms of it
    (both stamped on the host's CLOCK_MONOTONIC), or None if it never got there."""
    changes = summary["firmware"]["delay_changes"]
    if not changes:
        return None
    stepped_at = changes[0]["monotonic_s"]
    for update in summary.get("delay_log", []):
        if update["monotonic_s"] >= stepped_at and abs(update["latency_s"] - new_delay_s) <= ESTIMATE_TOLERANCE_S:
            return update["monotonic_s"] - stepped_at
    return None


def run_step(out: Path, before_s: float = 0.1, after_s: float = 0.5, at_s: float = 15.0,
             duration_s: float = 35.0) -> dict:
    """D steps from `before_s` to `after_s` at `at_s` s after the firmware starts."""
    summary = run_case(out, before_s, "firmware", duration_s=duration_s, extra=(f"--delay-step={at_s}:{after_s}",))
    return {"before_s": before_s, "after_s": after_s, "at_s": at_s,
            "follow_time_s": step_follow_time(summary, after_s), "final_estimate_s": summary["latency_measured_s"],
            "rms_last10s_m": summary["rms_position_error_last10s_m"],
            "rms_bound_m": predictor_rms_bound_m(after_s)}


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> int:
    """Run the matrix and the step, tabulate, and write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.injection")
    parser.add_argument("--duration", type=float, default=25.0, help="s per run (errors over its last 10 s)")
    parser.add_argument("--modes", default="predictor,paper,none,kanayama,nonlinear")
    parser.add_argument("--delays", default=",".join(f"{d:g}" for d in DELAYS_S))
    parser.add_argument("--places", default=",".join(PLACES))
    parser.add_argument("--no-step", action="store_true", help="skip the 0.1 -> 0.5 s step run")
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
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"duration_s": args.duration, "wall_time_s": time.monotonic() - began,
                                   "rows": rows, "step": step}, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
