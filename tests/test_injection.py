"""Latency injection: the controller measures what is injected, at the firmware or at the
gateway, follows a step in it, and the predictor keeps tracking.

The full matrix (every D, place and mode) is `python -m bench.injection`; this runs the
ends of it with the same functions.
"""

from __future__ import annotations

import csv

import pytest

from rhc_hil.campaign import run_case, run_step
from tests.bounds import (
    CLEAN_HIL_MAX_BOUND_M,
    CLEAN_HIL_RMS_BOUND_M,
    LATENCY_TOL_S,
    STEP_FOLLOW_S,
    STEP_RMS_BOUND_M,
    scenario_bound,
)
from tests.hil_helpers import tracking_from_log

pytestmark = pytest.mark.slow
FIRMWARE_SCENARIOS = {0.0: "firmware_d0", 0.8: "firmware_d08"}  # bench.spread's names for these runs


@pytest.mark.parametrize("place", ["firmware", "gateway"])
@pytest.mark.parametrize("delay_s", [0.0, 0.8])
def test_estimate_and_tracking_under_injected_delay(tmp_path, place, delay_s):
    summary = run_case(tmp_path, delay_s, place, duration_s=20.0, expect="trips==0")
    assert not summary["expect"]["missed"]
    assert summary["telemetry_published"] == 0  # --no-telemetry: nothing published
    # The estimate against what was injected; the bus adds ~0.5 ms and the estimate is a
    # median. At least the firmware's hold (less 2 ms: its 500 Hz loop tick makes holds vary,
    # and the run's median of them need not be the last window's).
    measured = summary["latency_measured_s"]
    if place == "firmware":  # bench.spread's firmware_d0 / firmware_d08, 10 runs each
        bound = scenario_bound(FIRMWARE_SCENARIOS[delay_s], "latency_error_ms")
    else:  # the gateway's scenarios have 5 runs each: the bound pooled over all clean runs
        bound = LATENCY_TOL_S
    assert 0.0 <= measured - delay_s <= bound  # the bus and the drive's loop only add to it
    assert summary["firmware_hold_delay_s_p50"] - 0.002 <= measured
    tracking = tracking_from_log(tmp_path)  # against the closed-form eight
    assert tracking["rms_last10s_m"] <= CLEAN_HIL_RMS_BOUND_M
    assert tracking["max_last10s_m"] <= CLEAN_HIL_MAX_BOUND_M
    # At D = 0.8 s the start-up transient (D is learnt only after 0.8 s; errors reach 0.9 m)
    # can use OSQP's whole iteration budget, or fail, for a few steps. In the steady state of
    # the last 10 s every step must be a solved QP, none a fallback.
    with (tmp_path / "log.csv").open() as log:
        late = [row for row in csv.DictReader(log) if float(row["t"]) >= 20.0 - 10.0]
    assert late and not any(row["fallback"] for row in late)


def test_delay_step_is_followed_and_tracking_recovers(tmp_path):
    step = run_step(tmp_path, before_s=0.1, after_s=0.5, at_s=12.0, duration_s=30.0, within_s=LATENCY_TOL_S)
    # The first sample at the new delay can only arrive D_new = 0.5 s after the step; 5 in a
    # row (0.4 s more at Ts = 0.1 s) restart the estimate's window.
    assert step["follow_time_s"] is not None and step["follow_time_s"] <= STEP_FOLLOW_S
    assert 0.0 <= step["final_estimate_s"] - 0.5 <= scenario_bound("step", "latency_error_ms")
    # the last 10 s begin 8 s after the step: tracking is back
    assert tracking_from_log(tmp_path)["rms_last10s_m"] <= STEP_RMS_BOUND_M, step
