"""The hidden delay: how much later (or earlier) than the timeline says the moves reach the
measured pose, identified from the pose itself (docs/control-law.md, "Delay error"). Pure:
poses and the timeline come in as arguments.

The timing reports see when a move reached the drive and when the drive applied it. They do
not see what comes after: a wheel's current and speed loops, the latency of a localisation
stack, or (offline) a plant whose delay differs from the model's. All of those shift, in
effect, every move by the same delta. For each candidate delta on a grid, a pose is carried
through the timeline shifted by delta over `span_s` and compared with the pose measured
then, `lag_s` after it was measured, when every move it depends on has been confirmed (one
pose per `SCORE_INTERVAL_S` at most); the squared misfits are averaged with a forgetting
time `memory_s`. The minimum of that cost (refined by a parabola through its neighbours) is
trusted only while the cost has a clear minimum: the moves must have changed enough over
the span to tell the candidates apart (a straight line at constant speed fits every delta
alike). It becomes the estimate once it has stood within two grid steps for `settle_s`:
lost frames, a push or a stall move the minimum for a while, the robot's own delay holds it.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .error_model import wrap_angle
from .predictor import CommandHistory

REPORT_MARGIN_S = 0.1     # beyond the most negative candidate: for the drive's reports to come back
POSITION_SCALE_M = 0.01    # a heading misfit of HEADING_SCALE counts as much as 1 cm
HEADING_SCALE_RAD = 0.01
# Poses are scored at most this often: the work per second stays that of a 20 Hz loop at any
# loop rate (at 100 Hz every fifth pose; at 10 Hz each), and poses a few ms apart tell little new.
SCORE_INTERVAL_S = 0.05


class HiddenDelayEstimate:
    """Cost per candidate delta, its minimum, and whether the minimum can be trusted."""

    def __init__(self, candidates_s: np.ndarray, span_s: float, memory_s: float, contrast: float,
                 settle_s: float) -> None:
        self.candidates_s = np.asarray(candidates_s, dtype=float)
        if self.candidates_s.ndim != 1 or self.candidates_s.size < 3 or np.any(np.diff(self.candidates_s) <= 0):
            raise ValueError("hidden-delay candidates must be at least 3 increasing values")
        self.span_s = span_s
        self.memory_s = memory_s
        self.contrast = contrast
        self.settle_s = settle_s
        self._recent: deque[tuple[float, float]] = deque()  # (t, minimum) while trusted
        self.cost = np.zeros(self.candidates_s.size)
        self._weight = 0.0
        self._poses: deque[tuple[float, float, float, float]] = deque()
        self._starts = np.zeros(self.candidates_s.size)
        self._ends = np.zeros(self.candidates_s.size)
        self._scored_t = -math.inf  # the measuring instant of the last pose scored
        self.scored = 0            # poses scored
        self.unconfirmed = 0       # poses not scored: a move in their span was never confirmed
        self.delta_s = 0.0         # the estimate in use (0 until first trusted)
        self.trusted = False       # the cost has a clear interior minimum now

    @property
    def lag_s(self) -> float:
        """How long after it was measured a pose is scored: by then every move that any
        candidate has act before it has acted, and its report has come back."""
        return max(0.0, -float(self.candidates_s[0])) + REPORT_MARGIN_S

    @property
    def retain_s(self) -> float:
        """How far back the timeline must keep moves for this estimate."""
        return self.lag_s + self.span_s + max(0.0, float(self.candidates_s[-1])) + 0.5

    def forget_poses(self) -> None:
        """Drop the poses kept (the timeline they were scored on was cleared). The cost and
        the estimate stay: the hidden delay belongs to the robot, not to the moves."""
        self._poses.clear()
        self._recent.clear()

    def add(self, history: CommandHistory, t: float, pose: tuple[float, float, float], delay_s: float) -> None:
        """The pose measured at t, with the moves timed `delay_s` after they were sent; then
        score every candidate on the pose measured `lag_s` ago, against the one `span_s`
        before it, if the drive confirmed every move in between. A candidate below -delay_s
        (a move acting before it was sent) is never chosen."""
        poses = self._poses
        if poses and t <= poses[-1][0]:
            return
        poses.append((t, *pose))
        due = t - self.lag_s
        while len(poses) >= 2 and poses[1][0] <= due - self.span_s:
            poses.popleft()
        end = None
        for i in range(len(poses) - 1, -1, -1):  # the newest pose that is due
            if poses[i][0] <= due:
                end = poses[i]
                break
        if end is None or end[0] < self._scored_t + SCORE_INTERVAL_S:
            return
        self._scored_t = end[0]
        t0, x0, y0, theta0 = poses[0]
        t1 = end[0]
        if t1 - t0 < 0.5 * self.span_s:
            return
        earliest, latest = t0 - float(self.candidates_s[-1]), t1 - float(self.candidates_s[0])
        if earliest < history.known_from or not history.confirmed(earliest, latest, table := history.table()):
            self.unconfirmed += 1
            return  # the timeline does not know for sure what acted in this span
        self._starts[:] = t0 - self.candidates_s
        self._ends[:] = t1 - self.candidates_s
        replayed = history.replay_many((x0, y0, theta0), self._starts, self._ends, table)
        self._fold((end[1], end[2], end[3]), replayed, t0, t1)
        self._estimate(t1, delay_s)

    def _fold(self, pose: tuple[float, float, float], replayed: np.ndarray, t0: float, t1: float) -> None:
        """Each candidate's squared misfit to the pose measured at t1, into the forgetting
        average of the cost."""
        dx = (pose[0] - replayed[:, 0]) / POSITION_SCALE_M
        dy = (pose[1] - replayed[:, 1]) / POSITION_SCALE_M
        dh = wrap_angle(pose[2] - replayed[:, 2]) / HEADING_SCALE_RAD
        misfit = dx * dx + dy * dy + dh * dh
        dt = t1 - t0 if self._weight == 0.0 else min(t1 - self._last_t, self.memory_s)
        keep = math.exp(-dt / self.memory_s)
        self.cost *= keep
        self.cost += (1.0 - keep) * misfit
        self._weight = keep * self._weight + (1.0 - keep)
        self._last_t = t1
        self.scored += 1

    def _estimate(self, t: float, delay_s: float) -> None:
        """The minimum of the cost, refined; taken as the estimate once it has stood still."""
        cost = np.where(self.candidates_s >= -delay_s, self.cost, np.inf) / max(self._weight, 1e-12)
        best = int(np.argmin(cost))
        low, high = float(cost[best]), float(np.max(cost[np.isfinite(cost)]))
        # trusted: an interior minimum, and the worst candidate fits `contrast` times worse
        self.trusted = (0 < best < cost.size - 1 and math.isfinite(cost[best - 1])
                        and high > self.contrast * max(low, 1e-9) and high > 1.0)
        recent = self._recent
        if not self.trusted:
            recent.clear()
            return
        c0, c1, c2 = cost[best - 1], cost[best], cost[best + 1]
        step = self.candidates_s[best + 1] - self.candidates_s[best]
        curvature = c0 - 2 * c1 + c2
        shift = 0.5 * (c0 - c2) / curvature if curvature > 0 else 0.0
        recent.append((t, float(self.candidates_s[best] + max(-0.5, min(0.5, shift)) * step)))
        while recent[0][0] < t - self.settle_s:
            recent.popleft()
        minima = [m for _, m in recent]
        # a minimum that has stayed within two grid steps for settle_s: the robot's, not a
        # passing disturbance's (lost frames, a push, a stall)
        if t - recent[0][0] >= 0.9 * self.settle_s and max(minima) - min(minima) <= 2 * step:
            self.delta_s = float(np.median(minima))
