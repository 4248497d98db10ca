"""What authentication (--key) costs: per frame, on the bus, and in the HIL run.

    python -m bench.secoc [--runs 3] [--duration 20] [--frames 20000]

1. Per message, in this process: building (Encoder.frames) and checking (Decoder.decode) one
   WheelCmd and one Pose, with and without a key, classic and CAN FD, as the median of
   --frames.
2. HIL runs (`rhc-hil run --duration T`), alternated so that each sees the same host: on the
   fallback bus without and with --key, and with --key on a bit-timed CAN FD bus (500 kbit/s,
   data 2 Mbit/s): frames per second on the bus (from the processes' sent counts) and the bus
   load (classic: a classic 8-byte frame is 111 bits before stuffing, 135 at worst; FD: the
   bit-timed bus's own count), the controller's step p50/p99 and pose-to-command p50/p99
   (which includes signing the plan), the firmware's late loops and longest loop gap, and
   tracking.

Prints tables and writes bench/results/secoc.json (or --results FILE); the figures of the
wave-3 layout, before the reset binding and the single FD frame, are in secoc-wave3.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from rhc_hil.run import run_quietly, spec_of

RESULTS = Path(__file__).with_name("results") / "secoc.json"
WAVE3 = RESULTS.with_name("secoc-wave3.json")  # the wave-3 layout's figures
BITS_NOMINAL, BITS_WORST = 47 + 64, 55 + 80  # a classic 8-byte data frame with its interframe space
BITRATE = 500_000


def per_frame(frames: int) -> dict:
    """Median µs to build and to check one message, with and without a key."""
    from rhc_hil.bus.protocol import CMD_NAMES, Decoder, Encoder, peer_streams
    from rhc_hil.bus.secoc import Authenticator, Keyring, Verifier

    key = Keyring.from_master(os.urandom(16))
    cases = {"WheelCmd": ("Controller", "Firmware", {"Plan": 1, "Remaining": 3, "LeftSpeed": 2.5, "RightSpeed": -1.0,
                                                      "ActAt": 1.0}),
             "Pose": ("Firmware", "Controller", {"X": 0.1, "Y": -0.2, "Theta": 0.3})}
    out = {}
    for name, (sender, receiver, signals) in cases.items():
        for keyed, fd in ((False, False), (True, False), (True, True)):
            encoder = Encoder(1, Authenticator(key, sender, 1, 0) if keyed else None, fd=fd)
            verifier = Verifier(key, 1, peer_streams(receiver, frozenset({name})), CMD_NAMES) if keyed else None
            decoder = Decoder(1, accept=frozenset({name}), verifier=verifier, fd=fd)
            build, check = [], []
            for i in range(frames):
                now = i * 0.01
                t0 = time.perf_counter()
                msgs = encoder.frames(name, now, **signals)
                t1 = time.perf_counter()
                got = [decoder.decode(m, now) for m in msgs]
                t2 = time.perf_counter()
                assert any(got)
                build.append(t1 - t0)
                check.append(t2 - t1)
            out[f"{name} {'key' if keyed else 'no key'}{', FD' if fd else ''}"] = {
                "build_us_p50": statistics.median(build) * 1e6,
                                                             "check_us_p50": statistics.median(check) * 1e6,
                                                             "frames_per_message": len(msgs)}
    return out


VARIANTS = {"no key": (False, []), "key": (True, []),
            "key, FD 500k/2M": (True, ["--fd", "--bitrate", "500k", "--data-bitrate", "2M"])}


def hil_run(variant: str, duration: float, key: str, folder: Path) -> dict:
    """One `rhc-hil run` of a variant, and what it cost."""
    keyed, options = VARIANTS[variant]
    out = folder / variant.replace(" ", "_").replace(",", "").replace("/", "-")
    result = run_quietly(spec_of(["--duration", str(duration), "--no-telemetry", "--out", str(out), *options,
                                  *(["--key", key] if keyed else [])]))
    if not result.summary:
        raise SystemExit(f"bench.secoc: the {variant} run wrote no summary: {'; '.join(result.failures)}")
    summary = result.summary
    firmware = summary["firmware"]
    frames = sum(summary["frames_sent"].values()) + sum(firmware["frames_sent"].values())
    seconds = firmware["ended_at_s"]
    per_s = frames / seconds
    bus = summary.get("bus")
    return {"variant": variant, "frames_per_s": per_s,
            "bus_load_pct_nominal": bus["load_pct"] if bus else 100 * per_s * BITS_NOMINAL / BITRATE,
            "bus_load_pct_worst": bus["load_pct"] if bus else 100 * per_s * BITS_WORST / BITRATE,
            "step_us_p50": summary["step_time_us_p50"], "step_us_p99": summary["step_time_us_p99"],
            "pose_to_command_us_p50": summary["pose_to_command_us_p50"],
            "pose_to_command_us_p99": summary["pose_to_command_us_p99"],
            "firmware_loop_late": firmware["loop_late"], "firmware_loop_gap_max_ms": firmware["loop_gap_max_s"] * 1e3,
            "host_gap_max_ms": (summary.get("host") or {}).get("gap_max_s", 0.0) * 1e3,
            "rms_mm": summary["rms_position_error_m"] * 1e3, "max_mm": summary["max_position_error_m"] * 1e3}


# (label, keys, format, timed): a timed row is this run's only, since times from another
# day's host do not compare
ROWS = (("frames on the bus per second", ("frames_per_s",), "{:.0f}", False),
        ("load of a 500 kbit/s bus, %", ("bus_load_pct_nominal",), "{:.1f}", False),
        ("tracking RMS / max t >= 10 s, mm", ("rms_mm", "max_mm"), "{:.2f} / {:.2f}", False),
        ("pose-to-command p50, ms (signing the plan included)", ("pose_to_command_us_p50",), "{:.1f}", True))


def markdown(results: dict, before: dict) -> str:
    """The README's table: each variant's medians, wave 3's beside (`before`, the same bench
    on the earlier layout, another day: its counts only)."""
    columns = [("wave 3, no key", before["medians"]["no key"], False), ("wave 3, key", before["medians"]["key"], False),
               *((variant, medians, True) for variant, medians in results["medians"].items())]
    lines = ["| measured (`python -m bench.secoc`) | " + " | ".join(c for c, _, _ in columns) + " |",
             "|---|" + "---|" * len(columns)]
    for label, keys, fmt, timed in ROWS:
        scale = 1e-3 if keys[0].endswith("_us_p50") else 1.0
        cells = [fmt.format(*(m[k] * scale for k in keys)) if (now or not timed) else "-" for _, m, now in columns]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    per = results["per_message"]
    cells = ["-", "-", *(f"{per[f'WheelCmd {v}']['build_us_p50']:.0f} / {per[f'WheelCmd {v}']['check_us_p50']:.0f}"
                         for v in ("no key", "key", "key, FD"))]
    lines.append("| build / check one WheelCmd, us (median of 20000) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    """Measure, print, write."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="HIL runs with and without a key, each")
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--frames", type=int, default=20000)
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--markdown", action="store_true",
                        help="print the README's table of the results and of secoc-wave3.json, run nothing")
    args = parser.parse_args()
    if args.markdown:
        print(markdown(json.loads(Path(args.results).read_text()), json.loads(WAVE3.read_text())))
        return 0
    console = Console()
    frame_costs = per_frame(args.frames)
    table = Table(title="per message (median)")
    for column in ("message", "frames on the bus", "build µs", "check µs"):
        table.add_column(column, justify="right")
    for case, row in frame_costs.items():
        table.add_row(case, str(row["frames_per_message"]), f"{row['build_us_p50']:.1f}", f"{row['check_us_p50']:.1f}")
    console.print(table)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["RHC_HIL_STATE_DIR"] = str(Path(tmp) / "state")
        key = str(Path(tmp) / "key")
        subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", key], check=True, capture_output=True)
        order = list(VARIANTS)
        for i in range(args.runs):
            for variant in order[i % len(order):] + order[:i % len(order)]:  # each first in turn
                console.print(f"run {len(runs) + 1} of {len(order) * args.runs}: {variant}")
                runs.append(hil_run(variant, args.duration, key, Path(tmp) / f"run{len(runs)}"))
    columns = [k for k in runs[0] if k != "variant"]
    table = Table(title=f"HIL runs of {args.duration:g} s, alternated (medians of {args.runs})")
    table.add_column("quantity")
    for variant in VARIANTS:
        table.add_column(variant, justify="right")
    medians = {variant: {c: statistics.median(r[c] for r in runs if r["variant"] == variant) for c in columns}
               for variant in VARIANTS}
    for c in columns:
        table.add_row(c, *(f"{medians[v][c]:.2f}" for v in VARIANTS))
    console.print(table)
    Path(args.results).write_text(json.dumps({"per_message": frame_costs, "runs": runs, "medians": medians,
                                              "command": " ".join(sys.argv)}, indent=2) + "\n")
    console.print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
