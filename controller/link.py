"""The command link: plans out as time-stamped WheelCmd frames, and what comes back about
them (when each frame reached the drive, when each move acted) turned into latency
samples and actual instants on the controller's clock."""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

from rhc_hil.bus.protocol import (
    MAX_PLAN_MOVES,
    PLAN_MODULO,
    Encoder,
    clock_difference,
    send_frame,
    stamp_key,
    unwrap_time,
    wrapped_time,
)

from .clock import ClockOffset

SENT_KEPT = 4096  # moves remembered for matching their reports


@dataclass(frozen=True)
class MoveReport:
    """One move that took effect, on the controller's clock."""

    planned_at: float   # the instant it was sent for
    acted_at: float     # the instant the drive applied it
    latency_s: float    # its frame's send -> the drive had it
    report_delay_s: float  # it acted -> its report arrived here (the feedback path)


class CommandLink:
    """Sends plans; matches the firmware's reports to the moves sent. Each plan is stamped
    with `send_clock` (CLOCK_MONOTONIC, s) as it goes out: the bus side of the loop owns the
    send instant, as a receiving bus owns the arrival's."""

    def __init__(self, bus, encoder: Encoder, clock: ClockOffset,
                 send_clock: Callable[[], float] = time.monotonic, plan_moves: int = MAX_PLAN_MOVES) -> None:
        self.bus = bus
        self.plan_moves = min(plan_moves, MAX_PLAN_MOVES)  # what a plan puts on the bus
        self.encoder = encoder
        self.clock = clock
        self.send_clock = send_clock
        self.last_sent_at = 0.0  # the instant the last plan went out
        # (instant stamp, plan) -> (sent at, planned at): plan k's move 1 and plan k+1's move 0 share an instant
        self._sent: OrderedDict[tuple[int, int], tuple[float, float]] = OrderedDict()
        self.plan = -1  # the number of the last plan sent
        self.moves_sent = 0  # every move that went out
        self.unmatched_reports = 0
        self.send_failures = 0

    def send(self, name: str, **signals: float) -> bool:
        """One frame; False (and counted) if the bus refused it or a signal was not finite."""
        sent = send_frame(self.bus, self.encoder, name, 0.02, **signals)
        self.send_failures += not sent
        return sent

    def send_plan(self, first_at: float, wheel_moves: list[tuple[float, float]], step_s: float) -> int:
        """Each (left, right) move j to act from first_at + j step_s (controller's monotonic
        clock), in order, as one numbered plan of at most `plan_moves` moves (the rest of a
        longer horizon is not sent), stamped with the instant it went out. Returns how many
        frames went out."""
        self.last_sent_at = now = self.send_clock()
        self.plan = plan = (self.plan + 1) % PLAN_MODULO
        count = min(len(wheel_moves), self.plan_moves)
        sent = 0
        for index in range(count):
            left, right = wheel_moves[index]
            planned = first_at + index * step_s
            stamp = wrapped_time(self.clock.to_firmware(planned))
            if self.send("WheelCmd", Plan=plan, Remaining=count - 1 - index, LeftSpeed=left, RightSpeed=right,
                         ActAt=stamp):
                self._sent[stamp_key(stamp), plan] = (now, planned)
                sent += 1
                self.moves_sent += 1
        while len(self._sent) > SENT_KEPT:
            self._sent.popitem(last=False)
        return sent

    def report(self, act_at: float, plan: int, avail_time: float, apply_time: float,
               received: float) -> MoveReport | None:
        """A CmdTiming report on the controller's clock; None if the move is not ours."""
        entry = self._sent.pop((stamp_key(act_at), plan), None)
        if entry is None:
            self.unmatched_reports += 1
            return None
        sent, planned = entry
        latency = clock_difference(self.clock.from_firmware(avail_time), sent)
        acted = unwrap_time(self.clock.from_firmware(apply_time), planned)
        return MoveReport(planned, acted, latency, received - acted)

    def forget(self) -> None:
        """The firmware dropped its plan: no report will come for the moves in flight."""
        self._sent.clear()
