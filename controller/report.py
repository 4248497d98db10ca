"""What the controller publishes about itself: the controller/state telemetry payload,
built off the loop from raw values."""

from __future__ import annotations


def controller_state_payload(tick, stale, overruns, period, v, w, left, right, delay, d, gamma, measured,
                             lateness_s, latency_s) -> dict:
    """The controller/state payload (schema rhc-hil.controller.state.v4), built off the loop:
    D in use with its d and gamma (eq. 25) and the measured latency behind it, the period's
    wake-up lateness, and for a fresh step its poses, errors (eq. 12), QP and step time."""
    payload = {"t": tick, "stale": stale, "overruns": overruns, "loop_rate_hz": 1.0 / period if period > 0 else 0.0,
               "cmd": {"v": v, "w": w}, "wheels": {"left": left, "right": right}, "lateness_s": lateness_s,
               "latency": {"delay_s": delay, "d": d, "gamma_s": gamma, "measured_s": latency_s}}
    if measured is not None:
        x_ref, y_ref, theta_ref, x, y, theta, error, status, iterations, solve_time_s, step_time_s = measured
        payload.update({"ref": {"x": x_ref, "y": y_ref, "theta": theta_ref}, "pose": {"x": x, "y": y, "theta": theta},
                        "error": [float(e) for e in error], "step_time_us": step_time_s * 1e6,
                        "qp": {"status": status, "iterations": iterations, "solve_time_us": solve_time_s * 1e6}})
    return payload
