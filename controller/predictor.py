"""State prediction through the moves that act on the robot (the delay compensation of
docs/control-law.md): a Smith-predictor / state-prediction scheme.

The timeline holds each move with the instant it acts from. Offline, a command sent at t
acts from t + D. Over CAN the controller splices in every move of the plan it sent, at the
instants it asked for, and retimes each to the instant the drive reports it acted. The
pose at the instant the next plan starts to act follows from the measured pose by
integrating the unicycle (Eq. 7) exactly through the moves in between.
"""

from __future__ import annotations

import itertools
import math
from collections import deque

import numpy as np

from .kinematics import integrate_unicycle

RETIME_TOL_S = 1.5e-4  # a report names its move by its instant, to the frames' 0.1 ms
SLIVER_S = 1e-3        # a move in force for less than this needs no confirmation
# The moves are in time order but for retimes: a move the drive applied late may sit before
# the one planned ahead of it, never by this much. A replay from t skips the moves that began
# this long before t without looking at each.
MISORDER_MAX_S = 0.1


class CommandHistory:
    """The moves that act on the robot, as [instant it acts from, v, w, confirmed, instant
    planned], in time order. Offline every move is confirmed as recorded; over CAN (`reports_expected`) a move
    is confirmed when the drive reports that it acted, and a move never reported (lost, or its
    report lost) stays unconfirmed."""

    def __init__(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        self._entries: deque[list] = deque()
        self._before = initial  # what acts before the first recorded move
        self._before_confirmed = True  # at rest from the start; not after a clear
        self.retain_s = 0.0     # how long after it was superseded a move is kept for replays
        self.known_from = -math.inf  # before this instant what acted is not known (after a clear)
        self.reports_expected = False

    def record(self, act_at: float, v: float, w: float) -> None:
        """A move acting from `act_at`: it supersedes every move timed at or after it."""
        entries = self._entries
        while entries and entries[-1][0] >= act_at:
            entries.pop()
        entries.append([act_at, v, w, not self.reports_expected, act_at])
        if self.known_from == math.inf:
            self.known_from = act_at

    def retime(self, planned: float, actual: float) -> bool:
        """The move planned for `planned` acted at `actual` (confirmed). False if it is not here."""
        for entry in reversed(self._entries):
            if abs(entry[4] - planned) <= RETIME_TOL_S:
                entry[0] = actual
                entry[3] = True
                return True
            if entry[4] < planned - RETIME_TOL_S:
                return False
        return False

    def clear(self, initial: tuple[float, float] = (0.0, 0.0)) -> None:
        """Forget every move (after a resynchronisation, for example). What acted before the
        next move recorded is taken to be `initial`, for prediction; replays of that time are
        not to be trusted (`known_from`)."""
        self._entries.clear()
        self._before = initial
        self._before_confirmed = False
        self.known_from = math.inf

    def doubt(self, until: float) -> None:
        """The drive reported a move this timeline does not hold (an older plan's, left in
        force by a lost or late frame): what acted is not known before `until`."""
        if self.known_from != math.inf:
            self.known_from = max(self.known_from, until)

    def confirmed(self, start: float, end: float) -> bool:
        """Every move acting at some instant of [start, end] is known to have acted."""
        entries = self._entries
        ok = self._before_confirmed or (entries and entries[0][0] <= start)
        for i, entry in enumerate(entries):
            if entry[0] > end:
                break
            following = entries[i + 1] if i + 1 < len(entries) else None
            if following is not None and following[0] <= start:
                continue
            # a sliver (two plans' instants a hair apart as planned, which the drive may merge
            # when it rounds them to its frames' 0.1 ms) moves nothing, and needs no report
            sliver = following is not None and following[4] - entry[4] <= SLIVER_S
            if not entry[3] and not sliver:
                return False
        return bool(ok)

    def __len__(self) -> int:
        return len(self._entries)

    def predict(self, t: float, pose: tuple[float, float, float], until: float) -> tuple[float, float, float]:
        """Pose at `until` from the pose measured at t, each move acting from its instant.
        Moves superseded more than `retain_s` before t are forgotten."""
        self.forget_before(t)
        return self.replay(pose, t, until)

    def forget_before(self, t: float) -> None:
        """Forget the moves superseded more than `retain_s` before t: what a replay from t
        or later needs is kept."""
        entries = self._entries
        while len(entries) >= 2 and entries[1][0] <= t - self.retain_s:
            first = entries.popleft()
            self._before, self._before_confirmed = (first[1], first[2]), first[3]

    def entries(self) -> deque[list]:
        """The moves kept, as [instant it acts from, v, w, confirmed, instant planned], in time order."""
        return self._entries

    @property
    def before(self) -> tuple[float, float]:
        """(v, w) that acts before the first move kept."""
        return self._before

    def replay(self, pose: tuple[float, float, float], t: float, until: float) -> tuple[float, float, float]:
        """Pose at `until` from `pose` at t through the moves kept, forgetting none."""
        x, y, theta = pose
        v, w = self._before
        seg_start = t
        entries = self._entries
        first = 0
        settled = t - MISORDER_MAX_S
        for i in range(len(entries) - 1, 0, -1):  # newest first: the moves after t are few
            if entries[i][0] <= settled:
                first = i  # every move before it began, and gave way, before t
                break
        for start, v_next, w_next, _, _ in itertools.islice(entries, first, None):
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

    def replay_many(self, pose: tuple[float, float, float], starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """`replay` for many intervals at once, from the same pose: (n, 3) poses at `ends`
        from `pose` at `starts`. Each move is integrated exactly (Eq. 7) in chord form,
        x += v dt cos(theta + w dt / 2) sinc(w dt / 2), and likewise y."""
        moves = np.array([(-np.inf, *self._before), *(entry[:3] for entry in self._entries)])
        begin = moves[:, 0]
        finish = np.append(begin[1:], np.inf)
        seg = np.clip(np.minimum(finish[None, :], ends[:, None]) - np.maximum(begin[None, :], starts[:, None]),
                      0.0, None)                                      # (n, moves): time each move acts
        turn = seg * moves[None, :, 2]
        heading_after = pose[2] + np.cumsum(turn, axis=1)
        mid = heading_after - 0.5 * turn
        chord = seg * moves[None, :, 1] * np.sinc(turn / (2 * np.pi))
        out = np.empty((starts.size, 3))
        out[:, 0] = pose[0] + np.sum(chord * np.cos(mid), axis=1)
        out[:, 1] = pose[1] + np.sum(chord * np.sin(mid), axis=1)
        out[:, 2] = heading_after[:, -1]
        return out

class FilteredStart:
    """The robustness filter of a filtered Smith predictor, in pose form.

    A model pose runs open loop through the moves on the timeline; the prediction error
    (measured pose - model pose, heading wrapped) passes a first-order low-pass of time
    constant `tau_s`, and the prediction starts from model + filtered error. Written as an
    observer of the corrected model c = model + filtered error: between poses c is carried
    through the moves, at each pose it moves towards it by alpha = 1 - exp(-dt / tau_s).

    When the moves act when the model says they do, c equals the measured pose and the
    prediction is the plain one. When they act earlier or later (a delay error), the
    measured pose carries the error at every frequency, and the filter passes only its slow
    part into the prediction: the loop no longer answers a delay error at the frequencies
    where the error would turn its answer unstable. tau_s = 0 is the plain predictor. Where
    the timeline does not know what acted (after it was cleared), the model restarts from
    the measured pose.
    """

    def __init__(self, tau_s: float) -> None:
        if not (math.isfinite(tau_s) and tau_s >= 0):
            raise ValueError(f"prediction filter tau must be a finite number >= 0, got {tau_s!r}")
        self.tau_s = tau_s
        self._at: float | None = None
        self._pose = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        """Forget the corrected model: the next pose starts it afresh."""
        self._at = None

    def start(self, history: CommandHistory, t: float, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        """The pose the prediction starts from, for the pose measured at t."""
        if self.tau_s == 0.0:
            return tuple(pose)
        if self._at is None or self._at < history.known_from:
            # no model yet, or the timeline does not know every move since it: start from the pose
            self._at, self._pose = t, tuple(pose)
            return self._pose
        if t <= self._at:  # the same pose again
            return self._pose
        x, y, theta = history.predict(self._at, self._pose, until=t)
        alpha = 1.0 - math.exp(-(t - self._at) / self.tau_s)
        heading_error = math.remainder(pose[2] - theta, math.tau)
        self._pose = (x + alpha * (pose[0] - x), y + alpha * (pose[1] - y), theta + alpha * heading_error)
        self._at = t
        return self._pose
