"""The telemetry-to-Foxglove mapping (rhc_hil.telemetry.scene), and the bridge's command line."""

from __future__ import annotations

import socket
import subprocess
import sys

from foxglove.messages import Log
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from rhc_hil.telemetry.foxglove_bridge import exposure_warning
from rhc_hil.telemetry.scene import WORLD, SceneBook, stamp

FW = {"t": 100.25, "pose": {"x": 3.0, "y": 1.0, "theta": 0.5}, "wheels": {"left": 1.0, "right": 2.0},
      "torques": {"left": 0.1, "right": 0.2}, "state": "RUNNING", "faults": 0, "applied_delay_s": 0.56}


def _read(message):
    """A well-known message as Foxglove reads it: its encoding, decoded with its own schema."""
    schema = message.get_schema()
    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(bytes(schema.data)).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(message.encode())


def _on(book, key, payload, topic):
    """The decoded messages of one payload on one Foxglove topic."""
    return [_read(m) for t, m in book.on_payload(key, payload) if t == topic]


def _health(offset, causes=None):
    return {"t": 100.0, "offset_m": offset, "refusals_by_cause": causes or {}, "intrusion": False, "intrusions": 0}


def test_the_robot_is_drawn_in_the_world_until_its_offset_is_known_then_in_its_own_frame():
    book = SceneBook(epoch_offset_s=1000.0)
    (first,) = _on(book, "rhc/r2/firmware/state", FW, "/r2/scene")
    (entity,) = first.entities
    assert entity.frame_id == WORLD
    arrow = entity.arrows[0].pose.position
    assert (arrow.x, arrow.y) == (3.0, 1.0)
    assert (entity.timestamp.seconds, entity.timestamp.nanos) == (1100, 250_000_000)  # t + the epoch offset

    frames = _on(book, "rhc/r2/controller/health", _health([2.5, 0.0]), "/r2/frame")
    assert frames and (frames[0].translation.x, frames[0].translation.y) == (2.5, 0.0)
    (second,) = _on(book, "rhc/r2/firmware/state", {**FW, "t": 100.35}, "/r2/scene")
    (entity,) = second.entities
    assert entity.frame_id == "r2"
    arrow = entity.arrows[0].pose.position
    assert (arrow.x, arrow.y) == (0.5, 1.0)  # the world pose less the frame's offset
    trail = entity.lines[0].points
    assert [(p.x, p.y) for p in trail] == [(0.5, 1.0), (0.5, 1.0)]  # both samples, redrawn in the robot's frame


def test_a_refusal_cause_that_grows_is_logged_once_per_growth_and_a_drive_state_change_once():
    book = SceneBook()
    logs = _on(book, "rhc/r1/firmware/state", FW, "/log")
    assert len(logs) == 1 and "RUNNING" in logs[0].message
    assert not _on(book, "rhc/r1/firmware/state", FW, "/log")
    grown = _on(book, "rhc/r1/firmware/health", _health([0, 0], {"mac": 3}), "/log")
    assert len(grown) == 1 and "3 frame(s) refused: mac" in grown[0].message
    assert not _on(book, "rhc/r1/firmware/health", _health([0, 0], {"mac": 3}), "/log")


def test_what_is_not_a_robot_s_telemetry_gives_no_message():
    book = SceneBook()
    assert book.on_payload("rhc/bus-ab12cd/wire/state", {"t": 1.0}) == []
    assert book.on_payload("rhc/r1/firmware/state", ["not", "an", "object"]) == []
    assert book.on_payload("elsewhere/r1/firmware/state", FW) == []
    assert book.on_payload("rhc/r1/controller/state", {"t": 1.0, "stale": True}) == []


def test_a_stamp_never_carries_a_whole_second_in_its_nanoseconds():
    ts = _read(Log(timestamp=stamp(1.9999999999))).timestamp
    assert (ts.seconds, ts.nanos) == (2, 0)


def _foxglove(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", "foxglove", *args], capture_output=True, text=True,
                          timeout=60)


def test_a_bad_or_taken_port_is_one_line_and_exit_2():
    bad = _foxglove("--port", "70000")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "port" in bad.stderr
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = _foxglove("--port", str(taken.getsockname()[1]), "--duration", "1")
    assert busy.returncode == 2, busy.stderr
    assert len(busy.stderr.strip().splitlines()) == 1 and "in use" in busy.stderr, busy.stderr


def test_a_bind_address_other_than_loopback_is_said_to_expose_the_robots():
    assert exposure_warning("127.0.0.1") is None and exposure_warning("::1") is None
    assert exposure_warning("localhost") is None and exposure_warning("127.0.0.2") is None
    for host in ("0.0.0.0", "192.168.1.5", "robot-host.lan"):
        assert "anyone who can reach it can watch" in exposure_warning(host)
