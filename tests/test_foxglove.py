"""`rhc-hil foxglove` during a real two-robot run, heard by a plain WebSocket client that speaks
Foxglove's protocol (subprotocol foxglove.sdk.v1) and decodes every message with the schema
the server advertised; the drive's poses are heard on Zenoh by tests/plain_zenoh_check.py."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import websockets
from jsonschema import Draft202012Validator
from rhc_hil.bus.connect import free_port

from bench.foxglove import Subscriptions, message_class
from tests.hil_helpers import distance_to_path, rhc_hil

pytestmark = pytest.mark.slow
HERE = Path(__file__).parent
MESSAGE_DATA = 1  # the server's binary opcode of a message on a subscription


def protobuf_decoder(channel: dict):
    """The message class of a protobuf channel, built from the schema the server advertised."""
    return message_class(channel["schemaName"], base64.b64decode(channel["schema"]))


async def listen(url: str, seconds: float) -> tuple[dict, list[tuple[int, int, bytes]]]:
    """Every channel the server advertised (by id), and every message received (channel id,
    log time in ns, payload), subscribing to each channel as it is advertised."""
    channels: dict[int, dict] = {}
    subscriptions = Subscriptions()
    received: list[tuple[int, int, bytes]] = []
    end = time.monotonic() + seconds
    while True:  # until the run's bridge listens
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None)
            break
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        while time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
            except (TimeoutError, websockets.ConnectionClosed):  # the run's end stops its bridge
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op.get("op") == "advertise":
                    channels.update({c["id"]: c for c in op["channels"]})
                subscribe = subscriptions.answer(op)  # each new channel; once more, one refused as unknown
                if subscribe:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
            elif frame[0] == MESSAGE_DATA:
                subscription, log_time = struct.unpack_from("<IQ", frame, 1)
                received.append((subscriptions.channel_of[subscription], log_time, bytes(frame[13:])))
    return channels, received


def send_queue_to(server_port: int, client_port: int) -> int | None:
    """The bytes the server's socket to one client holds unsent (its Send-Q, from `ss`)."""
    listed = subprocess.run(["ss", "-tnH", "state", "established", f"( sport = :{server_port} )"],
                            capture_output=True, text=True).stdout
    for line in listed.splitlines():
        fields = line.split()
        if fields[-1].rsplit(":", 1)[-1] == str(client_port):
            return int(fields[1])
    return None


def test_a_live_two_robot_run_is_served_in_foxglove_s_schemas(tmp_path):
    """`rhc-hil run --robots 2 --foxglove PORT`: the run starts `rhc-hil foxglove` beside it.
    A second client subscribes to everything and then stops reading (its own OS process): the
    server's sends to it back up, and this client still gets every scene at the drive's rate."""
    port = free_port()
    checker = subprocess.Popen([sys.executable, str(HERE / "plain_zenoh_check.py"), "16", str(tmp_path / "plain.json")])
    run = stalled = None
    backed_up: list[int | None] = []
    try:
        run = rhc_hil("run", "--robots", "2", "--duration", "8", "--foxglove", str(port), "--out",
                      str(tmp_path / "run"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        stalled = subprocess.Popen([sys.executable, str(HERE / "stalled_ws_client.py"), str(port), "30"],
                                   stdout=subprocess.PIPE, text=True)

        def look() -> None:  # late in the run, what the server holds for the stalled client
            stalled_port = int(stalled.stdout.readline())
            time.sleep(6.0)
            backed_up.append(send_queue_to(port, stalled_port))

        looker = threading.Thread(target=look, daemon=True)
        looker.start()
        channels, received = asyncio.run(listen(f"ws://127.0.0.1:{port}", 15.0))
        assert run.wait(timeout=60) == 0, run.stderr.read()
        checker.wait(timeout=60)
        looker.join(timeout=30)
    finally:
        for proc in (run, checker, stalled):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=10)
    assert backed_up and backed_up[0] is not None and backed_up[0] > 0, backed_up  # the stall reached the server
    said = (tmp_path / "run" / "foxglove.out").read_text().splitlines()
    assert said[0].startswith(f"rhc-hil foxglove: serving on ws://127.0.0.1:{port}")
    assert said[-1].endswith(" 0 samples dropped"), said  # the run stopped it, and it said what it served
    fleet = json.loads((tmp_path / "run" / "fleet.json").read_text())
    by_topic = {c["topic"]: c for c in channels.values()}
    names = sorted({t.split("/")[1] for t in by_topic if t.count("/") >= 2} - {"host", "bus"})
    assert names == ["robot1", "robot2"], sorted(by_topic)  # the run's own robots, by their short names
    for name in names:
        assert by_topic.get(f"/{name}/scene", {}).get("schemaName") == "foxglove.SceneUpdate", sorted(by_topic)
        assert by_topic.get(f"/{name}/frame", {}).get("schemaName") == "foxglove.FrameTransform", sorted(by_topic)
    assert len(received) >= 100

    # every message decodes with its channel's advertised schema
    decoders = {cid: protobuf_decoder(c) for cid, c in channels.items() if c["encoding"] == "protobuf"}
    validators = {cid: Draft202012Validator(json.loads(c["schema"]))
                  for cid, c in channels.items() if c["encoding"] == "json"}
    decoded: dict[str, list] = {}
    for cid, _, data in received:
        if cid in decoders:
            message = decoders[cid].FromString(data)
        else:
            message = json.loads(data)
            validators[cid].validate(message)
        decoded.setdefault(channels[cid]["topic"], []).append(message)

    # the run's sentinel beside its robots: its worst lateness of each second
    lateness = decoded.get("/host/lateness", [])
    assert len(lateness) >= 5 and all(0.0 <= m["lateness_max_us"] < 1e6 for m in lateness), lateness[:3]

    # the drive's own poses on Zenoh, by robot and by the instant it sampled them (its clock)
    plain = json.loads((tmp_path / "plain.json").read_text())
    drive_poses: dict[str, dict[float, dict]] = {}
    for sample in plain["samples"]:
        parts = sample["key"].split("/")
        if parts[2:] == ["firmware", "state"]:
            short = parts[1].rsplit("-", 1)[0]  # robot<k>-<tag>: the run's tag is its only suffix
            drive_poses.setdefault(short, {})[round(sample["payload"]["t"], 6)] = sample["payload"]["pose"]
    epoch_offset_s = time.time() - time.monotonic()  # as the bridge measured it, on this host
    offsets = {}
    for name in names:
        frames = decoded[f"/{name}/frame"]
        assert all(f.parent_frame_id == "world" and f.child_frame_id == name for f in frames)
        dx, dy = frames[-1].translation.x, frames[-1].translation.y
        offsets[name] = (dx, dy)
        matched = 0
        updates = decoded[f"/{name}/scene"]
        # the drive's liveliness token goes as the run stops it, before the bridge: it leaves the scene
        assert [d.id for u in updates for d in u.deletions] == [name], name
        for update in (u for u in updates if u.entities):
            (entity,) = update.entities
            assert entity.frame_id in (name, "world")  # the world's until the robot's offset is known
            shift = (dx, dy) if entity.frame_id == name else (0.0, 0.0)
            t = entity.timestamp.seconds + entity.timestamp.nanos * 1e-9 - epoch_offset_s
            truth = next((pose for at, pose in drive_poses.get(name, {}).items() if abs(at - t) < 1e-3), None)
            if truth is None:
                continue
            arrow = entity.arrows[0].pose.position
            assert math.dist((arrow.x + shift[0], arrow.y + shift[1]), (truth["x"], truth["y"])) <= 0.01
            matched += 1
        assert matched >= 20, (name, matched)
        # the reference path its controller answered, drawn whole: the drive's last 2 s of trail lie
        # along it. Not a tracking bound (the runs read 1 mm): a path in the wrong frame, at the
        # wrong offset or cut short puts them decimetres off it
        last = [u for u in updates if u.entities][-1].entities[0]
        path = [(p.x + shift[0], p.y + shift[1]) for p in last.lines[2].points]
        assert len(path) >= 80, (name, len(path))
        late = [(p.x + shift[0], p.y + shift[1]) for p in last.lines[0].points][-20:]
        assert max(distance_to_path(point, path) for point in late) <= 0.01
        # every drive state sample of the time this client was served reached it as a scene
        stamps = [u.entities[0].timestamp for u in decoded[f"/{name}/scene"] if u.entities]
        first, last = (min(stamps, key=lambda s: (s.seconds, s.nanos)), max(stamps, key=lambda s: (s.seconds, s.nanos)))
        span = [first.seconds + first.nanos * 1e-9 - epoch_offset_s, last.seconds + last.nanos * 1e-9 - epoch_offset_s]
        sampled = [at for at in drive_poses[name] if span[0] - 1e-3 <= at <= span[1] + 1e-3]
        assert len(stamps) >= len(sampled) >= 50, (name, len(stamps), len(sampled))
    # the fleet's second robot's frame sits at its offset from the first
    placed = sorted(offsets.values())
    assert placed[0] == pytest.approx((0.0, 0.0), abs=1e-9)
    expected = sorted(tuple(r["offset_m"]) for r in fleet["robots"])
    assert placed == [pytest.approx(e, abs=1e-9) for e in expected], (placed, expected)


def test_a_run_whose_bridge_cannot_serve_stops_before_anything_drives(tmp_path):
    """--foxglove on a port that is taken: one line, exit 2, and no drive or controller started."""
    out = tmp_path / "o"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--duration", "2", "--foxglove",
                               str(taken.getsockname()[1]), "--out", str(out)], capture_output=True, text=True,
                              timeout=60)
    errors = [line for line in proc.stderr.splitlines() if "error" in line]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(errors) == 1 and "--foxglove" in errors[0] and "in use" in errors[0], proc.stderr
    assert not (out / "firmware.out").exists() and not (out / "controller.out").exists()
