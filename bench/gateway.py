"""The latency the injection gateway itself adds, measured end to end.

    python -m bench.gateway [--frames 2000] [--rate 200]

Two fallback servers, A and B, with `rhc-hil inject --from A --to B` (no impairment)
between them. A sender on A sends frames with a counter in the payload at --rate Hz; one
receiver on A (the direct hop) and one on B (through the gateway) stamp each frame on
CLOCK_MONOTONIC, shared by every process on this host. The gateway's cost is the
difference of the two, frame by frame, taken in the same run. Prints a table and writes
bench/results/gateway.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
from rhc_hil.bus.connect import free_port, open_bus, start_fallback_server
from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "gateway.json"
BENCH_ID = 0x7F0  # a node no robot uses (node 63, cmd 0x10): the firmware never runs here


def _listen(bus: can.BusABC, arrivals: dict[int, float], stop: threading.Event) -> None:
    while not stop.is_set():
        msg = bus.recv(timeout=0.05)
        if msg is not None and msg.arbitration_id == BENCH_ID:
            arrivals[struct.unpack_from("<I", msg.data)[0]] = time.monotonic()


def measure(frames: int, rate_hz: float) -> dict:
    """Send `frames` counter frames on A; the one-way times direct and through the gateway, in us."""
    port_a, port_b = free_port(), free_port()
    servers = [start_fallback_server(port_a), start_fallback_server(port_b)]
    gateway = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "inject", "--from", f"remote:127.0.0.1:{port_a}",
                                "--to", f"remote:127.0.0.1:{port_b}"], stdout=subprocess.DEVNULL)
    buses = {name: open_bus("remote", f"127.0.0.1:{port}") for name, port in
             (("sender", port_a), ("direct", port_a), ("gateway", port_b))}
    arrivals: dict[str, dict[int, float]] = {"direct": {}, "gateway": {}}
    stop = threading.Event()
    listeners = [threading.Thread(target=_listen, args=(buses[name], arrivals[name], stop), daemon=True)
                 for name in arrivals]
    try:
        for thread in listeners:
            thread.start()
        time.sleep(2.0)  # the gateway process opens both buses
        sent: dict[int, float] = {}
        start = time.monotonic()
        for counter in range(frames):
            pause = start + counter / rate_hz - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            sent[counter] = time.monotonic()
            buses["sender"].send(can.Message(arbitration_id=BENCH_ID, is_extended_id=False,
                                             data=struct.pack("<I", counter) + bytes(4)))
        time.sleep(0.5)
    finally:
        stop.set()
        for thread in listeners:
            thread.join(timeout=2)
        for bus in buses.values():
            bus.shutdown()
        for proc in (gateway, *servers):
            proc.terminate()
            proc.wait(timeout=10)
    both = [c for c in sent if c in arrivals["direct"] and c in arrivals["gateway"]]
    direct = [(arrivals["direct"][c] - sent[c]) * 1e6 for c in both]
    through = [(arrivals["gateway"][c] - sent[c]) * 1e6 for c in both]
    added = [t - d for t, d in zip(through, direct, strict=True)]
    row = {"frames_sent": frames, "frames_through_both": len(both), "rate_hz": rate_hz}
    for name, values in (("direct_us", direct), ("through_gateway_us", through), ("gateway_adds_us", added)):
        row[f"{name}_p50"] = statistics.median(values)
        row[f"{name}_p99"] = float(np.percentile(values, 99))
    return row


def main(argv: list[str] | None = None) -> int:
    """Measure, tabulate, write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.gateway")
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--rate", type=float, default=200.0, help="frames per second")
    args = parser.parse_args(argv)
    row = measure(args.frames, args.rate)
    table = Table(title=f"One-way frame latency on the fallback bus, {row['frames_through_both']} frames "
                        f"at {args.rate:g} Hz, one run")
    for column in ("path", "p50 (us)", "p99 (us)"):
        table.add_column(column, justify="right" if column != "path" else "left")
    for label, key in (("direct (A -> A)", "direct_us"), ("through the gateway (A -> B)", "through_gateway_us"),
                       ("added by the gateway, per frame", "gateway_adds_us")):
        table.add_row(label, f"{row[key + '_p50']:.0f}", f"{row[key + '_p99']:.0f}")
    Console().print(table)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(row, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
