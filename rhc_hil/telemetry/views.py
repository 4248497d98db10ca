"""Zenoh samples in, the Foxglove views of rhc_hil.telemetry.scene out, on a thread of their own.

Zenoh's threads only queue what comes (samples and liveliness tokens); one thread turns them
into messages and hands each to a sink, so that a slow sink costs the subscriber nothing. It
asks each robot's controller once for its whole reference path (rhc/<robot>/controller/config).
The live bridge's sink is a Foxglove server's channels; the recorder's is an MCAP file.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Callable

QUEUE_SAMPLES = 10_000  # samples waiting for the thread; beyond, the newest are counted and dropped


class ViewFeed:
    """Queues Zenoh samples and tokens; its thread calls `sink(topic, message, log_time_ns)`
    for each view, stamped at the payload's own time (a token's: when it came)."""

    def __init__(self, sink: Callable[[str, object, int], None], tag: str | None = None, session=None) -> None:
        from .scene import SceneBook

        self.sink = sink
        self.epoch_offset_s = time.time() - time.monotonic()
        self.book = SceneBook(self.epoch_offset_s, tag)
        self.session = session  # for the controllers' config queryables (the reference path)
        self.asked: set[str] = set()
        self.samples: queue.Queue = queue.Queue(maxsize=QUEUE_SAMPLES)
        self.dropped = 0
        self.logged = 0
        self.last_sample_at = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="foxglove-views", daemon=True)

    def start(self) -> None:
        """Start the thread that makes the views."""
        self._thread.start()

    def stop(self) -> None:
        """Make the views of what is queued, then stop the thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def on_sample(self, sample) -> None:
        """Queue one Zenoh sample (called on Zenoh's threads; never blocks)."""
        self.queue_payload(str(sample.key_expr), sample.payload.to_bytes())

    def queue_payload(self, key: str, data: bytes) -> None:
        """Queue one payload of `key` (never blocks)."""
        self._queue((key, data))

    def on_liveliness(self, sample) -> None:
        """Queue a liveliness token's coming or going (called on Zenoh's threads)."""
        self._queue((str(sample.key_expr), "DELETE" not in str(sample.kind), time.monotonic()))

    def _queue(self, item: tuple) -> None:
        self.last_sample_at = time.monotonic()
        try:
            self.samples.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def wait_quiet(self, quiet_s: float = 0.2, at_most_s: float = 1.0) -> None:
        """Wait until no sample came for `quiet_s` (at most `at_most_s`): on a stop, what the
        processes said as they ended (their liveliness tokens going) is still shown."""
        end = time.monotonic() + at_most_s
        while time.monotonic() < end and time.monotonic() - self.last_sample_at < quiet_s:
            time.sleep(0.02)

    def handle(self, key: str, data: bytes) -> int:
        """Sink the views of one payload, each at the payload's own time; how many."""
        try:
            payload = json.loads(data)
        except ValueError:
            return 0
        messages = self.book.on_payload(key, payload)
        if messages and key.endswith("/controller/health"):
            self._ask_path(key.split("/")[1])
        return self._sink(messages, payload["t"] if messages else 0.0)

    def _ask_path(self, robot: str) -> None:
        """Once per robot, its controller's reference path (rhc/<robot>/controller/config)."""
        if self.session is None or robot in self.asked:
            return
        self.asked.add(robot)
        for reply in self.session.get(f"rhc/{robot}/controller/config", timeout=2.0):
            if reply.ok is not None:
                try:
                    self.book.set_path(robot, json.loads(reply.ok.payload.to_bytes()).get("path_m", []))
                except (ValueError, TypeError):
                    pass

    def _sink(self, messages: list, t: float) -> int:
        log_time = int((t + self.epoch_offset_s) * 1e9)
        for name, message in messages:
            self.sink(name, message, log_time)
        self.logged += len(messages)
        return len(messages)

    def _work(self) -> None:
        while not (self._stop.is_set() and self.samples.empty()):
            try:
                item = self.samples.get(timeout=0.1)
            except queue.Empty:
                continue
            if len(item) == 3:  # a liveliness token: (key, alive, when)
                self._sink(self.book.on_liveliness(*item), item[2])
            else:
                self.handle(*item)
