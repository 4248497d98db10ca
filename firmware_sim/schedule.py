"""The drive's plan buffer: time-stamped moves, each acting from its own instant.

A move supersedes every move timed at or after its instant, so a newer plan replaces the
older one from its first instant on, and the older plan stays in force before that. A
move lost on the bus leaves the move before it in force until the next one's instant.
Times are the firmware's monotonic clock, in seconds.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

MAX_STEP_S = 1.0  # a spacing between two moves longer than this is not a plan step


@dataclass(frozen=True)
class Move:
    """One set-point: wheel speeds from `act_at` on."""

    act_at: float       # when it is to act (firmware clock)
    left: float         # rad/s
    right: float        # rad/s
    index: int          # its place in its plan (0 starts a plan)
    stamp: float        # ActAt as the frame carried it: the move's name in timing reports
    received: float     # when its frame arrived
    available: float    # when its frame reached the drive (received + the injected delay)


class PlanSchedule:
    """The moves still to act, in time order, and where the buffered plan ends."""

    def __init__(self) -> None:
        self._moves: deque[Move] = deque()
        self._last_act_at: float | None = None
        self.step_s = 0.0           # the spacing of consecutive moves, as last seen
        self.plan_end: float | None = None  # when the last move could act + one step

    def __len__(self) -> int:
        return len(self._moves)

    def add(self, move: Move) -> None:
        """Splice `move` in: it supersedes every move timed at or after its instant."""
        moves = self._moves
        while moves and moves[-1].act_at >= move.act_at:
            moves.pop()
        moves.append(move)
        if self._last_act_at is not None and 0.0 < move.act_at - self._last_act_at <= MAX_STEP_S:
            self.step_s = move.act_at - self._last_act_at
        self._last_act_at = move.act_at
        # a move that reached the drive after its instant acts on arrival: the plan runs from then
        self.plan_end = max(move.act_at, move.available) + self.step_s

    def due(self, now: float) -> list[Move]:
        """Pop every move whose instant has come, oldest first (the last of them is in force)."""
        moves = self._moves
        popped = []
        while moves and moves[0].act_at <= now:
            popped.append(moves.popleft())
        return popped

    def clear(self) -> None:
        """Drop every buffered move; the plan ends now."""
        self._moves.clear()
        self._last_act_at = None
        self.plan_end = None
