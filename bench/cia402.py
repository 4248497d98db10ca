"""Our controller as the CANopen master of two of our CiA 402 drives, on wheel odometry.

    python -m bench.cia402 [--runs 3] [--duration 16] [--drift-duration 40]

Each run: a fallback bus of its own, `rhc-hil firmware --profile cia402 --delay 0.56` from the
eight's start and `rhc-hil controller --profile cia402` for --duration s, with every SYNC heard
on the bus by this process. Its figures: the drive's true pose (its pose.csv) against the
closed-form eight over the last 10 s, the master's latency estimate against the injected
delay, the SYNC period on the bus, and the odometry against the true pose, at the end and at
its worst along the run. Then one run of --drift-duration s for the odometry's drift. Writes
bench/results/cia402.json and its table in docs/cia402.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from bisect import bisect_left
from pathlib import Path

from bench.docblock import marker, publish

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "cia402.json"
DOC = ROOT / "docs" / "cia402.md"
BEGIN, END = marker("cia402", "python -m bench.cia402", "bench/results/cia402.json")
DELAY_S = 0.56


def eight_at(t: float) -> tuple[float, float]:
    """The paper's figure-eight in closed form (Section 5), standing at its start before t = 0."""
    t = max(t, 0.0)
    return 0.8 * math.sin(4 * math.pi * t / 30), math.sin(2 * math.pi * t / 30)


def _rows(path: Path) -> list[dict]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def figures_of(out: Path, syncs: list[float]) -> dict:
    """A master run's figures from its files (out/drive, out/master) and the SYNCs heard."""
    master = json.loads((out / "master" / "controller.json").read_text())
    drive = json.loads((out / "drive" / "firmware.json").read_text())
    t0 = master["reference_start_monotonic_s"]
    log = _rows(out / "master" / "log.csv")
    true = [(float(r["monotonic_s"]), float(r["x"]), float(r["y"]), float(r["theta"]))
            for r in _rows(out / "drive" / "pose.csv")]
    end = float(log[-1]["monotonic_s"]) - t0
    errors = [math.hypot(x - eight_at(t - t0)[0], y - eight_at(t - t0)[1]) for t, x, y, _ in true
              if end - 10.0 <= t - t0 <= end]
    times = [p[0] for p in true]
    drift = []
    for row in log:  # each step's odometry, at the instant its sample was heard, against the truth then
        heard = float(row["sample_heard_s"])
        k = min(max(bisect_left(times, heard), 1), len(times) - 1)
        a, b = true[k - 1], true[k]
        f = (heard - a[0]) / (b[0] - a[0]) if b[0] > a[0] else 0.0
        drift.append(math.hypot(float(row["x"]) - (a[1] + f * (b[1] - a[1])),
                                float(row["y"]) - (a[2] + f * (b[2] - a[2]))))
    odometry, final = master["odometry_pose"], drive["pose"]
    return {"duration_s": round(end, 2), "rms_last10s_mm": 1e3 * math.sqrt(sum(e * e for e in errors) / len(errors)),
            "max_last10s_mm": 1e3 * max(errors), "latency_estimate_s": master["latency_estimate_s"],
            "latency_extra_ms": 1e3 * (master["latency_estimate_s"] - DELAY_S),
            "sync_period_s": master["sync_period_s"],
            "sync_period_on_bus_ms": 1e3 * (syncs[-1] - syncs[0]) / (len(syncs) - 1), "syncs": len(syncs),
            "sync_interval_p99_ms": 1e3 * sorted(b - a for a, b in zip(syncs, syncs[1:], strict=False))[
                int(0.99 * (len(syncs) - 2))],
            "moves_timed": master["moves_timed"],
            "odometry_end_error_mm": 1e3 * math.hypot(odometry[0] - final[0], odometry[1] - final[1]),
            "odometry_end_heading_error_mrad": 1e3 * abs(odometry[2] - final[2]),
            "odometry_worst_along_mm": 1e3 * max(drift)}


def master_run(out: Path, duration_s: float, delay_s: float = DELAY_S) -> dict:
    """One run of the master and the drive (see the module's docstring); its figures, or
    {"error": ...} if a process failed."""
    import numpy as np
    from rhc_hil.bus.connect import ReconnectingBus, free_port, start_fallback_server
    from rhc_hil.controller.trajectory_file import make_trajectory

    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    heading = float(make_trajectory("eight").sample(np.array([0.0])).theta[0])
    listener = ReconnectingBus("remote", channel, can_filters=[{"can_id": 0x080, "can_mask": 0x7FF}])
    syncs: list[float] = []
    stop = threading.Event()

    def hear() -> None:
        while not stop.is_set():
            frame = listener.recv(0.1)
            if frame is not None and frame.arbitration_id == 0x080:
                syncs.append(time.monotonic())

    thread = threading.Thread(target=hear, daemon=True)
    thread.start()
    cli = [sys.executable, "-m", "rhc_hil.cli"]
    bus = ["--interface", "remote", "--channel", channel]
    firmware = subprocess.Popen([*cli, "firmware", "--profile", "cia402", *bus, "--delay", str(delay_s),
                                 f"--start=0,0,{heading}", "--out", str(out / "drive")])
    try:
        master = subprocess.run([*cli, "controller", "--profile", "cia402", *bus, "--duration", str(duration_s),
                                 "--out", str(out / "master")],
                                capture_output=True, text=True, timeout=duration_s + 120)
        firmware.terminate()
        firmware.wait(timeout=10)
        if master.returncode != 0:
            return {"error": (master.stderr.strip().splitlines() or [f"exit {master.returncode}"])[-1]}
        return figures_of(out, syncs)
    finally:
        stop.set()
        thread.join(timeout=2)
        listener.shutdown()
        if firmware.poll() is None:
            firmware.kill()
        server.kill()
        server.wait(timeout=10)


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
    return "\n".join(lines + ["", f"{summary}D = {DELAY_S} s injected on the frames to the drives, SYNC every 10 ms, "
                                  f"the law every 0.1 s, from the eight's start (`python -m bench.cia402`, "
                                  f"{results['date']}, {results['cpus']}-CPU host)."])


def main(argv: list[str] | None = None) -> int:
    """The runs and the drift run; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.cia402", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--duration", type=float, default=16.0, help="s, each run")
    parser.add_argument("--drift-duration", type=float, default=40.0, help="s, the drift run")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.duration <= 10 or args.drift_duration <= 10:
        parser.error("--runs >= 1, and --duration and --drift-duration > 10 s (the RMS is over the last 10 s)")
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            print(f"run {k + 1} of {args.runs}: {args.duration:g} s", flush=True)
            runs.append(master_run(Path(tmp) / f"run{k}", args.duration))
            print(json.dumps(runs[-1]), flush=True)
        print(f"the drift run: {args.drift_duration:g} s", flush=True)
        drift = master_run(Path(tmp) / "drift", args.drift_duration)
        print(json.dumps(drift), flush=True)
    results = {"date": time.strftime("%Y-%m-%d"), "cpus": len(os.sched_getaffinity(0)), "runs": runs, "drift": drift}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 1 if any("error" in r for r in [*runs, drift]) else 0


if __name__ == "__main__":
    raise SystemExit(main())
