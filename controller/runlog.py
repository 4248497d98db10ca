"""The run log streamed to disk, and fixed-size windows for the run statistics, so that a
run of any length keeps bounded memory and a killed one loses at most its last second."""

from __future__ import annotations

import csv
import time
from collections import deque
from pathlib import Path

import numpy as np

LOG_COLUMNS = ("t", "stale", "x", "y", "theta", "x_ref", "y_ref", "theta_ref", "pose_age_s", "lateness_s",
               "e1", "e2", "e3", "v", "w", "wheel_left", "wheel_right", "plan_moves", "delay_s",
               "hidden_delay_s", "qp_iterations", "solve_time_us", "step_time_us", "fallback", "torque_left",
               "torque_right")
FLUSH_EVERY_S = 0.9  # so that a killed process loses less than a second of rows
WINDOW = 20000  # samples kept for each statistic


class LogWriter:
    """log.csv, one row a control period, flushed at least once a second."""

    def __init__(self, path: Path | None) -> None:
        self._handle = None
        self._writer = None
        self._flushed = time.monotonic()
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._handle = path.open("w", newline="")
            self._writer = csv.DictWriter(self._handle, fieldnames=LOG_COLUMNS, restval="", extrasaction="ignore")
            self._writer.writeheader()

    def write(self, row: dict) -> None:
        """Append one row."""
        if self._writer is None:
            return
        self._writer.writerow(row)
        now = time.monotonic()
        if now - self._flushed >= FLUSH_EVERY_S:
            self._handle.flush()
            self._flushed = now

    def close(self) -> None:
        """Flush and close."""
        if self._handle is not None:
            self._handle.close()
            self._handle = self._writer = None


class Window:
    """The last WINDOW samples of one quantity, for its percentiles."""

    def __init__(self, size: int = WINDOW) -> None:
        self._values: deque[float] = deque(maxlen=size)
        self.count = 0

    def add(self, value: float) -> None:
        """One sample."""
        self._values.append(value)
        self.count += 1

    def values(self) -> list[float]:
        """The samples in the window, oldest first."""
        return list(self._values)

    def percentile(self, q: float) -> float | None:
        """The q-th percentile of the window, None when empty."""
        return float(np.percentile(np.fromiter(self._values, float), q)) if self._values else None
