"""The drive's plan buffer: time-stamped moves of numbered plans, each move acting from its
own instant.

Every move names its plan (a sequence number, modulo PLAN_MODULO) and how many moves of
that plan follow it. So the buffer knows, from any one move that arrives, which plan it
belongs to and where that plan ends, whatever the bus did to the others:

- The plan in force is the newest plan received whose first known move has come due. An
  older plan stays in force only until then; once a newer plan has begun, every older one
  is dropped, and a move of an older plan that arrives late is refused.
- Within the plan in force, the move in force is its latest move whose instant has come.
  A move that arrives after its instant acts on arrival, unless a later move of its plan
  already acts: then it is refused.
- A lost move leaves the move before it (of the same plan) in force until the next one.
- The plan's end is where the newest plan received ends: the instant of its last move plus
  one step, computed from any of its moves.

Sequence numbers compare within half the modulo: with 16 numbers, a plan up to 7 ahead of
the newest is newer, anything else is older, with two exceptions where the plans between
were lost, 8 or more of them, so the number wrapped. Once every buffered move has acted, a
move timed at or after the newest plan's end is newer whatever its number; and once every
move of the plan in force has acted, a move timed at or after that plan's end is newer than
it (a newer plan may be buffered already, out of order). Every plan the controller sends is
timed from its own wake-up plus D, so a move of an older plan lies before those ends.
Times are the firmware's monotonic clock, in seconds. No I/O, no clock of its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from rhc_hil.bus.protocol import PLAN_MODULO

MAX_STEP_S = 1.0       # a spacing between two moves longer than this is not a plan step


@dataclass(frozen=True)
class Move:
    """One set-point: wheel speeds from `act_at` on."""

    act_at: float       # when it is to act (firmware clock)
    left: float         # rad/s
    right: float        # rad/s
    plan: int           # its plan's sequence number, modulo PLAN_MODULO
    remaining: int      # moves of its plan after this one
    stamp: float        # ActAt as the frame carried it: the move's name in timing reports
    received: float     # when its frame arrived
    available: float    # when its frame reached the drive (received + the injected delay)


def plan_is_newer(plan: int, than: int) -> bool:
    """Whether sequence number `plan` is ahead of `than`, modulo PLAN_MODULO."""
    return 0 < (plan - than) % PLAN_MODULO < PLAN_MODULO // 2


@dataclass
class _Plan:
    seq: int
    moves: list[Move] = field(default_factory=list)  # not yet applied, in time order
    first_at: float = float("inf")                    # its earliest known instant
    applied_at: float = float("-inf")                 # the instant of its latest applied move
    # (instant, moves after it, when it runs from) of every move received
    known: list[tuple[float, int, float]] = field(default_factory=list)


class PlanSchedule:
    """Numbered plans still to act, and where the newest one ends."""

    def __init__(self) -> None:
        self._plans: list[_Plan] = []   # in sequence order; once one has begun, it is the first
        self._last_act_at: float | None = None
        self.step_s = 0.0               # the spacing of a plan's consecutive moves
        self._step_from_plan = False    # step_s was measured within one plan, not guessed
        self.refused_old = 0            # moves of a plan older than one already begun
        self.refused_late = 0           # moves that a later move of their own plan had passed
        self.duplicates = 0

    def __len__(self) -> int:
        return sum(len(p.moves) for p in self._plans)

    @property
    def newest_plan(self) -> int | None:
        """The sequence number of the newest plan received, if any is buffered."""
        return self._plans[-1].seq if self._plans else None

    @property
    def plan_end(self) -> float | None:
        """When the newest plan received ends: its last move's instant (or, if that move came
        after its instant, its arrival) plus one step; None with no plan."""
        return self._end(self._plans[-1]) if self._plans else None

    def _end(self, plan: _Plan) -> float:
        """Where `plan` ends: its last move's instant (or that move's arrival, if later) plus one step."""
        return max(runs_from + (after + 1) * self.step_s for _, after, runs_from in plan.known)

    def add(self, move: Move) -> bool:
        """Take `move` into its plan; False (and counted) if a newer plan has begun, or a later
        move of its own plan already acts, or it is a duplicate."""
        plans = self._plans
        plan = next((p for p in plans if p.seq == move.plan), None)
        if plan is None:
            if not plans or plan_is_newer(move.plan, plans[-1].seq) or self._ran_out_before(move):
                # newer than the newest; or, with nothing left to act, timed at or after the
                # newest plan's end: the plans between were lost (8 or more wrap the number)
                plan = _Plan(move.plan)
                plans.append(plan)
            else:
                at = len(plans)
                while at and plan_is_newer(plans[at - 1].seq, move.plan):
                    at -= 1
                if at == 0 and plans[0].applied_at > float("-inf"):
                    if plans[0].moves or move.act_at < self._end(plans[0]) - 1e-4:
                        self.refused_old += 1  # older than the plan in force
                        return False
                    at = 1  # after the end of the plan in force, which has run out: the number wrapped
                plan = _Plan(move.plan)
                plans.insert(at, plan)
        if any(act_at == move.act_at and after == move.remaining for act_at, after, _ in plan.known):
            self.duplicates += 1
            return False
        if move.act_at <= plan.applied_at:
            self.refused_late += 1
            return False
        self._learn_step(plan, move)
        moves = plan.moves
        at = len(moves)
        while at and moves[at - 1].act_at > move.act_at:
            at -= 1
        moves.insert(at, move)
        plan.first_at = min(plan.first_at, move.act_at)
        # a move that reached the drive after its instant acts on arrival: its plan runs from then
        plan.known.append((move.act_at, move.remaining, max(move.act_at, move.available)))
        return True

    def _ran_out_before(self, move: Move) -> bool:
        """Every buffered move has acted, and `move` is timed at or after the newest plan's end."""
        end = self.plan_end
        return not len(self) and end is not None and move.act_at >= end - 1e-4

    def _learn_step(self, plan: _Plan, move: Move) -> None:
        """The plan step: exact from two moves of one plan; until one plan has shown it, the
        spacing of consecutive moves as they arrive (one-move plans a step apart)."""
        for act_at, after, _ in plan.known:
            if after != move.remaining:
                self.step_s = (move.act_at - act_at) / (after - move.remaining)
                self._step_from_plan = True
                break
        else:
            if (not self._step_from_plan and self._last_act_at is not None
                    and 0.0 < move.act_at - self._last_act_at <= MAX_STEP_S):
                self.step_s = move.act_at - self._last_act_at
        self._last_act_at = move.act_at

    def due(self, now: float) -> list[Move]:
        """The moves that take effect at `now`, oldest first (the last of them is in force).
        Plans older than the newest one begun are dropped."""
        plans = self._plans
        current = len(plans) - 1
        while current >= 0 and plans[current].first_at > now:
            current -= 1
        if current < 0:
            return []
        if current:
            del plans[:current]
        plan = plans[0]
        moves = plan.moves
        taken = 0
        while taken < len(moves) and moves[taken].act_at <= now:
            taken += 1
        if not taken:
            return []
        applied = moves[:taken]
        del moves[:taken]
        plan.applied_at = applied[-1].act_at
        return applied

    def clear(self) -> None:
        """Drop every buffered plan; the plan ends now."""
        self._plans.clear()
        self._last_act_at = None
