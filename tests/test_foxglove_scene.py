"""The telemetry-to-Foxglove mapping (rhc_hil.telemetry.scene), and the bridge's command line."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from foxglove.messages import Log

from bench.foxglove import Subscriptions, message_class
from rhc_hil.telemetry.foxglove_bridge import exposure_warning
from rhc_hil.telemetry.scene import WORLD, SceneBook, schema_of, stamp

FW = {"t": 100.25, "pose": {"x": 3.0, "y": 1.0, "theta": 0.5}, "wheels": {"left": 1.0, "right": 2.0},
      "torques": {"left": 0.1, "right": 0.2}, "state": "RUNNING", "faults": 0, "applied_delay_s": 0.56}


def _read(message):
    """A well-known message as Foxglove reads it: its encoding, decoded with its own schema."""
    schema = message.get_schema()
    return message_class(schema.name, bytes(schema.data)).FromString(message.encode())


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


def test_the_reference_path_is_drawn_in_the_robot_s_frame_and_how_it_takes_frames_is_logged_once():
    book = SceneBook()
    keyed = _on(book, "rhc/r2/controller/health", {**_health([2.5, 0.0]), "authenticated": True}, "/log")
    assert [m.message for m in keyed] == ["controller: authenticated frames only (SecOC-shaped MACs)"]
    assert not _on(book, "rhc/r2/controller/health", {**_health([2.5, 0.0]), "authenticated": True}, "/log")
    book.set_path("r2", [[2.5, 0.0], [2.6, 0.1]])
    (scene,) = _on(book, "rhc/r2/firmware/state", FW, "/r2/scene")
    path = scene.entities[0].lines[2].points
    assert [(round(p.x, 9), round(p.y, 9)) for p in path] == [(0.0, 0.0), (0.1, 0.1)]


def test_a_refusal_cause_that_grows_is_logged_once_per_growth_and_a_drive_state_change_once():
    book = SceneBook()
    logs = _on(book, "rhc/r1/firmware/state", FW, "/log")
    assert len(logs) == 1 and "RUNNING" in logs[0].message
    assert not _on(book, "rhc/r1/firmware/state", FW, "/log")
    grown = _on(book, "rhc/r1/firmware/health", _health([0, 0], {"mac": 3}), "/log")
    assert len(grown) == 1 and "3 frame(s) refused: mac" in grown[0].message
    assert not _on(book, "rhc/r1/firmware/health", _health([0, 0], {"mac": 3}), "/log")


def test_a_drive_that_goes_leaves_the_scene_and_each_coming_and_going_is_logged_once():
    book = SceneBook(tag="ab12cd")
    joined = [_read(m) for t, m in book.on_liveliness("rhc/robot1-ab12cd/firmware", True, 5.0) if t == "/log"]
    assert [m.message for m in joined] == ["firmware joined"]
    assert book.on_liveliness("rhc/robot1-ab12cd/firmware", True, 5.5) == []  # the history replayed
    gone = dict(book.on_liveliness("rhc/robot1-ab12cd/firmware", False, 9.0))
    assert "LOST" in _read(gone["/log"]).message
    (deletion,) = _read(gone["/robot1/scene"]).deletions
    assert deletion.id == "robot1"
    assert book.on_liveliness("rhc/robot1-ff0000/firmware", False, 9.0) == []  # another run's


def test_an_intrusion_is_logged_as_an_error_when_it_begins():
    book = SceneBook()
    calm = _on(book, "rhc/r1/firmware/health", _health([0, 0]), "/log")
    alarmed = _on(book, "rhc/r1/firmware/health", {**_health([0, 0], {"mac": 9}), "intrusion": True}, "/log")
    again = _on(book, "rhc/r1/firmware/health", {**_health([0, 0], {"mac": 9}), "intrusion": True}, "/log")
    assert calm == [] and again == []
    assert any("INTRUSION" in m.message for m in alarmed)


def test_what_is_not_a_robot_s_telemetry_gives_no_message():
    book = SceneBook()
    assert book.on_payload("rhc/bus-ab12cd/wire/health", {"t": 1.0}) == []
    assert book.on_payload("rhc/r1/firmware/state", ["not", "an", "object"]) == []
    assert book.on_payload("elsewhere/r1/firmware/state", FW) == []
    assert book.on_payload("rhc/r1/controller/state", {"t": 1.0, "stale": True}) == []


def test_with_a_run_s_tag_only_its_robots_are_shown_each_by_its_short_name():
    book = SceneBook(tag="ab12cd")
    assert book.on_payload("rhc/robot1-ff0000/firmware/state", FW) == []  # another run's robot
    topics = {t for t, _ in book.on_payload("rhc/robot1-ab12cd/firmware/state", FW)}
    assert {"/robot1/scene", "/robot1/frame", "/robot1/pose", "/robot1/drive"} <= topics
    (scene,) = _on(book, "rhc/robot1-ab12cd/firmware/state", FW, "/robot1/scene")
    assert scene.entities[0].id == "robot1"


def test_the_run_s_bus_load_is_a_topic_of_its_own():
    wire = {"t": 1.0, "bitrate": 500000, "load_pct": 31.5, "load_pct_last_window": 40.2, "dropped": 3,
            "queue_delay_us_p99_worst": 812.0}
    assert SceneBook(tag="ab12cd").on_payload("rhc/bus-ff0000/wire/state", wire) == []  # another run's bus
    ((topic, load),) = SceneBook(tag="ab12cd").on_payload("rhc/bus-ab12cd/wire/state", wire)
    assert topic == "/bus/load" and load["load_pct_last_window"] == 40.2 and load["dropped_frames"] == 3
    assert SceneBook().on_payload("rhc/bus-ab12cd/wire/state", wire)[0][0] == "/bus-ab12cd/load"


def test_the_run_s_sentinel_lateness_is_the_host_s_topic_in_microseconds():
    status = {"t": 2.0, "sample_time_s": 0.1, "lateness_s_max": 0.0042, "gap_s_max": 0.0061, "periods": 20,
              "overruns": 1, "stalls_over_20ms": 0}
    assert SceneBook(tag="ab12cd").on_payload("rhc/host-ff0000/sentinel/state", status) == []  # another run's host
    ((topic, host),) = SceneBook(tag="ab12cd").on_payload("rhc/host-ab12cd/sentinel/state", status)
    assert topic == "/host/lateness" and host["lateness_max_us"] == pytest.approx(4200.0)
    assert host["gap_max_us"] == pytest.approx(6100.0) and (host["overruns"], host["periods"]) == (1, 20)
    assert set(host) <= set(schema_of(topic)["properties"])
    assert SceneBook().on_payload("rhc/host-ab12cd/sentinel/state", status)[0][0] == "/host-ab12cd/lateness"
    assert SceneBook().on_liveliness("rhc/host-ab12cd/sentinel", True, 1.0) == []  # the host is no robot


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


def test_the_shipped_layout_plots_only_fields_the_bridge_publishes():
    """docs/foxglove-layout.json against the topics and schemas of rhc_hil.telemetry.scene."""
    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    placed = json.dumps(layout["layout"])
    assert all(panel_id in placed for panel_id in panels)  # every panel is on the page
    kinds = {panel_id.split("!")[0] for panel_id in panels}
    assert {"3D", "Plot", "Log"} <= kinds
    for panel_id, config in panels.items():
        for path in config.get("paths", []):
            topic, field = path["value"].split(".", 1)
            schema = schema_of(topic)
            assert schema is not None and field in schema["properties"], (panel_id, path["value"])
        for topic in config.get("topics", {}):
            assert topic.endswith("/scene"), (panel_id, topic)
    assert panels["Log!log"]["topicToRender"] == "/log"


def test_a_client_asks_once_more_for_a_channel_the_server_refused_as_unknown():
    """foxglove-sdk sends an advertisement before it takes subscriptions to the channel: one
    that reaches it in between is refused, and the test clients ask for it again, once."""
    subscriptions = Subscriptions()
    first = subscriptions.answer({"op": "advertise", "channels": [{"id": 1}, {"id": 2}]})
    assert [s["channelId"] for s in first] == [1, 2] and len({s["id"] for s in first}) == 2
    assert subscriptions.answer({"op": "advertise", "channels": [{"id": 2}]}) == []  # already asked for
    (again,) = subscriptions.answer({"op": "status", "level": 2, "message": "Unknown channel ID: 2"})
    assert again["channelId"] == 2 and again["id"] not in {s["id"] for s in first}
    assert subscriptions.channel_of[again["id"]] == 2
    assert subscriptions.answer({"op": "status", "level": 2, "message": "Unknown channel ID: 2"}) == []  # once only
    assert subscriptions.answer({"op": "status", "level": 1, "message": "something else"}) == []


def test_the_server_takes_the_sdk_subprotocol_and_refuses_the_older_one():
    """foxglove-sdk's server speaks `foxglove.sdk.v1`; a client asking for the older
    `foxglove.websocket.v1` alone gets HTTP 400 (so our clients and docs name the new one)."""
    import asyncio

    import foxglove
    import websockets

    server = foxglove.start_server(host="127.0.0.1", port=0)

    async def subprotocol(asked: str) -> str:
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=[asked]) as ws:
            return ws.subprotocol

    try:
        assert asyncio.run(subprotocol("foxglove.sdk.v1")) == "foxglove.sdk.v1"
        with pytest.raises(websockets.InvalidStatus, match="400"):
            asyncio.run(subprotocol("foxglove.websocket.v1"))
    finally:
        server.stop()
