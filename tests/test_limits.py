"""The last guard on a plan: whatever comes in, each move out is finite and within limits of
the move before it."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st
from rhc_hil.controller.limits import CommandLimits, guard_command, guard_plan, violations

SPEEDS = st.one_of(st.floats(-5.0, 5.0), st.sampled_from([math.nan, math.inf, -math.inf, 0.0]))


@settings(max_examples=200, deadline=None)
@given(plan=st.lists(st.tuples(SPEEDS, SPEEDS), min_size=1, max_size=20),
       prev=st.tuples(st.floats(-0.3, 0.3), st.floats(-1.0, 1.0)))
def test_every_guarded_move_is_within_limits_of_the_one_before(params, plan, prev):
    limits, ts = CommandLimits.from_params(params), params.rhc.sample_time_s
    prev_v, prev_w = prev
    prev_v, prev_w = guard_command(prev_v, prev_w, 0.0, 0.0, 10.0, limits)[:2]  # a previous command within limits
    v, w, changed, later = guard_plan(plan, prev_v, prev_w, ts, limits)
    assert len(later) == len(plan) - 1
    before = (prev_v, prev_w)
    for move in [(v, w), *later]:
        assert not violations(*move, *before, ts, limits), (move, before)
        before = move
    first_v, first_w = plan[0]
    if not (math.isfinite(first_v) and math.isfinite(first_w)):
        assert changed, "a command that is not finite is replaced, and that is a change"
    assert (v, w, changed) == guard_command(first_v, first_w, prev_v, prev_w, ts, limits)


def test_a_move_within_limits_passes_unchanged(params):
    limits, ts = CommandLimits.from_params(params), params.rhc.sample_time_s
    v, w, changed, later = guard_plan([(0.05, 0.1), (0.06, 0.12)], 0.04, 0.1, ts, limits)
    assert (v, w, changed) == (0.05, 0.1, False) and later == [(0.06, 0.12)]


def test_a_plan_of_numpy_floats_gives_a_python_bool_and_a_summary_json_takes(params, tmp_path):
    # a law that returns numpy scalars (the Kanayama baseline) must not turn the guard's
    # count into numpy's: `rhc-hil paper` writes every scenario's summary as JSON
    import json

    import numpy as np

    from rhc_hil.cli import main

    limits, ts = CommandLimits.from_params(params), params.rhc.sample_time_s
    _, _, changed, _ = guard_plan([(np.float64(0.9), np.float64(0.1))], 0.0, 0.0, ts, limits)
    assert type(changed) is bool and changed
    out = tmp_path / "sim"
    assert main(["simulate", "--mode", "kanayama", "--delay", "0.56", "--duration", "3", "--no-figures",
                 "--out", str(out)]) == 0
    assert isinstance(json.loads((out / "summary.json").read_text())["guard_activations"], int)
