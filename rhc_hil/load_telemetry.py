"""The bit-timed bus's load on Zenoh: a thread that reads the wire server's report (written
each second) and publishes it as rhc/bus-<tag>/wire/state (the run's tag), which
`rhc-hil monitor` shows under its table of robots."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

from rhc_hil.telemetry.publisher import Telemetry
from rhc_hil.telemetry.schemas import WIRE

PUBLISH_EVERY_S = 1.0


class BusLoadPublisher(threading.Thread):
    """Publishes the load, drops and worst queueing delay of the bus report at `path`."""

    def __init__(self, path: Path, zenoh_config: str | None, tag: str | None = None) -> None:
        super().__init__(name="bus-load", daemon=True)
        self.path = path
        self.telemetry = Telemetry(f"bus-{tag}" if tag else "bus", WIRE, zenoh_config)
        self._stopping = threading.Event()

    def run(self) -> None:
        while not self._stopping.wait(PUBLISH_EVERY_S):
            try:
                report = json.loads(self.path.read_text())
            except (OSError, ValueError):
                continue  # not written yet
            windows = report.get("load_pct_windows") or [None]
            delays = [v["queue_delay_us_p99"] for v in report.get("per_id", {}).values()
                      if v["queue_delay_us_p99"] is not None]
            self.telemetry.publish("state", {
                "t": time.monotonic(), "load_pct": report["load_pct"], "load_pct_last_window": windows[-1],
                "load_pct_window_max": report.get("load_pct_window_max"), "frames": report["frames"],
                "dropped": report["dropped"], "queue_delay_us_p99_worst": max(delays, default=None),
                "bitrate": report["bitrate"], "data_bitrate": report["data_bitrate"]})

    def stop(self) -> None:
        self._stopping.set()
        self.join(timeout=2.0)
        self.telemetry.close()
