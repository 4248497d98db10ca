"""The actuation latency estimate: a robust median over a window of measured samples, that
restarts when the latency steps. Pure: samples come in as arguments, nothing is read here.
"""

from __future__ import annotations

import statistics
from collections import deque


def _all_beyond(values: list[float], centre: float, margin: float) -> bool:
    """Every value more than `margin` above `centre`, or every value more than `margin` below."""
    return all(v > centre + margin for v in values) or all(v < centre - margin for v in values)


def robust_latency(samples: deque[float], threshold: float, change_run: int) -> float:
    """The latency estimate: the median of the window, unless the newest `change_run` samples
    all sit on one side of it by more than `threshold` and 4 median absolute deviations
    (so jitter alone does not trigger it). Then the latency has stepped: the window restarts
    from those samples, and the estimate follows in `change_run` samples instead of half a
    window."""
    estimate = statistics.median(samples)
    if not change_run or len(samples) <= change_run:
        return estimate
    newest = [samples[i] for i in range(-change_run, 0)]
    if not _all_beyond(newest, estimate, threshold):  # a steady latency: no spread to compute
        return estimate
    spread = statistics.median(abs(s - estimate) for s in samples)
    if not _all_beyond(newest, estimate, max(threshold, 4 * spread)):
        return estimate
    samples.clear()
    samples.extend(newest)
    return statistics.median(samples)


class LatencyEstimator:
    """The window of samples, its estimate, and the D that follows it past a threshold."""

    MIN_SAMPLES = 3

    def __init__(self, window: int, threshold_s: float, change_run: int) -> None:
        self.samples: deque[float] = deque(maxlen=window)
        self.threshold_s = threshold_s
        self.change_run = change_run
        self.measured_s: float | None = None  # the window's estimate; None until learnt

    def add(self, sample_s: float) -> None:
        """One measured latency (send -> the frame reached the drive), seconds."""
        self.samples.append(sample_s)

    def update(self, in_use_s: float) -> float | None:
        """Re-estimate; the new D to use if the estimate drifted from `in_use_s` by more than
        the threshold, else None."""
        if len(self.samples) < self.MIN_SAMPLES:
            return None
        self.measured_s = robust_latency(self.samples, self.threshold_s, self.change_run)
        return self.measured_s if abs(self.measured_s - in_use_s) > self.threshold_s else None
