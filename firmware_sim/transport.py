"""The injected transport to a drive: a frame received at r reaches the drive at r + delay
(+ uniform jitter), in the order it was received; `--delay-step` changes the delay from a
moment after the start. No clock: every call takes the time."""

from __future__ import annotations

import random


class TransportDelay:
    """The delay, its jitter and its steps, for the frames to one drive."""

    def __init__(self, delay_s: float = 0.0, jitter_s: float = 0.0, steps: tuple[tuple[float, float], ...] = (),
                 seed: int = 1, started: float = 0.0) -> None:
        self.delay_s = delay_s
        self.jitter_s = jitter_s
        self.started = started
        self._pending_steps = sorted(steps)
        self.delay_changes: list[dict] = []
        self._rng = random.Random(seed)
        self._last_available = 0.0

    def available_at(self, received: float) -> float:
        """When a frame received at `received` reaches the drive: a FIFO, so jitter delays a
        frame but never lets it overtake the one before."""
        jitter = self._rng.uniform(-1, 1) * self.jitter_s if self.jitter_s else 0.0
        available = max(self._last_available, received + max(0.0, self.delay_s + jitter))
        self._last_available = available
        return available

    def step(self, now: float) -> None:
        """The --delay-step changes that have come due apply to frames received from now on."""
        while self._pending_steps and now - self.started >= self._pending_steps[0][0]:
            at, delay = self._pending_steps.pop(0)
            self.delay_s = delay
            self.delay_changes.append({"at_s": at, "monotonic_s": now, "delay_s": delay})
