"""`rhc-hil foxglove`: the rig's telemetry served live to Foxglove over its WebSocket
protocol, in its well-known schemas (rhc_hil.telemetry.scene).

Its own process, fed only by Zenoh: it subscribes to rhc/** and never reaches a control loop.
Zenoh's threads only queue the samples; one thread turns them into messages and logs them, so
a slow Foxglove client costs the subscriber nothing (the SDK gives each client its own queue).
"""

from __future__ import annotations

import json
import queue
import threading
import time

SERVING = "rhc-hil foxglove: serving on ws://"  # the bridge's first line, once it listens
QUEUE_SAMPLES = 10_000  # samples waiting for the bridge's thread; beyond, the oldest are counted and dropped


def exposure_warning(host: str) -> str | None:
    """The line to say when `host` is not a loopback address (None when it is)."""
    import ipaddress

    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    return None if loopback else (f"rhc-hil foxglove: listening on {host}, not loopback: anyone who can reach it "
                                  "can watch the robots")


class FoxgloveBridge:
    """Zenoh samples in, Foxglove channels out: one channel per (robot, view), made on first use."""

    def __init__(self, tag: str | None = None, session=None, context=None) -> None:
        from .scene import SceneBook

        self.epoch_offset_s = time.time() - time.monotonic()
        self.book = SceneBook(self.epoch_offset_s, tag)
        self.context = context
        self.session = session  # for the controllers' config queryables (the reference path)
        self.asked: set[str] = set()
        self.channels: dict[str, object] = {}
        self.samples: queue.Queue = queue.Queue(maxsize=QUEUE_SAMPLES)
        self.dropped = 0
        self.logged = 0
        self.last_sample_at = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="foxglove-bridge", daemon=True)

    def start(self) -> None:
        """Start the thread that logs the messages."""
        self._thread.start()

    def stop(self) -> None:
        """Log what is queued, then stop the thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def on_sample(self, sample) -> None:
        """Queue one Zenoh sample (called on Zenoh's threads; never blocks)."""
        self._queue((str(sample.key_expr), sample.payload.to_bytes()))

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

    def _channel(self, name: str, message: object):
        channel = self.channels.get(name)
        if channel is None:
            import foxglove
            import foxglove.channels as typed

            from .scene import schema_of

            if isinstance(message, dict):
                channel = foxglove.Channel(name, schema=schema_of(name) or {"type": "object"},
                                           message_encoding="json", context=self.context)
            else:
                kind = getattr(typed, f"{type(message).__name__}Channel")
                channel = kind(name, context=self.context)
            self.channels[name] = channel
        return channel

    def handle(self, key: str, data: bytes) -> int:
        """Log the messages of one sample, each at the payload's own time; how many."""
        try:
            payload = json.loads(data)
        except ValueError:
            return 0
        messages = self.book.on_payload(key, payload)
        if messages and key.endswith("/controller/health"):
            self._ask_path(key.split("/")[1])
        return self._log(messages, payload["t"] if messages else 0.0)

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

    def _log(self, messages: list, t: float) -> int:
        log_time = int((t + self.epoch_offset_s) * 1e9)
        for name, message in messages:
            self._channel(name, message).log(message, log_time=log_time)
        self.logged += len(messages)
        return len(messages)

    def _work(self) -> None:
        while not (self._stop.is_set() and self.samples.empty()):
            try:
                item = self.samples.get(timeout=0.1)
            except queue.Empty:
                continue
            if len(item) == 3:  # a liveliness token: (key, alive, when)
                self._log(self.book.on_liveliness(*item), item[2])
            else:
                self.handle(*item)


def serve(host: str, port: int, zenoh_config: str | None, duration: float, tag: str | None = None,
          say=print) -> int:
    """Serve the telemetry on ws://host:port until `duration` (0: on) or Ctrl-C; with `tag`,
    one run's robots only, by their short names (rhc_hil.telemetry.scene.SceneBook)."""
    import foxglove

    from .session import open_session

    server = foxglove.start_server(name="rhc-hil", host=host, port=port)
    session = open_session(zenoh_config)
    bridge = FoxgloveBridge(tag, session)
    bridge.start()
    subscriber = session.declare_subscriber("rhc/**", bridge.on_sample)
    tokens = session.liveliness().declare_subscriber("rhc/**", handler=bridge.on_liveliness, history=True)
    say(f"{SERVING}{host}:{server.port} (in Foxglove: Open connection, "
        f"Foxglove WebSocket, ws://{host}:{server.port})")
    warning = exposure_warning(host)
    if warning:
        say(warning)
    end = time.monotonic() + duration if duration else None
    try:
        while end is None or time.monotonic() < end:
            time.sleep(0.2)
    except KeyboardInterrupt:
        bridge.wait_quiet()
    finally:
        subscriber.undeclare()
        tokens.undeclare()
        session.close()
        bridge.stop()
        server.stop()
    say(f"rhc-hil foxglove: {bridge.logged} messages served, {bridge.dropped} samples dropped")
    return 0
