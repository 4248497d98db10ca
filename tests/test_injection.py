"""Latency injection: the controller measures what is injected, at the firmware or at the
gateway, follows a step in it, and the predictor keeps tracking. D = 0 at the firmware, and
0.8 s at each place (D = 0 at the gateway is D = 0 at the firmware with one hop more, which
the fault runs take). The runs at D = 0.8 s start knowing nothing of the delay, from the
paper's start and from on the path: their start-up is judged on the same runs.

The full matrix (every D, place and mode) is `python -m bench.injection`; this runs the
ends of it with the same functions. Each bound is its scenario's (bench.spread's names below).
"""

from __future__ import annotations

import csv
import math

import pytest

from bench.spread import EIGHT_START_ON_PATH
from rhc_hil.campaign.injection import run_case, run_step
from tests.bounds import STEP_FOLLOW_S, scenario_bound, scenario_option
from tests.hil_helpers import eight_reference, tracking_from_log

pytestmark = pytest.mark.slow
# (place, D) -> bench.spread's scenario, and the start pose its run begins at (None: the paper's)
CASES = {("firmware", 0.0): ("firmware_d0", None), ("firmware", 0.8): ("firmware_d08", None),
         ("gateway", 0.8): ("gateway_d08", EIGHT_START_ON_PATH)}
DURATION_S = float(scenario_option("firmware_d0", "--duration"))  # each case's run as long as its scenario's
PAPER_START = (-0.4, 0.1, 0.0)  # the trajectory's default start (Section 5)


@pytest.fixture(scope="module")
def injected(tmp_path_factory):
    """The run of a case, made once for the module: (its folder, its summary)."""
    runs: dict = {}

    def run(place: str, delay_s: float):
        if (place, delay_s) not in runs:
            out = tmp_path_factory.mktemp(f"{place}-{delay_s:g}")
            start = CASES[place, delay_s][1]
            summary = run_case(out, delay_s, place, duration_s=DURATION_S, expect="trips==0",
                               extra=(f"--start={start}",) if start else ())
            runs[place, delay_s] = out, summary
        return runs[place, delay_s]

    return run


@pytest.mark.parametrize("place,delay_s", [("firmware", 0.0), ("firmware", 0.8), ("gateway", 0.8)],
                         ids=["0.0-firmware", "0.8-firmware", "0.8-gateway"])
def test_estimate_and_tracking_under_injected_delay(injected, place, delay_s):
    out, summary = injected(place, delay_s)
    scenario = CASES[place, delay_s][0]
    assert float(scenario_option(scenario, "--duration")) == DURATION_S
    assert not summary["expect"]["missed"]
    assert summary["telemetry_published"] == 0  # --no-telemetry: nothing published
    # The estimate against what was injected: the bus and the drive's loop only add to it.
    # At least the firmware's hold (less 2 ms: its 500 Hz loop tick makes holds vary, and the
    # run's median of them need not be the last window's).
    measured = summary["latency_measured_s"]
    assert 0.0 <= measured - delay_s <= scenario_bound(scenario, "latency_error_ms")
    assert summary["firmware_hold_delay_s_p50"] - 0.002 <= measured
    tracking = tracking_from_log(out)  # against the closed-form eight
    assert tracking["rms_last10s_m"] <= scenario_bound(scenario, "rms_last10s_mm")
    assert tracking["max_last10s_m"] <= scenario_bound(scenario, "max_last10s_mm")
    # At D = 0.8 s the start-up transient (D is learnt only after 0.8 s; errors reach 0.9 m)
    # can use OSQP's whole iteration budget, or fail, for a few steps. In the steady state of
    # the last 10 s every step must be a solved QP, none a fallback.
    with (out / "log.csv").open() as log:
        late = [row for row in csv.DictReader(log) if float(row["t"]) >= DURATION_S - 10.0]
    assert late and not any(row["fallback"] for row in late)


@pytest.mark.parametrize("place", ["firmware", "gateway"], ids=["paper-start", "on-path"])
def test_start_up_at_a_long_unknown_delay(injected, place):
    """D = 0.8 s, and the controller starts knowing nothing of it (its --initial-delay is 0).
    It holds the robot still until it has measured the latency; the reference starts when the
    first move can act. The robot never gets much further off its path than it started."""
    out, summary = injected(place, 0.8)
    scenario, start = CASES[place, 0.8]
    x, y, _ = PAPER_START if start is None else (float(v) for v in start.split(","))
    offset_m = math.dist((x, y), eight_reference(0.0))  # where it starts, off the path's start
    assert summary["solver_failures"] == 0
    assert 0.8 <= summary["latency_learnt_after_s"] <= scenario_bound(scenario, "learnt_after_s")  # none before D
    assert tracking_from_log(out)["run_max_m"] - offset_m <= scenario_bound(scenario, "start_excess_mm")


def test_delay_step_is_followed_and_tracking_recovers(tmp_path):
    at_s, after_s = (float(v) for v in scenario_option("step", "--delay-step").split(":"))
    duration_s = float(scenario_option("step", "--duration"))
    step = run_step(tmp_path, before_s=float(scenario_option("step", "--delay")), after_s=after_s, at_s=at_s,
                    duration_s=duration_s, within_s=scenario_bound("step", "latency_error_ms"))
    # The first sample at the new delay can only arrive D_new = 0.5 s after the step; 5 in a
    # row (0.4 s more at Ts = 0.1 s) restart the estimate's window.
    assert step["follow_time_s"] is not None and step["follow_time_s"] <= STEP_FOLLOW_S, step
    assert 0.0 <= step["final_estimate_s"] - after_s <= scenario_bound("step", "latency_error_ms"), step
    # the last 10 s begin about 4.5 s after the step (at 7 s on the firmware's clock, which
    # starts about 1.5 s before the controller's): tracking is back
    assert tracking_from_log(tmp_path)["rms_last10s_m"] <= scenario_bound("step", "rms_last10s_mm"), step
