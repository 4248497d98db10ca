"""Tracking-error model: Eq. 12 (error in the robot frame), Eq. 22 (its linearisation)
and the exact discretisation with a fractional input delay (Eqs. 24-29, as corrected
in docs/control-law.md).

With x = w_r t the matrix exponential of A_c (Eq. 22) is, in closed form,

    exp(A_c t) = [[ cos x,  sin x, v_r t * x f2(x) ],
                  [-sin x,  cos x, v_r t f1(x)     ],
                  [   0,      0,        1          ]]

with f1 = sin x / x, f2 = (1 - cos x) / x^2, f3 = (x - sin x) / x^3, which are
evaluated by their Taylor series near x = 0 (the safe branch as w_r -> 0).
"""

from __future__ import annotations

import math

import numpy as np

SERIES_BELOW = 1e-2  # |x| below which f1, f2, f3 use their Taylor series (error < 1e-17)
TWO_PI = 2 * math.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def tracking_error(pose, ref_pose) -> np.ndarray:
    """Error state e = Rot(theta) (q_r - q) in the robot frame, heading wrapped (Eq. 12)."""
    return np.array(error_state(pose, ref_pose))


def error_state(pose, ref_pose) -> tuple[float, float, float]:
    """`tracking_error` (Eq. 12) as three floats, for the control step."""
    x, y, theta = float(pose[0]), float(pose[1]), float(pose[2])
    dx, dy = float(ref_pose[0]) - x, float(ref_pose[1]) - y
    c, s = math.cos(theta), math.sin(theta)
    return c * dx + s * dy, -s * dx + c * dy, (float(ref_pose[2]) - theta + math.pi) % TWO_PI - math.pi


def continuous_model(v_r: float, w_r: float) -> tuple[np.ndarray, np.ndarray]:
    """A_c and B_c of the linearised error model (Eq. 22)."""
    a_c = np.array([[0.0, w_r, 0.0], [-w_r, 0.0, v_r], [0.0, 0.0, 0.0]])
    b_c = np.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]])
    return a_c, b_c


def _f123(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f1 = sin x / x, f2 = (1 - cos x)/x^2, f3 = (x - sin x)/x^3 of each x, safe at x = 0."""
    points = np.atleast_1d(np.asarray(x, dtype=float)).tolist()
    values = np.array([_f123_sin_cos_at(point)[:3] for point in points]).reshape(-1, 3)
    return values[:, 0], values[:, 1], values[:, 2]


def _f123_sin_cos_at(x: float) -> tuple[float, float, float, float, float]:
    """(f1, f2, f3, sin x, cos x) at one x, in floats: the model's arrays are short, and a
    numpy call on a few entries costs more than the arithmetic. Near 0, the series."""
    sin_x, cos_x = math.sin(x), math.cos(x)
    x2 = x * x
    if abs(x) < SERIES_BELOW:
        return (1 - x2 / 6 * (1 - x2 / 20 * (1 - x2 / 42)), 0.5 - x2 / 24 * (1 - x2 / 30 * (1 - x2 / 56)),
                1 / 6 - x2 / 120 * (1 - x2 / 42 * (1 - x2 / 72)), sin_x, cos_x)
    return sin_x / x, (1 - cos_x) / x2, (x - sin_x) / (x2 * x), sin_x, cos_x


def transition(v_r: np.ndarray, w_r: np.ndarray, t: float, out: np.ndarray | None = None) -> np.ndarray:
    """exp(A_c t) for each (v_r, w_r) pair: shape (n, 3, 3) (Eq. 27 with t = Ts)."""
    v_r, w_r = np.atleast_1d(v_r), np.atleast_1d(w_r)
    x = w_r * t
    f1, f2, _ = _f123(x)
    c, s = np.cos(x), np.sin(x)
    phi = np.zeros((v_r.size, 3, 3)) if out is None else out
    phi[:, 0, 0] = c
    phi[:, 0, 1] = s
    phi[:, 0, 2] = v_r * t * x * f2
    phi[:, 1, 0] = -s
    phi[:, 1, 1] = c
    phi[:, 1, 2] = v_r * t * f1
    phi[:, 2, 0] = 0.0
    phi[:, 2, 1] = 0.0
    phi[:, 2, 2] = 1.0
    return phi


def input_integral(v_r: np.ndarray, w_r: np.ndarray, tau: float, out: np.ndarray | None = None) -> np.ndarray:
    """integral_0^tau exp(A_c s) ds B_c for each (v_r, w_r): shape (n, 3, 2) (Eqs. 28-29, corrected)."""
    v_r, w_r = np.atleast_1d(v_r), np.atleast_1d(w_r)
    x = w_r * tau
    f1, f2, f3 = _f123(x)
    gam = np.zeros((v_r.size, 3, 2)) if out is None else out
    gam[:, 0, 0] = -tau * f1
    gam[:, 0, 1] = -v_r * w_r * tau**3 * f3
    gam[:, 1, 0] = w_r * tau * tau * f2
    gam[:, 1, 1] = -v_r * tau * tau * f2
    gam[:, 2, 0] = 0.0
    gam[:, 2, 1] = -tau
    return gam


def discretise(
    v_r: np.ndarray, w_r: np.ndarray, ts: float, gamma: float, fractional: bool = True
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Exact discretisation with fractional delay (the correction of Eqs. 26-29 in docs/control-law.md).

    e(k+1) = Phi e(k) + Gamma1 u(k-d) + Gamma0 u(k-d+1), where u(k-d) acts for the first
    gamma seconds of the interval and u(k-d+1) for the remaining Ts - gamma:

        Phi    = exp(A_c Ts)
        Gamma0 = integral_0^(Ts-gamma) exp(A_c s) ds B_c
        Gamma1 = exp(A_c (Ts-gamma)) integral_0^gamma exp(A_c s) ds B_c

    Returns (Phi, Gamma1, Gamma0) with shapes (n,3,3), (n,3,2), (n,3,2). With
    fractional=False (the delay-free model of the predictor: gamma = 0, so Gamma1 = 0) Gamma1
    is not computed and comes back as None.
    """
    if not 0.0 <= gamma <= ts:
        raise ValueError(f"gamma must be in [0, Ts], got {gamma}")
    phi = transition(v_r, w_r, ts)
    gamma0 = input_integral(v_r, w_r, ts - gamma)
    if not fractional:
        return phi, None, gamma0
    gamma1 = transition(v_r, w_r, ts - gamma) @ input_integral(v_r, w_r, gamma)
    return phi, gamma1, gamma0


def delay_free_rows(v_r, w_r, ts: float) -> list[float]:
    """Phi_j = exp(A_c Ts) and Gamma_j = integral_0^Ts exp(A_c s) ds B_c (Eqs. 27-29 with
    gamma = 0), the rows that change with (v_r, w_r), one flat list: per step j ten floats,
    rows 0 and 1 of Phi_j, then of Gamma_j. Rows 2 (0 0 1 of Phi, 0 -Ts of Gamma) never
    change. It is `discretise(..., 0, fractional=False)` with one evaluation of f1, f2, f3 and
    of the sine and cosine per step, in floats: the control step's few steps make numpy's
    per-call cost larger than the arithmetic."""
    rows: list[float] = []
    ts3 = ts**3
    for v, w in zip(v_r, w_r, strict=True):
        x = w * ts
        f1, f2, f3, sin_x, cos_x = _f123_sin_cos_at(x)
        v_ts, ts2_f2 = v * ts, ts * ts * f2
        rows += (cos_x, sin_x, v_ts * (x * f2), -sin_x, cos_x, v_ts * f1,
                 -ts * f1, -v * w * ts3 * f3, w * ts2_f2, -v * ts2_f2)
    return rows


def split_delay(delay: float, ts: float) -> tuple[int, float]:
    """Split D into d and gamma with D = (d-1) Ts + gamma, 0 <= gamma < Ts (Section 4.2)."""
    if delay < 0:
        raise ValueError(f"delay must be >= 0, got {delay}")
    whole = math.floor(delay / ts + 1e-9)
    gamma = max(delay - whole * ts, 0.0)
    if gamma < 1e-12:
        gamma = 0.0
    return whole + 1, gamma
