"""The controller's view of the firmware, written by the receive thread and read by the
loop as immutable snapshots."""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

from rhc_hil.bus.protocol import STATE_NAMES, Decoded, clock_difference


def firmware_dropped_commands(previous: str | None, state: str) -> bool:
    """Whether a heartbeat shows the firmware dropped the commands it held: it restarted
    (BOOT, or READY straight after RUNNING) or it stopped on a fault or an e-stop (FAULT,
    ESTOP clear its plan). A resynchronised heartbeat counter alone is not taken for a
    restart: three heartbeats lost in a row resynchronise it too, and forgetting the moves
    in flight then would cost a transient of D."""
    if previous is None:
        return False
    if state == "READY" and previous == "RUNNING":
        return True
    return state in ("BOOT", "FAULT", "ESTOP") and previous != state


@dataclass(frozen=True)
class FeedbackSnapshot:
    """What the loop needs of the feedback at one instant."""

    pose: tuple[float, float, float] | None
    pose_sampled: float       # the pose's sampling instant: a wrapped stamp on the firmware's clock
    pose_received: float      # when its frame arrived here (controller's clock)
    state: str | None
    resyncs: int
    latch: int = 0            # the number of the firmware's latest latch (what a reset must name)


class FeedbackListener:
    """Decoded feedback frames in, snapshots and measurement reports out."""

    def __init__(self, shared_clock: bool) -> None:
        self._lock = threading.Lock()
        self._shared = shared_clock
        self._pose = None
        self._pose_sampled = 0.0
        self._pose_received = 0.0
        self._pending_pose: tuple[int, tuple[float, float, float], float] | None = None
        self._state: str | None = None
        self._latch = 0
        self._resyncs = 0
        self.faults = 0
        self.firmware_rejected = 0
        self.unpaired_poses = 0               # Pose frames whose PoseTime never came
        self.heartbeat_one_way: deque[float] = deque(maxlen=20)  # s, firmware send -> our receive
        # (ActAt, Plan, AvailTime, ApplyTime, our receive time): one per move that took effect
        self._timings: deque[tuple[float, int, float, float, float]] = deque(maxlen=1000)
        # (ReqTime, RecvTime, SendTime, our receive time)
        self._clock_echoes: deque[tuple[float, float, float, float]] = deque(maxlen=16)

    def on_frame(self, frame: Decoded, now: float) -> None:
        """One accepted frame, received at `now`."""
        s = frame.signals
        name = frame.name
        with self._lock:
            if name == "Pose":
                if self._pending_pose is not None:
                    self.unpaired_poses += 1
                self._pending_pose = (int(s["Counter"]), (s["X"], s["Y"], s["Theta"]), now)
            elif name == "PoseSample":  # an FD bus: the pose and its instant in one frame
                self._pose, self._pose_received = (s["X"], s["Y"], s["Theta"]), now
                self._pose_sampled = float(s["SampleTime"])
            elif name == "PoseTime":
                pending = self._pending_pose
                if pending is not None and pending[0] == int(s["PoseCounter"]):
                    self._pose, self._pose_received = pending[1], pending[2]
                    self._pose_sampled = float(s["SampleTime"])
                    self._pending_pose = None
            elif name == "Heartbeat":
                state = STATE_NAMES.get(int(s["State"]), "?")
                if firmware_dropped_commands(self._state, state):
                    self._resyncs += 1  # the moves in flight are gone: resynchronise
                self._state, self.faults, self._latch = state, int(s["Faults"]), int(s["Latch"])
                self.firmware_rejected = int(s["RxRejected"])
                if self._shared:
                    self.heartbeat_one_way.append(clock_difference(now, float(s["SendTime"])))
            elif name == "CmdTiming":
                self._timings.append((float(s["ActAt"]), int(s["Plan"]), float(s["AvailTime"]),
                                      float(s["ApplyTime"]), now))
            elif name == "ClockEcho":
                self._clock_echoes.append((float(s["ReqTime"]), float(s["RecvTime"]), float(s["SendTime"]), now))

    def snapshot(self) -> FeedbackSnapshot:
        """The freshest time-stamped pose and the firmware's state."""
        with self._lock:
            return FeedbackSnapshot(self._pose, self._pose_sampled, self._pose_received, self._state, self._resyncs,
                                    self._latch)

    def take_reports(self) -> tuple[list, list]:
        """(timing reports, clock echoes) that arrived since the last call."""
        with self._lock:
            timings, echoes = list(self._timings), list(self._clock_echoes)
            self._timings.clear()
            self._clock_echoes.clear()
        return timings, echoes
