"""The Foxglove bridge's cost: its CPU while it serves a run of 1 and of 8 robots to a client
that takes every channel, and the tracking of the runs beside it; and the scene of the
largest run drawn from its recording.

    python -m bench.foxglove [--robots 1,8] [--duration 20]

For each fleet size: `rhc-hil foxglove` on a free port, a WebSocket client (subprotocol
foxglove.sdk.v1) in this process subscribed to every channel it advertises, and the run
(rhc_hil.run.run) with telemetry on. The bridge's CPU is its user + system time from /proc
over the run's wall time. `rhc-hil record` records the largest run too, and the last scene
of each robot in that MCAP (decoded with the descriptors it holds) is drawn into
docs/figures/foxglove-scene.png. Writes bench/results/foxglove.json and its table in
docs/operations.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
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
FIGURE = ROOT / "docs" / "figures" / "foxglove-scene.png"
BEGIN, END = marker("foxglove", "python -m bench.foxglove", "bench/results/foxglove.json")


def message_class(name: str, descriptors: bytes):
    """The protobuf message class `name` from a serialised FileDescriptorSet (the schema a
    Foxglove server advertises, or an MCAP holds, for a well-known type)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(descriptors).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def draw_scene(recording: Path, png: Path) -> int:
    """Each robot's last scene in `recording` (its driven trail, its reference's trail, its
    whole path and its arrow, placed by its frame's transform), drawn into `png`; how many robots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mcap.reader import make_reader

    scenes, frames, classes = {}, {}, {}
    with recording.open("rb") as handle:
        for schema, channel, message in make_reader(handle).iter_messages():
            if schema is None or schema.name not in ("foxglove.SceneUpdate", "foxglove.FrameTransform"):
                continue
            kind = classes.setdefault(schema.name, message_class(schema.name, schema.data))
            decoded = kind.FromString(message.data)
            if schema.name == "foxglove.SceneUpdate":
                if decoded.entities:  # not the deletion of a robot whose drive went
                    scenes[channel.topic] = decoded
            else:
                frames[decoded.child_frame_id] = (decoded.translation.x, decoded.translation.y)
    fig, ax = plt.subplots(figsize=(10, 5.5))
    for _, update in sorted(scenes.items()):
        for entity in update.entities:
            dx, dy = frames.get(entity.frame_id, (0.0, 0.0)) if entity.frame_id != "world" else (0.0, 0.0)
            trail, reference, path = entity.lines[0].points, entity.lines[1].points, entity.lines[2].points
            ax.plot([p.x + dx for p in path], [p.y + dy for p in path], color="0.6", lw=0.8, ls="--")
            ax.plot([p.x + dx for p in reference], [p.y + dy for p in reference], color="tab:orange", lw=4,
                    alpha=0.45)
            ax.plot([p.x + dx for p in trail], [p.y + dy for p in trail], color="tab:blue", lw=1.5)
            pose = entity.arrows[0].pose
            heading = 2 * math.atan2(pose.orientation.z, pose.orientation.w)
            ax.quiver(pose.position.x + dx, pose.position.y + dy, math.cos(heading), math.sin(heading),
                      color="tab:blue", scale=25, width=0.005)
            ax.annotate(entity.id, (dx, dy + 1.08), ha="center", va="bottom", fontsize=8)
    ax.plot([], [], color="tab:blue", label="driven trail (the drive's poses)")
    ax.plot([], [], color="tab:orange", lw=4, alpha=0.45, label="reference's trail")
    ax.plot([], [], color="0.6", lw=0.8, ls="--", label="whole reference path (its controller's answer)")
    ax.set_aspect("equal")
    ax.set_xlabel("x in world (m)")
    ax.set_ylabel("y in world (m)")
    ax.set_title(f"The Foxglove scene of {len(scenes)} robots, drawn from their rhc-hil record MCAP")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=8)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return len(scenes)


class Subscriptions:
    """A Foxglove client's subscriptions to every channel a server advertises.

    foxglove-sdk's server sends a channel's advertisement before it takes subscriptions to the
    channel, so a subscription that reaches it in between is refused with the status "Unknown
    channel ID: N"; such a channel is asked for once more. `channel_of` maps each subscription
    id to its channel id."""

    UNKNOWN = "Unknown channel ID: "

    def __init__(self) -> None:
        self.channel_of: dict[int, int] = {}
        self.retried: set[int] = set()

    def answer(self, op: dict) -> list[dict]:
        """The subscriptions to send for one of the server's JSON messages (none: send nothing)."""
        if op.get("op") == "advertise":
            wanted = [c["id"] for c in op["channels"] if c["id"] not in self.channel_of.values()]
        elif op.get("op") == "status" and str(op.get("message", "")).startswith(self.UNKNOWN):
            channel = int(op["message"].removeprefix(self.UNKNOWN))
            wanted = [] if channel in self.retried else [channel]
            self.retried.update(wanted)
        else:
            return []
        first = max(self.channel_of, default=0) + 1
        subscriptions = [{"id": first + i, "channelId": channel} for i, channel in enumerate(wanted)]
        self.channel_of.update({s["id"]: s["channelId"] for s in subscriptions})
        return subscriptions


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

        subscriptions = Subscriptions()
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
                    self.channels += len(op["channels"]) if op.get("op") == "advertise" else 0
                    subs = subscriptions.answer(op)
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    self.messages += 1


def measure(robots: int, duration_s: float, tmp: Path, recording: Path | None = None) -> dict:
    """One run of `robots` robots beside the bridge and its client (and `rhc-hil record` into
    `recording`, if given): the figures."""
    port = free_port()
    bridge = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "foxglove", "--port", str(port)],
                              stdout=subprocess.PIPE, text=True)
    recorder = None if recording is None else subprocess.Popen(
        [sys.executable, "-m", "rhc_hil.cli", "record", "--out", str(recording)], stdout=subprocess.DEVNULL)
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
        for proc in (recorder, bridge):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=10)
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
    return "\n".join(lines + ["", f"One run of {results['duration_s']:g} s each, a client taking every channel, "
                                  f"`rhc-hil record` beside the largest (`python -m bench.foxglove`, "
                                  f"{results['date']})."])


def main(argv: list[str] | None = None) -> int:
    """Measure each fleet size; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.foxglove", description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", default="1,8", help="comma-separated fleet sizes")
    parser.add_argument("--duration", type=float, default=20.0, help="s per run")
    args = parser.parse_args(argv)
    runs = []
    sizes = [int(n) for n in args.robots.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        recording = Path(tmp) / "largest.mcap"
        for robots in sizes:
            row = measure(robots, args.duration, Path(tmp), recording if robots == max(sizes) else None)
            print(f"{robots} robots: bridge {row['bridge_cpu_pct_of_a_core']:.1f} % of a core, "
                  f"{row['messages_to_client']} messages, exit {row['exit_code']}", flush=True)
            if row["exit_code"] != 0:
                print(f"python -m bench.foxglove: the run of {robots} robots failed", file=sys.stderr)
                return 1
            runs.append(row)
        drawn = draw_scene(recording, FIGURE)
        print(f"drew the scenes of {drawn} robots from the recording into {FIGURE}")
    results = {"date": time.strftime("%Y-%m-%d"), "duration_s": args.duration, "runs": runs,
               "figure": {"file": str(FIGURE.relative_to(ROOT)), "robots": drawn}}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
