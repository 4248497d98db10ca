"""Latency-injection cases: one `rhc-hil run` per case (firmware and controller as separate
processes over the fallback bus), its summary, and the figures a campaign tabulates.
bench/injection.py runs the whole matrix with it; tests/test_injection.py runs its ends.
It states no bound: a case's verdict is the `--expect` its caller passes.
"""

from __future__ import annotations

from pathlib import Path

# A lossy, jittery link: the gateway's forward delay and its way back, in every combined cell
LINK = "--fwd-delay 0.3 --back-delay 0.01"
# Impairments of the link, alone, in pairs and all together (`rhc-hil inject` options)
IMPAIRMENTS = {
    "jitter": "--fwd-jitter 0.02",
    "reorder": "--fwd-reorder 5",
    "loss": "--fwd-drop 10 --back-drop 10",
    "jitter+loss": "--fwd-jitter 0.02 --fwd-drop 10 --back-drop 10",
    "jitter+loss+reorder": "--fwd-jitter 0.02 --fwd-drop 10 --back-drop 10 --fwd-reorder 5",
    "jitter+reorder": "--fwd-jitter 0.02 --fwd-reorder 5",
    "loss+reorder": "--fwd-drop 10 --back-drop 10 --fwd-reorder 5",
    "duplicate+reorder": "--fwd-duplicate 5 --fwd-reorder 5",
    "all": "--fwd-jitter 0.02 --back-jitter 0.005 --fwd-drop 10 --back-drop 10 --fwd-reorder 5 --back-reorder 5 "
           "--fwd-duplicate 5 --back-duplicate 5 --fwd-corrupt 2 --back-corrupt 2",
}


class CaseFailed(RuntimeError):
    """A run that did not complete (not one that completed and missed its --expect)."""


def run_case(out: Path, delay_s: float, place: str, mode: str = "robust", duration_s: float = 25.0,
             extra: tuple[str, ...] = (), gateway: str = "", expect: str | None = None) -> dict:
    """One `rhc-hil run` with D injected at `place` ("firmware" or "gateway", where `gateway`
    adds impairments to the forward delay); its summary, with the verdict of `expect` under
    "expect" when one is given. A run that did not complete raises CaseFailed."""
    argv = ["--mode", mode, "--duration", str(duration_s), "--out", str(out), "--no-telemetry", *extra]
    if place == "firmware":
        argv += ["--delay", str(delay_s)]
        if gateway:
            argv += ["--gateway", gateway]
    elif place == "gateway":
        argv += ["--delay", "0", "--gateway", f"--fwd-delay {delay_s} {gateway}".strip()]
    else:
        raise ValueError(f"place must be firmware or gateway, got {place!r}")
    if expect:
        argv += ["--expect", expect]
    from rhc_hil.run import run_quietly, spec_of

    result = run_quietly(spec_of(argv))
    if result.exit_code != 0 and not (result.exit_code == 1 and result.expect_missed):
        raise CaseFailed(f"rhc-hil run failed ({result.exit_code}): {'; '.join(result.failures) or 'no summary'}")
    return result.summary


def case_row(summary: dict, delay_s: float, place: str, mode: str) -> dict:
    """The matrix row of one run."""
    estimate = summary["latency_measured_s"]
    return {
        "place": place, "delay_s": delay_s, "mode": mode, "latency_measured_s": estimate,
        "estimate_error_ms": None if estimate is None else (estimate - delay_s) * 1e3,
        "rms_m": summary["rms_position_error_m"], "max_m": summary["max_position_error_m"],
        "rms_last10s_m": summary["rms_position_error_last10s_m"],
        "max_last10s_m": summary["max_position_error_last10s_m"],
        "overruns": summary["overruns"], "solver_failures": summary["solver_failures"],
        "watchdog_trips_mid_run": summary.get("watchdog_trips_mid_run"),
        "host_gap_max_s": (summary.get("host") or {}).get("gap_max_s"),
        "missed": summary.get("expect", {}).get("missed", []),
    }


def step_follow_time(summary: dict, new_delay_s: float, within_s: float) -> float | None:
    """Seconds from the firmware's delay step to the controller's estimate (the window's median,
    not the latency it plans for, which adds the spread) within `within_s` of the new delay,
    both stamped on the host's CLOCK_MONOTONIC; None if it never got there."""
    changes = summary["firmware"]["delay_changes"]
    if not changes:
        return None
    stepped_at = changes[0]["monotonic_s"]
    for update in summary.get("estimate_log", []):
        if update["monotonic_s"] >= stepped_at and abs(update["measured_s"] - new_delay_s) <= within_s:
            return update["monotonic_s"] - stepped_at
    return None


def run_step(out: Path, before_s: float = 0.1, after_s: float = 0.5, at_s: float = 15.0,
             duration_s: float = 35.0, within_s: float = 0.010) -> dict:
    """D steps from `before_s` to `after_s` at `at_s` s after the firmware starts."""
    summary = run_case(out, before_s, "firmware", duration_s=duration_s, extra=(f"--delay-step={at_s}:{after_s}",))
    return {"before_s": before_s, "after_s": after_s, "at_s": at_s, "within_s": within_s,
            "follow_time_s": step_follow_time(summary, after_s, within_s),
            "final_estimate_s": summary["latency_measured_s"],
            "rms_last10s_m": summary["rms_position_error_last10s_m"], "hidden_delay_s": summary.get("hidden_delay_s"),
            "moves_not_on_timeline": summary.get("moves_not_on_timeline"),
            "watchdog_trips_mid_run": summary.get("watchdog_trips_mid_run"),
            "host_gap_max_s": summary.get("host", {}).get("gap_max_s")}
