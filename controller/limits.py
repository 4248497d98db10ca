"""Command limits: the curvature-preserving saturation of Eqs. 52-53, the wheel-speed
polytope of Eq. 51, and the acceleration limit between steps. `guard_command` (and
`guard_plan`, move after move) is the last line of defence: whatever comes in, what comes
out is finite and within limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rhc_hil.params import Params

LIMIT_TOL = 1e-9  # relative slack when checking a command against a limit (float rounding)


@dataclass(frozen=True)
class CommandLimits:
    """The limits every command must satisfy, in (v, w) terms."""

    v_max: float
    w_max: float
    wheel_speed_max: float
    accel_max: float
    ang_accel_max: float
    track_width: float
    wheel_radius: float

    @classmethod
    def from_params(cls, params: Params) -> CommandLimits:
        """Collect the limits from the parameter sections."""
        lim, rob = params.limits, params.robot
        return cls(lim.v_max, lim.w_max, lim.wheel_speed_max, lim.accel_max, lim.ang_accel_max,
                   rob.track_width_m, rob.wheel_radius_m)

    @property
    def wheel_v_max(self) -> float:
        """Largest |v +- w L/2| allowed by the wheel limit: r w~max (Eq. 51)."""
        return self.wheel_radius * self.wheel_speed_max


def saturate(v: float, w: float, limits: CommandLimits) -> tuple[float, float]:
    """Curvature-preserving saturation (Eqs. 52-53), with the wheel limits of Eq. 51 in sigma.

    sigma = max(|v|/v_max, |w|/w_max, |v +- w L/2| / (r w~max), 1); (v, w) / sigma keeps w/v.
    """
    half = 0.5 * limits.track_width * w
    sigma = max(abs(v) / limits.v_max, abs(w) / limits.w_max,
                (abs(v) + abs(half)) / limits.wheel_v_max, 1.0)
    return v / sigma, w / sigma


def guard_command(v: float, w: float, prev_v: float, prev_w: float, ts: float,
                  limits: CommandLimits) -> tuple[float, float, bool]:
    """Last guard: finite, saturated (Eqs. 52-53), acceleration-limited. Returns (v, w, changed)."""
    out_v, out_w, changed, _ = guard_plan(((v, w),), prev_v, prev_w, ts, limits)
    return out_v, out_w, changed


def guard_plan(plan, prev_v: float, prev_w: float, ts: float,
               limits: CommandLimits) -> tuple[float, float, bool, list[tuple[float, float]]]:
    """`guard_command` on each move of a plan in turn, each move's previous command the one
    guarded before it: (v, w, changed) of the first move and the later moves guarded. A move
    that is not finite becomes the previous command, and counts as changed.

    Each move is saturated (`saturate`, written out here: a plan's moves are many and a call
    costs more than its arithmetic), then moved from the previous command towards it no
    faster than the acceleration limits: it lies on the segment between the two, so when
    both ends are within the (convex) velocity limits, so is the result. A move already
    within every limit, the common case, is tested by comparisons alone and passes as it is."""
    v_max, w_max, wheel = limits.v_max, limits.w_max, limits.wheel_v_max
    half_track, dv_max, dw_max = 0.5 * limits.track_width, limits.accel_max * ts, limits.ang_accel_max * ts
    prev_v, prev_w = float(prev_v), float(prev_w)
    isfinite = math.isfinite
    guarded: list[tuple[float, float]] = []
    append = guarded.append
    first_finite = True
    for v, w in plan:
        if not (isfinite(v) and isfinite(w)):
            if not guarded:
                first_finite = False
            v, w = prev_v, prev_w
        abs_v, abs_w = abs(v), abs(w)
        if abs_v > v_max or abs_w > w_max or abs_v + half_track * abs_w > wheel:
            sigma = max(abs_v / v_max, abs_w / w_max, (abs_v + half_track * abs_w) / wheel)
            v, w = v / sigma, w / sigma
        dv, dw = v - prev_v, w - prev_w
        if -dv_max <= dv <= dv_max and -dw_max <= dw <= dw_max:
            prev_v, prev_w = v, w
        else:
            scale = min(1.0, dv_max / abs(dv) if dv else 1.0, dw_max / abs(dw) if dw else 1.0)
            prev_v, prev_w = prev_v + scale * dv, prev_w + scale * dw
        append((prev_v, prev_w))
    (out_v, out_w), (first_v, first_w) = guarded[0], plan[0]
    first_changed = bool(not first_finite or abs(out_v - first_v) > 1e-12 or abs(out_w - first_w) > 1e-12)
    return out_v, out_w, first_changed, guarded[1:]


def violations(v: float, w: float, prev_v: float, prev_w: float, ts: float, limits: CommandLimits) -> list[str]:
    """Names of the limits that (v, w) breaks, given the previous command (empty if none)."""
    broken = []
    slack = 1 + LIMIT_TOL
    if not (math.isfinite(v) and math.isfinite(w)):
        return ["nan"]
    if abs(v) > limits.v_max * slack:
        broken.append("v_max")
    if abs(w) > limits.w_max * slack:
        broken.append("w_max")
    if abs(v) + 0.5 * limits.track_width * abs(w) > limits.wheel_v_max * slack:
        broken.append("wheel_speed_max")
    if abs(v - prev_v) > limits.accel_max * ts * slack + 1e-12:
        broken.append("accel_max")
    if abs(w - prev_w) > limits.ang_accel_max * ts * slack + 1e-12:
        broken.append("ang_accel_max")
    return broken
