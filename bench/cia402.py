"""Our controller as the CANopen master of our CiA 402 drives, on wheel odometry.

    python -m bench.cia402 [--runs 3] [--duration 16] [--drift-duration 40]
                           [--fleet 4] [--fleet-duration 16] [--bitrate 500k]

Each run is `rhc-hil run --profile cia402 --delay 0.56` (a library call) from the eight's
start, on a fallback bus of its own. Its figures, from the run's summary: the drive's true
pose against the reference over the last 10 s, the master's latency estimate against the
injected delay, the SYNC period on the bus, and the odometry against the true pose, at the
end and at its worst along the run. Then one run of --drift-duration s for the odometry's
drift. Then the fleet: --fleet robots on one bit-timed bus, once with each profile (rhc:
a drive and a controller per robot; cia402: two drives per robot under one master), with the
bus's load, its dropped frames, the controllers' and the sentinel's overruns, and tracking.
Writes bench/results/cia402.json and its tables in docs/cia402.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "cia402.json"
DOC = ROOT / "docs" / "cia402.md"
BEGIN, END = marker("cia402", "python -m bench.cia402", "bench/results/cia402.json")
DELAY_S = 0.56
CIA402_FLEET_OPTIONS = ["--sync-divisor", "5", "--firmware-rate", "250"]  # as bench.spread's cia402_fleet4


def master_run(out: Path, duration_s: float, delay_s: float = DELAY_S) -> dict:
    """One `rhc-hil run --profile cia402`; its figures, or {"error": ...} if it failed."""
    from rhc_hil.run import run_quietly, spec_of

    result = run_quietly(spec_of(["--profile", "cia402", "--delay", str(delay_s), "--duration", str(duration_s),
                                  "--no-telemetry", "--no-figures", "--out", str(out)]))
    if result.exit_code != 0 or not result.summary:
        return {"error": (list(result.failures) or [f"exit {result.exit_code}"])[0]}
    s = result.summary
    return {"duration_s": round(s["tracked_s"], 2), "rms_last10s_mm": 1e3 * s["rms_position_error_last10s_m"],
            "max_last10s_mm": 1e3 * s["max_position_error_last10s_m"], "latency_estimate_s": s["latency_measured_s"],
            "latency_extra_ms": 1e3 * (s["latency_measured_s"] - delay_s), "sync_period_s": s["sync_period_s"],
            "sync_period_on_bus_ms": 1e3 * s["sync_period_on_bus_s"], "syncs": s["syncs"],
            "sync_interval_p99_ms": 1e3 * s["sync_interval_p99_s"], "moves_timed": s["moves_timed"],
            "odometry_end_error_mm": 1e3 * s["odometry_end_error_m"],
            "odometry_end_heading_error_mrad": 1e3 * s["odometry_end_heading_error_rad"],
            "odometry_worst_along_mm": 1e3 * s["odometry_worst_along_m"]}


def fleet_cases(robots: int, duration_s: float, bitrate: str, out: Path) -> list[dict]:
    """The fleet of `robots` on one bit-timed bus, with each profile (bench.fleet's case)."""
    from bench.fleet import one_case

    cases = []
    for profile, extra in (("rhc", []), ("cia402", CIA402_FLEET_OPTIONS)):
        options = argparse.Namespace(duration=duration_s, bitrate=bitrate, run_options=["--profile", profile, *extra])
        cases.append({"profile": profile, **one_case(robots, False, options, out / profile)})
    return cases


def doc_block(results: dict) -> str:
    """The runs' table, then the drift run's line."""
    lines = ["| run | RMS / max, last 10 s | latency estimate (injected + ) | SYNC period on the bus (p99 interval) "
             "| odometry off the true pose: at the end / worst along |", "|---|---|---|---|---|"]
    for k, run in enumerate([*results["runs"], results["drift"]]):
        name = f"{k + 1}" if k < len(results["runs"]) else "drift"
        if "error" in run:
            lines.append(f"| {name} | failed: {run['error']} ||||")
            continue
        lines.append(f"| {name}, {run['duration_s']:g} s "
                     f"| {run['rms_last10s_mm']:.2f} / {run['max_last10s_mm']:.2f} mm "
                     f"| {run['latency_estimate_s']:.3f} s (+{run['latency_extra_ms']:.1f} ms) "
                     f"| {run['sync_period_on_bus_ms']:.3f} ms ({run['sync_interval_p99_ms']:.1f} ms) "
                     f"| {run['odometry_end_error_mm']:.2f} / {run['odometry_worst_along_mm']:.2f} mm |")
    good = [r for r in results["runs"] if "error" not in r]
    summary = (f"Median RMS {statistics.median(r['rms_last10s_mm'] for r in good):.2f} mm over {len(good)} runs. "
               if good else "")
    lines += ["", f"{summary}D = {DELAY_S} s injected on the frames to the drives, SYNC every 10 ms, "
                  f"the law every 0.1 s, from the paper's start pose (Section 5; `python -m bench.cia402`, "
                  f"{results['date']}, {results['cpus']}-CPU host)."]
    fleet = results.get("fleet")
    if fleet:
        rate = fleet["bitrate"].replace("k", " k")
        lines += ["", f"A fleet of {fleet['robots']} robots on one {rate}bit/s bit-timed bus, "
                      f"{fleet['duration_s']:g} s, D = {DELAY_S} s, each profile in turn:", "",
                  "| profile | bus load: run / 100 ms windows p50 / max | frames/s | dropped "
                  "| overruns: controllers / sentinel | worst robot RMS / max (t >= 10 s) | CPU per robot | status |",
                  "|---|---|---|---|---|---|---|---|"]
        for case in fleet["cases"]:
            if "error" in case:
                lines.append(f"| {case['profile']} | failed: {case['error']} |||||||")
                continue
            cpu = case["cpu_per_robot_per_s"]
            lines.append(
                f"| {case['profile']} | {case['load_pct']:.1f} / {case['load_pct_window_p50']:.1f} / "
                f"{case['load_pct_window_max']:.1f} % | {case['frames_per_s']:.0f} | {case['dropped']} "
                f"| {100 * case['overrun_fraction']:.2f} / {100 * (case['sentinel_overrun_fraction'] or 0):.2f} % "
                f"| {1e3 * case['worst_rms_m']:.2f} / {1e3 * case['worst_max_m']:.2f} mm "
                f"| {'n/a' if cpu is None else f'{100 * cpu:.0f} % of a core'} "
                f"| {'; '.join(case['failures']) or 'ok'} |")
        lines += ["", "rhc: a drive (one rack process) and a controller per robot, plans of 16 moves; cia402: "
                      "two drives per robot, each robot's drives a process (loops at 250 Hz), one master for all "
                      "(one SYNC producer), SYNC every 20 ms. CPU per robot: its drive process and its share of "
                      "the master's, from the drives' enabling to the end."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The runs, the drift run and the fleet; write the JSON and the tables."""
    parser = argparse.ArgumentParser(prog="python -m bench.cia402", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=16.0, help="s, each run")
    parser.add_argument("--drift-duration", type=float, default=40.0, help="s, the drift run")
    parser.add_argument("--fleet", type=int, default=4, help="robots in the fleet (0: no fleet)")
    parser.add_argument("--fleet-duration", type=float, default=16.0, help="s, each fleet")
    parser.add_argument("--bitrate", default="500k", help="the fleet's bus")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.duration <= 10 or args.drift_duration <= 10 or args.fleet_duration <= 10:
        parser.error("--runs >= 1, and every duration > 10 s (the RMS is over the last 10 s)")
    if not 0 <= args.fleet <= 16:
        parser.error("--fleet must be 0..16 robots")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            print(f"run {k + 1} of {args.runs}: {args.duration:g} s", flush=True)
            runs.append(master_run(Path(tmp) / f"run{k}", args.duration))
            print(json.dumps(runs[-1]), flush=True)
        print(f"the drift run: {args.drift_duration:g} s", flush=True)
        drift = master_run(Path(tmp) / "drift", args.drift_duration)
        print(json.dumps(drift), flush=True)
        fleet = None
        if args.fleet:
            print(f"the fleet: {args.fleet} robots on {args.bitrate}bit/s, each profile", flush=True)
            cases = fleet_cases(args.fleet, args.fleet_duration, args.bitrate, Path(tmp) / "fleet")
            print(json.dumps(cases), flush=True)
            fleet = {"robots": args.fleet, "bitrate": args.bitrate, "duration_s": args.fleet_duration,
                     "cases": cases}
    results = {"date": time.strftime("%Y-%m-%d"), "cpus": len(os.sched_getaffinity(0)), "runs": runs, "drift": drift,
               "fleet": fleet}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    failed = [c for c in (fleet or {}).get("cases", []) if "error" in c or c["failures"]]
    return 1 if failed or any("error" in r for r in [*runs, drift]) else 0


if __name__ == "__main__":
    raise SystemExit(main())
