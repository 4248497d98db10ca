"""The simulated motor driver's logic: its state machine, the injected transport delay, the
plan buffer and the watchdog. No I/O and no clock of its own: every call takes `now`
(the firmware's monotonic time, in seconds), so the logic is tested without a bus.

States (the Heartbeat's State):
- BOOT: just started (its loop began); READY after BOOT_TIME_S.
- READY: still, waiting for a plan. The first valid move makes it RUNNING.
- RUNNING: follows the buffered plan, each move from its own instant.
- FAULT: the plan ran out and no move came for `watchdog_s` after its end. The wheels brake
  to a stop; moves are ignored until a ClearErrors (to READY).
- ESTOP: an Estop frame (or an intrusion, with --on-intrusion stop) stopped the wheels at
  once. It latches: moves and ClearErrors are ignored, and only the operator's EstopClear
  leaves it, for HELD.
- HELD: reset but still. Moves are refused (and counted) until the operator's Resume, a
  deliberate act of its own, which makes it READY. Resetting a stop restarts nothing by
  itself (ISO 13850). A Resume also restarts a watchdog FAULT.

Every stop (each Estop taken, an intrusion, a watchdog FAULT) is a new latch with a number
of its own, never reused under a key (the Heartbeat's Latch). A reset (EstopClear, Resume,
ClearErrors) is taken only if it names the latch in force: one made for another stop, at
another time, is refused and counted, whatever else about it is genuine.

The injected delay models the transport to the drive: a frame received at r reaches the
drive at r + delay (+ uniform jitter), in the order it was received.
"""

from __future__ import annotations

import itertools
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from rhc_hil.bus.protocol import FAULT_ESTOP, FAULT_INTRUSION, FAULT_WATCHDOG, LATCH_NUMBERS, unwrap_time

from .dynamics import STOPPED_BELOW_RAD_S, DifferentialDrive
from .schedule import Move, PlanSchedule
from .transport import TransportDelay

# BOOT lasts long enough for four 10 Hz heartbeats: a controller whose E2E counter state
# belongs to the firmware before a restart rejects at most two of them (one out of sequence,
# one that repeats the old counter), so it always sees BOOT and drops the moves in flight
BOOT_TIME_S = 0.45
HOLD_WINDOW = 20000  # applied-move holds kept for the summary's percentiles


def latch_on_wire(number: int) -> int:
    """A latch number as frames carry it: 1..65535 (0 is no latch)."""
    return 0 if number <= 0 else (number - 1) % LATCH_NUMBERS + 1


@dataclass
class DriverConfig:
    """What the driver needs to know of its options."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    watchdog_s: float = 0.1
    delay_steps: tuple[tuple[float, float], ...] = ()  # (seconds after start, new delay)
    seed: int = 1


class Driver:
    """State machine, transport delay, plan buffer and watchdog of one drive."""

    def __init__(self, drive: DifferentialDrive, config: DriverConfig, started: float,
                 latches: Callable[[], int] | None = None) -> None:
        self.drive = drive
        self.config = config
        self.started = started
        self.state = "BOOT"
        self.faults = 0
        self.transport = TransportDelay(config.delay_s, config.jitter_s, config.delay_steps, config.seed, started)
        self._inbox: deque[Move] = deque()   # received, not yet at the drive
        self.schedule = PlanSchedule()
        self.in_force: Move | None = None
        self.last_move_received: float | None = None
        self.holds: deque[float] = deque(maxlen=HOLD_WINDOW)
        self.applied_moves = 0
        self.watchdog_events: list[dict] = []
        self.gap_since_command_s = 0.0
        self.moves_refused_held = 0  # moves that came while HELD (or ESTOP, FAULT)
        self.resumes = 0
        self._latches = latches or itertools.count(1).__next__
        self.latch = 0               # the number of the latest latch (0: none yet)
        self.latch_kind: str | None = None
        self.latches_made = 0
        self.resets_refused: Counter = Counter()  # "EstopClear: other latch", "Resume: not stopped", ...

    # ----- frames -------------------------------------------------------------
    def receive_move(self, signals: dict, now: float) -> bool:
        """A valid WheelCmd frame arrived at `now`. Returns whether it was taken."""
        if self.state not in ("READY", "RUNNING"):
            self.moves_refused_held += self.state != "BOOT"
            return False
        available = self.transport.available_at(now)
        stamp = float(signals["ActAt"])
        self._inbox.append(Move(act_at=unwrap_time(stamp, now), left=float(signals["LeftSpeed"]),
                                right=float(signals["RightSpeed"]), plan=int(signals["Plan"]),
                                remaining=int(signals["Remaining"]), stamp=stamp, received=now,
                                available=available))
        self.last_move_received = now
        self.gap_since_command_s = 0.0
        if self.state == "READY":
            trip = self.watchdog_events[-1] if self.watchdog_events else None
            if trip and trip["resumed_at_s"] is None:
                trip["resumed_at_s"] = now - self.started
            self.state = "RUNNING"
        return True

    @property
    def latch_wire(self) -> int:
        """The latest latch's number as the Heartbeat carries it."""
        return latch_on_wire(self.latch)

    def _new_latch(self, kind: str) -> None:
        self.latch = self._latches()
        self.latch_kind = kind
        self.latches_made += 1

    def estop(self, intrusion: bool = False) -> None:
        """Stop at once and latch ESTOP under a new latch (for an intrusion, with its fault
        bit); every buffered move is dropped. An Estop while stopped latches anew, so that
        no reset made for the stop before can lift it."""
        self.state = "ESTOP"
        self.faults |= FAULT_INTRUSION if intrusion else FAULT_ESTOP
        self._new_latch("intrusion" if intrusion else "estop")
        self._drop_plan()
        self.drive.stop_now()

    def _reset_taken(self, name: str, latch: int, states: tuple[str, ...]) -> bool:
        """Whether a reset `name` naming `latch` applies now: the drive is in one of `states`
        and `latch` is the latch in force. A refusal is counted by its reason."""
        if self.state not in states:
            self.resets_refused[f"{name}: not {' or '.join(states)}"] += 1
            return False
        if int(latch) != self.latch_wire:
            self.resets_refused[f"{name}: another latch"] += 1
            return False
        return True

    def clear_errors(self, latch: int) -> bool:
        """ClearErrors naming `latch`: a watchdog FAULT to READY (still until a new plan). An
        ESTOP stays. Returns whether it was taken."""
        if not self._reset_taken("ClearErrors", latch, ("FAULT",)):
            return False
        self.state = "READY"
        self.faults &= ~FAULT_WATCHDOG
        return True

    def clear_estop(self, latch: int) -> bool:
        """EstopClear naming `latch`, the operator's reset: ESTOP to HELD, still until a
        Resume. Returns whether it was taken."""
        if not self._reset_taken("EstopClear", latch, ("ESTOP",)):
            return False
        self.state = "HELD"
        self.faults &= ~(FAULT_ESTOP | FAULT_INTRUSION)
        return True

    def resume(self, latch: int) -> bool:
        """Resume naming `latch`, the operator's deliberate restart: HELD or a watchdog FAULT
        to READY, from where a new plan may drive it. Anything else is left as it is (an
        ESTOP needs its reset first). Returns whether it was taken."""
        if not self._reset_taken("Resume", latch, ("HELD", "FAULT")):
            return False
        self.state = "READY"
        self.faults &= ~FAULT_WATCHDOG
        self.resumes += 1
        return True

    # ----- time ---------------------------------------------------------------
    def tick(self, now: float, loop_gap: float) -> list[Move]:
        """Advance the logic to `now` (the dynamics were already advanced to it). Returns the
        moves that took effect now, oldest first; the last of them is in force."""
        self._note_gap(loop_gap)
        self.transport.step(now)
        if self.state == "BOOT" and now - self.started >= BOOT_TIME_S:
            self.state = "READY"
        inbox = self._inbox
        while inbox and inbox[0].available <= now:
            move = inbox.popleft()
            if self.state == "RUNNING":
                self.schedule.add(move)
        applied = self.schedule.due(now) if self.state == "RUNNING" else []
        if applied:
            move = applied[-1]
            self.drive.set_wheel_targets(move.left, move.right)
            self.in_force = move
            self.applied_moves += len(applied)
            self.holds.extend(m.available - m.received for m in applied)
        self._watchdog(now)
        self._note_stop(now)
        return applied

    def _watchdog(self, now: float) -> None:
        plan_end = self.schedule.plan_end
        if self.state != "RUNNING" or plan_end is None or self.schedule or self._inbox:
            return
        if now - plan_end > self.config.watchdog_s:
            self.watchdog_events.append({
                "fired_at_s": now - self.started, "plan_end_at_s": plan_end - self.started,
                "last_command_at_s": None if self.last_move_received is None
                else self.last_move_received - self.started,
                "stopped_at_s": None, "resumed_at_s": None, "loop_gap_max_s": self.gap_since_command_s})
            self.state = "FAULT"
            self.faults |= FAULT_WATCHDOG
            self._new_latch("watchdog")
            self._drop_plan()
            self.drive.stop_now()  # the PI loops brake to zero within the torque limit

    def _drop_plan(self) -> None:
        self._inbox.clear()
        self.schedule.clear()
        self.in_force = None

    def open_trip(self) -> dict | None:
        """The latest watchdog event while the wheels have neither stopped nor resumed."""
        event = self.watchdog_events[-1] if self.watchdog_events else None
        return event if event and event["stopped_at_s"] is None and event["resumed_at_s"] is None else None

    def _note_gap(self, gap: float) -> None:
        """The longest loop gap since the last valid move, for the watchdog event that may
        follow (a firmware that is not scheduled cannot act)."""
        self.gap_since_command_s = max(self.gap_since_command_s, gap)
        trip = self.open_trip()
        if trip:
            trip["loop_gap_max_s"] = self.gap_since_command_s

    def _note_stop(self, now: float) -> None:
        trip = self.open_trip()
        if trip and max(abs(s) for s in self.drive.wheel_speeds()) < STOPPED_BELOW_RAD_S:
            trip["stopped_at_s"] = now - self.started

    @property
    def delay_changes(self) -> list[dict]:
        """The --delay-step changes applied so far."""
        return self.transport.delay_changes
