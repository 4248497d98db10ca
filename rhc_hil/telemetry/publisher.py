"""A telemetry publisher that never blocks or slows the control loop.

`publish` only appends to a bounded deque (the oldest entry is dropped when full) and
returns. The loop may hand over a builder and its raw values instead of a finished dict,
so that even building the payload happens off the loop. A worker thread, on its own
tick (it is not woken per sample, so it does not contend for the GIL right after a
step), opens the Zenoh session, declares the liveliness token, the
publishers (congestion control DROP) and any queryables, and does the JSON encoding and
the puts. If Zenoh cannot be opened, the loop runs on and the failure is reported once.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable

from .schemas import key, liveliness_key, schema_name

QUEUE_LENGTH = 256
WORKER_TICK_S = 0.02  # telemetry leaves at most this long after it was queued


class Telemetry:
    """Publishes rhc/<robot>/<process>/<topic> from a worker thread."""

    def __init__(self, robot: str, process: str, config_path: str | None = None, enabled: bool = True,
                 queryables: dict[str, Callable[[], dict]] | None = None) -> None:
        self.robot, self.process = robot, process
        self.config_path = config_path
        self.enabled = enabled
        self.queryables = queryables or {}
        self._queue: deque[tuple[str, dict | Callable[..., dict], tuple]] = deque(maxlen=QUEUE_LENGTH)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.published = 0
        self.dropped = 0
        self.error: str | None = None
        self._thread = threading.Thread(target=self._work, name=f"telemetry-{process}", daemon=True)
        if enabled and config_path:
            from .session import load_user_config

            load_user_config(config_path)  # a bad file is a one-line error now, not later
        if enabled:
            self._thread.start()

    def publish(self, topic: str, payload: dict | Callable[..., dict], *values) -> None:
        """Queue a payload (or a builder and the values to build it from) for
        rhc/<robot>/<process>/<topic>; O(1), never blocks."""
        if not self.enabled:
            return
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append((topic, payload, values))

    def close(self, timeout: float = 2.0) -> None:
        """Flush what is queued (briefly), undeclare everything, close the session."""
        if not self.enabled:
            return
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout)

    def _work(self) -> None:
        import zenoh

        from .session import open_session

        try:
            session = open_session(self.config_path)
        except Exception as exc:
            self.error = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            print(f"rhc-hil {self.process}: telemetry off: {self.error}", flush=True)
            self.enabled = False
            return
        token = session.liveliness().declare_token(liveliness_key(self.robot, self.process))
        publishers: dict = {}
        handles = []
        for topic, answer in self.queryables.items():
            expr = key(self.robot, self.process, topic)

            def reply(query, expr=expr, answer=answer):
                query.reply(expr, json.dumps(answer()), encoding=zenoh.Encoding.APPLICATION_JSON)

            handles.append(session.declare_queryable(expr, reply))
        try:
            while True:
                self._wake.wait(timeout=WORKER_TICK_S)
                self._wake.clear()
                while self._queue:
                    topic, payload, values = self._queue.popleft()
                    if callable(payload):
                        payload = payload(*values)
                    payload["schema"] = schema_name(self.process, topic)
                    pub = publishers.get(topic)
                    if pub is None:
                        pub = session.declare_publisher(key(self.robot, self.process, topic),
                                                        encoding=zenoh.Encoding.APPLICATION_JSON,
                                                        congestion_control=zenoh.CongestionControl.DROP)
                        publishers[topic] = pub
                    pub.put(json.dumps(payload))
                    self.published += 1
                if self._stop.is_set():
                    break
        finally:
            for handle in handles:
                handle.undeclare()
            token.undeclare()
            session.close()


def monotonic() -> float:
    """The timestamp used in payloads (seconds, monotonic clock of the publishing process)."""
    return time.monotonic()
