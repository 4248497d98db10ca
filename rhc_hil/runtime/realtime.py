"""Real-time scheduling for a loop thread: SCHED_FIFO at a priority, memory locked, a CPU of
its own, and the way back to normal priority for a loop that runs away.

Linux applies a scheduling policy and an affinity set through pid 0 to the calling thread
alone, so a loop calls `enter_realtime` from its own thread once its helpers (telemetry,
the bus's reader) are started: threads started later would inherit the policy. The kernel's
RT throttling (/proc/sys/kernel/sched_rt_runtime_us, 95 % by default) stays on beside it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from dataclasses import dataclass

DEFAULT_PRIORITY = 50   # SCHED_FIFO 1-99: the middle, as the bare-loop measurements behind --realtime used
RUNAWAY_S = 0.5         # a loop behind its deadlines this long without a break drops to normal priority
MCL_CURRENT, MCL_FUTURE = 1, 2


class RealtimeRefused(RuntimeError):
    """--realtime=require could not be had; the message is one line."""


@dataclass(frozen=True)
class RealtimeRequest:
    """What `--realtime [PRIORITY|require] [--cpu N]` asks for (priority None: nothing)."""

    priority: int | None = None
    require: bool = False
    cpu: int | None = None

    @property
    def wanted(self) -> bool:
        """Whether any real-time scheduling is asked for."""
        return self.priority is not None


def parse_realtime(text: str) -> tuple[int, bool]:
    """`--realtime`'s value: a priority 1-99, "require" (the default priority, or exit 2 without
    it) or "require:PRIORITY"; (priority, required). ValueError with one line if neither."""
    required = text == "require" or text.startswith("require:")
    number = text.split(":", 1)[1] if text.startswith("require:") else ("" if required else text)
    try:
        priority = int(number) if number else DEFAULT_PRIORITY
    except ValueError:
        raise ValueError(f"--realtime takes a priority 1-99, require or require:PRIORITY, got {text!r}") from None
    if not 1 <= priority <= 99:
        raise ValueError(f"--realtime: a SCHED_FIFO priority is 1-99, got {priority}")
    return priority, required


def _mlockall() -> str | None:
    """Lock the process's memory, now and to come; None, or why not."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def enter_realtime(request: RealtimeRequest) -> str:
    """Put the calling thread at SCHED_FIFO `request.priority` (and on `request.cpu`), lock the
    process's memory; the line to say. Without the privilege: the line says so and the thread
    stays at normal priority, or RealtimeRefused when `request.require`."""
    if not request.wanted:
        return ""
    try:
        if request.cpu is not None:
            os.sched_setaffinity(0, {request.cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(request.priority))
    except PermissionError:
        why = "not privileged for SCHED_FIFO (CAP_SYS_NICE or an rtprio limit)"
        if request.require:
            raise RealtimeRefused(f"--realtime=require: {why}") from None
        return f"realtime: {why}; the loop runs at normal priority"
    except OSError as exc:  # a CPU that is not there
        raise RealtimeRefused(f"--cpu {request.cpu}: {exc.strerror}") from None
    locked = _mlockall()
    where = f" on CPU {request.cpu}" if request.cpu is not None else ""
    return (f"realtime: the loop thread at SCHED_FIFO {request.priority}{where}, memory "
            + ("locked" if locked is None else f"not locked ({locked})"))


def leave_realtime() -> None:
    """Put the calling thread back at normal priority (SCHED_OTHER)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class RunawayGuard:
    """Watches a real-time loop: behind its deadlines for RUNAWAY_S without a break, it is a
    runaway, and should go back to normal priority. Pure: each period's facts come in."""

    def __init__(self, armed: bool) -> None:
        self.armed = armed
        self.behind_since: float | None = None
        self.demoted_at: float | None = None

    def note(self, now: float, overran: bool) -> bool:
        """One period ended at `now`, having missed a deadline (`overran`) or not; True once,
        when the loop has just become a runaway."""
        if not self.armed or self.demoted_at is not None:
            return False
        if not overran:
            self.behind_since = None
            return False
        if self.behind_since is None:
            self.behind_since = now
        if now - self.behind_since >= RUNAWAY_S:
            self.demoted_at = now
            return True
        return False


class RealtimeLoop:
    """A loop thread's real-time life: entered once its helpers run, watched each period, and
    put back at normal priority if it runs away; `say` gets each line to print."""

    def __init__(self, request: RealtimeRequest, say) -> None:
        self.request = request
        self.say = say
        self.granted = False
        self.guard = RunawayGuard(armed=False)

    def enter(self) -> None:
        """Ask for the request from the calling (loop) thread; say what came of it."""
        if not (self.request.wanted or self.request.cpu is not None):
            return
        line = enter_realtime(self.request)
        self.granted = self.request.wanted and os.sched_getscheduler(0) == os.SCHED_FIFO
        self.guard.armed = self.granted
        if line:
            self.say(line)

    def note(self, now: float, overran: bool) -> None:
        """One period of the loop ended at `now`; a runaway goes back to normal priority."""
        if self.guard.note(now, overran):
            leave_realtime()
            self.say(f"realtime: the loop missed its deadlines for {RUNAWAY_S:g} s in a row: back to normal "
                     "priority, so that it cannot starve the host")

    def summary(self) -> dict:
        """What the run summary carries."""
        return {"asked_priority": self.request.priority, "required": self.request.require, "cpu": self.request.cpu,
                "granted": self.granted, "demoted_at_monotonic_s": self.guard.demoted_at}


def request_of(realtime: str | None, cpu: int | None) -> RealtimeRequest:
    """The request of a process's `--realtime` text (None: not asked) and `--cpu`."""
    if realtime is None:
        return RealtimeRequest(cpu=cpu)
    priority, required = parse_realtime(realtime)
    return RealtimeRequest(priority, required, cpu)


def require_privilege(request: RealtimeRequest) -> None:
    """For --realtime=require, checked before anything starts: RealtimeRefused (one line) if
    SCHED_FIFO cannot be had here; the calling thread is left as it was."""
    if not request.require:
        return None
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(request.priority))
    except PermissionError:
        raise RealtimeRefused("--realtime=require: not privileged for SCHED_FIFO (CAP_SYS_NICE or an rtprio limit)") \
            from None
    os.sched_setscheduler(0, policy, param)
    return None
