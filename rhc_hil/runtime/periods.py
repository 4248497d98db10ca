"""Which periodic jobs of a fixed-rate loop are due in the iteration that has just run.

A loop on absolute deadlines skips the ticks it missed while it was late. A job that runs
every n ticks is due once whenever the loop crosses a multiple of n, whichever tick it lands
on: testing `tick % n == 0` instead would drop the job in every late iteration that jumps over
the multiple, and a loop that is late all the time would send its 50 Hz frames at a tenth of
their rate."""

from __future__ import annotations


def came_due(previous_tick: int, tick: int, every: int) -> bool:
    """True when a job run every `every` ticks is due in the iteration that moved the loop from
    `previous_tick` to `tick`: the two lie on either side of a multiple of `every` (at most one
    run for however many multiples a late iteration jumps over; the runs missed are gone)."""
    return tick // every > previous_tick // every


def overrun_fraction(periods: int, overruns: int) -> float | None:
    """The share of a loop's deadlines that it skipped: `overruns` (deadlines a whole period or
    more behind when the loop came to them) over every deadline due, those `periods` served
    and those skipped. None before any deadline."""
    due = periods + overruns
    return overruns / due if due else None
