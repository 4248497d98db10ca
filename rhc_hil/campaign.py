"""The campaign engine: one `rhc-hil run` per case (firmware and controller as separate
processes over the fallback bus), its summary, and the figures a campaign tabulates.
bench/injection.py runs the whole matrix with it; tests/test_injection.py runs its ends.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ESTIMATE_TOLERANCE_S = 0.010    # the estimate within +-10 ms of what is injected
HIL_RMS_BOUND_M = 0.02          # the HIL bound under faults at D = 0.56 s (tests/bounds.py)
PAPER_DELAY_S = 0.56


def predictor_rms_bound_m(delay_s: float) -> float:
    """The HIL tracking bound scaled for D: the predictor rolls the pose forward over D, so
    pose-age and loop-jitter errors, which set the HIL bound at D = 0.56 s, grow in
    proportion to the prediction length beyond it."""
    return HIL_RMS_BOUND_M * max(1.0, delay_s / PAPER_DELAY_S)


def run_case(out: Path, delay_s: float, place: str, mode: str = "robust", duration_s: float = 25.0,
             extra: tuple[str, ...] = ()) -> dict:
    """One `rhc-hil run` with D injected at `place` ("firmware" or "gateway"); its summary."""
    argv = [sys.executable, "-m", "rhc_hil.cli", "run", "--mode", mode, "--duration", str(duration_s),
            "--out", str(out), "--no-telemetry", *extra]
    if place == "firmware":
        argv += ["--delay", str(delay_s)]
    elif place == "gateway":
        argv += ["--delay", "0", "--gateway", f"--fwd-delay {delay_s}"]
    else:
        raise ValueError(f"place must be firmware or gateway, got {place!r}")
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=duration_s + 120)
    if proc.returncode != 0:
        raise RuntimeError(f"rhc-hil run failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    return json.loads((out / "summary.json").read_text())


def case_row(summary: dict, delay_s: float, place: str, mode: str) -> dict:
    """The matrix row of one run."""
    estimate = summary["latency_measured_s"]
    return {
        "place": place, "delay_s": delay_s, "mode": mode, "latency_measured_s": estimate,
        "estimate_error_ms": None if estimate is None else (estimate - delay_s) * 1e3,
        "rms_last10s_m": summary["rms_position_error_last10s_m"],
        "max_last10s_m": summary["max_position_error_last10s_m"],
        "rms_bound_m": predictor_rms_bound_m(delay_s) if mode in ("robust", "predictor") else None,
        "overruns": summary["overruns"], "solver_failures": summary["solver_failures"],
        "watchdog_trips": len(summary["firmware"].get("watchdog_events", [])),
    }


def step_follow_time(summary: dict, new_delay_s: float) -> float | None:
    """Seconds from the firmware's delay step to the controller's D within +-10 ms of it
    (both stamped on the host's CLOCK_MONOTONIC), or None if it never got there."""
    changes = summary["firmware"]["delay_changes"]
    if not changes:
        return None
    stepped_at = changes[0]["monotonic_s"]
    for update in summary.get("delay_log", []):
        if update["monotonic_s"] >= stepped_at and abs(update["latency_s"] - new_delay_s) <= ESTIMATE_TOLERANCE_S:
            return update["monotonic_s"] - stepped_at
    return None


def run_step(out: Path, before_s: float = 0.1, after_s: float = 0.5, at_s: float = 15.0,
             duration_s: float = 35.0) -> dict:
    """D steps from `before_s` to `after_s` at `at_s` s after the firmware starts."""
    summary = run_case(out, before_s, "firmware", duration_s=duration_s, extra=(f"--delay-step={at_s}:{after_s}",))
    return {"before_s": before_s, "after_s": after_s, "at_s": at_s,
            "follow_time_s": step_follow_time(summary, after_s), "final_estimate_s": summary["latency_measured_s"],
            "rms_last10s_m": summary["rms_position_error_last10s_m"],
            "rms_bound_m": predictor_rms_bound_m(after_s), "hidden_delay_s": summary.get("hidden_delay_s"),
            "moves_not_on_timeline": summary.get("moves_not_on_timeline"),
            "watchdog_trips": summary.get("watchdog_trips"), "host_gap_max_s": summary.get("host", {}).get("gap_max_s")}
