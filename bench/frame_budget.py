"""What one robot puts on a bus, frame by frame, and how an overloaded bus fails: by
priority, the lowest first. Two runs on the bit-timed fallback bus:

- one robot at the defaults, 500 kbit/s, 20 s: each of node 1's frames, its rate, its mean
  length in bits (stuff bits counted) and its share of the bus;
- 8 robots on 125 kbit/s, 20 s (they need about 300): per robot its frames on the wire, its
  drops, its worst id's queueing delay, its latency and its outcome.

    python -m bench.frame_budget

Writes bench/results/frame_budget.json and its two tables in docs/operations.md.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import tempfile
import time
from pathlib import Path

from rhc_hil.bus.protocol import database

from bench.docblock import Block, marker
from rhc_hil.run import run_quietly, spec_of

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "frame_budget.json"
DOC = ROOT / "docs" / "operations.md"
ONE = ["--bitrate", "500k", "--duration", "20", "--no-telemetry", "--no-figures"]
OVERLOAD = ["--robots", "8", "--bitrate", "125k", "--duration", "20", "--no-telemetry", "--no-figures"]
WHY = {  # what each frame is for (prose, not a figure)
    "Pose": "the pose the controller predicts from: at most 10 ms old at its step",
    "PoseTime": "the instant that pose was sampled (a classic frame has no room left)",
    "WheelState": "wheel speeds, so that anyone on the bus sees a stop within 20 ms",
    "WheelCmd": "the plan: h time-stamped moves each period",
    "CmdTiming": "when each move acted: the latency measurement",
    "Heartbeat": "state, faults and the drive's send time",
    "Encoder": "wheel positions, odometry for an observer",
    "Torques": "telemetry",
}


@functools.cache
def _names() -> dict[int, str]:
    """Each message by its command, the low 5 bits of its id (the node is above them)."""
    return {m.frame_id & 0x1F: m.name for m in database().messages}


def _name(ident: str) -> str:
    """The message an id carries."""
    return _names().get(int(ident, 16) & 0x1F, ident)


def _node(ident: str) -> int:
    return int(ident, 16) >> 5


def one_block(results: dict) -> str:
    """Node 1's frames, the heaviest first."""
    bus = results["one"]["bus"]
    elapsed = bus["elapsed_s"]
    rows = sorted(((ident, c) for ident, c in bus["per_id"].items() if _node(ident) == 1),
                  key=lambda item: -item[1]["bits"])
    lines = ["| frame (node 1) | rate | bits, measured mean | kbit/s | why it exists |", "|---|---|---|---|---|"]
    for ident, c in rows:
        lines.append(f"| {_name(ident)} {ident} | {c['frames'] / elapsed:.0f} /s | {c['bits'] / c['frames']:.0f} | "
                     f"{c['bits'] / elapsed / 1e3:.1f} | {WHY.get(_name(ident), '')} |")
    frames, bits = sum(c["frames"] for _, c in rows), sum(c["bits"] for _, c in rows)
    lines.append(f"| all | {frames / elapsed:.0f} /s | {bits / frames:.0f} | {bits / elapsed / 1e3:.0f} | "
                 f"{100 * bits / elapsed / bus['bitrate']:.1f} % of {bus['bitrate'] / 1e3:g} kbit/s |")
    return "\n".join(lines + ["", f"`rhc-hil run {' '.join(results['one']['options'])}`, {results['date']}."])


def overload_block(results: dict) -> str:
    """Per robot of the overloaded fleet, lowest id first."""
    run = results["overload"]
    bus, robots = run["bus"], run["fleet"]["robots"]
    lines = ["| robot | its frames on the wire | dropped | its worst id's queueing p99 | latency measured (p99) | "
             "outcome |", "|---|---|---|---|---|---|"]
    for robot in robots:
        ids = [c for ident, c in bus["per_id"].items() if _node(ident) == robot["node"]]
        delays = [c["queue_delay_us_p99"] for c in ids if c["queue_delay_us_p99"] is not None]
        measured, p99 = robot["latency_measured_s"], robot["latency_s_p99"]
        latency = "-" if measured is None else f"{measured * 1e3:.0f} ms"
        latency += "" if measured is None or p99 is None else f" ({p99 * 1e3:.0f})"
        outcome = (f"fails: \"{robot['failures'][0].rsplit('error: ', 1)[-1].split(':')[0]}\"" if robot["failures"]
                   else f"tracks, {robot['rms_position_error_m'] * 1e3:.2f} mm RMS")
        worst = f"{max(delays) / 1e3:.1f} ms" if delays else "-"
        lines.append(f"| {robot['robot']} | {sum(c['frames'] for c in ids)} | {sum(c['dropped'] for c in ids)} | "
                     f"{worst} | {latency} | {outcome} |")
    return "\n".join(lines + ["", f"`rhc-hil run {' '.join(run['options'])}`: the bus at {bus['load_pct']:.1f} %, "
                              f"exit {run['exit_code']}; {results['date']}."])


BLOCKS = (Block("frame_budget", DOC, *marker("frame_budget", "python -m bench.frame_budget",
                                             "bench/results/frame_budget.json"), RESULTS, one_block),
          Block("overload", DOC, *marker("overload", "python -m bench.frame_budget", "bench/results/frame_budget.json"),
                RESULTS, overload_block))


def main(argv: list[str] | None = None) -> int:
    """Both runs; the JSON and the tables."""
    argparse.ArgumentParser(prog="python -m bench.frame_budget", description=__doc__.split("\n\n")[0]).parse_args(argv)
    results: dict = {"date": time.strftime("%Y-%m-%d")}
    with tempfile.TemporaryDirectory() as tmp:
        for name, options in (("one", ONE), ("overload", OVERLOAD)):
            print(f"{name}: rhc-hil run {' '.join(options)}", flush=True)
            out = Path(tmp) / name
            result = run_quietly(spec_of([*options, "--out", str(out)]))
            try:
                bus = json.loads((out / "bus.json").read_text())
            except (OSError, ValueError):
                print(f"bench.frame_budget: the {name} run left no bus.json: {'; '.join(result.failures)}",
                      file=sys.stderr)
                return 1
            results[name] = {"options": options, "exit_code": result.exit_code, "bus": bus,
                             "fleet": result.summary if name == "overload" else None,
                             "failures": list(result.failures)}
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    for block in BLOCKS:
        block.write()
    print(f"wrote {RESULTS} and its tables in {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
