"""State prediction through the inputs in flight (the delay compensation of paper-notes).

A command sent at time t_s first acts on the robot at t_s + D. At time t the commands
sent in (t - D, t] have not acted yet: the robot's pose at t + D, the instant the next
command starts to act, follows from the measured pose by integrating the unicycle
(Eq. 7) exactly through them. This is a Smith-predictor / state-prediction scheme.
"""

from __future__ import annotations

from collections import deque

from .kinematics import integrate_unicycle


class CommandHistory:
    """The commands sent recently, as (send time, v, w), oldest first."""

    def __init__(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        self._entries: deque[tuple[float, float, float]] = deque()
        self._before = initial  # what acts before the first recorded command

    def record(self, t_sent: float, v: float, w: float) -> None:
        """Remember a command sent at t_sent."""
        self._entries.append((t_sent, v, w))

    def clear(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget every command (after a resynchronisation, for example)."""
        self._entries.clear()
        self._before = initial

    def __len__(self) -> int:
        return len(self._entries)

    def predict(self, t: float, pose: tuple[float, float, float], delay: float,
                until: float | None = None) -> tuple[float, float, float]:
        """Pose at `until` (default t + delay) from the pose measured at t, each command
        acting from its send time + delay."""
        entries = self._entries
        # Drop commands that were superseded before t - delay: they can no longer act.
        while len(entries) >= 2 and entries[1][0] + delay <= t:
            self._before = entries[0][1:]
            entries.popleft()
        x, y, theta = pose
        v, w = self._before
        seg_start = t
        end = t + delay if until is None else until
        for t_sent, v_next, w_next in entries:
            start = t_sent + delay
            if start <= t:
                v, w = v_next, w_next
                continue
            if start >= end:
                break
            x, y, theta = integrate_unicycle(x, y, theta, v, w, start - seg_start)
            seg_start, v, w = start, v_next, w_next
        return integrate_unicycle(x, y, theta, v, w, end - seg_start)
