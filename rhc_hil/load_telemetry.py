"""The run's own reports on Zenoh: threads that read a report file each second and publish it.

- The bit-timed bus's load (the wire server's report) as rhc/bus-<tag>/wire/state.
- The sentinel's last second (its status file) as rhc/host-<tag>/sentinel/state: the host's
  own lateness, beside the controller's (`rhc-hil monitor`, Foxglove's /host/lateness).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rhc_hil.telemetry.publisher import Telemetry
from rhc_hil.telemetry.schemas import SENTINEL, WIRE

PUBLISH_EVERY_S = 1.0


def bus_payload(report: dict) -> dict:
    """The wire server's report as the rhc/bus-<tag>/wire/state payload."""
    windows = report.get("load_pct_windows") or [None]
    delays = [v["queue_delay_us_p99"] for v in report.get("per_id", {}).values() if v["queue_delay_us_p99"] is not None]
    return {"t": time.monotonic(), "load_pct": report["load_pct"], "load_pct_last_window": windows[-1],
            "load_pct_window_max": report.get("load_pct_window_max"), "frames": report["frames"],
            "dropped": report["dropped"], "queue_delay_us_p99_worst": max(delays, default=None),
            "bitrate": report["bitrate"], "data_bitrate": report["data_bitrate"]}


def sentinel_payload(status: dict) -> dict:
    """The sentinel's status file as the rhc/host-<tag>/sentinel/state payload."""
    return {k: status[k] for k in ("t", "sample_time_s", "lateness_s_max", "gap_s_max", "periods", "overruns",
                                   "stalls_over_20ms")}


class ReportPublisher(threading.Thread):
    """Publishes `payload_of(report)` for the JSON report at `path` once a second, as
    rhc/<site>/<process>/state; a report not written yet, or not changed, is skipped."""

    def __init__(self, path: Path, site: str, process: str, payload_of: Callable[[dict], dict],
                 zenoh_config: str | None) -> None:
        super().__init__(name=f"{process}-report", daemon=True)
        self.path = path
        self.payload_of = payload_of
        self.telemetry = Telemetry(site, process, zenoh_config)
        self._stopping = threading.Event()
        self._last = ""

    def run(self) -> None:
        while not self._stopping.wait(PUBLISH_EVERY_S):
            try:
                text = self.path.read_text()
                if text == self._last:
                    continue  # nothing new to say
                payload = self.payload_of(json.loads(text))
            except (OSError, ValueError, KeyError):
                continue  # not written yet
            self._last = text
            self.telemetry.publish("state", payload)

    def stop(self) -> None:
        self._stopping.set()
        self.join(timeout=2.0)
        self.telemetry.close()


def bus_load_publisher(path: Path, zenoh_config: str | None, tag: str | None = None) -> ReportPublisher:
    """The bus's load from the wire server's report at `path`."""
    return ReportPublisher(path, f"bus-{tag}" if tag else "bus", WIRE, bus_payload, zenoh_config)


def host_publisher(path: Path, zenoh_config: str | None, tag: str | None = None) -> ReportPublisher:
    """The host's lateness from the sentinel's status file at `path`."""
    return ReportPublisher(path, f"host-{tag}" if tag else "host", SENTINEL, sentinel_payload, zenoh_config)
