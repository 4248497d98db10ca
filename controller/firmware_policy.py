"""What the controller does about the firmware's state: the safety policy, with time passed
in and no I/O. The process carries out the returned action.

- ESTOP: hold (send no plan) and say once that the operator must clear it. Never cleared here.
- HELD (an ESTOP reset): hold and say once that the operator's resume restarts it. Never
  resumed here: a restart is the operator's deliberate act.
- FAULT (watchdog): with recovery "clear", send ClearErrors once per episode (again each
  second if it was lost) and count it; with "hold", hold and say so, like an e-stop.
- READY / RUNNING: drive; after an e-stop, say once that it drives again.
"""

from __future__ import annotations

from dataclasses import dataclass

CLEAR_AGAIN_S = 1.0


@dataclass(frozen=True)
class Action:
    """What to do this period."""

    hold: bool                  # send no plan
    clear_errors: bool = False  # send a ClearErrors
    say: str | None = None      # one line for the operator


class FirmwarePolicy:
    """The rules, and what they have said and done so far."""

    def __init__(self, node: int, fault_recovery: str) -> None:
        self.node = node
        self.fault_recovery = fault_recovery
        self.fault_clears = 0          # watchdog FAULTs cleared (recovery "clear")
        self._episode: str | None = None  # the holding state of the episode under way
        self._clear_due = 0.0

    @property
    def holding(self) -> bool:
        """Whether an ESTOP or FAULT episode is under way."""
        return self._episode is not None

    @property
    def waiting_for_operator(self) -> bool:
        """Whether the episode under way ends only by the operator's act (ESTOP, HELD, or a
        FAULT with recovery "hold"): a wait for the firmware may last as long as it takes. A
        FAULT that this policy clears is no reason to wait longer: one that keeps coming back
        means the moves do not get through."""
        return self._episode in ("ESTOP", "HELD") or (self._episode == "FAULT" and self.fault_recovery == "hold")

    def decide(self, state: str | None, now: float) -> Action:
        """The action for the firmware's latest state, at `now`."""
        node = self.node
        if state == "ESTOP":
            return Action(True, say=self._enter("ESTOP", f"firmware node {node} is in ESTOP: waiting for the "
                                                         f"operator's `rhc-hil estop --clear --node {node}`, "
                                                         "then `rhc-hil resume`"))
        if state == "HELD":
            return Action(True, say=self._enter("HELD", f"firmware node {node} is HELD (reset, still): waiting for "
                                                        f"the operator's `rhc-hil resume --node {node}`"))
        if state == "FAULT":
            if self.fault_recovery == "hold":
                return Action(True, say=self._enter("FAULT", f"firmware node {node} is in FAULT (watchdog) and "
                                                             "--fault-recovery is hold: waiting for a ClearErrors"))
            if self._episode != "FAULT":
                self._episode = "FAULT"
                self.fault_clears += 1
                self._clear_due = now
            clear = now >= self._clear_due
            if clear:
                self._clear_due = now + CLEAR_AGAIN_S
            return Action(True, clear_errors=clear)
        said = None
        if self._episode is not None and state in ("READY", "RUNNING"):
            if self._episode in ("ESTOP", "HELD"):
                said = f"firmware node {node} is {state} again: driving"
            self._episode = None
        return Action(False, say=said)

    def _enter(self, episode: str, line: str) -> str | None:
        if self._episode == episode:
            return None
        self._episode = episode
        return line
