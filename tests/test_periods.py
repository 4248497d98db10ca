"""A periodic job of a fixed-rate loop runs once per multiple crossed, whatever ticks the
loop lands on."""

from __future__ import annotations

import random

from rhc_hil.runtime.periods import came_due


def test_a_loop_on_time_runs_a_job_on_each_multiple():
    runs = [tick for tick in range(1, 101) if came_due(tick - 1, tick, 10)]
    assert runs == list(range(10, 101, 10))


def test_a_late_loop_runs_a_job_once_for_every_cycle_it_reaches():
    rng = random.Random(3)
    tick, runs, cycles_reached = 0, 0, set()
    for _ in range(2000):
        previous, tick = tick, tick + rng.choice((1, 2, 3, 7, 13, 25))  # late by a few ticks
        runs += came_due(previous, tick, 10)
        cycles_reached.add(tick // 10)
    cycles_reached.discard(0)
    assert runs == len(cycles_reached)  # one run per cycle, none twice, none skipped


def test_a_jump_over_many_cycles_runs_the_job_once():
    assert came_due(5, 95, 10)
    assert not came_due(11, 19, 10)
    assert came_due(-1, 0, 10)  # the first period, as the controller counts them
