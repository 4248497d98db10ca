"""The run's verdict (`rhc-hil run --expect`): parsing the bounds, and judging a summary."""

from __future__ import annotations

import pytest

from rhc_hil.verdict import check, parse_expectations

SUMMARY = {"rms_position_error_m": 0.0008, "max_position_error_m": 0.0019, "rms_position_error_last10s_m": 0.0009,
           "max_position_error_last10s_m": 0.0018, "watchdog_trips_mid_run": 1, "latency_measured_s": 0.5605,
           "injected_delay_s": 0.56, "overruns": 0, "solver_failures": 0, "frames_rejected": {"crc": 2},
           "firmware": {"frames_rejected": {"repeated": 3}}}


@pytest.mark.parametrize("text,missed", [
    ("rms<=1mm", []),
    ("rms<=0.5mm", ["rms<=0.5mm missed: rms = 0.8 mm"]),
    ("max < 0.2 cm, trips == 0", ["trips == 0 missed: trips = 1"]),
    ("latency_error<=1ms,rejected<=5", []),
    ("rejected<5", ["rejected<5 missed: rejected = 5"]),
    ("latency>=0.6s", ["latency>=0.6s missed: latency = 0.5605 s"]),
    ("overruns==0,solver_failures==0,rms_last10s<=900um,max_last10s<=0.0018", []),
])
def test_a_summary_meets_or_misses_each_bound(text, missed):
    assert check(parse_expectations(text), SUMMARY) == missed


def test_a_figure_the_run_lacks_misses_its_bound():
    assert check(parse_expectations("latency<=1s"), {}) == ["latency<=1s: the run has no latency figure"]


@pytest.mark.parametrize("text,needle", [
    ("", "empty bound"), ("rms<=5mm,", "empty bound"), ("rms=5mm", "is not QUANTITY OP VALUE"),
    ("speed<=1", "unknown quantity 'speed'"), ("rms<=5ms", "rms is a length"), ("trips<=1mm", "trips is a count"),
    ("rms<=nan", "is not QUANTITY OP VALUE"), ("rms<=1e999", "finite"), ("rms<=abc", "is not QUANTITY OP VALUE"),
    ("rms<=1..2", "is not a number"),
])
def test_a_bad_expression_is_one_line(text, needle):
    with pytest.raises(ValueError, match=needle) as error:
        parse_expectations(text)
    assert "\n" not in str(error.value)
