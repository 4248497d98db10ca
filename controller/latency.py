"""The actuation latency estimate: a robust median over a window of measured samples, that
restarts when the latency steps, with its spread and whether it is learnt yet. Pure: samples
come in as arguments, nothing is read here.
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


def upper_spread(samples: deque[float], centre: float) -> float:
    """How far the slow tail of the window sits above its centre: the 90th percentile less
    the centre, never below 0."""
    ordered = sorted(samples)
    return max(0.0, ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))] - centre)


class LatencyEstimator:
    """The window of samples, its estimate and spread, and the D that follows them.

    Not learnt until MIN_SAMPLES samples came in: until then nothing is known of when a move
    acts, and the controller does not drive. Once learnt, the latency to plan for is the
    estimate plus the spread, so that nine moves in ten reach the drive before their instant
    and act on time, instead of acting late by the jitter."""

    MIN_SAMPLES = 3

    def __init__(self, window: int, threshold_s: float, change_run: int) -> None:
        self.samples: deque[float] = deque(maxlen=window)
        self.threshold_s = threshold_s
        self.change_run = change_run
        self.measured_s: float | None = None  # the window's estimate; None until learnt
        self.spread_s: float | None = None    # its upper spread; None until learnt

    @property
    def learnt(self) -> bool:
        """Enough samples came in to plan with."""
        return self.measured_s is not None

    @property
    def planned_s(self) -> float | None:
        """The latency to plan the moves for: the estimate plus its spread (None until learnt)."""
        return None if self.measured_s is None else self.measured_s + self.spread_s

    def add(self, sample_s: float) -> None:
        """One measured latency (send -> the frame reached the drive), seconds."""
        self.samples.append(sample_s)

    def update(self, in_use_s: float) -> float | None:
        """Re-estimate; the new latency to plan for if it drifted from `in_use_s` by more than
        the threshold, else None."""
        if len(self.samples) < self.MIN_SAMPLES:
            return None
        self.measured_s = robust_latency(self.samples, self.threshold_s, self.change_run)
        self.spread_s = upper_spread(self.samples, self.measured_s)
        planned = self.planned_s
        return planned if abs(planned - in_use_s) > self.threshold_s else None
