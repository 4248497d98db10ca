"""What the controller publishes about itself: the controller/state telemetry payload,
built off the loop from raw values."""

from __future__ import annotations


def controller_state_payload(tick, stale, overruns, period, v, w, left, right, delay, d, gamma, measured) -> dict:
    """The controller/state payload (schema rhc-hil.controller.state.v1), built off the loop."""
    payload = {"t": tick, "stale": stale, "overruns": overruns, "loop_rate_hz": 1.0 / period if period > 0 else 0.0,
               "cmd": {"v": v, "w": w}, "wheels": {"left": left, "right": right},
               "latency": {"delay_s": delay, "d": d, "gamma_s": gamma}}
    if measured is not None:
        x_ref, y_ref, theta_ref, x, y, theta, error, status, iterations, solve_time_s = measured
        payload.update({"ref": {"x": x_ref, "y": y_ref, "theta": theta_ref}, "pose": {"x": x, "y": y, "theta": theta},
                        "error": [float(e) for e in error],
                        "qp": {"status": status, "iterations": iterations, "solve_time_us": solve_time_s * 1e6}})
    return payload
