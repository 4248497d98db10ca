"""`rhc-hil record --out FILE.mcap`: every telemetry message, with JSON schemas, and beside them
the same views the live bridge serves (rhc_hil.telemetry.scene: a scene per robot, its frame
and pose, Log lines, in Foxglove's well-known schemas), so that a recording opens in Foxglove
as the live view does.

`rhc-hil plot FILE.mcap` redraws the figures of a run (path, inputs, errors, torques)
from such a recording.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

from .scene import schema_of
from .schemas import SCHEMAS


class McapRecorder:
    """Writes Zenoh samples to MCAP: one channel per key expression, JSON with a schema; and
    their Foxglove views (rhc_hil.telemetry.views, with each robot's reference path and its
    processes' comings and goings when given the `session`), one channel per view topic
    (protobuf for the well-known types, with their descriptors as the schema; JSON with a JSON
    schema for ours)."""

    def __init__(self, path: Path, tag: str | None = None, session=None) -> None:
        from mcap.writer import Writer

        from .views import ViewFeed

        self._handle = path.open("wb")
        self._writer = Writer(self._handle)
        self._writer.start(profile="", library="rhc-hil")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}  # by schema name: ours "rhc-hil.<process>.<topic>", well-known "foxglove.*"
        self._channels: dict[str, int] = {}
        self._views: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.feed = ViewFeed(self._write_view, tag, session)
        self.feed.start()

    def _channel(self, key: str) -> int:
        channel = self._channels.get(key)
        if channel is not None:
            return channel
        parts = key.split("/")
        process, topic = (parts[2], parts[3]) if len(parts) == 4 else ("unknown", "unknown")
        schema = SCHEMAS.get((process, topic), {"type": "object"})
        name = schema.get("title", f"rhc-hil.{process}.{topic}")
        schema_id = self._schemas.get(name)
        if schema_id is None:
            schema_id = self._writer.register_schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            self._schemas[name] = schema_id
        channel = self._writer.register_channel(topic=key, message_encoding="json", schema_id=schema_id)
        self._channels[key] = channel
        return channel

    def _view_channel(self, name: str, message: object) -> int:
        channel = self._views.get(name)
        if channel is None:
            if isinstance(message, dict):
                schema_id = self._writer.register_schema(name=f"rhc-hil{name.replace('/', '.')}", encoding="jsonschema",
                                                         data=json.dumps(schema_of(name) or {}).encode())
                channel = self._writer.register_channel(topic=name, message_encoding="json", schema_id=schema_id)
            else:
                schema = message.get_schema()
                schema_id = self._schemas.get(schema.name)
                if schema_id is None:
                    schema_id = self._writer.register_schema(name=schema.name, encoding=schema.encoding,
                                                             data=bytes(schema.data))
                    self._schemas[schema.name] = schema_id
                channel = self._writer.register_channel(topic=name, message_encoding="protobuf", schema_id=schema_id)
            self._views[name] = channel
        return channel

    def on_sample(self, sample) -> None:
        """Write one sample and queue it for its views (called on Zenoh's threads)."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        now = time.time_ns()
        with self._lock:
            if self._handle.closed:
                return
            self._writer.add_message(channel_id=self._channel(key), log_time=now, data=data, publish_time=now)
            self.counts[key] = self.counts.get(key, 0) + 1
        self.feed.queue_payload(key, data)

    def _write_view(self, name: str, message: object, log_time: int) -> None:
        """The feed's sink: one view message, stamped at its payload's time."""
        encoded = json.dumps(message).encode() if isinstance(message, dict) else message.encode()
        with self._lock:
            if self._handle.closed:
                return
            self._writer.add_message(channel_id=self._view_channel(name, message), log_time=log_time, data=encoded,
                                     publish_time=log_time)
            self.counts[name] = self.counts.get(name, 0) + 1

    def close(self) -> None:
        """Write the views still queued, finish the file (summary, statistics) and close it."""
        self.feed.stop()
        with self._lock:
            self._writer.finish()
            self._handle.close()


def record_telemetry(out: Path, duration: float, zenoh_config: str | None, tag: str | None = None) -> dict:
    """Record rhc/** into the MCAP file `out` until `duration` (0: on), Ctrl-C or SIGTERM,
    with the Foxglove views (of the run `tag`'s robots only, if given); the count of
    messages by key and by view topic."""
    from .session import open_session

    out.parent.mkdir(parents=True, exist_ok=True)
    session = open_session(zenoh_config)
    recorder = McapRecorder(out, tag, session)
    sub = session.declare_subscriber("rhc/**", recorder.on_sample)
    tokens = session.liveliness().declare_subscriber("rhc/**", handler=recorder.feed.on_liveliness, history=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    end = time.monotonic() + duration if duration else None
    try:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            time.sleep(0.1)
        if stop.is_set():
            recorder.feed.wait_quiet()
    except KeyboardInterrupt:
        recorder.feed.wait_quiet()
    finally:
        sub.undeclare()
        tokens.undeclare()
        recorder.close()
        session.close()
    return recorder.counts


class RecordingError(ValueError):
    """A recording does not hold what was asked of it; the message is one line."""


def robots_in(path: Path) -> list[str]:
    """The robots whose controller state a recording holds, by name."""
    from mcap.reader import make_reader

    with path.open("rb") as handle:
        summary = make_reader(handle).get_summary()
    topics = [c.topic.split("/") for c in summary.channels.values()] if summary else []
    return sorted({parts[1] for parts in topics if len(parts) == 4 and parts[2:] == ["controller", "state"]})


def rows_from_mcap(path: Path, robot: str | None = None) -> list[dict]:
    """One robot's controller state messages as log rows (the columns plot_run needs), torques
    from its firmware. `robot` None: the recording's one robot (RecordingError if it holds
    several: runs side by side on one host are recorded together)."""
    from mcap.reader import make_reader

    if robot is None:
        names = robots_in(path)
        if len(names) > 1:
            raise RecordingError(f"{path} holds {len(names)} robots ({', '.join(names)}): choose one with --robot")
        robot = names[0] if names else None
    rows, torques = [], []
    with path.open("rb") as handle:
        for _, channel, message in make_reader(handle).iter_messages():
            parts = channel.topic.split("/")
            if len(parts) != 4 or parts[3] != "state" or parts[1] != robot:
                continue
            payload = json.loads(message.data)
            if parts[2] == "firmware":
                torques.append((message.log_time, payload["torques"]["left"], payload["torques"]["right"]))
            elif parts[2] == "controller" and "pose" in payload:
                rows.append({"log_time": message.log_time, "x": payload["pose"]["x"], "y": payload["pose"]["y"],
                             "x_ref": payload["ref"]["x"], "y_ref": payload["ref"]["y"],
                             "e1": payload["error"][0], "e2": payload["error"][1], "e3": payload["error"][2],
                             "v": payload["cmd"]["v"], "w": payload["cmd"]["w"]})
    if not rows:
        return rows
    start = rows[0]["log_time"]
    index = 0
    for row in rows:
        while index + 1 < len(torques) and torques[index + 1][0] <= row["log_time"]:
            index += 1
        row["torque_left"], row["torque_right"] = (torques[index][1:] if torques else (0.0, 0.0))
        row["t"] = (row.pop("log_time") - start) * 1e-9
    return rows
