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
SLIVER_S = 1e-3        # a move planned less than this before the next one is a sliver
# A move not reported, whose successor acted within this of its instant, was dropped by the
# drive (the successor's plan began before the drive's next tick); had its report been lost
# instead, it acted for less than this.
DROPPED_WITHIN_S = 5e-3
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
        """The move planned for `planned` acted at `actual` (confirmed). False if it is not here.

        The drive acts on its own ticks, and a plan that has begun by a tick drops the older
        plan, whose move due a little before it then never acts nor is reported. So the
        unreported moves just before this one are taken to have acted for no time (their
        instant becomes `actual`) when they are slivers before it, or when this move acted
        within DROPPED_WITHIN_S of their own instant. Left at their instants, each would act
        in a replay until this move's later `actual`: the old plan's next move, early."""
        entries = self._entries
        for index in range(len(entries) - 1, -1, -1):
            entry = entries[index]
            if abs(entry[4] - planned) <= RETIME_TOL_S:
                entry[0] = actual
                entry[3] = True
                self._drop_unreported_before(index, planned, actual)
                return True
            if entry[4] < planned - RETIME_TOL_S:
                return False
        return False

    def _drop_unreported_before(self, index: int, planned: float, actual: float) -> None:
        """The moves the drive dropped just before the one at `index` (see `retime`) act from
        `actual`, that is for no time."""
        entries = self._entries
        for earlier in range(index - 1, -1, -1):
            dropped = entries[earlier]
            if dropped[3] or (dropped[4] < planned - SLIVER_S and dropped[4] < actual - DROPPED_WITHIN_S):
                return
            dropped[0] = max(dropped[0], actual)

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

    def confirmed(self, start: float, end: float, table: np.ndarray | None = None) -> bool:
        """Every move acting at some instant of [start, end] is known to have acted. `table`:
        this timeline's `table()`, if the caller has it already."""
        entries = self._entries
        ok = bool(self._before_confirmed or (entries and entries[0][0] <= start))
        if not entries:
            return ok
        table = self.table() if table is None else table
        at, acted = table[:, 0], table[:, 3]
        reached = np.logical_and.accumulate(at <= end)  # the moves up to the first one after `end`
        gives_way_at = np.append(at[1:], np.inf)
        # a move its successor's report made act for no time (`retime`: the drive dropped it)
        # needs no report of its own
        dropped = gives_way_at <= at
        unknown = reached & (gives_way_at > start) & (acted == 0.0) & ~dropped
        return ok and not unknown.any()

    def table(self) -> np.ndarray:
        """The moves kept, as `entries` gives them, in one (n, 5) float array (confirmed: 1.0 or 0.0)."""
        entries = self._entries
        return np.fromiter(itertools.chain.from_iterable(entries), float, 5 * len(entries)).reshape(-1, 5)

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

    def replay_many(self, pose: tuple[float, float, float], starts: np.ndarray, ends: np.ndarray,
                    table: np.ndarray | None = None) -> np.ndarray:
        """`replay` for many intervals at once, from the same pose: (n, 3) poses at `ends`
        from `pose` at `starts`, in O(moves + n). `table`: this timeline's `table()`, if the
        caller has it already.

        The moves carry the robot by a rigid motion that does not depend on where it starts.
        One pass integrates it exactly (Eq. 7, in chord form: x += v dt cos(theta + w dt / 2)
        sinc(w dt / 2), and likewise y) from the earliest start to the instant each move
        begins, as poses Q in a frame of their own. The motion from a to b is then
        Q(a)^-1 Q(b), put on `pose`. As in `replay`, a move timed before the one it follows
        begins when that one does."""
        table = self.table() if table is None else table
        count = table.shape[0] + 1
        knots, speeds, rates = np.empty(count), np.empty(count), np.empty(count)
        knots[0], (speeds[0], rates[0]) = -np.inf, self._before
        knots[1:], speeds[1:], rates[1:] = table[:, 0], table[:, 1], table[:, 2]
        np.maximum.accumulate(knots, out=knots)
        np.maximum(knots, min(float(starts.min()), float(ends.min())), out=knots)  # nothing before matters
        span = np.diff(knots)
        turn = span * rates[:-1]
        heading = np.zeros(count)
        np.cumsum(turn, out=heading[1:])
        chord = span * speeds[:-1] * np.sinc(turn / (2 * np.pi))
        mid = heading[:-1] + 0.5 * turn
        along_x, along_y = np.zeros(count), np.zeros(count)
        np.cumsum(chord * np.cos(mid), out=along_x[1:])
        np.cumsum(chord * np.sin(mid), out=along_y[1:])

        def at(times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            move = np.searchsorted(knots, times, side="right") - 1
            lapse = times - knots[move]
            turned = lapse * rates[move]
            reach = lapse * speeds[move] * np.sinc(turned / (2 * np.pi))
            middle = heading[move] + 0.5 * turned
            return (along_x[move] + reach * np.cos(middle), along_y[move] + reach * np.sin(middle),
                    heading[move] + turned)

        x_a, y_a, theta_a = at(starts)
        x_b, y_b, theta_b = at(ends)
        rotate = pose[2] - theta_a  # from the frame of Q into the world, at `pose`
        cos_r, sin_r = np.cos(rotate), np.sin(rotate)
        dx, dy = x_b - x_a, y_b - y_a
        out = np.empty((starts.size, 3))
        out[:, 0] = pose[0] + cos_r * dx - sin_r * dy
        out[:, 1] = pose[1] + sin_r * dx + cos_r * dy
        out[:, 2] = pose[2] + (theta_b - theta_a)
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
