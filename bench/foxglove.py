"""The Foxglove bridge's cost: its CPU while it serves a run of 1 and of 8 robots to a client
that takes every channel, and the tracking of the runs beside it.

    python -m bench.foxglove [--robots 1,8] [--duration 20]

For each fleet size: `rhc-hil foxglove` on a free port, a WebSocket client (subprotocol
foxglove.sdk.v1) in this process subscribed to every channel it advertises, and the run
(rhc_hil.run.run) with telemetry on. The bridge's CPU is its user + system time from /proc
over the run's wall time. Writes bench/results/foxglove.json and its table in
docs/operations.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from rhc_hil.bus.connect import free_port

from bench.docblock import marker, publish
from rhc_hil.fleet import process_cpu_s
from rhc_hil.run import run_quietly, spec_of

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "foxglove.json"
DOC = ROOT / "docs" / "operations.md"
BEGIN, END = marker("foxglove", "python -m bench.foxglove", "bench/results/foxglove.json")


class Client(threading.Thread):
    """A Foxglove WebSocket client that subscribes to every channel and counts what comes."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url, self.messages, self.channels = url, 0, 0
        self.done = threading.Event()

    def run(self) -> None:
        asyncio.run(self._listen())

    async def _listen(self) -> None:
        import websockets

        async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            while not self.done.is_set():
                try:
                    frame = await asyncio.wait_for(ws.recv(), timeout=0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    return
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op.get("op") == "advertise":
                        subs = [{"id": c["id"], "channelId": c["id"]} for c in op["channels"]]
                        self.channels += len(subs)
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    self.messages += 1


def measure(robots: int, duration_s: float, tmp: Path) -> dict:
    """One run of `robots` robots beside the bridge and its client: the figures."""
    port = free_port()
    bridge = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "foxglove", "--port", str(port)],
                              stdout=subprocess.PIPE, text=True)
    try:
        bridge.stdout.readline()  # it serves
        client = Client(f"ws://127.0.0.1:{port}")
        client.start()
        cpu_before, began = process_cpu_s(bridge.pid), time.monotonic()
        result = run_quietly(spec_of(["--robots", str(robots), "--duration", f"{duration_s:g}",
                                      "--out", str(tmp / f"run{robots}")]))
        wall_s = time.monotonic() - began
        cpu_used_s = process_cpu_s(bridge.pid) - cpu_before
        client.done.set()
        client.join(timeout=5)
    finally:
        bridge.terminate()
        bridge.wait(timeout=10)
    folders = [tmp / f"run{robots}"] if robots == 1 else [tmp / f"run{robots}" / f"robot{k}"
                                                           for k in range(1, robots + 1)]
    rms = [json.loads((f / "summary.json").read_text()).get("rms_position_error_last10s_m") for f in folders]
    return {"robots": robots, "exit_code": result.exit_code, "wall_s": round(wall_s, 2),
            "bridge_cpu_s": round(cpu_used_s, 3), "bridge_cpu_pct_of_a_core": round(100 * cpu_used_s / wall_s, 2),
            "messages_to_client": client.messages, "channels": client.channels,
            "rms_last10s_m_worst": max(r for r in rms if r is not None) if any(r is not None for r in rms) else None}


def doc_block(results: dict) -> str:
    """The bridge's cost, a row per fleet size."""
    lines = ["| robots | bridge CPU (% of one core) | messages to the client | channels "
             "| worst robot's RMS, last 10 s |",
             "|---|---|---|---|---|"]
    for row in results["runs"]:
        rms = row["rms_last10s_m_worst"]
        lines.append(f"| {row['robots']} | {row['bridge_cpu_pct_of_a_core']:.1f} % | {row['messages_to_client']} "
                     f"| {row['channels']} | {'-' if rms is None else f'{rms * 1e3:.2f} mm'} |")
    return "\n".join(lines + ["", f"One run of {results['duration_s']:g} s each, a client taking every channel "
                                  f"(`python -m bench.foxglove`, {results['date']})."])


def main(argv: list[str] | None = None) -> int:
    """Measure each fleet size; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.foxglove", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="1,8", help="comma-separated fleet sizes")
    parser.add_argument("--duration", type=float, default=20.0, help="s per run")
    args = parser.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for robots in (int(n) for n in args.robots.split(",")):
            row = measure(robots, args.duration, Path(tmp))
            print(f"{robots} robots: bridge {row['bridge_cpu_pct_of_a_core']:.1f} % of a core, "
                  f"{row['messages_to_client']} messages, exit {row['exit_code']}", flush=True)
            if row["exit_code"] != 0:
                print(f"python -m bench.foxglove: the run of {robots} robots failed", file=sys.stderr)
                return 1
            runs.append(row)
    results = {"date": time.strftime("%Y-%m-%d"), "duration_s": args.duration, "runs": runs}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
