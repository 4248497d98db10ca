"""State prediction through the moves that act on the robot (the delay compensation of
docs/control-law.md): a Smith-predictor / state-prediction scheme.

The timeline holds each move with the instant it acts from. Offline, a command sent at t
acts from t + D. Over CAN the controller splices in every move of the plan it sent, at the
instants it asked for, and retimes each to the instant the drive reports it acted. The
pose at the instant the next plan starts to act follows from the measured pose by
integrating the unicycle (Eq. 7) exactly through the moves in between.
"""

from __future__ import annotations

from collections import deque

from .kinematics import integrate_unicycle

RETIME_TOL_S = 1.5e-4  # a report names its move by its instant, to the frames' 0.1 ms


class CommandHistory:
    """The moves that act on the robot, as [instant it acts from, v, w], in time order."""

    def __init__(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        self._entries: deque[list[float]] = deque()
        self._before = initial  # what acts before the first recorded move

    def record(self, act_at: float, v: float, w: float) -> None:
        """A move acting from `act_at`: it supersedes every move timed at or after it."""
        entries = self._entries
        while entries and entries[-1][0] >= act_at:
            entries.pop()
        entries.append([act_at, v, w])

    def retime(self, planned: float, actual: float) -> bool:
        """The move planned for `planned` acted at `actual` instead. False if it is not here."""
        for entry in reversed(self._entries):
            if abs(entry[0] - planned) <= RETIME_TOL_S:
                entry[0] = actual
                return True
            if entry[0] < planned - RETIME_TOL_S:
                return False
        return False

    def clear(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget every move (after a resynchronisation, for example)."""
        self._entries.clear()
        self._before = initial

    def __len__(self) -> int:
        return len(self._entries)

    def predict(self, t: float, pose: tuple[float, float, float], until: float) -> tuple[float, float, float]:
        """Pose at `until` from the pose measured at t, each move acting from its instant."""
        entries = self._entries
        # Drop moves that were superseded before t: they can no longer act.
        while len(entries) >= 2 and entries[1][0] <= t:
            self._before = (entries[0][1], entries[0][2])
            entries.popleft()
        x, y, theta = pose
        v, w = self._before
        seg_start = t
        for start, v_next, w_next in entries:
            if start <= t:
                v, w = v_next, w_next
                continue
            if start >= until:
                break
            if start > seg_start:  # a retimed move may sit a hair before the one it follows
                x, y, theta = integrate_unicycle(x, y, theta, v, w, start - seg_start)
                seg_start = start
            v, w = v_next, w_next
        return integrate_unicycle(x, y, theta, v, w, until - seg_start)
