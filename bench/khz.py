"""The C controller at Ts = 1 ms, and where the bus, not the controller, is the limit.

    python -m bench.khz [--duration 30] [--sweep-duration 12] [--plan-moves 2,4,8,16]
                        [--bitrates untimed,1M,500k]

First the headline run: `rhc-hil run --controller c --config examples/params/1khz.toml --ts
0.001 --firmware-rate 1000 --realtime` for --duration s on the fallback bus, beside its
sentinel (at SCHED_FIFO too, at 1 kHz): overruns against the sentinel's, tracking over the
last 10 s, the latency estimate against the injected delay. Then the sweep: the same run for
each number of moves a plan puts on the bus (rhc.plan_moves) on each bus, untimed or
bit-timed at a classic CAN bit rate: the frames per second the controller sends, the bus's
load, the latency it adds and the tracking. Every run starts on the path, D = 0.3 s. Writes
bench/results/khz.json and its tables in docs/operations.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish
from bench.spread import EIGHT_START_ON_PATH
from rhc_hil.params import load_params
from rhc_hil.run import run_quietly, spec_of
from rhc_hil.runtime.periods import overrun_fraction

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "khz.json"
DOC = ROOT / "docs" / "operations.md"
BEGIN, END = marker("khz", "python -m bench.khz", "bench/results/khz.json")
CONFIG = ROOT / "examples" / "params" / "1khz.toml"
DELAY_S = 0.3


def khz_argv(out: Path, config: Path, duration_s: float, bitrate: str) -> list[str]:
    """`rhc-hil run`'s options for one 1 kHz run of the C controller."""
    return ["--controller", "c", "--config", str(config), "--ts", "0.001", "--firmware-rate", "1000", "--realtime",
            "--delay", str(DELAY_S), "--duration", str(duration_s), f"--start={EIGHT_START_ON_PATH}",
            "--no-telemetry", "--no-figures", "--out", str(out),
            *(["--bitrate", bitrate] if bitrate != "untimed" else [])]


def with_plan_moves(folder: Path, plan_moves: int) -> Path:
    """examples/params/1khz.toml with rhc.plan_moves set, written in `folder`."""
    text = CONFIG.read_text()
    lines = [f"plan_moves = {plan_moves}" if line.startswith("plan_moves") else line for line in text.splitlines()]
    path = folder / f"params-1khz-moves{plan_moves}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_once(config: Path, duration_s: float, bitrate: str) -> dict:
    """One 1 kHz run; its figures, or {"error": ...} if it did not complete."""
    with tempfile.TemporaryDirectory() as tmp, contextlib.chdir(ROOT):
        result = run_quietly(spec_of(khz_argv(Path(tmp) / "run", config, duration_s, bitrate)))
    s = result.summary
    if result.exit_code != 0 or not s:
        return {"error": (list(result.failures) or [f"exit {result.exit_code}"])[-1]}
    host, bus = s.get("host") or {}, s.get("bus") or {}
    elapsed = s["loop_ended_monotonic_s"] - s["start_monotonic_s"]
    measured = s.get("latency_measured_s")
    return {
        "periods": s["periods"], "overruns": s["overruns"],
        "overrun_pct": 100 * (overrun_fraction(s["periods"], s["overruns"]) or 0.0),
        "sentinel_overrun_pct": 100 * (host.get("overrun_fraction") or 0.0),
        "lateness_p99_ms": s["lateness_s_p99"] * 1e3,
        "sentinel_lateness_p99_ms": (host.get("lateness_s_p99") or 0) * 1e3,
        "step_p99_us": s.get("step_time_us_p99"), "fifo": bool((s.get("realtime") or {}).get("granted")),
        "rms_last10s_mm": s["rms_position_error_last10s_m"] * 1e3,
        "max_last10s_mm": s["max_position_error_last10s_m"] * 1e3,
        "latency_error_ms": None if measured is None else (measured - DELAY_S) * 1e3,
        "latency_p99_error_ms": (s["latency_s_p99"] - DELAY_S) * 1e3,
        "controller_frames_per_s": sum(s["frames_sent"].values()) / elapsed,
        "bus_load_pct": bus.get("load_pct"), "bus_load_window_max_pct": bus.get("load_pct_window_max"),
        "bus_dropped": bus.get("dropped"), "stale_periods": s.get("stale_periods", 0),
        "trips_mid_run": s.get("watchdog_trips_mid_run", 0),
    }


def _cell(value, spec: str = ".2f", unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def doc_block(results: dict) -> str:
    """The headline run, then the sweep's table."""
    head = results["headline"]
    lines = ["| run | periods | overruns (sentinel's) | lateness p99 (sentinel's) | step p99 | RMS / max, last 10 s "
             "| latency error, estimate / p99 |", "|---|---|---|---|---|---|---|"]
    if "error" in head:
        lines.append(f"| {results['duration_s']:g} s, fallback bus | failed: {head['error']} ||||||")
    else:
        lines.append(f"| {results['duration_s']:g} s, fallback bus, plan_moves {results['plan_moves']} "
                     f"| {head['periods']} | {head['overruns']} = {head['overrun_pct']:.2f} % "
                     f"({head['sentinel_overrun_pct']:.2f} %) | {head['lateness_p99_ms']:.3f} ms "
                     f"({head['sentinel_lateness_p99_ms']:.3f} ms) | {_cell(head['step_p99_us'], '.0f', ' us')} "
                     f"| {head['rms_last10s_mm']:.2f} / {head['max_last10s_mm']:.2f} mm "
                     f"| {_cell(head['latency_error_ms'], '+.1f')} / {head['latency_p99_error_ms']:+.1f} ms |")
    lines += ["", "| bus | plan_moves | controller frames/s | bus load, whole run / worst 0.1 s (frames dropped) "
              "| latency error, estimate / p99 | RMS last 10 s | overruns | stale poses |",
              "|---|---|---|---|---|---|---|---|"]
    for row in results["sweep"]:
        if "error" in row:
            lines.append(f"| {row['bitrate']} | {row['plan_moves']} | failed: {row['error']} ||||||")
            continue
        load = ("untimed" if row["bus_load_pct"] is None else
                f"{row['bus_load_pct']:.0f} / {row['bus_load_window_max_pct']:.0f} % ({row['bus_dropped']})")
        lines.append(f"| {row['bitrate']} | {row['plan_moves']} | {row['controller_frames_per_s']:.0f} | {load} "
                     f"| {_cell(row['latency_error_ms'], '+.1f')} / {row['latency_p99_error_ms']:+.1f} ms "
                     f"| {row['rms_last10s_mm']:.2f} mm | {row['overrun_pct']:.2f} % | {row['stale_periods']} |")
    return "\n".join(lines + ["", f"Ts = 1 ms, h = 40, D = {DELAY_S} s, from on the path, every loop and the sentinel "
                                  f"at SCHED_FIFO; the sweep's runs {results['sweep_duration_s']:g} s each "
                                  f"(`python -m bench.khz`, {results['date']}, {results['cpus']}-CPU host)."])


def main(argv: list[str] | None = None) -> int:
    """The headline run and the sweep; write the JSON and the tables."""
    parser = argparse.ArgumentParser(prog="python -m bench.khz", description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=30.0, help="s, the headline run")
    parser.add_argument("--sweep-duration", type=float, default=12.0, help="s, each run of the sweep")
    parser.add_argument("--plan-moves", default="2,4,8,16", help="the sweep's rhc.plan_moves")
    parser.add_argument("--bitrates", default="untimed,1M,500k", help="the sweep's buses")
    args = parser.parse_args(argv)
    try:
        counts = [int(n) for n in args.plan_moves.split(",")]
    except ValueError:
        parser.error(f"--plan-moves takes numbers 2..16, got {args.plan_moves!r}")
    if args.duration <= 10 or args.sweep_duration <= 10 or not all(2 <= n <= 16 for n in counts):
        parser.error("--duration and --sweep-duration > 10 s (the RMS is over the last 10 s), --plan-moves 2..16")
    plan_moves = load_params(CONFIG).rhc.plan_moves
    print(f"the headline: {args.duration:g} s at 1 kHz, fallback bus", flush=True)
    headline = run_once(CONFIG, args.duration, "untimed")
    print(json.dumps(headline), flush=True)
    sweep = []
    with tempfile.TemporaryDirectory() as tmp:
        for bitrate in args.bitrates.split(","):
            for count in counts:
                row = {"bitrate": bitrate, "plan_moves": count,
                       **run_once(with_plan_moves(Path(tmp), count), args.sweep_duration, bitrate)}
                sweep.append(row)
                print(json.dumps(row), flush=True)
    results = {"date": time.strftime("%Y-%m-%d"), "duration_s": args.duration, "sweep_duration_s": args.sweep_duration,
               "plan_moves": plan_moves, "cpus": len(os.sched_getaffinity(0)), "headline": headline, "sweep": sweep}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 1 if "error" in headline else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
